"""The paper's analytic cast-shadow basis, eq. (14) of Ramamoorthi et al.::

    W_mn(theta, phi) = sqrt((4m + 3) / pi) * P_{2m+1}(cos theta) * az_n(phi)
    az_n = cos(n phi) (n > 0),  sin(|n| phi) (n < 0),  1/sqrt(2) (n = 0)

orthonormal on the upper hemisphere (``dw = sin theta dtheta dphi``).

Coefficient order (defined here, once): by order ``k = 0, 1, ..., K``; inside
an order by ``n = -k .. k``; ``m = k - |n|``. Order K holds ``(K + 1)^2``
functions, labelled ``(m, n)``.

Options
-------
constant=True
    Appends one function, label ``"constant"``: the constant ``1`` made
    orthogonal to every ``W_mn`` (only the ``n = 0`` ones overlap it) and
    normalised. It is a polynomial in ``cos theta`` of degree ``2K + 1``, equal
    to a nonzero value at grazing light, so the basis can represent data that
    does not vanish at ``theta = pi/2``.
even=True
    Appends ``(K + 1)^2`` functions, labels ``("even", m, n)`` in the same
    order: ``P_{2m}(cos theta) az_n(phi)`` made orthogonal (float64
    Gram-Schmidt, exact Gauss-Legendre quadrature in ``cos theta``) to every
    odd term and to the earlier even terms, then normalised. For each ``n``,
    the odd and even terms together span every polynomial in ``cos theta`` of
    degree ``<= 2(K - |n|) + 1`` times ``az_n``. ``even`` includes the
    constant, so ``constant`` and ``even`` are exclusive. Supported up to order
    16: beyond it some even terms are numerically dependent on the odd ones on
    ``[0, 1]`` (an odd polynomial of high degree approximates an even one there
    very well), and the constructor says so.
"""

from __future__ import annotations

import math

import numpy as np
import torch

from ..core.directions import UnitFrame
from ..infra.errors import BtfError
from .base import Basis, check_order, register_basis
from .legendre import legendre_table

__all__ = ["LegendreFourier", "lf_labels", "lf_index"]


def lf_labels(order: int) -> list[tuple[int, int]]:
    """The ``(m, n)`` labels of order ``order``, in coefficient order.

    >>> lf_labels(1)
    [(0, 0), (0, -1), (1, 0), (0, 1)]
    """
    return [(k - abs(n), n) for k in range(order + 1) for n in range(-k, k + 1)]


def lf_index(m: int, n: int) -> int:
    """Column of ``(m, n)``: ``k^2 + (n + k)`` with ``k = m + |n|``.

    >>> lf_index(1, 0)
    2
    """
    k = m + abs(n)
    return k * k + n + k


def azimuth_table(phi: torch.Tensor, order: int) -> torch.Tensor:
    """``az_n(phi)`` for ``n`` from ``-order`` to ``order``: columns ``n + order``."""
    n = torch.arange(1, order + 1, dtype=phi.dtype, device=phi.device)
    angle = phi[:, None] * n[None, :]
    sin = torch.sin(angle).flip(-1)  # n = -order .. -1
    const = torch.full_like(phi, 1.0 / math.sqrt(2.0))[:, None]
    return torch.cat([sin, const, torch.cos(angle)], dim=1)


# Highest order with even terms: at order 17 the Gram-Schmidt remainder of the highest
# even term falls to ~1e-12 of its norm (an odd polynomial of degree 35 approximates
# it on [0, 1]), so whether it passes a threshold depends on the BLAS kernel.
MAX_EVEN_ORDER = 16


@register_basis
class LegendreFourier(Basis):
    """Odd-Legendre x Fourier basis of eq. (14), optionally with a constant or even terms.

    Parameters
    ----------
    order : int
        K >= 0; ``(K + 1)^2`` core functions.
    constant, even : bool
        See the module docstring.

    >>> b = LegendreFourier(order=3, constant=True)
    >>> b.num_coeffs, b.labels[:3], b.labels[-1]
    (17, [(0, 0), (0, -1), (1, 0)], 'constant')
    """

    name = "legendre-fourier"

    def __init__(self, order: int = 4, *, constant: bool = False, even: bool = False):
        check_order(order, self.name)
        if constant and even:
            raise BtfError(
                "legendre-fourier: even=True already contains the constant; "
                "pass only one of constant, even"
            )
        if even and order > MAX_EVEN_ORDER:
            raise BtfError(
                f"legendre-fourier: even terms are numerically dependent on the odd ones "
                f"above order {MAX_EVEN_ORDER}; got order {order}"
            )
        self.order = order
        self.constant = bool(constant)
        self.even = bool(even)
        core = lf_labels(order)
        self._core_l = torch.tensor([2 * m + 1 for m, _ in core])
        self._core_n = torch.tensor([n + order for _, n in core])
        self._core_scale = torch.tensor(
            [math.sqrt((4 * m + 3) / math.pi) for m, _ in core], dtype=torch.float64
        )
        self._labels: list = list(core)
        extra_n: list[int] = []
        extra_poly: list[np.ndarray] = []
        if self.constant or self.even:
            wanted = [(0, 0)] if self.constant else core
            extra_poly = _orthogonal_completion(order, wanted)
            extra_n = [n for _, n in wanted]
            self._labels += ["constant"] if self.constant else [("even", m, n) for m, n in core]
        self._extra_n = torch.tensor([n + order for n in extra_n], dtype=torch.long)
        self._extra_poly = (
            torch.as_tensor(np.stack(extra_poly, axis=1))
            if extra_poly
            else torch.zeros(2 * order + 2, 0, dtype=torch.float64)
        )

    @property
    def labels(self) -> list:
        return list(self._labels)

    def to_config(self) -> dict:
        return {
            "name": self.name,
            "order": self.order,
            "constant": self.constant,
            "even": self.even,
        }

    def _evaluate(self, f: UnitFrame) -> torch.Tensor:
        """Values ``(N, num_coeffs)`` on the frame ``f``."""
        dirs, x, phi = f.dirs, f.cos, f.phi
        legendre = legendre_table(x, 2 * self.order + 1)
        az = azimuth_table(phi, self.order)
        scale = self._core_scale.to(dirs.dtype)
        out = legendre[:, self._core_l] * scale
        out = out * az[:, self._core_n]  # not in place: autograd needs both factors
        if self._extra_n.numel():
            poly = _shifted_table(x, 2 * self.order + 1) @ self._extra_poly.to(dirs.dtype)
            out = torch.cat([out, poly * az[:, self._extra_n]], dim=1)
        return out


def _orthogonal_completion(order: int, wanted: list[tuple[int, int]]) -> list[np.ndarray]:
    """:func:`btfcompress.core.design.orthogonal_completion` on this module's Legendre
    tables."""
    from ..core.design import orthogonal_completion

    def table(x: np.ndarray, degree: int) -> np.ndarray:
        return legendre_table(torch.as_tensor(x), degree).numpy()

    def shifted(x: np.ndarray, degree: int) -> np.ndarray:
        return _shifted_table(torch.as_tensor(x), degree).numpy()

    try:
        return orthogonal_completion(order, wanted, legendre=table, shifted_legendre=shifted)
    except ValueError as exc:
        raise BtfError(str(exc)) from None


def _shifted_table(x: torch.Tensor, degree: int) -> torch.Tensor:
    """``sqrt(2j + 1) P_j(2x - 1)``, ``j = 0..degree``: orthonormal on ``[0, 1]``."""
    scale = torch.sqrt(2 * torch.arange(degree + 1, dtype=x.dtype) + 1)
    return legendre_table(2 * x - 1, degree) * scale
