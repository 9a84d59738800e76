"""``encode``: a light stack to a ``.btfc``, one stage after the other.

The loop, in :func:`encode`: check the parameters, build the stages
(transfer, colour, light model), then three passes over the row-block tiles:
*project* (light model, spilled float32 planes, range and patch sample),
*spatial* (optional spatial PCA of the spilled planes), *write* (quantise,
store, and measure the PSNR of what decoding will return). Metrics
(``psnr_db``) are on the input's stored scale, as :mod:`btfcompress.protocol`
defines them.
"""

from __future__ import annotations

import math
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch

from .. import __version__
from ..btf import BTF
from ..container import ContainerWriter
from ..errors import BtfError
from ..io.source import StackSource
from ..models import LightModel, build_light_model
from ..progress import progress
from ..protocol import compression_ratio, psnr_from_mse, stored_scale
from .decode import reconstruct_planes
from .header import FileHeader, SourceInfo
from .stages import Colour, Quantizer, RangeMeter, SpatialPCA, Transfer, check_quant, to_patches
from .streaming import Spill, as_source, release, sample_texels, tile_rows

__all__ = ["encode", "project"]

#: Patches sampled to learn the spatial PCA, by default.
SPATIAL_SAMPLES = 20000


def project(model: LightModel, dirs: torch.Tensor, values: torch.Tensor) -> torch.Tensor:
    """Coefficient planes ``(P, H, W)`` float32 of a block ``values`` ``(L, H, W, C)``.

    ``values`` are already in the fitting domain and colour-decorrelated;
    plane ``p`` is latent ``p`` of every texel (see ``LightModel.encode_planes``).
    """
    return model.encode_planes(dirs, values)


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

    def forward(self, values: torch.Tensor) -> torch.Tensor:
        return project(self.model, self.dirs, self.colour.forward(self.transfer.forward(values)))

    def inverse(self, planes: torch.Tensor) -> torch.Tensor:
        return reconstruct_planes(
            self.model, planes, self.dirs, self.colour.mode, self.transfer.name
        )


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
    spatial_samples: int = SPATIAL_SAMPLES,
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
        The light model, see :func:`btfcompress.models.build_light_model`.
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
        fit in ``LEARN_ALL_BYTES`` (2 GiB), else an even sample of that size.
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
    source, path = as_source(data), Path(path)
    spatial = spatial_rank is not None or spatial_energy is not None
    _check_parameters(source, path, quant, spatial, spatial_block)
    transfer = Transfer.fit(domain, source.color_space)
    colour = Colour.fit(color, source.channels, str(source.path))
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
    model.check_fit(dirs)  # refuses ill-posed fits before any work
    if model.data_driven:
        model.learn(dirs, sample_texels(source, learn_texels, colour, transfer))
    block = spatial_block if spatial else 1
    pipe = _Pipeline(source, dirs, transfer, colour, model, block, _rows(source, block, tile_rows))
    spill_dir = str(path.parent) if str(path.parent) else "."
    spills: list[Spill] = []
    try:
        stored, meter, patches = _project_pass(
            pipe, Spill(spill_dir), spills, spatial_samples, spatial, quiet
        )
        pca = None
        if spatial:
            pca = SpatialPCA.fit(patches, block=block, rank=spatial_rank, energy=spatial_energy)
            stored, meter = _spatial_pass(pca, stored, Spill(spill_dir), spills, quiet)
        quantizer = Quantizer.fit(quant, meter.low, meter.high)
        encoder = {
            "btfcompress": __version__,
            "basis": basis,
            "order": order,
            "coeffs": coeffs,
            "chroma_coeffs": chroma_coeffs,
            "ridge": ridge,
        }
        sse, count = _write_pass(path, pipe, stored, pca, quantizer, meter, encoder, quiet)
    finally:
        for spill in spills:
            spill.close()
    return _report(pipe, path, basis, quant, pca, sse, count, time.perf_counter() - start)


def _rows(source: StackSource, block: int, rows: int | None) -> int:
    return tile_rows(source, block, rows)


