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
    p.add_argument(
        "file",
        metavar="FILE.btfc",
        nargs="+",
        help="the compressed texture; several files of the same capture (e.g. encoded with "
        "different bases): each estimates the light and the one with the smallest "
        "uncertainty radius is reported",
    )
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
    from ..lighting.inverse import LightEstimator, read_photo, smallest_uncertainty

    for file in args.file:
        if not Path(file).is_file():
            raise BtfError(f"{file}: no such file")
    region = None
    if args.region is not None:
        try:
            region = tuple(int(v) for v in args.region.split(","))
        except ValueError:
            region = ()
        if len(region) != 4:
            raise BtfError(f"--region: expected Y0,Y1,X0,X1 (four integers), got {args.region!r}")
    outs = []
    for file in args.file:
        stack = open_compressed(file)
        estimator = LightEstimator(
            stack, region=region, error_model=False if args.no_error_model else None
        )
        photo = read_photo(args.photo, stack)
        result = estimator.estimate(photo, gain=args.gain, robust=args.robust, name=str(args.photo))
        outs.append(
            {
                "file": str(file),
                "photo": str(args.photo),
                "gain_model": args.gain,
                "robust": args.robust,
                # the file's error model weighed the search (encode --light-errors K)
                "error_model": estimator.error is not None,
                **result.to_dict(),
            }
        )
    best = outs[smallest_uncertainty([o["uncertainty_deg"] for o in outs])]
    if len(outs) == 1:
        return best
    keys = ("file", "direction", "uncertainty_deg", "error_model")
    return {**best, "files": [{k: o[k] for k in keys} for o in outs]}
