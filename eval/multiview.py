"""Cross-view against per-view coding of a multi-view BTF: bytes at equal PSNR.

``python -m eval.multiview [--views 16 --size 32 --lights 150 --json]``

The simulated gravel BTF (``btfcompress simulate gravel --views N``: views on
whole degrees up to 75 degrees from the normal, Fibonacci lights) is coded two
ways, legendre-fourier at several orders, u8:

* **per view**: ``codec.encode`` of every view on its own; bytes = the sum of
  the ``.btfc`` files, PSNR over every (view, light) pair;
* **cross view**: ``codec.multiview.encode_multiview``, one file, at several
  cross-view PCA ranks.

Each cross-view point's bytes are compared with the per-view bytes at the same
PSNR, interpolated on the per-view (log bytes, PSNR) curve over the orders
(points outside the per-view curve's PSNR range are not compared). PSNR on the
stored scale (linear float input: peak 1.0), every view, light, texel and channel.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import tempfile
import time
from pathlib import Path

import numpy as np


def per_view(mv, order: int, tmp: Path) -> dict:
    from btfcompress.codec import encode

    total, sse = 0, 0.0
    for v in range(mv.num_views):
        r = encode(
            mv.view(v),
            tmp / f"v{v}.btfc",
            basis="legendre-fourier",
            order=order,
            quant="u8",
            quiet=True,
        )
        total += r["bytes"]
        sse += 10 ** (-r["psnr_db"] / 10)
        (tmp / f"v{v}.btfc").unlink()
    return {"order": order, "bytes": total, "psnr_db": -10 * math.log10(sse / mv.num_views)}


def cross_view(mv, order: int, rank: int, tmp: Path) -> dict:
    from btfcompress.codec.multiview import encode_multiview

    r = encode_multiview(
        mv,
        tmp / "m.btfc",
        basis="legendre-fourier",
        order=order,
        quant="u8",
        view_rank=rank,
        quiet=True,
    )
    (tmp / "m.btfc").unlink()
    return {
        "order": order,
        "rank": rank,
        "bytes": r["bytes"],
        "psnr_db": r["psnr_db"],
        "view_energy": r["view_energy"],
    }


def bytes_at(curve: list[dict], psnr: float) -> float | None:
    """Per-view bytes at ``psnr``: linear in log bytes between the two nearest orders."""
    pts = sorted((c["psnr_db"], math.log(c["bytes"])) for c in curve)
    xs = [p for p, _ in pts]
    if not xs[0] <= psnr <= xs[-1]:
        return None
    return float(math.exp(np.interp(psnr, xs, [b for _, b in pts])))


def run(views: int, size: int, lights: int, orders: list[int], seed: int) -> dict:
    from btfcompress.simulate import simulate_views

    start = time.perf_counter()
    mv = simulate_views("gravel", views=views, size=size, lights=lights, seed=seed, quiet=True)
    ranks = sorted({views - 1, max(1, views // 2), max(1, views // 4), max(1, views // 8)})
    with tempfile.TemporaryDirectory() as d:
        tmp = Path(d)
        pv = [per_view(mv, k, tmp) for k in orders]
        cv = [cross_view(mv, k, r, tmp) for k in orders for r in ranks]
    for c in cv:
        ref = bytes_at(pv, c["psnr_db"])
        c["per_view_bytes_at_equal_psnr"] = None if ref is None else round(ref)
        c["saved"] = None if ref is None else 1 - c["bytes"] / ref
    compared = [c for c in cv if c["saved"] is not None]
    best = max(compared, key=lambda c: c["saved"]) if compared else None
    return {
        "data": {
            "kind": "gravel",
            "views": views,
            "lights": lights,
            "size": size,
            "seed": seed,
            "raw_bytes": mv.raw_bytes(),
        },
        "basis": "legendre-fourier",
        "quant": "u8",
        "per_view": pv,
        "cross_view": cv,
        "best": best,
        "seconds": time.perf_counter() - start,
    }


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        prog="python -m eval.multiview", description=__doc__.splitlines()[0]
    )
    p.add_argument("--views", type=int, default=16)
    p.add_argument("--size", type=int, default=32)
    p.add_argument("--lights", type=int, default=150)
    p.add_argument("--orders", default="2,3,4,5,6")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--json", action="store_true")
    a = p.parse_args(argv)
    doc = run(a.views, a.size, a.lights, [int(k) for k in a.orders.split(",")], a.seed)
    if a.json:
        print(json.dumps(doc, allow_nan=False))
        return 0
    print(f"gravel, {a.views} views x {a.lights} lights, {a.size}x{a.size}, LF u8")
    print("| order | per-view bytes | per-view PSNR |")
    print("|---|---|---|")
    for c in doc["per_view"]:
        print(f"| {c['order']} | {c['bytes']:,} | {c['psnr_db']:.2f} |")
    print("\n| order | rank | cross-view bytes | PSNR | per-view bytes at that PSNR | saved |")
    print("|---|---|---|---|---|---|")
    for c in doc["cross_view"]:
        ref = c["per_view_bytes_at_equal_psnr"]
        saved = "-" if c["saved"] is None else f"{100 * c['saved']:.1f} %"
        ref_s = "-" if ref is None else f"{ref:,}"
        print(
            f"| {c['order']} | {c['rank']} | {c['bytes']:,} | {c['psnr_db']:.2f} | {ref_s} "
            f"| {saved} |"
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
