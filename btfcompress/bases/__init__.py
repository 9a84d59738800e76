"""Basis families behind one interface; see :mod:`btfcompress.bases.base`.

Importing the family modules registers them: bases "legendre-fourier", "ptm",
"sh", "hsh" (and a "pca" placeholder that explains PCA is a light model);
light models "ptm-lrgb", "pca" and "neural" (with their DATA_DRIVEN builders).
"""

from . import hsh, legendre_fourier, neural, pca, ptm, sh, subset  # noqa: F401  (registration)
from .base import Basis, available_bases, basis_from_config, get_basis, register_basis

__all__ = ["Basis", "available_bases", "basis_from_config", "get_basis", "register_basis"]
