"""Automatic choice of basis, order, constant term and colour by cross-validation.

``encode --basis auto`` (the default) scores every candidate of
:data:`FAMILIES` x orders x :data:`COLORS` on the lights it is given (never on
lights a user keeps back) by exact leave-one-out over the lights, and encodes
the best. (``cross_validate(method="kfold")`` scores by the stratified K-fold
protocol of :mod:`btfcompress.core.protocol` instead: each fit then lacks a fifth
of the lights, which made the estimate pessimistic by up to 1 dB.)

Leave-one-out is closed form for least squares: with ``H = Q Q^T`` the hat
matrix of the light design (``B = Q R``, shared by every texel and channel),
the prediction at light ``i`` from a refit on the others is
``y_i - e_i / (1 - h_ii)``, ``e`` the residual of the fit on every light. The
candidates of one family are prefixes, so ``h_ii`` of order ``p`` is the sum
of the first ``p`` squared entries of row ``i`` of ``Q``: one QR serves every
order. A candidate with some ``h_ii`` within :data:`LOO_TOL` of 1 (a light
that alone fixes a coefficient) is not scored. PCA (:func:`btfcompress.strategies.cv.pca_loo`):
one learned PCA; its components are held fixed while each light's
latents and the extension of the mean and components to that light are
refitted without it (both closed form). Each PCA size is a candidate with each
extension of :data:`~btfcompress.strategies.candidates.PCA_EXTENSIONS` (the latents
are solved once for all of them). Per-fold figures
(``cv_fold_psnr_db``) pool the leave-one-out errors of each stratified fold's
lights.

Nested QR (K-fold): the candidates of one family are the prefixes of one design matrix
``B = [b_1 .. b_K]`` (legendre-fourier order k is its first ``(k + 1)^2``
columns; with the constant, the column ``1`` comes first, which spans the same
space as the file's orthogonalised constant, so the fits are identical). With
``B_fit = Q R`` on a fold's fitted lights, the least-squares prediction at the
held-out lights from the first ``p`` columns is ``(B_held R^-1)[:, :p] (Q^T y)[:p]``
because the leading block of ``R^-1`` is the inverse of the leading block of
``R``. One QR per family and fold thus serves every order; predictions grow
by one rank-``Delta p`` update per order.

Scores are on the capture's stored scale (as :mod:`btfcompress.core.metrics`),
with decoded values clipped to [0, 1] for integer captures, over an even
sample of :data:`SAMPLE_TEXELS` texels. The ``u8`` quantisation error is added
as an estimate: a plane of range ``r`` has uniform error of variance
``(r / 255)^2 / 12``, reaching light ``l`` through ``B[l, k]^2`` and the inverse
colour transform (PCA: the real encode's excess error on the fitted lights).

Choice rules (:func:`choose`): ``"best"`` (no target) takes the candidate with
the fewest coefficients whose CV PSNR is within :data:`KNEE_DB` of the best;
``target_psnr`` the fewest coefficients meeting it (fitted-light estimate, or
CV with ``cv=True``); byte budgets are met by real encodes (:func:`encode_auto`).
The default codes the chosen model's planes against its CV estimate, not its fitted
error (:func:`coding_loss_for`, :func:`default_point`); a target's file keeps its CV
estimate within :data:`TARGET_MARGIN_DB` of the best model's (:func:`meet_target`).
"""

from __future__ import annotations

import math
import tempfile
import time
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from ..infra.errors import BtfError, CodingLossWarning
from ..infra.progress import progress
from .candidates import (
    COLORS,
    DATA_DRIVEN,
    FAMILIES,
    TARGET_DATA_DRIVEN,
    Candidate,
)

__all__ = [
    "COLORS",
    "FAMILIES",
    "Candidate",
    "choose",
    "coding_loss_for",
    "coding_room",
    "cross_validate",
    "default_point",
    "encode_auto",
    "finish_report",
    "meet_budget",
    "meet_target",
    "pick_and_write",
]

SAMPLE_TEXELS = 2048
KNEE_DB = 0.25
#: ``--target-psnr``: only candidates whose CV estimate is within this of the best meet it.
TARGET_MARGIN_DB = 0.5
#: Real encodes tried for a target or a budget.
TRIES = 3


