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

The LRGB light model built on it is :mod:`btfcompress.models.ptm_lrgb`.
"""

from __future__ import annotations

import torch

from ..core.design import ptm_terms
from ..core.directions import UnitFrame
from .base import Basis, check_order, register_basis

__all__ = ["PTM", "ptm_terms"]


@register_basis
class PTM(Basis):
    """The six-term biquadratic PTM basis (module docstring).

    >>> d = torch.tensor([[0.6, 0.0, 0.8]], dtype=torch.float64)
    >>> PTM().evaluate(d)
    tensor([[1.0000, 0.6000, 0.0000, 0.3600, 0.0000, 0.0000]], dtype=torch.float64)
    """

    name = "ptm"

    def __init__(self, order: int = 2):
        self.order = check_order(order, self.name)
        self._terms = ptm_terms(order)

    @property
    def labels(self) -> list:
        return ["u" * i + "v" * j or "1" for i, j in self._terms]

    def to_config(self) -> dict:
        return {"name": self.name, "order": self.order}

    def _evaluate(self, f: UnitFrame) -> torch.Tensor:
        """Values ``(N, (order + 1)(order + 2) / 2)`` on the frame ``f``."""
        unit = f.unit
        u, v = unit[:, 0], unit[:, 1]
        pu, pv = [torch.ones_like(u)], [torch.ones_like(v)]
        for _ in range(self.order):
            pu.append(pu[-1] * u)
            pv.append(pv[-1] * v)
        return torch.stack([pu[i] * pv[j] for i, j in self._terms], dim=1)
