"""The cross-validation numerics of ``--basis auto``, in NumPy (no torch).

Both engines call this one implementation: :func:`btfcompress.strategies.auto.cross_validate`
(the torch engine) reads the texel sample from its source and hands it here, and the
NumPy engine (:mod:`btfcompress.codec.numpy_engine`) takes the sample from its planar
copy of the stack. The method (exact leave-one-out by the hat matrix, nested QR over
the prefixes of one design, PCA leave-one-out with its components held) is described
in :mod:`btfcompress.strategies.auto`; the design matrices are
:func:`btfcompress.core.design.design_matrix`.

Everything is float64 except where the torch code this replaced rounded to float32 (the
predictions and the sample given to PCA), which is kept so the estimates stay the same.
"""

from __future__ import annotations

import math
import time
from concurrent.futures import ThreadPoolExecutor
from typing import Any

import numpy as np

from ..core.design import design_matrix, num_functions
from ..infra.errors import BtfError
from ..infra.progress import progress
from .candidates import (
    COLORS,
    DATA_DRIVEN,
    FAMILIES,
    LOO_TOL,
    PCA_EXTENSIONS,
    RANK_TOL,
    Candidate,
    default_extension,
)

__all__ = [
    "cross_validate_sample",
    "sample_layout",
    "srgb_to_linear",
    "stratified_folds",
]

#: The ``pca`` model's extension ridge (:class:`btfcompress.models.pca.PCAModel`'s default;
#: a test checks they agree).
EXTENSION_RIDGE = 1e-3
#: :data:`btfcompress.models.pca.RBF_SIGMA` (relight's default width; a test checks).
RBF_SIGMA = 0.125


# --------------------------------------------------------------------------- conventions


def srgb_to_linear(x: np.ndarray) -> np.ndarray:
    """:func:`btfcompress.core.color.srgb_to_linear` in NumPy."""
    return np.where(x > 0.04045, ((np.maximum(x, 0.0) + 0.055) / 1.055) ** 2.4, x / 12.92)


def linear_to_srgb(x: np.ndarray) -> np.ndarray:
    """:func:`btfcompress.core.color.linear_to_srgb` in NumPy."""
    return np.where(x > 0.0031308, 1.055 * np.maximum(x, 0.0031308) ** (1 / 2.4) - 0.055, 12.92 * x)


def _to_decorrelated(rgb: np.ndarray, mode: str) -> np.ndarray:
    """:func:`btfcompress.core.color.to_decorrelated` (kornia's YCbCr, with its 0.5)."""
    r, g, b = rgb[..., 0], rgb[..., 1], rgb[..., 2]
    if mode == "ycbcr":
        y = 0.299 * r + 0.587 * g + 0.114 * b
        return np.stack([y, (b - y) * 0.564 + 0.5, (r - y) * 0.713 + 0.5], -1)
    if mode == "ycocg":
        return np.stack([r / 4 + g / 2 + b / 4, r / 2 - b / 2, -r / 4 + g / 2 - b / 4], -1)
    raise BtfError(f"color: expected one of rgb, ycbcr, ycocg, got {mode!r}")


def _from_decorrelated(v: np.ndarray, mode: str) -> np.ndarray:
    """:func:`btfcompress.core.color.from_decorrelated` (YCbCr clips to the unit cube)."""
    if mode == "ycbcr":
        y, cb, cr = v[..., 0], v[..., 1] - 0.5, v[..., 2] - 0.5
        rgb = np.stack(
            [
                y + 1.4025245442 * cr,
                y - 0.7144034731 * cr - 0.3443401356 * cb,
                y + 1.7730496454 * cb,
            ],
            -1,
        )
        return np.clip(rgb, 0.0, 1.0)
    y, co, cg = v[..., 0], v[..., 1], v[..., 2]
    t = y - cg
    return np.stack([t + co, y + cg, t - co], -1)


def _zero(mode: str) -> np.ndarray:
    return _to_decorrelated(np.zeros((1, 3)), mode)[0]


