"""The measurement protocol, each convention defined once.

* **Held-out split** (:func:`heldout_indices`): the lights with
  ``index % HELDOUT_EVERY == HELDOUT_OFFSET`` (every fifth, from the third) are
  held out; the model is fitted on the others and scored on them.
* **Stored scale** (:func:`stored_scale`): values are compared on the source's
  own stored scale: sRGB-encoded for sRGB sources, as is for linear ones, then,
  for integer sources (8 or 16 bits), clipped to ``[0, 1]`` as any viewer or
  image file would. Float sources are not clipped.
* **PSNR** (:func:`psnr_from_mse`): ``10 log10(1 / MSE)``, peak 1.0, the MSE
  over every light, texel and channel on the stored scale; None when exact.
* **Raw bytes** (:func:`raw_bytes`): lights x texels x channels x bytes per
  stored sample (:data:`BYTES_PER_SAMPLE`), the input's own size.
* **Ratio** (:func:`compression_ratio`): raw bytes / file bytes.

>>> heldout_indices(7)
([0, 1, 3, 4, 5, 6], [2])
>>> round(psnr_from_mse(0.01), 6), raw_bytes(10, 4, 4, 3, bit_depth=8), compression_ratio(480, 48)
(20.0, 480, 10.0)
"""

from __future__ import annotations

import math

import torch

from .color import linear_to_srgb
from .errors import BtfError

__all__ = [
    "BYTES_PER_SAMPLE",
    "HELDOUT_EVERY",
    "HELDOUT_OFFSET",
    "compression_ratio",
    "heldout_indices",
    "psnr_from_mse",
    "raw_bytes",
    "stored_scale",
]

#: Bytes per stored sample by bit depth (32 = float32, 16 = uint16 or half).
BYTES_PER_SAMPLE = {8: 1, 16: 2, 32: 4}
#: The default held-out split: index % HELDOUT_EVERY == HELDOUT_OFFSET.
HELDOUT_EVERY = 5
HELDOUT_OFFSET = 2


def heldout_indices(
    num_lights: int, *, every: int = HELDOUT_EVERY, offset: int = HELDOUT_OFFSET
) -> tuple[list[int], list[int]]:
    """Light indices ``(fitted, held_out)``, holding out ``index % every == offset``."""
    if every < 2 or not 0 <= offset < every:
        raise BtfError(
            f"held-out split: expected every >= 2 and 0 <= offset < every, "
            f"got every={every}, offset={offset}"
        )
    held = [i for i in range(num_lights) if i % every == offset]
    return [i for i in range(num_lights) if i % every != offset], held


def stored_scale(values: torch.Tensor, *, color_space: str, bit_depth: int) -> torch.Tensor:
    """Linear ``values`` mapped to the source's stored scale (clipped for integer sources)."""
    out = linear_to_srgb(values) if color_space == "srgb" else values
    if bit_depth in (8, 16):
        out = out.clamp(0.0, 1.0)
    return out


def psnr_from_mse(value: float) -> float | None:
    """``10 log10(1 / mse)``; None for a perfect match (infinite PSNR, not JSON)."""
    return 10.0 * math.log10(1.0 / value) if value > 0 else None


def raw_bytes(num_lights: int, height: int, width: int, channels: int, *, bit_depth: int) -> int:
    """The input's own raw size: lights x texels x channels x bytes per stored sample."""
    if bit_depth not in BYTES_PER_SAMPLE:
        raise BtfError(f"bit_depth: expected 8, 16 or 32, got {bit_depth!r}")
    return num_lights * height * width * channels * BYTES_PER_SAMPLE[bit_depth]


def compression_ratio(raw: int, size: int) -> float:
    """Raw bytes over stored bytes."""
    return raw / size
