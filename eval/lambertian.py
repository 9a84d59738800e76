"""A Lambertian photometric-stereo baseline for the light of withheld photos.

``python -m eval.lambertian -o DIR [--captures NAME ...] [--crop 128] [--sample stride]``

The same folds, captures and texels as :mod:`eval.inverse`, but no compressed
file: per texel, a pseudo-normal ``b`` (albedo times normal) is fitted to that
fold's **fitted photos** themselves (grey, linear) by least squares
``I_i = b . l_i`` over the lights between the texel's :data:`TRIM` quantiles
(its shadows and highlights left out, :func:`pseudo_normals`); then each withheld
photo's light is the linear least squares ``I ~ b . l`` over its lit texels,
iterated with the texels whose residual exceeds :data:`CLIP` robust standard
deviations left out (:func:`lambertian_light`). The raw fitted photos are what
any file's model approximates, so this is the best a Lambertian estimate fitted
"on the file's model at its fitted lights" could do. Writes ``DIR/lambertian.md``
and ``DIR/lambertian.json`` and prints the pooled median.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import torch

from btfcompress.core.protocol import stratified_folds
from btfcompress.infra.atomic import atomic_file
from btfcompress.io import read
from btfcompress.lighting.inverse import angular_error_deg
from eval.inverse import CAPTURES, FOLDS, _crop, _quantile
from eval.paths import shared_data_dir

#: Per texel, the lights between these quantiles of its values fit its pseudo-normal.
TRIM = (0.25, 0.90)
#: Residuals beyond this many robust standard deviations leave the light's fit.
CLIP = 2.5
#: Rounds of the light's fit (the first over every lit texel).
ROUNDS = 5
#: A photo's samples below this fraction of its maximum count as shadowed.
DARK = 0.02


def pseudo_normals(values, dirs, trim=TRIM) -> torch.Tensor:
    """Per-texel ``b`` ``(T, 3)`` with ``values[i, t] ~ b[t] . dirs[i]`` (float64).

    ``values`` ``(N, T)`` linear, ``dirs`` ``(N, 3)`` unit lights; each texel's fit uses
    its lights whose value lies within its ``trim`` quantiles (inclusive).
    """
    v = torch.as_tensor(values).to(torch.float64)
    d = torch.as_tensor(dirs).to(torch.float64)
    lo, hi = v.quantile(trim[0], dim=0), v.quantile(trim[1], dim=0)
    w = ((v >= lo) & (v <= hi)).to(torch.float64)  # (N, T)
    gram = torch.einsum("nt,ni,nj->tij", w, d, d) + 1e-12 * torch.eye(3, dtype=torch.float64)
    rhs = torch.einsum("nt,ni,nt->ti", w, d, v)
    return torch.linalg.solve(gram, rhs[..., None])[..., 0]


def lambertian_light(b, photo, *, rounds: int = ROUNDS, clip: float = CLIP) -> torch.Tensor:
    """The unit light ``(3,)`` of a grey linear ``photo`` ``(T,)`` from pseudo-normals ``b``.

    Least squares ``photo ~ b . l`` over the lit texels (above :data:`DARK` of the
    maximum), then ``rounds - 1`` refits over the texels lit by the current ``l``
    (``b . l > 0``) whose residual is within ``clip`` robust standard deviations
    (``1.4826 median |r|``).
    """
    b = torch.as_tensor(b).to(torch.float64)
    p = torch.as_tensor(photo).to(torch.float64)
    lit = p > DARK * float(p.max())
    keep = lit
    light = torch.zeros(3, dtype=torch.float64)
    for _ in range(max(1, rounds)):
        light = torch.linalg.lstsq(b[keep], p[keep][:, None]).solution[:, 0]
        pred = b @ light
        r = p - pred
        s = 1.4826 * float(r[keep].abs().median())
        nxt = lit & (pred > 0) & (r.abs() <= clip * max(s, 1e-300))
        if int(nxt.sum()) < 3:
            break
        keep = nxt
    return light / light.norm().clamp(min=1e-300)


def run_capture(label: str, *, crop: int, sample: str, folds: int = FOLDS) -> dict:
    """Every withheld photo's Lambertian estimate and error for one capture."""
    btf, box = _crop(read(shared_data_dir() / CAPTURES[label]), crop, sample)
    grey = btf.values.to(torch.float64).mean(-1).reshape(btf.num_lights, -1)
    dirs = btf.light_dirs.to(torch.float64)
    dirs = dirs / dirs.norm(dim=1, keepdim=True)
    rows = []
    for f, (fit_idx, held_idx) in enumerate(stratified_folds(btf.light_dirs, folds)):
        fi = torch.as_tensor(fit_idx)
        b = pseudo_normals(grey[fi], dirs[fi])
        for i in held_idx:
            w = lambertian_light(b, grey[i])
            err = float(angular_error_deg(w, dirs[i]))
            rows.append({"light": int(i), "fold": f, "direction": w.tolist(), "error_deg": err})
    return {"capture": label, "crop": list(box), "sample": sample, "rows": rows}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(
        prog="python -m eval.lambertian", description=__doc__.split("\n")[0]
    )
    ap.add_argument("-o", "--output", required=True, type=Path)
    ap.add_argument("--captures", nargs="*", default=list(CAPTURES), choices=list(CAPTURES))
    ap.add_argument("--crop", type=int, default=128, help="as eval.inverse --crop")
    ap.add_argument("--sample", default="stride", choices=["crop", "stride"])
    ap.add_argument("--threads", type=int, default=1)
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)
    args.output.mkdir(parents=True, exist_ok=True)
    results = [run_capture(c, crop=args.crop, sample=args.sample) for c in args.captures]
    lines = [
        "# Lambertian photometric stereo on the fitted photos (eval.lambertian)",
        "",
        f"Command: `python -m eval.lambertian -o DIR --crop {args.crop} --sample "
        f"{args.sample}`. Stratified {FOLDS}-fold over the lights, as eval.inverse.",
        "",
        "| capture | photos | median (deg) | 95th pct (deg) | <= 2 deg |",
        "|---|---|---|---|---|",
    ]
    pooled = []
    for res in results:
        errs = [r["error_deg"] for r in res["rows"]]
        pooled += errs
        lines.append(
            f"| {res['capture']} | {len(errs)} | {_quantile(errs, 0.5):.2f} | "
            f"{_quantile(errs, 0.95):.2f} | {sum(e <= 2 for e in errs)} |"
        )
        print(f"{res['capture']:20s} median {_quantile(errs, 0.5):.2f} deg", flush=True)
    lines.append(
        f"| all | {len(pooled)} | {_quantile(pooled, 0.5):.2f} | {_quantile(pooled, 0.95):.2f} "
        f"| {sum(e <= 2 for e in pooled)} |"
    )
    with atomic_file(args.output / "lambertian.json") as tmp:
        Path(tmp).write_text(json.dumps(results))
    with atomic_file(args.output / "lambertian.md") as tmp:
        Path(tmp).write_text("\n".join(lines) + "\n")
    print(f"OVERALL lambertian: median {_quantile(pooled, 0.5):.2f} deg over {len(pooled)} photos")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
