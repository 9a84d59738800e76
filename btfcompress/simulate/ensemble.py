"""The 3D V-groove ensemble of the paper, section 4.1.

Each groove is an infinite symmetric V with facets tilted by ``tilt`` from the
horizontal (uniform in ``[0, pi/2)``), its cross-section direction rotated by
``orientation`` about the normal (uniform in ``[0, 2 pi)``). Only the right facet
is sampled (the orientation range covers its mirror image). In the cross-section
plane, with across-groove unit vector ``a = (cos psi, sin psi, 0)``, a light ``l``
has the projected angle ``w = atan2(l . a, l_z)``. A point at fraction
``s = (j + 1/2) / P`` of the way from the groove's bottom to its rim sees ``l``
when

* ``w < pi/2 - tilt``: in front of its own facet (the ``-beta1`` term of eq. 2);
* ``w > -atan2(1 + s, (1 - s) tan(tilt))``: above the opposite rim (the
  position-dependent ``beta2 + alpha`` term; ``pi/2 - tilt`` at the bottom,
  ``pi/2`` at the rim).

Values are binary visibility; like the paper, no incident cosine.

As a :class:`~btfcompress.btf.BTF`: ``H`` = grooves, ``W`` = points per groove,
``C`` = 1, so a texel is one point on one groove and the dataset's rows (texels)
are the rows of the paper's visibility matrix.
"""

from __future__ import annotations

import math

import torch

from ..btf import BTF
from ..errors import BtfError

__all__ = ["groove_parameters", "vgroove_btf", "vgroove_visibility"]


def groove_parameters(num_grooves: int, *, seed: int = 0) -> tuple[torch.Tensor, torch.Tensor]:
    """Random orientations in ``[0, 2 pi)`` and facet tilts in ``[0, pi/2)``.

    Returns
    -------
    orientation, tilt : (N,) torch.Tensor, float64

    >>> o, t = groove_parameters(3, seed=1)
    >>> bool((o >= 0).all() and (o < 2 * math.pi).all() and (t < math.pi / 2).all())
    True
    """
    if num_grooves < 1:
        raise BtfError(f"grooves: expected at least 1, got {num_grooves}")
    gen = torch.Generator().manual_seed(int(seed))
    u = torch.rand(2, num_grooves, generator=gen, dtype=torch.float64)
    return u[0] * (2 * math.pi), u[1] * (math.pi / 2)


def vgroove_visibility(
    orientation: torch.Tensor,
    tilt: torch.Tensor,
    dirs: torch.Tensor,
    *,
    points: int = 40,
    dtype: torch.dtype = torch.float32,
    chunk: int = 64,
) -> torch.Tensor:
    """The visibility matrix: rows = points on grooves, columns = light directions.

    Parameters
    ----------
    orientation, tilt : (N,) torch.Tensor
    dirs : (L, 3) torch.Tensor
        Unit light directions on the upper hemisphere.
    points : int
        Points per groove, ``P``.

    Returns
    -------
    vis : (N * P, L) torch.Tensor of ``dtype``, 0 or 1; row ``i * P + j`` is point
        ``j`` of groove ``i``.

    >>> v = vgroove_visibility(torch.zeros(1, dtype=torch.float64),
    ...                        torch.zeros(1, dtype=torch.float64),
    ...                        torch.tensor([[0.0, 0.0, 1.0]], dtype=torch.float64), points=2)
    >>> v.flatten().tolist()
    [1.0, 1.0]
    """
    if points < 1:
        raise BtfError(f"points: expected at least 1, got {points}")
    dirs = torch.as_tensor(dirs, dtype=torch.float64)
    s = (torch.arange(points, dtype=torch.float64) + 0.5) / points
    out = torch.empty(orientation.shape[0] * points, dirs.shape[0], dtype=dtype)
    for start in range(0, orientation.shape[0], chunk):
        psi = orientation[start : start + chunk].to(torch.float64)
        tau = tilt[start : start + chunk].to(torch.float64)
        across = torch.stack([torch.cos(psi), torch.sin(psi)], dim=1)  # (n, 2)
        w = torch.atan2(across @ dirs[:, :2].T, dirs[:, 2][None, :])  # (n, L)
        own = w < (math.pi / 2 - tau)[:, None]
        rim = torch.atan2((1 + s)[None, :], (1 - s)[None, :] * torch.tan(tau)[:, None])  # (n, P)
        vis = own[:, None, :] & (w[:, None, :] > -rim[:, :, None])  # (n, P, L)
        out[start * points : (start + psi.shape[0]) * points] = vis.reshape(-1, dirs.shape[0])
    return out


def vgroove_btf(dirs: torch.Tensor, *, grooves: int = 1000, points: int = 40, seed: int = 0) -> BTF:
    """The ensemble as a BTF: ``values[l, i, j, 0]`` = visibility of point ``j`` of groove ``i``.

    >>> from btfcompress.directions import fibonacci_hemisphere
    >>> b = vgroove_btf(fibonacci_hemisphere(10), grooves=3, points=4)
    >>> tuple(b.values.shape)
    (10, 3, 4, 1)
    """
    orientation, tilt = groove_parameters(grooves, seed=seed)
    vis = vgroove_visibility(orientation, tilt, dirs, points=points)
    values = vis.T.reshape(-1, grooves, points, 1).contiguous()
    meta = {
        "simulated": "vgroove3d",
        "seed": int(seed),
        "grooves": grooves,
        "points": points,
        "layout": "H = grooves, W = points on a groove (bottom to rim), C = 1; binary "
        "visibility, no incident cosine",
    }
    return BTF(values, torch.as_tensor(dirs, dtype=torch.float64), metadata=meta)
