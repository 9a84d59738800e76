"""Progress bars for long work: tqdm, silent off a TTY or when asked to be quiet."""

from __future__ import annotations

import sys
from collections.abc import Iterable
from typing import TypeVar

from tqdm.auto import tqdm

T = TypeVar("T")

#: Set by the CLI's ``--quiet``; library callers pass ``quiet=`` instead.
QUIET = False


def progress(
    iterable: Iterable[T], *, desc: str, total: int | None = None, quiet: bool | None = None
) -> Iterable[T]:
    """Wrap ``iterable`` in a progress bar on stderr, only when stderr is a TTY."""
    silent = QUIET if quiet is None else quiet
    disable = silent or not sys.stderr.isatty()
    return tqdm(
        iterable,
        desc=desc,
        total=total,
        disable=disable,
        leave=False,
        file=sys.stderr,
        dynamic_ncols=True,
    )
