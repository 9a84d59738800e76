"""The encode/decode pipeline: transfer, colour, light basis, spatial stage, quantisation.

Encoding, stage by stage (each invertible where it should be, each a
function or small class here, tested on its own):

0. **Transfer** (:func:`resolve_transfer`, :func:`transfer_forward`): the
   domain the light model fits. ``domain="stored"`` (default) sRGB-encodes
   the linear values of an sRGB capture, so the fit minimises the error on the
   stored scale where PSNR is measured (an error in the shadows is not
   amplified by the sRGB curve afterwards); ``"linear"`` fits radiance. The
   file records the transfer and decoding inverts it, so decoded values are
   always linear.
1. **Colour** (:func:`btfcompress.color.to_decorrelated`): ``rgb`` (identity),
   ``ycbcr`` or ``ycocg``, with separate coefficient counts for luma and
   chroma (``chroma_coeffs``).
2. **Light model** (:mod:`btfcompress.lightmodel`): per-texel latents, stored
   as *coefficient planes* ``(P, H, W)`` in the model's latent order. For an
   analytic basis the projection is one float32 matrix product per distinct
   coefficient count with the float64-built :class:`~btfcompress.fit.FitOperator`
   (no copy of the stack, no loop over texels); data-driven models first
   learn on every texel that fits in :data:`LEARN_ALL_BYTES`, or a sample.
3. **Spatial PCA** (optional, :class:`SpatialPCA`): the planes are cut in
   ``b x b`` texel patches, each patch of all planes one vector of
   ``P b^2`` values; PCA over patches (centred, float64 SVD, signs fixed)
   keeps ``rank`` components, chosen by the user or as the smallest rank
   keeping a target fraction of the variance. The stored planes are then
   the ``rank`` score planes of size ``(H / b, W / b)``.
4. **Quantisation** (:class:`PlaneQuantizer`): ``f32``, ``f16``, ``u16`` or
   ``u8`` per stored plane. For ``u8``/``u16`` each plane has
   ``offset = min`` and ``scale = (max - min) / levels`` (levels 255 or
   65535): ``q = round((x - offset) / scale)``, so the latent error is at most
   ``scale / 2``. ``f16`` has relative error ``<= 2^-11``; ``f32`` stores the
   float32 latents exactly.
5. **Entropy coding**: each row-block tile of quantised planes is compressed
   with zstandard by :mod:`btfcompress.container` (lossless).

Streaming: :func:`encode` walks the input in row blocks
(:meth:`~btfcompress.io.source.StackSource.iter_row_blocks`), spills the
float32 planes to a temporary file with ordinary writes (not a memory map),
then quantises tile by tile; memory is bounded by one row block, whatever the
stack size.

Quantisation bound (:func:`quantization_bound`): with per-plane latent error
``e_p`` (``scale_p / 2`` for u8/u16) an analytic basis reconstructs light
``l`` of channel ``c`` (in the decorrelated space) with error at most
``sum_k |A[l, k]| e_(c, k)``, ``A`` the design matrix; through spatial PCA
``e`` of a latent is ``sum_r |component[r, .]| e_r``; the inverse colour
transform ``M`` maps the bound to ``|M| e``. All in the fitting domain
(linear for linear sources; for ``transfer="srgb"`` multiply by the slope of
the sRGB decoding curve, at most 2.28 on ``[0, 1]``, to bound linear values).

Metrics during encoding (``psnr_db``) are on the input's stored scale,
clipped to ``[0, 1]`` for integer sources, as :mod:`btfcompress.metrics`
defines them.
"""

from __future__ import annotations

import math
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from . import __version__
from .btf import BTF
from .color import (
    COLOR_MODES,
    from_decorrelated,
    linear_to_srgb,
    srgb_to_linear,
    to_decorrelated,
)
from .container import ContainerReader, ContainerWriter
from .errors import BtfError
from .fit import check_finite
from .io.source import StackSource
from .lightmodel import DATA_DRIVEN, BasisModel, LightModel, model_from_state
from .limits import check_btfc_meta
from .progress import progress

__all__ = [
    "QUANT_MODES",
    "CompressedStack",
    "PlaneQuantizer",
    "SpatialPCA",
    "build_light_model",
    "color_forward",
    "color_inverse",
    "decode",
    "encode",
    "open_compressed",
    "project",
    "quantization_bound",
    "reconstruct_planes",
]

QUANT_MODES = ("f32", "f16", "u16", "u8")
_LEVELS = {"u8": 255, "u16": 65535}
_NP_DTYPES = {"f32": np.float32, "f16": np.float16, "u16": np.uint16, "u8": np.uint8}
#: Input bytes per row block when the tile height is chosen automatically.
BLOCK_BYTES = 32 * 2**20
MAX_TILE_ROWS = 64


# --------------------------------------------------------------------------- light model


def _import_bases() -> None:
    from . import bases  # noqa: F401  (registers every basis and light model)


