"""The NumPy design matrices (:mod:`btfcompress.core.design`) against the torch bases, for
every family and order the automatic search and the PCA extension use."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from btfcompress import get_basis
from btfcompress.core import design
from btfcompress.core.directions import fibonacci_hemisphere
from btfcompress.strategies.auto import FAMILIES
from btfcompress.strategies.cv import _family_design

#: Every (basis, order, options) the search evaluates, the PCA extension's orders
#: (legendre-fourier with the constant, 0..8), and sh for completeness.
CASES = sorted(
    {(b, k, tuple(sorted(o.items()))) for b, o, orders in FAMILIES for k in orders}
    | {("legendre-fourier", k, (("constant", True),)) for k in range(9)}
    | {("sh", k, ()) for k in range(5)}
)


def _dirs() -> torch.Tensor:
    """Dome directions, the pole, the horizon, one below it, and non-unit vectors."""
    extra = torch.tensor(
        [
            [0.0, 0.0, 1.0],
            [1.0, 0.0, 0.0],
            [0.0, -1.0, 0.0],
            [0.3, 0.2, -0.01],
            [2.0, -1.0, 3.0],
            [1e-9, 0.0, 1.0],
            [-0.5, -0.5, 0.1],
        ],
        dtype=torch.float64,
    )
    return torch.cat([fibonacci_hemisphere(300), extra])


@pytest.mark.parametrize(("basis", "order", "options"), CASES)
def test_numpy_design_is_the_torch_basis(basis, order, options):
    opts = dict(options)
    dirs = _dirs()
    want = get_basis(basis, order=order, **opts).evaluate(dirs).numpy()
    got = design.design_matrix(basis, order, dirs.numpy(), **opts)
    assert got.shape == want.shape
    np.testing.assert_allclose(got, want, rtol=0, atol=1e-12)
    assert design.num_functions(basis, order, **opts) == want.shape[1]


def test_family_designs_nest_as_the_search_needs():
    """Each family's design is one matrix whose prefixes are the orders (legendre-fourier
    +const: the column 1, then the core functions)."""
    dirs = fibonacci_hemisphere(80).numpy()
    for basis, options, orders in FAMILIES:
        fn, prefixes = _family_design(basis, options, orders)
        full = fn(dirs)
        for k, p in zip(orders, prefixes):
            if options.get("constant"):
                core = get_basis(basis, order=k).evaluate(torch.from_numpy(dirs)).numpy()
                np.testing.assert_allclose(full[:, 0], 1.0)
                np.testing.assert_allclose(full[:, 1:p], core, atol=1e-12)
            else:
                want = get_basis(basis, order=k, **options).evaluate(torch.from_numpy(dirs))
                np.testing.assert_allclose(full[:, :p], want.numpy(), atol=1e-12)


def test_ptm_terms_are_the_bases():
    from btfcompress.bases.ptm import ptm_terms

    assert ptm_terms is design.ptm_terms
    assert design.ptm_terms(1) == [(0, 0), (1, 0), (0, 1)]


def test_completion_defaults_are_within_rounding_of_the_torch_tables():
    """The NumPy Legendre tables give the torch basis's extra terms to rounding."""
    from btfcompress.bases.legendre_fourier import _orthogonal_completion, lf_labels

    for order in range(9):
        for wanted in ([(0, 0)], lf_labels(order)):
            a = _orthogonal_completion(order, wanted)
            b = design.orthogonal_completion(order, wanted)
            np.testing.assert_allclose(np.stack(a), np.stack(b), atol=1e-12)
