"""The same settings give byte-identical single-view files with 1 or 2 threads and 1 or 2
Dask workers, and multi-view files with 1 or 2 workers through the CLI (the library's
multi-view mapper: tests/test_codec_multiview.py)."""

from __future__ import annotations

import hashlib
import os
import subprocess
import sys
from pathlib import Path

import pytest

pytestmark = pytest.mark.slow

REPO = Path(__file__).resolve().parents[1]


def _run(*args: str) -> None:
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    cmd = [sys.executable, "-m", "btfcompress", *args, "--quiet"]
    done = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=900)
    assert done.returncode == 0, done.stderr


def _digest(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


@pytest.fixture(scope="module")
def stack(tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("det") / "g.btfd"
    _run("simulate", "gravel", "--size", "40", "--lights", "60", "-o", str(path))
    return path


@pytest.mark.parametrize(
    "options",
    [
        ["--basis", "hsh", "--order", "3"],
        ["--basis", "legendre-fourier", "--order", "3", "--quant", "u8", "--tile-rows", "8"],
        pytest.param(
            ["--basis", "pca", "--coeffs", "5", "--engine", "torch"],
            marks=pytest.mark.xfail(
                strict=False,
                reason="the torch pca model's learning depends on the thread count "
                "(the same with the code before [door]); the float16 tables of a compact "
                "file usually round the difference away",
            ),
        ),
        ["--basis", "legendre-fourier", "--order", "3", "--spatial-rank", "6"],
        ["--basis", "hsh", "--order", "3", "--max-bytes", "30000", "--tile-rows", "16"],
    ],
    ids=["coded", "u8-tiles", "pca", "spatial", "max-bytes"],
)
def test_threads_give_the_same_file(stack, tmp_path, options):
    one, two = tmp_path / "one.btfc", tmp_path / "two.btfc"
    _run("encode", str(stack), "-o", str(one), "--threads", "1", *options)
    _run("encode", str(stack), "-o", str(two), "--threads", "2", *options)
    assert _digest(one) == _digest(two)


def test_auto_with_threads_gives_the_same_file(stack, tmp_path):
    one, two = tmp_path / "one.btfc", tmp_path / "two.btfc"
    _run("encode", str(stack), "-o", str(one), "--threads", "1")
    _run("encode", str(stack), "-o", str(two), "--threads", "2")
    assert _digest(one) == _digest(two)


def test_workers_give_the_same_file(stack, tmp_path):
    pytest.importorskip("distributed")
    options = ["--basis", "hsh", "--order", "3", "--tile-rows", "16"]
    here, spread = tmp_path / "here.btfc", tmp_path / "spread.btfc"
    _run("encode", str(stack), "-o", str(here), *options)
    _run("encode", str(stack), "-o", str(spread), "--workers", "2", *options)
    assert _digest(here) == _digest(spread)


@pytest.mark.parametrize("options", [["--quant", "u8"], []], ids=["u8", "coded"])
def test_multiview_workers_give_the_same_file(tmp_path, options):
    """A multi-view file over 2 workers, quantised (once refused with the single-stack
    message) or image-coded: the same bytes as in this process."""
    pytest.importorskip("distributed")
    mv = tmp_path / "mv.btfm"
    _run("simulate", "gravel", "--views", "3", "--size", "16", "--lights", "30", "-o", str(mv))
    options = ["--basis", "hsh", "--order", "2", *options]
    here, spread = tmp_path / "here.btfc", tmp_path / "spread.btfc"
    _run("encode", str(mv), "-o", str(here), *options)
    _run("encode", str(mv), "-o", str(spread), "--workers", "2", *options)
    assert _digest(here) == _digest(spread)
