"""Image-coded files without torch: code a model's planes, write the ``.btfc``, read it back.

The coding stage of an encode (header version 2/3, compact as version 4), in NumPy: the
torch encoder (:func:`btfcompress.codec.encode`) and the NumPy engine
(:mod:`btfcompress.codec.numpy_engine`) call the same functions, so for the same planes
they write the same bytes. Nothing here imports torch.

* :class:`FileParts`: what a coded file records besides its planes (the source, the
  stages, the light model's config and tensors, the spatial stage, the tiles);
* :func:`coded_tiles`: the coded row tiles (projection blocks merged up to
  :data:`CODING_TILE_ROWS` rows);
* :func:`coding_target`: the coding MSE and codestream budget a request asks for;
* :func:`plan_planes`: :func:`~btfcompress.codec.planes.plan_coding` of the tiles with
  those targets (a budget is first lowered by a guess of the header and tensors);
* :func:`write_coded` / :func:`write_within`: the container (within ``max_bytes``:
  re-allocated on the measured size until it fits);
* :func:`decoded_planes`: what the written file decodes to, tile by tile (the coefficient
  planes, rotation and texel orders undone), for the encoder's PSNR check;
* :func:`encode_planes`: all of it in one call: the entry point of both engines.

Example (a joint PCA of 9 scores ``planes`` ``(9, H, W)`` float32 on 40 lights, RGB)::

    from btfcompress.codec import coded
    from btfcompress.codec.header import SourceInfo, stored_dirs  # arrays in, arrays out
    from btfcompress.codec.planes import plane_setup

    dirs = stored_dirs(source.light_dirs_array)  # fit the model with these
    setup = plane_setup(9, num_lights=40, channels=3)
    tiles = coded.coded_tiles(height, block_rows)  # [[y0, y1], ...]
    parts = coded.FileParts(
        source=SourceInfo.of(source, dirs), color="rgb", transfer="srgb",
        model_config=config, model_tensors=tensors, from_source=["light_dirs"],
        num_latents=9, per_channel=None, encoder=encoder, tiles=tiles,
    )
    result = coded.encode_planes(path, planes, parts, setup, base_mse=unquantised_mse)
    for y0, y1, decoded in coded.decoded_planes(path):  # (9, y1 - y0, W) float32
        ...  # reconstruct, compare with the input rows
    result.coding  # the report's "coding" entry (result.plane_mse: per plane)

``from_source`` names the model tensors equal to the stored light directions (a compact
file does not store them twice; the decoder takes the header's). Per the header's
convention the light directions in ``source`` are the stored ones
(:func:`~btfcompress.codec.header.stored_dirs`): fit with those.
"""

from __future__ import annotations

import os
import tempfile
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from ..core.protocol import psnr_from_mse
from ..infra.errors import BtfError
from .container import ContainerReader, ContainerWriter
from .header import (
    HEADER_VERSION,
    HEADER_VERSION_GROUPS,
    FileHeader,
    SourceInfo,
    compact_meta,
    expand_meta,
)

__all__ = [
    "BUDGET_SLACK",
    "CODING_LOSS_DB",
    "CODING_TILE_ROWS",
    "CodedResult",
    "FileParts",
    "coded_tiles",
    "coding_target",
    "decoded_planes",
    "encode_planes",
    "open_coder",
    "plan_planes",
    "write_coded",
    "write_within",
]

#: Rows per coded tile by default (image codecs lose efficiency on thin strips: on
#: RealRTI item3, PCA 16 at 0.2 dB coding loss, 64 rows cost 545 KB, 256 rows 512 KB).
CODING_TILE_ROWS = 256
#: Default coding loss: the PSNR the coding may cost against the unquantised model.
CODING_LOSS_DB = 0.2
#: ``max_bytes``: a file this fraction below the budget is re-allocated to spend it.
BUDGET_SLACK = 0.03


