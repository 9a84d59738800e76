"""The codec's file header: what a ``.btfc`` records about its source and its stages.

:class:`FileHeader` is the one place that knows the header keys. ``encode``
writes it (:meth:`FileHeader.to_json`, into the container's ``meta``), and
``decode``, ``info`` (:func:`describe`) and the evaluation read it
(:meth:`FileHeader.from_json`). The container (:mod:`btfcompress.codec.container`)
stores it as opaque JSON.

Version 1 carries no version key and stores quantised planes (``quant``).
Version 2 (``"header_version": 2``) stores image-coded planes instead: a
``coding`` entry (:class:`btfcompress.codec.planes.PlaneCoder`: codec, level per
plane, the 16-bit map, the fill of dropped planes, the rotation's counts, and the
codestream ``lengths`` per tile and codestream: one per plane, or with ``coding.streams``
``"level"`` one per level, :mod:`btfcompress.codec.planes.streams`) and no ``quant``.
Version 3 is version 2 with per-texel orders: ``coefficients.texel_groups`` holds
the counts per texel group, the rank of every stored plane and the shape of the
group label map (the tensor ``coding/texel_groups``), see
:mod:`btfcompress.codec.planes.texelorders`. Files without groups are still written as
version 2.
Version 4 (written by :func:`compact_meta`) is version 2 or 3 stored compactly: the
long number lists (:data:`COMPACT_TENSORS`: the light directions, the plane maps'
offset, scale and fill) are container tensors, the JSON holds ``{"tensor": name}``
in their place, ``coding.layout`` records which version it stands for, and the
container stores the JSON zstd-compressed. :func:`expand_meta` turns it back into
that version's JSON, so everything past the reader sees version 2 or 3. The light
directions are stored in 2 int16 per light (:func:`pack_dirs`, within 1e-4 rad; the
encoder fits with the stored directions, :func:`stored_dirs`), the maps as float32
(relative error <= 6e-8; the encoder's PSNR is measured on the decoded file). A model
tensor equal to the light directions is not stored again: ``model.from_source`` names it.
:meth:`FileHeader.from_json` refuses versions it does not know.

Keys, in file order: ``source`` (height, width, channels, num_lights,
light_dirs, color_space, bit_depth, raw_bytes, format, name, and when known files_bytes
and images, the captured images' names packed by :mod:`btfcompress.io.imagenames`), ``color``,
``transfer``, ``model`` (``config`` and the names of its ``tensors``),
``num_latents``, ``quant`` (dtype, per-plane scale, offset, low, high),
``spatial`` (``kind`` "pca" or "none", block, rank, energy), ``tile_rows``,
``tiles`` (``[y0, y1]`` per tile), ``coefficients`` (``per_channel`` counts,
``texel_groups``: None, or the per-texel orders of a version 3 file), ``encoder``
(version and parameters).
"""

from __future__ import annotations

import os
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from ..infra.errors import BtfError
from .container import FORMAT, ContainerReader

__all__ = [
    "HEADER_VERSION",
    "HEADER_VERSION_COMPACT",
    "HEADER_VERSION_GROUPS",
    "FileHeader",
    "SourceInfo",
    "compact_meta",
    "describe",
    "expand_meta",
]

#: The header layout of coded files (1 for ``--quant`` files).
HEADER_VERSION = 2
#: Coded files with per-texel orders (``coefficients.texel_groups``).
HEADER_VERSION_GROUPS = 3
#: Version 2 or 3 with its long lists stored as tensors (:func:`compact_meta`).
HEADER_VERSION_COMPACT = 4
#: Header versions this code reads (version 4 through :func:`expand_meta`).
HEADER_VERSIONS = (1, 2, 3)
#: Storage of the coefficient planes (:class:`~btfcompress.codec.stages.Quantizer`).
QUANT_MODES = ("f32", "f16", "u16", "u8")
_TRANSFERS = ("srgb", "linear")
#: Compact layout: ``(section, key) -> tensor name``. The light directions are stored by
#: :func:`pack_dirs`, the plane maps as one float32 ``(3, P)`` tensor.
COMPACT_TENSORS = {
    ("source", "light_dirs"): "source/light_dirs",
    ("coding", "offset"): "coding/map",
    ("coding", "scale"): "coding/map",
    ("coding", "fill"): "coding/map",
}
_MAP_ROWS = ("offset", "scale", "fill")
#: Octahedral int16 steps: a direction is stored within 1e-4 rad (0.006 degrees).
_OCT = 32767