def _sample(source, texels: int):
    """``(L, T, C)`` float64 linear values of the even sample of at most ``texels`` texels
    (:func:`btfcompress.strategies.cv.sample_layout`), as a NumPy array."""
    import numpy as np

    from .cv import sample_layout

    rows, step = sample_layout(source.height, source.width, texels)
    parts = [source.read_rows(y, y + 1)[:, 0, ::step].numpy() for y in rows]
    return np.concatenate(parts, axis=1).astype(np.float64)  # (L, T, C)


def cross_validate(
    data,
    *,
    folds: int = 5,
    texels: int = SAMPLE_TEXELS,
    domain: str = "stored",
    quant: str = "u8",
    families: list | None = None,
    colors: list | None = None,
    data_driven: list | None = None,
    method: str = "loo",
    quiet: bool | None = None,
) -> tuple[list[Candidate], dict[str, Any]]:
    """Score every candidate; return them (unsorted) and facts about the run.

    The numerics are :func:`btfcompress.strategies.cv.cross_validate_sample` (NumPy, the
    one implementation both engines call), on the texel sample read from ``data``.

    Parameters
    ----------
    data : BTF or StackSource
        Only its lights are used: cross-validation folds are over them.
    method : {"loo", "kfold"}
        How the analytic candidates are scored: exact leave-one-out (the
        default) or stratified K-fold. Data-driven candidates always use K-fold.
    """
    from ..codec import as_source
    from .cv import cross_validate_sample, stratified_folds

    if method not in ("loo", "kfold"):
        raise BtfError(f"cross-validation method {method!r}: expected 'loo' or 'kfold'")
    start = time.perf_counter()
    source = as_source(data)
    dirs = source.light_dirs.double().numpy()
    if dirs.shape[0] < 2:
        raise BtfError(
            f"basis=auto: needs at least 2 lights for cross-validation, got {dirs.shape[0]}"
        )
    values = _sample(source, texels)
    models = DATA_DRIVEN if data_driven is None else data_driven
    cands, info = cross_validate_sample(
        values,
        dirs,
        color_space=source.color_space,
        bit_depth=source.bit_depth,
        folds=folds,
        domain=domain,
        quant=quant,
        families=families,
        colors=colors,
        data_driven=models,
        method=method,
        quiet=quiet,
    )
    if method == "kfold":  # data-driven candidates scored by real encodes of the sample
        fold_list = stratified_folds(dirs, min(folds, dirs.shape[0]))
        cands += _data_driven_kfold(
            values, source.light_dirs.double(), fold_list, source, domain, quant, models, quiet
        )
    if not cands:
        raise BtfError(
            f"basis=auto: no candidate can be fitted to {dirs.shape[0]} lights "
            "(every design is rank-deficient)"
        )
    info["candidates"] = len(cands)
    info["seconds"] = time.perf_counter() - start
    return cands, info


def _data_driven_kfold(values, dirs, fold_list, source, domain, quant, models, quiet):
    """K-fold candidates of data-driven models: encode the texel sample per fold, decode
    the held lights."""
    import torch

    from .. import codec
    from ..core.btf import BTF
    from ..core.protocol import stored_scale

    cs, bd = source.color_space, source.bit_depth
    out = []
    n = dirs.shape[0]
    sample = torch.from_numpy(values).to(torch.float32)[:, :, None, :]  # (L, T, 1, C)
    truth = stored_scale(sample, color_space=cs, bit_depth=bd).to(torch.float64)
    every = (list(range(n)), list(range(n)))
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "cv.btfc"

        def encode(fit_idx, basis, k):  # the sample at the lights fit_idx, opened
            fit = BTF(sample[fit_idx], dirs[fit_idx], color_space=cs, bit_depth=bd)
            path.unlink(missing_ok=True)
            # scoring the model, not the coding: image-coded files (quant None)
            # cost the same coding loss for every candidate, so score them in f32
            codec.encode(
                fit, path, basis=basis, coeffs=k, quant=quant or "f32", domain=domain, quiet=True
            )
            return codec.open_compressed(path)

        jobs = [(basis, k) for basis, sizes in models for k in sizes]
        for basis, k in progress(jobs, desc="choose (data-driven)", quiet=quiet):
            sses, counts = [], []
            try:
                for fit_idx, held_idx in [*fold_list, every]:
                    dec = encode(fit_idx, basis, k).decode(dirs[held_idx]).values
                    got = stored_scale(dec, color_space=cs, bit_depth=bd).to(torch.float64)
                    sses.append(float((got - truth[held_idx]).square().sum()))
                    counts.append(got.numel())
            except BtfError:
                continue
            cand = Candidate(basis, None, {}, "rgb", None, k)
            cand.cv_psnr_db = _psnr(sum(sses[:-1]) / sum(counts[:-1]))
            cand.fit_psnr_db = _psnr(sses[-1] / counts[-1])
            cand.cv_fold_psnr_db = [_psnr(a / b) for a, b in zip(sses[:-1], counts[:-1])]
            out.append(cand)
    return out