def color_forward(values: np.ndarray, mode: str) -> np.ndarray:
    """:class:`btfcompress.codec.stages.Colour` ``(mode).forward`` (in ``values``' dtype)."""
    if mode == "rgb":
        return values
    return _to_decorrelated(values, mode) - _zero(mode).astype(values.dtype)


def color_inverse(values: np.ndarray, mode: str) -> np.ndarray:
    """:class:`btfcompress.codec.stages.Colour` ``(mode).inverse`` (in ``values``' dtype)."""
    if mode == "rgb":
        return values
    return _from_decorrelated(values + _zero(mode).astype(values.dtype), mode)


def color_matrix(mode: str, channels: int = 3) -> np.ndarray:
    """:func:`btfcompress.core.color.color_matrix`: ``rgb = M y``."""
    if mode == "rgb":
        return np.eye(channels)
    forward = (_to_decorrelated(np.eye(3), mode) - _zero(mode)).T
    return np.linalg.inv(forward)


def transfer_forward(values: np.ndarray, transfer: str) -> np.ndarray:
    return linear_to_srgb(values) if transfer == "srgb" else values


def transfer_inverse(values: np.ndarray, transfer: str) -> np.ndarray:
    return srgb_to_linear(np.maximum(values, 0.0)) if transfer == "srgb" else values


def resolve_transfer(domain: str, color_space: str) -> str:
    """:meth:`btfcompress.codec.stages.Transfer.fit`'s name."""
    if domain not in ("stored", "linear"):
        raise BtfError(f"domain: expected one of stored, linear, got {domain!r}")
    return "srgb" if domain == "stored" and color_space == "srgb" else "linear"


def stored_scale(values: np.ndarray, color_space: str, bit_depth: int) -> np.ndarray:
    """:func:`btfcompress.core.protocol.stored_scale` in NumPy."""
    out = linear_to_srgb(values) if color_space == "srgb" else values
    return np.clip(out, 0.0, 1.0) if bit_depth in (8, 16) else out


def stratified_folds(dirs: np.ndarray, k: int) -> list[tuple[list[int], list[int]]]:
    """:func:`btfcompress.core.protocol.stratified_folds` (it takes NumPy directions)."""
    from ..core.protocol import stratified_folds as folds

    return folds(dirs, k)


# --------------------------------------------------------------------------- the sample


def sample_layout(height: int, width: int, texels: int) -> tuple[list[int], int]:
    """The rows and column step of the even texel sample (every ``step``-th texel of
    each row), at most about ``texels`` texels: ``(rows, step)``.

    The rows are ``round(linspace(0, H - 1, n))`` with the float32 ``linspace`` torch
    computes (:func:`_linspace32`), so the texels are those the torch code took.

    >>> sample_layout(4, 4, 100)
    ([0, 1, 2, 3], 1)
    >>> rows, step = sample_layout(395, 402, 2048)
    >>> len(rows), rows[:4], step
    (44, [0, 9, 18, 27], 9)
    """
    h, w = height, width
    if h * w <= texels:
        return list(range(h)), 1
    n = max(1, min(h, int(math.sqrt(texels * h / w))))
    rows = sorted({int(round(v)) for v in _linspace32(0.0, h - 1.0, n)})
    return rows, max(1, math.ceil(w * len(rows) / texels))


def _linspace32(start: float, end: float, steps: int) -> list[float]:
    """torch's float32 ``linspace``: a float32 step, each value ``start + i step`` (first
    half) or ``end - (steps - 1 - i) step`` (the rest) rounded once to float32 (a fused
    multiply-add in its CPU kernel; ``tests/test_cv_numpy.py`` compares them)."""
    f = np.float32
    if steps == 1:
        return [float(f(start))]
    step = float((f(end) - f(start)) / f(steps - 1))
    half = steps // 2
    return [
        float(f(start + step * i)) if i < half else float(f(end - step * (steps - 1 - i)))
        for i in range(steps)
    ]


# --------------------------------------------------------------------------- the search


