"""The one front door: :func:`compress` ``(source, path, settings)``, and the capability table.

:func:`compress` validates the :class:`~btfcompress.settings.EncodeSettings`, finds the
view layout of the input (by its content: a ``.btfm`` or UBO2014 ``.btf`` holds many views,
whatever its name), and chooses inside, from ONE table (:func:`capability`):

* the **strategy**: ``fixed`` (a named basis or model), ``auto`` (``basis="auto"``, the
  choice by cross-validation, :mod:`btfcompress.strategies.auto`), ``scene`` (a scene is given:
  :mod:`btfcompress.strategies.scene`);
* the **engine**: ``torch`` or ``numpy`` (:mod:`btfcompress.codec.numpy_engine`; ``engine=
  "auto"`` takes it for the requests it runs);
* the **layout**: ``single`` (one light stack) or ``multi`` (every view,
  :mod:`btfcompress.codec.multiview`).

For every setting and every (strategy, engine, layout) cell the table says "works" or why
not; a setting that differs from its default in a refused cell is refused in one line
naming it, before any work (:func:`check`). :func:`capability_table` lists the whole table
(``docs/encode-settings.md`` prints it; ``tests/test_capabilities.py`` runs every cell).

>>> capability("max_bytes", "scene", "torch", "single")
'not supported with a scene (the kept functions are not chosen by size)'
>>> capability("coeffs", "fixed", "numpy", "single") is None
True
"""

from __future__ import annotations

import contextlib
import inspect
import sys
import types
from pathlib import Path
from typing import Any

from .settings import DEFAULTS, EncodeSettings, SettingError

__all__ = [
    "ENGINES",
    "LAYOUTS",
    "STRATEGIES",
    "capability",
    "capability_table",
    "check",
    "compress",
    "encode_with",
    "layout_of",
]

STRATEGIES = ("fixed", "auto", "scene")
ENGINES = ("torch", "numpy")
LAYOUTS = ("single", "multi")


#: Settings that pick the cell rather than being options inside it.
SELECTORS = {
    "basis": "selects the strategy (auto) or the light model",
    "scene": "selects the scene strategy",
    "engine": "selects the engine",
    "all_views": "selects the multi-view layout",
}

#: The multi-view coding settings: they work once ``encode_multiview`` takes them.
MULTI_CODING = (
    "codec", "coding_loss", "lossless", "codec_effort", "max_bytes", "target_psnr", "cv",
)  # fmt: skip
#: What the NumPy engine runs: basis=pca, coeffs=K, quant=u8 (it refuses any other value).
NUMPY_FIELDS = ("basis", "coeffs", "quant", "engine", "light_errors")
NUMPY_VALUES = {"basis": ("pca",), "quant": ("u8",)}
_ANY = object()

_AUTO_CHOOSES = "basis=auto chooses it; give a fixed basis"
_NOT_SCENE = "not supported with a scene"
_SINGLE_ONLY = "not available with multi-view encoding"
_REMOTE = "a single light stack is spread over workers only with a fixed basis"

#: field -> {scope: reason}. Scopes: a strategy, an engine, a layout or
#: ``"strategy/layout"``; a cell is refused when any of its scopes has a reason. (NumPy:
#: :data:`NUMPY_FIELDS`; multi-view coding: :data:`MULTI_CODING`, checked against
#: ``encode_multiview``'s signature.)
_TABLE: dict[str, dict[str, str]] = {
    "order": {"auto": _AUTO_CHOOSES},
    "coeffs": {"auto": _AUTO_CHOOSES},
    "chroma_coeffs": {"auto": _AUTO_CHOOSES, "scene": _NOT_SCENE},
    "constant": {"auto": _AUTO_CHOOSES},
    "model_options": {"auto": _AUTO_CHOOSES},
    "color": {"auto": _AUTO_CHOOSES},
    "texel_orders": {
        "auto": "needs a fixed basis (auto chooses one global order)",
        "scene": _NOT_SCENE,
        "multi": "not supported for multi-view files",
    },
    "spatial_rank": {"scene": _NOT_SCENE, "multi": _SINGLE_ONLY},
    "spatial_energy": {"scene": _NOT_SCENE, "multi": _SINGLE_ONLY},
    "spatial_block": {"scene": _NOT_SCENE, "multi": _SINGLE_ONLY},
    "target_psnr": {"scene": "not supported with a scene (the file keeps the scene's functions)"},
    "max_bytes": {
        "scene": "not supported with a scene (the kept functions are not chosen by size)"
    },
    "cv": {
        "fixed": "only with basis=auto (a fixed basis meets target_psnr exactly)",
        "scene": "only with basis=auto",
    },
    "scene_tol": {"fixed": "needs a scene", "auto": "needs a scene"},
    "view_rank": {"single": "only for multi-view input (give all_views)"},
    "view_energy": {"single": "only for multi-view input (give all_views)"},
    # multi-view auto: its trial encodes spread the views over the workers
    "workers": {"auto/single": _REMOTE, "scene": _REMOTE},
    "light_errors": {"multi": "not for multi-view files (the light search reads one view)"},
    "dask": {"auto/single": _REMOTE, "scene": _REMOTE},
}


