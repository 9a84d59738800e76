"""Where an encode's time goes: ``python -m eval.profile_encode [INPUT] [--basis pca --coeffs 9]
[--engine torch|numpy]``.

Runs one :func:`btfcompress.codec.encode` in this process with timers wrapped
around the functions of each stage and prints a table (and ``--json``):

* ``open``: opening the input (header probes);
* ``read``: decoding images / reading rows (``StackSource.read_rows`` of every pass);
* ``colour``: the transfer and colour transforms of the input values;
* ``sample``: gathering the texels a data-driven model learns from (``sample_texels``,
  its reads excluded);
* ``learn``: a data-driven model's ``learn``;
* ``project``: the projection onto the light model (``codec.project``);
* ``measure``: the image coding's measurement of the planes (``measure_tile``);
* ``allocate``: its allocation of levels (``allocate``);
* ``code``: quantisation and zstd coding of the tiles, image coding of levels not
  kept from the measurement, and the file's write-out;
* ``check``: decoding the written file's planes (an image-coded file's PSNR is
  measured on what it decodes to);
* ``unquant``: the projection pass's error of the unquantised model
  (``psnr_unquantised_db``: reconstruction, differences and float64 sums);
* ``psnr``: the pass that reconstructs every fitted light to measure PSNR
  (reconstruction and the stored-scale transfer of both sides);
* ``other``: the rest of ``encode`` (sampling, bookkeeping).

Times are exclusive (a stage's time excludes the stages it calls), wall clock
(``--cpu``: the process's CPU seconds, every thread: steadier on a loaded machine),
best of ``--repeats`` (per stage, from the fastest whole run). The whole-process
cost (``python -m btfcompress encode``) adds the interpreter and imports, printed
as ``import_seconds`` (``python -c "import btfcompress.cli, torch"`` timed as
a process).
"""

from __future__ import annotations

import argparse
import contextlib
import importlib
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
DEFAULT = REPO / ".." / "shared" / "data" / "realrti" / "item3"

#: (stage, module, attribute path) wrapped with a timer; missing ones are skipped,
#: so the table survives refactors of the codec (add the new names here).
TARGETS = [
    ("read", "btfcompress.io.stack", "ImageStackSource.read_rows"),
    ("read", "btfcompress.io.stack", "ImageStackSource.read_stored_rows"),
    ("read", "btfcompress.io.native", "NativeSource.read_rows"),
    ("colour", "btfcompress.codec.stages", "Transfer.forward"),
    ("colour", "btfcompress.codec.stages", "Colour.forward"),
    ("sample", "btfcompress.codec.encode", "sample_texels"),
    ("learn", "btfcompress.models.pca", "PCAModel.learn"),
    ("learn", "btfcompress.models.neural", "NeuralModel.learn"),
    ("project", "btfcompress.codec.encode", "project"),
    ("code", "btfcompress.codec.stages", "Quantizer.forward"),
    ("code", "btfcompress.codec.stages", "Quantizer.inverse"),
    ("code", "btfcompress.codec.container", "ContainerWriter.add"),
    ("code", "btfcompress.codec.container", "ContainerWriter.__exit__"),
    ("measure", "btfcompress.codec.planes.coder", "measure_tile"),
    ("allocate", "btfcompress.codec.planes.coder", "allocate"),
    ("allocate", "btfcompress.codec.planes.search", "allocate"),
    ("code", "btfcompress.codec.planes.coder", "PlaneCoder.encode_tile"),
    ("check", "btfcompress.codec.decode", "CompressedStack._tile_planes"),
    ("check", "btfcompress.codec.planes.coder", "PlaneCoder.decode_tile"),
    ("unquant", "btfcompress.codec.encode", "_Unquantised.add"),
    ("psnr", "btfcompress.codec.encode", "reconstruct_planes"),
    ("psnr", "btfcompress.codec.encode", "stored_scale"),
    ("psnr", "btfcompress.codec.encode", "_stored_error"),
    ("psnr", "btfcompress.codec.encode", "_Pipeline.stored_error"),
    # the NumPy engine (--engine numpy): its stages are functions of their own
    ("read", "btfcompress.codec.numpy_engine", "_Planar.__init__"),
    ("learn", "btfcompress.codec.numpy_engine", "_learn"),
    ("project", "btfcompress.codec.numpy_engine", "_project"),
    ("code", "btfcompress.codec.numpy_engine", "_quantise"),
    ("code", "btfcompress.codec.numpy_engine", "_write"),
    ("psnr", "btfcompress.codec.numpy_engine", "_errors"),
]
STAGES = [
    "open",
    "read",
    "colour",
    "sample",
    "learn",
    "project",
    "unquant",
    "measure",
    "allocate",
    "code",
    "check",
    "psnr",
    "other",
]


class _Clock:
    """Exclusive wall time per stage, for nested wrapped calls."""

    def __init__(self, timer=time.perf_counter):
        self.timer = timer
        self.totals = dict.fromkeys(STAGES, 0.0)
        self.calls = dict.fromkeys(STAGES, 0)
        self._stack: list[list] = []  # [stage, start, child_time]

    def wrap(self, stage: str, fn):
        clock = self

        def timed(*args, **kwargs):
            clock._stack.append([stage, clock.timer(), 0.0])
            try:
                return fn(*args, **kwargs)
            finally:
                st, start, child = clock._stack.pop()
                spent = clock.timer() - start
                clock.totals[st] += spent - child
                clock.calls[st] += 1
                if clock._stack:
                    clock._stack[-1][2] += spent

        timed.__wrapped__ = fn
        return timed


