"""What a ``.btfc`` header may declare: checked before anything is allocated or decoded.

A ``.btfc`` holds no executable content: tensors are numeric arrays (no
pickle, no object dtype), the header is JSON, and the light model is rebuilt
from a registered ``kind`` and its numbers. A file is untrusted input, so its
declarations are checked first: :mod:`btfcompress.codec.container` checks every
tensor entry (dtype, shape, length, place in the file), and
:func:`check_btfc_meta` checks the codec's metadata (the stack's sizes, the
tiles, the model kind) against :data:`MAX_TEXELS` and friends.
"""

from __future__ import annotations

import math
from typing import Any

from ..infra.errors import BtfError

__all__ = [
    "MAX_LIGHTS",
    "MAX_PLANES",
    "MAX_TENSOR_BYTES",
    "MAX_DECODE_BYTES",
    "MAX_TILE_BYTES",
    "MAX_TEXELS",
    "MAX_VIEWS",
    "check_btfc_meta",
    "check_btfc_sizes",
    "check_multiview_meta",
    "check_texel_map",
]

#: Texels (height x width) of one stack: 65536 x 65536.
MAX_TEXELS = 2**32
#: Lights of one stack.
MAX_LIGHTS = 2**20
#: Coefficient planes (latents per texel) and channels.
MAX_PLANES = 2**16
#: Views of a multi-view file.
MAX_VIEWS = 2**16
#: Decoded bytes of one stored tensor (a tile is a few MB; 16 GiB is absurd).
MAX_TENSOR_BYTES = 2**34
#: Decoded float32 planes of one coded tile: what decoding a tile may allocate (the encoder
#: writes tiles of a few MB; 4 GiB is absurd, and a forged 60000 x 60000 tile asks 362 GiB).
MAX_TILE_BYTES = 2**32
#: What one ``decode`` call may allocate (the planes and the values of the rows it decodes);
#: more is refused with advice to decode a region (raise it for a machine with more memory).
MAX_DECODE_BYTES = 2**34


def _int(value: Any, where: str, low: int, high: int) -> int:
    if isinstance(value, bool) or not isinstance(value, int) or not low <= value <= high:
        raise BtfError(f"{where}: expected an integer in [{low}, {high}], got {value!r}"[:200])
    return value


def _dirs(dirs: Any, count: int, where: str) -> None:
    """``dirs`` is a list of ``count`` finite 3-vectors."""
    if not isinstance(dirs, list) or len(dirs) != count:
        got = len(dirs) if isinstance(dirs, list) else type(dirs).__name__
        raise BtfError(f"{where}: expected {count} directions, got {got}")
    for d in dirs:
        if not (
            isinstance(d, list)
            and len(d) == 3
            and all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in d)
            and all(math.isfinite(v) for v in d)
        ):
            raise BtfError(f"{where}: expected [x, y, z] finite numbers, got {d!r}"[:200])


def _sizes(meta: Any, path) -> tuple[dict, int, int, int, int]:
    """The source block's ``(src, height, width, lights, planes)``, each within its limit."""
    if not isinstance(meta, dict) or not isinstance(meta.get("source"), dict):
        raise BtfError(f"{path}: incomplete .btfc header (no source sizes)")
    src = meta["source"]
    at = f"{path}: header source"
    h = _int(src.get("height"), f"{at}.height", 1, MAX_TEXELS)
    w = _int(src.get("width"), f"{at}.width", 1, MAX_TEXELS)
    if h * w > MAX_TEXELS:
        raise BtfError(f"{at}: {h} x {w} = {h * w} texels; at most {MAX_TEXELS} are supported")
    lights = _int(src.get("num_lights"), f"{at}.num_lights", 1, MAX_LIGHTS)
    _int(src.get("channels"), f"{at}.channels", 1, MAX_PLANES)
    planes = _int(meta.get("num_latents"), f"{path}: header num_latents", 1, MAX_PLANES)
    return src, h, w, lights, planes


def _model_kind(meta: dict, path) -> None:
    from ..models import available_models

    model = meta.get("model")
    config = model.get("config") if isinstance(model, dict) else None
    kind = config.get("kind") if isinstance(config, dict) else None
    if kind not in available_models():
        raise BtfError(
            f"{path}: header model kind {kind!r} is unknown; expected one of: "
            f"{', '.join(available_models())} (a newer btfcompress, or not a btfcompress file)"[
                :300
            ]
        )


