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

import sys
import types

from .errors import BtfError

__version__ = "0.1.0"

#: Public name -> the module that defines it. Imported on first use (PEP 562), so that
#: ``btfcompress --help`` and ``btfcompress info`` start without importing torch.
_LAZY = {
    "directions": None,
    "available_bases": "bases",
    "basis_from_config": "bases",
    "get_basis": "bases",
    "BTF": "btf",
    "fit": "fit",
    "fit_operator": "fit",
    "reconstruct": "fit",
    "open_stack": "io",
    "read": "io",
}


def __getattr__(name: str):
    import importlib

    if name not in _LAZY:
        raise AttributeError(f"module 'btfcompress' has no attribute {name!r}")
    module = _LAZY[name]
    value = (
        importlib.import_module(f".{name}", __name__)
        if module is None
        else getattr(importlib.import_module(f".{module}", __name__), name)
    )
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted([*globals(), *_LAZY])


class _Package(types.ModuleType):
    """Keeps ``btfcompress.fit`` the function: importing the submodule ``btfcompress.fit``
    (which Python binds on its parent) must not replace the public API name."""

    def __setattr__(self, name: str, value) -> None:
        if name == "fit" and isinstance(value, types.ModuleType):
            return  # the submodule stays reachable as sys.modules["btfcompress.fit"]
        super().__setattr__(name, value)


sys.modules[__name__].__class__ = _Package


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