def multiview_parameters() -> set[str]:
    """The keyword parameters :func:`btfcompress.codec.multiview.encode_multiview` takes."""
    from .codec.multiview import encode_multiview

    return set(inspect.signature(encode_multiview).parameters)


def capability(
    field: str, strategy: str, engine: str, layout: str, value: Any = _ANY
) -> str | None:
    """None if ``field`` (set to a non-default ``value``, or any) works in this cell, else
    why not."""
    if field not in DEFAULTS:
        raise KeyError(field)
    cell = (strategy, engine, layout)
    column = _column_refusal(strategy, engine, layout)
    if column is not None:
        return column
    allowed = NUMPY_VALUES.get(field, ())
    if engine == "numpy" and value is not _ANY and allowed and value not in allowed:
        return f"engine=numpy runs only {field}={allowed[0]}"
    if field in SELECTORS:
        return None
    if engine == "numpy" and field not in NUMPY_FIELDS:
        return "not supported by engine=numpy (it runs basis=pca coeffs=K quant=u8 only)"
    if layout == "multi" and field in MULTI_CODING and field not in multiview_parameters():
        return "not supported for multi-view files yet"
    for scope in (*cell, f"{strategy}/{layout}"):
        reason = _TABLE.get(field, {}).get(scope)
        if reason is not None:
            return reason
    return None


def _column_refusal(strategy: str, engine: str, layout: str) -> str | None:
    """Why a whole (strategy, engine, layout) cell is refused, or None."""
    if engine == "numpy" and (strategy != "fixed" or layout != "single"):
        return "the NumPy engine runs a fixed basis (pca) on a single-view stack only"
    if layout == "multi" and strategy == "scene":
        return "scene truncation is for single-view stacks"
    return None


def capability_table() -> list[dict[str, Any]]:
    """Every setting x (strategy, engine, layout): ``{"field", "cells": {cell: reason}}``,
    the reason None where it works (``"strategy/engine/layout"`` keys)."""
    rows = []
    for name in DEFAULTS:
        cells = {
            f"{s}/{e}/{v}": capability(name, s, e, v)
            for s in STRATEGIES
            for e in ENGINES
            for v in LAYOUTS
        }
        rows.append({"field": name, "selector": SELECTORS.get(name), "cells": cells})
    return rows


def check(settings: EncodeSettings, layout: str, engine: str) -> None:
    """Refuse, in one line naming it, a setting the cell does not support."""
    strategy = settings.strategy
    if engine == "numpy" and (strategy != "fixed" or layout != "single"):
        raise SettingError(f"engine=numpy: {_column_refusal(strategy, engine, layout)}", "engine")
    if layout == "multi" and strategy == "scene":
        raise SettingError(f"scene: {_column_refusal(strategy, engine, layout)}", "scene")
    for name, value in settings.changed().items():
        reason = capability(name, strategy, engine, layout, value)
        if reason is not None:
            shown = f"{name}={value}" if not isinstance(value, bool) else name
            raise SettingError(f"{shown}: {reason}", name)
    single = layout == "single"  # the multi-view encoder spreads quantised views too
    if strategy == "fixed" and single and settings.remote and settings.quant is not None:
        raise SettingError(
            f"{'workers' if settings.workers is not None else 'dask'}: a single light stack "
            f"is spread over workers with image-coded planes, not quant={settings.quant}",
            "workers" if settings.workers is not None else "dask",
        )


