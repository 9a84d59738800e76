"""Distributed encoding: two local Dask workers against one, timed in alternation.

``--kind multiview`` (default): the simulated gravel BTF (``--views`` x
``--lights`` x ``--size``^2, written as a ``.btfm`` in a temporary folder, so
workers read it from disk as they would on a cluster with a shared file
system), encoded with legendre-fourier order 6, u8. ``--kind single``: one view
of it (``--single-size``^2 texels) encoded to the default image-coded planes
(legendre-fourier order 6), whose plane measurement goes to the workers.

Both clusters (one worker process, two; one thread each) are started and
warmed before timing; the one- and two-worker encodes then run in alternation
(``--repeats`` pairs), so a change of the machine's load hits both alike.
``speedup`` = one worker's best time / two workers' best time;
``speedup_median`` the same with medians. ``identical``: every file is
byte-identical to the single-process encode. ``load_average``: the 1-minute
load average before and after. Target: speedup >= 1.6 on two idle cores.
"""

from __future__ import annotations

import os
import statistics
import tempfile
import time
from pathlib import Path


def add_arguments(parser) -> None:
    parser.add_argument("--kind", choices=("multiview", "single"), default="multiview")
    parser.add_argument("--views", type=int, default=16)
    parser.add_argument("--lights", type=int, default=150)
    parser.add_argument("--size", type=int, default=128)
    parser.add_argument("--single-size", type=int, default=128)
    parser.add_argument("--repeats", type=int, default=3)


def _job(args, tmp: Path):
    """``(encode(out, mapper) -> None, label)`` for the chosen kind."""
    from btfcompress.simulate import simulate_views

    if args.kind == "multiview":
        from btfcompress.codec.multiview import encode_multiview
        from btfcompress.io.multiview import write_btfm

        mv = simulate_views(
            "gravel", views=args.views, size=args.size, lights=args.lights, quiet=True
        )
        src = write_btfm(mv, tmp / "g.btfm")
        kw = {"basis": "legendre-fourier", "order": 6, "quant": "u8", "view_energy": 0.995}
        shape = {"views": args.views, "lights": args.lights, "size": args.size}

        def run(out, mapper):
            encode_multiview(src, out, mapper=mapper, quiet=True, **kw)

        return run, shape
    from btfcompress.codec import encode
    from btfcompress.io import open_stack, write_native

    mv = simulate_views("gravel", views=1, size=args.single_size, lights=args.lights, quiet=True)
    write_native(mv.view(0), tmp / "s.btfd")
    src = open_stack(tmp / "s.btfd")
    shape = {"views": 1, "lights": args.lights, "size": args.single_size}

    def run(out, mapper):
        encode(src, out, basis="legendre-fourier", order=6, quiet=True, mapper=mapper)

    return run, shape


def _timed(fn) -> float:
    t = time.perf_counter()
    fn()
    return time.perf_counter() - t


def run(args) -> dict:
    import contextlib

    from btfcompress.codec.distributed import dask_mapper

    load_before = os.getloadavg()[0]
    with tempfile.TemporaryDirectory() as d, contextlib.ExitStack() as stack:
        tmp = Path(d)
        encode, shape = _job(args, tmp)
        local_s = _timed(lambda: encode(tmp / "local.btfc", None))
        ref = (tmp / "local.btfc").read_bytes()
        mappers = {n: stack.enter_context(dask_mapper(workers=n)) for n in (1, 2)}
        for mapper in mappers.values():  # workers import and warm up
            encode(tmp / "warm.btfc", mapper)
        times: dict[int, list[float]] = {1: [], 2: []}
        same = True
        for _ in range(args.repeats):
            for n, mapper in mappers.items():
                out = tmp / f"w{n}.btfc"
                times[n].append(_timed(lambda m=mapper, o=out: encode(o, m)))
                same = same and out.read_bytes() == ref
                out.unlink()
    best = {n: min(t) for n, t in times.items()}
    med = {n: statistics.median(t) for n, t in times.items()}
    return {
        "kind": args.kind,
        "speedup": best[1] / best[2],
        "speedup_median": med[1] / med[2],
        "identical": same,
        "one_worker_seconds": best[1],
        "two_workers_seconds": best[2],
        "one_worker_all": times[1],
        "two_workers_all": times[2],
        "single_process_seconds": local_s,
        "load_average": [load_before, os.getloadavg()[0]],
        **shape,
    }