def _family_design(basis: str, options: dict, orders: list[int]):
    """``design(dirs) -> (L, K)`` for the largest order, and the prefix length per order.

    legendre-fourier with the constant: the column ``1`` first, then the core functions
    (the same span as the file's orthogonalised constant; prefixes nest)."""
    top = max(orders)
    if basis == "legendre-fourier" and options.get("constant"):

        def design(d):
            core = design_matrix(basis, top, d)
            return np.concatenate([np.ones((core.shape[0], 1)), core], 1)

        return design, [1 + (k + 1) ** 2 for k in orders]

    def plain(d):
        return design_matrix(basis, top, d, **options)

    return plain, [num_functions(basis, k, **options) for k in orders]


def _to_stored(pred: np.ndarray, color: str, transfer: str, cs: str, bd: int) -> np.ndarray:
    """Fitting-domain values ``(..., C)`` to the stored scale, as decoding + metrics do."""
    if (transfer == "srgb") == (cs == "srgb"):  # the fitting domain is the stored scale
        fitted = pred if color == "rgb" else pred @ color_matrix(color).T.astype(pred.dtype)
        return np.clip(fitted, 0.0, 1.0) if bd in (8, 16) else fitted
    lin = transfer_inverse(color_inverse(pred, color), transfer)
    return stored_scale(lin, cs, bd)


def _color_gain(color: str) -> np.ndarray:
    """``(C',)``: squared-error gain from decorrelated channel ``c'`` to the RGB sum."""
    if color == "rgb":
        return np.ones(3)
    return np.square(color_matrix(color)).sum(0)


def _solve_upper(r: np.ndarray, b: np.ndarray) -> np.ndarray:
    """``r^-1 b`` for upper-triangular ``r``."""
    return np.linalg.solve(r, b)


def cross_validate_sample(
    values: np.ndarray,
    dirs: np.ndarray,
    *,
    color_space: str,
    bit_depth: int,
    folds: int = 5,
    domain: str = "stored",
    quant: str | None = "u8",
    families: list | None = None,
    colors: list | None = None,
    data_driven: list | None = None,
    method: str = "loo",
    quiet: bool | None = None,
    threads: int = 1,
    extensions: list | None = None,
) -> tuple[list[Candidate], dict[str, Any]]:
    """Score every candidate on a texel sample; return them (unsorted) and facts about
    the run (:func:`btfcompress.strategies.auto.cross_validate` describes both).

    Parameters
    ----------
    values : (L, T, C) ndarray
        Linear values of the sample (float32 or float64).
    dirs : (L, 3) ndarray
        The light directions.
    method : {"loo", "kfold"}
        Analytic candidates: exact leave-one-out, or stratified K-fold. Data-driven
        candidates are scored here by leave-one-out only (``"kfold"`` scores them by
        real encodes: :func:`btfcompress.strategies.auto.cross_validate` does that).
    threads : int
        The analytic families and the data-driven models are scored on this many threads.
    extensions : list, optional
        The ``pca`` extensions scored (default :data:`PCA_EXTENSIONS`; ``[None]``: the
        model's default only).
    """
    if method not in ("loo", "kfold"):
        raise BtfError(f"cross-validation method {method!r}: expected 'loo' or 'kfold'")
    start = time.perf_counter()
    dirs = np.asarray(dirs, dtype=np.float64)
    values = np.asarray(values, dtype=np.float64)
    n_lights = dirs.shape[0]
    k = min(folds, n_lights)
    if k < 2:
        raise BtfError(f"basis=auto: needs at least 2 lights for cross-validation, got {n_lights}")
    transfer = resolve_transfer(domain, color_space)
    cs, bd = color_space, bit_depth
    channels = values.shape[2]
    forward = transfer_forward(values, transfer)
    truth = _to_stored(forward, "rgb", transfer, cs, bd).astype(np.float32)
    color_list = [
        c for c in (COLORS if colors is None else colors) if channels == 3 or c[0] == "rgb"
    ]
    fam_list = FAMILIES if families is None else families
    fold_list = stratified_folds(dirs, k)
    fitted_y = {c: color_forward(forward, c) for c, _ in color_list}

    def family(fam):
        basis, options, orders = fam
        return _analytic(
            basis, options, orders, dirs, fitted_y, truth, fold_list, color_list,
            (transfer, cs, bd), quant, method, channels,
        )  # fmt: skip

    def data_driven_jobs():
        if method != "loo":
            return []
        return _data_driven_candidates(
            forward, values, dirs, fold_list, cs, bd, domain, quant,
            DATA_DRIVEN if data_driven is None else data_driven, quiet, extensions,
        )  # fmt: skip

    jobs = [*(lambda f=f: family(f) for f in fam_list), data_driven_jobs]
    # the families and the data-driven models on ``threads`` threads (NumPy releases the
    # GIL in its kernels); the candidates in the same order whatever the threads
    if threads > 1:
        with ThreadPoolExecutor(max_workers=threads) as pool:
            futures = [pool.submit(job) for job in jobs]
            done = [f.result() for f in progress(futures, desc="choose", quiet=quiet)]
    else:
        done = [job() for job in progress(jobs, desc="choose", quiet=quiet)]
    cands: list[Candidate] = [c for part in done for c in part]
    info = {
        "folds": k,
        "method": method,
        "texels": int(values.shape[1]),
        "candidates": len(cands),
        "seconds": time.perf_counter() - start,
        "quant": quant,
        "domain": domain,
    }
    return cands, info


