"""``EncodeSettings``: every option of an encode, typed, with its defaults and checks, once.

An encode is described by one frozen :class:`EncodeSettings`; :func:`btfcompress.compress`
takes it and chooses the strategy, engine and view layout (:mod:`btfcompress.compress`).
:meth:`EncodeSettings.validate` checks the settings on their own (before any input is
opened) and raises a :class:`SettingError`: one line that names the field (``max_bytes``,
not a command-line flag; the CLI translates field names to its flags).

>>> s = EncodeSettings(basis="hsh", order=2, max_bytes=50_000)
>>> s.strategy
'fixed'
>>> s.replace(basis=None, order=None).strategy
'auto'
>>> EncodeSettings(basis="hsh", order=2, max_bytes=10, target_psnr=30).validate()
Traceback (most recent call last):
...
btfcompress.settings.SettingError: target_psnr and max_bytes: give only one (a quality ...
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from typing import Any

from .infra.errors import BtfError

__all__ = ["CODING_FIELDS", "DEFAULTS", "GROUPS", "EncodeSettings", "SettingError", "check_coding"]

#: The codecs of image-coded planes, the quantised storage modes, the colour and domain
#: choices, the texel-order modes and the engines (the CLI's choices come from here).
QUANTS = ("f32", "f16", "u16", "u8")
COLORS = ("rgb", "ycbcr", "ycocg")
DOMAINS = ("stored", "linear")
TEXEL_ORDERS = ("off", "auto", "always")
ENGINES = ("auto", "torch", "numpy")
#: JPEG XL effort range (the codec's own default is 3).
EFFORTS = (1, 9)
#: The order of a basis given without one: ``ptm`` is biquadratic (order 2) unless told
#: otherwise; ``ptm-lrgb`` is order 2 only (:data:`FIXED_ORDER`).
DEFAULT_ORDER = {"ptm": 2, "ptm-lrgb": 2}
FIXED_ORDER = {"ptm-lrgb": 2}


class SettingError(BtfError):
    """A bad encode setting: one line naming the field(s) in ``fields``."""

    def __init__(self, message: str, *fields: str):
        super().__init__(message)
        self.fields = fields


@dataclass(frozen=True)
class EncodeSettings:
    """Every option of an encode (see ``docs/encode-settings.md`` for the table).

    Model: ``basis`` (``"auto"``: chosen by cross-validation; None, the default: ``"auto"``,
    on every layout), ``order`` or ``coeffs``,
    ``chroma_coeffs`` (the two chroma channels of ``color`` ycbcr/ycocg), ``constant``
    (legendre-fourier's constant term), ``model_options`` (a basis's or model's options),
    ``ridge``. Coding: ``quant`` (quantised zstd planes instead of image coding),
    ``codec``, ``coding_loss`` (dB), ``lossless``, ``codec_effort``, ``texel_orders``.
    Colour and domain: ``color``, ``domain``. Spatial stage: ``spatial_rank`` or
    ``spatial_energy``, ``spatial_block``. ``tile_rows``. Targets: ``target_psnr`` (dB,
    fitted lights; ``cv``: on the cross-validated estimate), ``max_bytes``. Scene:
    ``scene`` (a path or a :class:`btfcompress.lighting.scene.Scene`), ``scene_tol``. Views:
    ``all_views``, ``view_rank``, ``view_energy``. Inverse lighting: ``light_errors``
    (store the model's error at unseen lights with that many modes, for
    :mod:`btfcompress.lighting.inverse`). Where it runs: ``engine``, ``workers``
    (a local Dask cluster) or ``dask`` (a scheduler address).
    """

    # model
    basis: str | None = None
    order: int | None = None
    coeffs: int | None = None
    chroma_coeffs: int | None = None
    constant: bool = False
    model_options: dict[str, Any] | None = None
    ridge: float = 0.0
    # coding
    quant: str | None = None
    codec: str = "jpegxl"
    coding_loss: float = 0.2
    lossless: bool = False
    codec_effort: int | None = None
    texel_orders: str = "off"
    # colour and domain
    color: str = "rgb"
    domain: str = "stored"
    # spatial stage and tiles
    spatial_rank: int | None = None
    spatial_energy: float | None = None
    spatial_block: int = 4
    tile_rows: int | None = None
    # targets
    target_psnr: float | None = None
    cv: bool = False
    max_bytes: int | None = None
    # scene
    scene: Any = None
    scene_tol: float | None = None
    # views
    all_views: bool = False
    view_rank: int | None = None
    view_energy: float | None = None
    # inverse lighting: the model's error at unseen lights, stored for ``btfcompress light``
    light_errors: int | None = None
    # where it runs
    engine: str = "auto"
    workers: int | None = None
    dask: str | None = None
    #: internal knobs of the strategies (not user options): ``coding_mse``, auto's cap on
    #: a trial's coding MSE (:func:`btfcompress.codec.coded.coding_target`)
    extra: dict[str, Any] = field(default_factory=dict, compare=False, repr=False)

    # ------------------------------------------------------------------ derived

    @property
    def strategy(self) -> str:
        """``"scene"`` (a scene is given), ``"auto"`` (``basis="auto"``) or ``"fixed"``."""
        if self.scene is not None:
            return "scene"
        return "auto" if self.basis in (None, "auto") else "fixed"

    @property
    def spatial(self) -> bool:
        """Whether the spatial PCA stage is on."""
        return self.spatial_rank is not None or self.spatial_energy is not None

    @property
    def remote(self) -> bool:
        """Whether the work is spread over Dask workers."""
        return self.workers is not None or self.dask is not None

    @property
    def options(self) -> dict[str, Any]:
        """The light model's options, ``constant`` included."""
        out = dict(self.model_options or {})
        if self.constant:
            out["constant"] = True
        return out

    def size(self) -> tuple[int | None, int | None]:
        """``(order, coeffs)`` as the model builder takes them (a fixed order filled in)."""
        order, coeffs = self.order, self.coeffs
        if self.basis in DEFAULT_ORDER and order is None and coeffs is None:
            order = DEFAULT_ORDER[self.basis]
        return order, coeffs

    def replace(self, **changes: Any) -> EncodeSettings:
        """A copy with ``changes`` (unknown names refused)."""
        unknown = sorted(set(changes) - set(DEFAULTS) - {"extra"})
        if unknown:
            raise SettingError(f"{unknown[0]}: not an encode setting", unknown[0])
        return dataclasses.replace(self, **changes)

    def changed(self) -> dict[str, Any]:
        """The fields that differ from their defaults."""
        return {k: getattr(self, k) for k, v in DEFAULTS.items() if getattr(self, k) != v}

    # --------------------------------------------------------------- validation

    def validate(self) -> EncodeSettings:
        """Check the settings on their own (no input needed); return them.

        Raises
        ------
        SettingError
            One line naming the field(s) and what was expected.
        """
        for check in (_check_choices, _check_numbers, _check_model):
            check(self)
        coding = {name: getattr(self, name) for name in CODING_FIELDS}
        check_coding(coding, strategy=self.strategy, spatial=self.spatial)
        _check_combinations(self)
        return self


#: The fields of the coding stage and its targets: :func:`check_coding` checks them alone.
CODING_FIELDS = (
    "quant",
    "codec",
    "coding_loss",
    "lossless",
    "codec_effort",
    "texel_orders",
    "target_psnr",
    "max_bytes",
)


def check_coding(
    fields: dict[str, Any], *, strategy: str = "fixed", spatial: bool = False
) -> dict[str, Any]:
    """Check the coding fields on their own; return them with the defaults filled in.

    The checks :meth:`EncodeSettings.validate` makes of :data:`CODING_FIELDS` (the same
    one-line :class:`SettingError`), for a path that takes them without the rest of an
    encode's settings (the multi-view encoder). ``strategy`` (``"fixed"``: a quantised
    file cannot meet a target; ``"auto"`` meets it by its choice of model) and
    ``spatial`` (the spatial PCA stage is on) are what the checks need of the rest.

    >>> check_coding({"quant": "u8", "codec": "zstd"})
    Traceback (most recent call last):
    ...
    btfcompress.settings.SettingError: codec: is for image-coded planes; it does not combine ...
    >>> check_coding({"codec": "zstd"})["coding_loss"]
    0.2
    """
    unknown = sorted(set(fields) - set(CODING_FIELDS))
    if unknown:
        _fail(f"{unknown[0]}: not a coding setting", unknown[0])
    c = {**{name: DEFAULTS[name] for name in CODING_FIELDS}, **fields}
    _check_choice("quant", c["quant"], (None, *QUANTS))
    _check_choice("codec", c["codec"], tuple(_codecs()))
    _check_choice("texel_orders", c["texel_orders"], TEXEL_ORDERS)
    _positive_int("max_bytes", c["max_bytes"])
    _finite("coding_loss", c["coding_loss"], 0.0)
    _finite("target_psnr", c["target_psnr"], 0.0)
    if c["codec_effort"] is not None:
        low, high = EFFORTS
        effort = c["codec_effort"]
        if not isinstance(effort, int) or isinstance(effort, bool) or not low <= effort <= high:
            _fail(
                f"codec_effort: expected an integer {low}..{high}, got {effort!r}", "codec_effort"
            )
    _check_coding_rules(c, strategy, spatial)
    if c["target_psnr"] is not None and c["max_bytes"] is not None:
        _fail(
            "target_psnr and max_bytes: give only one (a quality target or a size limit)",
            "target_psnr",
            "max_bytes",
        )
    return c


def _codecs():
    """The plane codecs' registry (:data:`btfcompress.codec.planes.codecs.CODECS`: a third
    party's :func:`~btfcompress.codec.planes.codecs.register_codec` adds to it)."""
    from .codec.planes.codecs import CODECS

    return CODECS


def _fail(message: str, *fields: str):
    raise SettingError(message, *fields)


def _check_choice(name: str, value: Any, allowed: tuple) -> None:
    if value not in allowed:
        shown = ", ".join(str(a) for a in allowed if a is not None)
        _fail(f"{name}: expected one of {shown}, got {value!r}", name)


def _check_choices(s: EncodeSettings) -> None:
    for name, allowed in (("color", COLORS), ("domain", DOMAINS), ("engine", ENGINES)):
        _check_choice(name, getattr(s, name), allowed)
    if s.basis is not None and (not isinstance(s.basis, str) or not s.basis):
        _fail(f"basis: expected a basis name, got {s.basis!r}", "basis")


def _positive_int(name: str, value: Any, low: int = 1) -> None:
    if value is None:
        return
    if not isinstance(value, int) or isinstance(value, bool) or value < low:
        _fail(f"{name}: expected an integer >= {low}, got {value!r}", name)


def _finite(name: str, value: Any, low: float, high: float | None = None) -> None:
    if value is None:
        return
    ok = isinstance(value, (int, float)) and not isinstance(value, bool)
    ok = ok and math.isfinite(value) and value > low and (high is None or value < high)
    if not ok:
        span = f"in ({low:g}, {high:g})" if high is not None else f"> {low:g}"
        _fail(f"{name}: expected a finite number {span}, got {value!r}", name)


def _check_numbers(s: EncodeSettings) -> None:
    for name in ("order", "coeffs", "chroma_coeffs", "spatial_rank", "tile_rows"):
        _positive_int(name, getattr(s, name), 0 if name == "order" else 1)
    _positive_int("workers", s.workers)
    _positive_int("view_rank", s.view_rank, 0)
    _positive_int("light_errors", s.light_errors, 0)
    _positive_int("spatial_block", s.spatial_block)
    _finite("spatial_energy", s.spatial_energy, 0.0, 1.0 + 1e-12)
    _finite("view_energy", s.view_energy, 0.0, 1.0 + 1e-12)
    _finite("scene_tol", s.scene_tol, 0.0, 1.0)
    ridge = s.ridge
    if not (isinstance(ridge, (int, float)) and math.isfinite(ridge) and ridge >= 0):
        _fail(f"ridge: expected a finite number >= 0, got {ridge!r}", "ridge")


def _check_model(s: EncodeSettings) -> None:
    if s.order is not None and s.coeffs is not None:
        _fail("order and coeffs: give only one", "order", "coeffs")
    if s.model_options is not None and not isinstance(s.model_options, dict):
        _fail(f"model_options: expected a dict, got {s.model_options!r}", "model_options")
    if s.chroma_coeffs is not None and s.color == "rgb":
        _fail(
            "chroma_coeffs: needs a colour transform (color=ycbcr or color=ycocg); in rgb "
            "every channel keeps the same coefficients",
            "chroma_coeffs",
        )
    if s.constant and s.basis not in ("legendre-fourier", "auto", None):
        _fail(f"constant: only legendre-fourier takes it, not {s.basis}", "constant")
    fixed = FIXED_ORDER.get(s.basis)
    if fixed is not None and s.order is not None and s.order != fixed:
        _fail(
            f"order {s.order}: {s.basis} is order {fixed}; give order={fixed} or no order", "order"
        )
    if s.basis in (None, "auto"):
        return
    if s.order is None and s.coeffs is None and s.basis not in DEFAULT_ORDER:
        _fail(f"basis={s.basis}: give order=K or coeffs=K", "order", "coeffs")


def _check_coding_rules(c: dict[str, Any], strategy: str, spatial: bool) -> None:
    """What the coding fields ``c`` (every one given) allow together."""
    if c["codec_effort"] is not None and c["codec"] != "jpegxl":
        _fail(
            f"codec_effort: only the jpegxl codec has an effort, not {c['codec']}", "codec_effort"
        )
    for name in ("target_psnr", "max_bytes"):  # else silently ignored: a lossless file
        if c["lossless"] and c[name] is not None:  # is as large as it is
            _fail(f"{name}: a lossless file meets no size or quality target; drop lossless", name)
    quant = c["quant"]
    if quant is not None:
        # basis=auto meets a target with quantised planes too (by its choice of model)
        targets = ("target_psnr", "max_bytes") if strategy == "fixed" else ()
        for name in (*targets, "lossless", "codec", "coding_loss", "codec_effort"):
            if c[name] != DEFAULTS[name]:
                _fail(
                    f"{name}: is for image-coded planes; it does not combine with quant={quant}",
                    name,
                    "quant",
                )
    if c["texel_orders"] != "off":
        why = (
            f"quant {quant}"
            if quant is not None
            else "spatial PCA"
            if spatial
            else "lossless"
            if c["lossless"]
            else None
        )
        if why is not None:
            _fail(
                f"texel_orders {c['texel_orders']}: needs lossy image-coded planes, not {why}",
                "texel_orders",
            )


def _check_combinations(s: EncodeSettings) -> None:
    if s.cv and s.target_psnr is None:
        _fail("cv: only with target_psnr (the cross-validated estimate meets it)", "cv")
    if s.spatial_rank is not None and s.spatial_energy is not None:
        _fail("spatial_rank and spatial_energy: give only one", "spatial_rank", "spatial_energy")
    if s.spatial_block != 4 and not s.spatial:
        _fail("spatial_block: needs spatial_rank or spatial_energy", "spatial_block")
    if s.view_rank is not None and s.view_energy is not None:
        _fail("view_rank and view_energy: give only one", "view_rank", "view_energy")
    if s.scene_tol is not None and s.scene is None:
        _fail("scene_tol: needs a scene", "scene_tol")
    if s.workers is not None and s.dask is not None:
        _fail("workers and dask: give only one", "workers", "dask")


#: Every field's default (the one place they are written is the dataclass above).
DEFAULTS: dict[str, Any] = {
    f.name: f.default for f in dataclasses.fields(EncodeSettings) if f.name != "extra"
}

#: The fields by group, in the order the docs list them.
GROUPS: dict[str, tuple[str, ...]] = {
    "model": ("basis", "order", "coeffs", "chroma_coeffs", "constant", "model_options", "ridge"),
    "coding": ("quant", "codec", "coding_loss", "lossless", "codec_effort", "texel_orders"),
    "colour and domain": ("color", "domain"),
    "spatial stage and tiles": ("spatial_rank", "spatial_energy", "spatial_block", "tile_rows"),
    "targets": ("target_psnr", "cv", "max_bytes"),
    "scene": ("scene", "scene_tol"),
    "views": ("all_views", "view_rank", "view_energy"),
    "inverse lighting": ("light_errors",),
    "where it runs": ("engine", "workers", "dask"),
}
