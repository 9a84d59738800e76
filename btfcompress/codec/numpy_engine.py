"""The NumPy engine: ``encode --basis pca --coeffs K --quant u8`` without torch.

The same ``.btfc`` as :func:`btfcompress.codec.encode` writes for that request
(container, :class:`~btfcompress.codec.header.FileHeader` keys, the ``pca``
model's kind, config and tensors, u8 tiles coded with zstd), so every reader
(``decode``, ``info``, ``eval``, ``export``, :func:`~btfcompress.codec.open_compressed`)
reads it unchanged; a process that runs it never imports torch (about 1.6 s of
the 2-core machine's start-up).

What it supports (:func:`refusal` names the first thing that stops it): a
single-view image stack (``.lp`` folder, generic or DiLiGenT stack without
per-light intensities, 8- or 16-bit, not EXR) or a ``.btfd``; ``--basis pca
--coeffs K`` with no ``--option``/``--chroma-coeffs``/``--ridge``;
``--quant u8``; the default colour (rgb) and fitting domain (stored; for an sRGB
capture that is its stored values, otherwise linear); no spatial PCA, no
``--scene``, ``--texel-orders``, ``--dask``/``--workers``; and a stack whose
stored samples fit in :data:`MEMORY_BYTES` (the stack is read once, whole, into a
planar copy). Anything else goes to the torch encoder.

The passes, on the planar stack ``(C L, T)`` (row ``c L + l``: the ``pca`` model's
channel-major texel vector):

1. the Gram matrix of ``x - shift`` in float64: for 8-bit samples exactly, from
   float32 products of the integers ``q - 128`` over 1024 texels at a time (every
   partial sum an integer below ``2^24``) summed in float64; otherwise float64
   chunks shifted by the first texels' mean, as :func:`btfcompress.models.pca.pca_fit`
   does. Then :func:`btfcompress.core.principal.gram_pca`, the eigendecomposition and
   sign convention the torch model uses (its SVD path when ``T < 4 D``, likewise);
2. the projection (float32, as the torch model's ``encode_planes``), the planes'
   range, the u8 quantisation (:class:`~btfcompress.codec.stages.Quantizer`'s
   formula) and the zstd tiles (coded on the thread budget, written in order);
3. the PSNR of what the file decodes to and of the unquantised model, on the
   stored scale (clipped to [0, 1] for integer samples), as the encode report
   gives them.

BLAS runs on the thread budget (:func:`btfcompress.infra.threads.get_threads`, set by
``--threads``) through threadpoolctl; images are decoded on the source's pool.
"""

from __future__ import annotations

import math
import time
import warnings
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any

import numpy as np

from .. import __version__
from ..core.principal import gram_pca, principal_axes
from ..core.protocol import compression_ratio, psnr_from_mse
from ..infra.errors import BtfError, CodingLossWarning
from ..infra.threads import get_threads
from .container import ContainerWriter, encoded_tensor
from .header import FileHeader, SourceInfo

__all__ = [
    "MEMORY_BYTES",
    "auto_refusal",
    "encode_numpy",
    "encode_numpy_auto",
    "refusal",
    "source_refusal",
]

#: The planar stack (stored samples) must fit in this many bytes; larger stacks stream
#: through the torch encoder.
MEMORY_BYTES = 512 * 2**20
#: Texels per float32 Gram chunk of 8-bit samples: 1024 * 128^2 = 2^24, so exact.
EXACT_CHUNK = 1024
#: Texels per chunk of the other passes.
CHUNK = 8192
#: Same as the torch encoder's tiles: about this much float32 input per tile, at most 64 rows.
_BLOCK_BYTES, _MAX_TILE_ROWS = 32 * 2**20, 64
#: The ``pca`` model's defaults, as :class:`btfcompress.models.pca.PCAModel` stores them
#: (tests check the config equals the torch model's).
_PCA_DEFAULTS = {
    "joint": True,
    "clusters": 1,
    "method": "auto",
    "extension_ridge": 1e-3,
    "kmeans_iters": 20,
    "seed": 0,
}


def refusal(settings) -> str | None:
    """Why the request (an :class:`~btfcompress.settings.EncodeSettings`) is not one the
    NumPy engine runs (the setting to blame, as ``field=value``), or None."""
    s = settings
    checks = [
        (s.basis != "pca", f"basis={s.basis} (only pca)"),
        (s.coeffs is None or s.order is not None, "order=K (pca takes coeffs=K)"),
        (
            s.quant != "u8",
            f"{f'quant={s.quant}' if s.quant else 'image-coded planes'} (only quant=u8)",
        ),
        (s.color != "rgb", f"color={s.color} (only rgb)"),
        (s.domain != "stored", f"domain={s.domain} (only stored)"),
        (s.ridge != 0.0, f"ridge={s.ridge}"),
        (s.chroma_coeffs is not None, f"chroma_coeffs={s.chroma_coeffs}"),
        (bool(s.options), "model options (model_options=..., constant=...)"),
        (s.spatial, "the spatial stage (spatial_rank=..., spatial_energy=...)"),
        (s.tile_rows is not None, f"tile_rows={s.tile_rows}"),
        (s.texel_orders != "off", f"texel_orders={s.texel_orders}"),
        (s.scene is not None, f"scene={s.scene}"),
        (s.remote, "Dask workers (workers=..., dask=...)"),
        (s.all_views, "multi-view input (all_views=...)"),
        (
            s.target_psnr is not None or s.max_bytes is not None or s.lossless,
            "targets and lossless (target_psnr=..., max_bytes=..., lossless=...)",
        ),
    ]
    for bad, what in checks:
        if bad:
            return what
    return None