def _analytic(
    basis, options, orders, dirs, fitted_y, truth, fold_list, color_list, scale, quant, method,
    channels,
) -> list[Candidate]:  # fmt: skip
    """The candidates of one analytic family (one QR per pass serves every order)."""
    transfer, cs, bd = scale
    n_lights = dirs.shape[0]
    design, prefixes = _family_design(basis, options, orders)
    b_all = design(dirs)
    # per fold (the last entry: every light fitted and scored)
    fam_sse: dict[tuple, list[float]] = {}
    fam_counts: list[int] = []
    valid_prefix = set(prefixes)
    ranges: dict[tuple[str, int], np.ndarray] = {}
    all_fold = (list(range(n_lights)), list(range(n_lights)))
    passes = [*fold_list, all_fold] if method == "kfold" else [all_fold]
    for fi, (fit_idx, held_idx) in enumerate(passes):
        last = fi == len(passes) - 1  # every light fitted and scored
        bf, bh = b_all[fit_idx], b_all[held_idx]
        fitting = [p for p in prefixes if p <= len(fit_idx)]
        if not fitting:
            return []
        top = max(fitting)
        q, r = np.linalg.qr(bf[:, :top], mode="reduced")
        diag = np.abs(np.diagonal(r))
        ok = diag > RANK_TOL * float(diag.max())
        good = int(np.cumprod(ok).sum())
        valid_prefix &= {p for p in prefixes if p <= good}
        if not valid_prefix:
            return []
        use = max(valid_prefix)
        q, r = q[:, :use], r[:use, :use]
        hmat = np.linalg.solve(r.T, bh[:, :use].T).T  # bh R^-1
        lev: dict[int, np.ndarray] = {}
        if method == "loo":  # hat diagonal per prefix: leave-one-out needs h_ii < 1
            lev = {p: np.square(q[:, :p]).sum(1) for p in valid_prefix}
            valid_prefix = {p for p in valid_prefix if float(lev[p].max()) < 1 - LOO_TOL}
            if not valid_prefix:
                return []
        preds: dict[tuple[str, int], np.ndarray] = {}
        loo: dict[tuple[str, int], np.ndarray] = {}
        for col in dict.fromkeys(c for c, _ in color_list):
            y = fitted_y[col][fit_idx]  # (Lf, T, C)
            lf, t, c = y.shape
            yl = y.reshape(lf, t * c)
            qty = q.T @ yl  # (use, T C)
            acc = np.zeros((len(held_idx), t * c))
            done = 0
            for p in sorted(valid_prefix):
                acc += hmat[:, done:p] @ qty[done:p]
                done = p
                preds[(col, p)] = acc.astype(np.float32).reshape(len(held_idx), t, c)
                if last and method == "loo":  # y_i - e_i / (1 - h_ii): refit without i
                    e = (yl - acc) / (1.0 - lev[p])[:, None]
                    loo[(col, p)] = (yl - e).astype(np.float32).reshape(lf, t, c)
                if last and quant in ("u8", "u16"):  # coefficient ranges for quantisation
                    coef = _solve_upper(r[:p, :p], qty[:p]).reshape(p, t, c)
                    ranges[(col, p)] = coef.max(1) - coef.min(1)  # (p, C)
        held_truth = truth[held_idx]
        for col, chroma in color_list:
            for p in sorted(valid_prefix):
                pc = _chroma_prefix(chroma, p, options, orders, prefixes, valid_prefix)
                if pc is None:
                    continue
                if loo:  # per-light leave-one-out errors, pooled by the stratified folds
                    err = _light_sse(loo, col, p, pc, transfer, cs, bd, held_truth)
                    for _, held in fold_list:
                        fam_sse.setdefault((col, chroma, p), []).append(float(err[held].sum()))
                err = _light_sse(preds, col, p, pc, transfer, cs, bd, held_truth)
                fam_sse.setdefault((col, chroma, p), []).append(float(err.sum()))
        if loo:
            per_light = held_truth[0].size
            fam_counts += [len(held) * per_light for _, held in fold_list]
        fam_counts.append(held_truth.size)
    out = []
    for (col, chroma, p), sses in fam_sse.items():
        if len(sses) != len(fold_list) + 1:
            continue
        order = orders[prefixes.index(p)]
        pc = _chroma_prefix(chroma, p, options, orders, prefixes, valid_prefix)
        nco = p + (channels - 1) * pc
        cand = Candidate(basis, order, dict(options), col, None if chroma is None else pc, nco)
        cv = sum(sses[:-1]) / sum(fam_counts[:-1])
        fit = sses[-1] / fam_counts[-1]
        qm = _quant_mse(quant, ranges, col, p, pc, b_all, channels)
        cand.quant_mse = qm
        cand.cv_psnr_db = _psnr(cv + qm)
        cand.fit_psnr_db = _psnr(fit + qm)
        cand.cv_fold_psnr_db = [_psnr(s / n + qm) for s, n in zip(sses[:-1], fam_counts[:-1])]
        out.append(cand)
    return out


