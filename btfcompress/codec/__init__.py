"""The encode/decode pipeline: transfer, colour, light model, spatial PCA, quantisation.

* :mod:`~btfcompress.codec.stages`: the invertible stages (:class:`Transfer`,
  :class:`Colour`, :class:`SpatialPCA`, :class:`Quantizer`).
* :mod:`~btfcompress.codec.header`: :class:`FileHeader`, the one definition of
  the ``.btfc`` header keys; :func:`describe` for ``info``.
* :mod:`~btfcompress.codec.encode`: :func:`encode`, a loop over the stages.
* :mod:`~btfcompress.codec.decode`: :func:`open_compressed`, :func:`decode`,
  :func:`quantization_bound`.
* :mod:`~btfcompress.codec.streaming`: row-block tiles, texel samples, spills.

Entropy coding: each row-block tile of quantised planes is one zstd tensor
of :mod:`btfcompress.container` (lossless), so a region decodes from the
tiles that cover its rows.
"""

from __future__ import annotations

import torch

from ..models import build_light_model
from .decode import CompressedStack, decode, open_compressed, quantization_bound, reconstruct_planes
from .encode import encode, project
from .header import HEADER_VERSION, FileHeader, SourceInfo, describe
from .stages import DOMAINS, QUANT_MODES, Colour, Quantizer, SpatialPCA, Transfer
from .streaming import LEARN_ALL_BYTES, as_source

__all__ = [
    "DOMAINS",
    "HEADER_VERSION",
    "LEARN_ALL_BYTES",
    "QUANT_MODES",
    "Colour",
    "CompressedStack",
    "FileHeader",
    "PlaneQuantizer",
    "Quantizer",
    "SourceInfo",
    "SpatialPCA",
    "Transfer",
    "as_source",
    "build_light_model",
    "color_forward",
    "color_inverse",
    "decode",
    "describe",
    "encode",
    "open_compressed",
    "project",
    "quantization_bound",
    "reconstruct_planes",
    "resolve_transfer",
    "transfer_forward",
    "transfer_inverse",
]

#: The former name of :class:`Quantizer`.
PlaneQuantizer = Quantizer


def color_forward(values: torch.Tensor, color: str) -> torch.Tensor:
    """``Colour(color).forward(values)``."""
    return Colour(color).forward(values)


def color_inverse(values: torch.Tensor, color: str) -> torch.Tensor:
    """``Colour(color).inverse(values)``."""
    return Colour(color).inverse(values)


def resolve_transfer(domain: str, color_space: str) -> str:
    """``Transfer.fit(domain, color_space).name``: ``"srgb"`` or ``"linear"``."""
    return Transfer.fit(domain, color_space).name


def transfer_forward(values: torch.Tensor, transfer: str) -> torch.Tensor:
    """``Transfer(transfer).forward(values)``."""
    return Transfer(transfer).forward(values)


def transfer_inverse(values: torch.Tensor, transfer: str) -> torch.Tensor:
    """``Transfer(transfer).inverse(values)``."""
    return Transfer(transfer).inverse(values)
