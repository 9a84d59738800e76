"""Least-squares projection of per-texel light functions onto a basis.

For design matrix ``A = basis.evaluate(dirs)`` (N lights x K functions),
optional solid-angle weights ``w`` and ridge ``lam``, each texel's
coefficients minimise

    || W^(1/2) (A c - v) ||^2 + lam * || c ||^2

The solve is float64 through one QR factorisation of the augmented matrix
``[W^(1/2) A ; sqrt(lam) I]``, shared by every texel: the per-texel work is a
single matrix product, with no Python loop over texels.

A fit is refused when it is ill-posed without a ridge: fewer lights than
coefficients, or a numerically rank-deficient design (real domes leave holes,
and high orders then fit noise). An ill-conditioned but full-rank design
(condition number above ``warn_condition``) warns.
"""

from __future__ import annotations

import functools
import math
import warnings
from dataclasses import asdict, dataclass

import torch

from .bases.base import Basis
from .infra.errors import WARN_CONDITION, BtfError, IllConditionedWarning

__all__ = ["FitDiagnostics", "FitOperator", "fit", "fit_operator", "reconstruct"]


@dataclass(frozen=True)
class FitDiagnostics:
    """What a fit can tell about itself.

    Attributes
    ----------
    condition_number : float
        Of the weighted design matrix ``W^(1/2) A`` (ridge not included).
    effective_condition_number : float
        Of the augmented, ridged system that is actually solved.
    rank : int
        Numerical rank of ``W^(1/2) A`` (singular values above
        ``max(N, K) * eps * s_max``).
    num_lights, num_coeffs : int
    ridge : float
    residual_rms : float or None
        RMS of ``A c - v`` over all values (unweighted); set by :func:`fit`.
    """

    condition_number: float
    effective_condition_number: float
    rank: int
    num_lights: int
    num_coeffs: int
    ridge: float
    residual_rms: float | None = None

    def to_dict(self) -> dict:
        return asdict(self)


class FitOperator:
    """The linear map from values at ``dirs`` to coefficients, built once in float64.

    ``matrix`` is ``(K, N)``: ``coeffs = values @ matrix.T``.
    """

    def __init__(
        self,
        basis: Basis,
        dirs: torch.Tensor,
        *,
        weights: torch.Tensor | None = None,
        ridge: float = 0.0,
        warn_condition: float = WARN_CONDITION,
    ):
        design = basis.evaluate(torch.as_tensor(dirs).to(torch.float64))
        n, k = design.shape
        if not math.isfinite(ridge) or ridge < 0:
            raise BtfError(f"ridge: expected a finite value >= 0, got {ridge}")
        sqrt_w = None
        if weights is not None:
            weights = torch.as_tensor(weights, dtype=torch.float64)
            if weights.shape != (n,):
                raise BtfError(f"weights: expected shape ({n},), got {tuple(weights.shape)}")
            if not torch.isfinite(weights).all() or (weights < 0).any():
                raise BtfError("weights: expected finite values >= 0")
            sqrt_w = weights.sqrt()
        if n < k and ridge == 0.0:
            raise BtfError(
                f"{basis.name}: {k} coefficients from {n} lights is underdetermined; "
                f"lower the order or pass a ridge > 0"
            )
        weighted = design if sqrt_w is None else design * sqrt_w[:, None]
        sv = torch.linalg.svdvals(weighted.detach())
        tol = max(n, k) * torch.finfo(torch.float64).eps * float(sv[0]) if sv.numel() else 0.0
        rank = int((sv > tol).sum())
        smin = float(sv[-1]) if sv.numel() and n >= k else 0.0
        cond = float(sv[0]) / smin if smin > 0 else math.inf
        if ridge == 0.0 and rank < k:
            raise BtfError(
                f"{basis.name}: the design matrix has rank {rank} < {k} coefficients "
                f"(condition number {cond:.3g}) over these {n} lights; "
                f"lower the order or pass a ridge > 0"
            )
        if ridge == 0.0 and cond > warn_condition:
            warnings.warn(
                f"{basis.name}: condition number {cond:.3g} over these {n} lights; "
                f"high-order coefficients are unreliable (consider a ridge)",
                IllConditionedWarning,
                stacklevel=3,
            )
        aug = weighted
        if ridge > 0:
            aug = torch.cat([weighted, math.sqrt(ridge) * torch.eye(k, dtype=torch.float64)])
        sv_aug = torch.linalg.svdvals(aug.detach())
        q, r = torch.linalg.qr(aug, mode="reduced")
        # coeffs = R^-1 Q[:N]^T W^(1/2) v  ->  matrix = R^-1 Q[:N]^T W^(1/2)
        qt = q[:n].T
        if sqrt_w is not None:
            qt = qt * sqrt_w[None, :]
        self.matrix = torch.linalg.solve_triangular(r, qt, upper=True)
        self.design = design
        self.basis = basis
        self.diagnostics = FitDiagnostics(
            condition_number=cond,
            effective_condition_number=float(sv_aug[0] / sv_aug[-1])
            if float(sv_aug[-1]) > 0
            else math.inf,
            rank=rank,
            num_lights=n,
            num_coeffs=k,
            ridge=float(ridge),
        )

    @functools.cached_property
    def matrix_t32(self) -> torch.Tensor:
        """``matrix.T`` ``(N, K)`` float32, contiguous: the right operand of a float32 GEMM
        ``values (T, N) @ matrix_t32`` whose output is texels x coefficients."""
        return self.matrix.T.to(torch.float32).contiguous()

    @functools.cached_property
    def matrix_rows32(self) -> torch.Tensor:
        """``(K + 1, N)`` float32: ``matrix`` and its column sums (the sum of all
        coefficients), the left operand of a float32 GEMM ``@ values (N, T)``."""
        matrix = self.matrix.to(torch.float32)
        return torch.cat([matrix, matrix.sum(0, keepdim=True)])

    def apply(self, values: torch.Tensor, *, dtype: torch.dtype = torch.float64) -> torch.Tensor:
        """Coefficients of ``values`` of shape ``(..., N)`` -> ``(..., K)``.

        The product runs in ``dtype`` (default float64; float32 halves the
        time for a relative error near ``1e-7 * condition_number``).
        """
        n = self.matrix.shape[1]
        values = torch.as_tensor(values)
        if values.ndim < 1 or values.shape[-1] != n:
            raise BtfError(
                f"values: expected shape (..., {n}) with one entry per light, "
                f"got {tuple(values.shape)}"
            )
        check_finite(values, "values")
        return torch.matmul(values.to(dtype), self.matrix.T.to(dtype))