def _light_sse(preds, col, p, pc, transfer, cs, bd, truth) -> np.ndarray:
    """``(L,)`` squared error per light on the stored scale; chroma from prefix ``pc``."""
    pr = preds[(col, p)]
    if pc != p:
        pr = pr.copy()
        pr[..., 1:] = preds[(col, pc)][..., 1:]
    diff = _to_stored(pr, col, transfer, cs, bd) - truth
    return np.square(diff).reshape(diff.shape[0], -1).sum(1, dtype=np.float64)


def _chroma_prefix(chroma, p, options, orders, prefixes, valid) -> int | None:
    """Chroma coefficient count for a luma prefix ``p``; None if the variant does not apply.

    ``chroma`` is None (chroma keeps ``p``) or a chroma *order* below luma's. The
    codec keeps the first K functions for chroma, which is a prefix here only
    without the constant (the file's constant is its last function).
    """
    if chroma is None:
        return p
    if options.get("constant") or chroma not in orders:
        return None
    pc = prefixes[orders.index(chroma)]
    return pc if pc < p and pc in valid else None


def _quant_mse(quant, ranges, col, p, pc, b_all, channels) -> float:
    # None: image-coded planes, whose coding loss is allocated to a small fixed budget
    # (--coding-loss) on every candidate alike, so it does not change their ranking.
    if quant in (None, "f32", "f16"):
        return 0.0
    levels = 255 if quant == "u8" else 65535
    r = ranges.get((col, p))
    if r is None:
        return 0.0
    msq = np.square(b_all[:, :p]).mean(0)  # (p,)
    var = np.square(r / levels) / 12.0  # (p, C)
    gain = _color_gain(col) if channels == 3 else np.ones(channels)
    total = 0.0
    for ch in range(channels):
        n = p if ch == 0 or col == "rgb" else pc
        total += float(gain[ch] * (var[:n, ch] * msq[:n]).sum())
    return total / channels


