"""Simulated light stacks: the paper's V-grooves and height-field textures.

Everything here is deterministic for a given ``seed``.

>>> from btfcompress.simulate import simulate_surface
>>> b = simulate_surface("flat", size=8, lights=20, seed=0)
>>> tuple(b.values.shape)
(20, 8, 8, 3)
"""

from __future__ import annotations

import torch

from ..btf import BTF
from ..directions import fibonacci_hemisphere, paper_grid
from ..errors import BtfError
from .ensemble import groove_parameters, vgroove_btf, vgroove_visibility
from .heightfield import render_heightfield, shadow_mask
from .surfaces import SURFACES, surface_height_albedo

__all__ = [
    "DEFAULT_FIBONACCI_LIGHTS",
    "KINDS",
    "SURFACES",
    "groove_parameters",
    "light_set",
    "render_heightfield",
    "shadow_mask",
    "simulate",
    "simulate_surface",
    "surface_height_albedo",
    "vgroove_btf",
    "vgroove_visibility",
]

#: Light count of ``lights="fibonacci"``.
DEFAULT_FIBONACCI_LIGHTS = 150

#: What :func:`simulate` makes.
KINDS = ("vgroove3d",) + SURFACES


def light_set(lights: str | int = "fibonacci") -> torch.Tensor:
    """Light directions by name: ``"paper"`` (6,840), ``"fibonacci"`` (150) or a count.

    >>> light_set("paper").shape, light_set(12).shape, light_set("30").shape
    (torch.Size([6840, 3]), torch.Size([12, 3]), torch.Size([30, 3]))
    """
    if isinstance(lights, str):
        if lights == "paper":
            return paper_grid()
        if lights == "fibonacci":
            return fibonacci_hemisphere(DEFAULT_FIBONACCI_LIGHTS)
        try:
            lights = int(lights)
        except ValueError:
            raise BtfError(
                f"lights: expected 'paper', 'fibonacci' or a number, got {lights!r}"
            ) from None
    if int(lights) < 1:
        raise BtfError(f"lights: expected a positive count, got {lights}")
    return fibonacci_hemisphere(int(lights))


def simulate_surface(
    kind: str,
    *,
    size: int = 64,
    lights: str | int = "fibonacci",
    seed: int = 0,
    shading: bool = True,
    quiet: bool | None = None,
) -> BTF:
    """Render one of :data:`SURFACES` with hard cast shadows (and Lambertian shading).

    Returns
    -------
    btf : BTF, values ``(L, size, size, 3)`` float32 linear, lights as asked.
    """
    dirs = light_set(lights)
    height, albedo = surface_height_albedo(kind, size=size, seed=seed)
    meta = {
        "simulated": kind,
        "seed": int(seed),
        "size": int(size),
        "shading": bool(shading),
        "height_range": [float(height.min()), float(height.max())],
    }
    return render_heightfield(
        height, dirs, albedo=albedo, shading=shading, quiet=quiet, metadata=meta
    )


def simulate(
    kind: str,
    *,
    size: int = 64,
    lights: str | int | None = None,
    seed: int = 0,
    grooves: int = 1000,
    points: int = 40,
    quiet: bool | None = None,
) -> BTF:
    """Any of :data:`KINDS`. ``vgroove3d`` defaults to the paper grid, textures to Fibonacci.

    ``vgroove3d`` layout: ``H`` = grooves, ``W`` = points per groove, ``C`` = 1.
    """
    if kind == "vgroove3d":
        return vgroove_btf(
            light_set("paper" if lights is None else lights),
            grooves=grooves,
            points=points,
            seed=seed,
        )
    if kind not in SURFACES:
        raise BtfError(f"kind: expected one of {', '.join(KINDS)}, got {kind!r}")
    return simulate_surface(
        kind, size=size, lights="fibonacci" if lights is None else lights, seed=seed, quiet=quiet
    )
