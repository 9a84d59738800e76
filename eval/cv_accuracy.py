"""Auto's CV estimate against the stratified withheld PSNR:
``python -m eval.cv_accuracy CAPTURE [CAPTURE ...]``.

Each stratified fold of :mod:`btfcompress.core.protocol` (a fifth of the lights,
spanning the dome; ``--folds`` picks which) is in turn withheld;
:func:`btfcompress.strategies.auto.cross_validate` scores the candidates on the other
lights as the default encode scores them (``quant=None``), and the candidates asked for
(``--labels``; by default the one the default chooses on the first fold and the
``--top`` best there) are encoded on them (f32 planes: the model, not the coding) and
decoded at the withheld lights. Prints the default's choice per fold, one line per fold
and candidate, then per capture the figures pooled over the folds (MSE weighted by
lights): ``cv`` (the estimate) against ``held`` (measured), and the worst gap.
``--json FILE`` writes the pooled rows; ``--texels N`` scores on a larger sample than
auto's 2,048 texels (how much of a gap is the sample's).
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path


def _held_mse(fit, held, cand, path: Path) -> float:
    """The withheld MSE (stored scale) of ``cand`` fitted to ``fit``, f32 planes."""
    from btfcompress import codec
    from btfcompress.core.protocol import stored_scale
    from btfcompress.settings import EncodeSettings

    path.unlink(missing_ok=True)
    codec.encode(fit, path, cand.settings(EncodeSettings(quant="f32")), quiet=True)
    dec = codec.open_compressed(path).decode(held.light_dirs).values
    kw = {"color_space": held.color_space, "bit_depth": held.bit_depth}
    diff = stored_scale(dec, **kw).double() - stored_scale(held.values, **kw).double()
    return float(diff.square().mean())


def _picked(cands, labels: list[str] | None, top: int) -> list:
    """The candidates to measure: ``labels``, else the default's choice and the ``top`` best."""
    from btfcompress.strategies import auto as autobasis

    if labels:
        return [c for c in cands if c.label() in labels]
    chosen, _ = autobasis.choose(cands)
    best = sorted(cands, key=lambda c: -autobasis._key(c))[:top]
    return [chosen, *(c for c in best if c is not chosen)]


def measure(
    capture: str, folds: list[int], labels: list[str] | None, top: int, texels: int | None = None
) -> list[dict]:
    """Pooled ``{"capture", "label", "cv_db", "held_db", "gap_db", "folds"}`` rows
    (``texels``: the estimate's sample, default auto's :data:`SAMPLE_TEXELS`)."""
    from btfcompress import io
    from btfcompress.core.protocol import psnr_from_mse, split_btf
    from btfcompress.strategies import auto as autobasis

    texels = texels or autobasis.SAMPLE_TEXELS
    btf = io.open_stack(capture).read()
    acc: dict[str, list] = {}
    pairs = split_btf(btf, {"scheme": "stratified", "folds": 5})
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "x.btfc"
        for fi in folds:
            fit, held = pairs[fi]
            t0 = time.perf_counter()
            cands, _ = autobasis.cross_validate(fit, quant=None, quiet=True, texels=texels)
            print(f"{capture} fold {fi}: cross-validation {time.perf_counter() - t0:.1f} s")
            # the same candidates on every fold: the first fold's picks, by label
            if labels is None:
                labels = [c.label() for c in _picked(cands, None, top)]
            default = autobasis.choose(cands)[0].label()
            print(f"{capture} fold {fi}: the default chooses {default}")
            for c in _picked(cands, labels, top):
                mse = _held_mse(fit, held, c, path)
                a = acc.setdefault(c.label(), [0.0, 0.0, 0, 0])
                n = held.num_lights
                a[0] += 10 ** (-c.cv_psnr_db / 10) * n
                a[1] += mse * n
                a[2] += n
                a[3] += 1
                print(
                    f"{capture} fold {fi} {c.label()}: cv {c.cv_psnr_db:.2f} "
                    f"held {psnr_from_mse(mse):.2f}",
                    flush=True,
                )
    rows = []
    for label, (cv, held, n, k) in acc.items():
        cv_db, held_db = psnr_from_mse(cv / n), psnr_from_mse(held / n)
        rows.append(
            {
                "capture": capture,
                "label": label,
                "cv_db": cv_db,
                "held_db": held_db,
                "gap_db": cv_db - held_db,
                "folds": k,
            }
        )
        gap = f"{cv_db - held_db:+.2f} dB"
        print(f"pooled {capture} {label}: cv {cv_db:.2f} held {held_db:.2f} ({gap})")
    return rows


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m eval.cv_accuracy", description=__doc__)
    parser.add_argument("captures", nargs="+")
    parser.add_argument("--labels", help="comma-separated candidate labels (default: see above)")
    parser.add_argument("--top", type=int, default=3, help="best candidates measured (default 3)")
    parser.add_argument("--folds", default="0,1,2,3,4", help="stratified folds, e.g. 0 or 0,1,2")
    parser.add_argument("--json", help="write the pooled rows to this file")
    parser.add_argument(
        "--texels", type=int, help="texels of the estimate's sample (default auto's, 2048)"
    )
    args = parser.parse_args(argv)
    folds = [int(f) for f in args.folds.split(",")]
    labels = args.labels.split(",") if args.labels else None
    rows = []
    for capture in args.captures:
        rows += measure(capture, folds, labels, args.top, args.texels)
        if args.json:
            Path(args.json).write_text(json.dumps(rows, indent=1))
    for cap in dict.fromkeys(r["capture"] for r in rows):
        mine = [r for r in rows if r["capture"] == cap]
        worst = max(mine, key=lambda r: abs(r["gap_db"]))
        print(f"{cap}: worst gap {worst['gap_db']:+.2f} dB ({worst['label']})")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