@dataclass
class FileParts:
    """What a coded ``.btfc`` records besides the coded planes (see :mod:`.header`).

    ``model_tensors``: the light model's tensors (NumPy arrays), stored as
    ``model/NAME`` except those named in ``from_source`` (equal to the light
    directions: the header names them, ``model.config.from_source``).
    ``spatial``/``spatial_tensors``: the spatial stage's header entry and tensors
    (``spatial/NAME``). ``tiles``: ``[y0, y1]`` per coded tile.
    """

    source: SourceInfo
    color: str
    transfer: str
    model_config: dict[str, Any]
    model_tensors: dict[str, np.ndarray]
    num_latents: int
    per_channel: list[int] | None
    encoder: dict[str, Any]
    tiles: list[list[int]]
    from_source: list[str] = field(default_factory=list)
    spatial: dict[str, Any] = field(
        default_factory=lambda: {"kind": "none", "block": 1, "rank": None}
    )
    spatial_tensors: dict[str, np.ndarray] = field(default_factory=dict)

    @property
    def tile_rows(self) -> int:
        return max(y1 - y0 for y0, y1 in self.tiles)

    def overhead_guess(self) -> int:
        """Bytes guessed for everything but the codestreams (low on purpose: a budget's
        measured levels must cover it, a re-allocation cannot reach levels not measured)."""
        guess = 1024 + sum(int(np.asarray(t).nbytes) for t in self.model_tensors.values()) // 4
        return guess + sum(int(np.asarray(t).nbytes) for t in self.spatial_tensors.values())


def coded_tiles(height: int, block_rows: int, rows: int = CODING_TILE_ROWS) -> list[list[int]]:
    """The coded tiles ``[y0, y1]``: consecutive blocks of ``block_rows`` rows (the
    projection's) merged while a tile stays within ``max(rows, block_rows)`` rows.

    >>> coded_tiles(600, 64)
    [[0, 256], [256, 512], [512, 600]]
    >>> coded_tiles(600, 100)
    [[0, 200], [200, 400], [400, 600]]
    """
    merged: list[list[int]] = []
    for y0 in range(0, height, block_rows):
        y1 = min(height, y0 + block_rows)
        if merged and y1 - merged[-1][0] <= max(rows, block_rows):
            merged[-1][1] = y1
        else:
            merged.append([y0, y1])
    return merged


def settings_targets(settings) -> dict[str, Any]:
    """The coding targets of ``settings`` (an :class:`~btfcompress.settings.EncodeSettings`)
    as :func:`encode_planes` takes them: ``coding_loss``, ``target_psnr``, ``max_bytes``,
    ``lossless`` and auto's internal cap ``coding_mse`` (``settings.extra``). Both engines'
    encoders read them from here, so a coding target is added in one place."""
    return {
        "coding_loss": settings.coding_loss,
        "target_psnr": settings.target_psnr,
        "max_bytes": settings.max_bytes,
        "lossless": settings.lossless,
        "coding_mse": settings.extra.get("coding_mse"),  # auto's trials (coding_target)
    }


def coding_target(
    base_mse: float,
    *,
    coding_loss: float = CODING_LOSS_DB,
    target_psnr: float | None = None,
    max_bytes: float | None = None,
    lossless: bool = False,
    coding_mse: float | None = None,
) -> tuple[float | None, float | None]:
    """``(target coding MSE, codestream budget)`` from the user's targets.

    The coding error adds to the unquantised model's (``base_mse``, stored scale):
    in the orthonormal planes it is orthogonal to the fit residual; clipping to the
    stored range only lowers it. ``coding_mse`` (an internal knob of auto's trials,
    ``EncodeSettings.extra["coding_mse"]``, not a user option) caps the coding MSE
    itself: alone it replaces ``coding_loss``, with ``target_psnr`` the smaller of the
    two holds (:func:`btfcompress.strategies.auto.meet_target`: a file's CV estimate
    adds the coding's MSE, whatever the whole image's unquantised error is).

    >>> coding_target(1e-3, coding_loss=0.2)[0] == 1e-3 * (10**0.02 - 1)
    True
    >>> coding_target(1e-3, target_psnr=20.0, coding_mse=1e-4)[0]
    0.0001
    """
    if lossless:
        return None, None
    if target_psnr is not None:
        target = 10 ** (-target_psnr / 10) - base_mse
        if target <= 0:
            raise BtfError(
                f"target_psnr {target_psnr:g}: impossible for this model; it reaches at most "
                f"{psnr_from_mse(base_mse):.2f} dB on the fitted lights (unquantised)"
            )
    elif max_bytes is not None:  # a budget is a target: the least error within it
        return None, max_bytes
    elif coding_mse is not None:
        target = coding_mse
    else:
        target = base_mse * (10 ** (coding_loss / 10) - 1)
    if coding_mse is not None:
        target = min(target, coding_mse)
    return target, max_bytes


