"""Simulated light stacks: the paper's V-grooves and height-field textures.

Everything here is deterministic for a given ``seed``.

>>> from btfcompress.simulate import simulate_surface
>>> b = simulate_surface("flat", size=8, lights=20, seed=0)
>>> tuple(b.values.shape)
(20, 8, 8, 3)
"""

from __future__ import annotations

import torch

from ..core.btf import BTF
from ..core.directions import fibonacci_hemisphere, paper_grid
from ..infra.errors import BtfError
from .ensemble import groove_parameters, vgroove_btf, vgroove_visibility
from .heightfield import render_heightfield, render_heightfield_views, shadow_mask
from .surfaces import SURFACES, surface_height_albedo

__all__ = [
    "DEFAULT_FIBONACCI_LIGHTS",
    "KINDS",
    "SURFACES",
    "groove_parameters",
    "light_set",
    "render_heightfield",
    "render_heightfield_views",
    "shadow_mask",
    "simulate",
    "simulate_surface",
    "simulate_views",
    "surface_height_albedo",
    "view_set",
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


def _surface_meta(kind: str, seed, size, shading, height: torch.Tensor) -> dict:
    """The metadata of a simulated surface's BTF (one view or many)."""
    return {
        "simulated": kind,
        "seed": int(seed),
        "size": int(size),
        "shading": bool(shading),
        "height_range": [float(height.min()), float(height.max())],
    }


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
    meta = _surface_meta(kind, seed, size, shading, height)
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


def view_set(n: int, *, max_theta_deg: float = 75.0) -> torch.Tensor:
    """``n`` view directions up to ``max_theta_deg`` from the normal, on whole degrees.

    A Fibonacci lattice on the spherical cap (equal area in ``z``, golden-angle
    azimuths), each direction rounded to whole degrees of theta and phi (UBO2003
    names hold integers). ``n = 1`` is the nadir view.

    >>> v = view_set(7)
    >>> v.shape, bool((v[:, 2] >= 0.25).all()), view_set(1).tolist()
    (torch.Size([7, 3]), True, [[0.0, 0.0, 1.0]])
    """
    import math

    from ..core.directions import angles_to_dirs

    if n < 1:
        raise BtfError(f"views: expected a positive count, got {n}")
    if n == 1:
        return torch.tensor([[0.0, 0.0, 1.0]], dtype=torch.float64)
    i = torch.arange(n, dtype=torch.float64)
    zmin = math.cos(math.radians(max_theta_deg))
    z = 1.0 - (i + 0.5) / n * (1.0 - zmin)
    theta = torch.round(torch.rad2deg(torch.acos(z)))
    golden = 180.0 * (3.0 - math.sqrt(5.0))
    phi = torch.round(torch.remainder(i * golden, 360.0)) % 360
    phi = torch.where(theta == 0, torch.zeros_like(phi), phi)
    pairs = {(int(t), int(p)) for t, p in zip(theta, phi)}
    if len(pairs) < n:
        raise BtfError(f"views: {n} directions do not fit on whole degrees; ask for fewer")
    return angles_to_dirs(torch.deg2rad(theta), torch.deg2rad(phi))


def simulate_views(
    kind: str,
    *,
    views: int | torch.Tensor = 9,
    size: int = 64,
    lights: str | int | torch.Tensor = "fibonacci",
    seed: int = 0,
    shading: bool = True,
    quiet: bool | None = None,
):
    """A multi-view BTF of one of :data:`SURFACES`: every view under every light.

    ``views`` is a count (:func:`view_set`) or ``(V, 3)`` directions; ``lights``
    as in :func:`light_set`, or ``(L, 3)`` directions. Returns a
    :class:`~btfcompress.core.multiview_btf.MultiViewBTF` ``(V, L, size, size, 3)``.

    >>> m = simulate_views("flat", views=3, size=8, lights=5)
    >>> tuple(m.values.shape)
    (3, 5, 8, 8, 3)
    """
    if kind not in SURFACES:
        raise BtfError(f"kind: expected one of {', '.join(SURFACES)} for views, got {kind!r}")
    vdirs = view_set(int(views)) if isinstance(views, int) else torch.as_tensor(views)
    ldirs = lights if torch.is_tensor(lights) else light_set(lights)
    height, albedo = surface_height_albedo(kind, size=size, seed=seed)
    meta = _surface_meta(kind, seed, size, shading, height)
    return render_heightfield_views(
        height, vdirs, ldirs, albedo=albedo, shading=shading, quiet=quiet, metadata=meta
    )
