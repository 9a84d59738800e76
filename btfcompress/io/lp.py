"""RTI folders: one ``.lp`` light file plus one image per light.

``path`` is the ``.lp`` file or a folder holding exactly one ``.lp`` file.
Image names in the ``.lp`` are relative to the ``.lp`` file's folder and may
include subfolders (``jpg/x.jpg``, ``jpeg-exports\\001.jpg``); a name that is
not found there is also looked up by its base name next to the ``.lp``.
Parsing rules: :func:`btfcompress.io.textfiles.parse_lp`.

Options: ``assume_linear`` (8-bit images that are already linear),
``below_horizon`` (see :func:`btfcompress.directions.normalize_lights`).
"""

from __future__ import annotations

from pathlib import Path

from ..errors import BtfError
from .images import ImageRef
from .stack import ImageStackSource, open_image_stack
from .textfiles import parse_lp, read_text

FORMAT = "rti-lp"

__all__ = ["FORMAT", "find_lp", "is_lp", "open_lp"]


def find_lp(path: Path) -> Path | None:
    """The ``.lp`` file ``path`` names or holds; ``None`` if there is none."""
    if path.is_file():
        return path if path.suffix.lower() == ".lp" else None
    if path.is_dir():
        lps = sorted(p for p in path.iterdir() if p.suffix.lower() == ".lp" and p.is_file())
        if len(lps) > 1:
            raise BtfError(
                f"{path}: holds several .lp files ({', '.join(p.name for p in lps)});"
                f" pass the one to read"
            )
        return lps[0] if lps else None
    return None


def is_lp(path: Path) -> bool:
    try:
        return find_lp(path) is not None
    except BtfError:
        return True  # it is an RTI folder; opening explains the ambiguity


def _resolve(folder: Path, name: str) -> Path:
    candidate = folder / name
    if candidate.is_file():
        return candidate
    fallback = folder / Path(name).name
    return fallback if fallback.is_file() else candidate


def open_lp(
    path: str | Path, *, assume_linear: bool = False, below_horizon: str = "clamp", workers: int = 0
) -> ImageStackSource:
    """Open an RTI ``.lp`` stack lazily."""
    path = Path(path)
    lp = find_lp(path)
    if lp is None:
        raise BtfError(
            f"{path}: no .lp light file found; expected a .lp file or a folder holding one"
        )
    lights = parse_lp(read_text(lp), str(lp))
    images = [ImageRef(_resolve(lp.parent, n)) for n in lights.names]
    return open_image_stack(
        path=path,
        format=FORMAT,
        images=images,
        light_vectors=lights.vectors,
        lights_source=str(lp),
        assume_linear=assume_linear,
        below_horizon=below_horizon,
        list_lines=[f"{lp}:{ln}" for ln in lights.lines],
        workers=workers,
        metadata={"names": lights.names},
    )
