"""Polynomial texture maps (Malzbender, Gelb and Wolters, SIGGRAPH 2001).

Basis ``"ptm"``: the biquadratic in the projected light direction
``(lu, lv) = (lx, ly)`` of the unit light vector, six terms in this column
order (constant first), labels as shown:

    [1, lu, lv, lu^2, lu*lv, lv^2]  ->  "1", "u", "v", "uu", "uv", "vv"

(Malzbender's paper orders them ``a0..a5 = lu^2, lv^2, lu lv, lu, lv, 1``; the
order here puts the constant first so that nested truncation keeps it.) The
functions are not orthogonal; fits go through the project's float64 QR.
``order=n`` (default 2, the PTM) generalises to every monomial ``u^i v^j`` with
``i + j <= n``, by total degree, then by decreasing power of ``u``:
``(n + 1)(n + 2) / 2`` terms.

Light model ``"ptm-lrgb"`` (:class:`PTMLRGBModel`): the LRGB convention, one
luminance PTM per texel plus a per-texel colour ("chroma"):

* luminance at light ``i``: ``Y_i = mean_c v_{c,i}`` (the plain mean of the
  channels, so a grey texel has chroma 1 in every channel);
* chroma of channel ``c``: ``chroma_c = sum_i v_{c,i} Y_i / sum_i Y_i^2``, the
  least-squares scale of ``Y`` onto channel ``c`` over the lights (1 where
  ``Y`` is zero at every light). The chroma values average to 1 over channels;
* latents per texel, in this order: the 6 PTM coefficients of ``Y`` (float64
  least squares), then the ``C`` chroma values (9 for RGB);
* decode: ``v_c(d) = chroma_c * sum_k a_k ptm_k(d)``.
"""

from __future__ import annotations

from typing import Any

import torch

from ..errors import BtfError
from ..fit import FitOperator
from ..lightmodel import DATA_DRIVEN, LightModel, register_model
from .base import Basis, check_dirs, register_basis

__all__ = ["PTM", "PTMLRGBModel", "build_ptm_lrgb"]


def ptm_terms(order: int) -> list[tuple[int, int]]:
    """The ``(i, j)`` exponents of ``u^i v^j``, in column order.

    >>> ptm_terms(2)
    [(0, 0), (1, 0), (0, 1), (2, 0), (1, 1), (0, 2)]
    """
    return [(i, k - i) for k in range(order + 1) for i in range(k, -1, -1)]


@register_basis
class PTM(Basis):
    """The six-term biquadratic PTM basis (module docstring).

    >>> d = torch.tensor([[0.6, 0.0, 0.8]], dtype=torch.float64)
    >>> PTM().evaluate(d)
    tensor([[1.0000, 0.6000, 0.0000, 0.3600, 0.0000, 0.0000]], dtype=torch.float64)
    """

    name = "ptm"

    def __init__(self, order: int = 2):
        if not isinstance(order, int) or isinstance(order, bool) or order < 0:
            raise BtfError(f"ptm: order must be an integer >= 0, got {order!r}")
        self.order = order
        self._terms = ptm_terms(order)

    @property
    def labels(self) -> list:
        return ["u" * i + "v" * j or "1" for i, j in self._terms]

    def to_config(self) -> dict:
        return {"name": self.name, "order": self.order}

    def evaluate(self, dirs: torch.Tensor) -> torch.Tensor:
        """Values at ``dirs``.

        Parameters
        ----------
        dirs : (N, 3) torch.Tensor
            Directions (normalised here); the output has their dtype.

        Returns
        -------
        values : (N, (order + 1)(order + 2) / 2) torch.Tensor
        """
        dirs = check_dirs(dirs, self.name)
        unit = dirs / torch.linalg.vector_norm(dirs, dim=-1, keepdim=True)
        u, v = unit[:, 0], unit[:, 1]
        pu, pv = [torch.ones_like(u)], [torch.ones_like(v)]
        for _ in range(self.order):
            pu.append(pu[-1] * u)
            pv.append(pv[-1] * v)
        return torch.stack([pu[i] * pv[j] for i, j in self._terms], dim=1)


