"""The spatial coding stage: plan the coding of a stack's planes, code and decode tiles.

:func:`plan_coding` rotates the planes of a model (:mod:`.rotation`), maps them
to 16 bits and measures them (:mod:`.measure`), then allocates one level per
plane (:mod:`.allocate`); the :class:`CodingPlan` holds the outcome and the
per-tile codestreams, the :class:`PlaneCoder` what a decoder needs
(:meth:`PlaneCoder.to_meta` is the file header's ``coding`` entry).
:func:`decode_tile` turns a tile's codestreams back into planes.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from ...infra.errors import BtfError
from .allocate import Allocation, allocate
from .arrays import as_array
from .codecs import PlaneCodec, get_codec
from .measure import (
    DROP,
    TileMeasure,
    _from_uint,
    _map,
    _to_uint,
    measure_tile,
    merge_measures,
    plane_map,
)
from .rotation import LatentRotation, PlaneSetup
from .search import MIN_TEXELS, SampleBands, families, initial_levels, refine
from .streams import STREAM_LAYOUTS, STREAMS, decode_streams, encode_streams
from .streams import count as count_streams
from .streams import values as level_values

__all__ = ["SEARCH", "SEARCHES", "CodingPlan", "PlaneCoder", "decode_tile", "plan_coding"]


def decode_tile(
    blob: bytes | np.ndarray,
    lengths: Sequence[int],
    levels: Sequence[int],
    codec: PlaneCodec,
    offset: np.ndarray,
    scale: np.ndarray,
    fill: np.ndarray,
    shape: tuple[int, int],
    streams: str = "plane",
) -> np.ndarray:
    """Planes ``(P, h, w)`` float32 from a tile's concatenated codestreams, in the stream
    layout ``streams`` (:mod:`.streams`: one per plane, or one per level)."""
    data = memoryview(blob if isinstance(blob, bytes) else np.asarray(blob, np.uint8).tobytes())
    if sum(lengths) != len(data):
        raise BtfError(f"coded tile: {len(data)} bytes, the header lists {sum(lengths)}")
    if len(lengths) != count_streams(streams, level_values(codec, levels)):
        raise BtfError(
            f"coded tile: {len(lengths)} codestream lengths, the {streams!r} layout of "
            f"{len(levels)} planes has {count_streams(streams, level_values(codec, levels))}"
        )
    out = np.empty((len(levels), *shape), dtype=np.float32)
    starts = np.concatenate([[0], np.cumsum(lengths)]).astype(int)
    parts = [bytes(data[starts[k] : starts[k + 1]]) for k in range(len(lengths))]
    if streams == "level":
        images = decode_streams(codec, levels, parts, shape)
        for p in range(len(levels)):
            q = images.get(p)
            out[p] = fill[p] if q is None else _from_uint(q, offset[p], scale[p])
        return out

    def one(p: int) -> None:
        if levels[p] == DROP:
            out[p] = fill[p]
        else:
            level = codec.levels[levels[p]]
            q = codec.decode(parts[p], shape, level)
            out[p] = _from_uint(q, offset[p], scale[p])

    _map(one, range(len(levels)))
    return out


#: Above this many plane texels (planes x texels) the measured codestreams are not
#: kept in memory; the chosen level is coded again when the tile is written.
KEEP_BLOBS_TEXELS = 64 * 2**20


@dataclass
class PlaneCoder:
    """What a decoder needs to turn a tile's codestreams back into coefficient planes.

    ``levels[p]``: level index of plane ``p`` in ``codec.levels`` (:data:`DROP`:
    the constant ``fill[p]``); ``offset``/``scale``: the 16-bit map of the
    stored (rotated) planes; ``rotation``: None or the per-channel ``R`` blocks;
    ``streams``: the stream layout of a tile (:mod:`.streams`; ``"plane"`` for files
    written before the ``"level"`` layout, which the header's ``coding.streams`` names).
    """

    codec: PlaneCodec
    levels: list[int]
    offset: np.ndarray
    scale: np.ndarray
    fill: np.ndarray
    rotation: LatentRotation | None = None
    #: Per-texel orders (:class:`~btfcompress.codec.planes.texelorders.TexelOrders`), or None.
    orders: Any = None
    streams: str = "plane"

    def to_meta(self) -> dict[str, Any]:
        extra = {} if self.streams == "plane" else {"streams": self.streams}
        return {
            **extra,
            "codec": self.codec.name,
            "effort": self.codec.effort,
            "levels": [None if i == DROP else self.codec.levels[i] for i in self.levels],
            "level_index": list(self.levels),
            "offset": self.offset.tolist(),
            "scale": self.scale.tolist(),
            "fill": self.fill.tolist(),
            "rotation": None if self.rotation is None else self.rotation.counts,
            "mix": self.rotation is not None and self.rotation.mix is not None,
        }

    def tensors(self) -> dict[str, np.ndarray]:
        return {} if self.rotation is None else self.rotation.state()

    @classmethod
    def from_meta(cls, meta: dict[str, Any], tensors: dict[str, np.ndarray]) -> PlaneCoder:
        """Rebuild from :meth:`to_meta`: the stored level values, not this version's list."""
        base = get_codec(meta["codec"], effort=meta.get("effort"))
        index = [int(i) for i in meta["level_index"]]
        values = list(meta["levels"])
        if len(values) != len(index):
            raise BtfError("coding header: levels and level_index differ in length")
        codec = base.with_levels(tuple(values))
        rot = meta.get("rotation")
        streams = meta.get("streams", "plane")
        if streams not in STREAM_LAYOUTS:
            raise BtfError(
                f"coding header: streams {streams!r}; expected one of {', '.join(STREAM_LAYOUTS)}"
            )
        return cls(
            codec=codec,
            levels=[DROP if i == DROP else p for p, i in enumerate(index)],
            offset=np.asarray(meta["offset"], np.float64),
            scale=np.asarray(meta["scale"], np.float64),
            fill=np.asarray(meta["fill"], np.float64),
            rotation=None if rot is None else LatentRotation.from_state(tensors, len(rot)),
            streams=streams,
        )

    def encode_tile(self, stored: Any) -> list[bytes]:
        """Codestreams of a tile's stored planes ``(P, h, w)`` (an array or a tensor) at the
        allocated levels, in the :attr:`streams` layout (``"plane"``: empty if dropped)."""
        x = as_array(stored)
        if self.streams == "level":
            images = [
                None if lv == DROP else _to_uint(x[p], self.offset[p], self.scale[p])
                for p, lv in enumerate(self.levels)
            ]
            return encode_streams(self.codec, self.levels, images)
        out = [b""] * len(self.levels)

        def one(p: int) -> None:
            if self.levels[p] != DROP:
                q = _to_uint(x[p], self.offset[p], self.scale[p])
                out[p] = self.codec.encode(q, self.codec.levels[self.levels[p]])

        _map(one, range(len(self.levels)))
        return out

    def decode_stored(self, blob: bytes | np.ndarray, lengths: Sequence[int], shape) -> np.ndarray:
        """The stored planes ``(P, h, w)`` float32 of a tile's codestreams (still rotated)."""
        return decode_tile(
            blob,
            lengths,
            self.levels,
            self.codec,
            self.offset,
            self.scale,
            self.fill,
            shape,
            self.streams,
        )

    def decode_tile(
        self, blob: bytes | np.ndarray, lengths: Sequence[int], shape, y0: int = 0
    ) -> np.ndarray:
        """Coefficient planes ``(P, h, w)`` float32 (rotation undone) of the tile at row ``y0``.

        With per-texel orders the stored planes beyond each texel's count are zeroed first.
        """
        stored = self.decode_stored(blob, lengths, shape)
        if self.orders is not None:
            self.orders.apply(stored, y0)
        return stored if self.rotation is None else self.rotation.inverse(stored)


@dataclass
class CodingPlan:
    """The outcome of :func:`plan_coding`: the coder, its allocation, per-tile codestreams.

    In the ``"level"`` stream layout the codestreams are coded from the stored planes
    (:meth:`code_streams`, kept for the allocation they were coded at); their bytes
    and coding error are what the file holds (:meth:`report`), the allocation's
    per-plane measures a prediction.
    """

    coder: PlaneCoder
    allocation: Allocation
    measure: TileMeasure
    gains: np.ndarray = field(repr=False, default=None)
    exact: list[int] = field(default_factory=list)
    _tiles: Any = field(repr=False, default=None)
    _blobs: list | None = field(repr=False, default=None)
    _rows: list[int] = field(repr=False, default_factory=list)  # first row of each tile
    _coded: dict = field(repr=False, default_factory=dict)  # levels -> (blobs, sse)
    _num_tiles: int = 0

    def reallocate(self, **targets: Any) -> None:
        """Allocate again on the same measurements (``max_bytes``, ``target_mse``); a budget
        is one for the codestreams of the file's layout (:meth:`fit_streams`)."""
        self.allocation = allocate(self.measure, self.gains, exact=self.exact, **targets)
        self.coder.levels = self.allocation.levels
        if targets.get("max_bytes") is not None:
            self.fit_streams(**targets)
        elif targets.get("target_mse") is not None:
            self.fit_target(targets["target_mse"])

    def stream_mse(self) -> float:
        """The coding MSE of the file's codestreams (gains applied, mean over texels)."""
        if self.coder.streams == "plane":
            return float(self.allocation.mse)
        sse = self.code_streams()[1]
        return float((sse / max(int(self.measure.texels), 1) * self.gains).sum())

    def fit_target(self, target_mse: float) -> None:
        """In the ``"level"`` layout, meet ``target_mse`` on the grouped codestreams: while
        their measured error exceeds it, allocate again for a target lowered by the ratio
        (:data:`STREAM_ROUNDS` rounds at most; grouping moves the error by a few percent)."""
        if self.coder.streams == "plane":
            return
        target = float(target_mse)
        for _ in range(STREAM_ROUNDS):
            real = self.stream_mse()
            if real <= target_mse:
                return
            target *= target_mse / real * (1 - 1e-3)
            self.allocation = allocate(
                self.measure, self.gains, exact=self.exact, target_mse=target
            )
            self.coder.levels = self.allocation.levels

    def fit_streams(self, max_bytes: float, target_mse: float | None = None) -> None:
        """In the ``"level"`` layout, the allocation whose grouped codestreams come nearest
        ``max_bytes`` within it: the per-plane budget (what the allocation measures) is
        raised by the measured ratio of the allocation's bytes to its codestreams', then
        bisected (:data:`STREAM_ROUNDS` codings of the file's streams at most)."""
        if self.coder.streams == "plane":
            return

        def at(budget: float) -> tuple[Allocation, int]:
            alloc = allocate(
                self.measure, self.gains, exact=self.exact, max_bytes=budget, target_mse=target_mse
            )
            self.coder.levels = alloc.levels
            return alloc, self.stream_bytes()

        best = (self.allocation, self.stream_bytes())
        lo, hi = float(max_bytes), None
        if best[1] > max_bytes:  # the grouped streams cost more than measured: lower it
            lo, hi = 0.0, float(max_bytes)
        for _ in range(STREAM_ROUNDS):
            if hi is None:
                probe = lo * max_bytes / max(best[1], 1) * 1.0001
            else:
                probe = 0.5 * (lo + hi)
            alloc, coded = at(probe)
            if coded <= max_bytes:
                lo = probe
                if coded >= best[1] or best[1] > max_bytes:
                    best = (alloc, coded)
            else:
                hi = probe
            if best[1] <= max_bytes and best[1] >= (1 - STREAM_SLACK) * max_bytes:
                break
            if hi is not None and hi - lo <= 1e-3 * max_bytes:
                break
        self.allocation = best[0]
        self.coder.levels = best[0].levels

    def tile_blobs(self, i: int) -> list[bytes]:
        """Codestreams of tile ``i`` (the measured ones when kept, else coded again)."""
        if self.coder.streams == "level":
            return self.code_streams()[0][i]
        if self._blobs is not None:
            return [
                b"" if lv == DROP else self._blobs[i][p][lv]
                for p, lv in enumerate(self.coder.levels)
            ]
        return self.coder.encode_tile(self._stored(i))

    def code_streams(self) -> tuple[list[list[bytes]], np.ndarray]:
        """``(codestreams per tile, squared error per stored plane)`` of the current levels
        in the coder's layout, coded once per allocation (the error measured on what the
        codestreams decode to)."""
        key = tuple(self.coder.levels)
        if key not in self._coded:
            blobs, sse = [], np.zeros(len(key))
            for i in range(self._num_tiles):
                z = self._stored(i)
                streams = self.coder.encode_tile(z)
                shape = z.shape[1:]
                back = self.coder.decode_stored(b"".join(streams), [len(b) for b in streams], shape)
                sse += np.square(back.astype(np.float64) - as_array(z)).reshape(len(key), -1).sum(1)
                blobs.append(streams)
            while len(self._coded) >= STREAM_CACHE:  # the oldest codings go first
                self._coded.pop(next(iter(self._coded)))
            self._coded[key] = (blobs, sse)
        return self._coded[key]

    def stream_bytes(self) -> int:
        """The codestream bytes of the file (the allocation's in the ``"plane"`` layout)."""
        if self.coder.streams == "plane":
            return int(self.allocation.bytes)
        return sum(len(b) for tile in self.code_streams()[0] for b in tile)

    def report(self) -> dict[str, Any]:
        """The encode report's ``coding`` entry: :meth:`Allocation.to_json`, with the file's
        codestream ``bytes`` and ``coding_mse`` (measured on the codestreams in the ``"level"``
        layout; ``predicted_coding_mse``/``predicted_bytes``: the allocation's) and
        ``plane_mse`` (per stored plane, per texel, gains applied)."""
        out = self.allocation.to_json(self.coder.codec)
        out["streams"] = self.coder.streams
        plane = list(self.allocation.plane_mse)
        if self.coder.streams == "level":
            sse = self.code_streams()[1]  # dropped planes too: they decode to their fill
            texels = max(int(self.measure.texels), 1)
            plane = (sse / texels * np.asarray(self.gains, np.float64)).tolist()
            out["predicted_bytes"] = out["bytes"]
            out["predicted_coding_mse"] = out["coding_mse"]
            out["bytes"] = self.stream_bytes()
            out["coding_mse"] = float(sum(plane))
        out["plane_mse"] = plane
        return out

    def _stored(self, i: int) -> np.ndarray:
        planes = as_array(self._tiles[i])
        rot = self.coder.rotation
        z = planes if rot is None else rot.forward(planes)
        orders = self.coder.orders
        return z if orders is None else orders.flatten(z, self._rows[i])


#: Rounds of :meth:`CodingPlan.fit_streams` (each codes the file's streams once), and the
#: share of the budget it may leave unspent.
STREAM_ROUNDS = 6
STREAM_SLACK = 0.01
#: Codings of the file's streams kept (a fit returns to an allocation it coded before).
STREAM_CACHE = 3


#: The level search of :func:`plan_coding` when none is given: ``"auto"`` samples
#: (:mod:`.search`) a lossy coding of an image of at least ``search.MIN_TEXELS`` texels
#: and measures smaller ones exhaustively; ``"sample"``, ``"exhaustive"`` force one.
SEARCH = "auto"
SEARCHES = ("auto", "sample", "exhaustive")


def plan_coding(
    tiles: Any,
    num_tiles: int,
    setup: PlaneSetup,
    codec: PlaneCodec,
    *,
    target_mse: float | None = None,
    max_bytes: float | None = None,
    lossless: bool = False,
    progress_fn=None,
    orders: Any = None,
    rows: Sequence[int] = (),
    mapper=None,
    search: str | None = None,
) -> CodingPlan:
    """Rotate, map, measure and allocate the planes of ``tiles[0..num_tiles)``.

    ``tiles[i]`` is the float32 ``(P, h, W)`` coefficient planes of tile ``i`` (a
    spill file or a list). Two passes: ranges and means of the stored planes (and
    the sample's row bands), then the planes of every tile coded and measured at the
    levels the ``search`` asks for (:data:`SEARCH` by default): every level
    (``"exhaustive"``) or those near a sample's choice (``"sample"``, :mod:`.search`).
    Either way the allocation picks measured codestreams only. ``lossless`` keeps every
    plane at its finest level (lossless). ``orders``
    (:class:`~btfcompress.codec.planes.texelorders.TexelOrders`) cuts each tile's stored
    planes beyond the texels' counts, tile ``i`` starting at row ``rows[i]``.

    ``mapper`` (``map(fn, items) -> list``, e.g. a Dask cluster's) measures the
    planes elsewhere, a few planes of a tile per task: the measurements, hence
    the allocation and the codestreams, are the same as measured here.
    """
    search = SEARCH if search is None else search
    if search not in SEARCHES:
        raise BtfError(f"plane search {search!r}: expected one of {', '.join(SEARCHES)}")
    rot = setup.rotation
    if rot is not None and rot.can_mix() and np.ptp(setup.gains) <= 1e-12 * setup.gains.max():
        rot.fit_mix(tiles, num_tiles)

    stored = _Stored(tiles, rot, orders, rows)

    lossy = not lossless and (target_mse is not None or max_bytes is not None)
    bands = SampleBands() if lossy and search != "exhaustive" else None
    offset, scale, fill, count = _ranges(stored, num_tiles, setup.exact, bands)
    p_count = len(offset)
    keep = p_count * count <= KEEP_BLOBS_TEXELS  # (the plane layout writes them)
    n = len(codec.levels)
    levels: list[list[int]] = [
        [n - 1] if lossless or q in setup.exact else [] for q in range(p_count)
    ]
    stop = None
    if target_mse is not None and max_bytes is None and not lossless:
        # reverse water-filling: no plane needs an error below target / P; a margin of 8
        gains = np.where(setup.gains > 0, setup.gains, np.inf)
        stop = target_mse / (8 * p_count * gains)
    run = _Measurer(stored, num_tiles, codec, offset, scale, fill, keep, mapper, progress_fn)
    targets = {
        "max_bytes": None if lossless else max_bytes,
        "target_mse": None if lossless else target_mse,
    }
    sample = None if bands is None else bands.image()
    if sample is not None and (
        search == "sample" or (count >= MIN_TEXELS and 2 * bands.texels <= count)
    ):
        todo = [lv if lv else list(range(n)) for lv in levels]
        family = families(codec.levels)
        first, order = initial_levels(
            run.planes([sample], todo, stop, False)[0],
            count,
            setup.gains,
            setup.exact,
            family,
            **targets,
        )
        measures = refine(run.tiles, first, order, setup.gains, setup.exact, family, **targets)
    else:
        measures, order = run.exhaustive(levels, stop), None
    blobs = None
    if keep:
        blobs = []
        for m in measures:
            blobs.append(m.blobs)
            m.blobs = []
    merged = merge_measures(measures)
    alloc = allocate(merged, setup.gains, exact=setup.exact, **targets)
    layout = "plane" if STREAMS == "plane" else "level"
    coder = PlaneCoder(codec, alloc.levels, offset, scale, fill, rot, orders, layout)
    plan = CodingPlan(
        coder,
        alloc,
        merged,
        setup.gains,
        list(setup.exact),
        _tiles=tiles,
        _blobs=blobs,
        _rows=list(rows),
        _num_tiles=num_tiles,
    )
    if targets["max_bytes"] is not None:
        _fit_budget(plan, run, measures, order, **targets)
    elif targets["target_mse"] is not None:
        plan.fit_target(targets["target_mse"])
    if STREAMS == "best":
        _choose_streams(plan, alloc, budget=targets["max_bytes"] is not None)
    return plan


def _choose_streams(plan: CodingPlan, separate: Allocation, *, budget: bool) -> None:
    """Keep the ``"level"`` layout only where it measures better than one codestream per
    plane at the allocation ``separate`` (whose bytes and error are exact in that layout):
    within a budget, the lower coding error; otherwise the fewer bytes. (On a large image
    the groups save a few percent, and the error they move can push a target one level
    finer: the plane layout is then the smaller file.)"""
    if plan.coder.streams == "plane":
        return
    if budget:
        better = plan.stream_mse() <= separate.mse
    else:
        better = plan.stream_bytes() < separate.bytes
    if not better:
        plan.allocation = separate
        plan.coder.levels = separate.levels
        plan.coder.streams = "plane"


def _fit_budget(plan: CodingPlan, run, measures, order, *, max_bytes, target_mse) -> None:
    """A budget in the ``"level"`` layout: :meth:`CodingPlan.fit_streams`, and with a sampled
    search the neighbours of the levels it moved to measured too (:func:`.search.window`)."""
    from .search import combine, window

    for _ in range(3):
        plan.fit_streams(max_bytes, target_mse)
        if order is None:
            return
        merged = plan.measure
        extra = [
            [
                j
                for j in window(order[p], lv, families(plan.coder.codec.levels))
                if merged.bytes[p, j] < 0
            ]
            for p, lv in enumerate(plan.coder.levels)
        ]
        if not any(extra):
            return
        measures = [combine(a, b) for a, b in zip(measures, run.tiles(extra))]
        plan.measure = merge_measures(measures)
        plan.reallocate(max_bytes=max_bytes, target_mse=target_mse)


#: The stored planes of a plan's tiles stay in memory up to this many values in all (the
#: measurement reads every tile once per round).
KEEP_STORED_VALUES = 2**24


class _Stored:
    """``stored(i)``: tile ``i``'s stored planes (rotated, cut by the texel orders), kept
    after the first call while they fit in :data:`KEEP_STORED_VALUES` values."""

    def __init__(self, tiles, rotation, orders, rows):
        self.tiles, self.rotation, self.orders, self.rows = tiles, rotation, orders, rows
        self.kept: dict[int, np.ndarray] | None = {}
        self.values = 0

    def __call__(self, i: int) -> np.ndarray:
        if self.kept is not None and i in self.kept:
            return self.kept[i]
        x = as_array(self.tiles[i])
        z = x if self.rotation is None else self.rotation.forward(x)
        z = z if self.orders is None else self.orders.flatten(z, self.rows[i])
        if self.kept is not None:
            self.values += z.size
            if self.values <= KEEP_STORED_VALUES:
                self.kept[i] = z
            else:
                self.kept = None  # too large: computed again when asked
        return z


def _ranges(stored, num_tiles: int, exact, bands: SampleBands | None):
    """``(offset, scale, fill, texels)``: the 16-bit map and mean of every stored plane,
    over every tile (the pass also gives ``bands`` its rows)."""
    low = high = total = None
    count = 0
    for i in range(num_tiles):
        x = stored(i)
        if bands is not None:
            bands.add(x)
        x = x.reshape(x.shape[0], -1)
        lo, hi = x.min(1).astype(np.float64), x.max(1).astype(np.float64)
        s = x.astype(np.float64).sum(1)
        low = lo if low is None else np.minimum(low, lo)
        high = hi if high is None else np.maximum(high, hi)
        total = s if total is None else total + s
        count += x.shape[1]
    offset, scale = plane_map(low, high)
    fill = total / max(count, 1)
    for p in exact:  # integers: the map must be the identity
        offset[p], scale[p] = 0.0, 1.0
    return offset, scale, fill, count


class _Measurer:
    """Measures stored planes here or through a ``mapper`` (the same numbers either way)."""

    def __init__(self, stored, num_tiles, codec, offset, scale, fill, keep, mapper, progress):
        self.stored, self.num_tiles, self.codec = stored, num_tiles, codec
        self.offset, self.scale, self.fill = offset, scale, fill
        self.keep, self.mapper, self.progress = keep, mapper, progress

    def planes(self, planes: list, todo, stop, keep: bool) -> list[TileMeasure]:
        """:func:`measure_tile` of each of ``planes`` at the levels ``todo`` (per plane)."""
        args = (self.codec, self.offset, self.scale, self.fill)
        if self.mapper is None:
            return [
                measure_tile(x, *args, levels=todo, stop_mse=stop, keep_blobs=keep) for x in planes
            ]
        return _measure_spread(self.mapper, planes, *args, todo, stop, keep)

    def tiles(self, todo) -> list[TileMeasure]:
        """Every tile at the levels ``todo`` (per plane); the first call shows progress."""
        rng = range(self.num_tiles)
        if self.progress is not None:
            rng, self.progress = self.progress(rng), None
        if self.mapper is None:
            return [self.planes([self.stored(i)], todo, None, self.keep)[0] for i in rng]
        rng = list(rng)
        out = []
        for a in range(0, len(rng), _TILES_PER_ROUND):
            batch = [self.stored(i) for i in rng[a : a + _TILES_PER_ROUND]]
            out += self.planes(batch, todo, None, self.keep)
        return out

    def exhaustive(self, levels: list[list[int]], stop) -> list[TileMeasure]:
        """Every level of every plane (``levels[p]``: only these, if set) of every tile; with
        ``stop``, the first tile stops each plane there and sets the levels of the others."""
        n, p = len(self.codec.levels), len(self.offset)

        def chosen(m):  # the levels tile 0 needed, measured on the later tiles
            return [list(np.nonzero(m.bytes[q] >= 0)[0]) for q in range(p)]

        measures: list[TileMeasure] = []
        if self.mapper is None:
            rng = range(self.num_tiles)
            rng = rng if self.progress is None else self.progress(rng)
            for i in rng:
                todo = [lv if lv else list(range(n)) for lv in levels]
                measures += self.planes([self.stored(i)], todo, stop, self.keep)
                if i == 0 and stop is not None:  # later tiles measure what the first one needed
                    levels, stop = chosen(measures[0]), None
            return measures
        first = stop is not None  # tile 0 alone first: it sets the later tiles' levels
        rest = list(range(1 if first else 0, self.num_tiles))
        rounds = ([[0]] if first else []) + [
            rest[a : a + _TILES_PER_ROUND] for a in range(0, len(rest), _TILES_PER_ROUND)
        ]
        for k, tiles_round in enumerate(rounds):
            todo = [lv if lv else list(range(n)) for lv in levels]
            measures += self.planes([self.stored(i) for i in tiles_round], todo, stop, self.keep)
            if first and k == 0:
                levels, stop = chosen(measures[0]), None
        return measures


#: A spread measurement: at most this many tasks per tile (a few planes each), and this
#: many tiles in memory at once.
_TASKS_PER_TILE = 32
_TILES_PER_ROUND = 8


def _measure_task(job) -> TileMeasure:
    planes, codec, offset, scale, fill, levels, stop, keep = job
    return measure_tile(
        planes, codec, offset, scale, fill, levels=levels, stop_mse=stop, keep_blobs=keep
    )


def _measure_spread(mapper, tiles, codec, offset, scale, fill, levels, stop, keep):
    """:func:`measure_tile` of every tile, planes split into tasks run by ``mapper``, joined
    back per tile (plane order kept)."""
    p = len(offset)
    step = -(-p // _TASKS_PER_TILE)
    cuts = [(a, min(p, a + step)) for a in range(0, p, step)]
    jobs = [
        (
            np.ascontiguousarray(x[a:b]),
            codec,
            offset[a:b],
            scale[a:b],
            fill[a:b],
            levels[a:b],
            None if stop is None else stop[a:b],
            keep,
        )
        for x in tiles
        for a, b in cuts
    ]
    parts = mapper(_measure_task, jobs)
    out = []
    for t in range(len(tiles)):
        ms = parts[t * len(cuts) : (t + 1) * len(cuts)]
        out.append(
            TileMeasure(
                np.concatenate([m.bytes for m in ms]),
                np.concatenate([m.sse for m in ms]),
                np.concatenate([m.drop_sse for m in ms]),
                ms[0].texels,
                [b for m in ms for b in m.blobs] if keep else [],
            )
        )
    return out
