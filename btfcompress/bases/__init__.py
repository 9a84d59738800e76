"""Analytic basis families behind one interface; see :mod:`btfcompress.bases.base`.

Importing the family modules registers them: "legendre-fourier", "ptm", "sh",
"hsh". Data-driven light models (PCA, neural, LRGB PTM) are in
:mod:`btfcompress.models`.
"""

from . import hsh, legendre_fourier, ptm, sh, subset  # noqa: F401  (registration)
from .base import (
    Basis,
    available_bases,
    basis_class,
    basis_from_config,
    get_basis,
    register_basis,
)

__all__ = [
    "Basis",
    "available_bases",
    "basis_class",
    "basis_from_config",
    "get_basis",
    "register_basis",
]
