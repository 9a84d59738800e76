"""Readers and writers for the formats captures come in.

``open_stack(path)`` detects the format and returns a lazy
:class:`~btfcompress.io.source.StackSource`; ``read(path)`` loads the whole
:class:`~btfcompress.btf.BTF`. Each format is one module here and adds itself
to :data:`FORMATS` (detection order matters: first match wins).
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

from ..btf import BTF
from ..errors import BtfError
from .native import is_native, open_native, write_native
from .source import StackSource

#: name -> (detect(path) -> bool, open(path, **options) -> StackSource)
FORMATS: dict[str, tuple[Callable[[Path], bool], Callable[..., StackSource]]] = {
    "btfd": (is_native, open_native),
}


def detect_format(path: str | Path) -> str:
    """The name of the first format in :data:`FORMATS` that recognises ``path``."""
    p = Path(path)
    if not p.exists():
        raise BtfError(f"{p}: no such file or directory")
    for name, (detect, _) in FORMATS.items():
        if detect(p):
            return name
    raise BtfError(f"{p}: not a recognised light stack; expected one of: {', '.join(FORMATS)}")


def open_stack(path: str | Path, *, format: str | None = None, **options) -> StackSource:
    """Open ``path`` lazily: header now, texel rows on request."""
    name = format or detect_format(path)
    if name not in FORMATS:
        raise BtfError(f"format: unknown {name!r}; expected one of: {', '.join(FORMATS)}")
    return FORMATS[name][1](Path(path), **options)


def read(path: str | Path, **options) -> BTF:
    """Load a whole light stack as a :class:`~btfcompress.btf.BTF`."""
    return open_stack(path, **options).read()


__all__ = ["FORMATS", "StackSource", "detect_format", "open_stack", "read", "write_native"]