def plan_planes(
    tiles: Any,
    parts: FileParts,
    setup: Any,
    codec: Any,
    *,
    target_mse: float | None,
    max_bytes: float | None,
    lossless: bool = False,
    progress_fn=None,
    mapper=None,
) -> tuple[Any, float | None]:
    """``(plan, budget)``: :func:`~btfcompress.codec.planes.plan_coding` of ``tiles[i]``
    (the ``(P, h, W)`` planes of ``parts.tiles[i]``, arrays or tensors) at ``target_mse``,
    or within ``max_bytes`` less :meth:`FileParts.overhead_guess` (``budget``, corrected by
    :func:`write_within`)."""
    from .planes import plan_coding

    budget = None if max_bytes is None else max(0, max_bytes - parts.overhead_guess())
    plan = plan_coding(
        tiles,
        len(parts.tiles),
        setup,
        codec,
        target_mse=target_mse,
        max_bytes=budget,
        lossless=lossless,
        progress_fn=progress_fn,
        mapper=mapper,
    )
    return plan, budget


def write_coded(path: str | Path, parts: FileParts, plan: Any) -> None:
    """Write the container (atomically): model, spatial and coding tensors, the coded tiles
    of ``plan`` (a :class:`~btfcompress.codec.planes.CodingPlan`), the compact header."""
    with ContainerWriter(path, compact_header=True) as writer:
        for name, array in parts.model_tensors.items():
            if name not in parts.from_source:
                writer.add(f"model/{name}", np.asarray(array))
        for name, array in parts.spatial_tensors.items():
            writer.add(f"spatial/{name}", array)
        for name, array in plan.coder.tensors().items():
            writer.add(f"coding/{name}", array)
        orders = plan.coder.orders
        if orders is not None:
            from .planes import TENSOR

            writer.add(TENSOR, orders.labels)
        lengths = []
        for i in range(len(parts.tiles)):
            blobs = plan.tile_blobs(i)
            lengths.append([len(b) for b in blobs])
            writer.add(
                f"tile/{i:06d}", np.frombuffer(b"".join(blobs), dtype=np.uint8), compress=False
            )
        config = dict(parts.model_config)
        if parts.from_source:
            config["from_source"] = list(parts.from_source)
        stored = sorted(k for k in parts.model_tensors if k not in parts.from_source)
        header = FileHeader(
            source=parts.source,
            color=parts.color,
            transfer=parts.transfer,
            model={"config": config, "tensors": stored},
            num_latents=parts.num_latents,
            quant=None,
            spatial=parts.spatial,
            tile_rows=parts.tile_rows,
            tiles=parts.tiles,
            coefficients={
                "per_channel": parts.per_channel,
                "texel_groups": None if orders is None else orders.to_meta(),
            },
            encoder=parts.encoder,
            coding={**plan.coder.to_meta(), "lengths": lengths},
            version=HEADER_VERSION if orders is None else HEADER_VERSION_GROUPS,
        )
        meta, header_tensors = compact_meta(header.to_json())
        for name, array in header_tensors.items():
            writer.add(name, array)
        writer.meta.update(meta)


