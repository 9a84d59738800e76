"""``encode``: a light stack to a ``.btfc``, one stage after the other.

The loop, in :func:`encode`: check the parameters, build the stages
(transfer, colour, light model), then three passes over the row-block tiles:
*project* (light model, spilled float32 planes, range and patch sample),
*spatial* (optional spatial PCA of the spilled planes), *write* (quantise,
store, and measure the PSNR of what decoding will return). Metrics
(``psnr_db``) are on the input's stored scale, as :mod:`btfcompress.core.protocol`
defines them.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from .. import __version__
from ..core.btf import BTF
from ..core.protocol import compression_ratio, psnr_from_mse, stored_scale
from ..infra.errors import BtfError
from ..infra.heap import return_large_blocks
from ..infra.progress import progress
from ..io.source import StackSource
from ..models import LightModel, build_light_model
from ..settings import EncodeSettings, SettingError
from . import coded
from . import planes as pc
from .coded import BUDGET_SLACK, CODING_LOSS_DB, CODING_TILE_ROWS
from .container import ContainerWriter
from .decode import reconstruct_planes
from .header import (
    FileHeader,
    SourceInfo,
    stored_dirs,
)
from .loss import QUIET_ABOVE_DB, WARN_LOSS_DB, warn_loss
from .stages import Colour, Quantizer, RangeMeter, SpatialPCA, Transfer, to_patches
from .streaming import (
    KEEP_BLOCKS_BYTES,
    Spill,
    as_source,
    release,
    sample_texels,
    source_bytes,
    tile_rows,
)

__all__ = [
    "BUDGET_SLACK",
    "CODING_LOSS_DB",
    "CODING_TILE_ROWS",
    "QUIET_ABOVE_DB",
    "WARN_LOSS_DB",
    "encode",
    "model_size",
    "project",
]

#: Patches sampled to learn the spatial PCA, by default.
SPATIAL_SAMPLES = 20000


def project(
    model: LightModel,
    dirs: torch.Tensor,
    values: torch.Tensor,
    *,
    out: torch.Tensor | None = None,
) -> torch.Tensor:
    """Coefficient planes ``(P, H, W)`` float32 of a block ``values`` ``(L, H, W, C)``.

    ``values`` are already in the fitting domain and colour-decorrelated;
    plane ``p`` is latent ``p`` of every texel (see ``LightModel.encode_planes``).
    The planes may be a strided view (analytic bases: of ``(H, W, P)`` memory);
    ``out``, a contiguous float32 buffer of at least ``P H W`` values, is used
    for them when the model can (the encoder reuses one buffer for every tile).
    """
    return model.encode_planes(dirs, values, out=out)


@dataclass
class _Pipeline:
    """The stages of one encode and the tiles they make."""

    source: StackSource
    dirs: torch.Tensor
    transfer: Transfer
    colour: Colour
    model: LightModel
    block: int
    rows: int
    tiles: list[list[int]] = field(default_factory=list)
    _buffer: torch.Tensor | None = field(default=None, repr=False)
    #: Keep the blocks :meth:`blocks` reads, for :meth:`stored_error` (a small input).
    keep_blocks: bool = False
    _kept: dict = field(default_factory=dict, repr=False)

    @property
    def reads_stored(self) -> bool:
        """Whether blocks are read on the stored scale, which is then the fitting domain.

        With the sRGB transfer the source's own samples are the fitting domain: read
        them as stored (``byte / 255`` for 8-bit) instead of decoding to linear and
        encoding back.
        """
        return self.transfer.name == "srgb"

    def forward(self, values: torch.Tensor) -> torch.Tensor:
        """Planes of a block read by :meth:`blocks` (already in the fitting domain).

        The planes live in one buffer reused for every block: use them before the
        next call (the project pass spills them at once).
        """
        _, h, w, _ = values.shape
        need = self.model.num_latents * h * w
        if self._buffer is None or self._buffer.numel() < need:
            self._buffer = torch.empty(need, dtype=torch.float32)
        return project(self.model, self.dirs, self.colour.forward(values), out=self._buffer)

    def blocks(self):
        for y0, y1, values in self.source.iter_row_blocks(self.rows, stored=self.reads_stored):
            if self.keep_blocks:
                self._kept[y0, y1] = values
            yield y0, y1, values
            # dropped before the next block is read: one block in memory at a time
            del values

    def _rows_again(self, y0: int, y1: int, stored: bool) -> torch.Tensor:
        """Rows ``[y0, y1)`` as :meth:`blocks` read them: the kept block (dropped now), or
        read again."""
        kept = self._kept.pop((y0, y1), None)
        if kept is not None and stored == self.reads_stored:
            return kept
        return self.source.read_stored_rows(y0, y1) if stored else self.source.read_rows(y0, y1)

    def inverse(self, planes: torch.Tensor) -> torch.Tensor:
        return reconstruct_planes(
            self.model, planes, self.dirs, self.colour.mode, self.transfer.name
        )

    def stored_error(self, planes: torch.Tensor, y0: int, y1: int) -> tuple[float, int]:
        """Squared error and count of decoded ``planes`` against rows ``[y0, y1)``, stored scale.

        For the sRGB transfer the stored scale is the fitting domain, where
        ``stored_scale(Transfer.inverse(x))`` is ``x`` clipped to [0, 1] (to 0 from
        below for float sources): no sRGB curve is evaluated.
        """
        source = self.source
        kw = {"color_space": source.color_space, "bit_depth": source.bit_depth}
        if self.reads_stored:
            out = reconstruct_planes(self.model, planes, self.dirs, self.colour.mode, "linear")
            out = out.clamp_(0.0, 1.0) if source.bit_depth in (8, 16) else out.clamp_(min=0.0)
            ref = self._rows_again(y0, y1, stored=True)
            if source.bit_depth in (8, 16):
                ref = ref.clamp(0.0, 1.0)
            diff = out.sub_(ref)
        else:
            out = self.inverse(planes)
            ref = self._rows_again(y0, y1, stored=False)
            # in place (``stored_scale`` may return ``out`` itself): no third block in memory
            diff = stored_scale(out, **kw).sub_(stored_scale(ref, **kw))
        release(source, y0, y1)
        return _sum_squares_(diff), diff.numel()


def encode(
    data: BTF | StackSource,
    path: str | Path,
    settings: EncodeSettings | None = None,
    *,
    quiet: bool | None = None,
    mapper=None,
    learn_texels: int | None = None,
    spatial_samples: int = SPATIAL_SAMPLES,
    **fields: Any,
) -> dict[str, Any]:
    """Compress a light stack to a ``.btfc`` file with a fixed light model, streaming it in
    row blocks (the torch engine's single-view strategy behind :func:`btfcompress.compress`).

    Parameters
    ----------
    data : BTF or StackSource
        The input; a :class:`StackSource` is read a row block at a time.
    path : str or Path
        Output ``.btfc``, written atomically.
    settings : EncodeSettings, optional
        The encode (:mod:`btfcompress.settings`); ``basis`` must name a light model (not
        ``"auto"``), and ``scene``, the views and the engine are not this function's
        (:func:`btfcompress.compress` routes them). Its coding fields: ``quant``
        (``{"f32", "f16", "u16", "u8"}``: planes quantised and zstd-compressed, header
        version 1, the format of btfcompress 0.1; default image-coded planes), ``codec``
        (the image codec of the planes, :mod:`btfcompress.codec.planes`, default JPEG XL,
        chosen by measurement: ``python -m eval.rate_curves``), ``coding_loss`` (the PSNR
        in dB the coding may cost against the unquantised model on the fitted lights; the
        allocation spends the fewest bytes that meet it; default 0.2), ``target_psnr``
        (instead: the file's PSNR on the fitted lights; a model that cannot reach it
        unquantised is refused, naming what it reaches), ``max_bytes`` (the file's size
        target: the allocation spends up to it, within :data:`BUDGET_SLACK`, for the least
        error, unless every plane is already at its finest level), ``lossless`` (16 bits per
        plane value), ``codec_effort`` (JPEG XL effort 1..9, default 3, the best R-D
        measured on item3), ``texel_orders`` (``"auto"``: texel blocks keep their own
        number of coefficients, chosen by the allocation's rate and distortion,
        :mod:`btfcompress.codec.planes.texelorders`, header version 3, used only when predicted to
        save bytes; ``"always"``: even when predicted to lose). ``domain``: where the
        light model fits; ``"stored"`` (default) fits the source's own encoding (sRGB
        values for sRGB captures, where PSNR is measured, and errors in shadows are not
        amplified by the sRGB curve: on RealRTI item3, legendre-fourier order 3 +
        constant, 30.2 dB held-out against 23.1 dB when fitted on linear values);
        ``"linear"`` fits linear radiance, so decoded images combine linearly under
        several lights. ``spatial_rank`` / ``spatial_energy``: spatial PCA of
        ``spatial_block``-sided patches with this rank, or the smallest rank keeping this
        fraction of the patch variance. ``tile_rows``: rows per random-access tile
        (default :data:`CODING_TILE_ROWS` for coded planes; with ``quant``, about 32 MB of
        input, at most 64).
    quiet : bool, optional
        No progress bars.
    mapper : callable, optional
        ``map(fn, items) -> list`` that runs the measurement of the image-coded
        planes (every plane at every level, most of an encode's time) elsewhere,
        e.g. on a Dask cluster (:func:`btfcompress.codec.distributed.dask_mapper`);
        the file is byte-identical. The rest runs in this process.
    learn_texels : int, optional
        Texels a data-driven model learns from; default every texel when they
        fit in ``LEARN_ALL_BYTES`` (2 GiB), else an even sample of that size.
    spatial_samples : int
        Sample size for learning the spatial PCA.
    **fields
        Settings fields, instead of (or changing) ``settings``: ``encode(btf, path,
        basis="hsh", order=2)``.

    Returns
    -------
    report : dict
        ``basis``, ``num_coeffs`` (latents per texel), ``counts``, ``bytes``
        (file size), ``raw_bytes``, ``ratio`` (raw bytes / file size),
        ``files_bytes`` and ``ratio_vs_files`` (the input files on disk / file
        size; None when unknown), ``psnr_db`` and ``rmse`` (fitted lights, stored
        scale), ``psnr_unquantised_db`` (the same model and spatial stage without
        quantisation or coding), ``coding_loss_db``, ``coding`` (the allocation:
        codec, level per plane, dropped planes, codestream bytes, predicted coding
        MSE; None with ``quant``), ``encode_seconds``, ``quant``, ``color``,
        ``spatial_rank``, ``spatial_energy``, ``tiles``, ``path``, ``texel_orders``
        (None when off; else whether used, groups, counts and fractions per group,
        predicted bytes and MSE against the global order). Warns
        (:class:`~btfcompress.infra.errors.CodingLossWarning`, naming the planes) when
        quantisation and coding cost more than :data:`WARN_LOSS_DB` and the file
        scores below :data:`QUIET_ABOVE_DB`.
    """
    start = time.perf_counter()
    s = _settings(settings, fields)
    source, path = as_source(data), Path(path)
    pipe, setup, encoder = _prepare(source, path, s, learn_texels)
    spills: list[Spill] = []
    try:
        result = _passes(path, pipe, setup, encoder, s, spills, spatial_samples, quiet, mapper)
    finally:
        for spill in spills:
            spill.close()
    return _final_report(pipe, path, s, result, time.perf_counter() - start)


def _settings(settings: EncodeSettings | None, fields: dict[str, Any]) -> EncodeSettings:
    """The validated settings of a fixed-model encode (``fields`` change ``settings``)."""
    s = (settings or EncodeSettings()).replace(**fields).validate()
    if s.basis in (None, "auto"):
        raise SettingError(
            "basis: codec.encode needs a light model; btfcompress.compress chooses one (auto)",
            "basis",
        )
    return s


def model_size(settings: EncodeSettings, channels: int) -> tuple[int | None, int | None]:
    """``(order, coeffs)`` for the model builder: a fixed order filled in; ptm-lrgb's
    order 2 as its count (the biquadratic luminance PTM plus one term per channel)."""
    order, coeffs = settings.size()
    if settings.basis == "ptm-lrgb" and order is not None:
        return None, 6 + channels
    return order, coeffs


def _prepare(source, path: Path, s: EncodeSettings, learn_texels) -> tuple:
    """Check the input, build the stages and the light model (learned if data-driven); the
    pipeline, the coding set-up and the header's ``encoder`` record."""
    _check_source(source)
    transfer = Transfer.fit(s.domain, source.color_space)
    colour = Colour.fit(s.color, source.channels, str(source.path))
    _check_output(path)
    dirs = source.light_dirs.to(torch.float64)
    order, coeffs = model_size(s, source.channels)
    if s.quant is None:  # a compact file stores packed directions: fit with exactly those
        dirs = stored_dirs(dirs)
    model = build_light_model(
        s.basis,
        channels=source.channels,
        order=order,
        coeffs=coeffs,
        chroma_coeffs=s.chroma_coeffs,
        ridge=s.ridge,
        options=s.options or None,
    )
    model.check_fit(dirs)  # refuses ill-posed fits before any work
    if model.data_driven:
        texels = sample_texels(source, learn_texels, colour, transfer)
        model.learn(dirs, texels)
        del texels
        if s.quant is None and hasattr(model, "compact_tables"):  # the tables a file stores
            model.compact_tables(half=source.bit_depth in (8, 16), dirs=dirs)
    block = s.spatial_block if s.spatial else 1
    rows = _rows(source, block, s.tile_rows)
    pipe = _Pipeline(source, dirs, transfer, colour, model, block, rows)
    # a small input's blocks are kept from the projection pass for the write pass's error
    # (the same values; read once less); image-coded files check what the file decodes to
    pipe.keep_blocks = s.quant is not None and source_bytes(source) <= KEEP_BLOCKS_BYTES
    if source_bytes(source) > KEEP_BLOCKS_BYTES:  # streamed: freed blocks leave the process
        return_large_blocks()
    setup = pc.setup_for_model(model, dirs, color_matrix=pc.color_matrix(colour.mode))
    encoder = {
        "btfcompress": __version__,
        "basis": s.basis,
        "order": order,
        "coeffs": coeffs,
        "chroma_coeffs": s.chroma_coeffs,
        "ridge": s.ridge,
    }
    return pipe, setup, encoder


@dataclass
class _Passes:
    """What the passes over the tiles found."""

    sse: float
    count: int
    unq: Any
    pca: Any
    coding: dict | None
    shares: list


def _passes(path, pipe, setup, encoder, s, spills, spatial_samples, quiet, mapper) -> _Passes:
    """Project, optionally the spatial PCA, then write (quantised or coded) the tiles."""
    spill_dir = str(path.parent) if str(path.parent) else "."
    stored, meter, patches, unq = _project_pass(
        pipe, Spill(spill_dir), spills, spatial_samples, s.spatial, quiet
    )
    pca = None
    if s.spatial:
        pca = SpatialPCA.fit(
            patches, block=pipe.block, rank=s.spatial_rank, energy=s.spatial_energy
        )
        stored, meter, extra = _spatial_pass(pca, stored, Spill(spill_dir), spills, setup, quiet)
        unq.add_spatial(extra)
        setup = pc.spatial_setup(setup, pca.components, pipe.block)
    if s.quant is not None:
        quantizer = Quantizer.fit(s.quant, meter.low, meter.high)
        sse, count = _write_pass(path, pipe, stored, pca, quantizer, meter, encoder, quiet)
        return _Passes(sse, count, unq, pca, None, _quant_shares(setup, quantizer, pca))
    if s.tile_rows is None:
        _group_tiles(pipe, stored, CODING_TILE_ROWS)
    plane_codec = pc.get_codec(s.codec, effort=s.codec_effort)
    sse, count, coding = _code_pass(
        path,
        pipe,
        stored,
        pca,
        setup,
        plane_codec,
        encoder,
        unq,
        quiet,
        mapper=mapper,
        texel_orders=s.texel_orders,
        **coded.settings_targets(s),
    )
    return _Passes(sse, count, unq, pca, coding, coding["plane_mse"])


def _final_report(pipe, path, s: EncodeSettings, r: _Passes, seconds: float) -> dict[str, Any]:
    """The encode report (see :func:`encode`); warns when the coding costs too much."""
    report = _report(pipe, path, s.basis, s.quant, r.pca, r.sse, r.count, seconds)
    report["psnr_unquantised_db"] = r.unq.psnr()
    report["coding_loss_db"] = (
        None
        if report["psnr_db"] is None or report["psnr_unquantised_db"] is None
        else report["psnr_unquantised_db"] - report["psnr_db"]
    )
    coding = r.coding
    report["texel_orders"] = None
    if coding is not None:
        report["texel_orders"] = coding.pop("texel_orders", None)
        coding = {k: v for k, v in coding.items() if k != "plane_mse"}
    report["coding"] = coding
    training = getattr(pipe.model, "report", None)  # a learned model's training, if it ran
    if training:
        keep = (
            "steps",
            "planned_steps",
            "stopped_early",
            "kept_pca_start",
            "train_seconds",
            "psnr_db",
        )
        report["training"] = {k: training[k] for k in keep if k in training}
    warn_loss(path, report, r.shares)
    return report


def _rows(source: StackSource, block: int, rows: int | None) -> int:
    return tile_rows(source, block, rows)


#: Values per slice of the unquantised error (a multiple of :data:`_PARTIAL`).
_SUM_SLICE = 1 << 20
#: Squares per float32 partial sum.
_PARTIAL = 4096


def _sum_squares_(diff: torch.Tensor) -> float:
    """``sum(diff^2)``, squaring ``diff`` in place: float32 partial sums of
    :data:`_PARTIAL` squares (torch sums pairwise), added in float64. As exact as a
    float64 sum here, ~20x faster than ``sum(dtype=torch.float64)`` (which first makes a
    float64 copy), and the same whatever the thread count (one row per thread)."""
    sq = diff.square_().reshape(-1)
    cut = sq.numel() - sq.numel() % _PARTIAL
    return float(sq[:cut].view(-1, _PARTIAL).sum(1).double().sum() + sq[cut:].double().sum())


class _Unquantised:
    """The error of the model (and spatial stage) before quantisation or coding.

    ``fit_sse`` in the fitting domain (RGB side of the colour stage), where the
    coding gains are defined; ``stored_sse`` on the stored scale, as ``psnr_db``.
    """

    def __init__(self):
        self.fit_sse = self.stored_sse = 0.0
        self.count = 0
        self.spatial_mse = 0.0
        self._scratch: torch.Tensor | None = None

    def add(self, pipe: _Pipeline, values: torch.Tensor, planes: torch.Tensor) -> None:
        """``values``: a block as :meth:`_Pipeline.blocks` reads it (already in the fitting
        domain when ``pipe.reads_stored``).

        The differences are formed and summed a slice of :data:`_SUM_SLICE` values at a
        time in one reused buffer (and the reconstruction itself), so the streaming encode
        holds the block and its reconstruction, not a third block of differences, and
        allocates no new pages per slice.
        """
        p, h, w = planes.shape
        rec = pipe.model.decode_planes(planes.reshape(p, h * w), pipe.dirs)
        rec = pipe.colour.inverse(rec.reshape(pipe.dirs.shape[0], h, w, -1)).reshape(-1)
        vals = values.reshape(-1)
        source = pipe.source
        integer = source.bit_depth in (8, 16)
        kw = {"color_space": source.color_space, "bit_depth": source.bit_depth}
        need = min(_SUM_SLICE, rec.numel())
        if self._scratch is None or self._scratch.numel() < need:
            self._scratch = torch.empty(need, dtype=rec.dtype)
        for s0 in range(0, rec.numel(), _SUM_SLICE):
            r, v = rec[s0 : s0 + _SUM_SLICE], vals[s0 : s0 + _SUM_SLICE]
            scratch = self._scratch[: r.numel()]
            fitted = v if pipe.reads_stored else pipe.transfer.forward(v)
            self.fit_sse += _sum_squares_(torch.sub(r, fitted, out=scratch))
            if pipe.reads_stored:  # the stored scale is the fitting domain (see stored_error)
                # rec is this pass's own reconstruction: clipped in place
                out = r.clamp_(0.0, 1.0) if integer else r.clamp_(min=0.0)
                diff = out.sub_(torch.clamp(v, 0.0, 1.0, out=scratch) if integer else v)
            else:
                diff = stored_scale(pipe.transfer.inverse(r), **kw) - stored_scale(v, **kw)
            self.stored_sse += _sum_squares_(diff)
        self.count += rec.numel()

    def add_spatial(self, mse: float) -> None:
        """The spatial PCA's own error (orthogonal to the fit residual, so it adds)."""
        self.spatial_mse = mse

    @property
    def fit_mse(self) -> float:
        return self.fit_sse / max(self.count, 1) + self.spatial_mse

    @property
    def mse(self) -> float:
        """On the stored scale (the spatial stage's own error added as measured in the
        fitting domain)."""
        return self.stored_sse / max(self.count, 1) + self.spatial_mse

    def psnr(self) -> float | None:
        return psnr_from_mse(self.mse)


def _project_pass(pipe, latents, spills, spatial_samples, spatial, quiet):
    """Project every tile into ``latents``; the planes' range, a patch sample, the
    unquantised error."""
    spills.append(latents)
    source, p = pipe.source, pipe.model.num_latents
    meter = RangeMeter(p)
    unq = _Unquantised()
    patch_sample = []
    gen = torch.Generator().manual_seed(0)
    total_patches = -(-source.height // pipe.block) * -(-source.width // pipe.block)
    num_tiles = -(-source.height // pipe.rows)
    for y0, y1, values in progress(pipe.blocks(), desc="project", total=num_tiles, quiet=quiet):
        planes = pipe.forward(values)
        unq.add(pipe, values, planes)
        del values
        release(source, y0, y1)
        latents.append(planes)
        pipe.tiles.append([y0, y1])
        meter.update(planes)
        if spatial:
            patches = to_patches(planes, pipe.block)
            take = min(
                patches.shape[0], math.ceil(spatial_samples * patches.shape[0] / total_patches)
            )
            idx = torch.randperm(patches.shape[0], generator=gen)[:take]
            patch_sample.append(patches[idx].clone())
    return latents, meter, (torch.cat(patch_sample) if spatial else None), unq


def _spatial_pass(pca, latents, scores, spills, setup, quiet):
    """Spatial PCA scores of every spilled tile, their range, and the PCA's own MSE."""
    spills.append(scores)
    meter = RangeMeter(pca.rank)
    sse, texels = 0.0, 0
    for i in progress(range(len(latents)), desc="spatial", quiet=quiet):
        x = latents[i]
        s = pca.forward(x)
        scores.append(s)
        meter.update(s)
        err = pca.inverse(s, planes=x.shape[0], height=x.shape[1], width=x.shape[2]) - x
        if setup.rotation is not None:
            err = setup.rotation.forward(err)
        per = err.to(torch.float64).square().sum(dim=(1, 2)).numpy()
        sse += float((per * setup.gains).sum())
        texels += x.shape[1] * x.shape[2]
    return scores, meter, sse / max(texels, 1)


class _Grouped:
    """Spilled tiles seen as fewer, taller tiles (concatenated along rows)."""

    def __init__(self, spill, groups: list[list[int]]):
        self.spill, self.groups = spill, groups

    def __len__(self) -> int:
        return len(self.groups)

    def __getitem__(self, i: int) -> torch.Tensor:
        parts = [self.spill[j] for j in self.groups[i]]
        return parts[0] if len(parts) == 1 else torch.cat(parts, dim=1)


def _group_tiles(pipe: _Pipeline, stored, rows: int) -> None:
    """Merge consecutive projection tiles into the coded tiles of
    :func:`~btfcompress.codec.coded.coded_tiles` (at most ``rows`` rows)."""
    merged = coded.coded_tiles(pipe.source.height, pipe.rows, rows)
    pipe.groups = [[j for j, (y0, _) in enumerate(pipe.tiles) if a <= y0 < b] for a, b in merged]
    pipe.tiles = merged
    pipe.rows = max(y1 - y0 for y0, y1 in merged)


def _code_pass(path, pipe, stored, pca, setup, codec, encoder, unq, quiet, mapper=None, **targets):
    """Measure, allocate and write the coded planes (:mod:`btfcompress.codec.coded`); the
    PSNR of what decoding returns.

    With ``max_bytes``, the header and tensors besides the tiles are first
    estimated, then measured from the written file, and the allocation re-spent
    until the file fits.
    """
    groups = getattr(pipe, "groups", [[i] for i in range(len(pipe.tiles))])
    tiles = _Grouped(stored, groups)
    texel_orders = targets.pop("texel_orders", "off")
    refine = None
    if texel_orders != "off":

        def refine(plan, tiles, target_mse, budget):
            from .planes import plan_with_orders

            plan, _, report = plan_with_orders(
                plan,
                tiles,
                [tuple(t) for t in pipe.tiles],
                setup,
                pipe.model,
                codec,
                height=pipe.source.height,
                width=pipe.source.width,
                target_mse=target_mse,
                max_bytes=budget,
                progress_fn=lambda it: progress(it, desc="measure cut", quiet=quiet),
                always=texel_orders == "always",
            )
            cut = report.get("cut_mse", 0.0) if plan.coder.orders is not None else 0.0
            return plan, cut, report

    result = coded.encode_planes(
        path,
        tiles,
        _file_parts(pipe, pca, encoder),
        setup,
        base_mse=unq.mse,
        codec=codec,
        progress_fn=lambda it: progress(it, desc="measure", quiet=quiet),
        mapper=mapper,
        refine=refine,
        **targets,
    )
    sse, count = _decoded_error(path, pipe, pca, quiet)
    coding = {
        **result.coding,
        "plane_mse": result.plane_mse,
        "texel_orders": result.texel_orders,
    }
    return sse, count, coding


def _file_parts(pipe: _Pipeline, pca, encoder) -> coded.FileParts:
    """What the coded file records besides its planes: the stages, the light model's state
    (a tensor equal to the stored light directions named in ``from_source``, not stored
    twice), the spatial PCA's."""
    config, tensors = pipe.model.state()
    arrays, shared = {}, []
    for name, tensor in tensors.items():
        t = torch.as_tensor(tensor).detach().cpu()
        if t.shape == pipe.dirs.shape and torch.equal(t.to(pipe.dirs.dtype), pipe.dirs):
            shared.append(name)
        arrays[name] = t.numpy()
    spatial, spatial_tensors = {"kind": "none", "block": 1, "rank": None}, {}
    if pca is not None:
        spatial, spatial_tensors = pca.state()
    return coded.FileParts(
        source=SourceInfo.of(pipe.source, pipe.dirs),
        color=pipe.colour.state(),
        transfer=pipe.transfer.state(),
        model_config=config,
        model_tensors=arrays,
        num_latents=pipe.model.num_latents,
        per_channel=pipe.model.per_channel_counts,
        encoder=encoder,
        tiles=[list(t) for t in pipe.tiles],
        from_source=shared,
        spatial=spatial,
        spatial_tensors=spatial_tensors,
    )


def _write_states(writer: ContainerWriter, model: LightModel, pca) -> tuple:
    """Store the light model's and the spatial PCA's tensors (a ``--quant`` file); return
    what the header needs: the model config, its tensors and the spatial config."""
    config, tensors = model.state()
    for name, tensor in tensors.items():
        writer.add(f"model/{name}", torch.as_tensor(tensor).detach().cpu().numpy())
    spatial_config = {"kind": "none", "block": 1, "rank": None}
    if pca is not None:
        spatial_config, spatial_tensors = pca.state()
        for name, array in spatial_tensors.items():
            writer.add(f"spatial/{name}", array)
    return config, tensors, spatial_config


def _decoded_error(path, pipe, pca, quiet):
    """Squared error and sample count, on the stored scale, of what the file decodes to
    (:func:`btfcompress.codec.coded.decoded_planes`, measured as
    :meth:`_Pipeline.stored_error`: with the sRGB transfer, in the fitting domain)."""
    sse, count = 0.0, 0
    tiles = coded.decoded_planes(path, block=1 if pca is None else pca.block)
    for y0, y1, planes in progress(tiles, desc="check", total=len(pipe.tiles), quiet=quiet):
        planes = torch.from_numpy(planes)
        if pca is not None:
            planes = pca.inverse(
                planes, planes=pipe.model.num_latents, height=y1 - y0, width=pipe.source.width
            )
        tile_sse, tile_count = pipe.stored_error(planes, y0, y1)
        sse += tile_sse
        count += tile_count
        del planes
    return sse, count


def _quant_shares(setup, quantizer, pca) -> list[float]:
    """Per stored plane, its share of the quantisation error (``--quant`` files).

    The step's uniform error ``scale^2 / 12`` times the plane's gain; an unrotated
    latent's gain uses its design column norm (cross terms ignored).
    """
    step = (quantizer.scale.numpy() ** 2) / 12 if quantizer.mode in ("u8", "u16") else None
    if step is None:
        return [0.0] * len(quantizer.scale)
    gains = setup.gains.copy()
    if setup.rotation is not None and pca is None:
        norms = np.concatenate([np.square(b).sum(axis=0) for b in setup.rotation.blocks])
        gains = gains * norms
    return list(step * gains)


def _write_pass(path, pipe, stored, pca, quantizer, meter, encoder, quiet):
    """Write the container: model, spatial tensors, quantised tiles, header.

    Returns the squared error and sample count of the decoded tiles on the
    stored scale (decoding exactly what the file holds).
    """
    source, p = pipe.source, pipe.model.num_latents
    sse, count = 0.0, 0
    with ContainerWriter(path) as writer:
        config, tensors, spatial_config = _write_states(writer, pipe.model, pca)
        for i, (y0, y1) in enumerate(progress(pipe.tiles, desc="quantise", quiet=quiet)):
            q = quantizer.forward(stored[i])
            writer.add(f"tile/{i:06d}", q)
            rec = quantizer.inverse(q)
            if pca is not None:
                rec = pca.inverse(rec, planes=p, height=y1 - y0, width=source.width)
            tile_sse, tile_count = pipe.stored_error(rec, y0, y1)
            sse += tile_sse
            count += tile_count
            del rec
        header = FileHeader(
            source=SourceInfo.of(source, pipe.dirs),
            color=pipe.colour.state(),
            transfer=pipe.transfer.state(),
            model={"config": config, "tensors": sorted(tensors)},
            num_latents=p,
            quant=quantizer.state(meter.low, meter.high),
            spatial=spatial_config,
            tile_rows=pipe.rows,
            tiles=pipe.tiles,
            coefficients={"per_channel": pipe.model.per_channel_counts, "texel_groups": None},
            encoder=encoder,
        )
        writer.meta.update(header.to_json())
    return sse, count


def _report(pipe, path, basis, quant, pca, sse, count, seconds) -> dict[str, Any]:
    size = path.stat().st_size
    mse = sse / max(count, 1)
    raw = pipe.source.raw_bytes()
    return {
        "basis": basis,
        "num_coeffs": pipe.model.num_latents,
        "counts": pipe.model.per_channel_counts,
        "bytes": size,
        "raw_bytes": raw,
        "ratio": compression_ratio(raw, size),
        "files_bytes": pipe.source.files_bytes(),
        "ratio_vs_files": (
            compression_ratio(pipe.source.files_bytes(), size)
            if pipe.source.files_bytes()
            else None
        ),
        "psnr_db": psnr_from_mse(mse),
        "rmse": math.sqrt(mse),
        "lights": "fitted",
        "encode_seconds": seconds,
        "quant": quant,
        "codec": None if quant is not None else "image",
        "color": pipe.colour.mode,
        "spatial_rank": None if pca is None else pca.rank,
        "spatial_energy": None if pca is None else pca.energy,
        "tiles": len(pipe.tiles),
        "path": str(path),
    }


def _check_source(source) -> None:
    if source.height * source.width * source.num_lights == 0:
        raise BtfError(
            f"{source.path}: empty stack ({source.num_lights} lights of "
            f"{source.height}x{source.width} texels)"
        )


def _check_output(path: Path) -> None:
    from ..infra.outputs import check_writable

    check_writable(path)
