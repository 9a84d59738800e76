"""Measured light vectors to unit directions, and the below-horizon policy (numpy only).

The convention, defined here once: vectors are normalised; a light up to
:data:`CLAMP_LIMIT_DEG` below the horizon (``z < 0``) is moved onto it
(``z = 0``, renormalised) with a :class:`~btfcompress.errors.HorizonWarning`
naming it; further below, or any with ``below_horizon="error"``, is an error.
:func:`btfcompress.directions.normalize_lights` is the torch face of
:func:`normalize_light_array`. This module imports no torch, so reading a
capture's header (``btfcompress info``) stays fast.
"""

from __future__ import annotations

import warnings

import numpy as np

from .errors import BtfError, HorizonWarning

__all__ = ["CLAMP_LIMIT_DEG", "elevation_deg_array", "normalize_light_array"]

#: Lights at most this far below the horizon are clamped onto it.
CLAMP_LIMIT_DEG = 5.0


def normalize_light_array(
    vectors, *, below_horizon: str = "clamp", source: str = "lights", stacklevel: int = 2
) -> np.ndarray:
    """``(N, 3)`` float64 unit directions with ``z >= 0`` from measured vectors.

    >>> normalize_light_array([[0.0, 0.0, 2.0], [3.0, 0.0, 4.0]]).tolist()
    [[0.0, 0.0, 1.0], [0.6, 0.0, 0.8]]
    """
    if hasattr(vectors, "detach"):  # a torch tensor (numpy's __array__ path is deprecated)
        vectors = vectors.detach().cpu().numpy()
    try:
        v = np.array(vectors, dtype=np.float64)
    except (TypeError, ValueError):
        raise BtfError(f"{source}: expected light vectors of shape (N, 3) of numbers") from None
    if v.ndim != 2 or v.shape[1] != 3:
        raise BtfError(f"{source}: expected light vectors of shape (N, 3), got {tuple(v.shape)}")
    bad = ~np.isfinite(v).all(axis=1)
    if bad.any():
        i = int(np.nonzero(bad)[0][0])
        raise BtfError(f"{source}: light {i} is not finite: {v[i].tolist()}")
    norm = np.sqrt((v * v).sum(axis=1))
    if (norm <= 1e-12).any():
        i = int(np.nonzero(norm <= 1e-12)[0][0])
        raise BtfError(f"{source}: light {i} has zero length")
    d = v / norm[:, None]
    below = d[:, 2] < 0
    if below.any():
        if below_horizon not in ("clamp", "error"):
            raise BtfError(f"below_horizon: expected 'clamp' or 'error', got {below_horizon!r}")
        idx = np.nonzero(below)[0].tolist()
        depth = np.degrees(np.arcsin(-d[below, 2]))
        if below_horizon == "error" or float(depth.max()) > CLAMP_LIMIT_DEG:
            i = idx[int(depth.argmax())]
            raise BtfError(
                f"{source}: light {i} is {float(depth.max()):.3f} deg below the horizon"
                + ("" if below_horizon == "error" else f" (clamp limit {CLAMP_LIMIT_DEG} deg)")
            )
        d[below, 2] = 0.0
        d[below] = d[below] / np.sqrt((d[below] ** 2).sum(axis=1, keepdims=True))
        warnings.warn(
            f"{source}: {len(idx)} light(s) below the horizon clamped onto it "
            f"(indices {idx}, at most {float(depth.max()):.3f} deg below)",
            HorizonWarning,
            stacklevel=stacklevel,
        )
    return d


def elevation_deg_array(dirs) -> np.ndarray:
    """Elevation above the horizon in degrees, ``90 - theta`` (theta from +z), of unit dirs.

    >>> elevation_deg_array([[0.0, 0.0, 1.0], [1.0, 0.0, 0.0]]).tolist()
    [90.0, 0.0]
    """
    z = np.clip(np.asarray(dirs, dtype=np.float64)[:, 2], -1.0, 1.0)
    return 90.0 - np.degrees(np.arccos(z))
