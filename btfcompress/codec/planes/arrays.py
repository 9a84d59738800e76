"""The coding stage's arrays: NumPy inside, a torch tensor at the boundary when given one.

Every module of :mod:`btfcompress.codec.planes` computes with NumPy and never imports
torch, so a NumPy caller (:mod:`btfcompress.codec.numpy_engine`) codes planes without
it. A function that takes planes returns the kind it was given: :func:`as_array`
views a CPU tensor as an array (no copy), :func:`like` wraps the result back as a
tensor (no copy) only when the input was one (torch is then imported already).

>>> a = np.zeros((2, 3), np.float32)
>>> as_array(a) is a, like(a, a) is a
(True, True)
"""

from __future__ import annotations

import sys
from typing import Any

import numpy as np

__all__ = ["as_array", "is_tensor", "like"]


def is_tensor(x: Any) -> bool:
    """Whether ``x`` is a torch tensor (checked without importing torch)."""
    return type(x).__module__.split(".")[0] == "torch" and hasattr(x, "numpy")


def as_array(x: Any) -> np.ndarray:
    """``x`` as a NumPy array: a CPU tensor's own memory (shared, no copy), else
    :func:`numpy.asarray`."""
    if is_tensor(x):
        return x.detach().cpu().numpy()
    return np.asarray(x)


def like(out: np.ndarray, x: Any) -> Any:
    """``out`` as a torch tensor sharing its memory if ``x`` is a tensor, else ``out``."""
    if is_tensor(x):
        return sys.modules["torch"].from_numpy(np.ascontiguousarray(out))
    return out