def auto_refusal(settings) -> str | None:
    """Why the request is not the default encode (``basis=auto``, every other setting at
    its default) whose search the NumPy engine runs (:func:`encode_numpy_auto`), or None."""
    if settings.strategy != "auto":
        return f"basis={settings.basis} (the default encode is basis=auto)"
    changed = sorted(set(settings.changed()) - {"basis", "engine"})
    if changed:
        return f"{changed[0]}={getattr(settings, changed[0])} (only the default encode)"
    return None


def source_refusal(source) -> str | None:
    """Why the opened ``source`` is not one the NumPy engine reads, or None."""
    from ..io.native import NativeSource
    from ..io.stack import ImageStackSource

    if isinstance(source, ImageStackSource):
        if source.divisors is not None:
            return f"input {source.path}: per-light intensities"
        if any(ref.suffix == ".exr" for ref in source.images) or source.bit_depth not in (8, 16):
            return f"input {source.path}: float images"
        itemsize = 1 if source.bit_depth == 8 else 2
    elif isinstance(source, NativeSource):
        itemsize = 4
    else:
        name = getattr(source, "path", None) or type(source).__name__
        return f"input {name}: format {getattr(source, 'format', 'in memory')}"
    size = source.num_lights * source.height * source.width * source.channels * itemsize
    if size > MEMORY_BYTES:
        return f"input {source.path}: {size} bytes of samples (more than {MEMORY_BYTES} in memory)"
    return None


# --------------------------------------------------------------------------- reading


class _Planar:
    """The stack as ``(C L, T)`` stored samples and how they map to the fitting domain.

    The fitting-domain value of a sample is ``unit * raw`` (``unit`` 1/255, 1/65535 or
    1); chunks are handed out as ``raw - centre`` (``centre`` (D,) in raw units: 128 or
    32768 for integer samples, the first 1024 texels' mean for float ones).
    """

    def __init__(self, source):
        from ..io.native import NativeSource

        n, h, w, c = source.num_lights, source.height, source.width, source.channels
        self.texels, self.height = h * w, h
        if isinstance(source, NativeSource):
            values = source._values  # (L, H, W, C) float32, memory-mapped
            self.raw = np.ascontiguousarray(
                np.moveaxis(np.asarray(values, dtype=np.float32).reshape(n, h * w, c), 2, 0)
            ).reshape(c * n, h * w)
            self.integer = False
        else:
            dtype = np.uint8 if source.bit_depth == 8 else np.uint16
            self.raw = np.empty((c * n, h * w), dtype)
            planes = self.raw.reshape(c, n, h * w)

            def consume(i: int, samples: np.ndarray) -> None:
                if samples.dtype != dtype:
                    name = source.images[i].name
                    raise BtfError(
                        f"{name}: {samples.dtype} samples, expected {np.dtype(dtype)} "
                        "like the header (mixed bit depths)"
                    )
                planes[:, i, :] = samples.reshape(h * w, c).T

            source.for_each_image(consume)
            self.integer = True
        self.exact = self.raw.dtype == np.uint8
        if self.integer:
            full = 255.0 if self.exact else 65535.0
            self.unit = 1.0 / full
            self.centre = np.full(c * n, 128.0 if self.exact else 32768.0)
        else:
            if not np.isfinite(self.raw).all():
                raise BtfError(f"{source.path}: input values are not finite (NaN or Inf)")
            self.unit = 1.0
            self.centre = self.raw[:, : min(self.texels, 1024)].astype(np.float64).mean(axis=1)
        self._centre32 = self.centre.astype(np.float32)[:, None]

    def chunk(self, t0: int, t1: int, out: np.ndarray) -> np.ndarray:
        """``raw[:, t0:t1] - centre`` in ``out``'s dtype (float32: exact for 8-bit)."""
        view = out[:, : t1 - t0]
        centre = self._centre32 if view.dtype == np.float32 else self.centre[:, None]
        np.subtract(self.raw[:, t0:t1], centre, out=view)
        return view


# --------------------------------------------------------------------------- learning


