"""Against the field's tool: relight-cli and ``btfcompress encode`` as whole processes.

``python -m eval.bench peer [--input DIR] [--repeats 3] [--with-torch]``

relight-cli (https://github.com/cnr-isti-vclab/relight, the fitter behind
RelightLab and OpenLIME) is not part of this project and is not built by it:
build it yourself and point ``RELIGHT_CLI`` at the binary (or put
``relight-cli`` on ``PATH``). Without it the benchmark prints
``{"skipped": true, "reason": ...}``.

In the same run, alternately (so load drift hits both alike), best of
``--repeats``, each a whole process (start-up, reading the images, the search,
the coding):

* relight: ``relight-cli -b rbf -p 9 -q 75 -I srgb INPUT OUT/`` (9 RBF-PCA
  planes, JPEG quality 75: its best mode on every shared capture);
* ours: ``python -m btfcompress encode INPUT -o X.btfc --json --quiet``, the
  default a user runs (``--basis auto``: the search, then the image-coded planes);
* with ``--with-torch``, the same command with ``--engine torch`` too (``torch_engine_*``).

Reported: both wall times and ``speedup`` = relight wall / ours (the target is
``>= 1/3``: within 3x), both processes' CPU seconds (user + system, best of the
repeats: less sensitive to a loaded machine than wall time), our ``encode_seconds``
and ``search_seconds`` (inside the process), the engine that wrote our file and the
one that ran the search (``ours_engine``, ``ours_search_engine``), what auto chose,
both outputs' bytes, and PSNR on every captured light on the stored 8-bit scale:
ours from the encode report (every light is fitted, so this equals ``btfcompress eval``),
relight's from
:mod:`eval.relight_format`, which renders its folder as the web viewer does
(``relight-cli -e`` prints NaN at the commit this was written against).
"""

from __future__ import annotations

import json
import os
import resource
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
DEFAULT = REPO / ".." / "shared" / "data" / "realrti" / "item3"
RELIGHT_ARGS = ["-b", "rbf", "-p", "9", "-q", "75", "-I", "srgb"]


def add_arguments(parser) -> None:
    parser.add_argument("--input", default=str(DEFAULT), help="an RTI .lp folder")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument(
        "--with-torch",
        action="store_true",
        help="also time the same command with --engine torch, alternating (before/after)",
    )


def find_relight() -> tuple[str | None, str]:
    """``(path, how)`` of relight-cli: ``$RELIGHT_CLI``, else ``PATH``; None when absent."""
    env = os.environ.get("RELIGHT_CLI")
    if env:
        if Path(env).is_file() and os.access(env, os.X_OK):
            return env, "RELIGHT_CLI"
        return None, f"RELIGHT_CLI={env} is not an executable file"
    found = shutil.which("relight-cli")
    if found:
        return found, "PATH"
    return None, "relight-cli not found: set RELIGHT_CLI to the binary or put it on PATH"


def _timed(cmd: list[str], **kwargs) -> tuple[float, float, subprocess.CompletedProcess]:
    """Wall seconds, CPU seconds (user + system, the process and its children) and the
    result of one run."""
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    t = time.perf_counter()
    done = subprocess.run(cmd, capture_output=True, text=True, **kwargs)
    wall = time.perf_counter() - t
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    cpu = (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)
    return wall, cpu, done


def run(args) -> dict:
    from eval.relight_format import score

    relight, how = find_relight()
    if relight is None:
        return {"skipped": True, "reason": how, "speedup": None}
    from btfcompress.io import open_stack

    images = [Path(n) for n in open_stack(args.input).metadata["images"]]
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    ours_cmd = [sys.executable, "-m", "btfcompress", "encode", args.input]
    relight_times, ours_times, encode_seconds, search_seconds = [], [], [], []
    relight_cpu, ours_cpu, torch_runs = [], [], []
    with tempfile.TemporaryDirectory(prefix="btfc-peer-") as tmp:
        tmp = Path(tmp)
        for k in range(args.repeats):
            out_dir = tmp / f"relight{k}"
            seconds, cpu, done = _timed([relight, *RELIGHT_ARGS, args.input, str(out_dir)])
            if done.returncode != 0 or not (out_dir / "info.json").is_file():
                tail = (done.stderr or done.stdout).strip().splitlines()[-1:]
                return {"skipped": True, "reason": f"relight-cli failed: {tail}", "speedup": None}
            relight_times.append(seconds)
            relight_cpu.append(cpu)
            out_file = tmp / f"ours{k}.btfc"
            cmd = [*ours_cmd, "-o", str(out_file), "--json", "--quiet"]
            seconds, cpu, done = _timed(cmd, env=env, cwd=REPO)
            if done.returncode != 0:
                raise RuntimeError(f"btfcompress encode failed: {done.stderr.strip()}")
            ours_times.append(seconds)
            ours_cpu.append(cpu)
            report = json.loads(done.stdout)
            encode_seconds.append(report["encode_seconds"])
            search_seconds.append((report.get("auto") or {}).get("search_seconds"))
            if getattr(args, "with_torch", False):
                cmd = [*ours_cmd, "-o", str(tmp / f"torch{k}.btfc"), "--json", "--quiet"]
                seconds, cpu, done = _timed([*cmd, "--engine", "torch"], env=env, cwd=REPO)
                if done.returncode != 0:
                    raise RuntimeError(f"btfcompress encode failed: {done.stderr.strip()}")
                torch_runs.append((seconds, cpu, json.loads(done.stdout)))
        relight_score = score(tmp / "relight0", images)
    best_relight, best_ours = min(relight_times), min(ours_times)
    extra = {}
    if torch_runs:
        best = min(torch_runs, key=lambda r: r[0])
        extra = {
            "torch_engine_seconds": best[0],
            "torch_engine_cpu_seconds": min(r[1] for r in torch_runs),
            "torch_engine_speedup": best_relight / best[0],
            "torch_engine_seconds_all": [r[0] for r in torch_runs],
            "torch_engine_bytes": best[2]["bytes"],
            "torch_engine_psnr_db": best[2]["psnr_db"],
        }
    return {
        "speedup": best_relight / best_ours,
        "target_speedup": 1 / 3,
        "relight_seconds": best_relight,
        "ours_seconds": best_ours,
        "ours_encode_seconds": min(encode_seconds),
        "ours_search_seconds": min(s for s in search_seconds if s is not None)
        if any(s is not None for s in search_seconds)
        else None,
        "relight_seconds_all": relight_times,
        "ours_seconds_all": ours_times,
        "relight_cpu_seconds": min(relight_cpu),
        "ours_cpu_seconds": min(ours_cpu),
        "ours_engine": report.get("engine"),
        "ours_search_engine": (report.get("auto") or {}).get("search_engine", "torch"),
        "ours_choice": ((report.get("auto") or {}).get("choice") or {}).get("label"),
        "relight_bytes": relight_score["bytes"],
        "ours_bytes": report["bytes"],
        "relight_psnr_db": relight_score["psnr_db"],
        "ours_psnr_db": report["psnr_db"],
        "num_lights": relight_score["num_lights"],
        "psnr_scale": "stored 8-bit sRGB values / 255, every captured light",
        "relight_cli": relight,
        "relight_found_via": how,
        "relight_args": RELIGHT_ARGS,
        "ours_args": [],
        "input": args.input,
        "repeats": args.repeats,
        "timing": "whole processes, wall clock, alternating (relight, ours), best of repeats",
        **extra,
    }
