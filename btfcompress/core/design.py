"""The analytic bases' design matrices in NumPy (no torch): ``B[l, k] = b_k(d_l)``.

One evaluation serves both engines' cross-validation (:mod:`btfcompress.strategies.cv`)
and the export's reference decoder: the closed forms are those of
:func:`btfcompress.export.btfc_numpy.evaluate_basis` (the file copied next to every
export), driven here by the spec a basis would export. The torch bases
(:mod:`btfcompress.bases`) define the conventions; ``tests/test_design.py`` checks every
family and order the automatic search uses against them to ``1e-12`` in float64.

Also defined here, once, for both: the PTM exponents (:func:`ptm_terms`) and the
legendre-fourier extra terms (:func:`orthogonal_completion`, the coefficients of the
constant or even terms in the shifted Legendre basis).
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from ..export.btfc_numpy import _legendre, evaluate_basis

__all__ = ["design_matrix", "num_functions", "orthogonal_completion", "ptm_terms"]


def ptm_terms(order: int) -> list[tuple[int, int]]:
    """The ``(i, j)`` exponents of ``u^i v^j``, in column order.

    >>> ptm_terms(2)
    [(0, 0), (1, 0), (0, 1), (2, 0), (1, 1), (0, 2)]
    """
    return [(i, k - i) for k in range(order + 1) for i in range(k, -1, -1)]


def legendre_values(x: np.ndarray, degree: int) -> np.ndarray:
    """The Legendre polynomials ``P_j(x)``, ``j = 0..degree``, as ``(N, degree + 1)``, by
    the recurrence of :func:`btfcompress.bases.legendre.legendre_table` (the same
    operations)."""
    x = np.asarray(x, dtype=np.float64)
    return np.stack(_legendre(x, degree), axis=-1)


def shifted_values(x: np.ndarray, degree: int) -> np.ndarray:
    """``sqrt(2j + 1) P_j(2x - 1)``, ``j = 0..degree``: orthonormal on ``[0, 1]``."""
    x = np.asarray(x, dtype=np.float64)
    return legendre_values(2 * x - 1, degree) * np.sqrt(2 * np.arange(degree + 1.0) + 1)


def orthogonal_completion(
    order: int,
    wanted: list[tuple[int, int]],
    legendre=legendre_values,
    shifted_legendre=shifted_values,
) -> list[np.ndarray]:
    """Coefficients of the orthonormalised legendre-fourier extra terms in the shifted
    Legendre basis (:mod:`btfcompress.bases.legendre_fourier`).

    For azimuth ``n`` every function is ``f(cos theta) az_n(phi) / sqrt(pi)``
    with ``integral_0^1 f^2 dx = 1``, and different ``n`` are orthogonal, so
    Gram-Schmidt runs per ``n`` in one variable. It runs in the coordinates of
    the *shifted* Legendre polynomials ``sqrt(2j + 1) P_j(2x - 1)``, which are
    orthonormal on ``[0, 1]``: the odd terms are orthonormal vectors there too,
    so the completion is computed and evaluated without cancellation, even
    though odd and even Legendre polynomials are nearly dependent on ``[0, 1]``.
    Coordinates come from a Gauss-Legendre rule on ``[0, 1]`` exact for the
    degree-``2(2K+1)`` products. A dependent term raises ``ValueError``.

    ``legendre(x, degree)`` and ``shifted_legendre(x, degree)`` tabulate ``P_j`` and
    the shifted ``sqrt(2j + 1) P_j(2x - 1)`` at the nodes (default :func:`legendre_values`,
    :func:`shifted_values`; the torch basis passes its own tables, whose last bits
    differ, so that its functions stay what they were).
    """
    degree = 2 * order + 1
    nodes, w = np.polynomial.legendre.leggauss(degree + 2)
    x, w = 0.5 * (nodes + 1.0), 0.5 * w
    plain = legendre(x, degree)  # P_l(x)
    shifted = shifted_legendre(x, degree)  # orthonormal on [0, 1]

    def coords(values: np.ndarray) -> np.ndarray:
        return (shifted.T * w) @ values

    done: dict[int, list[np.ndarray]] = {}
    out = []
    for m, n in wanted:
        if n not in done:
            done[n] = [
                coords(math.sqrt(4 * mo + 3) * plain[:, 2 * mo + 1])
                for mo in range(order - abs(n) + 1)
            ]
        v = coords(plain[:, 2 * m])
        start = float(np.linalg.norm(v))
        for _ in range(2):  # Gram-Schmidt, twice for float64 orthogonality
            for u in done[n]:
                v = v - (u @ v) * u
        norm = float(np.linalg.norm(v))
        if norm < 1e-12 * start:
            raise ValueError(
                f"legendre-fourier: even term (m={m}, n={n}) is numerically "
                f"dependent on the others at order {order}"
            )
        v = v / norm
        done[n].append(v)
        out.append(v / math.sqrt(math.pi))
    return out


def num_functions(basis: str, order: int, **options: Any) -> int:
    """How many functions ``basis`` of ``order`` has (with its options).

    >>> num_functions("legendre-fourier", 2, constant=True), num_functions("ptm", 2)
    (10, 6)
    """
    if basis == "legendre-fourier":
        core = (order + 1) ** 2
        return core + (1 if options.get("constant") else core if options.get("even") else 0)
    if basis in ("hsh", "sh"):
        return (order + 1) ** 2
    if basis == "ptm":
        return len(ptm_terms(order))
    raise ValueError(f"basis {basis!r}: no NumPy design (legendre-fourier, hsh, sh, ptm)")


def _spec(basis: str, order: int, options: dict[str, Any]) -> dict[str, Any]:
    """The spec :func:`~btfcompress.export.btfc_numpy.evaluate_basis` evaluates."""
    spec: dict[str, Any] = {
        "id": basis,
        "order": order,
        "num_coeffs": num_functions(basis, order, **options),
    }
    if basis == "ptm":
        spec["exponents"] = [list(t) for t in ptm_terms(order)]
    elif basis == "legendre-fourier" and (options.get("constant") or options.get("even")):
        core = [(k - abs(n), n) for k in range(order + 1) for n in range(-k, k + 1)]
        wanted = [(0, 0)] if options.get("constant") else core
        polys = orthogonal_completion(order, wanted)
        # the spec's terms are ``poly(x) az_n(phi)`` with ``az_0 = 1 / sqrt(2)``, as the basis
        spec["extra_terms"] = [
            {"n": n, "shifted_legendre": list(p)} for (_, n), p in zip(wanted, polys)
        ]
    return spec


def design_matrix(basis: str, order: int, dirs, **options: Any) -> np.ndarray:
    """``(N, K)`` float64 values of ``basis`` (``legendre-fourier`` with its ``constant`` or
    ``even`` option, ``hsh``, ``sh``, ``ptm``) of ``order`` at ``dirs`` ``(N, 3)`` (any
    nonzero length), as :meth:`btfcompress.bases.Basis.evaluate` gives them.

    >>> b = design_matrix("ptm", 2, [[0.6, 0.0, 0.8]])
    >>> b.round(6).tolist()
    [[1.0, 0.6, 0.0, 0.36, 0.0, 0.0]]
    """
    unknown = set(options) - {"constant", "even"}
    if unknown:
        raise ValueError(f"basis {basis!r}: options {sorted(unknown)} have no NumPy design")
    return evaluate_basis(_spec(basis, order, options), dirs)