def build_light_model(
    basis: str,
    *,
    channels: int,
    order: int | None = None,
    coeffs: int | None = None,
    chroma_coeffs: int | None = None,
    ridge: float = 0.0,
    options: dict[str, Any] | None = None,
) -> LightModel:
    """The light model for basis ``basis`` with ``channels`` channels.

    Parameters
    ----------
    basis : str
        A registered analytic basis (``legendre-fourier``, ...) or a
        data-driven model name in :data:`btfcompress.lightmodel.DATA_DRIVEN`.
    order, coeffs : int
        Exactly one. ``order`` builds that order's full basis; ``coeffs = K``
        takes the first K functions of a nested basis (the smallest order
        with at least K functions, truncated), or K latents of a data-driven
        model.
    chroma_coeffs : int, optional
        Coefficients for channels 1 and 2 (chroma) when colour is decorrelated;
        channel 0 (luma) gets the full count.
    ridge : float
        Tikhonov weight for analytic fits.
    options : dict
        Extra keyword options: for an analytic basis, its constructor's
        (``constant=True`` for legendre-fourier, ...); for a data-driven one,
        its builder's (``config="tiny"`` for neural, ...).

    >>> m = build_light_model("legendre-fourier", channels=3, coeffs=5, chroma_coeffs=1)
    >>> m.counts, m.basis.order
    ([5, 1, 1], 2)
    """
    _import_bases()
    from .bases import available_bases, get_basis

    options = dict(options or {})
    if (order is None) == (coeffs is None):
        raise BtfError("encode: give exactly one of --order or --coeffs")
    for name, value in (("order", order), ("coeffs", coeffs), ("chroma-coeffs", chroma_coeffs)):
        if value is not None and (
            not isinstance(value, int) or value < (0 if name == "order" else 1)
        ):
            raise BtfError(
                f"encode: --{name} must be an integer >= "
                f"{0 if name == 'order' else 1}, got {value!r}"
            )
    if basis in DATA_DRIVEN:
        if coeffs is None:
            raise BtfError(f"basis {basis!r} is data-driven: give --coeffs K, not --order")
        if chroma_coeffs is not None:
            options["chroma_coeffs"] = chroma_coeffs
        try:
            return DATA_DRIVEN[basis](channels=channels, num_coeffs=coeffs, **options)
        except TypeError as exc:
            raise BtfError(f"basis {basis!r}: {exc}") from None
    if basis not in available_bases():
        names = sorted(set(available_bases()) | set(DATA_DRIVEN))
        raise BtfError(f"unknown basis {basis!r}; expected one of: {', '.join(names)}")
    if order is not None:
        fn = get_basis(basis, order=order, **options)
        count = fn.num_coeffs
    else:
        fn = None
        for trial in range(0, 65):
            try:
                candidate = get_basis(basis, order=trial, **options)
            except BtfError:
                continue
            if candidate.num_coeffs >= coeffs:
                fn = candidate
                break
        if fn is None:
            fn = get_basis(basis, **options)
            if fn.num_coeffs < coeffs:
                raise BtfError(
                    f"basis {basis!r} has {fn.num_coeffs} functions; --coeffs {coeffs} is too many"
                )
        count = coeffs
    counts = [count] * channels
    if chroma_coeffs is not None:
        if channels != 3:
            raise BtfError(f"--chroma-coeffs needs 3 channels, the input has {channels}")
        if chroma_coeffs > fn.num_coeffs:
            raise BtfError(
                f"--chroma-coeffs {chroma_coeffs}: {basis} order has only {fn.num_coeffs} functions"
            )
        counts = [count, chroma_coeffs, chroma_coeffs]
    return BasisModel(fn, counts, ridge=ridge)


def color_forward(values: torch.Tensor, color: str) -> torch.Tensor:
    """The colour stage: :func:`~btfcompress.color.to_decorrelated` minus its offset.

    Removing the constant (YCbCr's 0.5 on chroma) keeps the map linear, so
    black stays 0 and a basis that vanishes at grazing light need not fit a
    constant.

    >>> x = torch.rand(4, 3, dtype=torch.float64)
    >>> bool(torch.allclose(color_inverse(color_forward(x, "ycbcr"), "ycbcr"), x))
    True
    """
    if color == "rgb":
        return values
    zero = to_decorrelated(torch.zeros(1, 3, dtype=values.dtype), color)[0]
    return to_decorrelated(values, color) - zero


def color_inverse(values: torch.Tensor, color: str) -> torch.Tensor:
    """Inverse of :func:`color_forward`."""
    if color == "rgb":
        return values
    zero = to_decorrelated(torch.zeros(1, 3, dtype=values.dtype), color)[0]
    return from_decorrelated(values + zero, color)


#: Where the light model fits: "stored" (the source's own encoding, where PSNR is
#: measured: sRGB for 8-bit captures) or "linear" (linear radiance, for linear relighting).
DOMAINS = ("stored", "linear")


def resolve_transfer(domain: str, color_space: str) -> str:
    """The transfer applied before the colour stage: ``"srgb"`` or ``"linear"`` (identity).

    >>> resolve_transfer("stored", "srgb"), resolve_transfer("stored", "linear")
    ('srgb', 'linear')
    """
    if domain not in DOMAINS:
        raise BtfError(f"--domain: expected one of {', '.join(DOMAINS)}, got {domain!r}")
    return "srgb" if domain == "stored" and color_space == "srgb" else "linear"


def transfer_forward(values: torch.Tensor, transfer: str) -> torch.Tensor:
    """Linear values to the fitting domain (sRGB-encode for ``"srgb"``)."""
    return linear_to_srgb(values) if transfer == "srgb" else values


def transfer_inverse(values: torch.Tensor, transfer: str) -> torch.Tensor:
    """Inverse of :func:`transfer_forward` (negative values clamp to 0 under sRGB)."""
    return srgb_to_linear(values.clamp(min=0.0)) if transfer == "srgb" else values


