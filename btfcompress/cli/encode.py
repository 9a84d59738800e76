"""``btfcompress encode INPUT -o OUT.btfc --basis NAME (--order K | --coeffs K) ...``."""

from __future__ import annotations

from ..codec.planes.codecs import CODECS
from ..infra.errors import BtfError
from ..settings import COLORS, DEFAULTS, DOMAINS, ENGINES, QUANTS, TEXEL_ORDERS
from . import common_options, linear_option, overwrite_option


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "encode",
        help="compress a light stack to a .btfc file",
        description="Project every texel's light function onto a basis (or a learned model), "
        "code the coefficient planes with an image codec (rate allocated across planes) "
        "and store them in a .btfc file that decodes with nothing else. Streams the input in row "
        "blocks, so stacks larger than memory work.",
    )
    p.add_argument("input", metavar="INPUT", help="a light stack (any readable format)")
    p.add_argument("-o", "--output", required=True, metavar="OUT.btfc", help="the .btfc to write")
    p.add_argument(
        "--basis",
        default=DEFAULTS["basis"],
        help="auto (default: chosen by cross-validation over the lights; a multi-view input: "
        "on a few of its views), legendre-fourier, hsh, sh, ptm, ptm-lrgb, pca or neural "
        "(btfcompress bases lists them with their options)",
    )
    p.add_argument(
        "--target-psnr",
        type=float,
        default=None,
        metavar="DB",
        help="the smallest file whose PSNR on the fitted lights meets DB. auto: only models "
        "whose cross-validated estimate (unseen lights) is within 0.5 dB of the best may meet "
        "it, and the coding may not take the file's estimate below that (a low DB is then "
        "exceeded); else refused, naming the nearest reachable. A fixed basis that cannot "
        "reach DB is refused, naming what it reaches (docs/auto.md)",
    )
    p.add_argument(
        "--cv",
        action="store_true",
        help="with --target-psnr (auto): meet it on the file's cross-validated estimate of "
        "unseen lights (the model's estimate plus the coding's error) instead",
    )
    p.add_argument(
        "--max-bytes",
        type=int,
        default=None,
        metavar="N",
        help="the whole file's size target: up to N bytes are spent (>= 95%% unless every "
        "plane is already lossless; the JSON's auto.budget_used/budget_note say). auto: of the "
        "models that fit, the one of best cross-validated estimate at N bytes. "
        "--coding-loss does not apply (docs/auto.md)",
    )
    size = p.add_mutually_exclusive_group()
    size.add_argument("--order", type=int, help="the basis order (all its functions)")
    size.add_argument(
        "--coeffs",
        type=int,
        help="latents per texel and channel (first K functions of a nested basis)",
    )
    p.add_argument(
        "--chroma-coeffs",
        type=int,
        default=None,
        help="coefficients for the two chroma channels (with --color ycbcr|ycocg)",
    )
    p.add_argument(
        "--quant",
        default=None,
        choices=QUANTS,
        help="store the planes quantised and zstd-compressed (the 0.1 format) instead of "
        "image-coded",
    )
    coding = p.add_argument_group("image coding of the planes (the default)")
    coding.add_argument(
        "--codec", default=DEFAULTS["codec"], choices=list(CODECS), help="default jpegxl"
    )
    coding.add_argument(
        "--coding-loss",
        type=float,
        default=DEFAULTS["coding_loss"],
        metavar="DB",
        help="PSNR the coding may cost (default 0.2). auto: on the model's cross-validated "
        "estimate of unseen lights, which takes more on the fitted lights where the model "
        "predicts unseen lights worse than it fits (JSON auto.coding_loss_fitted_db); "
        "a fixed basis: against the unquantised model on the fitted lights (docs/auto.md)",
    )
    coding.add_argument("--lossless", action="store_true", help="code every plane losslessly")
    coding.add_argument(
        "--codec-effort", type=int, default=None, help="JPEG XL effort 1..9 (default 3)"
    )
    coding.add_argument(
        "--texel-orders",
        default=DEFAULTS["texel_orders"],
        choices=TEXEL_ORDERS,
        help="auto: texel blocks keep their own number of coefficients (a flat patch fewer "
        "than a crevice), chosen by rate and distortion, used when predicted to save bytes; "
        "always: used even when not (to measure it); default off (measured: it does not save)",
    )
    p.add_argument(
        "--color",
        default=DEFAULTS["color"],
        choices=COLORS,
        help="colour decorrelation before projection (default rgb)",
    )
    p.add_argument(
        "--domain",
        default=DEFAULTS["domain"],
        choices=DOMAINS,
        help="fit the source's stored encoding (sRGB for 8-bit captures; default) "
        "or linear radiance",
    )
    p.add_argument(
        "--constant",
        action="store_true",
        help="legendre-fourier: add the constant term (data not dark at grazing light)",
    )
    p.add_argument(
        "--option",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="a basis or model option, e.g. even=true or config=tiny (repeatable)",
    )
    p.add_argument(
        "--ridge", type=float, default=DEFAULTS["ridge"], help="Tikhonov weight of the fit"
    )
    p.add_argument(
        "--spatial-rank",
        type=int,
        default=None,
        help="spatial PCA over texel patches, keeping this many components",
    )
    p.add_argument(
        "--spatial-energy",
        type=float,
        default=None,
        help="spatial PCA keeping the smallest rank with this variance fraction",
    )
    p.add_argument(
        "--spatial-block",
        type=int,
        default=DEFAULTS["spatial_block"],
        help="patch side of the spatial PCA",
    )
    p.add_argument(
        "--tile-rows",
        type=int,
        default=None,
        help="rows per random-access tile (default: ~32 MB of input, at most 64)",
    )
    p.add_argument(
        "--all-views",
        action="store_true",
        help="encode every view into one multi-view .btfc (automatic for a multi-view input: "
        "a .btfm by its content, or a UBO2014 .btf)",
    )
    p.add_argument(
        "--view-rank", type=int, default=None, help="multi-view: components of the cross-view PCA"
    )
    p.add_argument(
        "--view-energy",
        type=float,
        default=None,
        help="multi-view: smallest cross-view rank keeping this variance fraction (default 0.995)",
    )
    where = p.add_mutually_exclusive_group()
    where.add_argument(
        "--dask",
        metavar="ADDRESS",
        default=None,
        help="spread the work (views; tiles and planes) over this dask.distributed scheduler "
        "(tcp://host:port); the file is the same",
    )
    where.add_argument(
        "--workers",
        type=int,
        default=None,
        help="the same on a local Dask cluster of N worker processes (one thread each)",
    )
    p.add_argument(
        "--scene",
        metavar="SCENE.json",
        default=None,
        help="keep only the basis functions this scene's lighting can excite "
        "(btfcompress.lighting.scene format); reports the error under it and the bytes saved",
    )
    p.add_argument(
        "--scene-tol",
        type=float,
        default=None,
        help="with --scene: drop functions below this fraction of the largest scene energy "
        "(default 0.001)",
    )
    p.add_argument(
        "--light-errors",
        type=int,
        metavar="K",
        default=None,
        help="also store the model's error at unseen lights (per-sample weights and K "
        "error modes, from the fitted lights' leave-one-out residuals), which `btfcompress "
        "light` uses to weigh its search; costs about K + 1 bytes per texel and channel "
        "before zstd (docs/inverse.md)",
    )
    p.add_argument(
        "--engine",
        default=DEFAULTS["engine"],
        choices=ENGINES,
        help="auto: the NumPy engine (no torch: starts ~2 s sooner) for the requests it "
        "supports on a single-view stack in memory (--basis pca --coeffs K --quant u8 with "
        "default options; the default encode: the search and the chosen model's file), "
        "else torch; numpy: refuse what it does not support (default auto)",
    )
    linear_option(p)
    overwrite_option(p)
    common_options(p)
    p.set_defaults(func=run, torch_free=_may_run_numpy)