def _psnr(mse: float) -> float | None:
    return 10.0 * math.log10(1.0 / mse) if mse > 0 else None


# --------------------------------------------------------------------------- PCA


def _data_driven_candidates(
    forward, values, dirs, fold_list, cs, bd, domain, quant, models, quiet, extensions=None
):  # fmt: skip
    """Leave-one-out candidates of data-driven models: one PCA of the largest size, each
    light predicted from the others with its components held (:func:`pca_loo`), for each
    extension of :data:`PCA_EXTENSIONS` (``extensions``; one equal to the default is the
    default, None). A candidate's non-default extension is its ``options["extension"]``:
    the same fitted model (:meth:`Candidate.model_key`), extended another way."""
    out = []
    jobs = [(basis, k) for basis, sizes in models for k in sizes]
    sizes = sorted(k for basis, k in jobs if basis == "pca")
    default = default_extension(dirs.shape[0])
    exts = []
    for ext in PCA_EXTENSIONS if extensions is None else extensions:
        ext = None if ext == default else ext
        if ext not in exts:
            exts.append(ext)
    loo_all = (
        _pca_loo_sizes(forward, values, dirs, sizes, cs, bd, domain, quant, exts) if sizes else {}
    )
    per_light = values.shape[1] * values.shape[2]
    counts = [len(h) * per_light for _, h in fold_list]
    for basis, k in jobs:
        if (basis, k) not in loo_all:
            continue
        per_ext, real = loo_all[basis, k]
        for ext, loo in per_ext:
            sses = [float(loo[h].sum()) for _, h in fold_list]
            options = {} if ext is None else {"extension": dict(ext)}
            cand = Candidate(basis, None, options, "rgb", None, k)
            cand.cv_psnr_db = _psnr(sum(sses) / sum(counts))
            cand.fit_psnr_db = _psnr(real)
            cand.cv_fold_psnr_db = [_psnr(a / b) for a, b in zip(sses, counts)]
            out.append(cand)
    return out


def extension_order(num_lights: int) -> int:
    """:func:`btfcompress.strategies.candidates.default_extension`'s order."""
    return default_extension(num_lights)["order"]


def extension_loo(extension: dict[str, Any] | None, unit_dirs: np.ndarray):
    """Leave-one-out of the ``pca`` model's extension (``None``: its default) over the lights
    ``unit_dirs`` ``(L, 3)``: ``held(f)`` ``(..., L)`` gives each light's value of the
    extension fitted to (rbf: interpolated from) the other lights, as decoding at a light
    the model never saw.

    A basis: its ridge fit (ridge :data:`EXTENSION_RIDGE`, as
    :class:`btfcompress.fit.FitOperator`) has hat matrix ``G``; the fit without light
    ``i`` predicts ``(g_i - G_ii f_i) / (1 - G_ii)`` there (``g = G f``). ``rbf``
    (:class:`btfcompress.models.pca.RBFExtension`): the normalised Gaussian weights of the
    other lights at light ``i``, those ``<= 0.001`` dropped and the rest renormalised.
    :class:`BtfError` when a light alone fixes the basis fit.
    """
    n = unit_dirs.shape[0]
    config = default_extension(n) if extension is None else extension
    if config.get("name") == "rbf":
        sigma = float(config.get("sigma", RBF_SIGMA))
        d2 = np.square(unit_dirs[:, None, :] - unit_dirs[None, :, :]).sum(-1)
        w = np.exp(-d2 / sigma**2)
        np.fill_diagonal(w, 0.0)  # light i is not among the lights it is predicted from
        w = w / w.sum(1, keepdims=True)
        w = np.where(w > 0.001, w, 0.0)
        w = w / w.sum(1, keepdims=True)
        return lambda f: f @ w.T
    options = {key: v for key, v in config.items() if key not in ("name", "order")}
    basis = design_matrix(config["name"], config["order"], unit_dirs, **options)
    nb = basis.shape[1]
    aug = np.concatenate([basis, math.sqrt(EXTENSION_RIDGE) * np.eye(nb)])
    q, r = np.linalg.qr(aug, mode="reduced")
    hat = basis @ _solve_upper(r, q[:n].T)  # (L, L): the ridge fit's values at the lights
    g = np.diagonal(hat)
    if float(g.max()) >= 1 - LOO_TOL:
        raise BtfError("leave-one-out: a light alone fixes the extension")

    def held(f):  # (..., L): each light's value from the ridge fit to the others
        return (f @ hat.T - g * f) / (1.0 - g)

    return held


