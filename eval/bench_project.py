"""Projection of a loaded stack vs one ``torch.matmul`` of the same shape.

A 400 x 400 x 3 stack with 151 lights onto legendre-fourier order 6 (49
functions): :func:`btfcompress.codec.project` (one float32 product with the
float64-built fit operator, on the stack as it lies in memory, written into
one reused output buffer as the encoder does for every tile) against
``torch.matmul`` of float32 ``(480000, 151) @ (151, 49)``. ``speedup`` is
matmul time / projection time (best of ``--repeats``); ``speedup_new_buffer``
the same with a new output per call, as the baseline's matmul allocates;
``max_abs_err`` is against the float64 least-squares coefficients.
"""

from __future__ import annotations

import torch

from eval.bench import best_time, lf_setup


def add_arguments(parser) -> None:
    parser.add_argument("--size", type=int, default=400)
    parser.add_argument("--lights", type=int, default=151)
    parser.add_argument("--order", type=int, default=6)
    parser.add_argument("--repeats", type=int, default=7)


def run(args) -> dict:
    from btfcompress.codec import project

    gen, dirs, basis, model = lf_setup(args)
    size, num_lights, k = args.size, args.lights, basis.num_coeffs
    values = torch.rand(num_lights, size, size, 3, generator=gen)
    model.operator(dirs, k)  # built once, outside the timing (as in the codec)
    texels = torch.rand(size * size * 3, num_lights, generator=gen)
    weights = torch.rand(num_lights, k, generator=gen)

    buffer = torch.empty(3 * k * size * size)  # the encoder's per-tile buffer
    t_project = best_time(lambda: project(model, dirs, values, out=buffer), args.repeats)
    t_matmul = best_time(lambda: torch.matmul(texels, weights), args.repeats)
    t_fresh = best_time(lambda: project(model, dirs, values), args.repeats)

    planes = project(model, dirs, values)  # (3K, H, W), a view of (H, W, 3K) memory
    matrix = model.operator(dirs, k).matrix  # (K, L) float64
    ref = torch.matmul(matrix, values.to(torch.float64).reshape(num_lights, -1))
    ref = ref.view(k, size * size, 3).permute(2, 0, 1).reshape(3 * k, size, size)
    max_abs_err = float((planes.to(torch.float64) - ref).abs().max())
    return {
        "shape": {"texels": size * size, "channels": 3, "lights": num_lights, "coeffs": k},
        "project_seconds": t_project,
        "matmul_seconds": t_matmul,
        "speedup": t_matmul / t_project,
        "project_new_buffer_seconds": t_fresh,
        "speedup_new_buffer": t_matmul / t_fresh,
        "target_speedup": 0.5,
        "max_abs_err": max_abs_err,
        "max_abs_coeff": float(ref.abs().max()),
        "repeats": args.repeats,
    }
