"""``btfcompress export FILE.btfc -o DIR --target NAME`` and ``btfcompress export --list``."""

from __future__ import annotations

from ..errors import BtfError
from . import common_options


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "export",
        help="export a .btfc to renderer and viewer formats",
        description="Write the file's RGB coefficients for a renderer or viewer "
        "(--list names the targets). DIR must not exist.",
    )
    p.add_argument("file", nargs="?", metavar="FILE.btfc", help="the compressed file to export")
    p.add_argument("-o", "--output", metavar="DIR", help="a new directory for the export")
    p.add_argument("--target", metavar="NAME", help="see --list")
    p.add_argument("--list", action="store_true", help="name the targets and exit")
    p.add_argument("--half", action="store_true", help="exr: half-float textures")
    common_options(p)
    p.set_defaults(func=run)


def run(args) -> dict | None:
    from ..export import TARGETS, export

    if args.list:
        if args.json:
            return {name: desc for name, (_, desc, _) in TARGETS.items()}
        for name, (_, desc, bases) in TARGETS.items():
            which = "any analytic basis" if bases == ("all",) else " or ".join(bases)
            print(f"{name:8s} {desc} [{which}]")
        return None
    if not args.file or not args.output or not args.target:
        raise BtfError("export: give FILE.btfc, -o DIR and --target NAME (or --list)")
    options = {}
    if args.half:
        if args.target != "exr":
            raise BtfError("--half: only for --target exr")
        options["half"] = True
    return export(args.file, args.output, args.target, **options)
