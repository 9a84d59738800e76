"""``python -m eval.auto_check [--crop N] [--datasets a,b] [--json]``: the measures for auto.

On every shared capture (a centred ``crop x crop`` window, default 128, as in
the default sweep), stratified fold 0 of :mod:`btfcompress.protocol` (a
fifth of the lights, spanning the dome) is **withheld from every encode**.
On the other lights:

1. each fixed configuration (legendre-fourier 2 and 3 with and without the
   constant, hsh 2 and 3, ptm, pca 9; u8, RGB) is encoded, giving its bytes
   and its PSNR on the withheld lights; ``--basis auto --max-bytes`` that size
   is encoded and scored the same way: ``auto_minus_fixed_db`` must be >= -0.3;
2. plain ``--basis auto``: its cross-validated estimate against its PSNR on the
   withheld lights: ``cv_error_db`` must be within 0.5. One withheld fold is
   a handful of lights, and one odd image among them (RealRTI item8 has a
   light at 53 degrees that every model misses by 10 dB) moves it by
   several dB, so this is measured over **every** outer fold in turn (each
   light withheld once): the pooled held-out PSNR of the five auto files
   against the pooled CV estimates (``cv_error_db``), and fold 0 alone
   (``cv_error_fold0_db``);
3. ``--target-psnr T`` with T = the default auto file's fitted PSNR minus
   1 dB: the encode's fitted PSNR must meet it.

Cross-validation runs once per capture; the PSNRs are on the stored scale.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

FIXED = [
    ("legendre-fourier K=2", {"basis": "legendre-fourier", "order": 2}),
    ("legendre-fourier K=3", {"basis": "legendre-fourier", "order": 3}),
    (
        "legendre-fourier K=2 +const",
        {"basis": "legendre-fourier", "order": 2, "model_options": {"constant": True}},
    ),
    (
        "legendre-fourier K=3 +const",
        {"basis": "legendre-fourier", "order": 3, "model_options": {"constant": True}},
    ),
    ("hsh K=2", {"basis": "hsh", "order": 2}),
    ("hsh K=3", {"basis": "hsh", "order": 3}),
    ("ptm", {"basis": "ptm", "coeffs": 6}),
    ("pca 9", {"basis": "pca", "coeffs": 9}),
]


def _held_psnr(path, held) -> float:
    from btfcompress import codec, metrics

    dec = codec.open_compressed(path).decode(held.light_dirs).values
    kw = {"color_space": held.color_space, "bit_depth": held.bit_depth}
    return metrics.psnr_from_mse(
        metrics.mse(metrics.to_stored_scale(held.values, **kw), metrics.to_stored_scale(dec, **kw))
    )


def check_dataset(name: str, btf, workdir: Path) -> dict:
    from btfcompress import autobasis, codec
    from btfcompress.metrics import psnr_from_mse
    from btfcompress.protocol import split_btf

    pairs = split_btf(btf, {"scheme": "stratified", "folds": 5})
    fitted, held = pairs[0]
    out = {"dataset": name, "fitted_lights": fitted.num_lights, "withheld": held.num_lights}
    p = workdir / "auto.btfc"
    cv_mse = held_mse = 0.0
    n_held = 0
    for i, (fit_i, held_i) in enumerate(pairs):
        t0 = time.perf_counter()
        scored_i = autobasis.cross_validate(fit_i)
        if i == 0:
            out["cv_seconds"] = time.perf_counter() - t0
            scored = scored_i
        p.unlink(missing_ok=True)
        rep_i = autobasis.encode_auto(fit_i, p, scored=scored_i)
        held_db_i = _held_psnr(p, held_i)
        cv_mse += 10 ** (-rep_i["auto"]["cv_psnr_db"] / 10) * held_i.num_lights
        held_mse += 10 ** (-held_db_i / 10) * held_i.num_lights
        n_held += held_i.num_lights
        if i == 0:
            rep, held_db = rep_i, held_db_i
    a = rep["auto"]
    cv_all, held_all = psnr_from_mse(cv_mse / n_held), psnr_from_mse(held_mse / n_held)
    out["auto"] = {
        "choice": a["choice"]["label"],
        "runner_up": a["runner_up"]["label"] if a["runner_up"] else None,
        "bytes": rep["bytes"],
        "cv_psnr_db": a["cv_psnr_db"],
        "heldout_psnr_db": held_db,
        "cv_error_fold0_db": a["cv_psnr_db"] - held_db,
        "cv_psnr_all_folds_db": cv_all,
        "heldout_psnr_all_folds_db": held_all,
        "cv_error_db": cv_all - held_all,
        "fitted_psnr_db": rep["psnr_db"],
    }
    p.unlink(missing_ok=True)
    target = rep["psnr_db"] - 1.0
    try:
        trep = autobasis.encode_auto(fitted, p, target_psnr=target, scored=scored)
        out["target"] = {
            "target_psnr_db": target,
            "psnr_db": trep["psnr_db"],
            "met": trep["psnr_db"] >= target,
            "choice": trep["auto"]["choice"]["label"],
            "bytes": trep["bytes"],
        }
        p.unlink()
    except Exception as exc:  # noqa: BLE001 (reported, not hidden)
        out["target"] = {"target_psnr_db": target, "met": False, "error": str(exc)}
    rows = []
    for label, kw in FIXED:
        fp = workdir / "fixed.btfc"
        fp.unlink(missing_ok=True)
        try:
            frep = codec.encode(fitted, fp, quant="u8", quiet=True, **kw)
        except Exception as exc:  # noqa: BLE001
            rows.append({"fixed": label, "error": str(exc).splitlines()[0]})
            continue
        fixed_db = _held_psnr(fp, held)
        ap = workdir / "budget.btfc"
        ap.unlink(missing_ok=True)
        try:
            arep = autobasis.encode_auto(fitted, ap, max_bytes=frep["bytes"], scored=scored)
            auto_db = _held_psnr(ap, held)
            choice, abytes = arep["auto"]["choice"]["label"], arep["bytes"]
        except Exception as exc:  # noqa: BLE001
            auto_db, choice, abytes = None, f"error: {str(exc).splitlines()[0]}", None
        rows.append(
            {
                "fixed": label,
                "bytes": frep["bytes"],
                "fixed_heldout_db": fixed_db,
                "auto_choice": choice,
                "auto_bytes": abytes,
                "auto_heldout_db": auto_db,
                "auto_minus_fixed_db": None if auto_db is None else auto_db - fixed_db,
                "ok": auto_db is not None and auto_db >= fixed_db - 0.3,
            }
        )
    out["equal_bytes"] = rows
    return out


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m eval.auto_check", description=__doc__.splitlines()[0]
    )
    parser.add_argument("--crop", type=int, default=128)
    parser.add_argument("--datasets", default=None, help="comma-separated names (default: all)")
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args(argv)
    from eval.harness import DatasetSpec, load_dataset, shared_datasets

    specs = shared_datasets(crop=args.crop)
    if args.datasets:
        wanted = set(args.datasets.split(","))
        specs = [s for s in specs if s["name"] in wanted]
    results = []
    with tempfile.TemporaryDirectory() as tmp:
        for spec in specs:
            btf, _ = load_dataset(DatasetSpec.from_dict(spec))
            r = check_dataset(spec["name"], btf, Path(tmp))
            results.append(r)
            if not args.json:
                a = r["auto"]
                print(
                    f"{r['dataset']}: auto {a['choice']} cv {a['cv_psnr_db']:.2f} held-out "
                    f"{a['heldout_psnr_db']:.2f} (fold 0); all folds cv "
                    f"{a['cv_psnr_all_folds_db']:.2f} held-out "
                    f"{a['heldout_psnr_all_folds_db']:.2f} "
                    f"(cv error {a['cv_error_db']:+.2f} dB), "
                    f"CV {r['cv_seconds']:.1f} s; target {r['target']['target_psnr_db']:.2f} "
                    f"met={r['target']['met']}",
                    flush=True,
                )
                for row in r["equal_bytes"]:
                    if "error" in row:
                        print(f"   {row['fixed']:28s} error: {row['error']}")
                        continue
                    ad = row["auto_heldout_db"]
                    print(
                        f"   {row['fixed']:28s} {row['bytes']:8d} B held-out "
                        f"{row['fixed_heldout_db']:6.2f} | auto {row['auto_choice']:34s} "
                        + (
                            f"{ad:6.2f} ({row['auto_minus_fixed_db']:+.2f}) ok={row['ok']}"
                            if ad is not None
                            else "-"
                        ),
                        flush=True,
                    )
    summary = {
        "datasets": len(results),
        "equal_bytes_ok": sum(r2["ok"] for r in results for r2 in r["equal_bytes"] if "ok" in r2),
        "equal_bytes_total": sum(1 for r in results for r2 in r["equal_bytes"] if "ok" in r2),
        "cv_within_0.5": sum(abs(r["auto"]["cv_error_db"]) <= 0.5 for r in results),
        "target_met": sum(bool(r["target"]["met"]) for r in results),
    }
    if args.json:
        print(json.dumps({"summary": summary, "results": results}, allow_nan=False))
    else:
        print(json.dumps(summary))
    return 0


if __name__ == "__main__":
    sys.exit(main())