def _psnr(mse: float) -> float | None:
    from ..core.protocol import psnr_from_mse

    return psnr_from_mse(mse)


def _key(c: Candidate, cv: bool = True) -> float:
    v = c.cv_psnr_db if cv else c.fit_psnr_db
    return math.inf if v is None else v  # None: no error at all (``psnr_from_mse``)


def _mse(db: float | None) -> float:
    return 0.0 if db is None else 10 ** (-db / 10)


def eligible(cands: list[Candidate], margin: float = TARGET_MARGIN_DB) -> list[Candidate]:
    """The candidates whose CV estimate is within ``margin`` dB of the best one.

    A target is met only by these: a model that fits the given lights better but
    predicts unseen ones worse than this is never chosen to meet a fitted-light target.
    """
    best = max(_key(c) for c in cands)
    return [c for c in cands if _key(c) >= best - margin]


def choose(
    cands: list[Candidate], *, target_psnr: float | None = None, cv: bool = False
) -> tuple[Candidate, Candidate | None]:
    """The chosen candidate and the runner-up, on the estimates alone (no encode).

    No target: the fewest coefficients within :data:`KNEE_DB` of the best CV PSNR.
    ``target_psnr``: among :func:`eligible` candidates, the fewest coefficients whose
    fitted-light estimate (``cv=True``: CV estimate) meets it; :class:`BtfError`
    naming the nearest reachable estimate otherwise.
    """
    if target_psnr is not None:
        meets = reaching(cands, target_psnr, cv=cv)
        return meets[0], (meets[1] if len(meets) > 1 else None)
    best = max(_key(c) for c in cands)
    near = [c for c in cands if _key(c) >= best - KNEE_DB]
    ranked = sorted(near, key=lambda c: (c.num_coeffs, -_key(c)))
    chosen = ranked[0]
    others = sorted((c for c in cands if c is not chosen), key=lambda c: -_key(c))
    return chosen, (others[0] if others else None)


def reaching(
    cands: list[Candidate], target_psnr: float, *, cv: bool = False, slack: float = 0.0
) -> list[Candidate]:
    """:func:`eligible` candidates whose estimate (fitted, or CV with ``cv``) exceeds
    ``target_psnr + slack``, fewest coefficients first, one per fitted model (the best
    CV estimate of those that differ only in their extension to unseen lights,
    :meth:`~btfcompress.strategies.candidates.Candidate.model_key`); :class:`BtfError`
    if none."""
    pool = eligible(cands)
    meets = [c for c in pool if _key(c, cv) > target_psnr + slack]
    if not meets:
        best = max(pool, key=lambda c: _key(c, cv))
        which = "cross-validated" if cv else "fitted-light"
        raise BtfError(
            f"target_psnr {target_psnr:g}: impossible; the best {which} estimate among "
            f"models within {TARGET_MARGIN_DB:g} dB of the best cross-validated one is "
            f"{_key(best, cv):.2f} dB ({best.label()})"
        )
    out, seen = [], set()
    for c in sorted(meets, key=lambda c: (c.num_coeffs, -_key(c))):
        if c.model_key() not in seen:
            seen.add(c.model_key())
            out.append(c)
    return out


def frontier(cands: list[Candidate]) -> list[Candidate]:
    """Candidates no other beats on CV PSNR with as few coefficients, best CV first."""
    out = []
    for c in sorted(cands, key=lambda c: (c.num_coeffs, -_key(c))):
        if not out or _key(c) > max(_key(o) for o in out):
            out.append(c)
    return sorted(out, key=lambda c: -_key(c))


