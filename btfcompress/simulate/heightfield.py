"""Hard cast shadows on a height field, by batched ray marching.

A texel at height ``h(x, y)`` is lit by a distant light ``l`` when the ray from
it toward ``l`` clears the surface: for every step ``t`` (in texels, along the
light's horizontal direction) the surface height there stays below
``h + t * l_z / |l_xy|``. Heights are bilinearly interpolated and the texture is
treated as periodic (tileable). Image axes follow :mod:`btfcompress.directions`:
``+x`` = column to the right, ``+y`` = **up**, i.e. toward row 0.

Shading (optional) is Lambertian with normals from central differences:
``value = albedo * max(n . l, 0) * visible``. Without shading the value is the
binary visibility, as in the paper's analysis.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F

from ..btf import BTF
from ..errors import BtfError
from ..progress import progress

__all__ = ["height_normals", "render_heightfield", "shadow_mask"]


def shadow_mask(
    height: torch.Tensor,
    dirs: torch.Tensor,
    *,
    max_steps: int | None = None,
    step: float = 1.0,
    batch: int = 8,
    quiet: bool | None = None,
) -> torch.Tensor:
    """Binary visibility of every texel for every light.

    Parameters
    ----------
    height : (H, W) torch.Tensor
        Heights in texel units.
    dirs : (L, 3) torch.Tensor
        Unit light directions, ``z >= 0``.
    max_steps : int, optional
        March length cap; default: far enough to climb the height range at the
        lowest light, at most ``max(H, W)`` texels.
    step : float
        March step in texels.
    batch : int
        Lights per vectorised batch.

    Returns
    -------
    visible : (L, H, W) torch.Tensor of bool

    >>> flat = torch.zeros(4, 4)
    >>> bool(shadow_mask(flat, torch.tensor([[0.6, 0.0, 0.8]], dtype=torch.float64)).all())
    True
    """
    height = torch.as_tensor(height, dtype=torch.float32)
    if height.ndim != 2:
        raise BtfError(f"height: expected shape (H, W), got {tuple(height.shape)}")
    dirs = torch.as_tensor(dirs, dtype=torch.float64)
    h, w = height.shape
    span = float(height.max() - height.min())
    horiz = torch.linalg.vector_norm(dirs[:, :2], dim=1)
    out = torch.ones(dirs.shape[0], h, w, dtype=torch.bool)
    if span <= 0:
        return out
    # periodic padding by tiling 3 x 3, then one grid_sample per light batch
    tiled = height.repeat(3, 3)[None, None]  # (1, 1, 3H, 3W)
    rows0 = torch.arange(h, dtype=torch.float32)[:, None].expand(h, w) + h
    cols0 = torch.arange(w, dtype=torch.float32)[None, :].expand(h, w) + w
    limit = max(h, w) if max_steps is None else min(max_steps, max(h, w))
    starts = range(0, dirs.shape[0], batch)
    for start in progress(starts, desc="shadows", total=len(starts), quiet=quiet):
        d = dirs[start : start + batch]
        hz = horiz[start : start + batch]
        lit_any = hz > 1e-9
        if not bool(lit_any.any()):
            continue
        # slope = rise per texel of horizontal travel
        slope = (d[:, 2] / hz.clamp(min=1e-9)).to(torch.float32)
        reach = span / max(float(slope[lit_any].min()), 1e-6)
        n_steps = max(1, int(math.ceil(min(reach, float(limit)) / step)))
        t = torch.arange(1, n_steps + 1, dtype=torch.float32) * step  # (S,)
        dcol = (d[:, 0] / hz.clamp(min=1e-9)).to(torch.float32)
        drow = (-d[:, 1] / hz.clamp(min=1e-9)).to(torch.float32)
        rr = rows0[None, None] + drow[:, None, None, None] * t[None, :, None, None]
        cc = cols0[None, None] + dcol[:, None, None, None] * t[None, :, None, None]
        grid = torch.stack([cc / (3 * w - 1), rr / (3 * h - 1)], dim=-1) * 2 - 1
        grid = grid.reshape(d.shape[0], n_steps * h, w, 2)
        ground = F.grid_sample(
            tiled.expand(d.shape[0], 1, 3 * h, 3 * w),
            grid,
            mode="bilinear",
            padding_mode="border",
            align_corners=True,
        )
        ground = ground.reshape(d.shape[0], n_steps, h, w)
        ray = height[None, None] + slope[:, None, None, None] * t[None, :, None, None]
        blocked = (ground > ray + 1e-4).any(dim=1) & lit_any[:, None, None]
        out[start : start + batch] = ~blocked
    return out


def height_normals(height: torch.Tensor) -> torch.Tensor:
    """Unit normals ``(H, W, 3)`` of a periodic height field (central differences).

    ``+y`` is up (toward row 0), so ``dh/dy = -(dh/drow)``.

    >>> height_normals(torch.zeros(3, 3))[1, 1].abs().tolist()
    [0.0, 0.0, 1.0]
    """
    height = torch.as_tensor(height, dtype=torch.float32)
    dhdx = 0.5 * (torch.roll(height, -1, dims=1) - torch.roll(height, 1, dims=1))
    dhdy = -0.5 * (torch.roll(height, -1, dims=0) - torch.roll(height, 1, dims=0))
    n = torch.stack([-dhdx, -dhdy, torch.ones_like(height)], dim=-1)
    return n / torch.linalg.vector_norm(n, dim=-1, keepdim=True)


def render_heightfield(
    height: torch.Tensor,
    dirs: torch.Tensor,
    *,
    albedo: torch.Tensor | None = None,
    shading: bool = True,
    quiet: bool | None = None,
    metadata: dict | None = None,
) -> BTF:
    """Render a height field under each light: a :class:`~btfcompress.btf.BTF`.

    Parameters
    ----------
    height : (H, W) torch.Tensor
        Heights in texel units.
    dirs : (L, 3) torch.Tensor
    albedo : (H, W) or (H, W, C) torch.Tensor, optional
        Default 0.8 everywhere, one channel.
    shading : bool
        Lambertian ``max(n . l, 0)`` factor; False gives binary visibility.

    Returns
    -------
    btf : BTF with values ``(L, H, W, C)`` float32 linear.

    >>> pole = torch.tensor([[0.0, 0.0, 1.0]], dtype=torch.float64)
    >>> b = render_heightfield(torch.zeros(2, 2), pole)
    >>> b.values.flatten().tolist()
    [0.800000011920929, 0.800000011920929, 0.800000011920929, 0.800000011920929]
    """
    height = torch.as_tensor(height, dtype=torch.float32)
    dirs = torch.as_tensor(dirs, dtype=torch.float64)
    if albedo is None:
        albedo = torch.full(height.shape, 0.8)
    albedo = torch.as_tensor(albedo, dtype=torch.float32)
    if albedo.ndim == 2:
        albedo = albedo[..., None]
    if albedo.shape[:2] != height.shape:
        raise BtfError(
            f"albedo: expected shape {tuple(height.shape)} (+ channels), got {tuple(albedo.shape)}"
        )
    vis = shadow_mask(height, dirs, quiet=quiet).to(torch.float32)  # (L, H, W)
    if shading:
        normals = height_normals(height)
        cos = torch.einsum("hwc,lc->lhw", normals, dirs.to(torch.float32)).clamp(min=0)
        vis = vis * cos
    values = (vis[..., None] * albedo[None]).contiguous()
    return BTF(values, dirs, metadata=dict(metadata or {}))
