"""Multi-view ``.btfc``: every view of a BTF in one file, coded across views.

Pipeline (:func:`encode_multiview`):

1. Every view ``v`` goes through the single-view stages (transfer, colour,
   one light model shared by all views) to latent planes ``X_v`` ``(P, H, W)``,
   fitted at that view's own lights.
2. **Cross-view PCA** of the planes. With ``x_v`` the flattened planes,
   ``mu`` their mean over views and ``G = (X - mu)(X - mu)^T`` the ``V x V``
   Gram matrix, ``G = U diag(lambda) U^T``; the file keeps ``mu``, the
   ``R`` component planes ``B_r = U_r^T (X - mu)`` and the view scores
   ``U`` ``(V, R)``: ``x_v ~ mu + sum_r U[v, r] B_r``. ``R`` is
   ``view_rank``, or the smallest rank keeping ``view_energy`` of the
   variance; ``R = V - 1`` is lossless before quantisation. Neighbouring views
   are strongly correlated (the same texture under the same lights, shifted
   by parallax), so few components carry most of the variance.
3. **Image coding** (the default, header version 2). Before the PCA an analytic
   model's planes are rotated, ``z_v = R c_v`` with ``R^T R = sum_v A_v^T A_v`` (the
   design at every view's lights stacked), and mixed across colour channels by their
   KLT (:class:`~btfcompress.codec.planes.LatentRotation`); the PCA's Gram matrix is
   weighted by the plane gains ``h_p``, so it minimises the reconstruction error. By
   default every component is kept (``R = V - 1``). The mean's ``P`` planes and each
   component's ``P`` planes are coded by
   :func:`~btfcompress.codec.planes.plan_coding` with gains ``h_p`` (mean) and
   ``h_p / V`` (components): the columns of ``U`` are orthonormal and orthogonal to
   the all-ones vector, so the coding MSE over every (view, light) is the sum of the
   planes' weighted MSEs, exactly when every view has the same lights (else on
   average over the views). The allocation meets ``coding_loss`` / ``target_psnr``
   (checked on what the file decodes to) within ``max_bytes`` (the whole file).
   Dropped components cost 0 bytes.
4. **Uniform quantisation** (``quant``, header version 1). Per latent plane ``p``
   let ``s_p`` be the step the single-view coder would use (the plane's range over
   all views / 255 for u8, / 65535 for u16). ``(sqrt(V) mu, B)`` is an orthonormal transform of
   the views, so equal steps on it are MSE-optimal: components use
   ``c_p = s_p sqrt(V / (1 + R))`` and the mean ``c_p / sqrt(V)``, which keeps
   the expected quantisation MSE per view equal to the single-view coder's
   at the same ``--quant``. Integers are stored in the smallest signed type
   that holds them, zstd-compressed per row tile (most high components
   quantise to 0). ``f16`` / ``f32`` store the floats themselves.

Quantisation bound (``quant`` files): latent ``p`` of view ``v`` is off by at most
``m_p / 2 + sum_r |U[v, r]| c_p / 2`` (``m_p`` the mean's step) plus float32
rounding; the light model and the inverse colour matrix map it to values as in
:func:`btfcompress.codec.quantization_bound`.

Between measured views (:meth:`CompressedBTF.decode` at any direction) the
scores are interpolated: the three measured views nearest in angle, weights
proportional to ``1 / angle^2`` normalised to sum 1 (a measured view itself
when it is within 0.01 degree). Because reconstruction is linear in the
scores, this equals blending the three views' decoded light stacks in the
fitting domain. It does not model parallax: features at height move between
views, and a blend of two views shows them doubled, faintly.

Determinism: a float32 product's rounding follows MKL's thread count, so every
number that decides the file (projection, rotation, PCA, the decoded error) is
computed on one torch thread, the same here as on a one-thread Dask worker; the
views run in parallel instead. 1 or N threads, 1 or N workers: the same bytes.
"""

from __future__ import annotations

import contextlib
import functools
import json
import math
import os
import tempfile
import time
import warnings
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from .. import __version__
from ..core.btf import BTF
from ..core.multiview_btf import MultiViewBTF, MultiViewSource, view_index
from ..core.protocol import compression_ratio, psnr_from_mse, stored_scale
from ..infra.errors import BtfError, CodingLossWarning
from ..infra.progress import progress
from ..models import build_light_model, model_from_state
from ..strategies.auto import _Trials
from . import planes as pc
from .coded import write_within
from .container import ContainerReader, ContainerWriter
from .decode import reconstruct_planes
from .encode import CODING_LOSS_DB, CODING_TILE_ROWS
from .limits import check_multiview_meta
from .stages import Colour, Transfer
from .streaming import memory_header

__all__ = [
    "KIND",
    "CompressedBTF",
    "choose_model",
    "MultiViewHeader",
    "encode_auto_views",
    "encode_multiview",
    "describe_multiview",
    "is_multiview_file",
    "multiview_bound",
    "open_multiview",
    "scored_views",
]

#: ``meta["kind"]`` of a multi-view ``.btfc``.
KIND = "btfc-multiview"
#: Version 2: image-coded planes (``coding``, ``rotation``); ``quant`` files stay version 1.
VERSION = 2
#: The versions this reader decodes.
READS = (1, 2)
#: Per stored plane, the 16-bit map and the fill of a dropped plane (tensors ``coding/KEY``).
_CODING_ARRAYS = ("offset", "scale", "fill")
_LEVELS = {"u8": 255, "u16": 65535}
#: Float64 elements per chunk of the cross-view PCA (bounds its working memory).
_CHUNK = 1 << 24
#: Views within this angle (radians) of a measured view decode as that view.
SNAP_RADIANS = math.radians(0.01)
DEFAULT_VIEW_ENERGY = 0.995


@dataclass
class MultiViewHeader:
    """The header of a multi-view ``.btfc`` (``meta`` of the container)."""

    source: dict[str, Any]
    color: str
    transfer: str
    model: dict[str, Any]
    num_latents: int
    view_rank: int
    view_energy: float
    quant: dict[str, Any] | None
    tiles: list[list[int]]
    encoder: dict[str, Any] = field(default_factory=dict)
    #: Version 2, image-coded planes: the plane coder (``PlaneCoder.to_meta`` and the
    #: codestream ``lengths`` per tile and stored plane), or None (``quant``).
    coding: dict[str, Any] | None = None
    #: Version 2: the per-channel counts of the latent rotation (tensors ``rotation/r{c}``).
    rotation: list[int] | None = None
    kind: str = KIND
    version: int = VERSION

    def to_json(self) -> dict[str, Any]:
        out = asdict(self)
        if self.coding is None and self.rotation is None:  # version 1's keys, as it wrote them
            del out["coding"], out["rotation"]
        return out

    @classmethod
    def read(cls, reader: ContainerReader) -> MultiViewHeader:
        """The header of an opened file, checked against the limits before any tensor read."""
        where = str(reader.path)
        header = cls.from_json(reader.meta, where)
        check_multiview_meta(reader.meta, reader.tensors, where)
        if header.coding is not None:
            header._check_coding(where)
        return header

    def _check_coding(self, where: str) -> None:
        """Version 2: a level per stored plane, per tile a codestream length per stream of
        the layout (:mod:`btfcompress.codec.planes.streams`: per plane or per level)."""
        from .planes.streams import STREAM_LAYOUTS
        from .planes.streams import count as count_streams

        planes = int(self.num_latents) * (1 + int(self.view_rank))
        try:
            lengths, index = self.coding["lengths"], self.coding["level_index"]
            layout = self.coding.get("streams", "plane")
            if layout not in STREAM_LAYOUTS:
                raise TypeError(f"streams {layout!r}")
            ok = len(index) == planes
            streams = (
                count_streams(
                    layout,
                    [-1 if i == -1 else v for i, v in zip(index, self.coding["levels"])],
                )
                if ok
                else -1
            )
            ok = ok and len(lengths) == len(self.tiles)
            ok = ok and all(len(t) == streams for t in lengths)
        except (KeyError, TypeError) as exc:
            raise BtfError(f"{where}: incomplete multi-view coding header ({exc!r})") from None
        if not ok:
            raise BtfError(
                f"{where}: header coding: expected a level for each of the {planes} stored "
                f"planes and, per tile, a length per codestream of the {layout!r} layout"
            )

    @classmethod
    def from_json(cls, meta: dict[str, Any], where: str) -> MultiViewHeader:
        if meta.get("kind") != KIND:
            raise BtfError(f"{where}: not a multi-view .btfc (kind {meta.get('kind')!r})")
        if meta.get("version") not in READS:
            raise BtfError(
                f"{where}: multi-view version {meta.get('version')!r}; reads "
                f"{', '.join(map(str, READS))}"
            )
        try:
            h = cls(**{k: meta[k] for k in cls.__dataclass_fields__ if k in meta})
            src = h.source
            int(src["num_views"]), int(src["num_lights"]), int(src["height"])
            h.model["config"]  # noqa: B018
            if h.coding is None:
                h.quant["dtype"]  # noqa: B018
        except (KeyError, TypeError, ValueError) as exc:
            raise BtfError(f"{where}: incomplete multi-view header ({exc!r} missing)") from None
        return h


