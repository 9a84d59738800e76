"""Lenient parsers for the text files of light stacks.

Every parser takes the file's text and a ``source`` name and raises a
one-line :class:`~btfcompress.errors.BtfError` ``"<source>:<line>: ..."`` on
anything it cannot accept; nothing else escapes (the tests fuzz them).

* :func:`parse_lp`: RTI ``.lp`` files. First non-blank line: the count N
  (trailing spaces allowed). Then N lines ``name lx ly lz``, separated by
  whitespace and/or commas; the name may contain spaces, subfolders or
  Windows backslashes (turned into ``/``). Blank lines anywhere and a missing
  final newline are fine.
* :func:`parse_rows`: whitespace/comma-separated numeric tables (DiLiGenT's
  ``light_directions.txt`` and ``light_intensities.txt``).
* :func:`parse_names`: one file name per non-blank line.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass

import numpy as np

from ..errors import BtfError

__all__ = ["LightList", "check_vector", "parse_lp", "parse_names", "parse_rows", "read_text"]

_SEPARATORS = " \t,;"
_SPLIT = re.compile(r"[\s,;]+")


@dataclass
class LightList:
    """Image names, their light vectors and where each was listed."""

    names: list[str]
    vectors: np.ndarray  # (N, 3) float64, as written (not normalised)
    lines: list[int]  # 1-based line number of each entry


def read_text(path) -> str:
    """A text file's content (UTF-8, BOM stripped, Latin-1 fallback)."""
    try:
        raw = path.read_bytes()
    except FileNotFoundError:
        raise BtfError(f"{path}: no such file") from None
    except OSError as exc:
        raise BtfError(f"{path}: cannot read ({exc})") from None
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError:
        text = raw.decode("latin-1")
    return text.lstrip("\ufeff")


def check_vector(vec, where: str) -> None:
    """Raise unless ``vec`` (3 floats) is finite and of non-zero length."""
    if not all(math.isfinite(v) for v in vec):
        raise BtfError(
            f"{where}: light vector {list(vec)} is not finite; expected 3 finite numbers"
        )
    if math.fsum(v * v for v in vec) <= 1e-24:
        raise BtfError(f"{where}: light vector {list(vec)} has zero length")


def parse_lp(text: str, source: str) -> LightList:
    """Parse an RTI ``.lp`` file.

    >>> ll = parse_lp("2  \\nimg\\\\a.jpg 0 0 1\\nb c.jpg,0.6,0,0.8", "x.lp")
    >>> ll.names, ll.vectors.tolist(), ll.lines
    (['img/a.jpg', 'b c.jpg'], [[0.0, 0.0, 1.0], [0.6, 0.0, 0.8]], [2, 3])
    """
    lines = text.splitlines()
    numbered = [(i + 1, ln.strip()) for i, ln in enumerate(lines) if ln.strip()]
    if not numbered:
        raise BtfError(f"{source}: empty; expected the light count on the first line")
    count_line, count_text = numbered[0]
    try:
        count = int(count_text.rstrip(",; \t"))
    except ValueError:
        raise BtfError(
            f"{source}:{count_line}: expected the light count (an integer), got {count_text[:40]!r}"
        ) from None
    if count < 1:
        raise BtfError(f"{source}:{count_line}: light count {count}; expected at least 1")
    names, vectors, where = [], [], []
    for line_no, body in numbered[1:]:
        split = _split_entry(body)
        if split is None:
            raise BtfError(f"{source}:{line_no}: expected 'name lx ly lz', got {body[:60]!r}")
        name, vec = split
        check_vector(vec, f"{source}:{line_no}")
        names.append(name.replace("\\", "/"))
        vectors.append(vec)
        where.append(line_no)
    if len(names) != count:
        raise BtfError(
            f"{source}:{count_line}: light count says {count}, but the file lists "
            f"{len(names)} image(s); expected them to match"
        )
    return LightList(names, np.asarray(vectors, dtype=np.float64).reshape(-1, 3), where)


def _split_entry(body: str) -> tuple[str, tuple[float, float, float]] | None:
    """``(name, (x, y, z))`` from ``name<sep>x<sep>y<sep>z``, scanning from the right
    (linear time; the name may hold spaces)."""
    values = []
    rest = body
    for _ in range(3):
        rest = rest.rstrip(_SEPARATORS)
        cut = max(rest.rfind(c) for c in _SEPARATORS)
        if cut < 0:
            return None
        try:
            values.append(float(rest[cut + 1 :]))
        except ValueError:
            return None
        rest = rest[:cut]
    name = rest.strip(_SEPARATORS + "\"'")
    if not name:
        return None
    return name, (values[2], values[1], values[0])


def parse_rows(text: str, source: str, *, columns: int) -> tuple[np.ndarray, list[int]]:
    """A numeric table with ``columns`` values per non-blank line.

    >>> parse_rows("1 2 3\\n\\n4,5,6\\n", "t.txt", columns=3)[0].tolist()
    [[1.0, 2.0, 3.0], [4.0, 5.0, 6.0]]
    """
    rows, where = [], []
    for i, ln in enumerate(text.splitlines()):
        body = ln.strip().strip(",;")
        if not body:
            continue
        parts = [p for p in _SPLIT.split(body) if p]
        try:
            values = [float(p) for p in parts]
        except ValueError:
            raise BtfError(
                f"{source}:{i + 1}: expected {columns} numbers, got {body[:60]!r}"
            ) from None
        if len(values) != columns:
            raise BtfError(f"{source}:{i + 1}: expected {columns} numbers, got {len(values)}")
        rows.append(values)
        where.append(i + 1)
    return np.asarray(rows, dtype=np.float64).reshape(-1, columns), where


def parse_names(text: str, source: str) -> tuple[list[str], list[int]]:
    """One file name per non-blank line (backslashes become ``/``)."""
    names, where = [], []
    for i, ln in enumerate(text.splitlines()):
        if ln.strip():
            names.append(ln.strip().replace("\\", "/"))
            where.append(i + 1)
    if not names:
        raise BtfError(f"{source}: no file names; expected one per line")
    return names, where