#: Each settings field -> its flag (the one place the two names meet; messages of the
#: library name fields, :func:`flag_message` puts the flags in).
FLAGS = {
    "basis": "--basis",
    "order": "--order",
    "coeffs": "--coeffs",
    "chroma_coeffs": "--chroma-coeffs",
    "constant": "--constant",
    "model_options": "--option",
    "ridge": "--ridge",
    "quant": "--quant",
    "codec": "--codec",
    "coding_loss": "--coding-loss",
    "lossless": "--lossless",
    "codec_effort": "--codec-effort",
    "texel_orders": "--texel-orders",
    "color": "--color",
    "domain": "--domain",
    "spatial_rank": "--spatial-rank",
    "spatial_energy": "--spatial-energy",
    "spatial_block": "--spatial-block",
    "tile_rows": "--tile-rows",
    "target_psnr": "--target-psnr",
    "cv": "--cv",
    "max_bytes": "--max-bytes",
    "scene": "--scene",
    "scene_tol": "--scene-tol",
    "all_views": "--all-views",
    "view_rank": "--view-rank",
    "view_energy": "--view-energy",
    "light_errors": "--light-errors",
    "engine": "--engine",
    "workers": "--workers",
    "dask": "--dask",
    "threads": "--threads",
}


def settings_from_args(args):
    """The :class:`~btfcompress.settings.EncodeSettings` of the parsed flags."""
    from ..settings import DEFAULTS, EncodeSettings

    values = {
        name: getattr(args, name) for name in DEFAULTS if name not in ("model_options", "scene")
    }
    return EncodeSettings(
        **values, scene=args.scene, model_options=parse_options(args.option) or None
    )


