"""Top-256 singular values of the paper's V-groove ensemble: block Lanczos vs numpy SVD.

The matrix: ``grooves x points`` rows (default 1,000 x 40), the paper's 6,840
light directions as columns, each scaled by sqrt(solid angle). Both methods see
the same float32 matrix (numpy's SVD gets it in float64, as LAPACK would be used
for an accurate reference). ``max_rel_err`` is over the top ``--top`` values.
Run: ``python -m eval.bench spectrum --json`` (slow by design: the full numpy
SVD takes minutes); ``--grooves 100`` for a quick run.
"""

from __future__ import annotations

import time

import numpy as np


def add_arguments(parser) -> None:
    parser.add_argument("--grooves", type=int, default=1000)
    parser.add_argument("--points", type=int, default=40)
    parser.add_argument("--top", type=int, default=256)
    parser.add_argument("--repeats", type=int, default=3, help="repeats of the fast path (best)")
    parser.add_argument("--seed", type=int, default=0)


def run(args) -> dict:
    import torch

    from btfcompress.directions import paper_grid, paper_grid_weights
    from btfcompress.simulate import groove_parameters, vgroove_visibility
    from btfcompress.spectrum import block_lanczos

    orientation, tilt = groove_parameters(args.grooves, seed=args.seed)
    vis = vgroove_visibility(orientation, tilt, paper_grid(), points=args.points)
    matrix = vis * paper_grid_weights().sqrt().to(torch.float32)[None, :]

    ours_times = []
    for _ in range(max(1, args.repeats)):
        t0 = time.perf_counter()
        sigma, _ = block_lanczos(matrix, args.top)
        ours_times.append(time.perf_counter() - t0)
    ours = float(min(ours_times))

    dense = matrix.numpy().astype(np.float64)
    t0 = time.perf_counter()
    reference = np.linalg.svd(dense, full_matrices=False, compute_uv=False)[: args.top]
    numpy_time = time.perf_counter() - t0

    rel = np.abs(sigma.numpy() - reference) / reference
    return {
        "speedup": numpy_time / ours,
        "max_rel_err": float(rel.max()),
        "ours_seconds": ours,
        "ours_seconds_all": ours_times,
        "numpy_seconds": numpy_time,
        "numpy_call": "numpy.linalg.svd(A, full_matrices=False, compute_uv=False), float64",
        "shape": list(matrix.shape),
        "top": args.top,
        "grooves": args.grooves,
        "points": args.points,
    }
