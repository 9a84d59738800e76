"""Light models: one texel's values over lights <-> a short latent vector.

This is the seam between the codec and every basis family. The codec hands a
light model blocks of texels as ``(T, C, L)`` tensors (texels, channels,
lights) and stores the ``(T, P)`` latents it returns, quantised, plus the
model's :meth:`LightModel.state` (configuration and tensors: eigenvectors,
decoder weights, ...), which counts in the file's bytes.

* :class:`BasisModel` wraps any analytic :class:`~btfcompress.bases.Basis`
  (legendre-fourier, ptm, sh, hsh): latents are per-channel coefficients,
  with its own coefficient count per channel (more for luma than chroma).
* Data-driven models (``"pca"``, ``"neural"``) learn from the data first
  (:meth:`LightModel.learn`), then encode the same lights.

Latent layout of :class:`BasisModel`: channel-major, channel ``c`` holds
columns ``offsets[c] : offsets[c] + counts[c]``, each the first
``counts[c]`` functions of the basis in its coefficient order.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any, ClassVar

import torch

from .bases.base import Basis, basis_from_config
from .errors import BtfError
from .fit import FitDiagnostics, FitOperator

__all__ = [
    "BasisModel",
    "LightModel",
    "available_models",
    "load_trainer",
    "model_from_state",
    "register_model",
]

_MODELS: dict[str, type[LightModel]] = {}


class LightModel:
    """Interface of every light model.

    Shapes: ``values`` ``(T, C, L)``; ``dirs`` ``(L, 3)``; latents ``(T, P)``.
    """

    kind: ClassVar[str] = ""

    #: True if :meth:`learn` must run before :meth:`encode`.
    data_driven: ClassVar[bool] = False

    @property
    def num_latents(self) -> int:
        """P, the latent values per texel."""
        raise NotImplementedError

    @property
    def channels(self) -> int:
        raise NotImplementedError

    def learn(self, dirs: torch.Tensor, values: torch.Tensor) -> None:
        """Fit the model's own parameters to ``values`` at ``dirs`` (data-driven models)."""

    def encode(self, dirs: torch.Tensor, values: torch.Tensor) -> torch.Tensor:
        """Latents ``(T, P)`` of ``values`` ``(T, C, L)`` measured at ``dirs``."""
        raise NotImplementedError

    def decode(
        self, latents: torch.Tensor, dirs: torch.Tensor, *, dtype: torch.dtype = torch.float32
    ) -> torch.Tensor:
        """Values ``(T, C, N)`` at any ``dirs`` ``(N, 3)``, in ``dtype``."""
        raise NotImplementedError

    def state(self) -> tuple[dict[str, Any], dict[str, torch.Tensor]]:
        """JSON-able configuration (with key ``"kind"``) and the tensors needed to decode."""
        raise NotImplementedError

    @classmethod
    def from_state(cls, config: dict[str, Any], tensors: dict[str, torch.Tensor]) -> LightModel:
        raise NotImplementedError


def register_model(cls: type[LightModel]) -> type[LightModel]:
    """Class decorator: make ``cls`` rebuildable by :func:`model_from_state`."""
    _MODELS[cls.kind] = cls
    return cls


def available_models() -> list[str]:
    return sorted(_MODELS)


def model_from_state(config: dict[str, Any], tensors: dict[str, torch.Tensor]) -> LightModel:
    """Rebuild a light model from :meth:`LightModel.state` output."""
    kind = config.get("kind") if isinstance(config, dict) else None
    if kind not in _MODELS:
        raise BtfError(
            f"light model: unknown kind {kind!r}; expected one of: {', '.join(available_models())}"
        )
    return _MODELS[kind].from_state(config, tensors)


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


def load_trainer(name: str):
    """The training module installed for ``name`` (entry point group ``btfcompress.trainers``).

    Training code lives in the ``training`` package; the library finds it through
    this entry point instead of importing it, so ``btfcompress`` never depends on
    ``training`` and a third party can install its own trainer.
    """
    from importlib.metadata import entry_points

    for ep in entry_points(group="btfcompress.trainers"):
        if ep.name == name:
            return ep.load()
    raise BtfError(
        f"no trainer for {name!r} is installed (entry point group 'btfcompress.trainers'); "
        f"reinstall btfcompress: pip install -e ."
    )


#: Builders for data-driven models by basis name, set by their modules:
#: name -> callable(channels=..., num_coeffs=..., **options) -> LightModel
DATA_DRIVEN: dict[str, Callable[..., LightModel]] = {}