def _project_pass(pipe, latents, spills, spatial_samples, spatial, quiet):
    """Project every tile into ``latents``; the planes' range and a patch sample."""
    spills.append(latents)
    source, p = pipe.source, pipe.model.num_latents
    meter = RangeMeter(p)
    patch_sample = []
    gen = torch.Generator().manual_seed(0)
    total_patches = -(-source.height // pipe.block) * -(-source.width // pipe.block)
    num_tiles = -(-source.height // pipe.rows)
    for y0, y1, values in progress(
        source.iter_row_blocks(pipe.rows), desc="project", total=num_tiles, quiet=quiet
    ):
        planes = pipe.forward(values)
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
    return latents, meter, (torch.cat(patch_sample) if spatial else None)


def _spatial_pass(pca, latents, scores, spills, quiet):
    """Spatial PCA scores of every spilled tile, and their range."""
    spills.append(scores)
    meter = RangeMeter(pca.rank)
    for i in progress(range(len(latents)), desc="spatial", quiet=quiet):
        s = pca.forward(latents[i])
        scores.append(s)
        meter.update(s)
    return scores, meter


def _write_pass(path, pipe, stored, pca, quantizer, meter, encoder, quiet):
    """Write the container: model, spatial tensors, quantised tiles, header.

    Returns the squared error and sample count of the decoded tiles on the
    stored scale (decoding exactly what the file holds).
    """
    source, p = pipe.source, pipe.model.num_latents
    sse, count = 0.0, 0
    with ContainerWriter(path) as writer:
        config, tensors = pipe.model.state()
        for name, tensor in tensors.items():
            writer.add(f"model/{name}", torch.as_tensor(tensor).detach().cpu().numpy())
        spatial_config = {"kind": "none", "block": 1, "rank": None}
        if pca is not None:
            spatial_config, spatial_tensors = pca.state()
            for name, array in spatial_tensors.items():
                writer.add(f"spatial/{name}", array)
        for i, (y0, y1) in enumerate(progress(pipe.tiles, desc="quantise", quiet=quiet)):
            q = quantizer.forward(stored[i])
            writer.add(f"tile/{i:06d}", q)
            rec = quantizer.inverse(q)
            if pca is not None:
                rec = pca.inverse(rec, planes=p, height=y1 - y0, width=source.width)
            out = pipe.inverse(rec)
            ref = source.read_rows(y0, y1)
            release(source, y0, y1)
            kw = {"color_space": source.color_space, "bit_depth": source.bit_depth}
            diff = stored_scale(out, **kw) - stored_scale(ref, **kw)
            sse += float(diff.square_().sum(dtype=torch.float64))
            count += diff.numel()
            del out, ref, diff
        header = FileHeader(
            source=_source_info(source, pipe.dirs),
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


def _source_info(source: StackSource, dirs: torch.Tensor) -> SourceInfo:
    return SourceInfo(
        height=source.height,
        width=source.width,
        channels=source.channels,
        num_lights=source.num_lights,
        light_dirs=dirs.tolist(),
        color_space=source.color_space,
        bit_depth=source.bit_depth,
        raw_bytes=source.raw_bytes(),
        format=source.format,
        name=Path(source.path).name,
    )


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
        "psnr_db": psnr_from_mse(mse),
        "rmse": math.sqrt(mse),
        "lights": "fitted",
        "encode_seconds": seconds,
        "quant": quant,
        "color": pipe.colour.mode,
        "spatial_rank": None if pca is None else pca.rank,
        "spatial_energy": None if pca is None else pca.energy,
        "tiles": len(pipe.tiles),
        "path": str(path),
    }


def _check_parameters(source, path, quant, spatial, spatial_block) -> None:
    check_quant(quant)
    if source.height * source.width * source.num_lights == 0:
        raise BtfError(
            f"{source.path}: empty stack ({source.num_lights} lights of "
            f"{source.height}x{source.width} texels)"
        )
    if spatial and (not isinstance(spatial_block, int) or spatial_block < 1):
        raise BtfError(f"--spatial-block: expected an integer >= 1, got {spatial_block!r}")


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