def write_within(
    path: str | Path,
    max_bytes: float,
    parts: FileParts,
    plan: Any,
    target_mse: float | None = None,
    write=None,
) -> None:
    """Write a file of at most ``max_bytes`` that spends it: sized in a temporary file,
    re-allocated with what the header and tensors really take (until the file is within
    :data:`BUDGET_SLACK` of ``max_bytes``, or the allocation stops growing), then moved to
    ``path`` (nothing is written there if it cannot fit). ``write(path, parts, plan)``
    writes one file (default :func:`write_coded`; the multi-view encoder passes its own)."""
    write = write_coded if write is None else write
    from ..infra.atomic import commit

    path = Path(path)
    with tempfile.TemporaryDirectory(dir=path.parent if str(path.parent) else ".") as tmp:
        trial = Path(tmp) / "size.btfc"
        best = Path(tmp) / "best.btfc"
        have = 0
        for _ in range(6):
            write(trial, parts, plan)
            size = trial.stat().st_size
            fixed = size - plan.stream_bytes()
            if size <= max_bytes:
                grown = size > have
                if grown:
                    os.replace(trial, best)
                    have = size
                if size >= (1 - BUDGET_SLACK) * max_bytes or not grown or target_mse is not None:
                    break
            elif fixed > max_bytes:
                raise BtfError(
                    f"max_bytes {max_bytes}: the model and header alone take {fixed} bytes"
                )
            before = plan.stream_bytes()
            plan.reallocate(max_bytes=max_bytes - fixed - 16, target_mse=target_mse)
            if have and plan.stream_bytes() <= before:
                break  # more codestream bytes cannot be spent (every plane at its finest)
        if not have:
            raise BtfError(f"max_bytes {max_bytes}: the allocation did not converge; raise it")
        commit(best, path)  # atomic.commit: a late Ctrl-C finds it complete


def open_coder(reader: ContainerReader, header: FileHeader, where: str) -> tuple[Any, list]:
    """``(coder, lengths)``: the :class:`~btfcompress.codec.planes.PlaneCoder` of an opened
    coded file (its texel orders attached) and the codestream lengths per tile and plane.
    One-line :class:`~btfcompress.infra.errors.BtfError` for an incomplete header."""
    from .planes import PlaneCoder

    try:
        names = [f"r{c}" for c in range(len(header.coding.get("rotation") or []))]
        names += ["mix"] if header.coding.get("mix") else []
        tensors = {n: reader.read(f"coding/{n}") for n in names}
        coder = PlaneCoder.from_meta(header.coding, tensors)
        lengths = [[int(n) for n in t] for t in header.coding["lengths"]]
    except BtfError:
        raise
    except (KeyError, TypeError, ValueError) as exc:
        raise BtfError(
            f"{where}: incomplete .btfc coding header ({exc!r} missing or bad)"
        ) from None
    groups = header.coefficients.get("texel_groups")
    if groups is not None:  # per-texel orders (header version 3)
        from .planes import TENSOR, TexelOrders

        orders = TexelOrders.from_meta(groups, reader.read(TENSOR), where)
        orders.fill = coder.fill  # a cut plane is its mean, as a dropped one
        coder.orders = orders
    return coder, lengths


