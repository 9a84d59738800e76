"""What auto searches: the candidate families, colours and data-driven sizes, and one
scored configuration (:class:`Candidate`).

Shared by the search's numerics (:mod:`btfcompress.strategies.cv`) and the policy that
chooses among the scored candidates (:mod:`btfcompress.strategies.auto`), which both
import it (and neither imports the other at module level).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from typing import Any

__all__ = ["COLORS", "DATA_DRIVEN", "FAMILIES", "TARGET_DATA_DRIVEN", "Candidate"]

#: (basis, options, orders) searched; legendre-fourier with and without the constant.
FAMILIES: list[tuple[str, dict[str, Any], list[int]]] = [
    ("legendre-fourier", {}, [1, 2, 3, 4, 5, 6]),
    ("legendre-fourier", {"constant": True}, [1, 2, 3, 4, 5, 6]),
    ("hsh", {}, [1, 2, 3, 4, 5]),
    ("ptm", {}, [1, 2]),
]
#: Colour candidates: (color, chroma count rule); None keeps luma's count.
#: (color, chroma order): None gives chroma luma's coefficients; an int, that order's count.
#: Data-driven candidates, scored by real encodes of the texel sample per fold.
DATA_DRIVEN: list[tuple[str, list[int]]] = [("pca", [3, 6, 9, 12])]
#: (YCbCr with luma's count spans the same space as RGB, so it is not a candidate.)
COLORS: list[tuple[str, int | None]] = [("rgb", None), ("ycbcr", 1), ("ycbcr", 2)]
#: Data-driven sizes scored only for a target or a budget (the default's knee rule
#: would otherwise pick files larger than needed).
TARGET_DATA_DRIVEN: list[tuple[str, list[int]]] = [("pca", [16, 20, 24])]
#: A design whose R diagonal falls below this fraction of its largest is rank-deficient.
RANK_TOL = 1e-7
#: Leave-one-out is undefined where a light's leverage ``h_ii`` is within this of 1.
LOO_TOL = 1e-6


@dataclass
class Candidate:
    """One scored configuration."""

    basis: str
    order: int | None  # None: a data-driven model of ``num_coeffs`` latents
    options: dict[str, Any]
    color: str
    chroma_coeffs: int | None
    num_coeffs: int  # per texel, all channels
    cv_psnr_db: float | None = None
    fit_psnr_db: float | None = None
    quant_mse: float = 0.0
    cv_fold_psnr_db: list = field(default_factory=list)

    def label(self) -> str:
        const = " +const" if self.options.get("constant") else ""
        col = "" if self.color == "rgb" else f" {self.color}"
        chroma = f" chroma={self.chroma_coeffs}" if self.chroma_coeffs is not None else ""
        size = f"K={self.order}" if self.order is not None else f"k={self.num_coeffs}"
        return f"{self.basis} {size}{const}{col}{chroma}"

    def settings(self, base):
        """``base`` (an :class:`~btfcompress.settings.EncodeSettings`) with this candidate's
        light model and colour."""
        return base.replace(
            basis=self.basis,
            order=self.order,
            coeffs=None if self.order is not None else self.num_coeffs,
            model_options=dict(self.options) or None,
            constant=False,
            color=self.color,
            chroma_coeffs=self.chroma_coeffs,
        )

    def to_dict(self) -> dict[str, Any]:
        return {"label": self.label(), **asdict(self)}
