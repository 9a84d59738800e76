"""Basis families behind one interface; see :mod:`btfcompress.bases.base`."""

from . import legendre_fourier  # noqa: F401  (registers "legendre-fourier")
from . import hsh, ptm, sh  # noqa: F401  (register "hsh", "ptm", "sh"; model "ptm-lrgb")
from . import pca  # noqa: F401  (registers the light model "pca"; see its docstring)
from . import neural  # noqa: F401  (registers the light model "neural", DATA_DRIVEN["neural"])
from .base import Basis, available_bases, basis_from_config, get_basis, register_basis

__all__ = ["Basis", "available_bases", "basis_from_config", "get_basis", "register_basis"]