def _tiles(meta: dict, tensors: dict, path, h: int, shapes) -> None:
    """The tiles cover rows ``[0, h)`` in order; ``shapes(i, rows)`` gives the stored
    tensors of tile ``i`` and their expected shapes (None: any shape)."""
    tiles = meta.get("tiles")
    if not isinstance(tiles, list) or not tiles:
        raise BtfError(f"{path}: header tiles: expected a list of [y0, y1] row ranges")
    y = 0
    for i, t in enumerate(tiles):
        if not (isinstance(t, list) and len(t) == 2 and t[0] == y):
            raise BtfError(f"{path}: header tiles[{i}] = {t!r}; expected [{y}, y1]"[:200])
        y1 = _int(t[1], f"{path}: header tiles[{i}][1]", y + 1, h)
        for name, shape in shapes(i, y1 - y):
            entry = tensors.get(name)
            if not isinstance(entry, dict):
                raise BtfError(f"{path}: tile {i} is listed but not stored")
            if shape is not None and list(entry.get("shape", [])) != shape:
                raise BtfError(
                    f"{path}: tile {i} has shape {entry.get('shape')!r}; expected {shape}"[:200]
                )
        y = y1
    if y != h:
        raise BtfError(f"{path}: header tiles cover rows [0, {y}); expected [0, {h})")


def check_texel_map(meta: Any, tensors: dict[str, dict], path) -> None:
    """Per-texel orders: the label map is stored as the header declares (its header entry
    is checked first, by :meth:`~btfcompress.codec.header.FileHeader.validate`)."""
    coefficients = meta.get("coefficients")
    groups = coefficients.get("texel_groups") if isinstance(coefficients, dict) else None
    if groups is None:
        return
    from .planes.texelorders import TENSOR

    entry = tensors.get(TENSOR)
    if not isinstance(entry, dict):
        raise BtfError(f"{path}: header lists texel groups but {TENSOR} is not stored")
    if entry.get("dtype") != "|u1" or list(entry.get("shape", [])) != groups["shape"]:
        raise BtfError(
            f"{path}: {TENSOR} is {entry.get('dtype')!r} {entry.get('shape')!r}; expected "
            f"uint8 {groups['shape']}"[:200]
        )


def check_btfc_meta(meta: Any, tensors: dict[str, dict], path) -> None:
    """Raise :class:`BtfError` unless what the single-view header of ``path`` declares
    is within the limits and agrees with the stored ``tensors``.

    The limits' part of the one header validator,
    :meth:`FileHeader.from_json(meta, where, tensors=...)
    <btfcompress.codec.header.FileHeader.from_json>` (which then checks the fields
    against each other: version, transfer, quantisation, coding lengths, per-texel
    orders, then :func:`check_texel_map`). Checks the source sizes (texels <=
    :data:`MAX_TEXELS`, lights <= :data:`MAX_LIGHTS`), that the light list has one
    finite 3-vector per light, that the model ``kind`` is registered, and that the
    tiles cover the rows in order, each naming a stored tensor whose shape agrees
    with the sizes.
    """
    _model_kind(meta, path)
    check_btfc_sizes(meta, tensors, path)


def check_btfc_sizes(meta: Any, tensors: dict[str, dict], path) -> None:
    """:func:`check_btfc_meta` without the model kind (which imports the models, and
    torch): what ``info`` checks, reading headers only."""
    src, h, w, lights, planes = _sizes(meta, path)
    _dirs(src.get("light_dirs"), lights, f"{path}: header source.light_dirs")
    spatial = meta.get("spatial") if isinstance(meta.get("spatial"), dict) else {}
    # Coded files (header version 2) store a tile as its codestreams, whose lengths the
    # header lists (FileHeader.validate checks them); only raw planes have a fixed shape.
    plain = spatial.get("kind", "none") == "none" and meta.get("coding") is None
    _tiles(
        meta,
        tensors,
        path,
        h,
        lambda i, rows: [(f"tile/{i:06d}", [planes, rows, w] if plain else None)],
    )
    if isinstance(meta.get("coding"), dict):
        block = spatial.get("block", 1) if spatial.get("kind", "none") != "none" else 1
        _coded_tiles(meta, tensors, path, w, _int(block, f"{path}: header spatial.block", 1, 4096))