def decoded_planes(path: str | Path, *, block: int = 1) -> Iterator[tuple[int, int, np.ndarray]]:
    """``(y0, y1, planes)`` per tile of the coded file at ``path``: the planes ``(P, h, w)``
    float32 it decodes to (rotation and texel orders undone; with a spatial stage of
    ``block``-sided patches, its score planes, ``h = ceil((y1 - y0) / block)``)."""
    reader = ContainerReader(path)
    where = str(reader.path)
    header = FileHeader.from_json(
        expand_meta(reader.meta, reader.read, where),
        where,
        tensors=reader.tensors,
        check_model=False,  # the planes only: the model is the caller's
    )
    if header.coding is None:
        raise BtfError(f"{where}: not an image-coded .btfc (header version 1)")
    coder, lengths = open_coder(reader, header, where)
    width = header.source.width
    for i, (y0, y1) in enumerate(header.tiles):
        shape = (-(-(y1 - y0) // block), -(-width // block))
        yield y0, y1, coder.decode_tile(reader.read(f"tile/{i:06d}"), lengths[i], shape, y0)


@dataclass
class CodedResult:
    """What :func:`encode_planes` did.

    ``coding``: the encode report's ``coding`` entry (codec, levels, dropped and
    lossless planes, the file's codestream bytes and coding MSE, the allocation's
    predictions, ``target_coding_mse``, ``unquantised_mse``:
    :meth:`~btfcompress.codec.planes.CodingPlan.report`); ``plane_mse``: the coding MSE
    per stored plane (the loss
    warning's shares); ``texel_orders``: the report of ``refine`` (None without).
    """

    plan: Any
    coding: dict[str, Any]
    plane_mse: list[float]
    texel_orders: dict[str, Any] | None = None


def encode_planes(
    path: str | Path,
    planes: Any,
    parts: FileParts,
    setup: Any,
    *,
    base_mse: float,
    codec: Any = "jpegxl",
    effort: int | None = None,
    coding_loss: float = CODING_LOSS_DB,
    target_psnr: float | None = None,
    max_bytes: float | None = None,
    lossless: bool = False,
    coding_mse: float | None = None,
    progress_fn=None,
    mapper=None,
    refine=None,
) -> CodedResult:
    """Code ``planes`` and write the ``.btfc`` at ``path``: the coding stage of every
    single-view encode (the NumPy engine's entry point; the torch encoder's too).

    Parameters
    ----------
    path : str or Path
        The output, written atomically.
    planes : array ``(P, H, W)`` float32, or a sequence of tiles
        The model's latent planes (PCA scores, or analytic coefficients before the
        rotation), whole or as the ``(P, y1 - y0, W)`` planes of each of ``parts.tiles``
        (arrays or torch tensors: the same bytes).
    parts : FileParts
        The rest of the file; ``parts.tiles`` cut the planes (:func:`coded_tiles`).
    setup : PlaneSetup
        :func:`~btfcompress.codec.planes.plane_setup` (rotation, gains, exact planes).
    base_mse : float
        The unquantised model's MSE on the stored scale (the coding loss is relative to it).
    codec : str or PlaneCodec
        The image codec (a name of :data:`~btfcompress.codec.planes.CODECS`, with
        ``effort``, or a codec).
    coding_loss, target_psnr, max_bytes, lossless
        As the encode settings of the same names (:func:`coding_target`).
    coding_mse : float, optional
        A cap on the coding MSE (auto's trials; :func:`coding_target`).
    progress_fn : callable, optional
        ``progress_fn(iterable) -> iterable`` around the measurement of the tiles.
    mapper : callable, optional
        ``map(fn, items) -> list`` running the measurement elsewhere (same bytes).
    refine : callable, optional
        ``refine(plan, tiles, target_mse, budget) -> (plan, cut_mse, report)`` between the
        allocation and the write (the torch encoder's per-texel orders).

    Returns
    -------
    CodedResult
    """
    from .planes import get_codec

    plane_codec = get_codec(codec, effort=effort) if isinstance(codec, str) else codec
    tiles = planes
    if hasattr(planes, "ndim") and planes.ndim == 3:
        tiles = [planes[:, y0:y1] for y0, y1 in parts.tiles]
    target, within = coding_target(
        base_mse,
        coding_loss=coding_loss,
        target_psnr=target_psnr,
        max_bytes=max_bytes,
        lossless=lossless,
        coding_mse=coding_mse,
    )
    plan, budget = plan_planes(
        tiles,
        parts,
        setup,
        plane_codec,
        target_mse=target,
        max_bytes=within,
        lossless=lossless,
        progress_fn=progress_fn,
        mapper=mapper,
    )
    cut, report = 0.0, None
    if refine is not None:
        plan, cut, report = refine(plan, tiles, target, budget)
    if within is None:
        write_coded(path, parts, plan)
    else:
        write_within(path, within, parts, plan, None if target is None else target - cut)
    coding = plan.report()
    plane_mse = coding.pop("plane_mse")
    coding["target_coding_mse"] = target
    coding["unquantised_mse"] = base_mse
    return CodedResult(plan, coding, plane_mse, report)
