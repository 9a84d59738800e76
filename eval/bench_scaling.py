"""How encode and decode cost grows with the work: texels, lights, coefficients.

``python -m eval.bench scaling [--full] [--plot docs/scaling.png]``

Three sweeps, each point a fresh process (so peak memory is that point's own):

* texels ``T`` (default 1e4 .. 1e6; ``--full`` to 1e7), 16 lights, 3 channels;
* lights ``L`` (default 12 .. 400; ``--full`` to 1,000), 1e5 texels;
* coefficients per channel ``K`` (legendre-fourier order 0 .. 9: ``(order+1)^2`` =
  1 .. 100), 1e5 texels, 200 lights.

Model: legendre-fourier (analytic, so the encode streams row blocks), ``u8``;
the texel sweep also runs ``pca`` with 9 coefficients, which learns from a
sample held in memory. Input: the synthetic shaded height field of
``bench_stream`` as a float32 ``.btfd`` in a temporary directory. ``encode``:
:func:`btfcompress.codec.encode` (projection, quantisation, coding, and the
PSNR pass); ``decode``: every stored tile at every light through
``CompressedStack.iter_row_blocks``, results dropped (so memory is the
decoder's). Peak memory: ``VmHWM`` reset before each stage (``/proc/self/clear_refs``).

Each curve's exponent is the least-squares slope of log time on log size over
the sweep's points. ``speedup`` is not meaningful here (no baseline): it is the
texel-sweep encode exponent's closeness to linear, ``1 / exponent``.
"""

from __future__ import annotations

import json
import math
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]


def add_arguments(parser) -> None:
    parser.add_argument("--full", action="store_true", help="1e4..1e7 texels, 12..1000 lights")
    parser.add_argument("--plot", default=None, help="write the figure (PNG) here")
    parser.add_argument("--repeats", type=int, default=2, help="best of N per point")
    parser.add_argument("--note", default="", help="a second title line for the figure")


def _sweeps(full: bool) -> dict[str, list[dict]]:
    texels = [1e4, 3e4, 1e5, 3e5, 1e6, 3e6, 1e7] if full else [1e4, 1e5, 1e6]
    lights = [12, 50, 100, 200, 400] + ([1000] if full else [])
    orders = list(range(10)) if full else [0, 2, 4, 6, 9]
    lf = {"basis": "legendre-fourier", "quant": "u8"}
    return {
        "texels": [{**lf, "order": 2, "texels": t, "lights": 16} for t in texels],
        "texels_pca": [
            {"basis": "pca", "coeffs": 9, "quant": "u8", "texels": t, "lights": 16} for t in texels
        ],
        "lights": [{**lf, "order": 2, "texels": 1e5, "lights": n} for n in lights],
        "coeffs": [{**lf, "order": k, "texels": 1e5, "lights": 200} for k in orders],
    }


def _x(sweep: str, point: dict) -> float:
    if sweep.startswith("texels"):
        return point["side"] ** 2
    if sweep == "lights":
        return point["lights"]
    return (point["order"] + 1) ** 2


def measure(point: dict, repeats: int) -> dict:
    """One point, in this process: encode and decode times (best of) and peak RSS."""
    import warnings

    import torch

    from btfcompress.codec import encode, open_compressed
    from btfcompress.io import open_stack
    from eval.bench_stream import _reset_peak, _status, write_synthetic

    side = max(8, int(round(math.sqrt(point["texels"]))))
    model = {k: point[k] for k in ("basis", "order", "coeffs") if k in point}
    enc_t, dec_t, enc_peak, dec_peak, report = [], [], 0.0, 0.0, None
    with tempfile.TemporaryDirectory(prefix="btfc-scaling-") as tmp:
        stack = Path(tmp) / "s.btfd"
        write_synthetic(stack, num_lights=point["lights"], side=side)
        dirs = None
        for _ in range(repeats):
            out = Path(tmp) / "s.btfc"
            out.unlink(missing_ok=True)
            source = open_stack(stack)
            _reset_peak()
            base = _status("VmRSS")
            t = time.perf_counter()
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                report = encode(source, out, quant=point["quant"], quiet=True, **model)
            enc_t.append(time.perf_counter() - t)
            enc_peak = max(enc_peak, _status("VmHWM") - base)
            dirs = source.light_dirs
            stack_c = open_compressed(out)
            _reset_peak()
            base = _status("VmRSS")
            t = time.perf_counter()
            for _y0, _y1, block in stack_c.iter_row_blocks(dirs):
                del block
            dec_t.append(time.perf_counter() - t)
            dec_peak = max(dec_peak, _status("VmHWM") - base)
    return {
        **point,
        "side": side,
        "threads": torch.get_num_threads(),
        "encode_seconds": min(enc_t),
        "decode_seconds": min(dec_t),
        "encode_peak_gb": enc_peak,
        "decode_peak_gb": dec_peak,
        "input_gb": point["lights"] * side * side * 3 * 4 / 1e9,
        "psnr_db": report["psnr_db"],
        "bytes": report["bytes"],
        "num_coeffs": report["num_coeffs"],
    }