def is_multiview_file(path: str | Path) -> bool:
    """A ``.btfc`` written by :func:`encode_multiview`."""
    try:
        return ContainerReader(path).meta.get("kind") == KIND
    except (BtfError, OSError):
        return False


class _Memory(MultiViewSource):
    def read_view_values(self, index: int) -> torch.Tensor:
        return self._btf.values[index]


def _as_source(data) -> MultiViewSource:
    if isinstance(data, MultiViewSource):
        return data
    if isinstance(data, MultiViewBTF):
        src = _Memory(**memory_header(data), view_dirs=data.view_dirs, light_dirs=data.light_dirs)
        src._btf = data
        return src
    from ..io.multiview import open_btf

    return open_btf(data)


def _steps(mode, low, high, rank, views):
    """Per-plane steps ``(mean, component)`` of the integer modes."""
    span = (high - low).clamp(min=0)
    base = torch.where(span > 0, span / _LEVELS[mode], torch.ones_like(span))
    comp = base * math.sqrt(views / (1 + rank))
    return comp / math.sqrt(views), comp


def _int_array(q: torch.Tensor) -> np.ndarray:
    m = int(q.abs().max()) if q.numel() else 0
    dtype = np.int8 if m < 2**7 else np.int16 if m < 2**15 else np.int32
    if m >= 2**31:
        raise BtfError("multi-view quantisation: a latent exceeds the int32 range; use f32")
    return q.to(torch.int64).numpy().astype(dtype)


