"""The 16-bit map of a plane and its measured coding: bytes and squared error per level.

Every stored plane is mapped to 16 bits over its own range (:func:`plane_map`:
``offset = min``, ``scale = (max - min) / 65535`` over the whole image, so every
tile of a plane uses the same map). :func:`measure_tile` codes each plane of a
tile at the codec's levels, coarse to fine, and keeps the codestreams, their
bytes and their squared error against the float plane, plus the point "drop"
(the plane replaced by its mean: 0 bytes, error = its variance);
:func:`merge_measures` sums the tiles.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from .arrays import as_array
from .codecs import PlaneCodec

__all__ = ["DROP", "TileMeasure", "measure_tile", "merge_measures", "plane_map"]

BITS = 16
LEVELS_16 = 2**BITS - 1
#: Level index meaning "plane replaced by its mean".
DROP = -1


# --------------------------------------------------------------------------- 16-bit map


def plane_map(low: np.ndarray, high: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(offset, scale)`` float64 per plane so that ``x = q * scale + offset``, q in 0..65535.

    >>> offset, scale = plane_map(np.array([-1.0, 2.0]), np.array([1.0, 2.0]))
    >>> [round(float(s) * 65535, 9) for s in scale]
    [2.0, 65535.0]
    """
    low, high = np.asarray(low, np.float64), np.asarray(high, np.float64)
    span = high - low
    scale = np.where(span > 0, span / LEVELS_16, 1.0)
    return low.copy(), scale


def _to_uint(x: np.ndarray, offset: float, scale: float) -> np.ndarray:
    q = np.rint((x.astype(np.float64) - offset) / scale)
    return np.clip(q, 0, LEVELS_16).astype(np.uint16)


def _from_uint(q: np.ndarray, offset: float, scale: float) -> np.ndarray:
    return q.astype(np.float64) * scale + offset


# --------------------------------------------------------------------------- measure


def _workers() -> int:
    """Threads for coding planes (the codecs release the GIL): the process's thread budget
    (:func:`btfcompress.infra.threads.get_threads`, the cores by default), at most 8."""
    from ...infra.threads import get_threads

    return max(1, min(8, get_threads()))


def _map(fn, items) -> None:
    items = list(items)
    workers = min(_workers(), len(items))
    if workers <= 1:
        for i in items:
            fn(i)
        return
    from concurrent.futures import ThreadPoolExecutor

    with ThreadPoolExecutor(workers) as pool:
        for _ in pool.map(fn, items):
            pass


@dataclass
class TileMeasure:
    """Measured coding of one tile: per plane and level, bytes, squared error, codestreams.

    ``bytes[p][i]``, ``sse[p][i]`` for level ``i`` of the codec; ``drop_sse[p]``
    is the squared error of replacing plane ``p`` by ``fill[p]``; ``texels``
    per plane; ``blobs[p][i]`` the codestreams (kept to be written).
    """

    bytes: np.ndarray  # (P, N) int64
    sse: np.ndarray  # (P, N) float64
    drop_sse: np.ndarray  # (P,)
    texels: int
    blobs: list[list[bytes]] = field(repr=False, default_factory=list)


def measure_tile(
    planes: Any,
    codec: PlaneCodec,
    offset: np.ndarray,
    scale: np.ndarray,
    fill: np.ndarray,
    *,
    levels: Sequence[int] | Sequence[Sequence[int]] | None = None,
    stop_mse: np.ndarray | None = None,
    keep_blobs: bool = True,
) -> TileMeasure:
    """Code every plane of a tile ``(P, h, w)`` at every level, coarse to fine.

    ``levels``: the level indices to measure, for all planes or one list per
    plane (default all). ``stop_mse`` ``(P,)``: stop measuring a plane at the first
    level whose MSE (per texel, plane units) is at most that. Levels not measured
    get ``bytes = -1``.
    """
    x = as_array(planes)
    p, h, w = x.shape
    n = len(codec.levels)
    if levels is None:
        per_plane = [list(range(n))] * p
    elif len(levels) and not isinstance(levels[0], int | np.integer):
        per_plane = [list(lv) for lv in levels]
    else:
        per_plane = [list(levels)] * p
    nbytes = np.full((p, n), -1, dtype=np.int64)
    sse = np.full((p, n), np.inf)
    blobs: list[list[bytes]] = [[b""] * n for _ in range(p)]
    drop = np.empty(p)

    def one(i: int) -> None:
        xi = x[i].astype(np.float64)
        drop[i] = float(np.square(xi - fill[i]).sum())
        if not per_plane[i]:
            return
        q = _to_uint(xi, offset[i], scale[i])
        met, stopped = False, None  # the family (type of level) that met stop_mse
        for j in sorted(per_plane[i]):
            level = codec.levels[j]
            family = type(level)
            if family is stopped or (level is None and met):
                continue
            blob = codec.encode(q, level)
            rec = _from_uint(codec.decode(blob, (h, w), level), offset[i], scale[i])
            nbytes[i, j] = len(blob)
            sse[i, j] = float(np.square(rec - xi).sum())
            if keep_blobs:
                blobs[i][j] = blob
            if stop_mse is not None and sse[i, j] <= stop_mse[i] * h * w:
                met, stopped = True, family

    _map(one, range(p))
    return TileMeasure(nbytes, sse, drop, h * w, blobs if keep_blobs else [])


def merge_measures(measures: Sequence[TileMeasure]) -> TileMeasure:
    """Sum over tiles (bytes, squared errors, texels); the blobs stay per tile.

    A level counts as measured only if every tile measured it.
    """
    nbytes = np.stack([m.bytes for m in measures])
    return TileMeasure(
        bytes=np.where((nbytes >= 0).all(axis=0), nbytes.sum(axis=0), -1),
        sse=np.sum([m.sse for m in measures], axis=0),
        drop_sse=np.sum([m.drop_sse for m in measures], axis=0),
        texels=sum(m.texels for m in measures),
    )