# ---------------------------------------------------------------------------- layout


def is_multiview_input(path: str | Path) -> bool:
    """Whether ``path`` holds many views, by its content, not its name: a directory whose
    ``header.json`` says ``btfm`` (whatever its name), or a UBO2014 ``.btf``. Reads no
    values and imports no torch."""
    import json

    p = Path(path)
    if p.is_dir():
        try:
            header = json.loads((p / "header.json").read_text())
        except (OSError, ValueError):
            return False
        return isinstance(header, dict) and header.get("format") == "btfm"
    return p.is_file() and p.suffix.lower() == ".btf"


def layout_of(source: Any, settings: EncodeSettings) -> str:
    """``"multi"`` for a multi-view source (or ``all_views``), else ``"single"``."""
    if settings.all_views:
        return "multi"
    if isinstance(source, (str, Path)):
        return "multi" if is_multiview_input(source) else "single"
    return "multi" if hasattr(source, "num_views") else "single"


def _resolve(settings: EncodeSettings, layout: str) -> EncodeSettings:
    """The default model (no basis given): ``basis="auto"`` on every layout (multi-view: the
    light model scored on a few views, :func:`btfcompress.codec.multiview.encode_auto_views`)."""
    if settings.basis is None:
        return settings.replace(basis="auto")
    return settings


# ---------------------------------------------------------------------------- the door


def compress(
    source: Any,
    path: str | Path,
    settings: EncodeSettings | None = None,
    *,
    quiet: bool | None = None,
    read_options: dict[str, Any] | None = None,
    **changes: Any,
) -> dict[str, Any]:
    """Compress ``source`` to the ``.btfc`` ``path`` as ``settings`` describe.

    Parameters
    ----------
    source : path, BTF, StackSource, MultiViewBTF or MultiViewSource
        A path is read by its content (a multi-view directory or ``.btf`` gives a
        multi-view file).
    path : str or Path
        The ``.btfc`` to write (atomically; nothing is left on an error).
    settings : EncodeSettings, optional
        Default: ``EncodeSettings()`` (``basis="auto"``).
    quiet : bool, optional
        No progress bars.
    read_options : dict, optional
        Options of the input's reader (e.g. ``assume_linear=True``).
    **changes
        Settings fields to change, e.g. ``compress(src, out, basis="hsh", order=2)``.

    Returns
    -------
    report : dict
        The strategy's encode report, plus ``"engine"``, ``"strategy"`` and ``"layout"``.

    Raises
    ------
    SettingError
        A bad setting or one its cell refuses (:func:`capability`), before any work.
    """
    settings = (settings or EncodeSettings()).replace(**changes) if changes else settings
    settings = (settings or EncodeSettings()).validate()
    layout = layout_of(source, settings)
    settings = _resolve(settings, layout)
    engine = "numpy" if settings.engine == "numpy" else "torch"
    check(settings, layout, engine)
    if layout == "single" and settings.engine == "auto" and _numpy_runs(settings):
        engine = "numpy"
    report = _RUN[layout](source, path, settings, engine, quiet, read_options or {})
    if isinstance(report, dict):
        report.setdefault("engine", "torch")  # encode_numpy says "numpy" itself
        report["strategy"], report["layout"] = settings.strategy, layout
    return report


def _numpy_runs(settings: EncodeSettings) -> bool:
    """Whether ``engine="auto"`` hands the request to the NumPy engine: a fixed ``pca``
    encode it runs whole, or the default ``basis="auto"`` encode, whose search it runs."""
    from .codec.numpy_engine import auto_refusal, refusal

    return refusal(settings) is None or auto_refusal(settings) is None


def _open_single(source, read_options):
    if isinstance(source, (str, Path)):
        from .io import open_stack

        return open_stack(source, **read_options)
    return source


