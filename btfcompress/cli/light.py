"""``btfcompress light FILE.btfc PHOTO``: the directional light of a photo of the surface."""

from __future__ import annotations

from ..infra.errors import BtfError
from . import common_options


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "light",
        help="estimate the light direction of a photo of the compressed surface",
        description="The directional light of a photo of the same surface from the same view: "
        "a search over the hemisphere with the file's own model (in its fitting domain), then "
        "local refinement. Prints the direction, its elevation and azimuth (degrees; +x image "
        "right, +y image up, +z toward the camera), a calibrated 95 % uncertainty radius, the "
        "intensity relative to the capture's exposure and a per-channel colour scale. "
        "Integer photos are on the capture's stored scale (sRGB for 8-bit captures); EXR is "
        "linear. See docs/inverse.md.",
    )
    p.add_argument("file", metavar="FILE.btfc", help="the compressed texture")
    p.add_argument("photo", metavar="PHOTO", help="a photo of it (JPEG, PNG, TIFF or EXR)")
    p.add_argument(
        "--gain",
        default="grey",
        choices=["grey", "colour", "none"],
        help="the photo's exposure: one unknown gain, one per channel, or the capture's own",
    )
    p.add_argument(
        "--robust",
        action="store_true",
        help="down-weight samples the model cannot explain (highlights, dust): Cauchy "
        "reweighting of the residuals",
    )
    p.add_argument(
        "--no-error-model",
        action="store_true",
        help="plain least squares even if the file holds an error model (encode --light-errors K)",
    )
    p.add_argument(
        "--region",
        metavar="Y0,Y1,X0,X1",
        help="use only these texels (the photo is then the region's crop)",
    )
    common_options(p)
    p.set_defaults(func=run)


def run(args) -> dict:
    from pathlib import Path

    from ..codec import open_compressed
    from ..lighting.inverse import LightEstimator, read_photo

    if not Path(args.file).is_file():
        raise BtfError(f"{args.file}: no such file")
    stack = open_compressed(args.file)
    region = None
    if args.region is not None:
        try:
            region = tuple(int(v) for v in args.region.split(","))
        except ValueError:
            region = ()
        if len(region) != 4:
            raise BtfError(f"--region: expected Y0,Y1,X0,X1 (four integers), got {args.region!r}")
    estimator = LightEstimator(
        stack, region=region, error_model=False if args.no_error_model else None
    )
    photo = read_photo(args.photo, stack)
    result = estimator.estimate(photo, gain=args.gain, robust=args.robust, name=str(args.photo))
    return {
        "file": str(args.file),
        "photo": str(args.photo),
        "gain_model": args.gain,
        "robust": args.robust,
        # the file's error model weighed the search (encode --light-errors K)
        "error_model": estimator.error is not None,
        **result.to_dict(),
    }