def _parallel(fn, total: int, step: int, threads: int) -> list:
    """``fn(t0, t1)`` over ``threads`` contiguous parts of ``[0, total)`` (cut at multiples
    of ``step``), on a pool of that many threads (numpy and BLAS release the GIL)."""
    chunks = -(-total // step)
    n = max(1, min(threads, chunks))
    cuts = [min(total, (chunks * i // n) * step) for i in range(n + 1)]
    spans = [(a, b) for a, b in zip(cuts[:-1], cuts[1:]) if b > a]
    if len(spans) == 1:
        return [fn(*spans[0])]
    with ThreadPoolExecutor(max_workers=len(spans)) as pool:
        return list(pool.map(lambda ab: fn(*ab), spans))


def _learn(
    planar: _Planar, k: int, threads: int = 1
) -> tuple[np.ndarray, np.ndarray, np.ndarray, float]:
    """Mean, components ``(k, D)``, eigenvalues (of the centred Gram) and their total,
    all float64 on the stored scale."""
    d, t = planar.raw.shape
    if t < 2:
        raise BtfError(f"pca: needs at least 2 texels, got {t}")
    if not 1 <= k <= d:
        raise BtfError(f"pca: num_coeffs must be in 1..{d} (the vector length), got {k}")
    u = planar.unit
    if t < 4 * d:  # the torch model's "auto" method: a thin SVD of the centred matrix
        x = planar.raw.T.astype(np.float64) * u
        mean = x.mean(axis=0)
        s, vt = principal_axes(x - mean)
        eig = s**2
        return mean, np.ascontiguousarray(vt[:k]), eig, float(eig.sum())
    step, dtype = (EXACT_CHUNK, np.float32) if planar.exact else (CHUNK, np.float64)

    def part(p0: int, p1: int) -> tuple[np.ndarray, np.ndarray]:
        gram, col_sum = np.zeros((d, d)), np.zeros(d)
        buf = np.empty((d, step), dtype)
        for t0 in range(p0, p1, step):
            b = planar.chunk(t0, min(p1, t0 + step), buf)
            gram += b @ b.T
            col_sum += b.sum(axis=1, dtype=np.float64)
        return gram, col_sum

    parts = _parallel(part, t, step, threads)
    gram, col_sum = sum(g for g, _ in parts), sum(c for _, c in parts)
    shift = planar.centre * u
    return gram_pca(gram * (u * u), col_sum * u, shift, t, k)


# --------------------------------------------------------------------------- the encode


def _tile_rows(source) -> int:
    row_bytes = source.num_lights * source.width * source.channels * 4
    return max(1, min(_MAX_TILE_ROWS, _BLOCK_BYTES // max(1, row_bytes)))


def _extension(num_lights: int) -> dict[str, Any]:
    """:func:`btfcompress.models.pca.auto_extension`
    (:func:`btfcompress.strategies.candidates.default_extension`; a test checks the two
    agree)."""
    from ..strategies.candidates import default_extension

    return default_extension(num_lights)


def encode_numpy(source, path: str | Path, *, coeffs: int, quiet: bool | None = None) -> dict:
    """Encode ``source`` (a :class:`~btfcompress.io.source.StackSource` that
    :func:`source_refusal` accepts) as ``encode(source, path, basis="pca", coeffs=coeffs,
    quant="u8")`` would; returns the same report (plus ``"engine": "numpy"``).

    ``quiet`` is taken for the same signature: the engine draws no bars of its own (the
    image pool's follows :data:`btfcompress.infra.progress.QUIET`, as in the torch encoder).
    """
    start = time.perf_counter()
    from threadpoolctl import threadpool_limits

    from ..infra.outputs import check_writable

    path = Path(path)
    why = source_refusal(source)
    if why is not None:
        raise BtfError(f"engine=numpy: {why}")
    if source.height * source.width * source.num_lights == 0:
        raise BtfError(
            f"{source.path}: empty stack ({source.num_lights} lights of "
            f"{source.height}x{source.width} texels)"
        )
    if not isinstance(coeffs, int) or isinstance(coeffs, bool) or coeffs < 1:
        raise BtfError(f"pca: num_coeffs must be an integer >= 1, got {coeffs!r}")
    check_writable(path)
    threads = get_threads()
    # BLAS on one thread per worker of our own pool: OpenBLAS's own threads spin, and on
    # a loaded machine they ran the Gram 10x slower than one thread (measured)
    with threadpool_limits(limits=1, user_api="blas"):
        planar = _Planar(source)
        mean, comps, eig, total = _learn(planar, coeffs, threads)
        report = _encode_learned(source, path, planar, mean, comps, eig, total, threads)
    report["encode_seconds"] = time.perf_counter() - start
    return report


def _linear_sample(source, planar: _Planar, texels: int) -> np.ndarray:
    """``(L, T, C)`` float32 linear values of the texel sample the torch search reads
    (:func:`btfcompress.strategies.cv.sample_layout`), from the planar stack: the
    source's own conversion (its sRGB table, ``q / 255``, ``q * (1 / 65535)``)."""
    from ..strategies.cv import sample_layout, srgb_to_linear

    n, h, w, c = source.num_lights, source.height, source.width, source.channels
    rows, step = sample_layout(h, w, texels)
    cols = np.arange(0, w, step)
    index = (np.asarray(rows)[:, None] * w + cols[None, :]).reshape(-1)
    raw = planar.raw[:, index]  # (C L, T)
    if not planar.integer:
        lin = raw.astype(np.float32)
    elif source.color_space == "srgb":
        levels = 256 if planar.exact else 65536
        table = srgb_to_linear(np.arange(levels, dtype=np.float64) / (levels - 1))
        lin = table.astype(np.float32)[raw]
    elif planar.exact:
        lin = (np.arange(256, dtype=np.float64) / 255.0).astype(np.float32)[raw]
    else:
        lin = raw * np.float32(1.0 / 65535.0)
    return np.ascontiguousarray(lin.reshape(c, n, -1).transpose(1, 2, 0))


def encode_numpy_auto(source, path: str | Path, settings, *, quiet: bool | None = None) -> dict:
    """The default encode (``basis=auto``) of ``source``, one :func:`source_refusal`
    accepts, without torch: the stack read once, the search on its texel sample
    (:func:`~btfcompress.strategies.cv.cross_validate_sample`), the choice
    (:func:`~btfcompress.strategies.auto.choose`), then the chosen model's file.

    A ``pca`` choice is learned (every texel, as the torch model) and an analytic one
    (legendre-fourier, hsh, ptm) fitted by least squares; either is coded here by the
    torch encoder's coding stage (:func:`btfcompress.codec.coded.encode_planes`) at the
    default's coding rule (:func:`~btfcompress.strategies.auto.default_coding`). Where
    that is not possible (:func:`_coded_runs`: a float stack stored sRGB-encoded) the
    torch encoder writes the choice, handed the scored candidates (no second search;
    ``report["auto"]["search_engine"]`` says ``"numpy"``). ``search_seconds`` covers
    the read and the search.
    """
    start = time.perf_counter()
    from threadpoolctl import threadpool_limits

    from ..infra.outputs import check_writable
    from ..strategies.auto import DATA_DRIVEN, SAMPLE_TEXELS, Pick, choose, default_coding
    from ..strategies.cv import cross_validate_sample

    path = Path(path)
    why = source_refusal(source)
    if why is not None:
        raise BtfError(f"engine=numpy: {why}")
    check_writable(path)
    threads = get_threads()
    with threadpool_limits(limits=1, user_api="blas"):
        planar = _Planar(source)
        values = _linear_sample(source, planar, SAMPLE_TEXELS)
        scored = cross_validate_sample(
            values,
            np.asarray(source.light_dirs_array, dtype=np.float64),
            color_space=source.color_space,
            bit_depth=source.bit_depth,
            domain=settings.domain,
            quant=settings.quant,
            data_driven=DATA_DRIVEN,
            quiet=quiet,
            threads=threads,
        )
    search_seconds = time.perf_counter() - start
    chosen, runner = choose(scored[0])
    if _coded_runs(source, planar, chosen):
        coding, rule = default_coding(chosen, settings)  # the torch default's rule
        coded = settings.replace(**coding)
        with threadpool_limits(limits=1, user_api="blas"), warnings.catch_warnings():
            warnings.simplefilter("ignore", CodingLossWarning)  # the loss is auto's own choice
            if chosen.basis == "pca":
                ext = chosen.options.get("extension")  # None: the model's default
                report = _pca_coded(source, path, planar, chosen.num_coeffs, coded, threads, ext)
            else:
                report = _analytic_coded(source, path, planar, chosen, coded, threads)
        report["encode_seconds"] = time.perf_counter() - start
        report["auto"] = _auto_section(Pick(chosen, runner, report, rule=rule), scored[1])
        report["auto"]["search_seconds"] = report["auto"]["seconds"] = search_seconds
        return report
    del planar
    return _torch_file(source, path, settings, scored, search_seconds, start, quiet)


def _torch_file(source, path, settings, scored, search_seconds, start, quiet) -> dict:
    """The torch encoder's file of the choice among ``scored`` (no second search)."""
    from ..infra.threads import give_torch
    from ..strategies.auto import encode_auto

    give_torch()
    report = encode_auto(source, path, settings, scored=scored, quiet=quiet)
    report["encode_seconds"] = time.perf_counter() - start
    report["auto"]["search_engine"] = "numpy"
    report["auto"]["search_seconds"] = report["auto"]["seconds"] = search_seconds
    return report


def _coded_runs(source, planar: _Planar, chosen) -> bool:
    """Whether the chosen model's image-coded file is written here: a ``pca`` or analytic
    (legendre-fourier, hsh, ptm) choice, integer samples (their stored scale is the
    fitting domain) or linear float ones, and the coding stage importable without torch."""
    if chosen.basis not in ("pca", "legendre-fourier", "hsh", "ptm", "sh"):
        return False
    if not (planar.integer or source.color_space == "linear"):
        return False
    try:
        from . import coded  # noqa: F401
    except ImportError:
        return False
    return True


def _stored_values(planar: _Planar, rows: slice) -> np.ndarray:
    """Planar rows as float32 values on the stored scale, as the source reads them (the
    8-bit table ``q / 255``, ``q * (1 / 65535)``, float samples as they are)."""
    raw = planar.raw[rows]
    if not planar.integer:
        return raw.astype(np.float32, copy=False)
    if planar.exact:  # float32 q / 255 is the rounded q / 255 for every byte (a test checks)
        return np.divide(raw, np.float32(255.0), dtype=np.float32)
    return raw * np.float32(1.0 / 65535.0)


def _pca_coded(
    source, path: Path, planar: _Planar, k: int, settings, threads: int, extension=None
) -> dict:
    """The torch encoder's file of ``encode(source, path, basis="pca", coeffs=k)`` (with
    ``model_options={"extension": extension}`` unless None) with
    image-coded planes (the default coding): the model on the stored light directions,
    its tables rounded as a compact file stores them (float16 for integer samples), the
    planes projected with those tables, coded by :func:`btfcompress.codec.coded.
    encode_planes`; the PSNR of what the file decodes to."""
    from .. import __version__ as version
    from . import coded
    from .header import SourceInfo, pack_dirs, unpack_dirs
    from .loss import warn_loss
    from .planes import plane_setup

    n, h, w, c = source.num_lights, source.height, source.width, source.channels
    t = h * w
    dirs = unpack_dirs(pack_dirs(source.light_dirs_array))  # as the compact file stores them
    mean, comps, eig, total = _learn(planar, k, threads)
    half = source.bit_depth in (8, 16) and max(np.abs(mean).max(), np.abs(comps).max()) <= 1e4
    table = np.float16 if half else np.float32
    mean_t, comps_t = mean.astype(table), comps.astype(table)
    tensors = {
        "light_dirs": dirs,
        "mean": mean_t.reshape(1, 1, -1),
        "components": comps_t.reshape(1, 1, k, -1),
        "explained_variance": (eig[:k] / (t - 1)).astype(np.float32).reshape(1, 1, k),
        "total_variance": np.array([[total / (t - 1)]], dtype=np.float32),
    }
    planes, base_sse = _project_compact(planar, mean_t, comps_t, c, n, threads)
    count = planar.raw.size
    rows = _tile_rows(source)
    block_tiles = [[y0, min(h, y0 + rows)] for y0 in range(0, h, rows)]
    parts = coded.FileParts(
        source=SourceInfo.of(source, dirs),
        color="rgb",
        transfer="srgb" if source.color_space == "srgb" else "linear",
        model_config=_pca_config(source, k, extension),
        model_tensors=tensors,
        from_source=["light_dirs"],
        num_latents=k,
        per_channel=None,
        encoder={
            "btfcompress": version,
            "basis": "pca",
            "order": None,
            "coeffs": k,
            "chroma_coeffs": None,
            "ridge": 0.0,
        },
        tiles=coded.coded_tiles(h, rows),
    )
    setup = plane_setup(k, num_lights=n, channels=c)
    base_mse = base_sse / count
    result = _code_planes(path, planes.reshape(k, h, w), parts, setup, base_mse, settings)
    sse = _decoded_sse(path, planar, mean_t, comps_t, threads)
    report = _coded_report(source, path, sse / count, base_mse, result, len(block_tiles))
    report.update(basis="pca", num_coeffs=k, color="rgb")
    warn_loss(path, report, result.plane_mse)
    return report


def _analytic_coded(source, path: Path, planar: _Planar, cand, settings, threads: int) -> dict:
    """The torch encoder's file of the analytic candidate ``cand`` (its basis, order,
    constant, colour and chroma count) with image-coded planes: per-channel least squares
    at the stored light directions (the torch fit's QR), the planes rotated by the
    design's ``R`` in the coding stage; the PSNR of what the file decodes to."""
    from .. import __version__ as version
    from ..core.design import design_matrix
    from ..strategies.cv import color_matrix
    from . import coded
    from .header import SourceInfo, pack_dirs, unpack_dirs
    from .loss import warn_loss
    from .planes import plane_setup

    n, h, w, c = source.num_lights, source.height, source.width, source.channels
    dirs = unpack_dirs(pack_dirs(source.light_dirs_array))
    options = dict(cand.options)
    full = design_matrix(cand.basis, cand.order, dirs, **options)  # (L, K)
    k = full.shape[1]
    counts = [k] * c if cand.chroma_coeffs is None else [k, cand.chroma_coeffs, cand.chroma_coeffs]
    fit = {}
    for count in sorted(set(counts)):  # the fit operator R^-1 Q^T of the first count functions
        _warn_condition(cand.basis, full[:, :count])
        q, r = np.linalg.qr(full[:, :count], mode="reduced")
        fit[count] = np.linalg.solve(r, q.T).astype(np.float32)  # (count, L)
    planes, base_sse = _fit_planes(planar, full, fit, counts, cand.color, threads)
    count_all = planar.raw.size
    rows = _tile_rows(source)
    basis_config = {"name": cand.basis, "order": cand.order}
    if cand.basis == "legendre-fourier":
        basis_config.update(constant=bool(options.get("constant")), even=False)
    parts = coded.FileParts(
        source=SourceInfo.of(source, dirs),
        color=cand.color,
        transfer="srgb" if source.color_space == "srgb" else "linear",
        model_config={"kind": "basis", "basis": basis_config, "counts": counts, "ridge": 0.0},
        model_tensors={},
        num_latents=sum(counts),
        per_channel=counts,
        encoder={
            "btfcompress": version,
            "basis": cand.basis,
            "order": cand.order,
            "coeffs": None,
            "chroma_coeffs": cand.chroma_coeffs,
            "ridge": 0.0,
        },
        tiles=coded.coded_tiles(h, rows),
    )
    setup = plane_setup(
        sum(counts),
        num_lights=n,
        channels=c,
        plane_channels=[ch for ch, kc in enumerate(counts) for _ in range(kc)],
        color_matrix=color_matrix(cand.color, c),
        design=full,
        counts=counts,
    )
    base_mse = base_sse / count_all
    result = _code_planes(path, planes.reshape(-1, h, w), parts, setup, base_mse, settings)
    sse = 0.0
    width = w
    for y0, _y1, dec in coded.decoded_planes(path):
        z = np.ascontiguousarray(dec, dtype=np.float32).reshape(dec.shape[0], -1)
        sse += _analytic_sse(planar, full, z, counts, cand.color, y0 * width, threads)
    report = _coded_report(source, path, sse / count_all, base_mse, result, len(range(0, h, rows)))
    report.update(basis=cand.basis, num_coeffs=sum(counts), counts=counts, color=cand.color)
    warn_loss(path, report, result.plane_mse)
    return report


def _warn_condition(name: str, design: np.ndarray) -> None:
    """:class:`btfcompress.fit.FitOperator`'s warning for an ill-conditioned design."""
    import warnings

    from ..infra.errors import WARN_CONDITION, IllConditionedWarning

    sv = np.linalg.svd(design, compute_uv=False)
    cond = float(sv[0] / sv[-1]) if sv[-1] > 0 else math.inf
    if cond > WARN_CONDITION:
        warnings.warn(
            f"{name}: condition number {cond:.3g} over these {design.shape[0]} lights; "
            f"high-order coefficients are unreliable (consider a ridge)",
            IllConditionedWarning,
            stacklevel=3,
        )


def _code_planes(path, planes, parts, setup, base_mse: float, settings):
    """:func:`coded.encode_planes` with the settings' codec, effort and coding targets
    (:func:`coded.settings_targets`, as the torch encoder; this engine refuses
    ``target_psnr``, ``max_bytes`` and ``lossless`` before it gets here)."""
    from . import coded

    return coded.encode_planes(
        path,
        planes,
        parts,
        setup,
        base_mse=base_mse,
        codec=settings.codec,
        effort=settings.codec_effort,
        **coded.settings_targets(settings),
    )


def _coded_report(source, path: Path, mse: float, base_mse: float, result, tiles: int) -> dict:
    """The encode report of the file at ``path`` (the model's fields filled by the caller):
    image-coded planes (``result``, the coding stage's), or u8 planes (``result`` None)."""
    size = path.stat().st_size
    raw, files = source.raw_bytes(), source.files_bytes()
    psnr, psnr_unq = psnr_from_mse(mse), psnr_from_mse(base_mse)
    return {
        "basis": None,
        "num_coeffs": None,
        "counts": None,
        "bytes": size,
        "raw_bytes": raw,
        "ratio": compression_ratio(raw, size),
        "files_bytes": files,
        "ratio_vs_files": compression_ratio(files, size) if files else None,
        "psnr_db": psnr,
        "rmse": math.sqrt(mse),
        "lights": "fitted",
        "encode_seconds": None,
        "quant": None if result is not None else "u8",
        "codec": "image" if result is not None else None,
        "color": None,
        "spatial_rank": None,
        "spatial_energy": None,
        "tiles": tiles,
        "path": str(path),
        "psnr_unquantised_db": psnr_unq,
        "coding_loss_db": None if psnr is None or psnr_unq is None else psnr_unq - psnr,
        "texel_orders": None if result is None else result.texel_orders,
        "coding": None if result is None else result.coding,
        "engine": "numpy",
    }


def _fit_planes(planar: _Planar, full, fit, counts, color: str, threads: int):
    """Coefficient planes ``(sum(counts), T)`` float32 (channel-major: each channel's
    coefficients in turn) of the colour-transformed stored values, as the torch model's
    ``encode_planes`` (float32 products), and the unquantised squared error."""
    from ..strategies.cv import color_forward

    n = full.shape[0]
    c = len(counts)
    offsets = [sum(counts[:ch]) for ch in range(c)]
    t = planar.raw.shape[1]
    planes = np.empty((sum(counts), t), np.float32)

    def part(p0: int, p1: int) -> float:
        sse = 0.0
        for t0 in range(p0, p1, CHUNK):
            t1 = min(p1, t0 + CHUNK)
            x = _stored_values(planar, (slice(None), slice(t0, t1))).reshape(c, n, -1)
            y = x if color == "rgb" else color_forward(x.transpose(1, 2, 0), color)
            y = y if color == "rgb" else np.ascontiguousarray(y.transpose(2, 0, 1))
            for ch, kc in enumerate(counts):
                np.matmul(fit[kc], y[ch], out=planes[offsets[ch] : offsets[ch] + kc, t0:t1])
            sse += _analytic_error(full, planes[:, t0:t1], x, counts, color, planar.integer)
        return sse

    sse = sum(_parallel(part, t, CHUNK, threads))
    if not np.isfinite(planes).all():
        raise BtfError("input values: the projection overflowed float32")
    return planes, sse


def _analytic_error(full, z, x, counts, color: str, integer: bool) -> float:
    """``sum((stored(decode(z)) - x)^2)``: ``z`` ``(P, t)`` coefficient planes, ``x``
    ``(C, L, t)`` stored values; decoding is the design's float32 product per channel,
    the inverse colour (YCbCr clips to the unit cube), clipped to [0, 1] for integers."""
    from ..strategies.cv import color_inverse

    n, c = full.shape[0], len(counts)
    design = full.astype(np.float32)
    rec = np.empty((c, n, z.shape[1]), np.float32)
    o = 0
    for ch, kc in enumerate(counts):
        np.matmul(design[:, :kc], z[o : o + kc], out=rec[ch])
        o += kc
    if color != "rgb":
        rec = np.ascontiguousarray(color_inverse(rec.transpose(1, 2, 0), color).transpose(2, 0, 1))
        rec = rec.astype(np.float32, copy=False)
    if integer:
        np.clip(rec, 0.0, 1.0, out=rec)
    rec -= x
    return _sum_squares(rec)


def _analytic_sse(planar, full, z, counts, color, base: int, threads: int) -> float:
    """:func:`_analytic_error` of a decoded tile's planes ``z`` from texel ``base``."""
    c, n = len(counts), full.shape[0]

    def part(p0: int, p1: int) -> float:
        total = 0.0
        for t0 in range(p0, p1, CHUNK):
            t1 = min(p1, t0 + CHUNK)
            x = _stored_values(planar, (slice(None), slice(base + t0, base + t1)))
            total += _analytic_error(
                full, z[:, t0:t1], x.reshape(c, n, -1), counts, color, planar.integer
            )
        return total

    return sum(_parallel(part, z.shape[1], CHUNK, threads))


def _pca_config(source, k: int, extension: dict[str, Any] | None = None) -> dict[str, Any]:
    """The ``pca`` model's config as :meth:`btfcompress.models.pca.PCAModel.state_config`
    (``extension``: the model's ``extension=``; None, its default)."""
    return {
        "kind": "pca",
        "channels": source.channels,
        "num_coeffs": k,
        "joint": _PCA_DEFAULTS["joint"],
        "clusters": _PCA_DEFAULTS["clusters"],
        "method": _PCA_DEFAULTS["method"],
        "extension": _extension(source.num_lights) if extension is None else dict(extension),
        "extension_ridge": _PCA_DEFAULTS["extension_ridge"],
        "kmeans_iters": _PCA_DEFAULTS["kmeans_iters"],
        "seed": _PCA_DEFAULTS["seed"],
    }


def _reconstruct(mean32, comps32, z, x, integer: bool) -> float:
    """``sum((clip(mean + comps^T z) - x)^2)`` in float32 (runs summed in float64)."""
    rec = comps32.T @ z
    rec += mean32[:, None]
    if integer:
        np.clip(rec, 0.0, 1.0, out=rec)
    rec -= x
    return _sum_squares(rec)


def _project_compact(planar: _Planar, mean_t, comps_t, c: int, n: int, threads: int = 1):
    """Planes ``(k, T)`` float32 with the stored tables, as the torch model's
    ``encode_planes`` (per channel ``(k, L) @ (L, T)`` float32, summed over channels, less
    the folded centring), and the unquantised squared error on the stored scale."""
    k = comps_t.shape[0]
    comps = comps_t.astype(np.float64)
    bias = (comps * mean_t.astype(np.float64)[None, :]).sum(-1).astype(np.float32)
    weights = comps.reshape(k, c, n).astype(np.float32)
    mean32, comps32 = mean_t.astype(np.float32), comps_t.astype(np.float32)
    t = planar.raw.shape[1]
    planes = np.empty((k, t), np.float32)

    def part(p0: int, p1: int) -> float:
        sse = 0.0
        for t0 in range(p0, p1, CHUNK):
            t1 = min(p1, t0 + CHUNK)
            x = _stored_values(planar, (slice(None), slice(t0, t1)))  # (C L, chunk)
            z = planes[:, t0:t1]
            np.matmul(weights[:, 0], x[:n], out=z)
            for ch in range(1, c):
                z += weights[:, ch] @ x[ch * n : (ch + 1) * n]
            z -= bias[:, None]
            sse += _reconstruct(mean32, comps32, z, x, planar.integer)
        return sse

    sse = sum(_parallel(part, t, CHUNK, threads))
    if not np.isfinite(planes).all():
        raise BtfError("input values: the projection overflowed float32")
    return planes, sse


def _decoded_sse(path: Path, planar: _Planar, mean_t, comps_t, threads: int = 1) -> float:
    """Squared error on the stored scale of what the written file decodes to."""
    from . import coded

    mean32, comps32 = mean_t.astype(np.float32), comps_t.astype(np.float32)
    w = planar.raw.shape[1] // max(1, planar.height)
    sse = 0.0
    for y0, _y1, dec in coded.decoded_planes(path):
        z = np.ascontiguousarray(dec, dtype=np.float32).reshape(dec.shape[0], -1)

        def part(p0: int, p1: int, z=z, base=y0 * w) -> float:
            total = 0.0
            for t0 in range(p0, p1, CHUNK):
                t1 = min(p1, t0 + CHUNK)
                x = _stored_values(planar, (slice(None), slice(base + t0, base + t1)))
                total += _reconstruct(mean32, comps32, z[:, t0:t1], x, planar.integer)
            return total

        sse += sum(_parallel(part, z.shape[1], CHUNK, threads))
    return sse


def _auto_section(pick, info) -> dict[str, Any]:
    """``report["auto"]`` as :func:`btfcompress.strategies.auto.encode_auto` writes it
    for the default encode (one encode: the choice), plus ``search_engine``."""
    from ..strategies.auto import auto_report, file_cv_mse

    rep = pick.report
    tried = {
        "label": pick.chosen.label(),
        "bytes": rep["bytes"],
        "psnr_db": rep["psnr_db"],
        "cv_estimate_db": psnr_from_mse(file_cv_mse(pick.chosen, rep)),
    }
    return {**auto_report(pick, [tried], info, 0.0), "search_engine": "numpy"}


def _encode_learned(source, path, planar, mean, comps, eig, total, threads) -> dict:
    d, t = planar.raw.shape
    planes = _project(planar, mean, comps, threads)
    codes, low, high, scale = _quantise(planes)
    sse, unq_sse = _errors(planar, mean, comps, planes, codes, low, scale, threads)
    tiles = _write(source, path, codes, (mean, comps, eig, total, t), (low, high, scale), threads)
    count = d * t
    report = _coded_report(source, path, sse / count, unq_sse / count, None, len(tiles))
    report.update(basis="pca", num_coeffs=comps.shape[0], color="rgb")
    _warn_loss(path, report, scale)
    return report


def _project(planar: _Planar, mean, comps, threads: int) -> np.ndarray:
    """Planes ``(k, T)`` float32: ``comps @ (x - mean)``, computed as
    ``(unit comps) @ (raw - centre) + comps @ (unit centre - mean)``."""
    d, t = planar.raw.shape
    u = planar.unit
    weights = (comps * u).astype(np.float32)
    bias = (comps @ (planar.centre * u - mean)).astype(np.float32)[:, None]
    planes = np.empty((comps.shape[0], t), np.float32)

    def part(p0: int, p1: int) -> None:
        buf = np.empty((d, CHUNK), np.float32)
        for t0 in range(p0, p1, CHUNK):
            t1 = min(p1, t0 + CHUNK)
            np.matmul(weights, planar.chunk(t0, t1, buf), out=planes[:, t0:t1])
            planes[:, t0:t1] += bias

    _parallel(part, t, CHUNK, threads)
    return planes


def _quantise(planes: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """u8 codes, range and scale of the planes: the formula of
    :class:`~btfcompress.codec.stages.Quantizer` (``scale = (high - low) / 255``, or 1 for
    a flat plane; ``q = round((x - low) / scale)``, halves to even, in float64)."""
    low = planes.min(axis=1).astype(np.float64)
    high = planes.max(axis=1).astype(np.float64)
    if not (np.isfinite(low).all() and np.isfinite(high).all()):
        raise BtfError("input values: the projection is not finite (overflowed float32)")
    span = high - low
    scale = np.where(span > 0, span / 255, 1.0)
    codes = np.clip(np.round((planes - low[:, None]) / scale[:, None]), 0, 255).astype(np.uint8)
    return codes, low, high, scale


def _write(source, path: Path, codes, model, quant, threads: int) -> list[list[int]]:
    """Write the ``.btfc`` (atomically, through the container): the ``pca`` model's
    tensors, the zstd tiles (coded on ``threads`` threads, written in order), the header.
    Returns the tiles."""
    mean, comps, eig, total, t = model
    low, high, scale = quant
    k, d = comps.shape
    rows = _tile_rows(source)
    h, w = source.height, source.width
    tiles = [[y0, min(h, y0 + rows)] for y0 in range(0, h, rows)]
    dirs = np.asarray(source.light_dirs_array, dtype=np.float64)
    tensors = {
        "light_dirs": dirs / np.linalg.norm(dirs, axis=-1, keepdims=True),
        "mean": mean.reshape(1, 1, d),
        "components": comps.reshape(1, 1, k, d),
        "explained_variance": (eig[:k] / (t - 1)).reshape(1, 1, k),
        "total_variance": np.array([[total / (t - 1)]]),
    }
    config = _pca_config(source, k)
    grid = codes.reshape(k, h, w)
    with ContainerWriter(path) as writer:
        for name, array in tensors.items():
            writer.add(f"model/{name}", array)
        with ThreadPoolExecutor(max_workers=max(1, threads)) as pool:  # zstd frees the GIL
            coded = pool.map(lambda y: encoded_tensor(grid[:, y[0] : y[1]]), tiles)
            for i, enc in enumerate(coded):
                writer.add_encoded(f"tile/{i:06d}", enc)
        header = FileHeader(
            source=SourceInfo.of(source, dirs),
            color="rgb",
            transfer="srgb" if source.color_space == "srgb" else "linear",
            model={"config": config, "tensors": sorted(tensors)},
            num_latents=k,
            quant={
                "dtype": "u8",
                "scale": scale.tolist(),
                "offset": low.tolist(),
                "low": low.tolist(),
                "high": high.tolist(),
            },
            spatial={"kind": "none", "block": 1, "rank": None},
            tile_rows=rows,
            tiles=tiles,
            coefficients={"per_channel": None, "texel_groups": None},
            encoder={
                "btfcompress": __version__,
                "basis": "pca",
                "order": None,
                "coeffs": k,
                "chroma_coeffs": None,
                "ridge": 0.0,
            },
        )
        writer.meta.update(header.to_json())
    return tiles


def _errors(planar, mean, comps, planes, codes, low, scale, threads) -> tuple[float, float]:
    """Squared errors (stored scale) of the decoded file and of the unquantised planes.

    The reconstruction is formed in the chunk's own units (``raw - centre``), where the
    stored range [0, 1] of integer samples is ``[-centre, full - centre]``. Squares are
    summed in float32 over runs of 4096 values, the runs in float64 (as the torch encoder).
    """
    d, t = planar.raw.shape
    u = planar.unit
    back = (comps.T / u).astype(np.float32)  # (D, k)
    offset = ((mean - planar.centre * u) / u).astype(np.float32)[:, None]
    # the decoder's values: float64 offset + code * scale, rounded to float32
    table = (low[:, None] + np.arange(256)[None, :] * scale[:, None]).astype(np.float32)
    rows = np.arange(comps.shape[0])[:, None]
    lo = float(-planar.centre[0])
    hi = float(1.0 / u - planar.centre[0])

    def part(p0: int, p1: int) -> tuple[float, float]:
        ref = np.empty((d, CHUNK), np.float32)
        rec = np.empty((d, CHUNK), np.float32)
        sums = [0.0, 0.0]
        for t0 in range(p0, p1, CHUNK):
            t1 = min(p1, t0 + CHUNK)
            x = planar.chunk(t0, t1, ref)
            for j, lat in enumerate((table[rows, codes[:, t0:t1]], planes[:, t0:t1])):
                r = rec[:, : t1 - t0]
                np.matmul(back, lat, out=r)
                r += offset
                if planar.integer:  # one centre for every row (integer samples)
                    np.clip(r, np.float32(lo), np.float32(hi), out=r)
                r -= x
                sums[j] += _sum_squares(r)
        return sums[0], sums[1]

    parts = _parallel(part, t, CHUNK, threads)
    u2 = u * u
    return sum(a for a, _ in parts) * u2, sum(b for _, b in parts) * u2


def _sum_squares(r: np.ndarray) -> float:
    """``sum(r^2)``: float32 runs of 4096 values (C order), added in float64."""
    flat = r.reshape(-1) if r.flags.c_contiguous else np.ascontiguousarray(r).reshape(-1)
    cut = flat.size - flat.size % 4096
    runs = flat[:cut].reshape(-1, 4096)
    head = np.einsum("ij,ij->i", runs, runs).sum(dtype=np.float64)
    tail = flat[cut:].astype(np.float64)
    return float(head + tail @ tail)


def _warn_loss(path, report, scale) -> None:
    """The torch encoder's warning when ``--quant u8`` costs more than
    :data:`~btfcompress.codec.loss.WARN_LOSS_DB`, the planes named by their step error
    ``scale^2 / 12`` (orthonormal components: every plane has the same gain)."""
    from .loss import warn_loss

    warn_loss(path, report, list((scale**2) / 12))