@register_model
class PTMLRGBModel(LightModel):
    """LRGB PTM: one luminance PTM and per-texel chroma (module docstring).

    Parameters
    ----------
    channels : int
        C >= 1 (3 for RGB); latents per texel ``6 + C``.
    ridge : float
        Ridge of the luminance fit.

    >>> from btfcompress import directions
    >>> m = PTMLRGBModel(channels=3)
    >>> d = directions.fibonacci_hemisphere(30)
    >>> grey = PTM().evaluate(d) @ torch.arange(1.0, 7.0, dtype=torch.float64)
    >>> v = torch.stack([grey, 2 * grey, 3 * grey])[None]  # (1, 3, 30)
    >>> lat = m.encode(d, v)
    >>> lat.shape, [round(float(c), 6) for c in lat[0, 6:]]
    (torch.Size([1, 9]), [0.5, 1.0, 1.5])
    >>> bool(torch.allclose(m.decode(lat, d, dtype=torch.float64), v))
    True
    """

    kind = "ptm-lrgb"
    data_driven = False

    def __init__(self, *, channels: int = 3, ridge: float = 0.0):
        if not isinstance(channels, int) or channels < 1:
            raise BtfError(f"ptm-lrgb: channels must be an integer >= 1, got {channels!r}")
        self._channels, self.ridge = channels, float(ridge)
        self.basis = PTM()
        self._operators: dict[tuple, FitOperator] = {}

    @property
    def num_latents(self) -> int:
        return 6 + self._channels

    @property
    def channels(self) -> int:
        return self._channels

    def _operator(self, dirs: torch.Tensor) -> FitOperator:
        key = (dirs.shape[0], hash(dirs.to(torch.float64).numpy().tobytes()))
        if key not in self._operators:
            self._operators[key] = FitOperator(self.basis, dirs, ridge=self.ridge)
        return self._operators[key]

    def encode(self, dirs: torch.Tensor, values: torch.Tensor) -> torch.Tensor:
        """Latents ``(T, 6 + C)``: luminance PTM coefficients, then chroma; float64."""
        if values.ndim != 3 or values.shape[1] != self._channels:
            raise BtfError(f"values: expected (T, {self._channels}, L), got {tuple(values.shape)}")
        v = values.to(torch.float64)
        lum = v.mean(dim=1)  # (T, L)
        energy = lum.square().sum(dim=1, keepdim=True)  # (T, 1)
        dot = torch.einsum("tcl,tl->tc", v, lum)
        tiny = energy <= 1e-300
        chroma = torch.where(tiny, torch.ones_like(dot), dot / torch.where(tiny, 1.0, energy))
        coeffs = self._operator(dirs).apply(lum)
        return torch.cat([coeffs, chroma], dim=1)

    def decode(
        self, latents: torch.Tensor, dirs: torch.Tensor, *, dtype: torch.dtype = torch.float32
    ) -> torch.Tensor:
        """Values ``(T, C, N)`` at ``dirs`` ``(N, 3)``: chroma times the luminance PTM."""
        if latents.ndim != 2 or latents.shape[1] != self.num_latents:
            raise BtfError(f"latents: expected (T, {self.num_latents}), got {tuple(latents.shape)}")
        check_dirs(dirs, self.kind)
        lat = latents.to(dtype)
        lum = lat[:, :6] @ self.basis.evaluate(dirs.to(dtype)).T  # (T, N)
        return lat[:, 6:, None] * lum[:, None, :]

    def state(self) -> tuple[dict[str, Any], dict[str, torch.Tensor]]:
        return {"kind": self.kind, "channels": self._channels, "ridge": self.ridge}, {}

    @classmethod
    def from_state(cls, config: dict[str, Any], tensors: dict[str, torch.Tensor]) -> PTMLRGBModel:
        return cls(channels=int(config["channels"]), ridge=float(config.get("ridge", 0.0)))


def build_ptm_lrgb(
    *, channels: int, num_coeffs: int | None = None, ridge: float = 0.0, **options: Any
) -> PTMLRGBModel:
    """Builder for :data:`btfcompress.lightmodel.DATA_DRIVEN` ``["ptm-lrgb"]``.

    ``num_coeffs`` is the latent count per texel, ``6 + channels`` (9 for RGB);
    ``None`` means that.
    """
    if num_coeffs is not None and int(num_coeffs) != 6 + channels:
        raise BtfError(
            f"ptm-lrgb: --coeffs must be {6 + channels} (6 luminance PTM "
            f"coefficients + {channels} chroma values), got {num_coeffs}"
        )
    if options:
        raise BtfError(f"ptm-lrgb: unknown option(s) {', '.join(sorted(options))}")
    return PTMLRGBModel(channels=channels, ridge=ridge)


DATA_DRIVEN["ptm-lrgb"] = build_ptm_lrgb
