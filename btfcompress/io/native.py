"""The project's own dataset format, ``.btfd``: what ``btfcompress simulate`` writes.

A ``.btfd`` is a directory holding

* ``header.json``: ``{"format": "btfd", "version": 1, "shape": [L, H, W, C],
  "light_dirs": [[x, y, z], ...], "color_space": "linear", "bit_depth": 32,
  "metadata": {...}}``;
* ``values.npy``: float32 ``(L, H, W, C)`` linear values, C order, read
  through a memory map so blocks of rows stream without loading the rest;
* ``mask.npy`` (optional): bool ``(H, W)``.
"""

from __future__ import annotations

import json
import mmap
from pathlib import Path

import numpy as np
import torch

from ..atomic import atomic_dir
from ..btf import BTF
from ..directions import normalize_lights
from ..errors import BtfError
from .source import StackSource

FORMAT = "btfd"
VERSION = 1


def is_btfd(path: Path) -> bool:
    """Whether ``path`` holds a ``.btfd`` header (a previous output of ``simulate``)."""
    try:
        return json.loads((Path(path) / "header.json").read_text()).get("format") == FORMAT
    except (OSError, ValueError, AttributeError):
        return False


def is_native(path: Path) -> bool:
    return path.is_dir() and (path / "header.json").is_file() and (path / "values.npy").is_file()


class NativeSource(StackSource):
    """A ``.btfd`` directory, values memory-mapped."""

    def read_rows(self, y0: int, y1: int) -> torch.Tensor:
        # Always a private copy: the memory map is read-only (torch warns on it).
        block = np.array(self._values[:, y0:y1], dtype=np.float32, order="C", copy=True)
        return torch.from_numpy(block)

    def release_rows(self, y0: int, y1: int) -> None:
        """Drop this process's mapping of pages already read (streaming keeps RSS bounded).

        The data stays in the page cache; a later read maps it again.
        """
        mm = getattr(self._values, "_mmap", None)
        if mm is not None and hasattr(mm, "madvise") and hasattr(mmap, "MADV_DONTNEED"):
            mm.madvise(mmap.MADV_DONTNEED)


def open_native(path: str | Path) -> NativeSource:
    path = Path(path)
    header_path = path / "header.json"
    try:
        header = json.loads(header_path.read_text())
    except (OSError, json.JSONDecodeError) as exc:
        raise BtfError(f"{header_path}: not a readable JSON header ({exc})") from None
    if header.get("format") != FORMAT:
        raise BtfError(f"{header_path}: expected format 'btfd', got {header.get('format')!r}")
    if int(header.get("version", 0)) > VERSION:
        raise BtfError(
            f"{header_path}: version {header.get('version')} is newer than this "
            f"btfcompress reads ({VERSION}); upgrade btfcompress"
        )
    try:
        values = np.load(path / "values.npy", mmap_mode="r")
    except (OSError, ValueError) as exc:
        raise BtfError(f"{path / 'values.npy'}: unreadable ({exc})") from None
    shape = tuple(header.get("shape", ()))
    if values.ndim != 4 or tuple(values.shape) != shape:
        raise BtfError(f"{path / 'values.npy'}: expected shape {shape}, got {values.shape}")
    dirs = normalize_lights(header["light_dirs"], source=str(header_path))
    if dirs.shape[0] != shape[0]:
        raise BtfError(f"{header_path}: {dirs.shape[0]} lights for {shape[0]} images")
    mask = None
    if (path / "mask.npy").is_file():
        mask = torch.from_numpy(np.load(path / "mask.npy").astype(bool))
    src = NativeSource(
        path=str(path),
        format=FORMAT,
        light_dirs=dirs,
        height=shape[1],
        width=shape[2],
        channels=shape[3],
        color_space=header.get("color_space", "linear"),
        bit_depth=int(header.get("bit_depth", 32)),
        metadata=dict(header.get("metadata", {})),
        mask=mask,
    )
    src._values = values
    return src


def write_native(btf: BTF, path: str | Path, *, overwrite: bool = False) -> Path:
    """Write ``btf`` as a ``.btfd`` directory, atomically.

    An existing folder is written into only if it is a ``.btfd`` (or holds
    the ``simulate`` marker) or with ``overwrite``; only the files written
    here are replaced (:mod:`btfcompress.outputs`).
    """
    path = Path(path)
    header = {
        "format": FORMAT,
        "version": VERSION,
        "shape": list(btf.values.shape),
        "light_dirs": btf.light_dirs.tolist(),
        "color_space": btf.color_space,
        "bit_depth": btf.bit_depth,
        "metadata": {k: v for k, v in btf.metadata.items() if _jsonable(v)},
    }
    with atomic_dir(path, command="simulate", overwrite=overwrite, recognise=is_btfd) as tmp:
        np.save(tmp / "values.npy", btf.values.detach().to(torch.float32).numpy())
        if btf.mask is not None:
            np.save(tmp / "mask.npy", btf.mask.numpy().astype(bool))
        (tmp / "header.json").write_text(json.dumps(header, indent=1))
    return path


def _jsonable(v) -> bool:
    try:
        json.dumps(v)
        return True
    except TypeError:
        return False
