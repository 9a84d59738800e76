"""Which levels to measure: a sample of the planes first, then the levels near its choice.

Measuring every level of every plane of every tile (the exhaustive search of
:func:`~btfcompress.codec.planes.plan_coding`, ``search="exhaustive"``) codes
each plane a dozen times or more, where the file keeps one codestream. The
sampled search (``search="sample"``) measures far less and keeps the file exact:

1. **Sample.** Row bands of the stored planes (:data:`SAMPLE_BAND` rows every
   :data:`SAMPLE_STRIDE`, :class:`SampleBands`, gathered in the ranges pass) are
   measured at every level (the stop rule of the exhaustive search applied),
   their bytes and squared errors scaled to the image's texels
   (:func:`scaled`), and allocated with the same targets: an estimate of every
   plane's level.
2. **Verify.** Every tile is measured at the estimated level and its neighbours
   in the sample's order by rate, and in its own family of levels (:func:`window`).
   The allocation runs on these full measurements; a plane whose chosen level has
   a neighbour not measured yet gets it measured, and the allocation runs again,
   until no plane asks for one (at most :data:`MAX_ROUNDS` rounds, :func:`refine`).

The allocation therefore only ever picks measured codestreams: the bytes and
the coding error of the file are measured, not modelled, as in the exhaustive
search. What the sample can miss is a level far from its estimate that the full
image would have preferred; ``tests/test_planes_search.py`` bounds the cost of
that against the exhaustive allocation, and ``python -m eval.bench coding``
measures it on real captures.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import numpy as np

from .allocate import allocate
from .arrays import as_array
from .measure import DROP, TileMeasure, merge_measures

__all__ = [
    "MAX_ROUNDS",
    "SAMPLE_BAND",
    "SAMPLE_STRIDE",
    "SampleBands",
    "families",
    "refine",
    "window",
]

#: Rows of one sample band (a multiple of JPEG XL's 8 x 8 blocks).
SAMPLE_BAND = 32
#: One band every this many rows (a sixth of the image).
SAMPLE_STRIDE = 192
#: Images with fewer texels are measured exhaustively (the sample would be most of them).
MIN_TEXELS = 2**16
#: At most this many plane values in the sample (the bands thin out beyond it).
MAX_SAMPLE_VALUES = 2**23
#: Rounds of verification (each measures the levels the last allocation asked for).
MAX_ROUNDS = 6


class SampleBands:
    """Row bands of a stack's stored planes, gathered tile by tile (rows in order).

    Band ``k`` covers the rows ``[k * stride + o, k * stride + o + band)`` with
    ``o = (stride - band) // 2``. When the bands would hold more than
    ``max_values`` plane values, every other band is dropped and the stride
    doubles (the kept bands stay aligned), so the sample stays bounded on any image.

    >>> s = SampleBands(band=2, stride=4)
    >>> s.add(np.arange(10.0).reshape(1, 10, 1))
    >>> s.image()[0, :, 0].tolist()  # rows 1, 2, 5, 6, 9
    [1.0, 2.0, 5.0, 6.0, 9.0]
    """

    def __init__(
        self,
        band: int = SAMPLE_BAND,
        stride: int = SAMPLE_STRIDE,
        max_values: int = MAX_SAMPLE_VALUES,
    ):
        self.band, self.stride, self.max_values = band, stride, max_values
        self.offset = (stride - band) // 2
        self.parts: dict[int, list[np.ndarray]] = {}
        self.y = 0

    def add(self, planes) -> None:
        """The next tile's stored planes ``(P, h, W)`` (an array or a tensor)."""
        planes = as_array(planes)
        h = planes.shape[1]
        rows = np.arange(self.y, self.y + h)
        self.y += h
        local = (rows - self.offset) % self.stride
        band = (rows - self.offset) // self.stride
        keep = (local < self.band) & (rows >= self.offset)
        for k in np.unique(band[keep]):
            sel = np.nonzero(keep & (band == k))[0]
            part = planes[:, int(sel[0]) : int(sel[-1]) + 1].copy()
            self.parts.setdefault(int(k), []).append(part)
        while self._values() > self.max_values and len(self.parts) > 1:
            self.parts = {k // 2: v for k, v in self.parts.items() if k % 2 == 0}
            self.stride *= 2

    def _values(self) -> int:
        return sum(int(p.size) for parts in self.parts.values() for p in parts)

    @property
    def texels(self) -> int:
        return sum(int(p.shape[1] * p.shape[2]) for parts in self.parts.values() for p in parts)

    def image(self) -> np.ndarray | None:
        """The bands stacked ``(P, rows, W)``, or None if no band was seen."""
        if not self.parts:
            return None
        return np.concatenate([p for k in sorted(self.parts) for p in self.parts[k]], axis=1)


def scaled(m: TileMeasure, texels: int) -> TileMeasure:
    """``m`` (a sample's measurement) scaled to ``texels``: bytes and squared errors grow in
    proportion (bytes rounded; unmeasured levels stay -1)."""
    f = texels / m.texels
    return TileMeasure(
        bytes=np.where(m.bytes >= 0, np.rint(m.bytes * f), -1).astype(np.int64),
        sse=m.sse * f,
        drop_sse=m.drop_sse * f,
        texels=int(texels),
    )


def rate_order(m: TileMeasure) -> list[list[int]]:
    """Per plane, its measured levels by increasing bytes (ties: the level index)."""
    out = []
    for p in range(m.bytes.shape[0]):
        ok = np.nonzero(m.bytes[p] >= 0)[0]
        out.append([int(j) for j in sorted(ok, key=lambda j: (m.bytes[p, j], j))])
    return out


def window(order: Sequence[int], chosen: int, family: Sequence[str] | None = None) -> list[int]:
    """The level ``chosen`` and its neighbours in ``order`` (a plane's levels by rate);
    for :data:`~btfcompress.codec.planes.measure.DROP`, the cheapest level. With
    ``family`` (level index -> its family, :func:`families`), also its neighbours among
    the levels of its own family: where two families interleave in rate (the codec's own
    levels and ``lq``), the next finer and coarser setting of the chosen one.

    >>> window([4, 0, 7, 2], 7), window([4, 0, 7, 2], DROP), window([4, 0], 4)
    ([0, 7, 2], [4], [4, 0])
    >>> fam = ["a", "a", "b", "a", "b", "a", "a", "b"]  # level index -> family
    >>> window([4, 0, 7, 1, 2], 7, fam)  # 7's family by rate: 4, 7, 2
    [4, 0, 7, 1, 2]
    >>> window([4, 0, 7, 1, 2], 0, fam)  # 0's: 0, 1
    [4, 0, 7, 1]
    """
    if not order:
        return []
    if chosen == DROP or chosen not in order:
        return [order[0]]
    i = list(order).index(chosen)
    out = list(order[max(0, i - 1) : i + 2])
    if family is not None:
        own = [j for j in order if family[j] == family[chosen]]
        k = own.index(chosen)
        out += [j for j in own[max(0, k - 1) : k + 2] if j not in out]
        out = [j for j in order if j in out]
    return out


def families(levels: Sequence) -> list[str]:
    """Per level of a codec's list, its family: ``"zq"``, ``"lq"``, the codec's own
    (``"own"``) or lossless (``"None"``).

    >>> families([1.5, "lq5", "zq5", None])
    ['own', 'lq', 'zq', 'None']
    """
    return [v[:2] if isinstance(v, str) else "None" if v is None else "own" for v in levels]


def combine(a: TileMeasure, b: TileMeasure) -> TileMeasure:
    """One tile's measurements ``a`` with the levels ``b`` measured added."""
    new = b.bytes >= 0
    blobs = a.blobs
    if a.blobs and b.blobs:
        blobs = [
            [b.blobs[p][j] if new[p, j] else a.blobs[p][j] for j in range(new.shape[1])]
            for p in range(new.shape[0])
        ]
    return TileMeasure(
        np.where(new, b.bytes, a.bytes),
        np.where(new, b.sse, a.sse),
        a.drop_sse,
        a.texels,
        blobs,
    )


def initial_levels(
    sample: TileMeasure,
    texels: int,
    gains: np.ndarray,
    exact: Sequence[int],
    family: Sequence[str] | None = None,
    **targets,
) -> tuple[list[list[int]], list[list[int]]]:
    """``(levels to measure on every tile, rate order per plane)`` from a sample's measurement:
    the window of each plane's level in the allocation of the scaled sample."""
    order = rate_order(sample)
    alloc = allocate(scaled(sample, texels), gains, exact=exact, **targets)
    return [window(order[p], lv, family) for p, lv in enumerate(alloc.levels)], order


def refine(
    measure: Callable[[list[list[int]]], list[TileMeasure]],
    todo: list[list[int]],
    order: list[list[int]],
    gains: np.ndarray,
    exact: Sequence[int],
    family: Sequence[str] | None = None,
    **targets,
) -> list[TileMeasure]:
    """Per-tile measurements: ``measure(todo)`` (levels per plane on every tile), then the
    neighbours (:func:`window` in ``order``) of each plane's allocated level until every one
    is measured (at most :data:`MAX_ROUNDS` rounds)."""
    per_tile = measure(todo)
    for _ in range(MAX_ROUNDS):
        merged = merge_measures(per_tile)
        alloc = allocate(merged, gains, exact=exact, **targets)
        extra = [
            [j for j in window(order[p], lv, family) if merged.bytes[p, j] < 0]
            for p, lv in enumerate(alloc.levels)
        ]
        if not any(extra):
            break
        per_tile = [combine(a, b) for a, b in zip(per_tile, measure(extra))]
    return per_tile