def pack_dirs(dirs) -> np.ndarray:
    """``(L, 2)`` int16: unit directions ``(L, 3)`` in the octahedral map.

    ``p = (x, y) / (|x| + |y| + |z|)``, folded over the diagonals when ``z < 0``,
    rounded to steps of ``1 / 32767``. :func:`unpack_dirs` inverts it within 1e-4 rad,
    and ``pack_dirs(unpack_dirs(q)) == q``.

    >>> unpack_dirs(pack_dirs([[0.0, 0.0, 1.0], [0.6, 0.0, -0.8]])).round(4).tolist()
    [[0.0, 0.0, 1.0], [0.6, 0.0, -0.8]]
    """
    d = np.asarray(dirs, dtype=np.float64).reshape(-1, 3)
    p = d[:, :2] / np.abs(d).sum(1, keepdims=True)
    low = d[:, 2] < 0
    p[low] = _fold(p[low])
    return np.round(p * _OCT).astype("<i2")


def unpack_dirs(packed: np.ndarray) -> np.ndarray:
    """``(L, 3)`` float64 unit directions of :func:`pack_dirs` output."""
    p = np.asarray(packed, dtype=np.float64).reshape(-1, 2) / _OCT
    z = 1.0 - np.abs(p).sum(1)
    low = z < 0
    p[low] = _fold(p[low])
    v = np.concatenate([p, z[:, None]], 1)
    return v / np.linalg.norm(v, axis=1, keepdims=True)


def _fold(p: np.ndarray) -> np.ndarray:
    sign = np.where(p >= 0, 1.0, -1.0)
    return (1.0 - np.abs(p[:, ::-1])) * sign


def stored_dirs(dirs):
    """The light directions as a compact file stores them, ``(L, 3)`` float64 (a torch
    tensor for a tensor, else an array): the encoder fits with these, so decoding uses
    the same directions.

    >>> stored_dirs(np.array([[0.0, 0.6, 0.8]])).round(4).tolist()
    [[0.0, 0.6, 0.8]]
    """
    from .planes.arrays import as_array, like

    return like(unpack_dirs(pack_dirs(as_array(dirs))), dirs)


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
    #: Bytes on disk of the input files (None: unknown, e.g. an in-memory stack).
    files_bytes: int | None = None
    #: The captured images' names, packed (:func:`btfcompress.io.imagenames.pack`); None
    #: for a source without image files (a ``.btfd``, an array).
    images: dict[str, Any] | list[str] | None = None

    @classmethod
    def of(cls, source, light_dirs) -> SourceInfo:
        """What a stack source (``io.StackSource``) says of itself, with its unit light
        directions (an ``(L, 3)`` array or tensor: whatever has ``tolist``)."""
        return cls(
            height=source.height,
            width=source.width,
            channels=source.channels,
            num_lights=source.num_lights,
            light_dirs=light_dirs.tolist(),
            color_space=source.color_space,
            bit_depth=source.bit_depth,
            raw_bytes=source.raw_bytes(),
            format=source.format,
            name=Path(source.path).name,
            files_bytes=source.files_bytes(),
            images=_images(source),
        )


def _images(source) -> dict[str, Any] | list[str] | None:
    """The packed image names of a stack source that read image files, else None."""
    names = (getattr(source, "metadata", None) or {}).get("images")
    if not isinstance(names, list) or len(names) != source.num_lights or not names:
        return None
    from ..io.imagenames import pack

    return pack([str(n) for n in names])


