"""Hard cast shadows on a height field, by batched ray marching.

A texel at height ``h(x, y)`` is lit by a distant light ``l`` when the ray from
it toward ``l`` clears the surface: for every step ``t`` (in texels, along the
light's horizontal direction) the surface height there stays below
``h + t * l_z / |l_xy|``. Heights are bilinearly interpolated and the texture is
treated as periodic (tileable). Image axes follow :mod:`btfcompress.core.directions`:
``+x`` = column to the right, ``+y`` = **up**, i.e. toward row 0.

Shading (optional) is Lambertian with normals from central differences:
``value = albedo * max(n . l, 0) * visible``. Without shading the value is the
binary visibility, as in the paper's analysis.

Any view (:func:`render_heightfield_views`): an orthographic camera looking
along ``-v``, its image rectified onto the reference plane ``z = 0``. Pixel
``(x, y)`` shows the first surface point its ray meets coming from the camera
(:func:`surface_hits`): masking by the height field, and parallax, since a point
at height ``h`` appears displaced by ``h tan(theta_v)`` against the view's
azimuth. That point is then shaded and shadowed as above (:func:`visible_from`
marches toward each light from the point itself). The nadir view is
:func:`render_heightfield`.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F

from ..core.btf import BTF
from ..infra.errors import BtfError
from ..infra.progress import progress

__all__ = [
    "height_normals",
    "render_heightfield",
    "render_heightfield_views",
    "sample_periodic",
    "shadow_mask",
    "surface_hits",
    "visible_from",
]


def _marches(dirs: torch.Tensor, span: float, limit, step: float, batch: int, quiet):
    """The light batches of a shadow march: per batch with some light above the horizon,
    ``(start, d, lit_any, slope, t, dcol, drow)``: its directions, which are not at the
    zenith, the rise per texel of horizontal travel, the march positions ``t`` ``(S,)``
    (far enough to climb ``span`` at the lowest light, at most ``limit`` texels) and the
    column and row steps per texel of travel."""
    horiz = torch.linalg.vector_norm(dirs[:, :2], dim=1)
    starts = range(0, dirs.shape[0], batch)
    for start in progress(starts, desc="shadows", total=len(starts), quiet=quiet):
        d = dirs[start : start + batch]
        hz = horiz[start : start + batch]
        lit_any = hz > 1e-9
        if not bool(lit_any.any()):
            continue
        slope = (d[:, 2] / hz.clamp(min=1e-9)).to(torch.float32)
        reach = span / max(float(slope[lit_any].min()), 1e-6)
        n_steps = max(1, int(math.ceil(min(reach, float(limit)) / step)))
        t = torch.arange(1, n_steps + 1, dtype=torch.float32) * step  # (S,)
        dcol = (d[:, 0] / hz.clamp(min=1e-9)).to(torch.float32)
        drow = (-d[:, 1] / hz.clamp(min=1e-9)).to(torch.float32)
        yield start, d, lit_any, slope, t, dcol, drow


def _albedo(albedo, height: torch.Tensor) -> torch.Tensor:
    """``albedo`` ``(H, W, C)`` float32 for ``height`` ``(H, W)`` (default: 0.8 grey)."""
    if albedo is None:
        albedo = torch.full(height.shape, 0.8)
    albedo = torch.as_tensor(albedo, dtype=torch.float32)
    if albedo.ndim == 2:
        albedo = albedo[..., None]
    if albedo.shape[:2] != height.shape:
        raise BtfError(
            f"albedo: expected shape {tuple(height.shape)} (+ channels), got {tuple(albedo.shape)}"
        )
    return albedo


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
    out = torch.ones(dirs.shape[0], h, w, dtype=torch.bool)
    if span <= 0:
        return out
    # periodic padding by tiling 3 x 3, then one grid_sample per light batch
    tiled = height.repeat(3, 3)[None, None]  # (1, 1, 3H, 3W)
    rows0 = torch.arange(h, dtype=torch.float32)[:, None].expand(h, w) + h
    cols0 = torch.arange(w, dtype=torch.float32)[None, :].expand(h, w) + w
    limit = max(h, w) if max_steps is None else min(max_steps, max(h, w))
    for start, d, lit_any, slope, t, dcol, drow in _marches(dirs, span, limit, step, batch, quiet):
        n_steps = t.shape[0]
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
    """Render a height field under each light: a :class:`~btfcompress.core.btf.BTF`.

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
    albedo = _albedo(albedo, height)
    vis = shadow_mask(height, dirs, quiet=quiet).to(torch.float32)  # (L, H, W)
    if shading:
        normals = height_normals(height)
        cos = torch.einsum("hwc,lc->lhw", normals, dirs.to(torch.float32)).clamp(min=0)
        vis = vis * cos
    values = (vis[..., None] * albedo[None]).contiguous()
    return BTF(values, dirs, metadata=dict(metadata or {}))


