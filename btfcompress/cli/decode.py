"""``btfcompress decode FILE.btfc -o DIR [--lights FILE | --light X,Y,Z] [--format png|exr]``."""

from __future__ import annotations

from pathlib import Path

import torch

from ..errors import BtfError
from . import common_options, overwrite_option

#: ``--format`` -> the io writer's format name.
FORMATS = {"png": "png16", "exr": "exr-float"}


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "decode",
        help="decode a .btfc file to an image stack",
        description="Write the decoded images plus lights.json (readable by every btfcompress "
        "command). Default lights: the fitted ones; --lights / --light relight.",
    )
    p.add_argument("file", metavar="FILE.btfc")
    p.add_argument("-o", "--output", required=True, metavar="DIR")
    lights = p.add_mutually_exclusive_group()
    lights.add_argument(
        "--lights", metavar="FILE", help="light directions: an RTI .lp file or rows of 'x y z'"
    )
    lights.add_argument("--light", metavar="X,Y,Z", help="one light direction")
    p.add_argument(
        "--format",
        default="png",
        choices=sorted(FORMATS),
        help="png: 16-bit linear PNG; exr: float32 OpenEXR",
    )
    p.add_argument(
        "--region", metavar="Y0,Y1,X0,X1", default=None, help="decode only this texel region"
    )
    overwrite_option(p)
    common_options(p)
    p.set_defaults(func=run)


def read_lights(path: str) -> torch.Tensor:
    """Light directions ``(N, 3)`` from an ``.lp`` file or a table of ``x y z`` rows."""
    from ..directions import normalize_lights
    from ..io.textfiles import parse_lp, parse_rows, read_text

    text = read_text(Path(path))
    first = next((ln.strip() for ln in text.splitlines() if ln.strip()), "")
    if first.rstrip(",; \t").isdigit():
        lights = parse_lp(text, path)
        lights.check_count(path)  # no images here to tell which reading is right
        vectors = lights.vectors
    else:
        vectors = parse_rows(text, path, columns=3)[0]
    if len(vectors) == 0:
        raise BtfError(f"{path}: no light directions")
    return normalize_lights(vectors, source=path)


def _ints(text: str, count: int, what: str) -> list[float]:
    parts = [p for p in text.replace(" ", "").split(",") if p]
    try:
        values = [float(p) for p in parts]
    except ValueError:
        values = []
    if len(values) != count:
        raise BtfError(f"{what}: expected {count} comma-separated numbers, got {text!r}")
    return values


def run(args) -> dict:
    from ..codec import open_compressed
    from ..directions import normalize_lights
    from ..io.writers import write_stack
    from ..outputs import check_dir

    inputs = [p for p in (args.file, args.lights) if p]
    check_dir(args.output, command="decode", inputs=inputs, overwrite=args.overwrite)
    stack = open_compressed(args.file)
    dirs = None
    if args.lights:
        dirs = read_lights(args.lights)
    elif args.light:
        dirs = normalize_lights([_ints(args.light, 3, "--light")], source="--light")
    region = None
    if args.region:
        region = tuple(int(v) for v in _ints(args.region, 4, "--region"))
    btf = stack.decode(dirs, region=region)
    out = write_stack(
        btf,
        args.output,
        format=FORMATS[args.format],
        quiet=args.quiet or None,
        overwrite=args.overwrite,
        inputs=inputs,
    )
    return {
        "path": str(out),
        "num_lights": btf.num_lights,
        "height": btf.height,
        "width": btf.width,
        "channels": btf.channels,
        "format": FORMATS[args.format],
        "relit": dirs is not None,
    }
