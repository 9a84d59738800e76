"""Basis families behind one interface; see :mod:`btfcompress.bases.base`."""

from . import legendre_fourier  # noqa: F401  (registers "legendre-fourier")
from .base import Basis, available_bases, basis_from_config, get_basis, register_basis

__all__ = ["Basis", "available_bases", "basis_from_config", "get_basis", "register_basis"]