def project(model: LightModel, dirs: torch.Tensor, values: torch.Tensor) -> torch.Tensor:
    """Coefficient planes of a loaded block.

    Parameters
    ----------
    model : LightModel
        Learned already if data-driven.
    dirs : (L, 3) torch.Tensor
    values : (L, H, W, C) torch.Tensor
        Already colour-decorrelated.

    Returns
    -------
    planes : (P, H, W) torch.Tensor, float32
        Plane ``p`` is latent ``p`` of every texel.

    For a :class:`~btfcompress.lightmodel.BasisModel` this is one float32
    product ``matrix (K, L) @ values (L, H W C)`` per distinct count: the
    same work as one matmul, on the stack as it lies in memory.
    """
    num_lights, h, w, c = values.shape
    if isinstance(model, BasisModel):
        flat = values.reshape(num_lights, h * w * c)
        if flat.dtype != torch.float32:
            flat = flat.to(torch.float32)
        planes = torch.empty(model.num_latents, h * w, dtype=torch.float32)
        for count in sorted(set(model.counts)):
            matrix = model.operator(dirs, count).matrix.to(torch.float32)
            out = torch.matmul(matrix, flat).view(count, h * w, c)
            if all(k == count for k in model.counts):  # one reordering copy, not C
                planes.view(c, count, h * w).copy_(out.permute(2, 0, 1))
                break
            for ch, k in enumerate(model.counts):
                if k == count:
                    planes[model.offsets[ch] : model.offsets[ch] + k] = out[:, :, ch]
        # NaN and Inf propagate through a sum: one cheap pass instead of isfinite()
        if not math.isfinite(float(planes.sum())):
            check_finite(values, "input values")
            raise BtfError("input values: the projection overflowed float32")
        return planes.view(model.num_latents, h, w)
    texels = values.permute(1, 2, 3, 0).reshape(h * w, c, num_lights)
    check_finite(texels, "input values")
    latents = model.encode(dirs, texels)
    return latents.to(torch.float32).T.reshape(model.num_latents, h, w).contiguous()


def reconstruct_planes(
    model: LightModel,
    planes: torch.Tensor,
    dirs: torch.Tensor,
    color: str,
    transfer: str = "linear",
) -> torch.Tensor:
    """Linear values ``(N, H, W, C)`` float32 at ``dirs`` ``(N, 3)`` from planes ``(P, H, W)``."""
    p, h, w = planes.shape
    flat = planes.reshape(p, h * w).to(torch.float32)
    if isinstance(model, BasisModel):
        design = model.basis.evaluate(dirs.to(torch.float64)).to(torch.float32)
        parts = [
            torch.matmul(design[:, :k], flat[o : o + k])
            for o, k in zip(model.offsets, model.counts)
        ]
        out = torch.stack(parts, dim=-1)  # (N, T, C)
    else:
        out = model.decode(flat.T, dirs).to(torch.float32).permute(2, 0, 1)
    out = out.reshape(dirs.shape[0], h, w, -1)
    return transfer_inverse(color_inverse(out, color), transfer)


# --------------------------------------------------------------------------- spatial PCA


