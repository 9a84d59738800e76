"""btfcompress: compress BTFs and multi-light image stacks.

The small public API::

    get_basis(name, **options)        a registered light basis
    fit(basis, dirs, values, ...)      least-squares coefficients (float64)
    reconstruct(basis, coeffs, dirs)   values from coefficients
    BTF                                the light-stack data object
    read(path) / open_stack(path)      load a capture (whole, or lazily)

>>> import btfcompress
>>> b = btfcompress.get_basis("legendre-fourier", order=3)
>>> b.num_coeffs
16
"""

from . import directions
from .bases import available_bases, basis_from_config, get_basis
from .btf import BTF
from .errors import BtfError
from .fit import fit, fit_operator, reconstruct
from .io import open_stack, read

__version__ = "0.1.0"

__all__ = [
    "BTF",
    "BtfError",
    "available_bases",
    "basis_from_config",
    "directions",
    "fit",
    "fit_operator",
    "get_basis",
    "open_stack",
    "read",
    "reconstruct",
]
