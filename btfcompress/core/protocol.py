"""The measurement protocol, each convention defined once.

* **Held-out protocol** (:func:`light_folds`, :data:`DEFAULT_HOLDOUT`):
  stratified K-fold cross-validation over the lights (:func:`stratified_folds`):
  lights sorted by elevation are cut into strata of K; inside a stratum they
  are sorted by azimuth and dealt to the folds in a rotating order (stratum
  ``s`` gives its ``j``-th light to fold ``(j + s) mod K``), so **every light
  is held out exactly once** and every fold spans the dome. Deterministic.
  Scores over folds (:func:`summarize_folds`): the pooled held-out PSNR, the
  mean and the worst fold, and a flag when held-out beats fitted.
  A holdout specification is ``{"scheme": "stratified", "folds": 5}`` (the
  default) or ``{"scheme": "index", "every": 5, "offset": 2}``; ``{"every":
  5, "offset": 2}`` alone means the latter, ``None`` no held-out lights.
* **The old fixed split** (:func:`heldout_indices`), kept to compare with
  published numbers: the lights with ``index % HELDOUT_EVERY ==
  HELDOUT_OFFSET`` (every fifth, from the third) are held out. It can be
  biased: on RealRTI item3 it holds out only lights between 21 and 56
  degrees of elevation of a 6-82 degree dome
  (``python -m eval.folds ../shared/data/realrti/item3``).
* **Stored scale** (:func:`stored_scale`): values are compared on the source's
  own stored scale: sRGB-encoded for sRGB sources, as is for linear ones, then,
  for integer sources (8 or 16 bits), clipped to ``[0, 1]`` as any viewer or
  image file would. Float sources are not clipped.
* **PSNR** (:func:`psnr_from_mse`): ``10 log10(1 / MSE)``, peak 1.0, the MSE
  over every light, texel and channel on the stored scale; None when exact.
* **Raw bytes** (:func:`raw_bytes`): lights x texels x channels x bytes per
  stored sample (:data:`BYTES_PER_SAMPLE`), the input's own size.
* **Ratio** (:func:`compression_ratio`): raw bytes / file bytes.

>>> heldout_indices(7)
([0, 1, 3, 4, 5, 6], [2])
>>> round(psnr_from_mse(0.01), 6), raw_bytes(10, 4, 4, 3, bit_depth=8), compression_ratio(480, 48)
(20.0, 480, 10.0)
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import TYPE_CHECKING, Any

from ..infra.errors import BtfError

if TYPE_CHECKING:  # torch is imported where values are handled, not for the sizes
    import torch

__all__ = [
    "BYTES_PER_SAMPLE",
    "DEFAULT_HOLDOUT",
    "describe_holdout",
    "index_folds",
    "light_folds",
    "normalize_holdout",
    "split_btf",
    "stratified_folds",
    "summarize_folds",
    "HELDOUT_EVERY",
    "HELDOUT_OFFSET",
    "compression_ratio",
    "heldout_indices",
    "psnr_from_mse",
    "raw_bytes",
    "stored_scale",
]

#: Bytes per stored sample by bit depth (32 = float32, 16 = uint16 or half).
BYTES_PER_SAMPLE = {8: 1, 16: 2, 32: 4}
#: The default held-out split: index % HELDOUT_EVERY == HELDOUT_OFFSET.
HELDOUT_EVERY = 5
HELDOUT_OFFSET = 2


def heldout_indices(
    num_lights: int, *, every: int = HELDOUT_EVERY, offset: int = HELDOUT_OFFSET
) -> tuple[list[int], list[int]]:
    """Light indices ``(fitted, held_out)``, holding out ``index % every == offset``."""
    if every < 2 or not 0 <= offset < every:
        raise BtfError(
            f"held-out split: expected every >= 2 and 0 <= offset < every, "
            f"got every={every}, offset={offset}"
        )
    held = [i for i in range(num_lights) if i % every == offset]
    return [i for i in range(num_lights) if i % every != offset], held


def stored_scale(values: torch.Tensor, *, color_space: str, bit_depth: int) -> torch.Tensor:
    """Linear ``values`` mapped to the source's stored scale (clipped for integer sources)."""
    from .color import linear_to_srgb

    out = linear_to_srgb(values) if color_space == "srgb" else values
    if bit_depth in (8, 16):
        out = out.clamp(0.0, 1.0)
    return out


def psnr_from_mse(value: float) -> float | None:
    """``10 log10(1 / mse)``; None for a perfect match (infinite PSNR, not JSON)."""
    return 10.0 * math.log10(1.0 / value) if value > 0 else None


def raw_bytes(num_lights: int, height: int, width: int, channels: int, *, bit_depth: int) -> int:
    """The input's own raw size: lights x texels x channels x bytes per stored sample."""
    if bit_depth not in BYTES_PER_SAMPLE:
        raise BtfError(f"bit_depth: expected 8, 16 or 32, got {bit_depth!r}")
    return num_lights * height * width * channels * BYTES_PER_SAMPLE[bit_depth]