@contextlib.contextmanager
def _one_torch_thread():
    """torch (and its MKL) on one thread inside: a float32 product's rounding follows the
    thread count, so every number that decides the file is computed on one thread, the same
    in this process as on a one-thread Dask worker (parallelism comes from views instead)."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        yield
    finally:
        torch.set_num_threads(before)


def _over_views(work, nv: int, read, *, desc: str, quiet) -> list:
    """``[work(v, read(v)) for v in range(nv)]``: views read here in order, ``work`` on a
    pool of the thread budget (:func:`btfcompress.infra.threads.get_threads`), each task on one
    torch thread; at most the pool size + 1 views in memory."""
    from concurrent.futures import ThreadPoolExecutor

    from ..infra.threads import get_threads

    n = max(1, min(get_threads(), nv))
    out: list = [None] * nv
    with _one_torch_thread(), ThreadPoolExecutor(n) as pool:
        pending: dict[int, Any] = {}
        for v in progress(range(nv), desc=desc, quiet=quiet):
            pending[v] = pool.submit(work, v, read(v))
            if len(pending) > n:
                first = min(pending)
                out[first] = pending.pop(first).result()
        for v, fut in pending.items():
            out[v] = fut.result()
    return out


def encode_multiview(
    data,
    path: str | Path,
    *,
    basis: str,
    order: int | None = None,
    coeffs: int | None = None,
    chroma_coeffs: int | None = None,
    quant: str | None = None,
    codec: str = "jpegxl",
    coding_loss: float = CODING_LOSS_DB,
    target_psnr: float | None = None,
    cv: bool = False,
    max_bytes: int | None = None,
    lossless: bool = False,
    codec_effort: int | None = None,
    color: str = "rgb",
    domain: str = "stored",
    ridge: float = 0.0,
    view_rank: int | None = None,
    view_energy: float | None = None,
    tile_rows: int | None = None,
    learn_texels: int = 20000,
    model_options: dict[str, Any] | None = None,
    mapper=None,
    quiet: bool | None = None,
    extra: dict[str, Any] | None = None,
) -> dict[str, Any]:
    """Compress every view of a BTF into one ``.btfc`` (see the module docstring).

    Parameters
    ----------
    data : MultiViewBTF, MultiViewSource or a path :func:`btfcompress.io.open_btf` reads
    basis, order, coeffs, chroma_coeffs, ridge, model_options, color, domain
        As for :func:`btfcompress.codec.encode`; one light model for all views.
    quant, codec, coding_loss, target_psnr, cv, max_bytes, lossless, codec_effort
        As for :func:`btfcompress.codec.encode`: by default the mean and component
        planes are image-coded (JPEG XL) with the rate allocated over all of them;
        ``target_psnr`` is met on the fitted (view, light) pairs and ``max_bytes`` is
        spent on the whole file (the least error within it), or the encode is refused
        in one line. ``quant`` (``u8``, ``u16``, ``f16``, ``f32``) stores them uniformly
        quantised and zstd-compressed instead (header version 1). With
        ``basis="auto"`` they mean what they mean for one stack
        (:func:`encode_auto_views`; ``cv``: ``target_psnr`` on the cross-validated
        estimate, auto only).
    view_rank, view_energy : optional
        Components of the cross-view PCA: a rank (0 .. V - 1), or the smallest
        rank keeping this fraction of the variance. Default: all ``V - 1`` for
        image-coded planes (the allocation drops the components not worth their
        bytes), the rank keeping 0.995 with ``quant``.
    tile_rows : int, optional
        Rows per random-access tile (default 256 for image-coded planes, 64 with ``quant``).
    mapper : callable, optional
        ``map(fn, items, common=None) -> list`` that runs the per-view work (and the
        plane measurement) elsewhere, e.g.
        :func:`btfcompress.codec.distributed.dask_mapper`; the file is byte-identical.
    extra : dict, optional
        Internal knobs of the strategies, as ``EncodeSettings.extra`` (not user options):
        ``coding_mse`` caps the coding MSE of image-coded planes
        (:func:`btfcompress.codec.coded.coding_target`; auto's trials).

    Returns
    -------
    report : dict
        ``bytes``, ``raw_bytes``, ``ratio``, ``psnr_db`` / ``rmse`` over every
        (view, light) pair on the stored scale, ``views``, ``view_rank``,
        ``view_energy`` (variance kept), ``num_coeffs``, ``encode_seconds``, ``path``;
        image-coded: ``psnr_unquantised_db``, ``coding_loss_db`` and ``coding``
        (the allocation, as :func:`btfcompress.codec.encode` reports it).
    """
    start = time.perf_counter()
    src, path = _as_source(data), Path(path)
    fields = {  # the light model's
        "basis": basis,
        "order": order,
        "coeffs": coeffs,
        "chroma_coeffs": chroma_coeffs,
        "color": color,
        "model_options": model_options,
    }
    coding = {
        "quant": quant,
        "codec": codec,
        "coding_loss": coding_loss,
        "target_psnr": target_psnr,
        "max_bytes": max_bytes,
        "lossless": lossless,
        "codec_effort": codec_effort,
    }
    strategy = "auto" if basis == "auto" else "fixed"
    plane_codec = _check_arguments(
        src, path, coding, view_rank, view_energy, tile_rows, strategy=strategy, cv=cv
    )
    if basis == "auto":  # the single-view rules, on trial encodes of every view
        rest = {
            "domain": domain,
            "ridge": ridge,
            "view_rank": view_rank,
            "view_energy": view_energy,
            "tile_rows": tile_rows,
            "learn_texels": learn_texels,
            "mapper": mapper,
        }
        return encode_auto_views(src, path, fields, coding, rest, cv=cv, quiet=quiet)
    job = _prepare(src, fields, domain, ridge, learn_texels, mapper, quiet)
    if quant is not None:
        report = _encode_quantised(job, path, quant, view_rank, view_energy, tile_rows or 64)
    else:
        targets = {"coding_loss": coding_loss, "target_psnr": target_psnr, "lossless": lossless}
        targets["coding_mse"] = (extra or {}).get("coding_mse")  # auto's trials
        rows = tile_rows or CODING_TILE_ROWS
        report = _encode_coded(
            job, path, plane_codec, targets, max_bytes, view_rank, view_energy, rows
        )
    report.update(basis=fields["basis"], encode_seconds=time.perf_counter() - start)
    return report


def _prepare(src, fields: dict[str, Any], domain, ridge, learn_texels, mapper, quiet) -> _Job:
    """The stages and the one light model of every view (learned if data-driven), checked
    against each view's lights: what every later step shares."""
    transfer = Transfer.fit(domain, src.color_space)
    colour = Colour.fit(fields["color"], src.channels, str(src.path))
    model = build_light_model(
        fields["basis"],
        channels=src.channels,
        order=fields["order"],
        coeffs=fields["coeffs"],
        chroma_coeffs=fields["chroma_coeffs"],
        ridge=ridge,
        options=fields["model_options"],
    )
    dirs = [src.light_dirs[v].to(torch.float64).contiguous() for v in range(src.num_views)]
    for d in dirs:
        model.check_fit(d)
    if model.data_driven:
        with _one_torch_thread():
            _learn(model, src, dirs, colour, transfer, learn_texels)
    job = _Job(src, dirs, model, colour, transfer, mapper, quiet)
    names = ("basis", "order", "coeffs", "chroma_coeffs")
    job.encoder = {"btfcompress": __version__, **{n: fields[n] for n in names}, "ridge": ridge}
    return job


#: Views the light model is chosen on for ``basis="auto"`` (evenly spread over the file).
AUTO_VIEWS = 3


def _model_fields(cand) -> dict[str, Any]:
    """The light-model fields of an auto candidate (``basis`` ... ``model_options``)."""
    from ..settings import EncodeSettings

    s = cand.settings(EncodeSettings())
    names = ("basis", "order", "coeffs", "color", "chroma_coeffs", "model_options")
    return {name: getattr(s, name) for name in names}


def scored_views(
    data,
    *,
    views: int = AUTO_VIEWS,
    domain: str = "stored",
    quant: str | None = "u8",
    targeted: bool = False,
    quiet: bool | None = None,
) -> tuple[list, dict[str, Any]]:
    """Every auto candidate scored on ``views`` views spread evenly over the file.

    :func:`btfcompress.strategies.auto.cross_validate` scores each view at its own lights
    (leave-one-light-out, ``quant`` as for one stack); a candidate's ``cv_psnr_db`` is
    the PSNR of its mean CV MSE over those views (**the multi-view CV estimate**: the
    error at a light not captured, at a measured view), its ``fit_psnr_db`` the same
    mean of the fitted-light MSEs. Data-driven candidates only when every view has the
    same lights (the multi-view encoder learns one model for all); a target's or a
    budget's (``targeted``) larger ones as for one stack.

    Returns
    -------
    (candidates, info)
        The combined candidates and facts about the run (``views``: the indices scored).
    """
    import dataclasses

    from ..strategies import auto as autobasis
    from ..strategies.candidates import DATA_DRIVEN, TARGET_DATA_DRIVEN

    src = _as_source(data)
    nv = src.num_views
    picks = sorted({round(i * (nv - 1) / max(1, views - 1)) for i in range(min(views, nv))})
    same = all(torch.equal(src.light_dirs[v], src.light_dirs[0]) for v in range(nv))
    driven = [*DATA_DRIVEN, *(TARGET_DATA_DRIVEN if targeted else [])] if same else []
    with warnings.catch_warnings():  # the chooser's own trial encodes are not the file
        warnings.simplefilter("ignore", CodingLossWarning)
        runs = [
            autobasis.cross_validate(
                src.read_view(v), domain=domain, quant=quant, data_driven=driven, quiet=quiet
            )
            for v in picks
        ]
    combined = []
    for cands in zip(*(cands for cands, _ in runs)):
        if len({c.label() for c in cands}) != 1:
            raise BtfError("basis 'auto': the views' candidates differ")
        combined.append(
            dataclasses.replace(
                cands[0],
                cv_psnr_db=_mean_psnr([c.cv_psnr_db for c in cands]),
                fit_psnr_db=_mean_psnr([c.fit_psnr_db for c in cands]),
                cv_fold_psnr_db=[],
            )
        )
    info = {
        **{k: v for k, v in runs[0][1].items() if k not in ("seconds", "candidates")},
        "views": picks,
        "estimate": "mean leave-one-light-out MSE over the views scored",
        "candidates": len(combined),
        "seconds": sum(i["seconds"] for _, i in runs),
    }
    return combined, info


def choose_model(
    data,
    *,
    views: int = AUTO_VIEWS,
    domain: str = "stored",
    target_psnr: float | None = None,
    quant: str | None = "u8",
) -> dict[str, Any]:
    """The light model :func:`btfcompress.strategies.auto.choose` picks from
    :func:`scored_views` (the fewest coefficients within the knee of the best, or the
    fewest meeting ``target_psnr`` on the fitted lights), on the estimates alone.

    Returns
    -------
    dict
        ``encode`` (the keywords for :func:`encode_multiview`: basis, order, coeffs,
        model_options, color, chroma_coeffs), ``choice`` and ``runner_up`` (labels),
        ``views`` (the indices scored), ``cv_psnr_db``.
    """
    from ..strategies import auto as autobasis

    cands, info = scored_views(
        data, views=views, domain=domain, quant=quant, targeted=target_psnr is not None
    )
    chosen, runner = autobasis.choose(cands, target_psnr=target_psnr)
    return {
        "encode": _model_fields(chosen),
        "choice": chosen.label(),
        "runner_up": None if runner is None else runner.label(),
        "views": info["views"],
        "cv_psnr_db": chosen.cv_psnr_db,
    }


def encode_auto_views(
    src, path: Path, fields: dict[str, Any], coding: dict[str, Any], rest: dict[str, Any],
    *, cv: bool = False, quiet: bool | None = None,
) -> dict[str, Any]:  # fmt: skip
    """``basis="auto"`` on every view: the single-view rules of
    :mod:`btfcompress.strategies.auto`, on :func:`scored_views`' candidates, each trial a
    whole multi-view encode (:class:`_ViewTrials`).

    No target: :func:`~btfcompress.strategies.auto.default_point` (its planes coded so
    that the file's CV estimate is at most ``coding_loss`` below the model's);
    ``max_bytes``: :func:`~btfcompress.strategies.auto.meet_budget` (spent, the best
    file CV estimate kept; ``auto.budget_used``, ``auto.budget_note``); ``target_psnr``:
    :func:`~btfcompress.strategies.auto.meet_target` (``cv``: on the file's CV
    estimate). The file's CV estimate is the candidate's plus the coding's measured
    error over every (view, light) (:func:`~btfcompress.strategies.auto.file_cv_mse`).
    ``fields``: the light-model keywords (all None but ``model_options``, which is laid
    over the chosen model's); ``coding``: the coding keywords; ``rest``: the others.
    """
    from ..settings import EncodeSettings
    from ..strategies import auto as autobasis

    t0 = time.perf_counter()
    if any(fields[name] is not None for name in ("order", "coeffs", "chroma_coeffs")):
        raise BtfError("basis 'auto' chooses the order and coefficients; give neither")
    max_bytes, target = coding["max_bytes"], coding["target_psnr"]
    cands, info = scored_views(
        src,
        domain=rest["domain"],
        quant=coding["quant"],
        targeted=max_bytes is not None or target is not None,
        quiet=quiet,
    )
    search_seconds = time.perf_counter() - t0
    untargeted = {**coding, "target_psnr": None, "max_bytes": None}
    base = EncodeSettings(**{k: v for k, v in untargeted.items()})
    with tempfile.TemporaryDirectory(dir=str(path.parent) or ".") as tmp:
        trials = _ViewTrials(src, base, Path(tmp), quiet)
        trials.keywords = {**untargeted, **rest, "model_options": fields["model_options"]}
        shape = (src.num_lights, src.channels)
        pick = autobasis.pick_and_write(
            cands, trials, path, max_bytes, target, cv, coding["quant"], shape, quiet
        )
    return autobasis.finish_report(pick, path, trials.tried, info, search_seconds, t0, max_bytes)


class _ViewTrials(_Trials):
    """Auto's trial encodes (:class:`btfcompress.strategies.auto._Trials`), each a whole
    multi-view encode: ``keywords`` are :func:`encode_multiview`'s besides the model
    (the caller's ``model_options`` laid over the candidate's)."""

    keywords: dict[str, Any]

    def encode(self, cand, out: Path, **kw) -> dict[str, Any]:
        chosen = _model_fields(cand)
        given = self.keywords.get("model_options") or {}
        keywords = {**self.keywords, **chosen, **kw}
        keywords["model_options"] = {**(chosen["model_options"] or {}), **given} or None
        return encode_multiview(self.source, out, quiet=True, **keywords)


def _mean_psnr(values: list[float | None]) -> float | None:
    """The PSNR of the mean MSE of PSNRs (None if any is None)."""
    if any(v is None for v in values):
        return None
    return psnr_from_mse(sum(10 ** (-v / 10) for v in values) / len(values))


def _check_arguments(
    src, path, coding: dict[str, Any], view_rank, view_energy, tile_rows, *, strategy, cv
):
    """One-line errors for bad arguments (``coding``: the coding fields,
    :func:`btfcompress.settings.check_coding`, for ``strategy`` "fixed" or "auto"); the
    plane codec (None with ``quant``)."""
    from ..settings import check_coding
    from .encode import _check_output

    check_coding(coding, strategy=strategy)  # fixed: a quantised file meets no target
    if cv and strategy != "auto":
        raise BtfError("cv: only with basis='auto' (a fixed basis meets target_psnr exactly)")
    if cv and coding["target_psnr"] is None:
        raise BtfError("cv: only with target_psnr (the cross-validated estimate meets it)")
    quant, codec = coding["quant"], coding["codec"]
    plane_codec = None if quant is not None else pc.get_codec(codec, effort=coding["codec_effort"])
    if view_rank is not None and view_energy is not None:
        raise BtfError("view rank and view energy: give at most one")
    if view_energy is not None and not 0 < view_energy <= 1:
        raise BtfError(f"view energy: expected a fraction in (0, 1], got {view_energy}")
    nv = src.num_views
    if view_rank is not None and not 0 <= view_rank <= max(0, nv - 1):
        raise BtfError(f"view rank: expected 0 .. {max(0, nv - 1)} for {nv} views, got {view_rank}")
    if tile_rows is not None and tile_rows < 1:
        raise BtfError(f"tile rows: expected >= 1, got {tile_rows}")
    _check_output(path)
    return plane_codec


@dataclass
class _Job:
    """What every stage of one multi-view encode shares."""

    src: MultiViewSource
    dirs: list[torch.Tensor]
    model: Any
    colour: Colour
    transfer: Transfer
    mapper: Any
    quiet: bool | None
    encoder: dict[str, Any] = field(default_factory=dict)

    @property
    def state(self):
        return self.model.state()

    @property
    def stages(self) -> tuple[str, str]:
        return (self.colour.mode, self.transfer.name)

    @property
    def kw(self) -> dict[str, Any]:
        return {"color_space": self.src.color_space, "bit_depth": self.src.bit_depth}

    def project(self, with_error: bool) -> tuple[torch.Tensor, float, int]:
        """Latent planes of every view ``(V, P, H, W)`` float32, and (``with_error``) the
        squared error and count of the unquantised model on the stored scale."""
        nv, state = self.src.num_views, self.state
        common = (state, self.stages, self.kw if with_error else None)
        if self.mapper is None:
            out = _over_views(
                lambda v, values: _project(values, self.dirs[v], *common),
                nv,
                self.src.read_view_values,
                desc="project views",
                quiet=self.quiet,
            )
        else:
            jobs = [(_remote_spec(self.src, v), self.dirs[v]) for v in range(nv)]
            out = self.mapper(_project_remote, jobs, common=common)
        planes = torch.stack([o[0] for o in out])
        return planes, sum(o[1] for o in out), sum(o[2] for o in out)

    def header(self, **fields: Any) -> dict[str, Any]:
        src = self.src
        config, tensors = self.state
        return MultiViewHeader(
            source={
                "height": src.height,
                "width": src.width,
                "channels": src.channels,
                "num_views": src.num_views,
                "num_lights": src.num_lights,
                "view_dirs": src.view_dirs.tolist(),
                "light_dirs": src.light_dirs.tolist(),
                "color_space": src.color_space,
                "bit_depth": src.bit_depth,
                "raw_bytes": src.raw_bytes(),
                "format": src.format,
                "name": Path(src.path).name,
            },
            color=self.colour.state(),
            transfer=self.transfer.state(),
            model={"config": config, "tensors": sorted(tensors)},
            num_latents=self.model.num_latents,
            encoder=self.encoder,
            **fields,
        ).to_json()

    def report(self, path: Path, sse: float, count: int, rank: int, energy: float) -> dict:
        size = path.stat().st_size
        mse = sse / max(count, 1)
        raw = self.src.raw_bytes()
        return {
            "num_coeffs": self.model.num_latents,
            "views": self.src.num_views,
            "lights": self.src.num_lights,
            "view_rank": rank,
            "view_energy": energy,
            "bytes": size,
            "raw_bytes": raw,
            "ratio": compression_ratio(raw, size),
            "psnr_db": psnr_from_mse(mse),
            "rmse": math.sqrt(mse),
            "color": self.colour.mode,
            "path": str(path),
        }


@dataclass
class _ViewPCA:
    """The cross-view PCA of flattened planes ``X`` ``(V, N)``: ``x_v ~ mu + scores[v] B``."""

    mean: torch.Tensor  # (N,) float64
    scores: torch.Tensor  # (V, R) float64
    comps: torch.Tensor  # (R, N) float32
    eigenvalues: torch.Tensor  # (V,) float64, descending
    rank: int

    @property
    def kept(self) -> float:
        total = float(self.eigenvalues.sum())
        return float(self.eigenvalues[: self.rank].sum()) / total if total > 0 else 1.0

    @property
    def dropped(self) -> float:
        """The (weighted) squared error of the components left out, summed over views."""
        return float(self.eigenvalues[self.rank :].sum())

    @classmethod
    def fit(cls, flat, rank, energy, default_energy, weights=None) -> _ViewPCA:
        """Through the ``V x V`` Gram matrix ``(X - mu) diag(w) (X - mu)^T``, float64 in
        column chunks (``weights`` ``w`` ``(N,)``: the error each column's unit costs).

        ``rank``, else the smallest rank keeping ``energy`` (else ``default_energy``) of
        the variance, else (both None) every component."""
        nv, cols = flat.shape
        chunk = max(1, _CHUNK // nv)
        mu = torch.empty(cols, dtype=torch.float64)
        gram = torch.zeros(nv, nv, dtype=torch.float64)
        for s0 in range(0, cols, chunk):
            xs = flat[:, s0 : s0 + chunk].to(torch.float64)
            mu[s0 : s0 + chunk] = xs.mean(0)
            xs -= mu[s0 : s0 + chunk]
            gram += (xs if weights is None else xs * weights[s0 : s0 + chunk]) @ xs.T
        lam, u = torch.linalg.eigh(gram)
        lam, u = lam.flip(0).clamp(min=0), u.flip(1)
        u = u * torch.where(u.sum(0) < 0, -1.0, 1.0)  # a fixed sign per component
        total = float(lam.sum())
        if rank is None and energy is None and default_energy is None:
            rank = max(0, nv - 1) if total > 0 else 0  # every component
        elif rank is None:
            energy = default_energy if energy is None else energy
            kept = torch.cumsum(lam, 0) / max(total, 1e-300)
            rank = int(torch.searchsorted(kept, torch.tensor(energy - 1e-12, dtype=kept.dtype)))
            rank = min(rank + 1, max(0, nv - 1)) if total > 0 else 0
        scores = u[:, :rank].contiguous()  # (V, R)
        comps = torch.empty(rank, cols, dtype=torch.float32)  # B = U_R^T (X - mu)
        for s0 in range(0, cols, chunk):
            xs = flat[:, s0 : s0 + chunk].to(torch.float64) - mu[s0 : s0 + chunk]
            comps[:, s0 : s0 + chunk] = (scores.T @ xs).to(torch.float32)
        return cls(mu, scores, comps, lam, rank)


def _encode_quantised(job: _Job, path, quant, view_rank, view_energy, tile_rows) -> dict:
    """Header version 1: mean and components uniformly quantised, zstd per row tile."""
    src = job.src
    nv, p, h, w = src.num_views, job.model.num_latents, src.height, src.width
    with _one_torch_thread():
        planes, _, _ = job.project(with_error=False)
        low = planes.amin(dim=(0, 2, 3)).to(torch.float64)
        high = planes.amax(dim=(0, 2, 3)).to(torch.float64)
        pca = _ViewPCA.fit(planes.reshape(nv, -1), view_rank, view_energy, DEFAULT_VIEW_ENERGY)
        del planes
    q = _Quantised.of(pca, quant, low, high, (nv, p, h, w))
    tiles = [[y0, min(h, y0 + tile_rows)] for y0 in range(0, h, tile_rows)]
    encoded = _write_quantised(path, job, q, pca, tiles)
    sse, count = _quantised_error(job, q, pca.scores, encoded, tiles)
    report = job.report(path, sse, count, pca.rank, pca.kept)
    report["quant"] = quant
    return report


@dataclass
class _Quantised:
    """The stored mean ``(P, H, W)`` and components ``(R, P, H, W)`` of a ``quant`` file
    (integers, or the floats at ``f16`` / ``f32``), their steps and the header's record."""

    mean: torch.Tensor
    comp: torch.Tensor
    mean_step: torch.Tensor  # (P,) float64; zeros for the float modes
    step: torch.Tensor  # (P,) the components' step (ones for the float modes)
    dequantised_mean: torch.Tensor  # (P, H, W) float64
    integer: bool
    meta: dict[str, Any]

    @classmethod
    def of(cls, pca: _ViewPCA, quant: str, low, high, shape) -> _Quantised:
        """Quantise the cross-view PCA (its components in place: ``pca.comps`` is freed)."""
        nv, p, h, w = shape
        rank = pca.rank
        mu_p = pca.mean.reshape(p, h, w)
        comps_p = pca.comps.reshape(rank, p, h, w)
        comp_max = comps_p.abs().amax(dim=(0, 2, 3)).double() if rank else torch.zeros(p)
        integer = quant in _LEVELS
        if integer:
            mstep, cstep = _steps(quant, low, high, rank, nv)
            q_mean = torch.round(mu_p / mstep[:, None, None])
            q_comp = comps_p.div_(cstep.to(torch.float32)[None, :, None, None]).round_()
            deq_mean = q_mean * mstep[:, None, None]
        else:
            mstep = cstep = torch.zeros(p, dtype=torch.float64)
            ftype = torch.float16 if quant == "f16" else torch.float32
            biggest = max(float(mu_p.abs().max()), float(comp_max.max()))
            if quant == "f16" and biggest > 65504:
                raise BtfError("quant f16: latents exceed the float16 range; use f32 or u16")
            q_mean, q_comp = mu_p.to(ftype), comps_p.to(ftype)
            deq_mean = q_mean.to(torch.float64)
        del pca.comps, comps_p
        meta = {
            "dtype": quant,
            "mean_step": mstep.tolist(),
            "comp_step": cstep.tolist(),
            "low": low.tolist(),
            "high": high.tolist(),
            "mean_max": mu_p.abs().amax(dim=(1, 2)).tolist(),
            "comp_max": comp_max.tolist(),
        }
        step = cstep if integer else torch.ones(p, dtype=torch.float64)
        return cls(q_mean, q_comp, mstep, step, deq_mean, integer, meta)


def _write_quantised(path, job: _Job, q: _Quantised, pca: _ViewPCA, tiles) -> list:
    """Write the version-1 file; the zstd-coded tiles (the workers rebuild from them)."""
    _, tensors = job.state
    with ContainerWriter(path) as writer:
        for name, tensor in tensors.items():
            writer.add(f"model/{name}", torch.as_tensor(tensor).detach().cpu().numpy())
        writer.add("views/scores", pca.scores.numpy().astype(np.float64))
        jobs = [
            (q.mean[:, y0:y1].contiguous(), q.comp[:, :, y0:y1].contiguous(), q.integer)
            for y0, y1 in tiles
        ]
        encoded = (job.mapper or _map_local)(_encode_tile, jobs)
        for i, (mean_enc, comp_enc) in enumerate(encoded):
            writer.add_encoded(f"tile/{i:06d}/mean", mean_enc)
            writer.add_encoded(f"tile/{i:06d}/comp", comp_enc)
        writer.meta.update(
            job.header(
                view_rank=pca.rank, view_energy=pca.kept, quant=q.meta, tiles=tiles, version=1
            )
        )
    return encoded


def _quantised_error(job: _Job, q: _Quantised, scores, encoded, tiles) -> tuple[float, int]:
    """Squared error and count over every (view, light) of what the file decodes to."""
    src, mapper = job.src, job.mapper
    if mapper is None:
        errs = _over_views(
            lambda v, values: _measure(
                values,
                _view_latents(q.dequantised_mean, q.comp, q.step, scores[v]),
                job.dirs[v],
                job.state,
                job.stages,
                job.kw,
            ),
            src.num_views,
            src.read_view_values,
            desc="measure",
            quiet=job.quiet,
        )
    else:  # workers rebuild the dequantised planes from the coded tiles (small) themselves
        del q.dequantised_mean, q.comp
        coded = (encoded, tiles, q.mean_step, q.step, q.integer, job.state, job.stages, job.kw)
        jobs = [(_remote_spec(src, v), scores[v], job.dirs[v]) for v in range(src.num_views)]
        errs = mapper(_measure_remote, jobs, common=coded)
    return sum(e[0] for e in errs), sum(e[1] for e in errs)


def _coding_setup(job: _Job) -> Any:
    """The rotation of the latent planes and their per-view gains ``h`` ``(P,)``.

    Analytic models are rotated by the ``R`` of the design at every view's lights
    stacked (``R^T R = sum_v A_v^T A_v``): with the same lights in every view
    ``R = sqrt(V) R_1`` and a plane error ``dz`` of view ``v`` costs exactly
    ``|dz|^2 / V`` summed over its lights, so ``h`` (from
    :func:`btfcompress.codec.planes.setup_for_model` at the ``V L`` lights) gives a
    view's reconstruction MSE as ``sum_p h_p mse_p``; with different lights per view,
    on average over the views. Other models (the same lights in every view): the
    gains at one view's lights.
    """
    matrix = pc.color_matrix(job.colour.mode)
    setup = pc.setup_for_model(job.model, torch.cat(job.dirs), color_matrix=matrix)
    if setup.rotation is None:
        setup = pc.setup_for_model(job.model, job.dirs[0], color_matrix=matrix)
    if setup.exact:
        raise BtfError(
            f"{job.src.path}: the light model has integer planes (a cluster index) that "
            f"cannot be coded across views; use quant='u8' or a model without clusters"
        )
    return setup


class _Stacked:
    """Row tiles of the planes to code: the mean's ``P`` planes, then each component's."""

    def __init__(self, pca: _ViewPCA, p: int, h: int, w: int, tiles: list[list[int]]):
        self.mean = pca.mean.reshape(p, h, w).to(torch.float32)
        self.comps = pca.comps.reshape(pca.rank * p, h, w)
        self.tiles = tiles

    def __len__(self) -> int:
        return len(self.tiles)

    def __getitem__(self, i: int) -> torch.Tensor:
        y0, y1 = self.tiles[i]
        return torch.cat([self.mean[:, y0:y1], self.comps[:, y0:y1]]).contiguous()


def _encode_coded(job, path, plane_codec, targets, max_bytes, view_rank, view_energy, rows):
    """Header version 2: the rotated mean and component planes image-coded
    (:func:`btfcompress.codec.planes.plan_coding`), written within ``max_bytes``, checked
    against ``target_psnr`` on what the file decodes to."""
    from .coded import coding_target as _coding_target

    src = job.src
    nv, p, h, w = src.num_views, job.model.num_latents, src.height, src.width
    setup = _coding_setup(job)
    with _one_torch_thread():
        planes, fit_sse, fit_count = job.project(with_error=True)
        rot = setup.rotation
        if rot is not None and rot.can_mix() and np.ptp(setup.gains) <= 1e-12 * setup.gains.max():
            rot.fit_mix(planes, nv)  # the colour KLT (orthonormal: equal gains stay equal)
        if rot is not None:
            for v in range(nv):
                planes[v] = setup.rotation.forward(planes[v])
        weights = torch.from_numpy(np.repeat(setup.gains, h * w))
        pca = _ViewPCA.fit(planes.reshape(nv, -1), view_rank, view_energy, None, weights)
        del planes, weights
    base = fit_sse / max(fit_count, 1) + pca.dropped / (nv * h * w)
    if targets["target_psnr"] is not None and 10 ** (-targets["target_psnr"] / 10) <= base:
        raise BtfError(
            f"target_psnr {targets['target_psnr']}: the light model and view rank reach at "
            f"most {psnr_from_mse(base):.2f} dB on the fitted (view, light) pairs"
        )
    # a budget is a target, as for one stack: the least error within it
    target_mse, within = _coding_target(base, max_bytes=max_bytes, **targets)
    gains = np.concatenate([setup.gains, np.tile(setup.gains / nv, pca.rank)])
    tiles = _Stacked(pca, p, h, w, [[y0, min(h, y0 + rows)] for y0 in range(0, h, rows)])
    budget = None if within is None else max(0, within - _overhead(job, pca))
    plan = pc.plan_coding(
        tiles,
        len(tiles),
        pc.PlaneSetup(None, gains, []),
        plane_codec,
        target_mse=target_mse,
        max_bytes=budget,
        lossless=targets["lossless"],
        progress_fn=lambda it: progress(it, desc="measure planes", quiet=job.quiet),
        mapper=job.mapper,
    )
    with tempfile.TemporaryDirectory(dir=str(path.parent) or ".") as tmp:
        trial = Path(tmp) / "trial.btfc"
        parts = (job, tiles, pca, setup.rotation)
        if within is None:
            _write_parts(trial, parts, plan)
        else:  # re-allocated on the written size until it spends the budget
            write_within(trial, within, parts, plan, write=_write_parts)
        sse, count = _decoded_error(job, trial)
        mse = sse / max(count, 1)
        if targets["target_psnr"] is not None and psnr_from_mse(mse) < targets["target_psnr"]:
            raise BtfError(
                f"target_psnr {targets['target_psnr']}: the coded file reaches "
                f"{psnr_from_mse(mse):.2f} dB on the fitted (view, light) pairs; the most "
                f"reachable is about {psnr_from_mse(base):.2f} dB"
            )
        os.replace(trial, path)
    report = job.report(path, sse, count, pca.rank, pca.kept)
    coding = plan.report()
    coding.pop("plane_mse")
    coding.update(target_coding_mse=target_mse, unquantised_mse=base)
    report.update(
        quant=None,
        codec=plan.coder.codec.name,
        psnr_unquantised_db=psnr_from_mse(base),
        coding_loss_db=psnr_from_mse(base) - report["psnr_db"],
        coding=coding,
        components_kept=_components_kept(plan.coder.levels, p, pca.rank),
    )
    return report


def _components_kept(levels, p: int, rank: int) -> int:
    """Components with at least one plane not dropped by the allocation."""
    return sum(any(lv != pc.DROP for lv in levels[p * (1 + r) : p * (2 + r)]) for r in range(rank))


def _overhead(job: _Job, pca: _ViewPCA) -> int:
    """A first guess at the bytes besides the codestreams (the written size corrects it)."""
    _, tensors = job.state
    head = len(json.dumps(job.header(view_rank=0, view_energy=1.0, quant=None, tiles=[])))
    return (
        4096
        + head
        + pca.scores.numel() * 8
        + sum(torch.as_tensor(t).nbytes for t in tensors.values())
    )


def _write_parts(path, parts, plan) -> None:
    """:func:`_write_coded` of ``parts`` ``(job, tiles, pca, rotation)``: the writer
    :func:`btfcompress.codec.coded.write_within` calls."""
    job, tiles, pca, rotation = parts
    _write_coded(path, job, plan, tiles, pca, rotation)


def _write_coded(path, job: _Job, plan, tiles: _Stacked, pca: _ViewPCA, rotation) -> None:
    config, tensors = job.state
    with ContainerWriter(path) as writer:
        for name, tensor in tensors.items():
            writer.add(f"model/{name}", torch.as_tensor(tensor).detach().cpu().numpy())
        writer.add("views/scores", pca.scores.numpy().astype(np.float64))
        if rotation is not None:
            for name, array in rotation.state().items():
                writer.add(f"rotation/{name}", array)
        coding = plan.coder.to_meta()
        for key in _CODING_ARRAYS:  # float64 tensors: far smaller than their JSON
            writer.add(f"coding/{key}", np.asarray(coding.pop(key), np.float64))
        lengths = []
        for i in range(len(tiles)):
            blobs = plan.tile_blobs(i)
            lengths.append([len(b) for b in blobs])
            writer.add(
                f"tile/{i:06d}", np.frombuffer(b"".join(blobs), dtype=np.uint8), compress=False
            )
        writer.meta.update(
            job.header(
                view_rank=pca.rank,
                view_energy=pca.kept,
                quant=None,
                tiles=tiles.tiles,
                coding={**coding, "lengths": lengths},
                rotation=None if rotation is None else rotation.counts,
            )
        )


def _decoded_error(job: _Job, path: Path) -> tuple[float, int]:
    """Squared error and count over every (view, light) of what ``path`` decodes to."""
    if job.mapper is None:
        stack = CompressedBTF(path)
        decoded = stack.decoded_tiles()
        errs = _over_views(
            lambda v, values: _measure(
                values, stack.view_latents(decoded, v), job.dirs[v], job.state, job.stages, job.kw
            ),
            job.src.num_views,
            job.src.read_view_values,
            desc="measure",
            quiet=job.quiet,
        )
    else:  # the workers decode the file (small) themselves
        common = (path.read_bytes(), job.state, job.stages, job.kw)
        jobs = [(_remote_spec(job.src, v), v, job.dirs[v]) for v in range(job.src.num_views)]
        errs = job.mapper(_measure_file_remote, jobs, common=common)
    return sum(e[0] for e in errs), sum(e[1] for e in errs)


_FILE: list = [None, None, None]  # (the file bytes last seen, its opened stack, decoded tiles)


def _measure_file_remote(common, job) -> tuple[float, int]:
    """On a worker: decode view ``v`` of the file sent as bytes and measure it."""
    blob, state, stages, kw = common
    if _FILE[0] is not blob:
        fd, name = tempfile.mkstemp(suffix=".btfc")
        with os.fdopen(fd, "wb") as f:
            f.write(blob)
        try:
            stack = CompressedBTF(name)
            _FILE[:] = [blob, stack, stack.decoded_tiles()]
        finally:
            os.unlink(name)
    spec, v, dirs = job
    stack, decoded = _FILE[1], _FILE[2]
    with _one_torch_thread():
        latents = stack.view_latents(decoded, v)
        return _measure(_remote_values(spec), latents, dirs, state, stages, kw)


def _view_latents(mean, comp, step, score) -> torch.Tensor:
    """``mean + sum_r score[r] comp[r] step`` ``(P, H, W)`` float32, a plane at a time."""
    out = mean.clone()
    for p in range(out.shape[0]):
        if comp.shape[0]:
            out[p] += torch.einsum("r,rhw->hw", score, comp[:, p].to(torch.float64)) * step[p]
    return out.to(torch.float32)


def _map_local(fn, items, common=None) -> list:
    return [fn(x) if common is None else fn(common, x) for x in items]


def _encode_tile(job):
    """Integer (or float) arrays of one row tile, zstd-compressed as the container stores them."""
    from .container import encoded_tensor

    mean, comp, integer = job
    if integer:
        return encoded_tensor(_int_array(mean)), encoded_tensor(_int_array(comp))
    return encoded_tensor(mean.numpy()), encoded_tensor(comp.numpy())


def _project(values, dirs, state, stages, kw=None) -> tuple[torch.Tensor, float, int]:
    """Latent planes of one view, and (``kw`` given: the stored scale) the squared error
    and count of their reconstruction: the work a worker does (the same code everywhere)."""
    model = model_from_state(*state)
    colour, transfer = Colour(stages[0]), Transfer(stages[1])
    planes = model.encode_planes(dirs, colour.forward(transfer.forward(values)))
    planes = planes.contiguous()
    if kw is None:
        return planes, 0.0, 0
    sse, count = _measure(values, planes, dirs, state, stages, kw)
    return planes, sse, count


def _measure(values, latents, dirs, state, stages, kw) -> tuple[float, int]:
    """Squared error and sample count of one decoded view on the stored scale."""
    model = model_from_state(*state)
    out = reconstruct_planes(model, latents, dirs, stages[0], stages[1])
    diff = stored_scale(out, **kw) - stored_scale(values, **kw)
    return float(diff.square_().sum(dtype=torch.float64)), diff.numel()


def _remote_spec(src: MultiViewSource, v: int):
    """What a worker needs to read view ``v``: a path to open, or the values themselves."""
    if isinstance(src, _Memory):
        return src.read_view_values(v)
    return (str(src.path), dict(src.metadata.get("open_options", {})), v)


def _remote_values(spec) -> torch.Tensor:
    if torch.is_tensor(spec):
        return spec
    path, options, v = spec
    return _opened(path, tuple(sorted(options.items()))).read_view_values(v)


@functools.lru_cache(maxsize=4)
def _opened(path: str, options: tuple) -> MultiViewSource:
    """A worker opens the input once (headers), then reads view after view from it."""
    from ..io.multiview import open_btf

    return open_btf(path, **dict(options))


def _project_remote(common, job) -> tuple[torch.Tensor, float, int]:
    spec, dirs = job
    return _project(_remote_values(spec), dirs, *common)


_DECODED: list = [None, None]  # (the coded tiles last seen, their dequantised planes)


def _dequantised(coded) -> tuple[torch.Tensor, torch.Tensor]:
    """Mean ``(P, H, W)`` float64 and components ``(R, P, H, W)`` of the coded tiles, as
    the encoder holds them (the same numbers: integers times the steps, or the floats)."""
    if _DECODED[0] is coded:
        return _DECODED[1]
    import zstandard

    encoded, tiles, mstep, _, integer = coded[:5]

    def array(enc) -> torch.Tensor:
        dtype, shape, codec, data = enc
        raw = zstandard.ZstdDecompressor().decompress(data) if codec == "zstd" else data
        return torch.from_numpy(np.frombuffer(raw, dtype=dtype).reshape(shape).copy())

    mean = torch.cat([array(m) for m, _ in encoded], dim=1)
    comp = torch.cat([array(c) for _, c in encoded], dim=2)
    if integer:
        mean = mean.to(torch.float64) * mstep[:, None, None]
        comp = comp.to(torch.float32)
    else:
        mean = mean.to(torch.float64)
    _DECODED[:] = [coded, (mean, comp)]
    return mean, comp


def _measure_remote(coded, job) -> tuple[float, int]:
    spec, score, dirs = job
    mean, comp = _dequantised(coded)
    state, stages, kw = coded[5:]
    latents = _view_latents(mean, comp, coded[3], score)
    return _measure(_remote_values(spec), latents, dirs, state, stages, kw)


def _learn(model, src, dirs, colour, transfer, learn_texels) -> None:
    """Learn a data-driven model once, on texels sampled from every view."""
    from .streaming import as_source, sample_texels

    if not all(torch.equal(d, dirs[0]) for d in dirs):
        raise BtfError(
            f"{src.path}: a data-driven model needs the same lights in every view; "
            f"use an analytic basis"
        )
    per_view = max(1, learn_texels // src.num_views)
    samples = [
        sample_texels(as_source(src.read_view(v)), per_view, colour, transfer, seed=v)
        for v in range(src.num_views)
    ]
    model.learn(dirs[0], torch.cat(samples))


class CompressedBTF:
    """A multi-view ``.btfc`` opened for decoding: header, model and scores now, tiles later."""

    def __init__(self, path: str | Path):
        self.reader = ContainerReader(path)
        self.path = self.reader.path
        self.header = h = MultiViewHeader.read(self.reader)
        src = h.source
        self.height, self.width = int(src["height"]), int(src["width"])
        self.channels = int(src["channels"])
        self.num_views, self.num_lights = int(src["num_views"]), int(src["num_lights"])
        self.view_dirs = torch.tensor(src["view_dirs"], dtype=torch.float64)
        self.light_dirs = torch.tensor(src["light_dirs"], dtype=torch.float64)
        self.color_space, self.bit_depth = src["color_space"], int(src["bit_depth"])
        self.color, self.transfer = h.color, h.transfer
        self.num_latents, self.rank = int(h.num_latents), int(h.view_rank)
        self.tiles = [tuple(t) for t in h.tiles]
        tensors = {
            name: torch.from_numpy(self.reader.read(f"model/{name}"))
            for name in h.model.get("tensors", [])
        }
        self.model = model_from_state(h.model["config"], tensors)
        self.scores = torch.from_numpy(self.reader.read("views/scores").copy())  # (V, R)
        self.coder = self.rotation = None
        if h.coding is not None:  # version 2: image-coded planes
            self.quant = None
            planes = self.num_latents * (1 + self.rank)
            arrays = {k: self.reader.read(f"coding/{k}") for k in _CODING_ARRAYS}
            if any(a.shape != (planes,) for a in arrays.values()):
                raise BtfError(f"{self.path}: coding arrays: expected {planes} values each")
            self.coder = pc.PlaneCoder.from_meta({**h.coding, **arrays}, {})
            if h.rotation is not None:
                rot = {f"r{c}": self.reader.read(f"rotation/r{c}") for c in range(len(h.rotation))}
                if "rotation/mix" in self.reader.tensors:
                    rot["mix"] = self.reader.read("rotation/mix")
                self.rotation = pc.LatentRotation.from_state(rot, len(h.rotation))
            return
        self.quant = h.quant["dtype"]
        self.mean_step = torch.tensor(h.quant["mean_step"], dtype=torch.float64)
        self.comp_step = torch.tensor(h.quant["comp_step"], dtype=torch.float64)

    def _tile(self, i: int) -> tuple[torch.Tensor, torch.Tensor]:
        """Mean ``(P, rows, W)`` and components ``(R, P, rows, W)`` float64 of tile ``i``
        (image-coded files: in the rotated coordinates)."""
        p, rows = self.num_latents, self.tiles[i][1] - self.tiles[i][0]
        if self.coder is not None:
            lengths = self.header.coding["lengths"][i]
            stored = torch.from_numpy(
                self.coder.decode_tile(
                    self.reader.read(f"tile/{i:06d}"), lengths, (rows, self.width)
                )
            ).to(torch.float64)
            return stored[:p], stored[p:].reshape(self.rank, p, rows, self.width)
        m = torch.from_numpy(self.reader.read(f"tile/{i:06d}/mean").astype(np.float64))
        c = torch.from_numpy(self.reader.read(f"tile/{i:06d}/comp").astype(np.float64))
        if self.quant in _LEVELS:
            m = m * self.mean_step[:, None, None]
            c = c * self.comp_step[None, :, None, None]
        return m, c

    def _tile_latents(self, tile: tuple[torch.Tensor, torch.Tensor], a: torch.Tensor):
        """Latent planes ``(P, rows, W)`` of one decoded tile at view scores ``a`` ``(R,)``."""
        m, c = tile
        lat = m + torch.einsum("r,rphw->phw", a, c) if self.rank else m
        if self.rotation is not None:
            lat = self.rotation.inverse(lat).to(torch.float64)
        return lat

    def decoded_tiles(self) -> list[tuple[torch.Tensor, torch.Tensor]]:
        """Every tile decoded (:meth:`_tile`), for :meth:`view_latents`."""
        return [self._tile(i) for i in range(len(self.tiles))]

    def view_latents(self, decoded, v: int) -> torch.Tensor:
        """Latent planes ``(P, H, W)`` float32 of measured view ``v`` from
        :meth:`decoded_tiles`: the numbers :meth:`decode` reconstructs from."""
        a = self.scores[v]
        return torch.cat([self._tile_latents(t, a) for t in decoded], dim=1).to(torch.float32)

    def view_weights(self, view) -> tuple[list[int], list[float]]:
        """Measured views and weights that make up ``view`` (see the module docstring)."""
        if isinstance(view, int):
            return [view_index(self.view_dirs, view)], [1.0]
        v = torch.as_tensor(view, dtype=torch.float64).reshape(-1)
        if v.numel() == 2:
            from ..core.directions import angles_to_dirs

            v = angles_to_dirs(torch.deg2rad(v[0]), torch.deg2rad(v[1]))
        if v.numel() != 3 or float(torch.linalg.vector_norm(v)) == 0 or float(v[2]) < 0:
            raise BtfError(
                f"view: expected (theta, phi) in degrees or an upper 3-vector, got {view}"
            )
        v = v / torch.linalg.vector_norm(v)
        ang = torch.arccos((self.view_dirs @ v).clamp(-1, 1))
        order = torch.argsort(ang)
        if float(ang[order[0]]) <= SNAP_RADIANS:
            return [int(order[0])], [1.0]
        near = order[: min(3, self.num_views)]
        wts = 1.0 / ang[near].square()
        wts = wts / wts.sum()
        return [int(i) for i in near], [float(x) for x in wts]

    def latents(self, view, y0: int = 0, y1: int | None = None) -> torch.Tensor:
        """Dequantised latent planes ``(P, y1 - y0, W)`` float64 of ``view`` (interpolated)."""
        y1 = self.height if y1 is None else y1
        if not 0 <= y0 < y1 <= self.height:
            raise BtfError(f"rows [{y0}, {y1}): expected 0 <= y0 < y1 <= {self.height}")
        idx, wts = self.view_weights(view)
        a = sum(wt * self.scores[i] for i, wt in zip(idx, wts))
        parts = []
        for i, (t0, t1) in enumerate(self.tiles):
            if t1 <= y0 or t0 >= y1:
                continue
            lat = self._tile_latents(self._tile(i), a)
            parts.append(lat[:, max(y0, t0) - t0 : min(y1, t1) - t0])
        return torch.cat(parts, dim=1)

    def decode(
        self,
        view,
        light_dirs: torch.Tensor | None = None,
        *,
        region: tuple[int, int, int, int] | None = None,
    ) -> BTF:
        """Decode one view (an index, ``(theta, phi)`` degrees or a vector) at any lights.

        Default lights: the nearest measured view's. A view between the measured
        ones is interpolated (module docstring).
        """
        idx, _ = self.view_weights(view)
        dirs = self.light_dirs[idx[0]] if light_dirs is None else torch.as_tensor(light_dirs)
        dirs = dirs.to(torch.float64).reshape(-1, 3)
        y0, y1, x0, x1 = region if region is not None else (0, self.height, 0, self.width)
        if not (0 <= y0 < y1 <= self.height and 0 <= x0 < x1 <= self.width):
            raise BtfError(
                f"region {region}: expected 0 <= y0 < y1 <= {self.height} and "
                f"0 <= x0 < x1 <= {self.width}"
            )
        lat = self.latents(view, y0, y1)[:, :, x0:x1].to(torch.float32).contiguous()
        values = reconstruct_planes(self.model, lat, dirs, self.color, self.transfer)
        return BTF(
            values=values.contiguous(),
            light_dirs=dirs,
            color_space=self.color_space,
            bit_depth=self.bit_depth,
            view_dir=self.view_dirs[idx[0]] if len(idx) == 1 else None,
            metadata={"source": str(self.path), "format": "btfc", "views": idx},
        )

    def decode_pair(self, view, light) -> torch.Tensor:
        """The image ``(H, W, C)`` of one (view, light) pair."""
        return self.decode(view, torch.as_tensor(light, dtype=torch.float64).reshape(1, 3)).values[
            0
        ]


def open_multiview(path: str | Path) -> CompressedBTF:
    """Open a multi-view ``.btfc`` for decoding."""
    return CompressedBTF(path)


def multiview_bound(stack: CompressedBTF, view, light_dirs=None) -> torch.Tensor:
    """Bound ``(N, C)`` on ``|decode - decode without quantisation|`` in the fitting domain.

    Analytic light models and ``quant`` files only (as
    :func:`btfcompress.codec.quantization_bound`); image-coded planes have no such bound
    (the encoder measures their error instead).
    """
    if stack.coder is not None:
        raise BtfError(f"{stack.path}: image-coded planes have no quantisation bound")
    idx, wts = stack.view_weights(view)
    dirs = stack.light_dirs[idx[0]] if light_dirs is None else torch.as_tensor(light_dirs)
    a = sum(wt * stack.scores[i] for i, wt in zip(idx, wts))
    low = torch.tensor(stack.header.quant["low"], dtype=torch.float64)
    high = torch.tensor(stack.header.quant["high"], dtype=torch.float64)
    comp_max = torch.tensor(stack.header.quant["comp_max"], dtype=torch.float64)
    rounding = torch.maximum(low.abs(), high.abs()) * 2.0**-23
    rounding = rounding + float(a.abs().sum()) * comp_max * 2.0**-23  # float32 components
    if stack.quant in _LEVELS:
        err = stack.mean_step / 2 + float(a.abs().sum()) * stack.comp_step / 2 + rounding
    elif stack.quant == "f16":
        mean_max = torch.tensor(stack.header.quant["mean_max"], dtype=torch.float64)
        err = (mean_max + float(a.abs().sum()) * comp_max) * 2.0**-11 + rounding
    else:
        err = rounding
    per_channel = stack.model.error_bound(dirs.to(torch.float64), err)
    if stack.color != "rgb":
        per_channel = per_channel @ Colour(stack.color).matrix().abs().T
    return per_channel


def describe_multiview(path: str | Path) -> dict[str, Any]:
    """What ``info`` shows of a multi-view ``.btfc`` (no tiles read)."""
    r = ContainerReader(path)
    h = MultiViewHeader.read(r)
    src = h.source
    return {
        "path": str(r.path),
        "format": KIND,
        "bytes": r.size,
        "views": int(src["num_views"]),
        "lights": int(src["num_lights"]),
        "height": int(src["height"]),
        "width": int(src["width"]),
        "channels": int(src["channels"]),
        "raw_bytes": int(src["raw_bytes"]),
        "ratio": int(src["raw_bytes"]) / r.size if r.size else None,
        "model": h.model.get("config", {}),
        "num_latents": h.num_latents,
        "view_rank": h.view_rank,
        "view_energy": h.view_energy,
        "version": h.version,
        "quant": None if h.quant is None else h.quant["dtype"],
        "codec": None if h.coding is None else h.coding["codec"],
        "color": h.color,
        "transfer": h.transfer,
        "tiles": len(h.tiles),
    }
