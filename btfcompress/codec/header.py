"""The codec's file header: what a ``.btfc`` records about its source and its stages.

:class:`FileHeader` is the one place that knows the header keys. ``encode``
writes it (:meth:`FileHeader.to_json`, into the container's ``meta``), and
``decode``, ``info`` (:func:`describe`) and the evaluation read it
(:meth:`FileHeader.from_json`). The container (:mod:`btfcompress.container`)
stores it as opaque JSON.

Version 1 (every file so far) carries no version key; a later version adds
``"header_version"`` and :meth:`FileHeader.from_json` refuses versions it does
not know.

Keys, in file order: ``source`` (height, width, channels, num_lights,
light_dirs, color_space, bit_depth, raw_bytes, format, name), ``color``,
``transfer``, ``model`` (``config`` and the names of its ``tensors``),
``num_latents``, ``quant`` (dtype, per-plane scale, offset, low, high),
``spatial`` (``kind`` "pca" or "none", block, rank, energy), ``tile_rows``,
``tiles`` (``[y0, y1]`` per tile), ``coefficients`` (``per_channel`` counts,
``texel_groups``, reserved, always None), ``encoder`` (version and parameters).
"""

from __future__ import annotations

import os
from dataclasses import asdict, dataclass, field
from typing import Any

from ..container import FORMAT, ContainerReader
from ..errors import BtfError
from .stages import QUANT_MODES

__all__ = ["HEADER_VERSION", "FileHeader", "SourceInfo", "describe"]

#: The header layout this code writes.
HEADER_VERSION = 1
_TRANSFERS = ("srgb", "linear")


@dataclass
class SourceInfo:
    """What the encoder read: size, lights, how it stored its values."""

    height: int
    width: int
    channels: int
    num_lights: int
    light_dirs: list[list[float]]
    color_space: str
    bit_depth: int
    raw_bytes: int
    format: str
    name: str


@dataclass
class FileHeader:
    """A ``.btfc`` header (see the module docstring for the keys)."""

    source: SourceInfo
    color: str
    transfer: str
    model: dict[str, Any]
    num_latents: int
    quant: dict[str, Any]
    spatial: dict[str, Any]
    tile_rows: int
    tiles: list[list[int]]
    coefficients: dict[str, Any]
    encoder: dict[str, Any] = field(default_factory=dict)
    version: int = HEADER_VERSION

    def to_json(self) -> dict[str, Any]:
        """The ``meta`` dict, keys in file order (version 1 writes no version key)."""
        out = asdict(self)
        del out["version"]
        if self.version != 1:
            out["header_version"] = self.version
        return out

    @classmethod
    def from_json(cls, meta: dict[str, Any], where: str = ".btfc") -> FileHeader:
        """Parse and :meth:`validate` a ``meta`` dict; one-line :class:`BtfError` if bad."""
        if not isinstance(meta, dict):
            raise BtfError(f"{where}: the header is not a JSON object")
        version = meta.get("header_version", 1)
        if version != HEADER_VERSION:
            raise BtfError(
                f"{where}: header version {version!r} needs a newer btfcompress "
                f"(this one reads {HEADER_VERSION})"
            )
        try:
            src = meta["source"]
            header = cls(
                source=SourceInfo(
                    height=int(src["height"]),
                    width=int(src["width"]),
                    channels=int(src["channels"]),
                    num_lights=int(src["num_lights"]),
                    light_dirs=src["light_dirs"],
                    color_space=src["color_space"],
                    bit_depth=int(src["bit_depth"]),
                    raw_bytes=int(src.get("raw_bytes", 0)),
                    format=src.get("format", ""),
                    name=src.get("name", ""),
                ),
                color=meta["color"],
                transfer=meta.get("transfer", "linear"),
                model=dict(meta["model"]),
                num_latents=int(meta["num_latents"]),
                quant=dict(meta["quant"]),
                spatial=dict(meta["spatial"]),
                tile_rows=int(meta.get("tile_rows") or 0),
                tiles=[[int(v) for v in t] for t in meta["tiles"]],
                coefficients=dict(meta["coefficients"]),
                encoder=dict(meta.get("encoder", {})),
                version=version,
            )
            header.model["config"]  # noqa: B018  (must exist)
            header.coefficients["texel_groups"]  # noqa: B018
        except (KeyError, TypeError, ValueError) as exc:
            raise BtfError(f"{where}: incomplete .btfc header ({exc!r} missing or bad)") from None
        header.validate(where)
        return header

    def validate(self, where: str = ".btfc") -> None:
        """Check the fields against each other; one-line :class:`BtfError` naming the field."""
        if self.coefficients.get("texel_groups") is not None:
            raise BtfError(f"{where}: per-texel-group coefficient counts need a newer btfcompress")
        if self.transfer not in _TRANSFERS:
            raise BtfError(f"{where}: header transfer {self.transfer!r}, expected srgb or linear")
        if self.quant.get("dtype") not in QUANT_MODES:
            raise BtfError(f"{where}: header quant dtype {self.quant.get('dtype')!r} unknown")
        if len(self.source.light_dirs) != self.source.num_lights:
            raise BtfError(
                f"{where}: header has {len(self.source.light_dirs)} light directions "
                f"for {self.source.num_lights} lights"
            )
        for y0, y1 in self.tiles:
            if not 0 <= y0 < y1 <= self.source.height:
                raise BtfError(f"{where}: header tile rows [{y0}, {y1}) outside the image")

    @property
    def spatial_kind(self) -> str:
        return self.spatial.get("kind", "none")


def describe(path: str | os.PathLike) -> dict[str, Any]:
    """A JSON-able summary of a ``.btfc`` without reading its tensors.

    Keys: ``path``, ``format``, ``version``, ``bytes`` (file size), ``height``,
    ``width``, ``channels``, ``num_lights``, ``raw_bytes``, ``ratio``,
    ``model`` (kind and configuration), ``num_latents``, ``color``, ``transfer``,
    ``quant``, ``spatial``, ``spatial_rank``, ``coefficients``, ``tiles`` (count
    and rows per tile), ``bytes_by_part`` (stored bytes of model tensors,
    coefficient tiles, spatial tensors, other) and ``num_tensors``.
    """
    r = ContainerReader(path)
    h = FileHeader.from_json(r.meta, str(r.path))
    src = h.source
    parts = {name: r.tensor_bytes(f"{name}/") for name in ("model", "tile", "spatial")}
    return {
        "path": str(r.path),
        "format": FORMAT,
        "version": r.version,
        "bytes": r.size,
        "height": src.height,
        "width": src.width,
        "channels": src.channels,
        "num_lights": src.num_lights,
        "raw_bytes": src.raw_bytes,
        "ratio": (src.raw_bytes / r.size) if src.raw_bytes else None,
        "model": h.model.get("config", {}),
        "num_latents": h.num_latents,
        "color": h.color,
        "transfer": h.transfer,
        "quant": h.quant.get("dtype"),
        "spatial": h.spatial_kind,
        "spatial_rank": h.spatial.get("rank"),
        "coefficients": h.coefficients,
        "tiles": {"count": len(h.tiles), "rows": h.tile_rows},
        "bytes_by_part": {
            "model": parts["model"],
            "tiles": parts["tile"],
            "spatial": parts["spatial"],
            "other": r.size - sum(parts.values()),
        },
        "num_tensors": len(r.tensors),
    }
