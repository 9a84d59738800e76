"""Distributed encoding: a multi-view encode on two local Dask workers against one.

The simulated gravel BTF (``--views`` x ``--lights`` x ``--size``^2, written as a
``.btfm`` in a temporary folder, so workers read it from disk as they would on
a cluster with a shared file system) is encoded with legendre-fourier order 6,
u8, on a ``LocalCluster`` of one worker process and of two (one thread each).
``speedup`` = one worker's time / two workers' time (the best of ``--repeats``,
clusters started before timing). ``identical``: both files are byte-identical
to the single-process encode. Target: speedup >= 1.6 on two idle cores.
"""

from __future__ import annotations

import tempfile
import time
from pathlib import Path


def add_arguments(parser) -> None:
    parser.add_argument("--views", type=int, default=8)
    parser.add_argument("--lights", type=int, default=150)
    parser.add_argument("--size", type=int, default=96)
    parser.add_argument("--repeats", type=int, default=2)


def run(args) -> dict:
    from btfcompress.codec.distributed import dask_mapper
    from btfcompress.codec.multiview import encode_multiview
    from btfcompress.io.multiview import write_btfm
    from btfcompress.simulate import simulate_views

    kw = {
        "basis": "legendre-fourier",
        "order": 6,
        "quant": "u8",
        "view_energy": 0.995,
        "quiet": True,
    }
    with tempfile.TemporaryDirectory() as d:
        tmp = Path(d)
        mv = simulate_views(
            "gravel", views=args.views, size=args.size, lights=args.lights, quiet=True
        )
        src = write_btfm(mv, tmp / "g.btfm")
        del mv
        t = time.perf_counter()
        encode_multiview(src, tmp / "local.btfc", **kw)
        local_s = time.perf_counter() - t
        ref = (tmp / "local.btfc").read_bytes()
        times, same = {}, True
        for n in (1, 2):
            with dask_mapper(workers=n) as mapper:
                encode_multiview(src, tmp / "warm.btfc", mapper=mapper, **kw)  # workers import
                best = float("inf")
                for _ in range(args.repeats):
                    out = tmp / f"w{n}.btfc"
                    t = time.perf_counter()
                    encode_multiview(src, out, mapper=mapper, **kw)
                    best = min(best, time.perf_counter() - t)
                    same = same and out.read_bytes() == ref
                    out.unlink()
            times[n] = best
    return {
        "speedup": times[1] / times[2],
        "identical": same,
        "one_worker_seconds": times[1],
        "two_workers_seconds": times[2],
        "single_process_seconds": local_s,
        "views": args.views,
        "lights": args.lights,
        "size": args.size,
    }
