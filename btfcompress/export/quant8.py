"""8-bit coefficient quantisation in the three conventions the RTI formats use.

Each function takes the coefficient values of one plane (any shape) and returns
the bytes plus the plane's constants, so that decoding with the format's own
formula gives back the value within half a step:

* :func:`ptm_bytes`: PTM_1.2, ``a = (byte - bias) * scale`` with an *integer*
  ``bias`` in 0..255 (error at most ``scale / 2``);
* :func:`rti_bytes`: HSH ``.rti``, ``c = byte / 255 * scale + bias`` (error at most
  ``scale / 510``);
* :func:`relight_bytes`: relight / OpenLIME, ``c = (byte / 255 - bias) * scale``
  (error at most ``scale / 510``).
"""

from __future__ import annotations

import numpy as np

__all__ = ["ptm_bytes", "relight_bytes", "rti_bytes"]


def _range(values: np.ndarray) -> tuple[float, float]:
    return float(np.min(values)), float(np.max(values))


def ptm_bytes(values: np.ndarray) -> tuple[np.ndarray, float, int]:
    """``(bytes, scale, bias)`` with ``values ~ (bytes - bias) * scale``, bias integer."""
    lo, hi = _range(values)
    lo, hi = min(lo, 0.0), max(hi, 0.0)  # the range must contain 0 for an integer bias
    if hi - lo <= 0:
        return np.zeros(values.shape, np.uint8), 1.0, 0
    scale = (hi - lo) / 255.0
    bias = int(np.clip(np.ceil(-lo / scale - 1e-9), 0, 255))
    # widen the step until both ends fit with this integer bias
    scale = max(scale, hi / (255 - bias) if bias < 255 else 0.0, -lo / bias if bias > 0 else 0.0)
    raw = np.clip(np.rint(values / scale + bias), 0, 255).astype(np.uint8)
    return raw, float(scale), bias


def rti_bytes(values: np.ndarray) -> tuple[np.ndarray, float, float]:
    """``(bytes, scale, bias)`` with ``values ~ bytes / 255 * scale + bias``."""
    lo, hi = _range(values)
    scale = hi - lo if hi > lo else 1.0
    raw = np.clip(np.rint((values - lo) / scale * 255.0), 0, 255).astype(np.uint8)
    return raw, float(scale), float(lo)


def relight_bytes(values: np.ndarray) -> tuple[np.ndarray, float, float]:
    """``(bytes, scale, bias)`` with ``values ~ (bytes / 255 - bias) * scale``."""
    raw, scale, lo = rti_bytes(values)
    return raw, scale, -lo / scale
