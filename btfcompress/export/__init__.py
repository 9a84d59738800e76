"""Export a ``.btfc`` to the files renderers and viewers read; one module per target.

:func:`export` is the entry point (``btfcompress export FILE.btfc -o DIR --target NAME``).
Every target starts from :func:`~btfcompress.export.coefficients.load_export`
(RGB coefficients, colour folded in) and writes a new directory atomically,
with a ``btfc.json`` sidecar that tells a reader everything it needs.

Targets (:data:`TARGETS`): ``exr`` (coefficient textures), ``mitsuba`` (a Mitsuba 3
BSDF plugin and scene), ``relight`` (relight / OpenLIME web format), ``ptm``
(PTM_1.2), ``rti`` (HSH ``.rti`` for RTIViewer), ``web`` (a WebGL2 viewer).
"""

from __future__ import annotations

import importlib
from pathlib import Path

from ..atomic import atomic_dir
from ..errors import BtfError

__all__ = ["TARGETS", "export", "require"]

#: target -> (module, what it writes, the bases it takes)
TARGETS: dict[str, tuple[str, str, tuple[str, ...]]] = {
    "exr": ("exr", "multi-layer + per-coefficient OpenEXR textures, JSON sidecar", ("all",)),
    "mitsuba": ("mitsuba", "Mitsuba 3 BSDF plugin (scalar_rgb), textures and a scene", ("all",)),
    "relight": ("relight", "relight / OpenLIME web format: info.json + PNG planes", ("ptm", "hsh")),
    "ptm": ("ptm", "PTM_1.2 file for RTIViewer (RGB, or LRGB from ptm-lrgb)", ("ptm",)),
    "rti": ("rti", "HSH .rti file for RTIViewer", ("hsh",)),
    "web": ("web", "static WebGL2 relighting viewer with the data", ("all",)),
}


def require(module: str, package: str, target: str):
    """Import ``module`` or raise a one-line error naming the pip package to install."""
    try:
        return importlib.import_module(module)
    except ImportError:
        raise BtfError(
            f"--target {target} needs the Python package {package!r}: pip install {package}"
        ) from None


def export(path: str | Path, output: str | Path, target: str, **options) -> dict:
    """Export the ``.btfc`` at ``path`` into the new directory ``output``.

    ``options`` go to the target's ``write`` (``half=True`` for exr). Returns a
    summary dict. The directory is written atomically and must not exist yet.
    """
    from .coefficients import load_export

    if target not in TARGETS:
        raise BtfError(f"--target: expected one of {', '.join(TARGETS)}, got {target!r}")
    module_name, _, bases = TARGETS[target]
    output = Path(output)
    if output.exists():
        raise BtfError(f"{output}: already exists; give a new directory")
    module = importlib.import_module(f"{__name__}.{module_name}")
    if hasattr(module, "check_available"):
        module.check_available()
    exp = load_export(path)
    if bases != ("all",) and exp.spec["id"] not in bases:
        raise BtfError(
            f"{path}: --target {target} needs a {' or '.join(bases)} basis, the file has "
            f"{exp.spec['id']!r}"
        )
    with atomic_dir(output, command="export") as tmp:
        summary = module.write(exp, Path(tmp), **options)
    return {"target": target, "path": str(output), "basis": exp.spec["id"], **summary}
