"""The 2D (flatland) V-groove of the paper, section 3.

Angles are measured in the groove's cross-section plane from the surface
normal, ``omega`` in ``[-pi/2, pi/2]``. The groove spans ``[-beta1, +beta2]``;
at groove position ``alpha`` the visibility is 1 on ``(-beta1, beta2 + alpha)``
and 0 elsewhere (eq. 2), with the paper's step ``H(u) = 1 if u < 0``:

    V(alpha, omega) = H(-beta1 - omega) - H(beta2 + alpha - omega)

so the irradiance is a convolution with the step (eqs. 3-4):

    E(alpha) = Et(-beta1) - Et(beta2 + alpha),  Et(u) = int L(w) H(u - w) dw = (L * H)(u)

Fourier basis (the paper's): ``e_k(v) = exp(-2ikv) / sqrt(pi)``, orthonormal on
``[-pi/2, pi/2]``; there ``(f * g)_k = sqrt(pi) f_k g_k`` (eq. 5) and the step's
coefficients are ``H_0 = sqrt(pi)/2``, ``H_k = 0`` (even ``k != 0``),
``H_k = i / (sqrt(pi) k)`` (odd ``k``), eq. 7.

The convolution is periodic, so :func:`irradiance_fourier` evaluates it on
half-angles ``s = omega / 2`` (``L`` zero-padded to ``|s| <= pi/4``), where
``u/2 - s`` never leaves ``[-pi/2, pi/2]`` and the periodic step equals the
true one: the formula is then exact, up to truncation at ``order``.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np

__all__ = [
    "clamped_cosine_coefficients",
    "fourier_coefficients_numeric",
    "heaviside_coefficients",
    "irradiance_direct",
    "irradiance_fourier",
    "step_operator_singular_values",
    "step_operator_theory",
    "visibility_2d",
]


def heaviside_coefficients(k) -> np.ndarray:
    """Closed-form Fourier coefficients ``H_k`` of the step (eq. 7).

    Parameters
    ----------
    k : (N,) array_like of int, ``k >= 0``

    Returns
    -------
    h : (N,) np.ndarray of complex128

    >>> heaviside_coefficients([0, 1, 2]).round(4)
    array([0.8862+0.j    , 0.    +0.5642j, 0.    +0.j    ])
    """
    k = np.asarray(k, dtype=np.int64)
    out = np.zeros(k.shape, dtype=np.complex128)
    out[k == 0] = math.sqrt(math.pi) / 2
    odd = k % 2 == 1
    out[odd] = 1j / (math.sqrt(math.pi) * k[odd])
    return out


def clamped_cosine_coefficients(k) -> np.ndarray:
    """Fourier coefficients of the clamped cosine ``max(cos v, 0)`` on ``[-pi/2, pi/2]``.

    ``int cos(v) exp(-2ikv) dv / sqrt(pi) = 2 (-1)^(k+1) / ((4k^2 - 1) sqrt(pi))``: a
    ``1/k^2`` decay (a C1 kink), against the step's ``1/k`` (a C0 jump).

    >>> clamped_cosine_coefficients([0, 1]).round(4)
    array([1.1284, 0.3761])
    """
    k = np.asarray(k, dtype=np.float64)
    return 2.0 * (-1.0) ** (k + 1) / ((4.0 * k * k - 1.0) * math.sqrt(math.pi))


def fourier_coefficients_numeric(
    func: Callable[[np.ndarray], np.ndarray], k, *, samples: int = 200_000
) -> np.ndarray:
    """``int_{-pi/2}^{pi/2} func(v) e_k(v) dv`` by the midpoint rule (an independent check).

    Parameters
    ----------
    func : callable, (S,) np.ndarray -> (S,) np.ndarray
    k : (N,) array_like of int
    samples : int

    Returns
    -------
    coeffs : (N,) np.ndarray of complex128
    """
    h = math.pi / samples
    v = -math.pi / 2 + (np.arange(samples) + 0.5) * h
    f = np.asarray(func(v), dtype=np.float64)
    k = np.asarray(k, dtype=np.float64)
    return (np.exp(-2j * k[:, None] * v[None, :]) @ f) * h / math.sqrt(math.pi)


def visibility_2d(alpha, omega, *, beta1: float, beta2: float) -> np.ndarray:
    """Binary visibility of eq. (2): 1 on ``(-beta1, beta2 + alpha)``.

    Parameters
    ----------
    alpha : (A,) array_like
        Groove positions (the angle parameter), ``0 <= alpha <= pi/2 - beta2``.
    omega : (W,) array_like
        Light angles in ``[-pi/2, pi/2]``.

    Returns
    -------
    vis : (A, W) np.ndarray of float64

    >>> visibility_2d([0.0], [-1.0, 0.0, 1.0], beta1=0.5, beta2=0.5)
    array([[0., 1., 0.]])
    """
    a = np.asarray(alpha, dtype=np.float64)[:, None]
    w = np.asarray(omega, dtype=np.float64)[None, :]
    step = lambda u: (u < 0).astype(np.float64)  # noqa: E731  (the paper's H)
    return step(-beta1 - w) - step(beta2 + a - w)


def irradiance_direct(
    light: Callable[[np.ndarray], np.ndarray],
    alpha,
    *,
    beta1: float,
    beta2: float,
    samples: int = 100_000,
) -> np.ndarray:
    """``E(alpha) = int L(w) V(alpha, w) dw`` by the midpoint rule (eq. 1).

    Returns
    -------
    irradiance : (A,) np.ndarray
    """
    h = math.pi / samples
    w = -math.pi / 2 + (np.arange(samples) + 0.5) * h
    return visibility_2d(alpha, w, beta1=beta1, beta2=beta2) @ np.asarray(light(w)) * h


def irradiance_fourier(
    light: Callable[[np.ndarray], np.ndarray],
    alpha,
    *,
    beta1: float,
    beta2: float,
    order: int = 400,
) -> np.ndarray:
    """``E(alpha)`` through the product formula ``Et_k = sqrt(pi) L_k H_k`` (eqs. 4-5).

    On half-angles ``s = w/2``: ``Et(u) = 2 (Ls * H)(u/2)`` with ``Ls(s) = L(2s)`` for
    ``|s| <= pi/4`` and 0 elsewhere, so no wrap-around enters (module docstring).
    Coefficients ``k = -order .. order``; ``H_{-k} = conj(H_k)``.

    Returns
    -------
    irradiance : (A,) np.ndarray
    """
    k = np.arange(-order, order + 1)
    h_k = heaviside_coefficients(np.abs(k))
    h_k = np.where(k < 0, np.conj(h_k), h_k)

    def light_half(s):
        return np.where(np.abs(s) <= math.pi / 4, light(2 * s), 0.0)

    l_k = fourier_coefficients_numeric(light_half, k, samples=max(20 * order, 4000))

    def e_tilde(u):
        s = np.asarray(u, dtype=np.float64) / 2
        # f_k = int f e_k  =>  f = sum_k f_k conj(e_k)
        basis = np.exp(2j * s[:, None] * k[None, :]) / math.sqrt(math.pi)
        return 2.0 * np.real(basis @ (math.sqrt(math.pi) * l_k * h_k))

    alpha = np.asarray(alpha, dtype=np.float64)
    return e_tilde(np.full(1, -beta1))[0] - e_tilde(beta2 + alpha)


def step_operator_singular_values(span: float, *, samples: int = 2000) -> np.ndarray:
    """Singular values of ``V(alpha, w') = H(w' - alpha)`` on ``[0, span]^2`` (discretised).

    Midpoint grid, ``H(0) = 1/2`` on the diagonal, quadrature weight ``span/samples``
    so the matrix approximates the integral operator.

    Returns
    -------
    sigma : (samples,) np.ndarray, largest first
    """
    h = span / samples
    mat = np.tril(np.ones((samples, samples)), -1) + 0.5 * np.eye(samples)
    return np.linalg.svd(mat * h, compute_uv=False)


def step_operator_theory(span: float, n) -> np.ndarray:
    """The paper's ``sigma_n = 1/k``, ``k = (n + 1/2) pi / span`` (eq. 10).

    >>> step_operator_theory(math.pi / 2, [0, 1]).round(4)
    array([1.    , 0.3333])
    """
    n = np.asarray(n, dtype=np.float64)
    return span / ((n + 0.5) * math.pi)