@contextlib.contextmanager
def _instrumented(clock: _Clock):
    undo = []
    for stage, module_name, attr in TARGETS:
        try:
            module = importlib.import_module(module_name)
        except ImportError:
            continue
        owner, *rest = attr.split(".")
        obj = getattr(module, owner, None)
        if obj is None:
            continue
        if rest:
            holder, name = obj, rest[0]
            if name not in vars(holder):  # only where it is defined, not inherited
                continue
        else:
            holder, name = module, owner
        original = getattr(holder, name)
        setattr(holder, name, clock.wrap(stage, original))
        undo.append((holder, name, original))
    try:
        yield
    finally:
        for holder, name, original in reversed(undo):
            setattr(holder, name, original)


def import_seconds(repeats: int = 3, engine: str = "torch") -> float:
    """Best wall time of a fresh interpreter importing the CLI and torch (the NumPy
    engine: the CLI, the engine and the readers, no torch)."""
    code = (
        "import btfcompress.cli, btfcompress.codec, torch"
        if engine == "torch"
        else "import btfcompress.cli, btfcompress.codec.numpy_engine, btfcompress.io"
    )
    best = float("inf")
    for _ in range(repeats):
        t = time.perf_counter()
        subprocess.run([sys.executable, "-c", code], check=True)
        best = min(best, time.perf_counter() - t)
    return best


def profile(
    input_path: str,
    *,
    repeats: int = 1,
    engine: str = "torch",
    cpu: bool = False,
    **encode_args,
) -> dict:
    """One profiled encode per repeat; the fastest run's stage table.

    ``engine="numpy"``: :func:`btfcompress.codec.numpy_engine.encode_numpy` (``basis`` pca,
    ``quant`` u8 only). ``cpu``: the process's CPU seconds (``time.process_time``, every
    thread) instead of wall seconds: the work done, steadier on a loaded machine.
    """
    timer = time.process_time if cpu else time.perf_counter
    from btfcompress import codec
    from btfcompress.io import open_stack

    if engine == "numpy":
        from btfcompress.codec.numpy_engine import encode_numpy

        coeffs = encode_args["coeffs"]
        if encode_args.get("basis") != "pca" or encode_args.get("quant") != "u8":
            raise SystemExit("--engine numpy: only --basis pca --quant u8")

        def run_encode(source, path, quiet):
            return encode_numpy(source, path, coeffs=coeffs, quiet=quiet)
    else:

        def run_encode(source, path, quiet):
            return codec.encode(source, path, quiet=quiet, **encode_args)

    best = None
    for _ in range(repeats):
        clock = _Clock(timer)
        with tempfile.TemporaryDirectory() as tmp, _instrumented(clock):
            t0 = timer()
            source = open_stack(input_path)
            t1 = timer()
            report = run_encode(source, Path(tmp) / "x.btfc", True)
            total = timer() - t0
        clock.totals["open"] = t1 - t0
        clock.totals["other"] = total - sum(v for k, v in clock.totals.items() if k != "other")
        run = {"total_seconds": total, "encode_seconds": report["encode_seconds"]}
        run["stages"] = {k: {"seconds": clock.totals[k], "calls": clock.calls[k]} for k in STAGES}
        run["psnr_db"], run["bytes"] = report["psnr_db"], report["bytes"]
        if best is None or total < best["total_seconds"]:
            best = run
    return best


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m eval.profile_encode", description=__doc__)
    parser.add_argument("input", nargs="?", default=str(DEFAULT))
    parser.add_argument("--basis", default="pca")
    parser.add_argument("--coeffs", type=int, default=9)
    parser.add_argument("--order", type=int, default=None, help="instead of --coeffs")
    parser.add_argument("--constant", action="store_true", help="legendre-fourier's constant")
    parser.add_argument("--quant", default="u8", help="u8 ... or none (the image coding)")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--threads", type=int, default=None, help="the thread budget")
    parser.add_argument("--engine", default="torch", choices=["torch", "numpy"])
    parser.add_argument("--cpu", action="store_true", help="CPU seconds instead of wall")
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args(argv)
    from btfcompress.infra.threads import get_threads, set_threads

    if args.threads:
        set_threads(args.threads, torch=args.engine == "torch")
    result = profile(
        args.input,
        repeats=args.repeats,
        engine=args.engine,
        cpu=args.cpu,
        basis=args.basis,
        coeffs=None if args.order else args.coeffs,
        order=args.order,
        model_options={"constant": True} if args.constant else None,
        quant=None if args.quant == "none" else args.quant,
    )
    result.update(
        {
            "input": args.input,
            "basis": args.basis,
            "coeffs": args.coeffs,
            "quant": args.quant,
            "engine": args.engine,
            "cpu_seconds": args.cpu,
            "threads": get_threads(),
            "torch_threads": get_threads() if args.engine == "torch" else None,
            "import_seconds": import_seconds(engine=args.engine),
        }
    )
    if args.json:
        print(json.dumps(result, allow_nan=False))
        return 0
    total = result["total_seconds"]
    print(f"{'stage':<8} {'seconds':>8} {'share':>6} {'calls':>6}")
    for k in STAGES:
        s = result["stages"][k]
        print(f"{k:<8} {s['seconds']:8.3f} {s['seconds'] / total:6.1%} {s['calls']:6d}")
    print(f"{'total':<8} {total:8.3f}  (encode_seconds {result['encode_seconds']:.3f})")
    print(f"import   {result['import_seconds']:8.3f}  (a fresh interpreter, not in total)")
    print(f"psnr_db {result['psnr_db']:.4f}, bytes {result['bytes']}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
