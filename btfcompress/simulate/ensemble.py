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

import numpy as np
import torch

from ..btf import BTF
from ..errors import BtfError

__all__ = ["VGrooveOperator", "groove_parameters", "vgroove_btf", "vgroove_visibility"]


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


def _groove_angles(orientation, tilt, dirs, points, chunk):
    """Per chunk of grooves: ``(start, w (n, L), own (n, L), rim (n, P))`` of the module docstring.

    Point ``j`` of a groove sees light ``l`` iff ``own[l] and w[l] > -rim[j]``; ``rim``
    increases with ``j``, so a groove's points see nested sets of lights.
    """
    dirs = torch.as_tensor(dirs, dtype=torch.float64)
    s = (torch.arange(points, dtype=torch.float64) + 0.5) / points
    for start in range(0, orientation.shape[0], chunk):
        psi = orientation[start : start + chunk].to(torch.float64)
        tau = tilt[start : start + chunk].to(torch.float64)
        across = torch.stack([torch.cos(psi), torch.sin(psi)], dim=1)  # (n, 2)
        w = torch.atan2(across @ dirs[:, :2].T, dirs[:, 2][None, :])  # (n, L)
        own = w < (math.pi / 2 - tau)[:, None]
        rim = torch.atan2((1 + s)[None, :], (1 - s)[None, :] * torch.tan(tau)[:, None])  # (n, P)
        yield start, w, own, rim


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
    num_lights = torch.as_tensor(dirs).shape[0]
    out = torch.empty(orientation.shape[0] * points, num_lights, dtype=dtype)
    for start, w, own, rim in _groove_angles(orientation, tilt, dirs, points, chunk):
        vis = own[:, None, :] & (w[:, None, :] > -rim[:, :, None])  # (n, P, L)
        out[start * points : (start + w.shape[0]) * points] = vis.reshape(-1, num_lights)
    return out


class VGrooveOperator:
    """The visibility matrix times ``diag(sqrt(weights))``, as products only.

    The matrix of :func:`vgroove_visibility` (rows ``i * P + j``) with columns
    scaled by ``sqrt(weights)``, never stored: a groove's points see nested
    sets of lights (point ``j`` sees light ``l`` iff ``j >= first[i, l]``), so
    the groove's ``P`` rows are ``C E_i``, ``C`` the ``P x P`` lower-triangular
    matrix of ones (a cumulative sum) and ``E_i`` a ``P x L`` matrix with at most
    one nonzero per column (``sqrt(w_l)`` in row ``first[i, l]``). A product
    costs one sparse product with ``N * L`` nonzeros and a cumulative sum, not
    ``N * P * L`` multiply-adds. Products take and return float32, as
    :class:`~btfcompress.spectrum.DenseOperator` (the operator protocol of
    :func:`~btfcompress.spectrum.block_lanczos`).

    Attributes
    ----------
    shape : (N * P, L)
    first : (N, L) torch.Tensor of int64
        The first point of each groove that sees each light (``P``: none does).

    >>> from btfcompress.directions import fibonacci_hemisphere
    >>> o, t = groove_parameters(3, seed=1)
    >>> d = fibonacci_hemisphere(20)
    >>> op = VGrooveOperator(o, t, d, points=4)
    >>> bool(torch.equal(op.dense(), vgroove_visibility(o, t, d, points=4)))
    True
    """

    def __init__(
        self,
        orientation: torch.Tensor,
        tilt: torch.Tensor,
        dirs: torch.Tensor,
        *,
        points: int = 40,
        weights: torch.Tensor | None = None,
        chunk: int = 64,
    ):
        if points < 1:
            raise BtfError(f"points: expected at least 1, got {points}")
        n, num_lights = orientation.shape[0], torch.as_tensor(dirs).shape[0]
        scale = torch.ones(num_lights) if weights is None else torch.as_tensor(weights)
        if scale.shape != (num_lights,):
            raise BtfError(f"weights: expected shape ({num_lights},), got {tuple(scale.shape)}")
        scale = scale.to(torch.float64).sqrt().to(torch.float32)
        first = torch.empty(n, num_lights, dtype=torch.int64)
        for start, w, own, rim in _groove_angles(orientation, tilt, dirs, points, chunk):
            # rim[j] > -w exactly when w > -rim[j]: the first such j
            j0 = torch.searchsorted(rim.contiguous(), (-w).contiguous(), right=True)
            first[start : start + w.shape[0]] = torch.where(own, j0, points)
        self.first, self.points, self.scale = first, points, scale
        self.shape = (n * points, num_lights)
        self._e = _nested_csr(first.numpy(), points, scale.numpy())

    @property
    def nnz(self) -> int:
        """Stored nonzeros of ``E`` (at most ``N * L``)."""
        return int(self._e.nnz)

    def mm(self, x: torch.Tensor) -> torch.Tensor:
        """``A @ x``, ``x`` ``(L, b)`` float32 -> ``(N * P, b)``."""
        n, p = self.shape[0] // self.points, self.points
        bins = torch.from_numpy(self._e @ np.ascontiguousarray(x.to(torch.float32).numpy()))
        return torch.cumsum(bins.view(n, p, -1), dim=1).view(n * p, -1)

    def tmm(self, y: torch.Tensor) -> torch.Tensor:
        """``A^T @ y``, ``y`` ``(N * P, b)`` float32 -> ``(L, b)``."""
        n, p = self.shape[0] // self.points, self.points
        tail = y.to(torch.float32).reshape(n, p, -1).flip(1).cumsum(1).flip(1)  # j' >= j
        return torch.from_numpy(self._e.T @ tail.reshape(n * p, -1).numpy())

    def dense(self) -> torch.Tensor:
        """The matrix itself, float32 (for checks; ``N * P * L`` floats)."""
        j = torch.arange(self.points)
        vis = j[None, :, None] >= self.first[:, None, :]  # (N, P, L)
        return (vis.to(torch.float32) * self.scale).reshape(self.shape)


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


def _nested_csr(first: np.ndarray, points: int, scale: np.ndarray):
    """``E`` of :class:`VGrooveOperator` as a SciPy CSR matrix ``(N * P, L)``, float32.

    Row ``i * P + j`` holds ``scale[l]`` at each light ``l`` with ``first[i, l] == j``.
    Its products (gather from ``x``; scatter into the ``L`` rows of ``A^T y``) are
    both cache-friendly, and SciPy (installed with scikit-image) needs no sorted
    columns.
    """
    from scipy import sparse

    n, num_lights = first.shape
    small = first.astype(np.int16 if points < 2**15 else np.int64)
    order = np.argsort(small, axis=1, kind="stable")  # a radix sort for small ints
    keep = np.take_along_axis(small, order, axis=1) < points
    cols = order[keep].astype(np.int32)
    key = (np.arange(n, dtype=np.int64)[:, None] * (points + 1) + first).ravel()
    counts = np.bincount(key, minlength=n * (points + 1)).reshape(n, points + 1)[:, :points]
    indptr = np.zeros(n * points + 1, dtype=np.int64)
    np.cumsum(counts.ravel(), out=indptr[1:])
    data = scale.astype(np.float32)[cols]
    return sparse.csr_matrix((data, cols, indptr), shape=(n * points, num_lights))
