"""Where the evaluation finds things: the repository and the shared captures."""

from __future__ import annotations

from pathlib import Path

#: The repository root.
REPO = Path(__file__).resolve().parent.parent


def shared_data_dir() -> Path:
    """``../shared/data`` beside the repository (the real captures; never copied in)."""
    return (REPO.parent / "shared" / "data").resolve()
