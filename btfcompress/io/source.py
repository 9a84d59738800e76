"""Lazy access to a light stack on disk.

Every reader in :mod:`btfcompress.io` returns a :class:`StackSource`: the
header (light directions, size, colour space, bit depth) is read at once,
texel values only on request, a block of image rows at a time. A stack larger
than memory is encoded by walking :meth:`StackSource.iter_row_blocks`.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass, field
from typing import Any

import torch

from ..btf import BTF


@dataclass
class StackSource:
    """Header of a stack plus a way to read its rows.

    Subclasses implement :meth:`read_rows`; :meth:`read` loads everything.
    """

    path: str
    format: str
    light_dirs: torch.Tensor  # (L, 3) float64 unit
    height: int
    width: int
    channels: int
    color_space: str  # of the stored samples: "srgb" or "linear"
    bit_depth: int  # of the stored samples: 8, 16 or 32
    metadata: dict[str, Any] = field(default_factory=dict)
    mask: torch.Tensor | None = None

    @property
    def num_lights(self) -> int:
        return int(self.light_dirs.shape[0])

    def raw_bytes(self) -> int:
        """lights x texels x channels x bytes per stored sample."""
        from ..protocol import raw_bytes

        return raw_bytes(
            self.num_lights, self.height, self.width, self.channels, bit_depth=self.bit_depth
        )

    def read_rows(self, y0: int, y1: int) -> torch.Tensor:
        """Linear float32 values of image rows ``[y0, y1)``: ``(L, y1 - y0, W, C)``."""
        raise NotImplementedError

    def iter_row_blocks(self, rows: int) -> Iterator[tuple[int, int, torch.Tensor]]:
        """Yield ``(y0, y1, values)`` blocks of at most ``rows`` image rows."""
        for y0 in range(0, self.height, rows):
            y1 = min(self.height, y0 + rows)
            yield y0, y1, self.read_rows(y0, y1)

    def read(self) -> BTF:
        """The whole stack as a :class:`~btfcompress.btf.BTF`."""
        values = self.read_rows(0, self.height)
        return BTF(
            values=values,
            light_dirs=self.light_dirs,
            color_space=self.color_space,
            bit_depth=self.bit_depth,
            mask=self.mask,
            metadata={"format": self.format, "source": self.path, **self.metadata},
        )
