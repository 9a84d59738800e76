"""Decoding a ``.btfc``: the header and light model on open, row-block tiles on request.

Quantisation bound (:func:`quantization_bound`): with per-plane latent error
``e_p`` (``scale_p / 2`` for u8/u16) an analytic basis reconstructs light
``l`` of channel ``c`` (in the decorrelated space) with error at most
``sum_k |A[l, k]| e_(c, k)``, ``A`` the design matrix; through spatial PCA
``e`` of a latent is ``sum_r |component[r, .]| e_r``; the inverse colour
transform ``M`` maps the bound to ``|M| e``. All in the fitting domain
(linear for linear sources; for ``transfer="srgb"`` multiply by the slope of
the sRGB decoding curve, at most :data:`SRGB_MAX_SLOPE` on ``[0, 1]``, to
bound linear values).
"""

from __future__ import annotations

from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import torch

from ..core.btf import BTF
from ..infra.errors import BtfError
from ..infra.threads import get_threads
from ..models import LightModel, model_from_state
from .container import ContainerReader
from .header import FileHeader, expand_meta
from .stages import Colour, Quantizer, SpatialPCA, Transfer

__all__ = [
    "CompressedStack",
    "decode",
    "open_compressed",
    "quantization_bound",
    "reconstruct_planes",
]

#: The largest slope of the sRGB decoding curve on [0, 1]: 2.4 / 1.055 at 1, rounded up.
SRGB_MAX_SLOPE = 2.28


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
    out = model.decode_planes(flat, dirs).reshape(dirs.shape[0], h, w, -1)
    return Transfer(transfer).inverse(Colour(color).inverse(out))