@dataclass
class FileHeader:
    """A ``.btfc`` header (see the module docstring for the keys)."""

    source: SourceInfo
    color: str
    transfer: str
    model: dict[str, Any]
    num_latents: int
    quant: dict[str, Any] | None
    spatial: dict[str, Any]
    tile_rows: int
    tiles: list[list[int]]
    coefficients: dict[str, Any]
    encoder: dict[str, Any] = field(default_factory=dict)
    coding: dict[str, Any] | None = None
    version: int = 1

    def to_json(self) -> dict[str, Any]:
        """The ``meta`` dict, keys in file order (version 1 writes no version key)."""
        out = asdict(self)
        del out["version"]
        for key in ("files_bytes", "images"):
            if out["source"].get(key) is None:
                del out["source"][key]
        if self.coding is None:
            del out["coding"]
        if self.quant is None:
            del out["quant"]
        if self.version != 1:
            out["header_version"] = self.version
        return out

    @classmethod
    def from_json(
        cls,
        meta: dict[str, Any],
        where: str = ".btfc",
        *,
        tensors: dict | None = None,
        check_model: bool = True,
    ) -> FileHeader:
        """Parse and :meth:`validate` a ``meta`` dict; one-line :class:`BtfError` if bad.

        The one validator of a ``.btfc`` header. With the container's ``tensors``
        table (reading a file's values), :func:`btfcompress.codec.limits.check_btfc_meta`
        first checks what the header declares against the limits and the stored
        tensors, before anything is parsed or allocated, and
        :func:`~btfcompress.codec.limits.check_texel_map` the label map after the fields.
        ``check_model=False``: the model kind is not checked (that imports the light
        models, and torch), for a reader that does not build the model
        (:func:`btfcompress.codec.coded.decoded_planes`).
        """
        if tensors is not None:
            from .limits import check_btfc_meta, check_btfc_sizes

            (check_btfc_meta if check_model else check_btfc_sizes)(meta, tensors, where)
        if not isinstance(meta, dict):
            raise BtfError(f"{where}: the header is not a JSON object")
        version = meta.get("header_version", 1)
        if version not in HEADER_VERSIONS:
            raise BtfError(
                f"{where}: header version {version!r} needs a newer btfcompress "
                f"(this one reads {', '.join(map(str, HEADER_VERSIONS))})"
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
                    files_bytes=src.get("files_bytes"),
                    images=src.get("images"),
                ),
                color=meta["color"],
                transfer=meta.get("transfer", "linear"),
                model=dict(meta["model"]),
                num_latents=int(meta["num_latents"]),
                quant=dict(meta["quant"]) if version == 1 else meta.get("quant"),
                spatial=dict(meta["spatial"]),
                tile_rows=int(meta.get("tile_rows") or 0),
                tiles=[[int(v) for v in t] for t in meta["tiles"]],
                coefficients=dict(meta["coefficients"]),
                encoder=dict(meta.get("encoder", {})),
                coding=dict(meta["coding"]) if version >= 2 else None,
                version=version,
            )
            header.model["config"]  # noqa: B018  (must exist)
            header.coefficients["texel_groups"]  # noqa: B018
        except (KeyError, TypeError, ValueError) as exc:
            raise BtfError(f"{where}: incomplete .btfc header ({exc!r} missing or bad)") from None
        header.validate(where)
        if tensors is not None:
            from .limits import check_texel_map

            check_texel_map(meta, tensors, where)
        return header

    def validate(self, where: str = ".btfc") -> None:
        """Check the fields against each other; one-line :class:`BtfError` naming the field.

        The fields' part of :func:`btfcompress.codec.limits.check_btfc_meta`, the one validator
        of a file's header (which adds the limits and the stored tensors).
        """
        groups = self.coefficients.get("texel_groups")
        if (groups is not None) != (self.version >= HEADER_VERSION_GROUPS):
            raise BtfError(
                f"{where}: texel-group counts come with header version "
                f"{HEADER_VERSION_GROUPS} and only there (this header: version {self.version}, "
                f"texel_groups {'set' if groups is not None else 'missing'})"
            )
        if groups is not None:
            from .planes import check_meta

            if self.coding is None or self.spatial_kind != "none":
                raise BtfError(f"{where}: texel groups need coded planes without spatial PCA")
            check_meta(
                groups,
                where,
                planes=self.num_latents,
                height=self.source.height,
                width=self.source.width,
            )
        if self.transfer not in _TRANSFERS:
            raise BtfError(f"{where}: header transfer {self.transfer!r}, expected srgb or linear")
        if self.coding is None and (self.quant or {}).get("dtype") not in QUANT_MODES:
            raise BtfError(
                f"{where}: header quant dtype {(self.quant or {}).get('dtype')!r} unknown"
            )
        if self.coding is not None:
            lengths = self.coding.get("lengths")
            if not isinstance(lengths, list) or len(lengths) != len(self.tiles):
                raise BtfError(f"{where}: header coding lengths do not match the tiles")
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