def _run_single(source, path, settings, engine, quiet, read_options) -> dict[str, Any]:
    stack = _open_single(source, read_options)
    report = _encode_single(stack, path, settings, engine, quiet)
    if settings.light_errors is not None:  # after any engine: from the file and the stack
        from .lighting.error_model import store_error_model

        added = store_error_model(path, stack, settings.light_errors)
        report["light_errors_bytes"] = added
        if isinstance(report.get("bytes"), int):  # the sizes and ratios of the whole file
            old, new = report["bytes"], report["bytes"] + added
            report["bytes"] = new
            for key in ("ratio", "ratio_vs_files"):
                if isinstance(report.get(key), (int, float)):
                    report[key] = report[key] * old / new
    return report


def _encode_single(stack, path, settings, engine, quiet) -> dict[str, Any]:
    if engine == "numpy":
        from .codec.numpy_engine import (
            auto_refusal,
            encode_numpy,
            encode_numpy_auto,
            refusal,
            source_refusal,
        )

        why = source_refusal(stack)
        if why is None and settings.engine == "auto" and auto_refusal(settings) is None:
            return encode_numpy_auto(stack, path, settings, quiet=quiet)
        why = refusal(settings) or why
        if why is None:
            return encode_numpy(stack, path, coeffs=settings.coeffs, quiet=quiet)
        if settings.engine == "numpy":
            raise SettingError(f"engine=numpy: does not support {why}; use engine=auto", "engine")
        from .infra.threads import give_torch

        give_torch()
    return encode_with(stack, path, settings, quiet=quiet)


def encode_with(source, path, settings: EncodeSettings, *, quiet=None) -> dict[str, Any]:
    """The torch engine on a single-view stack: the strategy ``settings`` name (settings
    already validated and checked)."""
    from .codec.distributed import dask_mapper

    if settings.strategy == "auto":
        from .strategies.auto import encode_auto

        return encode_auto(source, path, settings)
    if settings.strategy == "scene":
        from .strategies.scene import encode_for_scene

        return encode_for_scene(source, path, _scene(settings.scene), settings, quiet=quiet)
    from .codec import encode

    remote = dask_mapper(address=settings.dask, workers=settings.workers)
    with remote if settings.remote else contextlib.nullcontext() as mapper:
        return encode(source, path, settings, quiet=quiet, mapper=mapper)


def _scene(scene):
    from .lighting.scene import load_scene

    return load_scene(scene) if isinstance(scene, (str, Path)) else scene


def multiview_kwargs(settings: EncodeSettings) -> dict[str, Any]:
    """``encode_multiview``'s keywords from ``settings`` (the one place they are mapped)."""
    takes = multiview_parameters()
    coded = "codec" in takes  # multi-view image coding (else its planes are u8 + zstd)
    kwargs = {
        "basis": settings.basis,
        "order": settings.size()[0],
        "coeffs": settings.coeffs,
        "chroma_coeffs": settings.chroma_coeffs,
        "quant": settings.quant if coded else settings.quant or "u8",
        "color": settings.color,
        "domain": settings.domain,
        "ridge": settings.ridge,
        "view_rank": settings.view_rank,
        "view_energy": settings.view_energy,
        "tile_rows": settings.tile_rows if coded else settings.tile_rows or 64,
        "model_options": settings.options or None,
    }
    for name in MULTI_CODING:
        if name in takes:
            kwargs[name] = getattr(settings, name)
    return kwargs


def _run_multi(source, path, settings, engine, quiet, read_options) -> dict[str, Any]:
    from .codec.distributed import dask_mapper
    from .codec.multiview import encode_multiview

    if isinstance(source, (str, Path)):
        from .io.multiview import open_btf

        source = open_btf(source, **read_options)
    remote = dask_mapper(address=settings.dask, workers=settings.workers)
    with remote if settings.remote else contextlib.nullcontext() as mapper:
        return encode_multiview(
            source, path, mapper=mapper, quiet=quiet, **multiview_kwargs(settings)
        )


_RUN = {"single": _run_single, "multi": _run_multi}


class _CallableModule(types.ModuleType):
    """Once imported, the submodule ``btfcompress.compress`` replaces the package's lazy
    attribute of the same name: calling it calls :func:`compress`."""

    def __call__(self, *args: Any, **kwargs: Any) -> dict[str, Any]:
        return compress(*args, **kwargs)


sys.modules[__name__].__class__ = _CallableModule