def _coded_tiles(meta: dict, tensors: dict, path, w: int, block: int) -> None:
    """Each coded tile stores exactly the codestream bytes its header lists, and what it
    decodes to (planes x rows x width float32) fits :data:`MAX_TILE_BYTES`: checked before
    anything is allocated."""
    lengths = meta["coding"].get("lengths")
    tiles = meta["tiles"]
    if not isinstance(lengths, list) or len(lengths) != len(tiles):
        raise BtfError(f"{path}: header coding.lengths: expected one list per tile ({len(tiles)})")
    streams, planes = _stream_count(meta["coding"], path)
    for i, ((y0, y1), per_plane) in enumerate(zip(tiles, lengths)):
        at = f"{path}: header coding.lengths[{i}]"
        if not isinstance(per_plane, list) or not 0 <= len(per_plane) <= MAX_PLANES:
            raise BtfError(f"{at}: expected a list of codestream lengths, one per stream")
        if streams is not None and len(per_plane) != streams:
            raise BtfError(
                f"{at}: {len(per_plane)} codestream lengths; the levels make {streams} "
                f"streams (a damaged or forged file)"
            )
        for n in per_plane:
            _int(n, at, 0, MAX_TENSOR_BYTES)
        entry = tensors[f"tile/{i:06d}"]
        stored = math.prod(entry.get("shape", [])) if entry.get("dtype") == "|u1" else None
        if stored != sum(per_plane):
            raise BtfError(
                f"{path}: tile {i} stores {stored} codestream bytes, the header lists "
                f"{sum(per_plane)} (a damaged or forged file)"
            )
        count = len(per_plane) if planes is None else planes
        decoded = count * -(-(y1 - y0) // block) * -(-w // block) * 4
        if decoded > MAX_TILE_BYTES:
            raise BtfError(
                f"{path}: tile {i} would decode to {decoded / 2**30:.1f} GiB "
                f"({count} planes of {y1 - y0} x {w}); at most "
                f"{MAX_TILE_BYTES / 2**30:.0f} GiB per tile (a damaged or forged file)"
            )


def _stream_count(coding: dict, path) -> tuple[int | None, int | None]:
    """``(codestreams per tile, planes)`` the coding header declares
    (:mod:`btfcompress.codec.planes.streams`); None when the level lists are malformed
    (the plane coder refuses them in one line)."""
    from .planes.streams import STREAM_LAYOUTS, count

    layout = coding.get("streams", "plane")
    if layout not in STREAM_LAYOUTS:
        raise BtfError(
            f"{path}: header coding.streams {layout!r}"[:200]
            + f"; expected one of {', '.join(STREAM_LAYOUTS)}"
        )
    index, values = coding.get("level_index"), coding.get("levels")
    if not (
        isinstance(index, list)
        and isinstance(values, list)
        and len(index) == len(values)
        and 1 <= len(index) <= MAX_PLANES
    ):
        return None, None
    try:
        return count(layout, [-1 if i == -1 else v for i, v in zip(index, values)]), len(index)
    except TypeError:  # unhashable level values
        return None, len(index)


def check_multiview_meta(meta: Any, tensors: dict[str, dict], path) -> None:
    """:func:`check_btfc_meta` for a multi-view ``.btfc``.

    Also: views <= :data:`MAX_VIEWS`, one finite view direction per view and a
    light list per view, ``0 <= view_rank < views`` (at least 0), the score table
    ``(V, R)``, the per-plane quantisation lists of ``num_latents`` numbers, and
    every tile's mean ``(P, rows, W)`` and components ``(R, P, rows, W)`` (image-coded,
    version 2: every tile's codestreams, whose lengths the header lists).
    """
    src, h, w, lights, planes = _sizes(meta, path)
    at = f"{path}: header source"
    views = _int(src.get("num_views"), f"{at}.num_views", 1, MAX_VIEWS)
    if views * lights > MAX_LIGHTS:
        raise BtfError(f"{at}: {views} views x {lights} lights; at most {MAX_LIGHTS} in all")
    _dirs(src.get("view_dirs"), views, f"{at}.view_dirs")
    per_view = src.get("light_dirs")
    if not isinstance(per_view, list) or len(per_view) != views:
        got = len(per_view) if isinstance(per_view, list) else type(per_view).__name__
        raise BtfError(f"{at}.light_dirs: expected one light list per view ({views}), got {got}")
    for v, dirs in enumerate(per_view):
        _dirs(dirs, lights, f"{at}.light_dirs[{v}]")
    rank = _int(meta.get("view_rank"), f"{path}: header view_rank", 0, max(0, views - 1))
    _model_kind(meta, path)
    scores = tensors.get("views/scores")
    if not isinstance(scores, dict) or list(scores.get("shape", [])) != [views, rank]:
        got = scores.get("shape") if isinstance(scores, dict) else None
        raise BtfError(f"{path}: views/scores has shape {got!r}; expected [{views}, {rank}]")
    if meta.get("coding") is not None:  # version 2: a tile is its codestreams (any length)
        _tiles(meta, tensors, path, h, lambda i, rows: [(f"tile/{i:06d}", None)])
        return
    quant = meta.get("quant")
    if not isinstance(quant, dict):
        raise BtfError(f"{path}: header quant: expected an object")
    for key in ("mean_step", "comp_step", "low", "high"):
        values = quant.get(key)
        if not (
            isinstance(values, list)
            and len(values) == planes
            and all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in values)
        ):
            raise BtfError(f"{path}: header quant.{key}: expected {planes} numbers")
    _tiles(
        meta,
        tensors,
        path,
        h,
        lambda i, rows: [
            (f"tile/{i:06d}/mean", [planes, rows, w]),
            (f"tile/{i:06d}/comp", [rank, planes, rows, w]),
        ],
    )