class CompressedStack:
    """A ``.btfc`` opened for decoding: the header and light model now, tiles on request.

    Attributes
    ----------
    header : FileHeader
    height, width, channels, num_lights : int
    light_dirs : (L, 3) torch.Tensor
        The fitted lights.
    model : LightModel
    color, transfer : str
    """

    def __init__(self, path: str | Path):
        self.reader = ContainerReader(path)
        self.path = self.reader.path
        if self.reader.meta.get("kind") == "btfc-multiview":  # codec.multiview
            raise BtfError(
                f"{self.path}: a multi-view .btfc; open it with codec.multiview.open_multiview "
                f"(CLI: decode --view THETA,PHI)"
            )
        # a compact (version 4) header reads its light directions and plane maps first;
        # then validated against the limits and the stored tensors before any other read
        meta = expand_meta(self.reader.meta, self.reader.read, str(self.path))
        self.header = h = FileHeader.from_json(meta, str(self.path), tensors=self.reader.tensors)
        src = h.source
        self.height, self.width = src.height, src.width
        self.channels, self.num_lights = src.channels, src.num_lights
        self.light_dirs = torch.tensor(src.light_dirs, dtype=torch.float64)
        self.color_space, self.bit_depth = src.color_space, src.bit_depth
        self.color, self.transfer = h.color, h.transfer
        self.num_latents = h.num_latents
        self.tiles = [tuple(t) for t in h.tiles]
        self.coder = self.quantizer = None
        if h.coding is not None:
            self._open_coding(h)
        else:
            self._open_quant(h)
        tensors = {
            name: torch.from_numpy(self.reader.read(f"model/{name}"))
            for name in h.model.get("tensors", [])
        }
        config = dict(h.model["config"])
        for name in config.pop("from_source", []):  # compact files: the light directions
            tensors[name] = self.light_dirs
        self.model = model_from_state(config, tensors)
        self.spatial = None
        if h.spatial_kind == "pca":
            self.spatial = SpatialPCA(
                block=int(h.spatial["block"]),
                mean=torch.from_numpy(self.reader.read("spatial/mean")),
                components=torch.from_numpy(self.reader.read("spatial/components")),
                energy=float(h.spatial["energy"]),
            )

    def _open_coding(self, h: FileHeader) -> None:
        from .coded import open_coder

        self.coder, self.coding_lengths = open_coder(self.reader, h, str(self.path))

    def _open_quant(self, h: FileHeader) -> None:
        try:
            quant = h.quant
            self.quantizer = Quantizer(
                quant["dtype"],
                torch.tensor(quant["scale"], dtype=torch.float64),
                torch.tensor(quant["offset"], dtype=torch.float64),
            )
            self.quant_low = torch.tensor(quant["low"], dtype=torch.float64)
            self.quant_high = torch.tensor(quant["high"], dtype=torch.float64)
        except (KeyError, TypeError, ValueError) as exc:
            raise BtfError(
                f"{self.path}: incomplete .btfc header ({exc!r} missing or bad)"
            ) from None

    def _tile_planes(self, i: int) -> torch.Tensor:
        y0, y1 = self.tiles[i]
        blob = self.reader.read(f"tile/{i:06d}")
        if self.coder is not None:
            b = 1 if self.spatial is None else self.spatial.block
            shape = (-(-(y1 - y0) // b), -(-self.width // b))
            planes = torch.from_numpy(
                self.coder.decode_tile(blob, self.coding_lengths[i], shape, y0)
            )
        else:
            planes = self.quantizer.inverse_texel_major(blob)
        if self.spatial is not None:
            planes = self.spatial.inverse(
                planes, planes=self.num_latents, height=y1 - y0, width=self.width
            )
        return planes

    def planes(self, y0: int = 0, y1: int | None = None) -> torch.Tensor:
        """Dequantised coefficient planes ``(P, y1 - y0, W)`` of rows ``[y0, y1)``.

        Reads only the row-block tiles that overlap the rows. ``--quant`` files give
        a texel-major view (of ``(y1 - y0, W, P)`` memory), which decodes without a copy.
        """
        y1 = self.height if y1 is None else y1
        if not 0 <= y0 < y1 <= self.height:
            raise BtfError(f"rows [{y0}, {y1}): expected 0 <= y0 < y1 <= {self.height}")
        if self.spatial is None and self.coder is None:  # dequantise straight into the result
            # texel-major, (P, rows, W) viewing (rows, W, P): the decoding GEMM reads it as is
            buf = torch.empty(y1 - y0, self.width, self.num_latents, dtype=torch.float32)
            out = buf.permute(2, 0, 1)
            jobs = [
                (i, max(y0, t0), min(y1, t1), t0)
                for i, (t0, t1) in enumerate(self.tiles)
                if t1 > y0 and t0 < y1
            ]
            # u8 tables only read the codes: no writable copy of the decompressed bytes
            writable = self.quantizer.mode != "u8"

            def one(job: tuple[int, int, int, int]) -> None:
                i, a, b, t0 = job
                stored = self.reader.read(f"tile/{i:06d}", writable=writable)
                if b - a != stored.shape[1]:
                    stored = stored[:, a - t0 : b - t0]
                self.quantizer.inverse(stored, out=out[:, a - y0 : b - y0])

            # zstd, blake2b and the numpy table gather release the GIL: tiles in parallel
            workers = min(get_threads(), len(jobs))
            if workers > 1:
                with ThreadPoolExecutor(workers) as pool:
                    list(pool.map(one, jobs))
            else:
                for job in jobs:
                    one(job)
            return out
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
        _check_decode_size(self, dirs.shape[0], y1 - y0, x1 - x0)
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


def _check_decode_size(stack: CompressedStack, lights: int, rows: int, cols: int) -> None:
    """Refuse a decode whose planes and values would exceed :data:`limits.MAX_DECODE_BYTES`."""
    from . import limits

    need = 4 * rows * (stack.num_latents * stack.width + lights * cols * stack.channels)
    if need > limits.MAX_DECODE_BYTES:
        raise BtfError(
            f"{stack.path}: decoding {lights} light(s) of {rows} x {cols} texels needs "
            f"{need / 2**30:.1f} GiB; at most {limits.MAX_DECODE_BYTES / 2**30:.0f} GiB at once "
            "(decode a --region, or fewer lights)"
        )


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


def quantization_bound(
    stack: CompressedStack, light_dirs: torch.Tensor | None = None
) -> torch.Tensor:
    """Bound ``(N, C)`` on ``|decode - decode without quantisation|`` in the fitting domain.

    The fitting domain is linear unless the file's ``transfer`` is ``"srgb"``;
    then the bound is on the sRGB-encoded values (times :data:`SRGB_MAX_SLOPE`
    bounds linear ones). See the module docstring for the derivation. Analytic
    light models only.
    """
    if stack.quantizer is None:
        raise BtfError(
            f"{stack.path}: quantization bound: defined for quantised files (quant=...); this "
            f"file's planes are image-coded (its measured coding error is in the encode report)"
        )
    dirs = stack.light_dirs if light_dirs is None else torch.as_tensor(light_dirs)
    err = stack.quantizer.half_steps(stack.quant_low, stack.quant_high)  # (Q,)
    if stack.spatial is not None:
        comps = stack.spatial.components.to(torch.float64).abs()  # (R, P b b)
        err = (err @ comps).reshape(stack.num_latents, -1).max(dim=1).values
    per_channel = stack.model.error_bound(dirs, err)
    if stack.color != "rgb":
        per_channel = per_channel @ Colour(stack.color).matrix().abs().T
    return per_channel
