"""The ``btfcompress`` command line: argument parsing and dispatch only.

Each command is a module in this package with ``register(subparsers)``, which
adds its parser and sets ``func`` to a function ``(args) -> dict | None``.
A dict result is printed as one JSON object with ``--json``, or as
``key: value`` lines otherwise. Errors print one line on stderr and exit 2;
``--debug`` shows the traceback.
"""

from __future__ import annotations

import argparse
import importlib
import json
import sys
import warnings

from ..errors import BtfError

#: Command modules, in help order.
COMMANDS = ["simulate", "spectrum", "info", "encode", "decode", "relight", "evaluate"]


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="btfcompress",
        description="Compress BTFs and multi-light image stacks (RTI, photometric stereo).",
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    sub.required = True
    for name in COMMANDS:
        importlib.import_module(f"{__name__}.{name}").register(sub)
    return parser


def common_options(parser: argparse.ArgumentParser) -> None:
    """``--json``, ``--quiet`` and ``--debug``, on every command."""
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    parser.add_argument("--quiet", action="store_true", help="no progress bars")
    parser.add_argument("--debug", action="store_true", help="show tracebacks on error")


def linear_option(parser: argparse.ArgumentParser) -> None:
    """``--linear``: 8-bit input images are already linear (reader option ``assume_linear``)."""
    parser.add_argument(
        "--linear",
        dest="assume_linear",
        action="store_true",
        help="8-bit input images are already linear (no sRGB decoding)",
    )


def print_result(result: dict, as_json: bool) -> None:
    if as_json:
        print(json.dumps(result, allow_nan=False, default=str))
        return
    for key, value in result.items():
        if isinstance(value, float):
            value = f"{value:.6g}"
        elif isinstance(value, list) and len(value) > 8:
            head = ", ".join(f"{v:.4g}" if isinstance(v, float) else str(v) for v in value[:8])
            value = f"[{head}, ...] ({len(value)} values)"
        print(f"{key}: {value}")


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    from .. import progress

    progress.QUIET = bool(getattr(args, "quiet", False))
    debug = bool(getattr(args, "debug", False))
    saved_format = warnings.formatwarning
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("default")
            warnings.formatwarning = lambda m, c, *a, **k: f"btfcompress: warning: {m}\n"
            result = args.func(args)
    except (BtfError, OSError) as exc:
        if debug:
            raise
        msg = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
        print(f"btfcompress: error: {msg}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("btfcompress: interrupted", file=sys.stderr)
        return 130
    finally:
        warnings.formatwarning = saved_format
    if isinstance(result, dict):
        print_result(result, bool(getattr(args, "json", False)))
    return 0
