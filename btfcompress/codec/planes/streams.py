"""How a tile's coded planes become codestreams: one per plane, or one per level.

The one place that defines the stream layout (the header's ``coding.streams``):

* ``"plane"`` (files written before this layout; no ``streams`` key): one codestream per
  plane that is not dropped, in plane order (an empty codestream for a dropped plane).
* ``"level"`` (what the encoder writes unless the other measures better, :data:`STREAMS`):
  the planes of a tile that share a
  level form one group (:func:`groups`: levels in increasing index, planes in order), and a
  group is one codestream of its planes' 16-bit images stacked vertically
  (:func:`mosaic`, ``(n h, w)``), coded at that level (groups in the order of their
  first plane). One codestream saves the fixed cost
  of each (about 60-75 bytes for JPEG XL) and learns one entropy code on all the group's
  samples: on loewenkopf (hsh K=5, 54 planes of 64 x 43) the planes' codestreams take
  18 % fewer bytes at the same coding error (``docs/auto.md``, "Compact files").
  ``coding.lengths[i]`` lists one length per group.

The planes are stacked without padding: padding each plane to a multiple of 8 rows (so no
8 x 8 block straddles two planes) measured 2 % more bytes for 1 % less error on loewenkopf,
a worse trade; a grid of planes measured between the two.

The allocation measures each plane's codestreams alone (:mod:`.measure`); the grouped
bytes are smaller, and :func:`~btfcompress.codec.planes.plan_coding` corrects a budget by
the measured ratio (:meth:`~btfcompress.codec.planes.CodingPlan.code_streams`).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np

from ...infra.errors import BtfError
from .codecs import PlaneCodec
from .measure import DROP, _map

__all__ = ["STREAMS", "STREAM_LAYOUTS", "decode_streams", "encode_streams", "groups", "mosaic"]

#: What the encoder writes: ``"best"``, the ``"level"`` layout unless one codestream per
#: plane measures better (fewer bytes at a target, less error within a budget:
#: :func:`~btfcompress.codec.planes.coder.plan_coding`); ``"level"`` or ``"plane"`` force one.
STREAMS = "best"
#: Every layout a file may declare (``"plane"``: files without ``coding.streams``).
STREAM_LAYOUTS = ("plane", "level")


def groups(values: Sequence[Any]) -> list[tuple[int, list[int]]]:
    """``(plane, planes)`` of the level layout from each plane's level value (``values[p]``,
    :data:`~btfcompress.codec.planes.measure.DROP` for a dropped plane): one group per
    distinct value, in the order of its first plane, each with its planes in order
    (dropped planes are in none). A file stores the values, not the codec's level list,
    so the groups depend on the values alone.

    >>> groups([1.5, DROP, "lq5", 1.5, "lq5", None])
    [(0, [0, 3]), (2, [2, 4]), (5, [5])]
    """
    out: dict[tuple[str, Any], list[int]] = {}
    for p, v in enumerate(values):
        if not (isinstance(v, int) and not isinstance(v, bool) and v == DROP):
            out.setdefault((type(v).__name__, v), []).append(p)
    return [(planes[0], planes) for planes in out.values()]


def values(codec: PlaneCodec, levels: Sequence[int]) -> list[Any]:
    """The level value of each plane (``DROP`` where dropped)."""
    return [DROP if lv == DROP else codec.levels[lv] for lv in levels]


def count(layout: str, values: Sequence[Any]) -> int:
    """Codestreams per tile in ``layout`` for planes at level ``values`` (:func:`values`)."""
    return len(values) if layout == "plane" else len(groups(values))


def mosaic(images: Sequence[np.ndarray]) -> np.ndarray:
    """The images ``(h, w)`` of a group stacked vertically, ``(n h, w)``.

    >>> mosaic([np.zeros((2, 3), np.uint16), np.ones((2, 3), np.uint16)]).shape
    (4, 3)
    """
    return np.ascontiguousarray(np.concatenate(list(images), axis=0))


def encode_streams(
    codec: PlaneCodec, levels: Sequence[int], images: Sequence[np.ndarray | None]
) -> list[bytes]:
    """The level layout's codestreams of a tile: ``images[p]`` the 16-bit image of plane
    ``p`` (None where dropped), one codestream per :func:`groups` entry."""
    todo = groups(values(codec, levels))
    out = [b""] * len(todo)

    def one(k: int) -> None:
        first, planes = todo[k]
        out[k] = codec.encode(mosaic([images[p] for p in planes]), codec.levels[levels[first]])

    _map(one, range(len(todo)))  # the codecs release the GIL
    return out


def decode_streams(
    codec: PlaneCodec,
    levels: Sequence[int],
    streams: Sequence[bytes],
    shape: tuple[int, int],
) -> dict[int, np.ndarray]:
    """Plane -> its 16-bit image ``shape`` from the level layout's ``streams`` (one per
    group); one-line :class:`BtfError` if a codestream is missing or does not decode."""
    todo = groups(values(codec, levels))
    if len(streams) != len(todo):
        raise BtfError(
            f"coded tile: {len(streams)} codestreams, the levels make {len(todo)} groups"
        )
    h, w = shape
    out: dict[int, np.ndarray] = {}
    for (first, planes), data in zip(todo, streams):
        level = codec.levels[levels[first]]
        try:
            image = codec.decode(data, (len(planes) * h, w), level)
        except BtfError:
            raise
        except Exception as exc:  # the codec's own error on damaged bytes
            raise BtfError(
                f"coded tile: the codestream of level {level!r} ({len(planes)} planes) "
                f"does not decode ({type(exc).__name__}; a damaged or forged file)"
            ) from None
        for k, p in enumerate(planes):
            out[p] = image[k * h : (k + 1) * h]
    return out
