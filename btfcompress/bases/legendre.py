"""Legendre polynomials, by the three-term recurrence only.

The explicit polynomial loses every digit past degree ~20 in float32 and ~40
in float64; the recurrence (Bonnet)

    (l + 1) P_{l+1}(x) = (2l + 1) x P_l(x) - l P_{l-1}(x)

is stable for ``|x| <= 1`` at any degree.
"""

from __future__ import annotations

import torch


def legendre_table(x: torch.Tensor, degree: int) -> torch.Tensor:
    """``P_0(x) .. P_degree(x)`` by recurrence.

    Parameters
    ----------
    x : (N,) torch.Tensor
    degree : int

    Returns
    -------
    table : (N, degree + 1) torch.Tensor, the dtype of ``x``.

    >>> legendre_table(torch.tensor([0.5], dtype=torch.float64), 2)
    tensor([[ 1.0000,  0.5000, -0.1250]], dtype=torch.float64)
    """
    cols = [torch.ones_like(x)]
    if degree >= 1:
        cols.append(x)
    for l in range(1, degree):
        cols.append(((2 * l + 1) * x * cols[l] - l * cols[l - 1]) / (l + 1))
    return torch.stack(cols, dim=-1)
