"""Image codecs for single-channel uint16 planes, one class each, behind :class:`PlaneCodec`.

A codec has quality ``levels`` from the coarsest to the finest (the last is
lossless, ``None``); ``encode(image, level) -> bytes`` and ``decode(data, shape,
level) -> uint16 array``. Every codec also takes the levels ``"zq1"`` ..
``"zq15"``: uniform quantisation to that many bits, then zstd (at high rates,
on noise-like planes, they beat a transform codec; the allocation measures
both families), and ``"lq1"`` .. ``"lq15"``: the same quantisation, then the codec's
own lossless mode (JPEG XL's or JPEG 2000's predictive coders take 20-30 % fewer
bytes than zstd on loewenkopf's quantised planes; the JPEG XL and JPEG 2000 defaults
offer ``lq`` in place of ``zq``, which older files still use).

The registry :data:`CODECS` (name -> instance with the default levels and
effort) is what ``encode --codec`` offers; :func:`register_codec` adds one.

* ``jpegxl`` (:class:`JpegXL`): JPEG XL, 16-bit, lossy by butteraugli distance
  (relative to the plane's 16-bit range), or lossless; ``effort`` 1..9.
* ``jpeg2k`` (:class:`Jpeg2k`): OpenJPEG, 16-bit, lossy by a target PSNR (dB
  against the 16-bit peak), or reversible.
* ``zstd`` (:class:`Zstd`): the 16-bit plane bytes, lossless, as the reference.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import TYPE_CHECKING, ClassVar

from ...infra.errors import BtfError

if TYPE_CHECKING:  # numpy is imported on use: the CLI reads the registry for --help
    import numpy as np

__all__ = [
    "CODECS",
    "DEFAULT_CODEC",
    "Jpeg2k",
    "JpegXL",
    "PlaneCodec",
    "Zstd",
    "get_codec",
    "register_codec",
]

#: A level: a codec's own quality (float), ``"zqB"`` (B-bit quantisation + zstd) or
#: ``None`` (lossless).
Level = float | str | None


@dataclass(frozen=True)
class PlaneCodec:
    """The protocol of a plane codec (subclass it and implement :meth:`_encode`/:meth:`_decode`).

    ``levels`` run from the coarsest to the finest setting; ``None`` is lossless
    (:attr:`lossless_level`), a ``"zqB"`` string is B-bit quantisation + zstd, ``"lqB"``
    B-bit quantisation + the codec's lossless mode;
    :attr:`knob` names what the codec's own (float) levels are. ``effort`` is the
    codec's speed/size trade-off where it has one.
    """

    levels: tuple[Level, ...]
    effort: int | None = None

    #: The registry name (``encode --codec``), stored in the file header.
    name: ClassVar[str] = ""
    #: What the codec's own float levels mean.
    knob: ClassVar[str] = ""
    #: The level that codes losslessly.
    lossless_level: ClassVar[Level] = None
    #: The range of ``effort`` (None: the codec has no effort).
    efforts: ClassVar[tuple[int, int] | None] = None

    def encode(self, image: np.ndarray, level: Level) -> bytes:
        """The codestream of ``image`` (uint16 ``(h, w)``) at ``level``."""
        import numpy as np

        image = np.ascontiguousarray(image, dtype=np.uint16)
        if isinstance(level, str):
            q = _quantize(image, _zq_bits(level))
            if level.startswith("zq"):
                return _zstd(q.tobytes())
            return self._encode(q, None)
        return self._encode(image, level)

    def decode(self, data: bytes, shape: tuple[int, int], level: Level = None) -> np.ndarray:
        """The uint16 ``shape`` image of a codestream :meth:`encode` wrote at ``level``."""
        import numpy as np

        if isinstance(level, str):
            bits = _zq_bits(level)
            if level.startswith("zq"):
                return _zq_decode(data, bits, shape)
            return _dequantize(self._decode_checked(data, shape), bits)
        return self._decode_checked(data, shape).astype(np.uint16, copy=False)

    def _decode_checked(self, data: bytes, shape: tuple[int, int]) -> np.ndarray:
        import numpy as np

        out = np.asarray(self._decode(data, tuple(shape)))
        if out.shape != tuple(shape):
            raise BtfError(f"plane codestream: decoded {out.shape}, expected {tuple(shape)}")
        return out

    def with_levels(self, levels: tuple[Level, ...]) -> PlaneCodec:
        """The same codec on another level list (a file's stored levels); refuses unknown
        ``"zq"``/``"lq"`` levels."""
        for v in levels:
            if isinstance(v, str):
                _zq_bits(v)
        return replace(self, levels=tuple(levels))

    def with_effort(self, effort: int) -> PlaneCodec:
        """The same codec at ``effort``; one-line error if it has none or it is out of range."""
        if self.efforts is None or not self.efforts[0] <= int(effort) <= self.efforts[1]:
            have = [c for c in CODECS.values() if c.efforts is not None]
            ranges = ", ".join(f"{c.name} {c.efforts[0]}..{c.efforts[1]}" for c in have)
            raise BtfError(f"codec_effort {effort}: only {ranges} has an effort")
        return replace(self, effort=int(effort))

    # -- what a codec implements ------------------------------------------------
    def _encode(self, image: np.ndarray, level: float | None) -> bytes:
        raise NotImplementedError

    def _decode(self, data: bytes, shape: tuple[int, int]) -> np.ndarray:
        raise NotImplementedError


@dataclass(frozen=True)
class JpegXL(PlaneCodec):
    """JPEG XL (``imagecodecs``, libjxl), one thread per plane."""

    name: ClassVar[str] = "jpegxl"
    knob: ClassVar[str] = "distance"
    efforts: ClassVar[tuple[int, int] | None] = (1, 9)

    def _encode(self, image, level):
        import imagecodecs as ic

        if level is None:
            return ic.jpegxl_encode(image, lossless=True, effort=self.effort, numthreads=1)
        return ic.jpegxl_encode(image, distance=level, effort=self.effort, numthreads=1)

    def _decode(self, data, shape):
        import imagecodecs as ic

        return ic.jpegxl_decode(data, numthreads=1)


@dataclass(frozen=True)
class Jpeg2k(PlaneCodec):
    """JPEG 2000 (``imagecodecs``, OpenJPEG): lossy by target PSNR, or reversible."""

    name: ClassVar[str] = "jpeg2k"
    knob: ClassVar[str] = "psnr_db"

    def _encode(self, image, level):
        import imagecodecs as ic

        if level is None:
            return ic.jpeg2k_encode(image, reversible=True, numthreads=1)
        return ic.jpeg2k_encode(image, level=level, numthreads=1)

    def _decode(self, data, shape):
        import imagecodecs as ic

        return ic.jpeg2k_decode(data, numthreads=1)


@dataclass(frozen=True)
class Zstd(PlaneCodec):
    """The little-endian 16-bit plane bytes through zstd (lossless only, besides ``zq``)."""

    name: ClassVar[str] = "zstd"
    knob: ClassVar[str] = "lossless"

    def _encode(self, image, level):
        import zstandard

        return zstandard.ZstdCompressor(level=9).compress(image.astype("<u2").tobytes())

    def _decode(self, data, shape):
        import numpy as np
        import zstandard

        out = np.frombuffer(zstandard.ZstdDecompressor().decompress(data), dtype="<u2")
        if out.size != shape[0] * shape[1]:
            raise BtfError(f"plane codestream: {out.size} values, expected {shape[0] * shape[1]}")
        return out.reshape(shape)


def _zq_bits(level: str) -> int:
    if level[:2] not in ("zq", "lq") or not level[2:].isdigit() or not 1 <= int(level[2:]) <= 15:
        raise BtfError(f"plane level {level!r}: expected zq1..zq15 or lq1..lq15")
    return int(level[2:])


def _quantize(image: np.ndarray, bits: int) -> np.ndarray:
    """The top ``bits`` of each 16-bit value (rounded): uint8 up to 8 bits, else uint16."""
    import numpy as np

    shift = 16 - bits
    q = (image.astype(np.uint32) + (1 << (shift - 1))) >> shift
    return np.minimum(q, (1 << bits) - 1).astype(np.uint8 if bits <= 8 else "<u2")


def _dequantize(q: np.ndarray, bits: int) -> np.ndarray:
    import numpy as np

    if int(q.max(initial=0)) >= 1 << bits:
        raise BtfError(f"plane codestream: values beyond {bits} bits (a damaged file)")
    return (q.astype(np.uint32) << (16 - bits)).astype(np.uint16)


def _zstd(data: bytes) -> bytes:
    import zstandard

    return zstandard.ZstdCompressor(level=9).compress(data)


def _zq_decode(data: bytes, bits: int, shape: tuple[int, int]) -> np.ndarray:
    import numpy as np
    import zstandard

    dtype = np.uint8 if bits <= 8 else np.dtype("<u2")
    q = np.frombuffer(zstandard.ZstdDecompressor().decompress(data), dtype=dtype)
    if q.size != shape[0] * shape[1]:
        raise BtfError(f"plane codestream: {q.size} values, expected {shape[0] * shape[1]}")
    return (q.astype(np.uint32) << (16 - bits)).astype(np.uint16).reshape(shape)


#: Uniform quantisation + zstd levels, a second family next to the codec's own.
_ZQ_LEVELS = ("zq5", "zq6", "zq7", "zq8", "zq9", "zq10", "zq12")
#: The same quantisations coded by the codec's lossless mode (JPEG XL, JPEG 2000).
_LQ_LEVELS = tuple("l" + z[1:] for z in _ZQ_LEVELS)
#: JPEG XL distances (butteraugli units relative to the plane's 16-bit range).
_JXL_DISTANCES = (25.0, 15.0, 10.0, 6.0, 4.0, 2.5, 1.5, 1.0, 0.6, 0.35, 0.2, 0.1, 0.05)
#: OpenJPEG target PSNRs (dB against the 16-bit peak).
_J2K_PSNRS = (30.0, 36.0, 42.0, 48.0, 54.0, 60.0, 66.0, 72.0, 78.0, 84.0)

#: The registry: name -> the codec with its default levels (and effort).
CODECS: dict[str, PlaneCodec] = {}
DEFAULT_CODEC = "jpegxl"


def register_codec(codec: PlaneCodec) -> PlaneCodec:
    """Add ``codec`` (an instance with its default levels) to :data:`CODECS` under its name."""
    CODECS[codec.name] = codec
    return codec


register_codec(JpegXL((*_JXL_DISTANCES, *_LQ_LEVELS, None), effort=3))
register_codec(Jpeg2k((*_J2K_PSNRS, *_LQ_LEVELS, None)))
register_codec(Zstd((*_ZQ_LEVELS, None)))


def get_codec(name: str, *, effort: int | None = None) -> PlaneCodec:
    """The codec ``name`` of :data:`CODECS` (``effort`` overrides its default).

    >>> get_codec("jpegxl").knob
    'distance'
    >>> import numpy as np
    >>> get_codec("zstd").decode(get_codec("zstd").encode(np.eye(2), None), (2, 2)).tolist()
    [[1, 0], [0, 1]]
    """
    if name not in CODECS:
        raise BtfError(f"codec: expected one of {', '.join(CODECS)}, got {name!r}")
    codec = CODECS[name]
    return codec if effort is None else codec.with_effort(effort)