def sample_periodic(field: torch.Tensor, rows: torch.Tensor, cols: torch.Tensor) -> torch.Tensor:
    """Bilinear samples of a periodic ``(H, W)`` or ``(H, W, C)`` field at fractional positions.

    >>> f = torch.tensor([[0.0, 1.0], [2.0, 3.0]])
    >>> sample_periodic(f, torch.tensor([0.5, 0.0]), torch.tensor([0.5, 1.5])).tolist()
    [1.5, 0.5]
    """
    h, w = field.shape[:2]
    r0 = torch.floor(rows)
    c0 = torch.floor(cols)
    fr = (rows - r0).to(field.dtype)
    fc = (cols - c0).to(field.dtype)
    r0 = r0.long() % h
    c0 = c0.long() % w
    r1 = (r0 + 1) % h
    c1 = (c0 + 1) % w
    if field.ndim == 3:
        fr, fc = fr[..., None], fc[..., None]
    top = field[r0, c0] * (1 - fc) + field[r0, c1] * fc
    bottom = field[r1, c0] * (1 - fc) + field[r1, c1] * fc
    return top * (1 - fr) + bottom * fr


def surface_hits(
    height: torch.Tensor, view_dir, *, step: float = 0.25
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Where each pixel's camera ray first meets the height field (masking and parallax).

    The orthographic camera looks along ``-view_dir``; pixel ``(row, col)`` is the
    point ``(x = col, y = -row, z = 0)`` of the reference plane. Its ray is
    marched from above the highest point down in ``step``-texel horizontal steps
    and the first crossing is refined linearly.

    Returns
    -------
    rows, cols, z : (H, W) torch.Tensor
        Fractional position and height of the surface point each pixel sees.

    >>> r, c, z = surface_hits(torch.zeros(3, 3), torch.tensor([0.6, 0.0, 0.8]))
    >>> bool((c == torch.arange(3.0)).all()), float(z.abs().max())
    (True, 0.0)
    """
    height = torch.as_tensor(height, dtype=torch.float32)
    v = torch.as_tensor(view_dir, dtype=torch.float64).reshape(3)
    v = v / torch.linalg.vector_norm(v)
    if float(v[2]) <= 0.01:
        raise BtfError(f"view direction {v.tolist()}: expected z > 0.01 (above the horizon)")
    h, w = height.shape
    rows0 = torch.arange(h, dtype=torch.float32)[:, None].expand(h, w)
    cols0 = torch.arange(w, dtype=torch.float32)[None, :].expand(h, w)
    horiz = float(torch.linalg.vector_norm(v[:2]))
    hmin, hmax = float(height.min()), float(height.max())
    if horiz < 1e-9 or hmax - hmin <= 0:
        z = sample_periodic(height, rows0, cols0)
        return rows0.clone(), cols0.clone(), z
    slope = float(v[2]) / horiz  # rise of the ray per texel of horizontal travel
    ux, uy = float(v[0]) / horiz, float(v[1]) / horiz
    t_hi, t_lo = hmax / slope, hmin / slope
    n = max(1, int(math.ceil((t_hi - t_lo) / step)))
    ts = torch.linspace(t_hi, t_lo, n + 1, dtype=torch.float32)  # (S,), camera side first
    rr = rows0[None] - uy * ts[:, None, None]
    cc = cols0[None] + ux * ts[:, None, None]
    f = sample_periodic(height, rr, cc) - slope * ts[:, None, None]  # >= 0: at or below surface
    f[-1] = f[-1].clamp(min=0)  # the ray is at the lowest height there: it has hit
    inside = f >= 0
    k = torch.argmax(inside.to(torch.int8), dim=0)  # first crossing
    kp = (k - 1).clamp(min=0)
    fk = torch.gather(f, 0, k[None])[0]
    fp = torch.gather(f, 0, kp[None])[0]
    tk, tp = ts[k], ts[kp]
    frac = torch.where(k > 0, (-fp) / (fk - fp).clamp(min=1e-12), torch.zeros_like(fk))
    t = tp + (tk - tp) * frac
    return rows0 - uy * t, cols0 + ux * t, slope * t


def visible_from(
    height: torch.Tensor,
    rows: torch.Tensor,
    cols: torch.Tensor,
    z: torch.Tensor,
    dirs: torch.Tensor,
    *,
    step: float = 1.0,
    batch: int = 8,
    quiet: bool | None = None,
) -> torch.Tensor:
    """Binary visibility toward each light of the surface points ``(rows, cols, z)``.

    Like :func:`shadow_mask` (the same march, ``step`` texels from ``t = step``),
    but from any points, e.g. those :func:`surface_hits` returns. Returns
    ``(L, *rows.shape)`` bool.
    """
    height = torch.as_tensor(height, dtype=torch.float32)
    dirs = torch.as_tensor(dirs, dtype=torch.float64)
    hw = max(height.shape)
    span = float(height.max() - z.min())
    out = torch.ones((dirs.shape[0], *rows.shape), dtype=torch.bool)
    if span <= 1e-4:
        return out
    for start, _, lit_any, slope, t, dcol, drow in _marches(dirs, span, hw, step, batch, quiet):
        shape = (-1, t.shape[0]) + (1,) * rows.ndim
        dcol = dcol[:, None] * t[None]
        drow = drow[:, None] * t[None]
        ground = sample_periodic(
            height, rows[None, None] + drow.reshape(shape), cols[None, None] + dcol.reshape(shape)
        )
        ray = z[None, None] + (slope[:, None] * t[None]).reshape(shape)
        blocked = (ground > ray + 1e-4).any(dim=1)
        blocked &= lit_any.reshape((-1,) + (1,) * rows.ndim)
        out[start : start + batch] = ~blocked
    return out


def render_heightfield_views(
    height: torch.Tensor,
    view_dirs: torch.Tensor,
    light_dirs: torch.Tensor,
    *,
    albedo: torch.Tensor | None = None,
    shading: bool = True,
    quiet: bool | None = None,
    metadata: dict | None = None,
):
    """Render a height field for every view and light: a multi-view BTF.

    Parameters
    ----------
    height : (H, W) torch.Tensor
        Heights in texel units (the reference plane of the images is ``z = 0``).
    view_dirs : (V, 3) torch.Tensor
        Unit directions toward the (orthographic) camera.
    light_dirs : (L, 3) torch.Tensor
        The same lights for every view.
    albedo, shading
        As in :func:`render_heightfield`.

    Returns
    -------
    btf : MultiViewBTF with values ``(V, L, H, W, C)`` float32 linear.

    >>> up = torch.tensor([[0.0, 0.0, 1.0]], dtype=torch.float64)
    >>> m = render_heightfield_views(torch.zeros(2, 2), up.repeat(2, 1), up)
    >>> tuple(m.values.shape), m.values.flatten()[:2].tolist()
    ((2, 1, 2, 2, 1), [0.800000011920929, 0.800000011920929])
    """
    from ..core.multiview_btf import MultiViewBTF

    height = torch.as_tensor(height, dtype=torch.float32)
    views = torch.as_tensor(view_dirs, dtype=torch.float64).reshape(-1, 3)
    dirs = torch.as_tensor(light_dirs, dtype=torch.float64).reshape(-1, 3)
    albedo = _albedo(albedo, height)
    normals = height_normals(height)
    out = []
    for vi in range(views.shape[0]):
        rows, cols, z = surface_hits(height, views[vi])
        vis = visible_from(height, rows, cols, z, dirs, quiet=quiet).to(torch.float32)
        if shading:
            n = sample_periodic(normals, rows, cols)
            n = n / torch.linalg.vector_norm(n, dim=-1, keepdim=True).clamp(min=1e-12)
            vis = vis * torch.einsum("hwc,lc->lhw", n, dirs.to(torch.float32)).clamp(min=0)
        out.append(vis[..., None] * sample_periodic(albedo, rows, cols)[None])
    values = torch.stack(out).contiguous()
    return MultiViewBTF(values, views, dirs, metadata=dict(metadata or {}))
