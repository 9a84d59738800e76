"""``info`` benchmark: describing each shared capture from headers vs decoding its first image.

Baseline: ``skimage.io.imread`` of one image of the capture (what a reader
that opened images to learn their size would pay at the least). Ours:
``btfcompress.io.describe.describe_stack`` on the whole capture (format
detection, light file, header probes of every image). ``speedup`` = baseline
time / ours, per capture and overall; best of ``--repeats`` in this process.
"""

from __future__ import annotations

import warnings

from eval.bench import best_time
from eval.paths import shared_data_dir

SETS = ["loewenkopf_rti", "diligent_cat", "ubo2003_wallpaper_tv000_pv000"] + [
    f"realrti/item{i}" for i in range(1, 9)
]


def add_arguments(parser) -> None:
    parser.add_argument("--repeats", type=int, default=3)


def run(args) -> dict:
    import skimage.io

    from btfcompress.io import open_stack
    from btfcompress.io.describe import describe_stack

    root = shared_data_dir()
    rows = {}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        for name in SETS:
            path = root / name
            if not path.exists():
                continue
            images = open_stack(path).metadata.get("images") or []
            ours = best_time(lambda p=path: describe_stack(p), args.repeats)
            row = {"info_seconds": ours}
            if images:
                base = best_time(lambda f=images[0]: skimage.io.imread(f), args.repeats)
                row.update({"one_image_decode_seconds": base, "speedup": base / ours})
            rows[name] = row
    total = sum(r["info_seconds"] for r in rows.values())
    return {
        "sets": rows,
        "max_info_seconds": max((r["info_seconds"] for r in rows.values()), default=None),
        "total_info_seconds": total,
        "repeats": args.repeats,
    }