def model_bytes(cand: Candidate, lights: int, channels: int) -> int:
    """A lower bound of the stored model's bytes (data-driven: its float16 tables)."""
    if cand.order is not None:
        return 0
    return 2 * (cand.num_coeffs + 1) * channels * lights


def file_cv_mse(cand: Candidate, report: dict[str, Any]) -> float:
    """The CV estimate of an encoded file: the model's CV MSE plus the coding's MSE
    (the file's fitted-light MSE above the unquantised model's)."""
    coding = max(0.0, _mse(report.get("psnr_db")) - _mse(report.get("psnr_unquantised_db")))
    if report.get("psnr_unquantised_db") is None:
        coding = 0.0
    return _mse(cand.cv_psnr_db) + coding


def coding_loss_for(cand: Candidate, cv_loss_db: float) -> float:
    """The coding loss on the fitted lights (dB) that costs ``cv_loss_db`` on the CV estimate.

    The coding's noise adds to the model's error at every light, fitted or not. Allowed
    ``cv_mse (10^(cv_loss_db / 10) - 1)`` of it (``cv_mse`` the model's CV estimate), the
    fitted PSNR drops by ``10 log10(1 + that / fit_mse)``: more where the model predicts
    unseen lights much worse than it fits the captured ones.

    >>> c = Candidate("hsh", 3, {}, "rgb", None, 48, cv_psnr_db=30.0, fit_psnr_db=40.0)
    >>> round(coding_loss_for(c, 0.2), 3)  # 10 x the fitted error: 10 x the fitted noise
    1.677
    >>> c.fit_psnr_db = 30.0
    >>> round(coding_loss_for(c, 0.2), 3)
    0.2
    """
    fit, cv = _mse(cand.fit_psnr_db), _mse(cand.cv_psnr_db)
    if fit <= 0 or cv <= 0:  # an exact model: no error to measure the coding against
        return cv_loss_db
    allowed = cv * (10 ** (cv_loss_db / 10) - 1)
    return 10 * math.log10(1 + allowed / fit)


def coding_room(cand: Candidate, cv_goal_db: float) -> float | None:
    """The coding MSE at which ``cand``'s file has the CV estimate ``cv_goal_db``
    (:func:`file_cv_mse`: the model's CV MSE plus the coding's); None if its model alone
    is below that goal.

    It does not depend on the fitted error: the encoder caps the coding MSE at it
    (``EncodeSettings.extra["coding_mse"]``, :func:`btfcompress.codec.coded.coding_target`)
    against the whole image's unquantised error, which the sample's fitted estimate
    (``fit_psnr_db``) may overstate.

    >>> c = Candidate("hsh", 2, {}, "rgb", None, 27, cv_psnr_db=30.0, fit_psnr_db=36.0)
    >>> round(coding_room(c, 29.0) / 10 ** -3.0, 4)  # 10^0.1 - 1 of the model's CV MSE
    0.2589
    >>> coding_room(c, 30.5) is None
    True
    """
    room = _mse(cv_goal_db) - _mse(cand.cv_psnr_db)
    return None if room < 0 else room


@dataclass
class Pick:
    """What a mode chose: the candidate, the runner-up, the trial's report, a budget note."""

    chosen: Candidate
    runner: Candidate | None
    report: dict[str, Any]
    note: str | None = None
    rule: str = ""


class _Trials:
    """Trial encodes of candidates into a temporary folder; ``tried`` lists each one."""

    def __init__(self, source, base, folder: Path, quiet: bool | None):
        self.source, self.base, self.folder, self.quiet = source, base, folder, quiet
        self.tried: list[dict[str, Any]] = []

    def encode(self, cand: Candidate, out: Path, **kw) -> dict[str, Any]:
        """One trial file: ``cand`` encoded to ``out`` (the multi-view encoder's trials,
        :mod:`btfcompress.codec.multiview`, override this and nothing else)."""
        from .. import codec

        return codec.encode(self.source, out, cand.settings(self.base), quiet=True, **kw)

    def run(self, cand: Candidate, **kw) -> dict[str, Any] | None:
        """Encode ``cand`` with the settings changed by ``kw``; None (and the error
        in ``tried``) when the encode refuses."""
        from ..core.protocol import psnr_from_mse

        out = self.folder / f"trial{len(self.tried)}.btfc"
        try:
            with warnings.catch_warnings():  # a trial's coding loss is auto's own choice
                warnings.simplefilter("ignore", CodingLossWarning)
                rep = self.encode(cand, out, **kw)
        except BtfError as exc:
            self.tried.append({"label": cand.label(), "error": str(exc)})
            return None
        rep["_file"] = out
        self.tried.append(
            {
                "label": cand.label(),
                "bytes": rep["bytes"],
                "psnr_db": rep["psnr_db"],
                "cv_estimate_db": psnr_from_mse(file_cv_mse(cand, rep)),
            }
        )
        return rep


