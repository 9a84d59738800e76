"""Atomic output: write to a temporary sibling, then rename.

No command of the project ever leaves a partial output file or directory: if
anything fails before the rename (an error, Ctrl-C, SIGTERM once
:func:`terminate_on_sigterm` is installed), the temporary is removed. Which
outputs may be written at all is :mod:`btfcompress.outputs`' policy.
"""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import signal
import tempfile
from collections.abc import Iterator
from pathlib import Path

from .errors import BtfError


def _check_parent(path: Path) -> None:
    parent = path.parent if str(path.parent) else Path(".")
    if not parent.is_dir():
        raise BtfError(f"{path}: cannot write, directory {parent} does not exist")
    if not os.access(parent, os.W_OK):
        raise BtfError(f"{path}: cannot write, directory {parent} is not writable")


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


@contextlib.contextmanager
def atomic_file(path: str | os.PathLike) -> Iterator[Path]:
    """Yield a temporary path next to ``path``; rename it onto ``path`` on success.

    >>> import tempfile, pathlib
    >>> d = pathlib.Path(tempfile.mkdtemp())
    >>> with atomic_file(d / "x.txt") as tmp:
    ...     _ = tmp.write_text("hello")
    >>> (d / "x.txt").read_text()
    'hello'
    """
    path = Path(path)
    _check_parent(path)
    fd, tmp_name = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    os.close(fd)
    tmp = Path(tmp_name)
    try:
        yield tmp
        os.chmod(tmp, 0o666 & ~_umask())  # mkstemp makes 0600; outputs get the usual mode
        os.replace(tmp, path)
    except BaseException as exc:
        with contextlib.suppress(FileNotFoundError):
            tmp.unlink()
        _raise_named(exc, path, tmp)
        raise


def _raise_named(exc: BaseException, path: Path, tmp: Path) -> None:
    """An ``OSError`` on the temporary (or with no file name, e.g. ``EFBIG`` from a write)
    becomes a :class:`BtfError` naming the output ``path``."""
    if not isinstance(exc, OSError):
        return
    names = {None, str(tmp), str(path)}
    if exc.filename is not None and not str(exc.filename).startswith(str(tmp)):
        if str(exc.filename) not in names:
            return
    reason = exc.strerror or str(exc) or type(exc).__name__
    raise BtfError(f"{path}: cannot write ({reason})") from exc


def marker_name(command: str) -> str:
    """The marker file a command leaves in an output folder.

    >>> marker_name("decode")
    '.btfcompress-decode.json'
    """
    return f".btfcompress-{command}.json"


def read_marker(folder: str | os.PathLike, command: str) -> dict | None:
    """The marker of ``command`` in ``folder`` as a dict, or None if absent or unreadable."""
    try:
        doc = json.loads((Path(folder) / marker_name(command)).read_text())
    except (OSError, ValueError, RecursionError):
        return None
    if not isinstance(doc, dict) or doc.get("command") != command:
        return None
    return doc


def is_empty_dir(path: str | os.PathLike) -> bool:
    """Whether the folder ``path`` has no entries at all."""
    with os.scandir(path) as it:
        return next(it, None) is None


@contextlib.contextmanager
def atomic_dir(path: str | os.PathLike, *, command: str) -> Iterator[Path]:
    """Yield a temporary directory next to ``path``; move its files into ``path`` on success.

    Callers check first that ``command`` may write ``path`` at all
    (:func:`btfcompress.outputs.check_dir`). A new or empty ``path`` appears at
    once, complete. Into an existing folder only the files written to the
    temporary directory are moved, each replacing its namesake; files the old
    marker of ``command`` lists that are not written again are removed;
    nothing else in the folder is touched. The marker
    (``.btfcompress-<command>.json``, listing the files) is written last.

    >>> import tempfile, pathlib
    >>> d = pathlib.Path(tempfile.mkdtemp())
    >>> _ = (d / "out").mkdir(), (d / "out" / "keep.txt").write_text("mine")
    >>> with atomic_dir(d / "out", command="demo") as tmp:
    ...     _ = (tmp / "a.txt").write_text("new")
    >>> sorted(p.name for p in (d / "out").iterdir())
    ['.btfcompress-demo.json', 'a.txt', 'keep.txt']
    """
    path = Path(path)
    if path.exists() and not path.is_dir():
        raise BtfError(f"{path}: exists and is not a directory")
    _check_parent(path)
    tmp = Path(tempfile.mkdtemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent))
    try:
        yield tmp
        marker = marker_name(command)
        files = sorted(p.relative_to(tmp).as_posix() for p in tmp.rglob("*") if not p.is_dir())
        files = [f for f in files if f != marker]
        doc = {"command": command, "files": files}
        (tmp / marker).write_text(json.dumps(doc, indent=1))
        _set_modes(tmp)
        if not path.exists() or is_empty_dir(path):
            os.replace(tmp, path)  # new or empty: the whole output appears at once
            return
        old = read_marker(path, command)
        for name in files:  # refuse before moving anything
            if (path / name).is_dir():
                raise BtfError(f"{path / name}: is a directory; cannot write a file there")
        for name in files:
            target = path / name
            target.parent.mkdir(parents=True, exist_ok=True)
            os.replace(tmp / name, target)
        new = set(files)
        for name in (old or {}).get("files", []):
            stale = path / str(name)
            if name not in new and _inside(stale, path) and stale.is_file():
                stale.unlink()
        os.replace(tmp / marker, path / marker)
        shutil.rmtree(tmp, ignore_errors=True)
    except BaseException as exc:
        shutil.rmtree(tmp, ignore_errors=True)
        _raise_named(exc, path, tmp)
        raise


def _inside(p: Path, folder: Path) -> bool:
    return Path(os.path.realpath(p)).is_relative_to(os.path.realpath(folder))


def _set_modes(tmp: Path) -> None:
    os.chmod(tmp, 0o777 & ~_umask())


class Terminated(BaseException):
    """Raised in the main thread on SIGTERM, so that temporary outputs are removed."""


@contextlib.contextmanager
def terminate_on_sigterm() -> Iterator[None]:
    """Within the block, SIGTERM raises :class:`Terminated` (as Ctrl-C raises KeyboardInterrupt).

    Every ``atomic_*`` context removes its temporary on any exception, so a
    terminated command leaves nothing behind. The previous handler is restored
    on exit; outside the main thread this does nothing.
    """

    def handler(signum, frame):
        raise Terminated(f"signal {signum}")

    try:
        previous = signal.signal(signal.SIGTERM, handler)
    except ValueError:  # not the main thread
        yield
        return
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)
