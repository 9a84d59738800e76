"""Colour: the sRGB transfer function and luma/chroma decorrelation.

Channels are the **last** dimension everywhere in this module.

* sRGB (IEC 61966-2-1): ``lin = s / 12.92`` for ``s <= 0.04045``, else
  ``((s + 0.055) / 1.055) ** 2.4``; the inverse uses the threshold 0.0031308.
  Written here (not through kornia) because it applies to any channel count,
  grey stacks included; the tests check it against kornia and published values.
* YCbCr: kornia's full-range BT.601 transform (offset 0.5 on chroma).
* YCoCg: the exactly invertible ``Y = R/4 + G/2 + B/4``,
  ``Co = R/2 - B/2``, ``Cg = -R/4 + G/2 - B/4``.
* The colour matrix :func:`color_matrix`: ``rgb = M y``, the inverse of the linear
  part of :func:`to_decorrelated` (the codec's colour stage, the plane gains,
  relighting and the exports all use this one).
"""

from __future__ import annotations

import torch

from ..infra.errors import BtfError

__all__ = [
    "COLOR_MODES",
    "color_matrix",
    "from_decorrelated",
    "linear_to_srgb",
    "srgb_to_linear",
    "to_decorrelated",
]

COLOR_MODES = ("rgb", "ycbcr", "ycocg")


def srgb_to_linear(encoded: torch.Tensor) -> torch.Tensor:
    """Decode sRGB values in [0, 1] to linear.

    >>> srgb_to_linear(torch.tensor([0.0, 0.5, 1.0], dtype=torch.float64))
    tensor([0.0000, 0.2140, 1.0000], dtype=torch.float64)
    """
    x = encoded
    if not x.is_floating_point() or (x.requires_grad and torch.is_grad_enabled()):
        # integers (promoted) or differentiable: no in-place steps
        return torch.where(x > 0.04045, ((x.clamp(min=0.0) + 0.055) / 1.055) ** 2.4, x / 12.92)
    # the same operations in the same order (the same bits), in one buffer: half the time
    out = x.clamp(min=0.0).add_(0.055).div_(1.055).pow_(2.4)
    return torch.where(x > 0.04045, out, x / 12.92, out=out)


def linear_to_srgb(linear: torch.Tensor) -> torch.Tensor:
    """Encode linear values in [0, 1] to sRGB (inverse of :func:`srgb_to_linear`)."""
    x = linear
    if not x.is_floating_point() or (x.requires_grad and torch.is_grad_enabled()):
        # integers (promoted) or differentiable: no in-place steps
        return torch.where(
            x > 0.0031308, 1.055 * x.clamp(min=0.0031308) ** (1 / 2.4) - 0.055, 12.92 * x
        )
    # the same operations in the same order (the same bits), in one buffer: half the time
    out = x.clamp(min=0.0031308).pow_(1 / 2.4).mul_(1.055).sub_(0.055)
    return torch.where(x > 0.0031308, out, x * 12.92, out=out)


def _kornia_channels_last(fn, x: torch.Tensor) -> torch.Tensor:
    """Apply a kornia ``(*, 3, H, W)`` colour transform to channels-last ``(..., 3)``."""
    if x.shape[-1] != 3:
        raise BtfError(f"colour decorrelation needs 3 channels, got {x.shape[-1]}")
    flat = x.reshape(-1, 3).T[None, :, :, None]  # (1, 3, M, 1)
    return fn(flat)[0, :, :, 0].T.reshape(x.shape)


def to_decorrelated(rgb: torch.Tensor, mode: str) -> torch.Tensor:
    """RGB (channels last) to ``mode`` in ``COLOR_MODES``; ``"rgb"`` is the identity."""
    if mode == "rgb":
        return rgb
    if mode == "ycbcr":
        import kornia.color  # imported on use: it adds seconds to every command's start

        return _kornia_channels_last(kornia.color.rgb_to_ycbcr, rgb)
    if mode == "ycocg":
        r, g, b = rgb.unbind(-1)
        return torch.stack([r / 4 + g / 2 + b / 4, r / 2 - b / 2, -r / 4 + g / 2 - b / 4], -1)
    raise BtfError(f"color: expected one of {', '.join(COLOR_MODES)}, got {mode!r}")


def from_decorrelated(values: torch.Tensor, mode: str) -> torch.Tensor:
    """Inverse of :func:`to_decorrelated`.

    >>> x = torch.rand(5, 3, dtype=torch.float64)
    >>> all(torch.allclose(from_decorrelated(to_decorrelated(x, m), m), x) for m in COLOR_MODES)
    True
    """
    if mode == "rgb":
        return values
    if mode == "ycbcr":
        import kornia.color

        return _kornia_channels_last(kornia.color.ycbcr_to_rgb, values)
    if mode == "ycocg":
        y, co, cg = values.unbind(-1)
        t = y - cg
        return torch.stack([t + co, y + cg, t - co], -1)
    raise BtfError(f"color: expected one of {', '.join(COLOR_MODES)}, got {mode!r}")


def color_matrix(mode: str, channels: int = 3) -> torch.Tensor:
    """``M`` ``(C, C)`` float64 with ``rgb = M y`` for the decorrelated channels ``y``.

    The inverse of the linear part of :func:`to_decorrelated` (taken at RGB inputs
    in ``[0, 1]``, where no transform clamps; the offset, YCbCr's 0.5 on chroma,
    removed); the identity of ``channels`` channels for ``"rgb"``.

    >>> m = color_matrix("ycbcr")
    >>> round(float(m[0, 2]), 3)  # R = Y + 1.403 (Cr - 0.5)
    1.403
    >>> y = torch.tensor([0.5, 0.1, -0.2], dtype=torch.float64)
    >>> zero = to_decorrelated(torch.zeros(1, 3, dtype=torch.float64), "ycbcr")[0]
    >>> bool(torch.allclose(to_decorrelated(m @ y, "ycbcr") - zero, y))
    True
    >>> color_matrix("rgb", 1).tolist()
    [[1.0]]
    """
    if mode == "rgb":
        return torch.eye(channels, dtype=torch.float64)
    eye = torch.eye(3, dtype=torch.float64)
    zero = to_decorrelated(torch.zeros(1, 3, dtype=torch.float64), mode)[0]
    forward = (to_decorrelated(eye, mode) - zero).T  # y = T rgb
    return torch.linalg.inv(forward)
