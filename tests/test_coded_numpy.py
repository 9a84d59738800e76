"""The coding stage without torch (:mod:`btfcompress.codec.coded`): NumPy planes give the
torch encoder's bytes, in a process that never imports torch, and decode to what the torch
reader decodes."""

from __future__ import annotations

import pickle
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from btfcompress import codec
from btfcompress.codec import coded
from btfcompress.codec.decode import CompressedStack
from btfcompress.simulate import simulate

REPO = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def gravel():
    return simulate("gravel", size=24, lights=60, seed=1, quiet=True)


#: The entry point itself (the tests below spy on the torch encoder's calls to it).
ENCODE_PLANES = coded.encode_planes


def _capture(monkeypatch) -> dict:
    """Record what the torch encoder hands :func:`coded.encode_planes` (planes as NumPy
    copies, the file parts, the setup, the options)."""
    seen: dict = {}
    real = ENCODE_PLANES

    def spy(path, planes, parts, setup, **kw):
        seen["planes"] = [planes[i].numpy().copy() for i in range(len(parts.tiles))]
        seen["tensor"] = isinstance(planes[0], torch.Tensor)
        seen["parts"], seen["setup"] = parts, setup
        seen["kw"] = {k: v for k, v in kw.items() if k not in ("progress_fn", "mapper")}
        return real(path, planes, parts, setup, **kw)

    monkeypatch.setattr(coded, "encode_planes", spy)
    return seen


@pytest.mark.parametrize(
    "fields",
    [
        {"basis": "pca", "coeffs": 6},
        {"basis": "hsh", "order": 3, "color": "ycbcr", "chroma_coeffs": 4},  # rotation + mix
        {"basis": "hsh", "order": 2, "max_bytes": 9000},
    ],
)
def test_numpy_planes_write_the_torch_encoders_bytes(gravel, tmp_path, monkeypatch, fields):
    seen = _capture(monkeypatch)
    torch_file = tmp_path / "torch.btfc"
    report = codec.encode(gravel, torch_file, quiet=True, **fields)
    assert seen["tensor"]  # the torch encoder passed tensors ...
    numpy_file = tmp_path / "numpy.btfc"
    kw = {k: v for k, v in seen["kw"].items() if k != "refine"}
    result = ENCODE_PLANES(numpy_file, seen["planes"], seen["parts"], seen["setup"], **kw)
    # ... and NumPy arrays through the same code give the same file, byte for byte
    assert numpy_file.read_bytes() == torch_file.read_bytes()
    want = {k: v for k, v in report["coding"].items()}
    assert result.coding == want
    # the NumPy reader decodes what the torch reader decodes
    stack = CompressedStack(torch_file)
    for i, (y0, y1, planes) in enumerate(coded.decoded_planes(numpy_file)):
        assert [y0, y1] == list(stack.tiles[i])
        np.testing.assert_array_equal(planes, stack._tile_planes(i).numpy())


def test_whole_planes_are_cut_into_the_parts_tiles(gravel, tmp_path, monkeypatch):
    seen = _capture(monkeypatch)
    codec.encode(gravel, tmp_path / "t.btfc", quiet=True, basis="pca", coeffs=4, tile_rows=8)
    parts = seen["parts"]
    assert [t[1] - t[0] for t in parts.tiles] == [8, 8, 8]
    whole = np.concatenate(seen["planes"], axis=1)  # (P, H, W)
    kw = {k: v for k, v in seen["kw"].items() if k != "refine"}
    ENCODE_PLANES(tmp_path / "n.btfc", whole, parts, seen["setup"], **kw)
    assert (tmp_path / "n.btfc").read_bytes() == (tmp_path / "t.btfc").read_bytes()


_CHILD = """
import pickle, sys, builtins, traceback
real = builtins.__import__
def imp(name, *a, **k):
    if name == "torch" and "torch" not in sys.modules:
        traceback.print_stack(limit=40)
    return real(name, *a, **k)
builtins.__import__ = imp
import numpy as np
from btfcompress.codec import coded
job = pickle.load(open(sys.argv[1], "rb"))
coded.encode_planes(sys.argv[2], job["planes"], job["parts"], job["setup"], **job["kw"])
decoded = np.concatenate([p for _, _, p in coded.decoded_planes(sys.argv[2])], axis=1)
np.save(sys.argv[3], decoded)
print("torch" in sys.modules)
"""


def test_the_numpy_entry_point_never_imports_torch(gravel, tmp_path, monkeypatch):
    seen = _capture(monkeypatch)
    torch_file = tmp_path / "torch.btfc"
    fields = {"basis": "hsh", "order": 3, "color": "ycbcr", "chroma_coeffs": 4}
    codec.encode(gravel, torch_file, quiet=True, **fields)
    job = tmp_path / "job.pkl"
    kw = {k: v for k, v in seen["kw"].items() if k != "refine"}
    kw["codec"] = kw["codec"].name  # a codec by name, as a NumPy caller gives it
    with open(job, "wb") as f:
        pickle.dump(
            {"planes": seen["planes"], "parts": seen["parts"], "setup": seen["setup"], "kw": kw}, f
        )
    out, planes = tmp_path / "child.btfc", tmp_path / "planes.npy"
    env = {"PYTHONPATH": str(REPO), "PATH": "/usr/bin:/bin"}
    run = subprocess.run(
        [sys.executable, "-c", _CHILD, str(job), str(out), str(planes)],
        capture_output=True,
        text=True,
        env=env,
        check=True,
    )
    assert run.stdout.strip() == "False", run.stderr  # coded, written, decoded without torch
    assert out.read_bytes() == torch_file.read_bytes()
    want = CompressedStack(torch_file).planes().numpy()
    np.testing.assert_array_equal(np.load(planes), want)


@pytest.mark.slow
def test_item3_default_file_is_written_by_the_numpy_coder(shared_data, tmp_path, monkeypatch):
    """The real capture, the default encode (auto picks the model): same bytes from NumPy."""
    from btfcompress import compress

    seen = _capture(monkeypatch)
    torch_file = tmp_path / "torch.btfc"
    compress(shared_data / "realrti" / "item3", torch_file, engine="torch", quiet=True)
    kw = {k: v for k, v in seen["kw"].items() if k != "refine"}
    numpy_file = tmp_path / "numpy.btfc"
    ENCODE_PLANES(numpy_file, seen["planes"], seen["parts"], seen["setup"], **kw)
    assert numpy_file.read_bytes() == torch_file.read_bytes()


def test_coded_tiles_merge_projection_blocks():
    assert coded.coded_tiles(10, 3, rows=6) == [[0, 6], [6, 10]]
    assert coded.coded_tiles(5, 8) == [[0, 5]]
    tiles = coded.coded_tiles(1000, 64)
    assert tiles[0] == [0, 256] and tiles[-1][1] == 1000
    assert all(b - a <= 256 for a, b in tiles) and all(a % 64 == 0 for a, _ in tiles)
