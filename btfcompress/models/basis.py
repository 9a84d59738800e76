"""The light model of an analytic basis: per-channel least-squares coefficients.

Latent layout: channel-major, channel ``c`` holds columns
``offsets[c] : offsets[c] + counts[c]``, each the first ``counts[c]`` functions
of the basis in its coefficient order.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import torch

from ..bases.base import Basis, basis_from_config
from ..errors import BtfError
from ..fit import FitDiagnostics, FitOperator, check_finite
from .base import LightModel, register_model

__all__ = ["BasisModel"]


class _FirstColumns(Basis):
    """The first ``count`` functions of another basis (a nested truncation)."""

    name = "first-columns"

    def __init__(self, basis: Basis, count: int):
        self.basis, self.count = basis, count

    @property
    def labels(self) -> list:
        return self.basis.labels[: self.count]

    def evaluate(self, dirs: torch.Tensor) -> torch.Tensor:
        return self.basis.evaluate(dirs)[:, : self.count]

    def to_config(self) -> dict:
        return {"name": self.name, "basis": self.basis.to_config(), "count": self.count}


@register_model
class BasisModel(LightModel):
    """Per-channel least-squares coefficients in an analytic basis.

    Parameters
    ----------
    basis : Basis
    counts : sequence of int
        Coefficients per channel, each ``<= basis.num_coeffs``.
    ridge : float
        Passed to the fit.

    >>> from btfcompress import get_basis, directions
    >>> m = BasisModel(get_basis("legendre-fourier", order=2), counts=[9, 4, 4])
    >>> d = directions.fibonacci_hemisphere(40)
    >>> v = torch.rand(5, 3, 40)
    >>> m.encode(d, v).shape, m.decode(m.encode(d, v), d).shape
    (torch.Size([5, 17]), torch.Size([5, 3, 40]))
    """

    kind = "basis"

    def __init__(self, basis: Basis, counts: Sequence[int], *, ridge: float = 0.0):
        counts = [int(c) for c in counts]
        if not counts or any(c < 1 or c > basis.num_coeffs for c in counts):
            raise BtfError(
                f"coefficient counts {counts}: each must be in 1..{basis.num_coeffs} for {basis!r}"
            )
        self.basis, self.counts, self.ridge = basis, counts, float(ridge)
        self.offsets = [sum(counts[:c]) for c in range(len(counts))]
        self._operators: dict[tuple, FitOperator] = {}

    @property
    def num_latents(self) -> int:
        return sum(self.counts)

    @property
    def channels(self) -> int:
        return len(self.counts)

    def operator(self, dirs: torch.Tensor, count: int) -> FitOperator:
        """The cached fit operator for the first ``count`` functions at ``dirs``."""
        key = (count, dirs.shape[0], hash(dirs.to(torch.float64).numpy().tobytes()))
        if key not in self._operators:
            sub = self.basis if count == self.basis.num_coeffs else _FirstColumns(self.basis, count)
            self._operators[key] = FitOperator(sub, dirs, ridge=self.ridge)
        return self._operators[key]

    @property
    def per_channel_counts(self) -> list[int]:
        return list(self.counts)

    def check_fit(self, dirs: torch.Tensor) -> None:
        for count in sorted(set(self.counts)):
            self.operator(dirs, count)

    def encode_planes(self, dirs: torch.Tensor, values: torch.Tensor) -> torch.Tensor:
        """One float32 product ``matrix (K, L) @ values (L, H W C)`` per distinct count.

        The same work as one matmul, on the stack as it lies in memory (no copy).
        """
        num_lights, h, w, c = values.shape
        flat = values.reshape(num_lights, h * w * c)
        if flat.dtype != torch.float32:
            flat = flat.to(torch.float32)
        planes = torch.empty(self.num_latents, h * w, dtype=torch.float32)
        for count in sorted(set(self.counts)):
            matrix = self.operator(dirs, count).matrix.to(torch.float32)
            out = torch.matmul(matrix, flat).view(count, h * w, c)
            if all(k == count for k in self.counts):  # one reordering copy, not C
                planes.view(c, count, h * w).copy_(out.permute(2, 0, 1))
                break
            for ch, k in enumerate(self.counts):
                if k == count:
                    planes[self.offsets[ch] : self.offsets[ch] + k] = out[:, :, ch]
        # NaN and Inf propagate through a sum: one cheap pass instead of isfinite()
        if not math.isfinite(float(planes.sum())):
            check_finite(values, "input values")
            raise BtfError("input values: the projection overflowed float32")
        return planes.view(self.num_latents, h, w)

    def decode_planes(self, flat: torch.Tensor, dirs: torch.Tensor) -> torch.Tensor:
        design = self.basis.evaluate(dirs.to(torch.float64)).to(torch.float32)
        parts = [
            torch.matmul(design[:, :k], flat[o : o + k]) for o, k in zip(self.offsets, self.counts)
        ]
        return torch.stack(parts, dim=-1)  # (N, T, C)

    def error_bound(self, dirs: torch.Tensor, latent_error: torch.Tensor) -> torch.Tensor:
        """``sum_k |A[l, k]| e_(c, k)`` per light and channel, ``A`` the design matrix."""
        design = self.basis.evaluate(dirs.to(torch.float64)).abs()
        return torch.stack(
            [design[:, :k] @ latent_error[o : o + k] for o, k in zip(self.offsets, self.counts)],
            dim=1,
        )

    def diagnostics(self, dirs: torch.Tensor) -> list[FitDiagnostics]:
        """Fit diagnostics per channel at ``dirs``."""
        return [self.operator(dirs, c).diagnostics for c in self.counts]

    def encode(
        self, dirs: torch.Tensor, values: torch.Tensor, *, dtype: torch.dtype = torch.float64
    ) -> torch.Tensor:
        if values.ndim != 3 or values.shape[1] != self.channels:
            raise BtfError(f"values: expected (T, {self.channels}, L), got {tuple(values.shape)}")
        parts = [
            self.operator(dirs, k).apply(values[:, c], dtype=dtype)
            for c, k in enumerate(self.counts)
        ]
        return torch.cat(parts, dim=1)

    def decode(
        self, latents: torch.Tensor, dirs: torch.Tensor, *, dtype: torch.dtype = torch.float32
    ) -> torch.Tensor:
        if latents.ndim != 2 or latents.shape[1] != self.num_latents:
            raise BtfError(f"latents: expected (T, {self.num_latents}), got {tuple(latents.shape)}")
        design = self.basis.evaluate(dirs.to(dtype))  # (N, K)
        out = [
            latents[:, o : o + k].to(dtype) @ design[:, :k].T
            for o, k in zip(self.offsets, self.counts)
        ]
        return torch.stack(out, dim=1)

    def state(self) -> tuple[dict[str, Any], dict[str, torch.Tensor]]:
        return (
            {
                "kind": self.kind,
                "basis": self.basis.to_config(),
                "counts": self.counts,
                "ridge": self.ridge,
            },
            {},
        )

    @classmethod
    def from_state(cls, config: dict[str, Any], tensors: dict[str, torch.Tensor]) -> BasisModel:
        return cls(basis_from_config(config["basis"]), config["counts"], ridge=config["ridge"])