def default_point(cands: list[Candidate], trials: _Trials) -> Pick:
    """The default operating point: :func:`choose`'s model; image-coded planes are coded
    so that the file's CV estimate is at most ``coding_loss`` dB below the model's
    (:func:`coding_loss_for`), not its fitted PSNR."""
    chosen, runner = choose(cands)
    kw, rule = default_coding(chosen, trials.base)
    report = trials.run(chosen, **kw)
    if report is None:
        raise BtfError(trials.tried[-1]["error"])
    return Pick(chosen, runner, report, rule=rule)


def default_coding(chosen: Candidate, base) -> tuple[dict[str, float], str]:
    """``(overrides, rule)`` of the default's coding of ``chosen`` (settings ``base``):
    image-coded planes get the fitted-light ``coding_loss`` that costs ``base.coding_loss``
    on the CV estimate (:func:`coding_loss_for`); the rule as ``auto.rule`` states it.
    Both engines' default encodes take it from here."""
    rule = f"fewest coefficients within {KNEE_DB} dB of the best CV PSNR"
    kw = {}
    if base.quant is None and not base.lossless:
        kw["coding_loss"] = coding_loss_for(chosen, base.coding_loss)
        rule += (
            f"; coded within {base.coding_loss:g} dB of its CV estimate "
            f"({kw['coding_loss']:.2f} dB on the fitted lights)"
        )
    return kw, rule


def meet_budget(
    cands: list[Candidate], trials: _Trials, max_bytes: int, quant: str | None, shape, quiet
) -> Pick:
    """``--max-bytes``: up to :data:`TRIES` candidates of the :func:`frontier` of those whose
    model fits in half of ``max_bytes`` (``shape`` is ``(lights, channels)``), and the
    default's model (:func:`choose`), encoded to spend
    ``max_bytes``; the best file CV estimate wins."""
    # the frontier of the models that fit: a data-driven model too big for the budget
    # must not hide the smaller analytic ones it dominates
    fits = frontier([c for c in cands if 2 * model_bytes(c, *shape) < max_bytes])
    if quant is not None:  # quantised planes cannot be sized: the largest that fits
        fits = frontier(cands)
    scored = []
    for cand in progress(fits, desc="encode trials", quiet=quiet):
        # down the frontier until TRIES files fit (a small budget: small models)
        rep = trials.run(cand, **({} if quant is not None else {"max_bytes": max_bytes}))
        if rep is not None and rep["bytes"] <= max_bytes:
            scored.append((file_cv_mse(cand, rep), cand, rep))
        if len(scored) >= TRIES:
            break
    knee = choose(cands)[0]  # the default's model: a budget it fits is never spent worse
    if quant is None and knee in fits and knee.label() not in {t["label"] for t in trials.tried}:
        rep = trials.run(knee, max_bytes=max_bytes)
        if rep is not None and rep["bytes"] <= max_bytes:
            scored.append((file_cv_mse(knee, rep), knee, rep))
    if not scored:
        errors = [t for t in trials.tried if "error" in t]
        why = errors[-1]["error"] if errors else "no candidate fits"
        why = why.removeprefix(f"max_bytes {max_bytes}: ")
        raise BtfError(f"max_bytes {max_bytes}: impossible; {why}")
    scored.sort(key=lambda t: t[0])
    _, chosen, report = scored[0]
    runner = scored[1][1] if len(scored) > 1 else None
    rule = f"max-bytes {max_bytes}: the best CV estimate at that size"
    return Pick(chosen, runner, report, _budget_note(report, max_bytes, quant), rule)