def pca_learn(x: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
    """Mean ``(D,)`` and components ``(k, D)`` of the rows of ``x`` ``(T, D)`` float32, as
    :func:`btfcompress.models.pca.pca_fit` (method ``"auto"``) learns them."""
    from ..core.principal import gram_pca, principal_axes

    t, d = x.shape
    if t < 2:
        raise BtfError(f"pca: needs at least 2 texels, got {t}")
    xd = x.astype(np.float64)
    if t < 4 * d:
        mean = xd.mean(axis=0)
        _, vt = principal_axes(xd - mean)
        return mean, np.ascontiguousarray(vt[:k])
    shift = xd[: min(t, 1024)].mean(axis=0)
    b = xd - shift
    gram = b.T @ b
    gram = np.triu(gram) + np.triu(gram, 1).T
    mean, comps, _, _ = gram_pca(gram, b.sum(axis=0), shift, t, k)
    return mean, comps


def _pca_loo_sizes(forward, values, dirs, sizes, cs, bd, domain, quant, extensions=(None,)):
    """Leave-one-out of joint RGB PCA of every size in ``sizes``, from one learned PCA, for
    each of ``extensions`` (:func:`extension_loo`).

    The PCA of the largest size is learned once on the sample (``values`` ``(L, T, C)``
    linear, ``forward`` the same in the fitting domain, whose float32 values, channel-major
    per texel, it learns from, as the encoder's ``pca`` model does); a smaller size's mean
    and components are its prefix. Returns ``{("pca", k): ([(extension, per-light squared
    errors (L,) on the stored scale), ...], fitted-light MSE)}`` with the ``quant``
    rounding's MSE added (:func:`_pca_quant_mse`); an extension a light alone fixes is left
    out. Sizes the sample cannot support are left out.
    """
    n, t, c = values.shape
    top = [k for k in sizes if k <= min(t, c * n) and k < n]
    if not top:
        return {}
    transfer = resolve_transfer(domain, cs)
    x = forward  # (L, T, C) fitting domain
    x32 = np.ascontiguousarray(x.astype(np.float32).transpose(1, 2, 0)).reshape(t, c * n)
    mean, comps = pca_learn(x32, max(top))
    # the stored scale: the fitting domain under the sRGB transfer (only for an sRGB capture)
    truth = stored_scale(values, cs, bd) if transfer != "srgb" else stored_scale(x, "linear", bd)
    unit = dirs / np.linalg.norm(dirs, axis=1, keepdims=True)
    helds = []
    for ext in extensions:  # each extension's leave-one-out operator, once for every size
        try:
            helds.append((ext, extension_loo(ext, unit)))
        except BtfError:
            continue
    out = {}
    for k in top:
        try:
            errs, fit_mse = _pca_loo_many(mean, comps[:k], [h for _, h in helds], x, truth,
                                          (transfer, cs, bd))  # fmt: skip
        except BtfError:
            continue
        qm = _pca_quant_mse(mean, comps[:k], x, quant)
        per_ext = [(ext, sse + qm * t * c) for (ext, _), sse in zip(helds, errs)]
        if per_ext:
            out["pca", k] = (per_ext, fit_mse + qm)
    return out


def _pca_quant_mse(mean, comps, x, quant) -> float:
    """The ``u8``/``u16`` rounding's MSE of ``k`` latents: a latent of range ``r`` has
    error variance ``(r / levels)^2 / 12``, spread by its unit-norm component over the
    ``C L`` values of a texel."""
    if quant not in ("u8", "u16"):
        return 0.0
    levels = 255 if quant == "u8" else 65535
    n, _, c = x.shape
    k = comps.shape[0]
    mu = mean.reshape(c, n)
    v = comps.reshape(k, c, n)
    z = np.einsum("ltc,kcl->tk", x - mu.T[:, None, :], v)
    var = np.square((z.max(0) - z.min(0)) / levels) / 12.0
    return float(var.sum()) / (c * n)


def pca_loo(
    mean, comps, unit_dirs, x, truth, transfer, cs, bd, extension=None
) -> tuple[np.ndarray, float]:  # fmt: skip
    """Leave-one-out of a learned (joint, unclustered) PCA, its components held fixed.

    ``mean`` ``(C L,)`` and ``comps`` ``(k, C L)`` (channel-major), ``unit_dirs`` ``(L, 3)``.
    For light ``i``: the latents are the least-squares fit to the other lights
    (``z_-i = (I - W W^T)^-1 (z - W r_i)``, ``W`` the components at light ``i``,
    ``r_i`` the centred values there), and the mean and components at ``i``
    are the ``extension``'s fit to the other lights (:func:`extension_loo`; None: the
    model's default), as decoding at a light the model never saw. ``x`` ``(L, T, C)`` is
    the sample in the fitting domain, ``truth`` on the stored scale. Returns the per-light
    squared errors ``(L,)`` on the stored scale and the fitted-light MSE of the
    reconstruction. :class:`BtfError` when a light alone fixes a latent (``I - W W^T``
    singular) or the extension.
    """
    held = extension_loo(extension, unit_dirs)
    errs, fit_mse = _pca_loo_many(mean, comps, [held], x, truth, (transfer, cs, bd))
    return errs[0], fit_mse


def _pca_loo_many(mean, comps, helds, x, truth, scale) -> tuple[list[np.ndarray], float]:
    """:func:`pca_loo` for several extensions' leave-one-out operators ``helds`` at once: the
    left-out latents do not depend on the extension, so they are solved once."""
    transfer, cs, bd = scale
    n, _, c = x.shape
    k = comps.shape[0]
    mu = mean.reshape(c, n)
    v = comps.reshape(k, c, n)
    extended = [(held(mu), held(v)) for held in helds]  # mean and components at each light
    res = x - mu.T[:, None, :]  # (L, T, C) centred
    z = np.einsum("ltc,kcl->tk", res, v)  # the projection: latents from every light
    w = v.transpose(2, 0, 1)  # (L, k, C): the components at each light
    # (I_k - W W^T)^-1 = I_k + W (I_C - W^T W)^-1 W^T (Woodbury): a C x C solve per light
    small = np.eye(c) - w.transpose(0, 2, 1) @ w  # (L, C, C)
    if float(np.linalg.eigvalsh(small).min()) <= LOO_TOL:
        raise BtfError("leave-one-out: a light alone fixes a latent")
    inner = np.linalg.inv(small)  # (L, C, C)
    errs = [np.empty(n) for _ in helds]
    step = max(1, (1 << 22) // max(1, z.size))  # lights per batch: bounded memory
    for i0 in range(0, n, step):
        i1 = min(n, i0 + step)
        wb = w[i0:i1]  # (B, k, C)
        rhs = z[None] - res[i0:i1] @ wb.transpose(0, 2, 1)  # (B, T, k)
        zi = rhs + ((rhs @ wb) @ inner[i0:i1].transpose(0, 2, 1)) @ wb.transpose(0, 2, 1)
        for err, (mu_x, v_x) in zip(errs, extended):
            pred = mu_x[:, i0:i1].T[:, None, :] + zi @ v_x[:, :, i0:i1].transpose(2, 0, 1)
            got = _to_stored(pred, "rgb", transfer, cs, bd)  # (B, T, C)
            err[i0:i1] = np.square(got - truth[i0:i1]).sum(axis=(1, 2))
    recon = mu.T[:, None, :] + np.einsum("tk,kcl->ltc", z, v)
    fit_mse = float(np.square(_to_stored(recon, "rgb", transfer, cs, bd) - truth).mean())
    return errs, fit_mse
