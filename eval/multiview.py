"""Cross-view against per-view coding of a multi-view BTF: bytes at equal PSNR.

``python -m eval.multiview [--views 16 --size 32 --lights 150 --json] [--auto]``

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

``--auto`` measures multi-view ``basis="auto"`` against held-out lights instead: the
lights of stratified fold 0 (a fifth, spanning the dome) are withheld from every view,
the rest encoded (``compress``, no options), the file decoded at the withheld lights.
Before: the code before [plan] (the light model of ``choose_model``, scored with the u8
estimate, coded at ``--coding-loss`` on the fitted lights); after: the default today
(scored as coded, coded against the CV estimate); and ``--max-bytes`` at 1.5 times the
default's bytes. Bytes, fitted PSNR, held-out PSNR, and the report's estimates.

``--coded`` adds the image-coded planes (the default of both encoders, JPEG XL, the
rate allocated at ``--coding-loss``): the coded multi-view file (every component, the
allocation drops what does not pay) at each order, against the u8 multi-view files
at full rank and against the coded per-view files, each interpolated at its PSNR.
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


def per_view(mv, order: int, tmp: Path, **coding) -> dict:
    from btfcompress.codec import encode

    coding = coding or {"quant": "u8"}
    total, sse = 0, 0.0
    for v in range(mv.num_views):
        r = encode(
            mv.view(v),
            tmp / f"v{v}.btfc",
            basis="legendre-fourier",
            order=order,
            quiet=True,
            **coding,
        )
        total += r["bytes"]
        sse += 10 ** (-r["psnr_db"] / 10)
        (tmp / f"v{v}.btfc").unlink()
    return {"order": order, "bytes": total, "psnr_db": -10 * math.log10(sse / mv.num_views)}


def cross_view(mv, order: int, rank: int | None, tmp: Path, **coding) -> dict:
    from btfcompress.codec.multiview import encode_multiview

    coding = coding or {"quant": "u8"}
    r = encode_multiview(
        mv,
        tmp / "m.btfc",
        basis="legendre-fourier",
        order=order,
        view_rank=rank,
        quiet=True,
        **coding,
    )
    (tmp / "m.btfc").unlink()
    return {
        "order": order,
        "rank": r["view_rank"],
        "bytes": r["bytes"],
        "psnr_db": r["psnr_db"],
        "view_energy": r["view_energy"],
        "components_kept": r.get("components_kept"),
        "seconds": r["encode_seconds"],
    }


def bytes_at(curve: list[dict], psnr: float) -> float | None:
    """Per-view bytes at ``psnr``: linear in log bytes between the two nearest orders."""
    pts = sorted((c["psnr_db"], math.log(c["bytes"])) for c in curve)
    xs = [p for p, _ in pts]
    if not xs[0] <= psnr <= xs[-1]:
        return None
    return float(math.exp(np.interp(psnr, xs, [b for _, b in pts])))


def coded(mv, orders: list[int], loss: float, u8_full: list[dict], tmp: Path) -> dict:
    """Image-coded per-view and multi-view files at each order; bytes at equal PSNR."""
    opts = {"coding_loss": loss}
    pv = [per_view(mv, k, tmp, **opts) for k in orders]
    cv = [cross_view(mv, k, None, tmp, **opts) for k in orders]
    for c in cv:
        for name, curve in (("u8_multiview", u8_full), ("coded_per_view", pv)):
            ref = bytes_at(curve, c["psnr_db"])
            c[f"{name}_bytes_at_equal_psnr"] = None if ref is None else round(ref)
            c[f"saved_vs_{name}"] = None if ref is None else 1 - c["bytes"] / ref
    return {"coding_loss_db": loss, "per_view": pv, "cross_view": cv}


def run(
    views: int,
    size: int,
    lights: int,
    orders: list[int],
    seed: int,
    coding_loss: float | None = None,
) -> dict:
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
    image = None
    if coding_loss is not None:
        with tempfile.TemporaryDirectory() as d:
            image = coded(
                mv, orders, coding_loss, [c for c in cv if c["rank"] == views - 1], Path(d)
            )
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
        "coded": image,
        "seconds": time.perf_counter() - start,
    }


def held_out(mv, fold: int = 0):
    """``(fitted, held)``: ``mv`` at the lights of stratified fold ``fold``'s fitted set,
    and the withheld light indices (the same lights in every view)."""
    import torch

    from btfcompress.core.multiview_btf import MultiViewBTF
    from btfcompress.core.protocol import stratified_folds

    dirs = mv.light_dirs[0]
    if not all(torch.equal(d, dirs) for d in mv.light_dirs):
        raise SystemExit("--auto: needs the same lights in every view")
    fit, held = stratified_folds(dirs.double(), 5)[fold]
    sub = MultiViewBTF(
        mv.values[:, fit].contiguous(), mv.view_dirs, mv.light_dirs[:, fit].contiguous()
    )
    return sub, held


def held_out_psnr(path: Path, mv, held: list[int]) -> float:
    """PSNR of the multi-view file at the withheld lights, over every view (stored scale)."""
    from btfcompress.codec.multiview import open_multiview

    stack = open_multiview(path)
    sse, n = 0.0, 0
    for v in range(mv.num_views):
        d = stack.decode(v, mv.light_dirs[v, held]).values.double()
        sse += float((d - mv.values[v, held].double()).square().sum())
        n += d.numel()
    return -10 * math.log10(sse / n)


def auto_rule(mv, tmp: Path, coding_loss: float = 0.2) -> list[dict]:
    """The rows of ``--auto`` (module docstring)."""
    import btfcompress
    from btfcompress.codec.multiview import choose_model, encode_multiview

    fitted, held = held_out(mv)
    rows = []

    def row(name, path, rep, **extra):
        auto = rep.get("auto") or {}
        rows.append(
            {
                "encode": name,
                "bytes": rep["bytes"],
                "psnr_db": rep["psnr_db"],
                "held_out_psnr_db": held_out_psnr(path, mv, held),
                "choice": (auto.get("choice") or {}).get("label", extra.pop("choice", None)),
                "cv_psnr_db": auto.get("cv_psnr_db", extra.pop("cv_psnr_db", None)),
                "file_cv_estimate_db": auto.get("file_cv_estimate_db"),
                "coding_loss_fitted_db": rep.get("coding_loss_db"),
                "coding_loss_cv_db": auto.get("coding_loss_cv_db"),
                "budget_used": auto.get("budget_used"),
                "seconds": rep["encode_seconds"],
                **extra,
            }
        )

    old = choose_model(fitted)  # the code before: u8-scored, coded on the fitted lights
    path = tmp / "before.btfc"
    rep = encode_multiview(fitted, path, coding_loss=coding_loss, quiet=True, **old["encode"])
    row("before: auto, coded on the fitted lights", path, rep, choice=old["choice"],
        cv_psnr_db=old["cv_psnr_db"])  # fmt: skip
    path = tmp / "after.btfc"
    rep = btfcompress.compress(fitted, path, coding_loss=coding_loss, quiet=True)
    row("after: auto, coded against the CV estimate", path, rep)
    budget = int(1.5 * rep["bytes"])
    path = tmp / "budget.btfc"
    rep = btfcompress.compress(fitted, path, max_bytes=budget, quiet=True)
    row(f"after: --max-bytes {budget:,} (1.5 x)", path, rep)
    return rows


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        prog="python -m eval.multiview", description=__doc__.splitlines()[0]
    )
    p.add_argument("--views", type=int, default=16)
    p.add_argument("--size", type=int, default=32)
    p.add_argument("--lights", type=int, default=150)
    p.add_argument("--orders", default="2,3,4,5,6")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--coded", action="store_true", help="add the image-coded files")
    p.add_argument("--coding-loss", type=float, default=0.2)
    p.add_argument("--auto", action="store_true", help="basis=auto against held-out lights")
    p.add_argument("--json", action="store_true")
    a = p.parse_args(argv)
    if a.auto:
        return _main_auto(a)
    orders = [int(k) for k in a.orders.split(",")]
    doc = run(a.views, a.size, a.lights, orders, a.seed, a.coding_loss if a.coded else None)
    if a.json:
        print(json.dumps(doc, allow_nan=False))
        return 0
    print_tables(doc)
    return 0


def _main_auto(a) -> int:
    """``--auto``: the rows of :func:`auto_rule`, as JSON or a Markdown table."""
    import warnings

    from btfcompress.infra.errors import CodingLossWarning
    from btfcompress.simulate import simulate_views

    mv = simulate_views(
        "gravel", views=a.views, size=a.size, lights=a.lights, seed=a.seed, quiet=True
    )
    with tempfile.TemporaryDirectory() as d, warnings.catch_warnings():
        warnings.simplefilter("ignore", CodingLossWarning)
        rows = auto_rule(mv, Path(d), a.coding_loss)
    if a.json:
        print(json.dumps({"views": a.views, "size": a.size, "lights": a.lights, "rows": rows}))
        return 0

    def num(x, fmt=".2f"):
        return "-" if x is None else format(x, fmt)

    print(f"gravel, {a.views} views x {a.lights} lights (a fifth withheld), {a.size}x{a.size}")
    print(
        "| encode | model | bytes | fitted PSNR | held-out PSNR | CV estimate (model) | "
        "CV estimate (file) | coding loss fitted / CV | budget used |"
    )
    print("|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        used = "-" if r["budget_used"] is None else f"{100 * r['budget_used']:.1f} %"
        print(
            f"| {r['encode']} | {r['choice']} | {r['bytes']:,} | {r['psnr_db']:.2f} | "
            f"{r['held_out_psnr_db']:.2f} | {num(r['cv_psnr_db'])} | "
            f"{num(r['file_cv_estimate_db'])} | {num(r['coding_loss_fitted_db'])} / "
            f"{num(r['coding_loss_cv_db'])} | {used} |"
        )
    return 0


def print_tables(doc: dict) -> None:
    """The Markdown tables of a :func:`run` document."""
    data = doc["data"]
    print(
        f"gravel, {data['views']} views x {data['lights']} lights, "
        f"{data['size']}x{data['size']}, LF u8"
    )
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
    if doc["coded"] is not None:
        _print_coded(doc["coded"])


def _print_coded(doc: dict) -> None:
    def pct(x):
        return "-" if x is None else f"{100 * x:.1f} %"

    def num(x):
        return "-" if x is None else f"{x:,}"

    print(f"\nimage-coded (JPEG XL, coding loss {doc['coding_loss_db']} dB)")
    print("| order | coded per-view bytes | PSNR |")
    print("|---|---|---|")
    for c in doc["per_view"]:
        print(f"| {c['order']} | {c['bytes']:,} | {c['psnr_db']:.2f} |")
    print(
        "\n| order | coded multi-view bytes | PSNR | components kept | u8 multi-view bytes at "
        "that PSNR | saved | coded per-view bytes at that PSNR | saved |"
    )
    print("|---|---|---|---|---|---|---|---|")
    for c in doc["cross_view"]:
        print(
            f"| {c['order']} | {c['bytes']:,} | {c['psnr_db']:.2f} | {c['components_kept']} "
            f"| {num(c['u8_multiview_bytes_at_equal_psnr'])} | {pct(c['saved_vs_u8_multiview'])} "
            f"| {num(c['coded_per_view_bytes_at_equal_psnr'])} "
            f"| {pct(c['saved_vs_coded_per_view'])} |"
        )


if __name__ == "__main__":
    sys.exit(main())