def _budget_note(report: dict[str, Any], max_bytes: int, quant: str | None) -> str | None:
    """Why a budget file uses less than 95 % of ``max_bytes`` (None when it does not)."""
    if report["bytes"] / max_bytes >= 0.95:
        return None
    lossless = (report.get("coding") or {}).get("lossless") or []
    if quant is not None:
        return f"quant {quant}: the planes' size is fixed by the model"
    if len(lossless) == report["num_coeffs"] or (
        report["psnr_db"] is None
        or report["psnr_db"] >= (report["psnr_unquantised_db"] or math.inf) - 0.01
    ):
        return "the file is the unquantised model (within 0.01 dB): more bytes cannot help"
    return "the allocation cannot spend more (finest levels reached)"


def meet_target(
    cands: list[Candidate], trials: _Trials, target_psnr: float, cv: bool, quiet
) -> Pick:
    """``--target-psnr``: the smallest of up to :data:`TRIES` :func:`reaching` files that
    meets the target (fitted lights; ``cv``: the file's CV estimate) and whose CV estimate,
    coding included, stays within :data:`TARGET_MARGIN_DB` of the best model's (a cap on
    the coding MSE, :func:`coding_room`; quantised planes, whose error is fixed, are
    encoded as they are and judged)."""
    floor = max(_key(c) for c in cands) - TARGET_MARGIN_DB
    met = []
    order = reaching(cands, target_psnr, cv=cv, slack=0.05)[:TRIES]
    quantised = trials.base.quant is not None  # its planes' error is what it is
    for cand in progress(order, desc="encode trials", quiet=quiet):
        # the coding may not take the file's CV estimate below the floor (cv: the target);
        # a cap on the coding MSE, met against the whole image's unquantised error
        room = coding_room(cand, max(target_psnr, floor) if cv else floor)
        if not room:  # None or 0: the model alone is at or below the floor
            continue
        goal = {"target_psnr": None if cv else target_psnr, "extra": {"coding_mse": room}}
        rep = trials.run(cand, **({} if quantised else goal))
        if rep is None or (quantised and file_cv_mse(cand, rep) > _mse(floor)):
            continue
        if cv:
            reached = file_cv_mse(cand, rep) <= _mse(target_psnr)
        else:
            reached = _key_report(rep) >= target_psnr
        if reached:
            met.append((rep["bytes"], cand, rep))
            if len(met) >= 2:
                break
    if not met:
        raise BtfError(
            f"target_psnr {target_psnr:g}: impossible; no candidate reached it on a "
            f"real encode (tried {', '.join(t['label'] for t in trials.tried)})"
        )
    met.sort(key=lambda t: t[0])
    rule = (
        f"target-psnr {target_psnr:g}{' (cv)' if cv else ''}: the smallest file meeting it "
        f"whose CV estimate is within {TARGET_MARGIN_DB:g} dB of the best model's"
    )
    return Pick(met[0][1], met[1][1] if len(met) > 1 else None, met[0][2], rule=rule)