def compact_meta(meta: dict[str, Any]) -> tuple[dict[str, Any], dict[str, np.ndarray]]:
    """A version 2 or 3 ``meta`` in the compact layout (version 4), and the tensors to store.

    The lists of :data:`COMPACT_TENSORS` become tensors of their dtype; ``meta`` is
    not changed. Version 1 (``--quant``) files are returned as they are.
    """
    version = meta.get("header_version", 1)
    if version not in (HEADER_VERSION, HEADER_VERSION_GROUPS):
        return meta, {}
    out = {k: (dict(v) if isinstance(v, dict) else v) for k, v in meta.items()}
    tensors = {
        "source/light_dirs": pack_dirs(out["source"]["light_dirs"]),
        "coding/map": np.asarray([out["coding"][k] for k in _MAP_ROWS], dtype="<f4"),
    }
    for (section, key), name in COMPACT_TENSORS.items():
        out[section][key] = {"tensor": name}
    out["coding"]["layout"] = version
    out["header_version"] = HEADER_VERSION_COMPACT
    return out, tensors


def expand_meta(meta: Any, read, where: str = ".btfc") -> Any:
    """The version 2/3 form of a compact (version 4) ``meta``; other versions unchanged.

    ``read(name) -> ndarray`` reads a tensor of the container (``ContainerReader.read``).
    One-line :class:`BtfError` when a reference or its tensor is bad.
    """
    if not isinstance(meta, dict) or meta.get("header_version") != HEADER_VERSION_COMPACT:
        return meta
    out = {k: (dict(v) if isinstance(v, dict) else v) for k, v in meta.items()}
    try:
        layout = out["coding"].pop("layout")
        if layout not in (HEADER_VERSION, HEADER_VERSION_GROUPS):
            raise ValueError(f"layout {layout!r}")
        for (section, key), name in COMPACT_TENSORS.items():
            if out[section][key] != {"tensor": name}:
                raise ValueError(f"{section}.{key}: expected a reference to {name}")
        packed = read("source/light_dirs")
        if packed.dtype.str != "<i2" or packed.ndim != 2 or packed.shape[1] != 2:
            raise ValueError(f"source/light_dirs: {packed.dtype.str} {list(packed.shape)}")
        out["source"]["light_dirs"] = unpack_dirs(packed).tolist()
        maps = read("coding/map")
        if maps.dtype.kind != "f" or maps.ndim != 2 or maps.shape[0] != len(_MAP_ROWS):
            raise ValueError(f"coding/map: {maps.dtype.str} {list(maps.shape)}")
        for row, key in zip(maps.astype(np.float64), _MAP_ROWS):
            out["coding"][key] = row.tolist()
    except (KeyError, TypeError, ValueError, AttributeError) as exc:
        raise BtfError(f"{where}: bad compact .btfc header ({exc})"[:300]) from None
    out["header_version"] = layout
    return out


def describe(path: str | os.PathLike) -> dict[str, Any]:
    """A JSON-able summary of a ``.btfc`` without reading its planes or model (a compact
    file's small header tensors, :data:`COMPACT_TENSORS`, are read).

    Keys: ``path``, ``format``, ``version``, ``bytes`` (file size), ``height``,
    ``width``, ``channels``, ``num_lights``, ``raw_bytes``, ``ratio``, ``files_bytes``,
    ``ratio_vs_files``,
    ``model`` (kind and configuration), ``num_latents``, ``color``, ``transfer``,
    ``quant``, ``coding`` (codec, planes, dropped planes, the stream layout; None for
    ``--quant`` files),
    ``spatial``, ``spatial_rank``, ``coefficients``, ``tiles`` (count
    and rows per tile), ``bytes_by_part`` (stored bytes of model tensors,
    coefficient tiles, spatial tensors, other) and ``num_tensors``.
    """
    from .limits import check_btfc_sizes

    r = ContainerReader(path)
    meta = expand_meta(r.meta, r.read, str(r.path))
    check_btfc_sizes(meta, r.tensors, r.path)  # info refuses the sizes decode refuses
    h = FileHeader.from_json(meta, str(r.path))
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
        "files_bytes": src.files_bytes,
        "ratio_vs_files": (src.files_bytes / r.size) if src.files_bytes else None,
        "model": h.model.get("config", {}),
        "num_latents": h.num_latents,
        "color": h.color,
        "transfer": h.transfer,
        "quant": h.quant.get("dtype") if h.quant else None,
        "coding": None
        if h.coding is None
        else {
            "codec": h.coding.get("codec"),
            "planes": len(h.coding.get("level_index", [])),
            "dropped": sum(1 for v in h.coding.get("level_index", []) if v < 0),
            "streams": h.coding.get("streams", "plane"),
        },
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
