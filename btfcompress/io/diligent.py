"""DiLiGenT photometric-stereo folders (Shi et al., CVPR 2016).

A folder (``path`` itself, or its only subfolder, e.g. ``catPNG/``) holding

* ``filenames.txt``: one image name per line (16-bit RGB PNGs, linear);
* ``light_directions.txt``: one ``lx ly lz`` row per image (unit, in the
  frame of :mod:`btfcompress.core.directions`);
* ``light_intensities.txt``: one ``R G B`` row per image; each image channel
  is divided by its row, so values are radiance per unit light intensity
  (full scale 1.0 = 65535 / intensity);
* ``mask.png`` (optional): the object mask, exposed as ``StackSource.mask``.

All 16 bits of every sample are kept (see :mod:`btfcompress.io.images`).
"""

from __future__ import annotations

from pathlib import Path

from ..infra.errors import BtfError
from .images import ImageRef, NameResolver, decode
from .stack import ImageStackSource, mask_from_image, open_image_stack
from .textfiles import parse_names, parse_rows, read_text

FORMAT = "diligent"
_REQUIRED = ("filenames.txt", "light_directions.txt")

__all__ = ["FORMAT", "is_diligent", "open_diligent"]


def _folder(path: Path) -> Path | None:
    if not path.is_dir():
        return None
    if all((path / n).is_file() for n in _REQUIRED):
        return path
    subs = [p for p in path.iterdir() if p.is_dir() and not p.name.startswith(".")]
    if len(subs) == 1 and all((subs[0] / n).is_file() for n in _REQUIRED):
        return subs[0]
    return None


def _rows_per_image(file: Path, what: str, images: int, names_file: Path, notes: list):
    """The 3-column rows of ``file``, one per image listed in ``names_file``."""
    rows, _ = parse_rows(read_text(file), str(file), columns=3, notes=notes)
    if rows.shape[0] != images:
        raise BtfError(
            f"{file}: {rows.shape[0]} {what} for {images} "
            f"images in {names_file.name}; expected one per image"
        )
    return rows


def is_diligent(path: Path) -> bool:
    return _folder(path) is not None


def open_diligent(
    path: str | Path,
    *,
    assume_linear: bool = True,
    below_horizon: str = "clamp",
    normalize_intensities: bool = True,
    workers: int = 0,
) -> ImageStackSource:
    """Open a DiLiGenT object folder lazily (values divided by the light intensities)."""
    path = Path(path)
    folder = _folder(path)
    if folder is None:
        raise BtfError(f"{path}: not a DiLiGenT folder; expected {', '.join(_REQUIRED)}")
    names_file = folder / "filenames.txt"
    notes: list[str] = []
    names, name_lines = parse_names(read_text(names_file), str(names_file))
    dirs_file = folder / "light_directions.txt"
    dirs = _rows_per_image(dirs_file, "light directions", len(names), names_file, notes)
    divisors = None
    int_file = folder / "light_intensities.txt"
    if normalize_intensities and int_file.is_file():
        divisors = _rows_per_image(int_file, "intensity rows", len(names), names_file, notes)
    mask = None
    if (folder / "mask.png").is_file():
        ref = ImageRef(folder / "mask.png")
        mask = mask_from_image(decode(ref), ref.name)
    resolver = NameResolver(folder)
    images = [ImageRef(resolver.resolve(n)) for n in names]
    notes += resolver.notes(str(names_file))
    # DiLiGenT's PNGs are linear raw data; assume_linear=False would treat 16-bit as linear too.
    src = open_image_stack(
        path=path,
        format=FORMAT,
        images=images,
        light_vectors=dirs,
        lights_source=str(dirs_file),
        assume_linear=assume_linear,
        divisors=divisors,
        mask=mask,
        below_horizon=below_horizon,
        list_lines=[f"{names_file}:{ln}" for ln in name_lines],
        workers=workers,
        metadata={"intensities_divided": divisors is not None},
        notes=notes,
    )
    return src