def flag_message(message: str) -> str:
    """A library message in flag names: ``field=value`` anywhere becomes ``--flag value``,
    and in a message that starts with a field, every field before the first colon its flag.

    >>> flag_message("target_psnr and max_bytes: give only one (a size limit)")
    '--target-psnr and --max-bytes: give only one (a size limit)'
    >>> flag_message("unknown basis 'x': expected one of: hsh, pca")
    "unknown basis 'x': expected one of: hsh, pca"
    >>> flag_message("engine=numpy: does not support basis=hsh (only pca); use engine=auto")
    '--engine numpy: does not support --basis hsh (only pca); use --engine auto'
    """
    import re

    names = "|".join(sorted(FLAGS, key=len, reverse=True))
    message = re.sub(rf"(?<![\w./-])({names})=", lambda m: FLAGS[m.group(1)] + " ", message)
    head, sep, tail = message.partition(": ")
    if not sep or not re.match(rf"(?:{names})(?![\w./-])", head):
        return message  # only a message that starts with a field names fields before ":"
    head = re.sub(rf"(?<![\w./-])({names})(?![\w./-])", lambda m: FLAGS[m.group(1)], head)
    return head + sep + tail


def _may_run_numpy(args) -> bool:
    """Whether the NumPy engine may run (so ``--threads`` need not import torch)."""
    from ..codec.numpy_engine import auto_refusal, refusal
    from ..compress import layout_of

    try:
        settings = settings_from_args(args).validate()
    except BtfError:
        return False
    if settings.engine == "torch" or layout_of(args.input, settings) != "single":
        return False
    return refusal(settings) is None or auto_refusal(settings) is None


def run(args) -> dict:
    from ..compress import compress
    from ..infra.outputs import check_file, input_paths

    try:
        settings = settings_from_args(args)
        if settings.basis not in (None, "auto") and settings.model_options:
            from .bases import check_options  # (imports torch)

            check_options(settings.basis, settings.model_options or {})
        check_file(
            args.output, kind="btfc", inputs=input_paths(args.input), overwrite=args.overwrite
        )
        read = {"assume_linear": True} if args.assume_linear else {}
        with _warnings_in_flags():
            report = compress(
                args.input, args.output, settings, quiet=args.quiet or None, read_options=read
            )
    except BtfError as exc:
        raise BtfError(flag_message(str(exc))) from None
    return report


class _warnings_in_flags:  # noqa: N801 - a context manager used like a function
    """Warnings shown during the encode name flags, not settings fields."""

    def __enter__(self):
        import warnings

        self._shown = shown = warnings.showwarning

        def show(message, category, *rest, **kw):
            shown(category(flag_message(str(message))), category, *rest, **kw)

        warnings.showwarning = show

    def __exit__(self, *exc):
        import warnings

        warnings.showwarning = self._shown
        return False


def parse_options(items: list[str]) -> dict:
    """``KEY=VALUE`` strings to a dict; values parse as JSON when they can (``true``, ``3``).

    Booleans are ``true`` or ``false`` in any case (``False``, as ``btfcompress bases``
    prints them); whether an option takes one is checked where options are typed
    (:func:`btfcompress.models.build.check_option_types`: ``even=maybe`` is refused).

    >>> parse_options(["even=true", "config=tiny", "steps=10", "constant=False"])
    {'even': True, 'config': 'tiny', 'steps': 10, 'constant': False}
    """
    import json

    out = {}
    for item in items:
        key, sep, value = item.partition("=")
        if not sep or not key:
            raise BtfError(f"--option: expected KEY=VALUE, got {item!r}")
        if value.strip().lower() in ("true", "false"):
            out[key] = value.strip().lower() == "true"
            continue
        try:
            out[key] = json.loads(value)
        except json.JSONDecodeError:
            out[key] = value
    return out


#: The columns of the documented table: the cells that are not refused whole.
DOC_CELLS = {
    "fixed": ("fixed", "torch", "single"),
    "auto": ("auto", "torch", "single"),
    "scene": ("scene", "torch", "single"),
    "numpy": ("fixed", "numpy", "single"),
    "multi-view": ("fixed", "torch", "multi"),
    "multi-view auto": ("auto", "torch", "multi"),
}


def settings_markdown() -> str:
    """The settings and capability table of ``docs/encode-settings.md``, from the code."""
    from ..compress import SELECTORS, capability
    from ..settings import DEFAULTS, GROUPS

    head = ["setting", "flag", "default", *DOC_CELLS]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for group, names in GROUPS.items():
        lines.append(f"| **{group}** |" + " |" * (len(head) - 1))
        for name in names:
            if name in SELECTORS:
                cells = [SELECTORS[name]] + [""] * (len(DOC_CELLS) - 1)
            else:
                cells = [
                    "yes" if (r := capability(name, *c)) is None else f"no: {r}"
                    for c in DOC_CELLS.values()
                ]
            default = DEFAULTS[name]
            shown = "" if default is None else f"`{default}`"
            lines.append(f"| `{name}` | `{FLAGS[name]}` | {shown} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"
