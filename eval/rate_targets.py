"""Auto's targets against relight-cli at equal bytes: ``python -m eval.rate_targets -o DIR``.

Per shared capture, each stratified fold of :mod:`btfcompress.core.protocol` (a fifth of
the lights, spanning the dome; ``--folds``, default fold 0) is withheld
from every encode, ours and relight-cli's alike; both are scored by one code, PSNR
on the stored 8-bit scale, on the fitted lights and on the withheld ones:

* ``relight rbf 9``: ``relight-cli -b rbf -p 9 -q 75 -I srgb`` on a copy of the
  ``.lp`` listing only the fitted lights (skipped when relight-cli is not found,
  see :func:`eval.bench_peer.find_relight`), decoded by :mod:`eval.relight_format`;
  its size ``B`` (else our default file's size) sets the budgets below;
* ``default``: ``encode CAPTURE -o X.btfc`` (no flags): :func:`encode_auto` (one
  cross-validation per fold serves every auto row; the default sees only its own
  candidates);
* ``max-bytes B*f`` for f in ``--budgets`` (default 0.1, 0.5, 1, 1.5), and ``max-bytes
  D*f`` for f in ``--default-budgets`` (default 1.5; D the default file's size): the
  budget target, with ``budget_used``;
* ``target T``: ``--target-psnr T``, T = relight's fitted PSNR + 3 dB (else the
  default's fitted PSNR + 1 dB), and ``pca k target T`` for k in 9, 12, 16, 20, 24
  (fixed PCA files meeting T, or the one-line refusal).

Rows are pooled over the folds (MSE weighted by lights, bytes averaged). The issue's
measures per capture (:func:`measures`) follow the rows. Writes ``rate_targets.json``,
``measures.json`` and ``rate_targets.md`` to ``-o DIR`` and prints both tables;
``--measures DIR/rate_targets.json`` prints the measures of a saved (or partial) run
(``--pca-from OTHER.json``: with the fixed PCA rows of another run, for a ``--no-pca`` one).
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

CAPTURES = [
    "realrti/item3",
    "loewenkopf_rti",
    *(f"realrti/item{i}" for i in (1, 2, 4, 5, 6, 7, 8)),
    "ubo2003_wallpaper_tv000_pv000",
    "diligent_cat/catPNG",
]
RELIGHT_ARGS = ["-b", "rbf", "-p", "9", "-q", "75", "-I", "srgb"]
PCA_SIZES = (9, 12, 16, 20, 24)


def _mse(values, ref) -> float:
    from btfcompress.core.protocol import stored_scale

    kw = {"color_space": ref.color_space, "bit_depth": ref.bit_depth}
    diff = stored_scale(values, **kw).double() - stored_scale(ref.values, **kw).double()
    return float(diff.square().mean())


def _score_file(path: Path, fit, held) -> tuple[float, float]:
    """(fitted MSE, withheld MSE) of a ``.btfc`` made from ``fit``."""
    from btfcompress import codec

    stack = codec.open_compressed(path)
    return _mse(stack.decode(fit.light_dirs).values, fit), _mse(
        stack.decode(held.light_dirs).values, held
    )


def _relight(relight: str, stack, fit_idx, held_idx, tmp: Path, fold: int) -> dict:
    """relight-cli on the fitted lights only; scored on both sets by eval.relight_format.

    The fitted images are linked flat into a folder with an ``.lp`` of their light
    directions (the capture's own, as this library reads them), so any 8-bit capture
    works, ``.lp`` or not. A capture whose images are divided by light intensities
    (DiLiGenT) or not 8-bit is refused: relight-cli would fit other values.
    """
    from eval.relight_format import score

    if stack.divisors is not None or stack.bit_depth != 8:
        raise RuntimeError("relight-cli: needs 8-bit images as captured (no intensity division)")
    work = tmp / f"relight_in{fold}"
    work.mkdir()
    dirs = stack.light_dirs.numpy()
    paths = [Path(ref.path).resolve() for ref in stack.images]
    keep = []
    for j, i in enumerate(fit_idx):  # names without spaces: relight's .lp splits on them
        flat = f"img{j:04d}{paths[i].suffix.lower()}"
        (work / flat).symlink_to(paths[i])
        keep.append(" ".join([flat, *(f"{v:.9f}" for v in dirs[i])]))
    (work / "fitted.lp").write_text(f"{len(keep)}\n" + "\n".join(keep) + "\n")
    out = tmp / f"relight_out{fold}"
    t0 = time.perf_counter()
    done = subprocess.run(
        [relight, *RELIGHT_ARGS, str(work), str(out)], capture_output=True, text=True
    )
    seconds = time.perf_counter() - t0
    if done.returncode != 0 or not (out / "info.json").is_file():
        tail = (done.stderr or done.stdout).strip().splitlines()[-1:]
        raise RuntimeError(f"relight-cli failed: {tail}")
    fit = score(out, [paths[i] for i in fit_idx], dirs[fit_idx])
    held = score(out, [paths[i] for i in held_idx], dirs[held_idx])
    return {
        "bytes": fit["bytes"],
        "fit_mse": 10 ** (-fit["psnr_db"] / 10),
        "held_mse": 10 ** (-held["psnr_db"] / 10),
        "seconds": seconds,
    }


def _ours(fit, held, out: Path, scored=None, **kw) -> dict:
    from btfcompress import codec
    from btfcompress.infra.errors import BtfError
    from btfcompress.strategies import auto as autobasis

    out.unlink(missing_ok=True)
    t0 = time.perf_counter()
    try:
        if kw.get("basis"):
            rep = codec.encode(fit, out, quiet=True, **kw)
        else:
            rep = autobasis.encode_auto(fit, out, quant=None, quiet=True, scored=scored, **kw)
    except BtfError as exc:
        return {"error": str(exc)}
    fit_mse, held_mse = _score_file(out, fit, held)
    a = rep.get("auto") or {}
    return {
        "bytes": rep["bytes"],
        "fit_mse": fit_mse,
        "held_mse": held_mse,
        "choice": (a.get("choice") or {}).get("label"),
        "cv_estimate_db": a.get("file_cv_estimate_db"),
        "budget_used": a.get("budget_used"),
        "budget_note": a.get("budget_note"),
        "seconds": time.perf_counter() - t0,
    }


class _Rows(dict):
    """The rows of one fold, each printed to stderr as it is measured."""

    def __init__(self, where: str):
        super().__init__()
        self.where = where

    def __setitem__(self, key, value):
        super().__setitem__(key, value)
        print(f"{self.where} {key}: {json.dumps(value, default=str)}", file=sys.stderr, flush=True)


def run_capture(
    root: Path,
    name: str,
    folds,
    budgets,
    relight: str | None,
    pca_rows: bool = True,
    default_budgets=(),
    coding_loss: float | None = None,
) -> list[dict]:
    from btfcompress import io
    from btfcompress.core.protocol import light_folds, split_btf

    capture = root / name
    stack = io.open_stack(capture)
    btf = stack.read()
    spec = {"scheme": "stratified", "folds": 5}
    pairs, idx = split_btf(btf, spec), light_folds(btf.light_dirs, spec)
    acc: dict[str, list[dict]] = {}
    with tempfile.TemporaryDirectory(prefix="btfc-rt-") as tmp:
        tmp = Path(tmp)
        for f in folds:
            (fit, held), (fit_idx, held_idx) = pairs[f], idx[f]
            n = held.num_lights
            rows = _Rows(f"{name} fold {f}")
            if relight is not None:
                try:
                    rows["relight rbf 9"] = _relight(relight, stack, fit_idx, held_idx, tmp, f)
                except (RuntimeError, OSError) as exc:
                    rows["relight rbf 9"] = {"error": str(exc)}
            # one search per fold, shared: the default sees its own candidates only
            from btfcompress.strategies import auto as autobasis

            every = autobasis.DATA_DRIVEN + autobasis.TARGET_DATA_DRIVEN
            cands, info = autobasis.cross_validate(fit, quant=None, data_driven=every, quiet=True)
            large = {k for _, ks in autobasis.TARGET_DATA_DRIVEN for k in ks}
            plain = [c for c in cands if not (c.order is None and c.num_coeffs in large)]
            loss = {} if coding_loss is None else {"coding_loss": coding_loss}
            rows["default"] = _ours(fit, held, tmp / "d.btfc", scored=(plain, info), **loss)
            base = rows.get("relight rbf 9", {}).get("bytes") or rows["default"].get("bytes")
            own = rows["default"].get("bytes") or base
            for key, b in [(f"max-bytes {f:g}B", int(base * f)) for f in budgets] + [
                (f"max-bytes {f:g}D", int(own * f)) for f in default_budgets
            ]:
                rows[key] = {
                    "budget": b,
                    **_ours(fit, held, tmp / "m.btfc", scored=(cands, info), max_bytes=b),
                }
            ref = rows.get("relight rbf 9", {})
            if "fit_mse" in ref:
                from btfcompress.core.protocol import psnr_from_mse

                target = psnr_from_mse(ref["fit_mse"]) + 3.0
            else:
                target = _psnr(rows["default"]["fit_mse"]) + 1.0
            rows["target"] = {
                "target": target,
                **_ours(fit, held, tmp / "t.btfc", scored=(cands, info), target_psnr=target),
            }
            for k in PCA_SIZES if pca_rows else ():
                rows[f"pca {k} target"] = {
                    "target": target,
                    **_ours(fit, held, tmp / "p.btfc", basis="pca", coeffs=k, target_psnr=target),
                }
            for key, r in rows.items():
                acc.setdefault(key, []).append({**r, "lights": n})
    out = []
    for key, parts in acc.items():
        ok = [p for p in parts if "fit_mse" in p]
        row = {"capture": name, "what": key, "folds": len(parts)}
        if len(ok) < len(parts):
            row["error"] = next(p["error"] for p in parts if "error" in p)
        if ok:
            lights = sum(p["lights"] for p in ok)
            row.update(
                bytes=int(sum(p["bytes"] for p in ok) / len(ok)),
                fitted_db=_psnr(sum(p["fit_mse"] * p["lights"] for p in ok) / lights),
                withheld_db=_psnr(sum(p["held_mse"] * p["lights"] for p in ok) / lights),
                seconds=sum(p["seconds"] for p in ok) / len(ok),
            )
            for extra in (
                "choice",
                "cv_estimate_db",
                "budget",
                "budget_used",
                "budget_note",
                "target",
            ):
                vals = [p.get(extra) for p in ok if p.get(extra) is not None]
                if vals:
                    row[extra] = vals[0] if len(vals) == 1 else vals
        out.append(row)
    return out


def _psnr(mse: float) -> float | None:
    from btfcompress.core.protocol import psnr_from_mse

    return psnr_from_mse(mse)


def _fmt(v) -> str:
    """dB figures to 2 decimals (a list of them: one per fold)."""
    if isinstance(v, list):
        return ", ".join(_fmt(x) for x in v)
    return f"{v:.2f}" if isinstance(v, float) else str(v)


def markdown(rows: list[dict]) -> str:
    lines = [
        "| capture | encode | bytes | fitted (dB) | withheld (dB) | chose | note |",
        "|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        if "bytes" not in r:
            lines.append(f"| {r['capture']} | {r['what']} | | | | | {r.get('error', '')} |")
            continue
        note = []
        if r.get("budget_used") is not None:
            note.append(f"budget used {_fmt(r['budget_used'])}")
        if r.get("target") is not None:
            note.append(f"target {_fmt(r['target'])}")
        if r.get("cv_estimate_db") is not None:
            note.append(f"CV estimate {_fmt(r['cv_estimate_db'])}")
        lines.append(
            f"| {r['capture']} | {r['what']} | {r['bytes']:,} | {r['fitted_db']:.2f} "
            f"| {r['withheld_db']:.2f} | {r.get('choice') or ''} | {'; '.join(note)} |"
        )
    return "\n".join(lines)


def _mean(v) -> float:
    """A pooled row's figure: one per fold when the folds differ (bytes are averaged)."""
    return sum(v) / len(v) if isinstance(v, list) else v


def measures(rows: list[dict]) -> list[dict]:
    """Issue 22's measures per capture, from the pooled rows of :func:`run_capture`.

    * ``default``: its bytes <= relight's ``B`` and its withheld PSNR >= relight's + 0.5;
    * ``max_bytes``: every budget above the default's size uses >= 90 % of it and scores
      within 0.1 dB of the default on the withheld lights, or better;
    * ``target``: meets T on the fitted lights, its bytes <= 1.25 x the smallest fixed PCA
      file that meets T (``pca_ratio``), its withheld PSNR >= the default's - 0.5.

    Each is True, False, or None when a row it needs is missing.
    """
    out = []
    for cap in dict.fromkeys(r["capture"] for r in rows):
        by = {r["what"]: r for r in rows if r["capture"] == cap and "bytes" in r}
        d, ref, t = by.get("default"), by.get("relight rbf 9"), by.get("target")
        m: dict = {"capture": cap}
        if d and ref:
            m["default_vs_relight_db"] = d["withheld_db"] - ref["withheld_db"]
            m["default_bytes_ratio"] = d["bytes"] / ref["bytes"]
            m["default"] = d["bytes"] <= ref["bytes"] and m["default_vs_relight_db"] >= 0.5
        budgets = [r for k, r in by.items() if k.startswith("max-bytes") and d]
        budgets = [r for r in budgets if _mean(r["budget"]) > d["bytes"]] if d else []
        if budgets:
            m["budget_used_min"] = min(r["bytes"] / _mean(r["budget"]) for r in budgets)
            m["budget_vs_default_db"] = min(r["withheld_db"] - d["withheld_db"] for r in budgets)
            m["max_bytes"] = m["budget_used_min"] >= 0.9 and m["budget_vs_default_db"] >= -0.1
        if t and d:
            goal = t["target"] if not isinstance(t["target"], list) else min(t["target"])
            pcas = [
                r["bytes"] for k, r in by.items() if k.startswith("pca ") and r["fitted_db"] >= goal
            ]
            m["target_met"] = t["fitted_db"] >= goal - 1e-9
            m["target_vs_default_db"] = t["withheld_db"] - d["withheld_db"]
            m["pca_ratio"] = t["bytes"] / min(pcas) if pcas else None
            m["target"] = (
                m["target_met"]
                and m["target_vs_default_db"] >= -0.5
                and (m["pca_ratio"] is None or m["pca_ratio"] <= 1.25)
            )
        refused = [r for r in rows if r["capture"] == cap and r["what"] == "target"]
        if d and not t and refused:  # refused: T not met
            m.update(target_met=False, target=False, target_error=refused[0].get("error"))
        out.append(m)
    return out


def with_pca_rows(rows: list[dict], other: list[dict]) -> list[dict]:
    """``rows`` with the fixed PCA rows (``pca k target``) of ``other`` for each capture of
    ``rows`` that has none (a ``--no-pca`` run), each after that capture's rows.

    >>> a = [{"capture": "x", "what": "default"}]
    >>> b = [{"capture": "x", "what": "pca 9 target"}, {"capture": "y", "what": "pca 9 target"}]
    >>> [(r["capture"], r["what"]) for r in with_pca_rows(a, b)]
    [('x', 'default'), ('x', 'pca 9 target')]
    """
    out = []
    for cap in dict.fromkeys(r["capture"] for r in rows):
        own = [r for r in rows if r["capture"] == cap]
        if not any(r["what"].startswith("pca ") for r in own):
            own += [r for r in other if r["capture"] == cap and r["what"].startswith("pca ")]
        out += own
    return out


def measures_markdown(ms: list[dict]) -> str:
    def f(v, fmt):
        return "" if v is None else format(v, fmt)

    lines = [
        "| capture | default - relight withheld (dB) | default bytes / B | met "
        "| max-bytes used (min) | max-bytes - default (dB) | met "
        "| target: fitted met | / smallest PCA | - default (dB) | met |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for m in ms:
        lines.append(
            f"| {m['capture']} | {f(m.get('default_vs_relight_db'), '+.2f')} "
            f"| {f(m.get('default_bytes_ratio'), '.2f')} | {m.get('default', '')} "
            f"| {f(m.get('budget_used_min'), '.3f')} | {f(m.get('budget_vs_default_db'), '+.2f')} "
            f"| {m.get('max_bytes', '')} | {m.get('target_met', '')} "
            f"| {f(m.get('pca_ratio'), '.2f')} | {f(m.get('target_vs_default_db'), '+.2f')} "
            f"| {m.get('target', '')} |"
        )
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    from eval.bench_peer import find_relight

    parser = argparse.ArgumentParser(prog="python -m eval.rate_targets", description=__doc__)
    parser.add_argument(
        "--data", default=str(Path(__file__).resolve().parents[1] / ".." / "shared" / "data")
    )
    parser.add_argument("--captures", nargs="*", default=CAPTURES)
    parser.add_argument(
        "--folds", default="0", help="stratified folds withheld in turn and pooled, e.g. 0,1,2,3,4"
    )
    parser.add_argument("--budgets", type=float, nargs="*", default=[0.1, 0.5, 1.0, 1.5])
    parser.add_argument(
        "--default-budgets",
        type=float,
        nargs="*",
        default=[1.5],
        help="budgets as fractions of the default file's size (default 1.5)",
    )
    parser.add_argument("--no-pca", action="store_true", help="skip the fixed PCA target rows")
    parser.add_argument(
        "--coding-loss", type=float, help="the default row's --coding-loss (default: its own)"
    )
    parser.add_argument("-o", "--out")
    parser.add_argument(
        "--measures", metavar="JSON", help="print the measures of a saved rate_targets.json"
    )
    parser.add_argument(
        "--pca-from",
        metavar="JSON",
        help="with --measures: the fixed PCA rows of captures that lack them from another "
        "saved run (of a --no-pca run; fixed PCA files do not depend on auto)",
    )
    args = parser.parse_args(argv)
    if args.measures:
        rows = json.loads(Path(args.measures).read_text())
        if args.pca_from:
            rows = with_pca_rows(rows, json.loads(Path(args.pca_from).read_text()))
        print(measures_markdown(measures(rows)))
        return 0
    if not args.out:
        parser.error("-o/--out is required (unless --measures)")
    relight, how = find_relight()
    if relight is None:
        print(f"relight-cli: {how}; its rows are skipped", file=sys.stderr)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    rows = []
    folds = [int(f) for f in args.folds.split(",")]
    for name in args.captures:
        if (Path(args.data) / name).exists():
            rows += run_capture(
                Path(args.data),
                name,
                folds,
                args.budgets,
                relight,
                not args.no_pca,
                args.default_budgets,
                args.coding_loss,
            )
            (out / "rate_targets.json").write_text(json.dumps(rows, indent=1, default=str))
            ms = measures(rows)
            (out / "measures.json").write_text(json.dumps(ms, indent=1, default=str))
    ms = measures(rows)
    (out / "measures.json").write_text(json.dumps(ms, indent=1, default=str))
    table = markdown(rows) + "\n\n" + measures_markdown(ms)
    (out / "rate_targets.md").write_text(table + "\n")
    print(table)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
