"""Choosing the neural decoder's RBF width and ridge by leave-one-light-out error.

The decoder extends PCA's mean and eigenvectors from the training lights to any
direction with an analytic least-squares part plus a ridged Gaussian RBF
interpolant of its residual (:func:`training.neural.fit_tables`). How wide the
Gaussians are and how much the interpolant smooths decide how well unseen lights
are predicted. Kernel ridge regression has a closed-form leave-one-out residual,

    y_i - f_{-i}(l_i) = [G y]_i / G_ii,   G = (K + ridge I)^-1,

so every candidate ``(scale, ridge)`` is scored on the training lights alone, in
a few milliseconds, by the texel-averaged squared error its left-out tables would
cause: ``sum_c e_mean^2 + sum_j var(z_j) e_j^2`` (PCA latents have zero mean).
The analytic part is fitted once on all lights (it has few terms).
"""

from __future__ import annotations

import torch

from ..models.neural import NeuralDecoder, rbf_width

__all__ = ["loo_error", "select_rbf"]


def loo_error(
    kernel: torch.Tensor, resid: torch.Tensor, weights: torch.Tensor, ridge: float
) -> float:
    """Weighted leave-one-out squared error of the kernel ridge interpolant.

    Parameters
    ----------
    kernel : (L, L) torch.Tensor
        The RBF features of the training lights at themselves (centres = lights).
    resid : (L, M) torch.Tensor
        What the interpolant must reproduce (one column per table entry).
    weights : (M,) torch.Tensor
        Weight of each column's squared error.
    ridge : float

    >>> k = torch.eye(3, dtype=torch.float64)  # no overlap: the left-out value is predicted as 0
    >>> y = torch.tensor([[1.0], [2.0], [3.0]], dtype=torch.float64)
    >>> loo_error(k, y, torch.ones(1), 0.5)  # doctest: +ELLIPSIS
    4.666...
    """
    eye = torch.eye(kernel.shape[0], dtype=torch.float64)
    g = torch.linalg.inv(kernel.to(torch.float64) + ridge * eye)
    err = (g @ resid.to(torch.float64)) / g.diagonal()[:, None]
    return float((err.square() * weights.to(torch.float64)).sum() / kernel.shape[0])


def select_rbf(
    dirs: torch.Tensor,
    table: torch.Tensor,
    weights: torch.Tensor,
    *,
    order: int,
    scales: tuple[float, ...],
    ridges: tuple[float, ...],
) -> tuple[float, float]:
    """The ``(scale, ridge)`` of ``scales`` x ``ridges`` with the least :func:`loo_error`.

    Parameters
    ----------
    dirs : (L, 3) torch.Tensor
        Training lights (also the RBF centres).
    table : (L, M) torch.Tensor
        The tables to extend (mean and eigenvectors, one column per entry).
    weights : (M,) torch.Tensor
        Column weights (1 for the means, the latents' variances for the eigenvectors).
    order : int
        The decoder's analytic order.

    Ties keep the first candidate in ``scales``-major order (deterministic).
    """
    best: tuple[float, float, float] | None = None
    for scale in scales:
        decoder = NeuralDecoder(
            channels=1,
            num_latents=1,
            centres=dirs,
            order=order,
            hidden=1,
            width=rbf_width(dirs, scale),
        )
        feats = decoder.features(dirs).to(torch.float64)
        num_analytic = decoder.analytic.num_coeffs
        analytic = feats[:, :num_analytic]
        target = table.to(torch.float64)
        resid = target - analytic @ torch.linalg.lstsq(analytic, target).solution
        kernel = feats[:, num_analytic:]
        for ridge in ridges:
            err = loo_error(kernel, resid, weights, ridge)
            if best is None or err < best[0]:
                best = (err, scale, ridge)
    if best is None:
        raise ValueError("select_rbf: empty candidate grid")
    return best[1], best[2]
