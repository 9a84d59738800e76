"""RTI folders: one ``.lp`` light file plus one image per light.

``path`` is the ``.lp`` file or a folder holding exactly one ``.lp`` file.
Image names in the ``.lp`` are relative to the ``.lp`` file's folder and may
include subfolders (``jpg/x.jpg``, ``jpeg-exports\\001.jpg``); a name that is
not found there is also looked up by its base name next to the ``.lp``.
Parsing rules: :func:`btfcompress.io.textfiles.parse_lp`.

When the count line disagrees with the lines listed (published benchmarks
ship ``.lp`` files whose count is one lower than the lines, the last line
naming an image that was never shipped), both readings are checked against
the images on disk: the count's lines if they are all there (what RTI tools
read), else every listed line if those are all there. The reading used is
named in a :class:`~btfcompress.errors.CaptureWarning`; when no reading
agrees with the disk the folder is refused. ``info`` and ``encode`` both
go through here, so they accept or refuse alike.

Options: ``assume_linear`` (8-bit images that are already linear),
``below_horizon`` (see :func:`btfcompress.directions.normalize_lights`).
"""

from __future__ import annotations

from pathlib import Path

from ..errors import BtfError
from .images import ImageRef, NameResolver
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


def _missing(refs: list[ImageRef], lines: list[int]) -> tuple[int, str] | None:
    for ref, line in zip(refs, lines):
        if not ref.exists():
            return line, ref.name
    return None


def resolve_count(lights, refs: list[ImageRef], source: str, notes: list[str]) -> int:
    """How many of the listed entries to use, checked against the images on disk."""
    count, listed = lights.count, len(refs)
    if count == listed:
        return listed
    head = (
        f"{source}:{lights.count_line}: light count says {count}, but {listed} line(s) list images"
    )
    if count < listed:
        gone = _missing(refs[:count], lights.lines[:count])
        if gone is None:
            extra = ", ".join(repr(n) for n in lights.names[count:][:3])
            on_disk = "not on disk" if _missing(refs[count:], lights.lines[count:]) else "on disk"
            notes.append(
                f"{head}; using the first {count} (their images are all on disk); ignored "
                f"line(s) {lights.lines[count]}-{lights.lines[-1]} ({extra}, {on_disk})"
            )
            return count
    else:
        gone = None
    every = _missing(refs, lights.lines)
    if every is None:
        notes.append(f"{head}; using all {listed} listed (their images are all on disk)")
        return listed
    line, name = gone or every
    raise BtfError(
        f"{head}, and no reading agrees with the disk: {source}:{line}: image listed but "
        f"missing: {name}"
    )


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
    notes: list[str] = []
    lights = parse_lp(read_text(lp), str(lp), notes)
    resolver = NameResolver(lp.parent)
    images = [ImageRef(resolver.resolve(n)) for n in lights.names]
    n = resolve_count(lights, images, str(lp), notes)
    notes += resolver.notes(str(lp))
    return open_image_stack(
        path=path,
        format=FORMAT,
        images=images[:n],
        light_vectors=lights.vectors[:n],
        lights_source=str(lp),
        assume_linear=assume_linear,
        below_horizon=below_horizon,
        list_lines=[f"{lp}:{ln}" for ln in lights.lines[:n]],
        workers=workers,
        metadata={"names": lights.names[:n]},
        notes=notes,
    )