def compression_ratio(raw: int, size: int) -> float:
    """Raw bytes over stored bytes."""
    return raw / size


# --------------------------------------------------------------------------- held-out folds

#: The project's default held-out protocol.
DEFAULT_HOLDOUT: dict[str, Any] = {"scheme": "stratified", "folds": 5}

Fold = tuple[list[int], list[int]]


def _angles(dirs) -> tuple[Any, Any]:
    """Elevation (degrees) and azimuth of ``dirs`` ``(N, 3)`` (a tensor or an array), in
    NumPy: both engines fold the lights alike."""
    import numpy as np

    d = np.asarray(dirs, dtype=np.float64)
    if d.ndim != 2 or d.shape[1] != 3:
        raise BtfError(f"light directions: expected shape (N, 3), got {tuple(d.shape)}")
    x, y, z = d[:, 0], d[:, 1], d[:, 2]
    return 90.0 - np.rad2deg(np.arctan2(np.hypot(x, y), z)), np.arctan2(y, x)


def stratified_folds(dirs: torch.Tensor, k: int = 5) -> list[Fold]:
    """K folds over lights, stratified by elevation then azimuth; each light held out once.

    Parameters
    ----------
    dirs : (L, 3) torch.Tensor or ndarray
        Light directions.
    k : int
        Number of folds, ``2 <= k <= L``.

    Returns
    -------
    folds : list of (fitted, held_out) index lists
        Sorted indices; the held-out lists partition ``range(L)``.

    >>> from btfcompress.core.directions import fibonacci_hemisphere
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
    return [heldout_indices(num_lights, every=every, offset=offset)]


def normalize_holdout(spec: dict[str, Any] | None) -> dict[str, Any] | None:
    """A holdout specification in its full form (see the module docstring).

    >>> normalize_holdout({"every": 5, "offset": 2})
    {'scheme': 'index', 'every': 5, 'offset': 2}
    >>> normalize_holdout({"folds": 3})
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


def light_folds(dirs: torch.Tensor, spec: dict[str, Any] | None = None) -> list[Fold]:
    """The folds of a holdout specification (default :data:`DEFAULT_HOLDOUT`) for ``dirs``."""
    s = normalize_holdout(DEFAULT_HOLDOUT if spec is None else spec)
    if s["scheme"] == "index":
        return index_folds(len(dirs), every=s["every"], offset=s["offset"])
    return stratified_folds(dirs, s["folds"])


def split_btf(btf, spec: dict[str, Any] | None = None) -> list[tuple[Any, Any]]:
    """``[(fitted BTF, held-out BTF), ...]``, one pair per fold; ``metadata["light_indices"]``."""
    out = []
    for fit_idx, held_idx in light_folds(btf.light_dirs, spec):
        fitted, held = btf.select_lights(fit_idx), btf.select_lights(held_idx)
        fitted.metadata = {**btf.metadata, "light_indices": fit_idx}
        held.metadata = {**btf.metadata, "light_indices": held_idx}
        out.append((fitted, held))
    return out


def describe_holdout(spec: dict[str, Any] | None) -> str:
    """One sentence saying which lights are held out.

    >>> describe_holdout({"every": 5, "offset": 2})
    'Every 5th light (index % 5 == 2) is held out'
    """
    s = normalize_holdout(spec)
    if s is None:
        return "Every light is fitted"
    if s["scheme"] == "index":
        return f"Every {s['every']}th light (index % {s['every']} == {s['offset']}) is held out"
    return (
        f"Stratified {s['folds']}-fold cross-validation over the lights (by elevation, then "
        "azimuth): every light is held out once"
    )


def summarize_folds(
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

    >>> s = summarize_folds([0.001, 0.001], [0.002, 0.0005], [10, 10])
    >>> round(s["heldout_psnr_db"], 2), round(s["heldout_psnr_worst_db"], 2)
    (29.03, 26.99)
    >>> s["heldout_beats_fitted"]
    [1]
    """
    if not (len(fitted_mse) == len(heldout_mse) == len(heldout_counts)) or not heldout_mse:
        raise BtfError("fold scores: expected one fitted and one held-out MSE per fold")
    fc = list(fitted_counts) if fitted_counts is not None else [1] * len(fitted_mse)
    held_db = [psnr_from_mse(m) for m in heldout_mse]
    fit_db = [psnr_from_mse(m) for m in fitted_mse]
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
        "heldout_psnr_db": psnr_from_mse(pooled),
        "heldout_psnr_mean_db": sum(finite) / len(finite) if finite else None,
        "heldout_psnr_worst_db": min(finite) if finite else None,
        "heldout_psnr_fold_db": held_db,
        "fitted_psnr_db": psnr_from_mse(pooled_fit),
        "fitted_psnr_fold_db": fit_db,
        "heldout_beats_fitted": beats,
    }