def encode_auto(
    data,
    path: str | Path,
    settings=None,
    *,
    folds: int = 5,
    texels: int = SAMPLE_TEXELS,
    families: list | None = None,
    colors: list | None = None,
    scored: tuple[list[Candidate], dict[str, Any]] | None = None,
    quiet: bool | None = None,
    **fields: Any,
) -> dict[str, Any]:
    """Choose by cross-validation and encode; the report gains ``"auto"``.

    ``settings`` (an :class:`~btfcompress.settings.EncodeSettings`; ``fields`` change it;
    without settings, ``quant`` defaults to ``"u8"``): its ``target_psnr``, ``cv`` and
    ``max_bytes`` are met here, the rest is passed to every candidate's encode.

    The rule (docs/auto.md): candidates are ranked by their cross-validated
    estimate at the bytes each takes.

    * no target (:func:`default_point`): :func:`choose`'s model; its coding may cost
      ``coding_loss`` dB on the CV estimate (not on the fitted lights): the fitted-light
      loss this takes is ``auto.coding_loss_fitted_db``;
    * ``max_bytes`` (:func:`meet_budget`): up to :data:`TRIES` candidates of the
      :func:`frontier` whose model fits are encoded to spend ``max_bytes``; the one of
      best CV estimate (:func:`file_cv_mse`) is kept. ``auto.budget_used`` is bytes /
      ``max_bytes``; ``auto.budget_note`` says why when below 0.95;
    * ``target_psnr`` (:func:`meet_target`): the :func:`reaching` candidates (fewest
      coefficients first), up to :data:`TRIES` of them encoded to meet it (fitted lights;
      ``cv``: the file's CV estimate) without their file's CV estimate falling more than
      :data:`TARGET_MARGIN_DB` below the best model's; the smallest file is kept.

    ``report["encode_seconds"]`` is the whole call; ``auto.search_seconds`` the
    cross-validation.
    """
    from .. import codec
    from ..settings import EncodeSettings

    t0 = time.perf_counter()
    if settings is None:
        fields.setdefault("quant", "u8")
    s = (settings or EncodeSettings()).replace(**fields).validate()
    source = codec.as_source(data)
    path = Path(path)
    targeted = s.target_psnr is not None or s.max_bytes is not None
    driven = [*DATA_DRIVEN, *(TARGET_DATA_DRIVEN if targeted else [])]
    cands, info = scored or cross_validate(
        source, folds=folds, texels=texels, domain=s.domain, quant=s.quant,
        families=families, colors=colors, data_driven=driven, quiet=quiet,
    )  # fmt: skip
    search_seconds = time.perf_counter() - t0
    base = s.replace(target_psnr=None, cv=False, max_bytes=None)
    with tempfile.TemporaryDirectory(dir=str(path.parent) or ".") as tmp:
        trials = _Trials(source, base, Path(tmp), quiet)
        shape = (source.num_lights, source.channels)
        pick = pick_and_write(cands, trials, path, s.max_bytes, s.target_psnr, s.cv, s.quant,
                              shape, quiet)  # fmt: skip
    return finish_report(pick, path, trials.tried, info, search_seconds, t0, s.max_bytes)


def pick_and_write(cands, trials, path, max_bytes, target, cv, quant, shape, quiet) -> Pick:
    """The mode's pick (:func:`meet_budget`, :func:`meet_target` or :func:`default_point`)
    among ``trials``' encodes, its file written to ``path`` atomically."""
    from ..infra.atomic import atomic_file

    if max_bytes is not None:
        pick = meet_budget(cands, trials, max_bytes, quant, shape, quiet)
    elif target is not None:
        pick = meet_target(cands, trials, target, cv, quiet)
    else:
        pick = default_point(cands, trials)
    best_file = pick.report.pop("_file")
    with atomic_file(path) as out:
        out.write_bytes(best_file.read_bytes())
    return pick


def finish_report(pick: Pick, path, tried, info, search_seconds, t0, max_bytes) -> dict:
    """The picked file's report with its path, the whole call's ``encode_seconds`` (from
    ``t0``) and the ``"auto"`` entry (:func:`auto_report`; a budget's use and note)."""
    report = pick.report
    report["path"] = str(path)
    report["encode_seconds"] = time.perf_counter() - t0
    report["auto"] = auto_report(pick, tried, info, search_seconds)
    if max_bytes is not None:
        report["auto"]["budget_used"] = report["bytes"] / max_bytes
        report["auto"]["budget_note"] = pick.note
    return report


def auto_report(pick: Pick, tried: list, info: dict, search_seconds: float) -> dict[str, Any]:
    """The report's ``"auto"`` entry: the choice, both estimates of the file, the trials."""
    from ..core.protocol import psnr_from_mse

    rep, chosen = pick.report, pick.chosen
    return {
        "choice": chosen.to_dict(),
        "cv_psnr_db": chosen.cv_psnr_db,
        "file_cv_estimate_db": psnr_from_mse(file_cv_mse(chosen, rep)),
        "fit_psnr_estimate_db": chosen.fit_psnr_db,
        "coding_loss_fitted_db": rep.get("coding_loss_db"),
        "coding_loss_cv_db": _loss_db(chosen.cv_psnr_db, psnr_from_mse(file_cv_mse(chosen, rep))),
        "runner_up": None if pick.runner is None else pick.runner.to_dict(),
        "rule": pick.rule,
        "encodes": len(tried),
        "tried": tried,
        **info,
        "search_seconds": search_seconds,
        "seconds": search_seconds,
    }


def _loss_db(before: float | None, after: float | None) -> float | None:
    if before is None or after is None:
        return None
    return before - after


def _key_report(rep: dict[str, Any]) -> float:
    v = rep.get("psnr_db")
    return math.inf if v is None else v  # None: a lossless file