def check_finite(values: torch.Tensor, name: str) -> None:
    """Raise a :class:`BtfError` naming how many values are NaN/Inf, and the first one."""
    if values.is_floating_point():
        # NaN and Inf propagate through a sum: one pass, no mask, in the usual case
        if math.isfinite(float(values.detach().sum())):  # an overflow only costs the mask
            return
        bad = ~torch.isfinite(values)
        if bad.any():
            count = int(bad.sum())
            first = tuple(int(i) for i in torch.nonzero(bad)[0])
            raise BtfError(
                f"{name}: {count} non-finite value(s) (NaN or Inf), the first at index {first}"
            )


def fit_operator(
    basis: Basis,
    dirs: torch.Tensor,
    *,
    weights: torch.Tensor | None = None,
    ridge: float = 0.0,
    warn_condition: float = WARN_CONDITION,
) -> FitOperator:
    """Build the reusable float64 projection operator for ``basis`` at ``dirs``.

    Its ``diagnostics`` report the condition number and rank; it warns
    (:class:`~btfcompress.infra.errors.IllConditionedWarning`) above ``warn_condition``.
    """
    return FitOperator(basis, dirs, weights=weights, ridge=ridge, warn_condition=warn_condition)


def fit(
    basis: Basis,
    dirs: torch.Tensor,
    values: torch.Tensor,
    *,
    weights: torch.Tensor | None = None,
    ridge: float = 0.0,
    return_diagnostics: bool = False,
):
    """Least-squares coefficients of ``values`` in ``basis``.

    Parameters
    ----------
    basis : Basis
    dirs : (N, 3) torch.Tensor
        Light directions.
    values : (..., N) torch.Tensor
        Any leading dims (texels, channels).
    weights : (N,) torch.Tensor, optional
        Per-light weights, e.g. solid angles.
    ridge : float
        Tikhonov weight ``lam >= 0``.
    return_diagnostics : bool
        Also return a :class:`FitDiagnostics` with the residual filled in.

    Returns
    -------
    coeffs : (..., K) torch.Tensor, float64
    diagnostics : FitDiagnostics, only if asked for.

    >>> from btfcompress import get_basis
    >>> from btfcompress.core import directions
    >>> b = get_basis("legendre-fourier", order=2)
    >>> d = directions.paper_grid()
    >>> true = torch.arange(9, dtype=torch.float64)
    >>> c = fit(b, d, true @ b.evaluate(d).T)
    >>> bool(torch.allclose(c, true))
    True
    """
    op = FitOperator(basis, dirs, weights=weights, ridge=ridge)
    coeffs = op.apply(values)
    if not return_diagnostics:
        return coeffs
    residual = coeffs @ op.design.T - torch.as_tensor(values).to(torch.float64)
    rms = float(residual.square().mean().sqrt()) if residual.numel() else 0.0
    diag = FitDiagnostics(**{**op.diagnostics.to_dict(), "residual_rms": rms})
    return coeffs, diag


def reconstruct(basis: Basis, coeffs: torch.Tensor, dirs: torch.Tensor) -> torch.Tensor:
    """Values at ``dirs`` from ``coeffs``.

    Parameters
    ----------
    coeffs : (..., K) torch.Tensor
    dirs : (N, 3) torch.Tensor

    Returns
    -------
    values : (..., N) torch.Tensor, in the dtype of ``coeffs``.
    """
    coeffs = torch.as_tensor(coeffs)
    if coeffs.shape[-1] != basis.num_coeffs:
        raise BtfError(
            f"coeffs: expected last dim {basis.num_coeffs} for {basis!r}, got {tuple(coeffs.shape)}"
        )
    design = basis.evaluate(torch.as_tensor(dirs).to(coeffs.dtype))
    return torch.matmul(coeffs, design.T)