def _to_patches(planes: torch.Tensor, block: int) -> torch.Tensor:
    """``(P, H, W)`` -> ``(H/b * W/b, P b b)``, edges padded by replication."""
    p, h, w = planes.shape
    hb, wb = -(-h // block), -(-w // block)
    if (hb * block, wb * block) != (h, w):
        planes = torch.nn.functional.pad(
            planes[None], (0, wb * block - w, 0, hb * block - h), mode="replicate"
        )[0]
    x = planes.reshape(p, hb, block, wb, block).permute(1, 3, 0, 2, 4)
    return x.reshape(hb * wb, p * block * block)


def _from_patches(patches: torch.Tensor, p: int, h: int, w: int, block: int) -> torch.Tensor:
    hb, wb = -(-h // block), -(-w // block)
    x = patches.reshape(hb, wb, p, block, block).permute(2, 0, 3, 1, 4)
    return x.reshape(p, hb * block, wb * block)[:, :h, :w]


@dataclass
class SpatialPCA:
    """PCA over ``block x block`` patches of all coefficient planes.

    Attributes
    ----------
    block : int
    mean : (D,) torch.Tensor, float32, ``D = P * block^2``
    components : (R, D) torch.Tensor, float32, orthonormal rows
    energy : float
        Fraction of the sample's variance the ``R`` components keep.
    """

    block: int
    mean: torch.Tensor
    components: torch.Tensor
    energy: float

    @property
    def rank(self) -> int:
        return int(self.components.shape[0])

    @classmethod
    def learn(
        cls,
        patches: torch.Tensor,
        *,
        block: int,
        rank: int | None = None,
        energy: float | None = None,
    ) -> SpatialPCA:
        """Fit on sample patches ``(N, D)``; ``rank`` given, or the smallest keeping ``energy``.

        >>> x = torch.randn(500, 2) @ torch.tensor([[3.0, 0, 0, 0], [0, 1.0, 0, 0]])
        >>> pca = SpatialPCA.learn(x, block=1, energy=0.999)
        >>> pca.rank, round(pca.energy, 6)
        (2, 1.0)
        """
        x = patches.to(torch.float64)
        mean = x.mean(dim=0)
        _, s, vt = torch.linalg.svd(x - mean, full_matrices=False)
        var = s.square()
        total = float(var.sum())
        cum = (torch.cumsum(var, 0) / total) if total > 0 else torch.ones_like(var)
        if rank is None:
            if energy is None or not 0 < energy <= 1:
                raise BtfError(
                    f"spatial PCA: expected a rank or an energy in (0, 1], got {energy!r}"
                )
            rank = (
                int(torch.searchsorted(cum, torch.tensor(energy, dtype=torch.float64) - 1e-12)) + 1
            )
        if rank < 1 or rank > x.shape[1]:
            raise BtfError(f"--spatial-rank {rank}: expected 1..{x.shape[1]} (planes x block^2)")
        rank = min(rank, vt.shape[0])
        comps = vt[:rank]
        sign = torch.sign(comps.gather(1, comps.abs().argmax(1, keepdim=True)))
        comps = comps * torch.where(sign == 0, 1.0, sign)
        return cls(
            block=block,
            mean=mean.to(torch.float32),
            components=comps.to(torch.float32),
            energy=float(cum[rank - 1]),
        )

    def forward(self, planes: torch.Tensor) -> torch.Tensor:
        """Planes ``(P, H, W)`` -> score planes ``(R, H/b, W/b)`` (rounded up)."""
        _, h, w = planes.shape
        scores = (_to_patches(planes, self.block) - self.mean) @ self.components.T
        return scores.T.reshape(self.rank, -(-h // self.block), -(-w // self.block))

    def inverse(
        self, scores: torch.Tensor, *, planes: int, height: int, width: int
    ) -> torch.Tensor:
        """Score planes ``(R, hb, wb)`` -> planes ``(planes, height, width)``."""
        patches = scores.reshape(self.rank, -1).T @ self.components + self.mean
        return _from_patches(patches, planes, height, width, self.block)


# --------------------------------------------------------------------------- quantisation


@dataclass
class PlaneQuantizer:
    """Per-plane quantisation of ``(Q, ...)`` float planes.

    ``scale`` and ``offset`` are float64 ``(Q,)``; ``x ~ q * scale + offset``.

    >>> x = torch.tensor([[0.0, 0.5, 1.0], [-2.0, 0.0, 2.0]])
    >>> qz = PlaneQuantizer.from_range("u8", x.amin(1).double(), x.amax(1).double())
    >>> q = qz.quantize(x)
    >>> err = (qz.dequantize(q) - x).abs().amax(1).double()
    >>> q.dtype, bool((err <= qz.half_steps(x.amin(1), x.amax(1))).all())
    (dtype('uint8'), True)
    """

    mode: str
    scale: torch.Tensor
    offset: torch.Tensor

    @classmethod
    def from_range(cls, mode: str, low: torch.Tensor, high: torch.Tensor) -> PlaneQuantizer:
        if mode not in QUANT_MODES:
            raise BtfError(f"--quant: expected one of {', '.join(QUANT_MODES)}, got {mode!r}")
        low, high = low.to(torch.float64), high.to(torch.float64)
        if mode in _LEVELS:
            span = high - low
            scale = torch.where(span > 0, span / _LEVELS[mode], torch.ones_like(span))
            return cls(mode, scale, low.clone())
        if mode == "f16" and bool((torch.maximum(low.abs(), high.abs()) > 65504).any()):
            raise BtfError("--quant f16: latents exceed the float16 range (65504); use f32 or u16")
        return cls(mode, torch.ones_like(low), torch.zeros_like(low))

    def _shape(self, t: torch.Tensor, ndim: int) -> torch.Tensor:
        return t.reshape(-1, *([1] * (ndim - 1)))

    def quantize(self, planes: torch.Tensor) -> np.ndarray:
        """Float planes ``(Q, ...)`` -> a numpy array of the stored dtype."""
        if self.mode in _LEVELS:
            x = planes.to(torch.float64)
            q = torch.round(
                (x - self._shape(self.offset, x.ndim)) / self._shape(self.scale, x.ndim)
            )
            q = q.clamp(0, _LEVELS[self.mode]).to(torch.int32).numpy()
            return q.astype(_NP_DTYPES[self.mode])
        return planes.to(torch.float32).numpy().astype(_NP_DTYPES[self.mode])

    def dequantize(self, stored: np.ndarray) -> torch.Tensor:
        """Stored planes -> float32 planes."""
        x = torch.from_numpy(np.asarray(stored).astype(np.float32))
        if self.mode in _LEVELS:
            x64 = x.to(torch.float64)
            x = x64 * self._shape(self.scale, x.ndim) + self._shape(self.offset, x.ndim)
            x = x.to(torch.float32)
        return x

    def half_steps(self, low: torch.Tensor, high: torch.Tensor) -> torch.Tensor:
        """Bound ``(Q,)`` float64 on ``|dequantize(quantize(x)) - x|`` per plane.

        u8/u16: ``scale / 2``; f16: ``2^-11 max|x|``; f32: 0 (the float32
        latents are stored as they are). The float32 rounding of the
        dequantised value (``2^-24 max|x|``) is included.
        """
        magnitude = torch.maximum(low.abs(), high.abs()).to(torch.float64)
        rounding = magnitude * 2.0**-24
        if self.mode in _LEVELS:
            return self.scale / 2 + rounding
        if self.mode == "f16":
            return magnitude * 2.0**-11 + rounding
        return torch.zeros_like(self.scale)


# --------------------------------------------------------------------------- encode


class _MemorySource(StackSource):
    """A loaded :class:`~btfcompress.btf.BTF` behind the streaming interface."""

    def read_rows(self, y0: int, y1: int) -> torch.Tensor:
        return self._btf.values[:, y0:y1]


def as_source(data: BTF | StackSource) -> StackSource:
    """A :class:`StackSource` for a loaded BTF (or ``data`` itself)."""
    if isinstance(data, StackSource):
        return data
    src = _MemorySource(
        path=str(data.metadata.get("source", "<memory>")),
        format="memory",
        light_dirs=data.light_dirs,
        height=data.height,
        width=data.width,
        channels=data.channels,
        color_space=data.color_space,
        bit_depth=data.bit_depth,
        metadata=dict(data.metadata),
        mask=data.mask,
    )
    src._btf = data
    return src


def _release(source: StackSource, y0: int, y1: int) -> None:
    release = getattr(source, "release_rows", None)
    if release is not None:
        release(y0, y1)


def _stored_scale(values: torch.Tensor, color_space: str, bit_depth: int) -> torch.Tensor:
    from .metrics import to_stored_scale

    return to_stored_scale(values, color_space=color_space, bit_depth=bit_depth)


#: Data-driven models learn on every texel when the values fit in this many bytes.
LEARN_ALL_BYTES = 2 << 30


def _sample_texels(
    source: StackSource, count: int | None, color: str, transfer: str, *, seed: int = 0
) -> torch.Tensor:
    """Texels ``(T, C, L)`` to learn from, decorrelated, in one pass over the rows.

    ``count=None`` takes every texel when they fit in :data:`LEARN_ALL_BYTES`, else
    as many as fit. Otherwise about ``count`` texels from evenly spaced rows. The
    rows are read in row blocks: for image stacks a row read decodes every image,
    so one row at a time would decode the stack once per row.
    """
    total = source.height * source.width
    per_texel = source.channels * source.num_lights * 4
    if count is None:
        count = max(1, min(total, LEARN_ALL_BYTES // per_texel))
    gen = torch.Generator().manual_seed(seed)
    if total <= count:
        wanted = set(range(source.height))
    else:
        num_rows = min(source.height, max(1, math.ceil(count / source.width) * 4))
        wanted = set(np.linspace(0, source.height - 1, num_rows).round().astype(int).tolist())
    parts = []
    for y0, y1, block in source.iter_row_blocks(_tile_rows(source, 1, None)):
        _release(source, y0, y1)
        keep = [y - y0 for y in range(y0, y1) if y in wanted]
        if keep:
            rows = block[:, keep]  # (L, R, W, C)
            parts.append(rows.permute(1, 2, 3, 0).reshape(-1, source.channels, source.num_lights))
    texels = torch.cat(parts)
    if texels.shape[0] > count:
        texels = texels[torch.randperm(texels.shape[0], generator=gen)[:count]]
    check_finite(texels, "input values")
    texels = transfer_forward(texels.permute(0, 2, 1), transfer)
    return color_forward(texels, color).permute(0, 2, 1).contiguous()


def _tile_rows(source: StackSource, block: int, tile_rows: int | None) -> int:
    if tile_rows is None:
        row_bytes = source.num_lights * source.width * source.channels * 4
        tile_rows = max(1, min(MAX_TILE_ROWS, BLOCK_BYTES // max(1, row_bytes)))
    if tile_rows < 1:
        raise BtfError(f"tile rows: expected >= 1, got {tile_rows}")
    return max(block, tile_rows // block * block)


class _Spill:
    """Float32 tiles written to and read back from a temporary file (no memory map)."""

    def __init__(self, directory: str):
        self.file = tempfile.TemporaryFile(dir=directory)  # noqa: SIM115
        self.index: list[tuple[int, tuple[int, ...]]] = []

    def append(self, planes: torch.Tensor) -> None:
        array = planes.contiguous().numpy()
        self.index.append((self.file.tell(), tuple(array.shape)))
        self.file.write(array.tobytes())

    def __getitem__(self, i: int) -> torch.Tensor:
        offset, shape = self.index[i]
        out = np.empty(shape, dtype=np.float32)
        self.file.seek(offset)
        self.file.readinto(memoryview(out).cast("B"))
        self.file.seek(0, 2)
        return torch.from_numpy(out)

    def close(self) -> None:
        self.file.close()


def encode(
    data: BTF | StackSource,
    path: str | Path,
    *,
    basis: str,
    order: int | None = None,
    coeffs: int | None = None,
    chroma_coeffs: int | None = None,
    quant: str = "u8",
    color: str = "rgb",
    domain: str = "stored",
    ridge: float = 0.0,
    spatial_rank: int | None = None,
    spatial_energy: float | None = None,
    spatial_block: int = 4,
    tile_rows: int | None = None,
    learn_texels: int | None = None,
    spatial_samples: int = 20000,
    model_options: dict[str, Any] | None = None,
    quiet: bool | None = None,
) -> dict[str, Any]:
    """Compress a light stack to a ``.btfc`` file, streaming it in row blocks.

    Parameters
    ----------
    data : BTF or StackSource
        The input; a :class:`StackSource` is read a row block at a time.
    path : str or Path
        Output ``.btfc``, written atomically.
    basis, order, coeffs, chroma_coeffs, ridge, model_options
        The light model, see :func:`build_light_model`.
    quant : {"f32", "f16", "u16", "u8"}
    color : {"rgb", "ycbcr", "ycocg"}
    domain : {"stored", "linear"}
        Where the light model fits. ``"stored"`` (default) fits the source's own
        encoding: sRGB values for sRGB captures, which is where PSNR is measured,
        and errors in shadows are not amplified by the sRGB curve (on RealRTI
        item3, legendre-fourier order 3 + constant: 30.2 dB held-out against
        23.1 dB when fitted on linear values). ``"linear"`` fits linear radiance,
        so decoded images combine linearly under several lights.
    spatial_rank, spatial_energy : optional
        Turn on spatial PCA with this rank, or the smallest rank keeping
        this fraction of the patch variance.
    spatial_block : int
        Patch side ``b`` of the spatial PCA.
    tile_rows : int, optional
        Rows per random-access tile (default: about 32 MB of input, at most 64).
    learn_texels : int, optional
        Texels a data-driven model learns from; default every texel when they
        fit in :data:`LEARN_ALL_BYTES` (2 GiB), else an even sample of that size.
    spatial_samples : int
        Sample size for learning the spatial PCA.

    Returns
    -------
    report : dict
        ``basis``, ``num_coeffs`` (latents per texel), ``counts``, ``bytes``
        (file size), ``raw_bytes``, ``ratio``, ``psnr_db`` and ``rmse`` (fitted
        lights, stored scale), ``encode_seconds``, ``quant``, ``color``,
        ``spatial_rank``, ``spatial_energy``, ``tiles``, ``path``.
    """
    start = time.perf_counter()
    source = as_source(data)
    path = Path(path)
    if quant not in QUANT_MODES:
        raise BtfError(f"--quant: expected one of {', '.join(QUANT_MODES)}, got {quant!r}")
    if source.height * source.width * source.num_lights == 0:
        raise BtfError(
            f"{source.path}: empty stack ({source.num_lights} lights of "
            f"{source.height}x{source.width} texels)"
        )
    transfer = resolve_transfer(domain, source.color_space)
    if color not in COLOR_MODES:
        raise BtfError(f"--color: expected one of {', '.join(COLOR_MODES)}, got {color!r}")
    if color != "rgb" and source.channels != 3:
        raise BtfError(f"--color {color}: needs 3 channels, {source.path} has {source.channels}")
    spatial = spatial_rank is not None or spatial_energy is not None
    if spatial and (not isinstance(spatial_block, int) or spatial_block < 1):
        raise BtfError(f"--spatial-block: expected an integer >= 1, got {spatial_block!r}")
    _check_output(path)
    dirs = source.light_dirs.to(torch.float64)
    model = build_light_model(
        basis,
        channels=source.channels,
        order=order,
        coeffs=coeffs,
        chroma_coeffs=chroma_coeffs,
        ridge=ridge,
        options=model_options,
    )
    if isinstance(model, BasisModel):
        for count in sorted(set(model.counts)):
            model.operator(dirs, count)  # refuses ill-posed fits before any work
    if model.data_driven:
        model.learn(dirs, _sample_texels(source, learn_texels, color, transfer))
    block = spatial_block if spatial else 1
    rows = _tile_rows(source, block, tile_rows)
    num_tiles = -(-source.height // rows)
    p = model.num_latents
    spill_dir = str(path.parent) if str(path.parent) else "."
    latents = _Spill(spill_dir)
    scores = None
    try:
        low = torch.full((p,), math.inf, dtype=torch.float64)
        high = torch.full((p,), -math.inf, dtype=torch.float64)
        patch_sample = []
        gen = torch.Generator().manual_seed(0)
        total_patches = -(-source.height // block) * -(-source.width // block)
        tiles = []
        for y0, y1, values in progress(
            source.iter_row_blocks(rows), desc="project", total=num_tiles, quiet=quiet
        ):
            planes = project(model, dirs, color_forward(transfer_forward(values, transfer), color))
            del values
            _release(source, y0, y1)
            latents.append(planes)
            tiles.append([y0, y1])
            flat = planes.reshape(p, -1)
            low = torch.minimum(low, flat.amin(1).to(torch.float64))
            high = torch.maximum(high, flat.amax(1).to(torch.float64))
            if spatial:
                patches = _to_patches(planes, block)
                take = min(
                    patches.shape[0], math.ceil(spatial_samples * patches.shape[0] / total_patches)
                )
                idx = torch.randperm(patches.shape[0], generator=gen)[:take]
                patch_sample.append(patches[idx].clone())
        pca = None
        stored = latents
        if spatial:
            pca = SpatialPCA.learn(
                torch.cat(patch_sample), block=block, rank=spatial_rank, energy=spatial_energy
            )
            scores = _Spill(spill_dir)
            low = torch.full((pca.rank,), math.inf, dtype=torch.float64)
            high = torch.full((pca.rank,), -math.inf, dtype=torch.float64)
            for i in progress(range(num_tiles), desc="spatial", quiet=quiet):
                s = pca.forward(latents[i])
                scores.append(s)
                flat = s.reshape(pca.rank, -1)
                low = torch.minimum(low, flat.amin(1).to(torch.float64))
                high = torch.maximum(high, flat.amax(1).to(torch.float64))
            stored = scores
        quantizer = PlaneQuantizer.from_range(quant, low, high)
        sse, count = 0.0, 0
        with ContainerWriter(path) as writer:
            config, tensors = model.state()
            for name, tensor in tensors.items():
                writer.add(f"model/{name}", torch.as_tensor(tensor).detach().cpu().numpy())
            if pca is not None:
                writer.add("spatial/mean", pca.mean.numpy())
                writer.add("spatial/components", pca.components.numpy())
            for i, (y0, y1) in enumerate(progress(tiles, desc="quantise", quiet=quiet)):
                q = quantizer.quantize(stored[i])
                writer.add(f"tile/{i:06d}", q)
                rec = quantizer.dequantize(q)
                if pca is not None:
                    rec = pca.inverse(rec, planes=p, height=y1 - y0, width=source.width)
                out = reconstruct_planes(model, rec, dirs, color, transfer)
                ref = source.read_rows(y0, y1)
                _release(source, y0, y1)
                diff = _stored_scale(out, source.color_space, source.bit_depth) - _stored_scale(
                    ref, source.color_space, source.bit_depth
                )
                sse += float(diff.square_().sum(dtype=torch.float64))
                count += diff.numel()
                del out, ref, diff
            counts = list(model.counts) if isinstance(model, BasisModel) else None
            writer.meta.update(
                {
                    "source": {
                        "height": source.height,
                        "width": source.width,
                        "channels": source.channels,
                        "num_lights": source.num_lights,
                        "light_dirs": dirs.tolist(),
                        "color_space": source.color_space,
                        "bit_depth": source.bit_depth,
                        "raw_bytes": source.raw_bytes(),
                        "format": source.format,
                        "name": Path(source.path).name,
                    },
                    "color": color,
                    "transfer": transfer,
                    "model": {"config": config, "tensors": sorted(tensors)},
                    "num_latents": p,
                    "quant": {
                        "dtype": quant,
                        "scale": quantizer.scale.tolist(),
                        "offset": quantizer.offset.tolist(),
                        "low": low.tolist(),
                        "high": high.tolist(),
                    },
                    "spatial": (
                        {"kind": "pca", "block": block, "rank": pca.rank, "energy": pca.energy}
                        if pca is not None
                        else {"kind": "none", "block": 1, "rank": None}
                    ),
                    "tile_rows": rows,
                    "tiles": tiles,
                    "coefficients": {"per_channel": counts, "texel_groups": None},
                    "encoder": {
                        "btfcompress": __version__,
                        "basis": basis,
                        "order": order,
                        "coeffs": coeffs,
                        "chroma_coeffs": chroma_coeffs,
                        "ridge": ridge,
                    },
                }
            )
    finally:
        latents.close()
        if scores is not None:
            scores.close()
    size = path.stat().st_size
    mse = sse / max(count, 1)
    return {
        "basis": basis,
        "num_coeffs": p,
        "counts": counts,
        "bytes": size,
        "raw_bytes": source.raw_bytes(),
        "ratio": source.raw_bytes() / size,
        "psnr_db": _psnr(mse),
        "rmse": math.sqrt(mse),
        "lights": "fitted",
        "encode_seconds": time.perf_counter() - start,
        "quant": quant,
        "color": color,
        "spatial_rank": None if pca is None else pca.rank,
        "spatial_energy": None if pca is None else pca.energy,
        "tiles": len(tiles),
        "path": str(path),
    }


def _psnr(mse: float) -> float | None:
    from .metrics import psnr_from_mse

    return psnr_from_mse(mse)


def _check_output(path: Path) -> None:
    parent = path.parent if str(path.parent) else Path(".")
    if not parent.is_dir():
        raise BtfError(f"{path}: cannot write, directory {parent} does not exist")
    if path.is_dir():
        raise BtfError(f"{path}: is a directory, expected a .btfc file path")
    try:  # fail before any work, not after minutes of encoding
        with tempfile.TemporaryFile(dir=parent):
            pass
    except OSError as exc:
        raise BtfError(f"{path}: cannot write in {parent} ({exc.strerror})") from None


# --------------------------------------------------------------------------- decode


class CompressedStack:
    """A ``.btfc`` opened for decoding: the header and light model now, tiles on request.

    Attributes
    ----------
    height, width, channels, num_lights : int
    light_dirs : (L, 3) torch.Tensor
        The fitted lights.
    model : LightModel
    color : str
    """

    def __init__(self, path: str | Path):
        _import_bases()
        self.reader = ContainerReader(path)
        self.path = self.reader.path
        meta = self.reader.meta
        check_btfc_meta(meta, self.reader.tensors, self.path)  # sizes and kind, before reading
        try:
            src = meta["source"]
            self.height, self.width = int(src["height"]), int(src["width"])
            self.channels, self.num_lights = int(src["channels"]), int(src["num_lights"])
            self.light_dirs = torch.tensor(src["light_dirs"], dtype=torch.float64)
            self.color_space, self.bit_depth = src["color_space"], int(src["bit_depth"])
            self.color = meta["color"]
            self.transfer = meta.get("transfer", "linear")
            self.num_latents = int(meta["num_latents"])
            quant = meta["quant"]
            self.quantizer = PlaneQuantizer(
                quant["dtype"],
                torch.tensor(quant["scale"], dtype=torch.float64),
                torch.tensor(quant["offset"], dtype=torch.float64),
            )
            self.quant_low = torch.tensor(quant["low"], dtype=torch.float64)
            self.quant_high = torch.tensor(quant["high"], dtype=torch.float64)
            self.tiles = [tuple(int(v) for v in t) for t in meta["tiles"]]
            spatial = meta["spatial"]
            texel_groups = meta["coefficients"]["texel_groups"]
            model_meta = meta["model"]
        except (KeyError, TypeError, ValueError) as exc:
            raise BtfError(
                f"{self.path}: incomplete .btfc header ({exc!r} missing or bad)"
            ) from None
        if texel_groups is not None:
            raise BtfError(
                f"{self.path}: per-texel-group coefficient counts need a newer btfcompress"
            )
        tensors = {
            name: torch.from_numpy(self.reader.read(f"model/{name}"))
            for name in model_meta.get("tensors", [])
        }
        self.model = model_from_state(model_meta["config"], tensors)
        self.spatial = None
        if spatial.get("kind") == "pca":
            self.spatial = SpatialPCA(
                block=int(spatial["block"]),
                mean=torch.from_numpy(self.reader.read("spatial/mean")),
                components=torch.from_numpy(self.reader.read("spatial/components")),
                energy=float(spatial["energy"]),
            )

    def _tile_planes(self, i: int) -> torch.Tensor:
        y0, y1 = self.tiles[i]
        planes = self.quantizer.dequantize(self.reader.read(f"tile/{i:06d}"))
        if self.spatial is not None:
            planes = self.spatial.inverse(
                planes, planes=self.num_latents, height=y1 - y0, width=self.width
            )
        return planes

    def planes(self, y0: int = 0, y1: int | None = None) -> torch.Tensor:
        """Dequantised coefficient planes ``(P, y1 - y0, W)`` of rows ``[y0, y1)``.

        Reads only the row-block tiles that overlap the rows.
        """
        y1 = self.height if y1 is None else y1
        if not 0 <= y0 < y1 <= self.height:
            raise BtfError(f"rows [{y0}, {y1}): expected 0 <= y0 < y1 <= {self.height}")
        parts = []
        for i, (t0, t1) in enumerate(self.tiles):
            if t1 <= y0 or t0 >= y1:
                continue
            parts.append(self._tile_planes(i)[:, max(y0, t0) - t0 : min(y1, t1) - t0])
        return torch.cat(parts, dim=1)

    def decode(
        self,
        light_dirs: torch.Tensor | None = None,
        *,
        region: tuple[int, int, int, int] | None = None,
    ) -> BTF:
        """Decoded linear values as a :class:`BTF`.

        Parameters
        ----------
        light_dirs : (N, 3) torch.Tensor, optional
            Default: the fitted lights. Any other directions relight.
        region : (y0, y1, x0, x1), optional
            A texel region; only the tiles covering its rows are read.

        Returns
        -------
        btf : BTF
            ``values`` ``(N, h, w, C)`` float32, with the source's colour space
            and bit depth so :meth:`BTF.stored_values` maps to its stored scale.
        """
        dirs = self.light_dirs if light_dirs is None else torch.as_tensor(light_dirs)
        if dirs.ndim != 2 or dirs.shape[1] != 3:
            raise BtfError(f"light directions: expected shape (N, 3), got {tuple(dirs.shape)}")
        y0, y1, x0, x1 = region if region is not None else (0, self.height, 0, self.width)
        if not (0 <= y0 < y1 <= self.height and 0 <= x0 < x1 <= self.width):
            raise BtfError(
                f"region {region}: expected 0 <= y0 < y1 <= {self.height} and "
                f"0 <= x0 < x1 <= {self.width}"
            )
        planes = self.planes(y0, y1)[:, :, x0:x1]
        values = reconstruct_planes(
            self.model, planes, dirs.to(torch.float64), self.color, self.transfer
        )
        return BTF(
            values=values.contiguous(),
            light_dirs=dirs.to(torch.float64),
            color_space=self.color_space,
            bit_depth=self.bit_depth,
            metadata={"source": str(self.path), "format": "btfc"},
        )

    def iter_row_blocks(self, light_dirs: torch.Tensor | None = None):
        """Yield ``(y0, y1, values (N, rows, W, C))`` per stored tile (bounded memory)."""
        for y0, y1 in self.tiles:
            yield y0, y1, self.decode(light_dirs, region=(y0, y1, 0, self.width)).values


def open_compressed(path: str | Path) -> CompressedStack:
    """Open a ``.btfc`` for decoding (header and light model only)."""
    return CompressedStack(path)


def decode(
    path: str | Path,
    light_dirs: torch.Tensor | None = None,
    *,
    region: tuple[int, int, int, int] | None = None,
) -> BTF:
    """Decode a ``.btfc``: see :meth:`CompressedStack.decode`."""
    return CompressedStack(path).decode(light_dirs, region=region)


def _color_matrix(color: str) -> torch.Tensor:
    """``M`` (3, 3) with ``color_inverse(y) = M y``."""
    return color_inverse(torch.eye(3, dtype=torch.float64), color).T


def quantization_bound(
    stack: CompressedStack, light_dirs: torch.Tensor | None = None
) -> torch.Tensor:
    """Bound ``(N, C)`` on ``|decode - decode without quantisation|`` in the fitting domain.

    The fitting domain is linear unless the file's ``transfer`` is ``"srgb"``;
    then the bound is on the sRGB-encoded values (times 2.28 bounds linear ones).

    See the module docstring for the derivation. Analytic light models only.
    """
    if not isinstance(stack.model, BasisModel):
        raise BtfError("quantization bound: defined for analytic bases only")
    model = stack.model
    dirs = stack.light_dirs if light_dirs is None else torch.as_tensor(light_dirs)
    err = stack.quantizer.half_steps(stack.quant_low, stack.quant_high)  # (Q,)
    if stack.spatial is not None:
        comps = stack.spatial.components.to(torch.float64).abs()  # (R, P b b)
        per = (err @ comps).reshape(stack.num_latents, -1)
        err = per.max(dim=1).values
    design = model.basis.evaluate(dirs.to(torch.float64)).abs()
    per_channel = torch.stack(
        [design[:, :k] @ err[o : o + k] for o, k in zip(model.offsets, model.counts)], dim=1
    )
    if stack.color != "rgb":
        per_channel = per_channel @ _color_matrix(stack.color).abs().T
    return per_channel
