"""The held-out protocol: which lights are fitted and which are held out for scoring.

Two schemes, each a list of folds ``(fitted_indices, heldout_indices)``:

* ``"stratified"`` (the default): K-fold cross-validation over the lights,
  stratified by elevation and azimuth, so that **every light is held out
  exactly once** and every fold spans the dome. Lights are sorted by
  elevation and cut into consecutive strata of ``K`` lights (the last one may
  be shorter); inside a stratum the lights are sorted by azimuth and dealt to
  the folds in a rotating order (stratum ``s`` gives its ``j``-th light by
  azimuth to fold ``(j + s) mod K``). Each fold thus holds one light of every
  elevation band, and its azimuths rotate from band to band. Deterministic:
  no random numbers.
* ``"index"``: the old fixed split, one fold holding out ``index % every ==
  offset`` (``every = 5, offset = 2`` as in published numbers). On RealRTI
  item3 it holds out only lights between 21 and 56 degrees of elevation of a
  6-82 degree dome (``python -m eval.folds ../shared/data/realrti/item3``).

A **holdout specification** is a dict: ``{"scheme": "stratified", "folds": 5}``
or ``{"scheme": "index", "every": 5, "offset": 2}``; the old form
``{"every": 5, "offset": 2}`` (no ``scheme``) means ``"index"``. ``None``
means no held-out lights.

Scores over folds (:func:`summarize`): the pooled held-out PSNR (every light's
error once, each from the fit that did not see it), the mean and the worst
fold, and a flag when a fit scores *better* on held-out lights than on the
ones it was fitted to, which a representative split should not do.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import torch

from .errors import BtfError

__all__ = [
    "DEFAULT_HOLDOUT",
    "describe",
    "folds",
    "index_folds",
    "normalize_spec",
    "split_btf",
    "stratified_folds",
    "summarize",
]

#: The project's default held-out protocol.
DEFAULT_HOLDOUT: dict[str, Any] = {"scheme": "stratified", "folds": 5}

Fold = tuple[list[int], list[int]]


def _angles(dirs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    from .directions import dirs_to_angles, elevation_deg

    d = torch.as_tensor(dirs, dtype=torch.float64)
    if d.ndim != 2 or d.shape[1] != 3:
        raise BtfError(f"light directions: expected shape (N, 3), got {tuple(d.shape)}")
    _, phi = dirs_to_angles(d)
    return elevation_deg(d), phi


def stratified_folds(dirs: torch.Tensor, k: int = 5) -> list[Fold]:
    """K folds over lights, stratified by elevation then azimuth; each light held out once.

    Parameters
    ----------
    dirs : (L, 3) torch.Tensor
        Light directions.
    k : int
        Number of folds, ``2 <= k <= L``.

    Returns
    -------
    folds : list of (fitted, held_out) index lists
        Sorted indices; the held-out lists partition ``range(L)``.

    >>> from btfcompress.directions import fibonacci_hemisphere
    >>> f = stratified_folds(fibonacci_hemisphere(12), k=4)
    >>> sorted(i for _, held in f for i in held) == list(range(12)), [len(h) for _, h in f]
    (True, [3, 3, 3, 3])
    """
    elev, phi = _angles(dirs)
    n = elev.shape[0]
    if not isinstance(k, int) or isinstance(k, bool) or not 2 <= k <= n:
        raise BtfError(f"held-out folds: expected an integer 2 <= folds <= {n} lights, got {k!r}")
    # stable, deterministic order: elevation, ties by azimuth then index
    order = sorted(range(n), key=lambda i: (float(elev[i]), float(phi[i]), i))
    held: list[list[int]] = [[] for _ in range(k)]
    for s, start in enumerate(range(0, n, k)):
        stratum = sorted(order[start : start + k], key=lambda i: (float(phi[i]), i))
        for j, i in enumerate(stratum):
            held[(j + s) % k].append(i)
    out = []
    for h in held:
        hs = set(h)
        out.append(([i for i in range(n) if i not in hs], sorted(h)))
    return out


def index_folds(num_lights: int, *, every: int = 5, offset: int = 2) -> list[Fold]:
    """The old fixed split as one fold: ``index % every == offset`` held out.

    >>> index_folds(7)
    [([0, 1, 3, 4, 5, 6], [2])]
    """
    from .btf import heldout_indices

    return [heldout_indices(num_lights, every=every, offset=offset)]


def normalize_spec(spec: dict[str, Any] | None) -> dict[str, Any] | None:
    """A holdout specification in its full form (see the module docstring).

    >>> normalize_spec({"every": 5, "offset": 2})
    {'scheme': 'index', 'every': 5, 'offset': 2}
    >>> normalize_spec({"folds": 3})
    {'scheme': 'stratified', 'folds': 3}
    """
    if spec is None:
        return None
    if not isinstance(spec, dict):
        raise BtfError(f"holdout: expected a dict or null, got {spec!r}")
    scheme = spec.get("scheme", "index" if "every" in spec else "stratified")
    if scheme == "index":
        return {
            "scheme": "index",
            "every": int(spec.get("every", 5)),
            "offset": int(spec.get("offset", 2)),
        }
    if scheme == "stratified":
        return {"scheme": "stratified", "folds": int(spec.get("folds", DEFAULT_HOLDOUT["folds"]))}
    raise BtfError(f"holdout scheme {scheme!r}: expected 'stratified' or 'index'")


def folds(dirs: torch.Tensor, spec: dict[str, Any] | None = None) -> list[Fold]:
    """The folds of a holdout specification (default :data:`DEFAULT_HOLDOUT`) for ``dirs``."""
    s = normalize_spec(DEFAULT_HOLDOUT if spec is None else spec)
    if s["scheme"] == "index":
        return index_folds(
            int(torch.as_tensor(dirs).shape[0]), every=s["every"], offset=s["offset"]
        )
    return stratified_folds(dirs, s["folds"])


def split_btf(btf, spec: dict[str, Any] | None = None) -> list[tuple[Any, Any]]:
    """``[(fitted BTF, held-out BTF), ...]``, one pair per fold; ``metadata["light_indices"]``."""
    out = []
    for fit_idx, held_idx in folds(btf.light_dirs, spec):
        fitted, held = btf.select_lights(fit_idx), btf.select_lights(held_idx)
        fitted.metadata = {**btf.metadata, "light_indices": fit_idx}
        held.metadata = {**btf.metadata, "light_indices": held_idx}
        out.append((fitted, held))
    return out


def describe(spec: dict[str, Any] | None) -> str:
    """One sentence saying which lights are held out.

    >>> describe({"every": 5, "offset": 2})
    'Every 5th light (index % 5 == 2) is held out'
    """
    s = normalize_spec(spec)
    if s is None:
        return "Every light is fitted"
    if s["scheme"] == "index":
        return f"Every {s['every']}th light (index % {s['every']} == {s['offset']}) is held out"
    return (
        f"Stratified {s['folds']}-fold cross-validation over the lights (by elevation, then "
        "azimuth): every light is held out once"
    )


def _psnr(mse: float) -> float | None:
    from .metrics import psnr_from_mse

    return psnr_from_mse(mse)


def summarize(
    fitted_mse: Sequence[float],
    heldout_mse: Sequence[float],
    heldout_counts: Sequence[int],
    *,
    fitted_counts: Sequence[int] | None = None,
) -> dict[str, Any]:
    """Scores over folds, from each fold's mean squared errors (stored scale, peak 1).

    Returns
    -------
    dict
        ``heldout_psnr_db`` (pooled: the MSE of every held-out sample once),
        ``heldout_psnr_mean_db`` and ``heldout_psnr_worst_db`` over folds,
        ``fitted_psnr_db`` (pooled over folds), ``folds``, and
        ``heldout_beats_fitted`` (list of fold numbers whose held-out PSNR is
        above their fitted PSNR).

    >>> s = summarize([0.001, 0.001], [0.002, 0.0005], [10, 10])
    >>> round(s["heldout_psnr_db"], 2), round(s["heldout_psnr_worst_db"], 2)
    (29.03, 26.99)
    >>> s["heldout_beats_fitted"]
    [1]
    """
    if not (len(fitted_mse) == len(heldout_mse) == len(heldout_counts)) or not heldout_mse:
        raise BtfError("fold scores: expected one fitted and one held-out MSE per fold")
    fc = list(fitted_counts) if fitted_counts is not None else [1] * len(fitted_mse)
    held_db = [_psnr(m) for m in heldout_mse]
    fit_db = [_psnr(m) for m in fitted_mse]
    pooled = sum(m * c for m, c in zip(heldout_mse, heldout_counts)) / max(sum(heldout_counts), 1)
    pooled_fit = sum(m * c for m, c in zip(fitted_mse, fc)) / max(sum(fc), 1)
    finite = [d for d in held_db if d is not None and math.isfinite(d)]
    beats = [
        i
        for i, (h, f) in enumerate(zip(held_db, fit_db))
        if h is not None and f is not None and h > f
    ]
    return {
        "folds": len(heldout_mse),
        "heldout_psnr_db": _psnr(pooled),
        "heldout_psnr_mean_db": sum(finite) / len(finite) if finite else None,
        "heldout_psnr_worst_db": min(finite) if finite else None,
        "heldout_psnr_fold_db": held_db,
        "fitted_psnr_db": _psnr(pooled_fit),
        "fitted_psnr_fold_db": fit_db,
        "heldout_beats_fitted": beats,
    }