def _in_subprocess(point: dict, repeats: int) -> dict:
    code = (
        "import json, sys; from eval.bench_scaling import measure; "
        "print(json.dumps(measure(json.loads(sys.argv[1]), int(sys.argv[2]))))"
    )
    done = subprocess.run(
        [sys.executable, "-c", code, json.dumps(point), str(repeats)],
        cwd=REPO,
        check=True,
        capture_output=True,
        text=True,
    )
    return json.loads(done.stdout.strip().splitlines()[-1])


def slope(x, y) -> float:
    """Least-squares slope of log y on log x."""
    lx, ly = np.log(np.asarray(x, float)), np.log(np.asarray(y, float))
    return float(np.polyfit(lx, ly, 1)[0])


def plot(results: dict, path: str, *, note: str = "") -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import matplotlib.ticker

    panels = [("texels", "texels"), ("lights", "lights"), ("coeffs", "coefficients per channel")]
    fig, axes = plt.subplots(2, 3, figsize=(10.5, 5.6), dpi=80, sharex="col")
    for col, (name, label) in enumerate(panels):
        top, bottom = axes[0, col], axes[1, col]
        series = [(name, "lf")] + ([("texels_pca", "pca 9")] if name == "texels" else [])
        for key, tag in series:
            pts = results[key]["points"]
            x = [_x(key, p) for p in pts]
            fit = results[key]["exponents"]
            top.loglog(
                x,
                [p["encode_seconds"] for p in pts],
                "o-",
                label=f"encode {tag} (x^{fit['encode_seconds']:.2f})",
            )
            top.loglog(
                x,
                [p["decode_seconds"] for p in pts],
                "s--",
                label=f"decode {tag} (x^{fit['decode_seconds']:.2f})",
            )
            bottom.semilogx(
                x, [1e3 * p["encode_peak_gb"] for p in pts], "o-", label=f"encode {tag}"
            )
            bottom.semilogx(
                x, [1e3 * p["decode_peak_gb"] for p in pts], "s--", label=f"decode {tag}"
            )
            if name != "coeffs":
                bottom.semilogx(
                    x,
                    [1e3 * p["input_gb"] for p in pts],
                    ":",
                    color="grey",
                    label="input size" if tag == "lf" else None,
                )
        top.set_title(f"vs {label}")
        top.grid(True, which="both", alpha=0.3)
        bottom.grid(True, which="both", alpha=0.3)
        top.legend(fontsize=7)
        bottom.legend(fontsize=7)
        bottom.set_xlabel(label)
        bottom.xaxis.set_minor_formatter(matplotlib.ticker.NullFormatter())
        if name != "coeffs":
            bottom.set_ylim(
                0, max(1e3 * max(p["encode_peak_gb"] for p in results[name]["points"]), 100) * 1.5
            )
    axes[0, 0].set_ylabel("seconds (best of repeats)")
    axes[1, 0].set_ylabel("peak memory above start (MB)")
    title = "btfcompress encode / decode cost (legendre-fourier, u8; 2 CPUs)"
    fig.suptitle(title + (f"\n{note}" if note else ""), fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=80)
    plt.close(fig)


def run(args) -> dict:
    results = {}
    for name, points in _sweeps(args.full).items():
        measured = [_in_subprocess(p, args.repeats) for p in points]
        x = [_x(name, p) for p in measured]
        results[name] = {
            "points": measured,
            "exponents": {
                k: slope(x, [p[k] for p in measured]) for k in ("encode_seconds", "decode_seconds")
            },
        }
    if args.plot:
        plot(results, args.plot, note=args.note)
    texel_exp = results["texels"]["exponents"]["encode_seconds"]
    return {
        "speedup": 1.0 / texel_exp,
        "speedup_meaning": "1 / (encode-time exponent in texels); 1 = linear",
        "exponents": {k: v["exponents"] for k, v in results.items()},
        "sweeps": results,
        "full": bool(args.full),
        "plot": args.plot,
    }
