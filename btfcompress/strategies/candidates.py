"""What auto searches: the candidate families, colours and data-driven sizes, and one
scored configuration (:class:`Candidate`).

Shared by the search's numerics (:mod:`btfcompress.strategies.cv`) and the policy that
chooses among the scored candidates (:mod:`btfcompress.strategies.auto`), which both
import it (and neither imports the other at module level).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from typing import Any

__all__ = [
    "COLORS",
    "DATA_DRIVEN",
    "FAMILIES",
    "PCA_EXTENSIONS",
    "TARGET_DATA_DRIVEN",
    "Candidate",
    "default_extension",
]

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
#: The ``pca`` model's extensions to unseen lights that auto scores: each PCA size is a
#: candidate with each (the same fitted model; an extension costs no bytes, it is a config
#: in the header). None is the model's default (:func:`default_extension`); the others are
#: basis configs as :class:`btfcompress.models.pca.PCAModel` takes them (``extension=``).
#: (Measured on the shared captures, docs/auto.md: hsh 2-5 are the best of every capture
#: where the default is not; legendre-fourier 2-3 with the constant and relight's rbf never
#: were.)
PCA_EXTENSIONS: list[dict[str, Any] | None] = [
    None,
    {"name": "hsh", "order": 2},
    {"name": "hsh", "order": 3},
    {"name": "hsh", "order": 4},
    {"name": "hsh", "order": 5},
]
#: The highest order of the default extension (:func:`default_extension`).
MAX_EXTENSION_ORDER = 8
#: A design whose R diagonal falls below this fraction of its largest is rank-deficient.
RANK_TOL = 1e-7
#: Leave-one-out is undefined where a light's leverage ``h_ii`` is within this of 1.
LOO_TOL = 1e-6


def default_extension(num_lights: int) -> dict[str, Any]:
    """The ``pca`` model's default extension for ``num_lights`` lights: legendre-fourier with
    the constant, of the largest order ``K <= 8`` whose next order's ``(K + 2)^2 + 1``
    functions are at most half the lights (:func:`btfcompress.models.pca.auto_extension`;
    a test checks the two agree).

    >>> default_extension(72)
    {'name': 'legendre-fourier', 'order': 4, 'constant': True, 'even': False}
    """
    order = 0
    while order < MAX_EXTENSION_ORDER and (order + 2) ** 2 + 1 <= num_lights / 2:
        order += 1
    return {"name": "legendre-fourier", "order": order, "constant": True, "even": False}


def extension_label(config: dict[str, Any]) -> str:
    """A short name of an extension config.

    >>> extension_label({"name": "hsh", "order": 3}), extension_label({"name": "rbf"})
    ('hsh K=3', 'rbf')
    """
    if config.get("name") == "rbf":
        return "rbf" if "sigma" not in config else f"rbf sigma={config['sigma']:g}"
    const = " +const" if config.get("constant") else ""
    return f"{config.get('name')} K={config.get('order')}{const}"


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

    def model_key(self) -> tuple:
        """What the fitted model is, whatever its extension to unseen lights: candidates with
        equal keys fit the captured lights alike (the same fitted estimate and file size)."""
        options = {k: v for k, v in self.options.items() if k != "extension"}
        key = (self.basis, self.order, self.num_coeffs, self.color, self.chroma_coeffs)
        return (*key, repr(sorted(options.items())))

    def label(self) -> str:
        const = " +const" if self.options.get("constant") else ""
        col = "" if self.color == "rgb" else f" {self.color}"
        chroma = f" chroma={self.chroma_coeffs}" if self.chroma_coeffs is not None else ""
        size = f"K={self.order}" if self.order is not None else f"k={self.num_coeffs}"
        ext = self.options.get("extension")
        ext = "" if ext is None else f" ext={extension_label(ext)}"
        return f"{self.basis} {size}{const}{col}{chroma}{ext}"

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
