"""Per-texel orders: texel groups keep their own number of coefficients.

A flat patch needs one term, a crevice dozens. The stored planes of a nested
light model are orthonormal over the captured lights (:mod:`btfcompress.codec.planes`:
``z = R c`` from the QR of the design matrix, or PCA scores), and plane ``p``
carries coefficient index ``rank_p`` of its channel. Because ``R`` is upper
triangular, keeping the planes of rank ``< k`` of a texel and zeroing the rest
gives, after ``c = R^-1 z``, exactly the least-squares fit of the first ``k``
basis functions to that texel (the colour mix acts across channels at one rank,
so it commutes with the cut). Zeroing a plane costs ``|z_p|^2`` summed over the
lights, nothing else.

**Groups.** The image is cut into ``block x block`` texel blocks (default
:data:`BLOCK`, a multiple of JPEG XL's 8 x 8 transform, so a zeroed block is a
constant block for the codec). Each block gets a count ``k_b`` (1 ..
the model's count); the blocks with the same count form a group. The file
stores the counts per group and a ``uint8`` label per block (the tensor
``coding/texel_groups``, zstd), in the header's ``coefficients.texel_groups``
(header version 3)::

    {"block": 16, "counts": [k_0, k_1, ...], "planes": [K_c per channel block],
     "shape": [blocks down, blocks across]}

(``planes``: the stored planes are channel blocks of ``K_c`` ranks ``0 .. K_c - 1``.)

The decoder zeroes, in each block, the decoded stored planes whose rank is at
least the block's count, then undoes the rotation: the file alone decodes.

**Choice** (:func:`choose`), with the Lagrange multiplier ``lambda`` of the plane
allocation (the same ``D + lambda R``): per block and count ``k``, the cost is
``sum over kept planes (coding error + lambda * rate) + sum over cut planes
(their energy)``. The rate of a plane at its allocated level is spread over the
blocks in proportion to ``n_b log2(1 + var_b / D) + log2(1 + mean_b^2 / D)``
(``D`` the plane's measured coding MSE), a high-rate model calibrated so the
blocks add up to the plane's measured bytes. The encoder then measures and
allocates the cut planes again, so bytes and PSNR of the file are measured,
not modelled.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from ...infra.errors import BtfError
from .allocate import allocate, rd_frontier
from .arrays import as_array, like
from .coder import plan_coding
from .measure import DROP

__all__ = ["BLOCK", "MODES", "TexelOrders", "choose", "plane_ranks"]

#: Side of a texel block (texels): 2 x 2 JPEG XL transform blocks.
BLOCK = 16
#: At most this many groups (labels are uint8).
MAX_GROUPS = 255
#: ``encode --texel-orders`` values: ``auto`` keeps the cuts only when they are predicted
#: to save bytes; ``always`` keeps the best trial even then (to measure the technique).
MODES = ("off", "auto", "always")
#: Name of the label map in the container.
TENSOR = "coding/texel_groups"


@dataclass
class TexelOrders:
    """Coefficient counts per texel group and the group label of every block.

    ``ranks[p]``: coefficient index of stored plane ``p`` in its channel;
    ``labels`` ``(ceil(H / block), ceil(W / block))`` uint8.

    >>> t = TexelOrders(2, [1, 2], [0, 1], np.array([[0, 1]], np.uint8))
    >>> z = np.ones((2, 2, 4), np.float32)
    >>> t.apply(z, 0)[1].tolist()  # plane of rank 1: cut in the left block (count 1)
    [[0.0, 0.0, 1.0, 1.0], [0.0, 0.0, 1.0, 1.0]]
    """

    block: int
    counts: list[int]
    ranks: list[int]
    labels: np.ndarray
    #: The value of a cut plane (``(P,)``; None: 0, the cut is the order-``k`` fit). In a
    #: file it is the plane's mean, the coding's ``fill`` (as a dropped plane's).
    fill: np.ndarray | None = None

    def count_map(self, y0: int, y1: int, width: int) -> np.ndarray:
        """The count of every texel of rows ``[y0, y1)``, ``(y1 - y0, width)`` int."""
        by = np.arange(y0, y1) // self.block
        bx = np.arange(width) // self.block
        return np.asarray(self.counts, np.int64)[self.labels[by][:, bx]]

    def apply(self, stored: Any, y0: int) -> Any:
        """Set, in place, the stored planes ``(P, h, W)`` (an array or a tensor) of rows from
        ``y0`` beyond each texel's count to :attr:`fill` (0 by default); returns ``stored``."""
        x = as_array(stored)
        p, h, w = x.shape
        counts = self.count_map(y0, y0 + h, w)
        for i, r in enumerate(self.ranks):
            if r >= 0:
                value = 0.0 if self.fill is None else float(self.fill[i])
                x[i][counts <= r] = value
        return stored

    def flatten(self, stored: Any, y0: int) -> Any:
        """The encoder's side of :meth:`apply`: cut texels take their block's mean.

        The decoder overwrites them, so what they hold is free; a constant per block
        is what an image codec codes cheapest (no AC, a smooth DC field), cheaper
        than a jump to :attr:`fill`. Returns a new array (a tensor for a tensor).
        """
        src = as_array(stored)
        p, h, w = src.shape
        by = (np.arange(y0, y0 + h) // self.block) - y0 // self.block
        bx = np.arange(w) // self.block
        nbx = int(bx[-1]) + 1
        idx = (by[:, None] * nbx + bx[None, :]).ravel()
        n = np.maximum(np.bincount(idx), 1)
        counts = self.count_map(y0, y0 + h, w).ravel()
        x = src.astype(np.float64).reshape(p, -1)
        for i, r in enumerate(self.ranks):
            cut = counts <= r
            if r >= 0 and cut.any():
                mean = np.bincount(idx, weights=x[i], minlength=n.size) / n
                x[i][cut] = mean[idx[cut]]
        return like(x.reshape(p, h, w).astype(src.dtype), stored)

    def fractions(self) -> list[float]:
        """Fraction of the blocks in each group (edge blocks count as whole)."""
        n = np.bincount(self.labels.ravel(), minlength=len(self.counts))
        return [float(v) / max(1, self.labels.size) for v in n]

    def mean_count(self, height: int, width: int) -> float:
        """Coefficients kept per texel and channel, on average."""
        return float(self.count_map(0, height, width).mean())

    def to_meta(self) -> dict[str, Any]:
        return {
            "block": self.block,
            "counts": [int(k) for k in self.counts],
            "planes": _runs(self.ranks),
            "shape": [int(s) for s in self.labels.shape],
        }

    @classmethod
    def from_meta(cls, meta: Any, labels: np.ndarray, where: str) -> TexelOrders:
        """Rebuild from :meth:`to_meta` and the stored labels; one-line error if they disagree."""
        check_meta(meta, where)
        labels = np.asarray(labels)
        shape = tuple(meta["shape"])
        if labels.dtype != np.uint8 or labels.shape != shape:
            raise BtfError(
                f"{where}: texel group map is {labels.dtype} {labels.shape}; expected uint8 {shape}"
            )
        if labels.size and int(labels.max()) >= len(meta["counts"]):
            raise BtfError(
                f"{where}: texel group map has label {int(labels.max())}; "
                f"the header lists {len(meta['counts'])} groups"
            )
        ranks = [r for k in meta["planes"] for r in range(k)]
        return cls(int(meta["block"]), list(meta["counts"]), ranks, labels)


def _is_int(v: Any, low: int, high: int) -> bool:
    return isinstance(v, int) and not isinstance(v, bool) and low <= v <= high


def check_meta(
    meta: Any,
    where: str,
    *,
    planes: int | None = None,
    height: int | None = None,
    width: int | None = None,
) -> None:
    """Raise :class:`BtfError` unless ``meta`` is a sane ``texel_groups`` header entry.

    >>> check_meta({"block": 16, "counts": [1], "planes": [1], "shape": [1, 1]}, "f")
    >>> check_meta([1], "f")
    Traceback (most recent call last):
    ...
    btfcompress.infra.errors.BtfError: f: header texel_groups: expected an object, got list
    """
    at = f"{where}: header texel_groups"
    if not isinstance(meta, dict):
        raise BtfError(f"{at}: expected an object, got {type(meta).__name__}")
    block = meta.get("block")
    if not _is_int(block, 1, 2**16):
        raise BtfError(f"{at}.block: expected an integer in [1, 65536], got {block!r}"[:200])
    runs = meta.get("planes")
    if not (isinstance(runs, list) and runs and all(_is_int(k, 1, 2**16) for k in runs)):
        raise BtfError(f"{at}.planes: expected a list of plane counts >= 1, got {runs!r}"[:200])
    if planes is not None and sum(runs) != planes:
        raise BtfError(f"{at}.planes: {sum(runs)} planes in all; the file stores {planes}")
    top = max(runs)
    counts = meta.get("counts")
    if not isinstance(counts, list) or not 1 <= len(counts) <= MAX_GROUPS:
        raise BtfError(f"{at}.counts: expected 1..{MAX_GROUPS} group counts")
    if not all(_is_int(k, 1, max(1, top)) for k in counts):
        raise BtfError(
            f"{at}.counts: expected integers in [1, {max(1, top)}], got {counts!r}"[:200]
        )
    shape = meta.get("shape")
    if not (
        isinstance(shape, list) and len(shape) == 2 and all(_is_int(s, 1, 2**32) for s in shape)
    ):
        raise BtfError(f"{at}.shape: expected [blocks down, blocks across], got {shape!r}"[:200])
    if height is not None and width is not None:
        want = [-(-height // block), -(-width // block)]
        if shape != want:
            raise BtfError(
                f"{at}.shape: {shape} blocks of {block} for {height} x {width}; expected {want}"
            )


def _runs(ranks: list[int]) -> list[int]:
    """``[0, 1, 2, 0, 1, 2]`` -> ``[3, 3]`` (channel blocks of consecutive ranks).

    >>> _runs([0, 1, 2, 0, 1])
    [3, 2]
    """
    out: list[int] = []
    for r in ranks:
        if r == 0:
            out.append(1)
        elif out and r == out[-1]:
            out[-1] += 1
        else:
            raise ValueError(f"plane ranks {ranks}: expected channel blocks 0 .. K - 1")
    return out


def plane_ranks(model: Any) -> list[int]:
    """The coefficient index of every stored plane of ``model``, or a one-line error.

    Nested models only (:attr:`~btfcompress.models.PlaneLayout.ranks`): an analytic
    basis (rotated planes, per-channel counts) or PCA without clusters (scores
    ordered by variance).
    """
    ranks = model.plane_layout().ranks
    if ranks is None:
        raise BtfError(
            f"texel_orders=auto: needs a nested light model (an analytic basis or PCA "
            f"without clusters), not {model.kind or type(model).__name__}"
        )
    return list(ranks)


# --------------------------------------------------------------------------- choice


@dataclass
class BlockStats:
    """Per stored plane and block: texel count, sum and sum of squares of the plane."""

    n: np.ndarray  # (B,)
    s1: np.ndarray  # (P, B)
    s2: np.ndarray  # (P, B)
    shape: tuple[int, int]

    @classmethod
    def measure(cls, stored, rows: list[tuple[int, int]], height, width, block) -> BlockStats:
        """From the stored (rotated) planes ``stored(i)`` ``(P, y1 - y0, W)`` of tile ``i``."""
        bh, bw = -(-height // block), -(-width // block)
        n = np.zeros(bh * bw)
        s1 = s2 = None
        bx = np.arange(width) // block
        for i, (y0, y1) in enumerate(rows):
            z = as_array(stored(i)).astype(np.float64)
            p = z.shape[0]
            if s1 is None:
                s1, s2 = np.zeros((p, bh * bw)), np.zeros((p, bh * bw))
            idx = ((np.arange(y0, y1) // block)[:, None] * bw + bx[None, :]).ravel()
            n += np.bincount(idx, minlength=bh * bw)
            flat = z.reshape(p, -1)
            for q in range(p):
                s1[q] += np.bincount(idx, weights=flat[q], minlength=bh * bw)
                s2[q] += np.bincount(idx, weights=flat[q] ** 2, minlength=bh * bw)
        return cls(n, s1, s2, (bh, bw))


def choose(
    stats: BlockStats,
    ranks: list[int],
    gains: np.ndarray,
    plane_bytes: np.ndarray,
    plane_mse: np.ndarray,
    dropped: np.ndarray,
    fill: np.ndarray,
    lam: float,
    block: int,
) -> tuple[TexelOrders, float]:
    """The count per block minimising ``D + lam R`` and the error the cuts add.

    ``plane_bytes[p]``, ``plane_mse[p]`` (per texel, plane units): plane ``p`` at its
    allocated level; ``dropped[p]``: the plane is its mean ``fill[p]`` everywhere.
    Returns the orders and the cut error (mean over texels, gains applied: the
    reconstruction MSE the cuts add on the fitted lights).
    """
    n, s1, s2 = stats.n, stats.s1, stats.s2
    total = float(n.sum())
    ranks_a = np.asarray(ranks)
    top = int(ranks_a.max()) + 1
    safe_n = np.maximum(n, 1)
    mean = s1 / safe_n
    var = np.maximum(s2 / safe_n - mean**2, 0.0)
    d = np.maximum(np.asarray(plane_mse, np.float64), 1e-30)[:, None]
    weight = n * np.log2(1 + var / d)
    share = weight / np.maximum(weight.sum(axis=1, keepdims=True), 1e-300)
    rate = np.asarray(plane_bytes, np.float64)[:, None] * share
    g = np.asarray(gains, np.float64)[:, None] / total
    coded = g * np.minimum(s2, n * d) + lam * rate
    drop_err = g * np.maximum(s2 - 2 * fill[:, None] * s1 + n * fill[:, None] ** 2, 0.0)
    keep = np.where(np.asarray(dropped)[:, None], drop_err, coded)
    cut = drop_err  # a cut plane is its mean fill[p], as a dropped one
    keep_r = np.zeros((top, n.size))
    cut_r = np.zeros((top, n.size))
    for p, r in enumerate(ranks):
        if r >= 0:
            keep_r[r] += keep[p]
            cut_r[r] += cut[p]
    # J(k) = sum_{r < k} keep_r + sum_{r >= k} cut_r, k = 1..top
    kept = np.cumsum(keep_r, axis=0)
    cuts = np.cumsum(cut_r[::-1], axis=0)[::-1]
    j = kept + np.vstack([cuts[1:], np.zeros((1, n.size))])
    k = np.argmin(j, axis=0) + 1
    counts = sorted({int(v) for v in k})
    lookup = {c: i for i, c in enumerate(counts)}
    labels = np.array([lookup[int(v)] for v in k], np.uint8).reshape(stats.shape)
    err = float(sum(cut_r[r][k <= r].sum() for r in range(top)))
    return TexelOrders(block, counts, list(ranks), labels, np.asarray(fill, np.float64)), err


# --------------------------------------------------------------------------- the encoder's step


def map_bytes(orders: TexelOrders) -> int:
    """Bytes the label map takes in the file (zstd, as the container stores it)."""
    import zstandard

    meta = len(json.dumps(orders.to_meta())) + 160  # header entry and tensor entry
    return len(zstandard.ZstdCompressor(level=19).compress(orders.labels.tobytes())) + meta


def _bytes_at(measure, gains, mse: float) -> float:
    """Codestream bytes on the measured R-D frontier at coding MSE ``mse`` (interpolated)."""
    f = rd_frontier(measure, gains, points=240)
    f = f[np.argsort(f[:, 1])]
    return float(
        np.interp(math.log(max(mse, 1e-300)), np.log(np.maximum(f[:, 1], 1e-300)), f[:, 0])
    )


#: Multipliers of the allocation's lambda tried for the cuts (each is measured).
TRIALS = (1.0, 0.4, 0.15)


def plan_with_orders(
    plan,
    tiles,
    rows: list[tuple[int, int]],
    setup,
    model,
    codec,
    *,
    height: int,
    width: int,
    target_mse: float | None,
    max_bytes: float | None,
    block: int = BLOCK,
    progress_fn=None,
    always: bool = False,
) -> tuple[Any, TexelOrders | None, dict[str, Any]]:
    """Cut planes per block on the measured global ``plan``; measure and allocate again.

    ``lambda`` is found as a fixed point on the global plan's measurements: cutting
    adds error, so the remaining planes must meet ``target_mse - cut error`` and
    their allocation's multiplier is the one the cuts are chosen with. The rate
    model is rough (the codec already spends little on quiet blocks), so the cuts
    are also chosen at :data:`TRIALS` times that multiplier; each candidate's cut
    planes are measured (the real codestreams). The candidate kept is the one with
    the fewest codestream bytes (label map included) on its measured R-D frontier
    at the same predicted error (``target_mse``), or the least error within
    ``max_bytes``; the global plan when none wins (unless ``always``). Returns
    ``(plan, orders or None, report)``.
    """
    ranks = plane_ranks(model)
    alloc, measure = plan.allocation, plan.measure
    if alloc.lam is None:
        raise BtfError("texel_orders=auto: needs a lossy coding (not lossless=...)")
    stats = BlockStats.measure(plan._stored, rows, height, width, block)
    fill = plan.coder.fill

    def cut(lam: float, a) -> tuple[TexelOrders, float]:
        lv = a.levels
        nb = np.array([0 if v == DROP else measure.bytes[p, v] for p, v in enumerate(lv)])
        sse = np.array(
            [measure.drop_sse[p] if v == DROP else measure.sse[p, v] for p, v in enumerate(lv)]
        )
        dropped = np.array([v == DROP for v in lv])
        return choose(
            stats, ranks, setup.gains, nb, sse / measure.texels, dropped, fill, lam, block
        )

    def fixed_point(mu: float) -> tuple[TexelOrders, float]:
        lam, a = alloc.lam, alloc
        orders, err = cut(lam * mu, a)
        if target_mse is None:
            return orders, err
        for _ in range(12):  # lambda = lambda(target - cut error(lambda))
            if err >= target_mse:
                lam *= 0.5
            else:
                a = allocate(measure, setup.gains, target_mse=target_mse - err, exact=setup.exact)
                if a.lam is None or abs(math.log(a.lam / lam)) < 0.05:
                    break
                lam = math.sqrt(lam * a.lam)
            orders, err = cut(lam * mu, a)
        return orders, err

    top = max(ranks) + 1
    by_budget = max_bytes is not None and target_mse is None
    global_bytes = int(alloc.bytes) if by_budget else _bytes_at(measure, setup.gains, target_mse)
    report: dict[str, Any] = {
        "mode": "always" if always else "auto",
        "block": block,
        "used": False,
        "full_count": top,
        "predicted_global": {"bytes": global_bytes, "mse": float(alloc.mse)},
        "trials": [],
    }
    best = None
    seen = set()
    for mu in TRIALS:
        orders, err = fixed_point(mu)
        key = orders.labels.tobytes() + bytes(orders.counts)
        if orders.counts == [top] or key in seen:
            continue
        if target_mse is not None and err >= 0.9 * target_mse:
            continue
        seen.add(key)
        extra = map_bytes(orders)
        new = plan_coding(
            tiles,
            len(rows),
            setup,
            codec,
            target_mse=None if target_mse is None else target_mse - err,
            max_bytes=None if max_bytes is None else max(0.0, max_bytes - extra),
            progress_fn=progress_fn,
            orders=orders,
            rows=[y0 for y0, _ in rows],
        )
        if by_budget:
            nb, mse = int(new.allocation.bytes) + extra, float(new.allocation.mse) + err
            score = mse
        else:
            nb = _bytes_at(new.measure, setup.gains, target_mse - err) + extra
            mse, score = target_mse, nb
        # the diagnosis: the cuts at the global plan's own levels (planes measured in both)
        same = [
            (p, v)
            for p, v in enumerate(alloc.levels)
            if v != DROP and new.measure.bytes[p, v] >= 0 and measure.bytes[p, v] >= 0
        ]
        same_global = int(sum(measure.bytes[p, v] for p, v in same))
        same_cut = int(sum(new.measure.bytes[p, v] for p, v in same))
        trial = {
            "lambda_factor": mu,
            "same_levels": {
                "global_bytes": same_global,
                "cut_bytes": same_cut,
                "cut_mse_as_bytes": err / alloc.lam,
            },
            "groups": len(orders.counts),
            "mean_count": orders.mean_count(height, width),
            "cut_mse": err,
            "map_bytes": extra,
            "bytes": nb,
            "mse": mse,
        }
        report["trials"].append(trial)
        if best is None or score < best[0]:
            best = (score, new, orders, err, trial)
    baseline = float(alloc.mse) if by_budget else global_bytes
    if best is None or (best[0] >= baseline and not always):
        report["reason"] = (
            "no block gains from fewer terms"
            if best is None
            else "predicted to lose against the global order; not used"
        )
        return plan, None, report
    _, new, orders, err, trial = best
    orders.fill = new.coder.fill  # what the decoder will use (the same means, re-summed)
    report.update(
        {
            "used": True,
            "groups": len(orders.counts),
            "counts": orders.counts,
            "fractions": orders.fractions(),
            "mean_count": orders.mean_count(height, width),
            "cut_mse": err,
            "map_bytes": trial["map_bytes"],
            "predicted_texel_orders": {"bytes": trial["bytes"], "mse": trial["mse"]},
        }
    )
    return new, orders, report
