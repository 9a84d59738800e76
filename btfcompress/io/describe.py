"""What ``btfcompress info`` reports about a light stack: headers only, unless checking."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..core.horizon import elevation_deg_array
from ..infra.errors import BtfError
from . import open_stack
from .stack import ImageStackSource

__all__ = ["describe_stack", "image_fields"]

#: .btfd value files up to this size are scanned for ``max_value`` without --check.
_CHEAP_SCAN_BYTES = 64 * 2**20


def image_fields(src) -> dict:
    """What ``info`` shows of a source's images (one view's or every view's): lights, size,
    channels, bit depth and colour space."""
    return {
        "lights": src.num_lights,
        "width": src.width,
        "height": src.height,
        "channels": src.channels,
        "bit_depth": src.bit_depth,
        "color_space": src.color_space,
    }


def describe_stack(path: str | Path, *, check: bool = False, **options) -> dict:
    """Header facts of the stack at ``path``; with ``check``, decode every image first.

    ``max_value`` is the largest stored sample on the stored full scale (an
    8-bit 255 is 1.0), before sRGB decoding or intensity division; it is
    ``None`` when only a full decode would give it and ``check`` is off.
    """
    src = open_stack(path, **options)
    elev = elevation_deg_array(src.light_dirs_array)
    max_value = None
    if isinstance(src, ImageStackSource):
        if check:
            max_value = src.check()
    else:
        values = getattr(src, "_values", None)
        if values is not None and (check or values.nbytes <= _CHEAP_SCAN_BYTES):
            max_value = float(np.max(values))
            if check and not np.isfinite(values).all():
                raise BtfError(f"{path}: values.npy holds non-finite values")
    out = {
        "path": str(path),
        "format": src.format,
        **image_fields(src),
        "elevation_deg": [round(float(elev.min()), 4), round(float(elev.max()), 4)],
        "max_value": max_value,
        "raw_bytes": src.raw_bytes(),
        "mask_texels": None if src.mask_array is None else int(src.mask_array.sum()),
        "checked": bool(check),
    }
    for key in ("view", "views"):
        if key in src.metadata:
            out[key] = src.metadata[key]
    return out
