"""``startup`` benchmark: ``btfcompress info CAPTURE`` as a process vs ``python -c "import numpy"``.

Both are run as fresh processes with the same interpreter (best of
``--repeats`` after one warm-up each). Ours: ``python -m btfcompress info`` on a
shared capture (headers only) and on a ``.btfc`` written once beforehand.
``speedup`` = baseline time / ours on the capture; the target is >= 0.4 (at
most 2.5 times the cost of starting Python with numpy), which holds only if
``info`` imports no torch.
"""

from __future__ import annotations

import os
import subprocess
import sys
import tempfile
import warnings
from pathlib import Path

from eval.bench import best_time
from eval.paths import shared_data_dir

REPO = Path(__file__).resolve().parents[1]


def add_arguments(parser) -> None:
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--capture", default="loewenkopf_rti", help="a folder of ../shared/data")


def _process(argv: list[str]):
    env = {**os.environ, "PYTHONPATH": str(REPO)}

    def run() -> None:
        subprocess.run(
            argv, env=env, check=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL
        )

    return run


def run(args) -> dict:
    capture = shared_data_dir() / args.capture
    py = sys.executable
    base = best_time(_process([py, "-c", "import numpy"]), args.repeats)
    ours = best_time(_process([py, "-m", "btfcompress", "info", str(capture)]), args.repeats)
    with tempfile.TemporaryDirectory() as d, warnings.catch_warnings():
        warnings.simplefilter("ignore")
        from btfcompress.codec import encode
        from btfcompress.io import open_stack

        btfc = Path(d) / "x.btfc"
        encode(open_stack(capture), btfc, basis="ptm", order=2, quiet=True)
        ours_btfc = best_time(_process([py, "-m", "btfcompress", "info", str(btfc)]), args.repeats)
    helps = best_time(_process([py, "-m", "btfcompress", "--help"]), args.repeats)
    return {
        "capture": args.capture,
        "import_numpy_seconds": base,
        "info_capture_seconds": ours,
        "info_btfc_seconds": ours_btfc,
        "help_seconds": helps,
        "speedup": base / ours,
        "speedup_btfc": base / ours_btfc,
        "target": 0.4,
        "repeats": args.repeats,
    }
