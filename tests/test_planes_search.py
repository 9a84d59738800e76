"""The sampled level search: exact bytes and error, and within a stated cost of the exhaustive one.

Tolerances (what the fast path may lose against measuring every level of every
plane, on the same planes and targets): at a target error, at most 3% more
codestream bytes; within a byte budget, at most 5% more coding error. Both
searches allocate measured levels only; the file's codestreams (one per level,
:mod:`btfcompress.codec.planes.streams`) are measured again as written, and a
budget holds on them exactly.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch

from btfcompress.codec import planes as pc
from btfcompress.codec.planes.search import SampleBands, window

BYTES_TOLERANCE = 1.03
MSE_TOLERANCE = 1.05


def _planes(p=8, h=384, w=256, seed=0):
    """Planes with the energy of a light model's: smooth fields of decaying amplitude plus
    fine texture, in two row tiles."""
    gen = torch.Generator().manual_seed(seed)
    coarse = torch.randn(p, 1, h // 16, w // 16, generator=gen)
    smooth = torch.nn.functional.interpolate(coarse, size=(h, w), mode="bicubic")[:, 0]
    amp = 0.6 ** torch.arange(p, dtype=torch.float32)
    fine = 0.05 * torch.randn(p, h, w, generator=gen)
    x = (smooth + fine) * amp[:, None, None]
    return [x[:, : h // 2].contiguous(), x[:, h // 2 :].contiguous()]


def _setup(p):
    return pc.PlaneSetup(None, np.full(p, 1.0 / p), [])


@pytest.fixture(scope="module")
def planes():
    return _planes()


@pytest.fixture(scope="module")
def codec():
    return pc.get_codec("jpegxl")


def _plan(tiles, codec, search, **targets):
    return pc.plan_coding(
        tiles, len(tiles), _setup(tiles[0].shape[0]), codec, search=search, **targets
    )


def _measured(plan) -> int:
    return int((plan.measure.bytes >= 0).sum())


def _written(plan) -> int:
    return sum(len(b) for i in range(2) for b in plan.tile_blobs(i))


@pytest.mark.slow
def test_at_a_target_error_the_sample_costs_at_most_3_percent_more_bytes(planes, codec):
    full = _plan(planes, codec, "exhaustive", target_mse=2e-4)
    fast = _plan(planes, codec, "sample", target_mse=2e-4)
    assert fast.allocation.mse <= 2e-4 and full.allocation.mse <= 2e-4
    assert fast.allocation.bytes <= BYTES_TOLERANCE * full.allocation.bytes
    assert _written(fast) == fast.report()["bytes"] <= fast.allocation.bytes
    assert _measured(fast) < 0.5 * _measured(full)  # and it measured far less
    # the error is measured too: decode what would be written
    sse = 0.0
    for i, tile in enumerate(planes):
        blobs = fast.tile_blobs(i)
        back = fast.coder.decode_tile(b"".join(blobs), [len(b) for b in blobs], tile.shape[1:])
        diff = back.astype(np.float64) - np.asarray(tile, np.float64)
        sse += float(np.square(diff).sum(axis=(1, 2)).mean())
    texels = sum(t.shape[1] * t.shape[2] for t in planes)
    assert sse / texels == pytest.approx(fast.report()["coding_mse"], rel=1e-6)
    assert sse / texels == pytest.approx(fast.allocation.mse, rel=0.05)  # the prediction


@pytest.mark.parametrize("share", [0.3, 0.7])
@pytest.mark.slow
def test_within_a_budget_the_sample_costs_at_most_5_percent_more_error(planes, codec, share):
    ref = _plan(planes, codec, "exhaustive", target_mse=1e-5).allocation.bytes
    budget = share * ref
    full = _plan(planes, codec, "exhaustive", max_bytes=budget)
    fast = _plan(planes, codec, "sample", max_bytes=budget)
    assert _written(fast) == fast.report()["bytes"] <= budget
    assert _written(full) <= budget
    assert fast.report()["coding_mse"] <= MSE_TOLERANCE * full.report()["coding_mse"]


@pytest.mark.slow
def test_a_mapper_gives_the_same_plan(planes, codec):
    local = _plan(planes, codec, "sample", target_mse=2e-4)
    calls = []

    def mapper(fn, items, **_):
        calls.append(len(items))
        return [fn(x) for x in items]

    spread = pc.plan_coding(
        planes, 2, _setup(8), codec, target_mse=2e-4, search="sample", mapper=mapper
    )
    assert calls  # it went through the mapper
    assert spread.coder.levels == local.coder.levels
    assert [spread.tile_blobs(i) for i in range(2)] == [local.tile_blobs(i) for i in range(2)]


def test_auto_measures_small_images_exhaustively(codec):
    tiles = _planes(p=3, h=64, w=64)
    auto = _plan(tiles, codec, None, target_mse=2e-4)
    full = _plan(tiles, codec, "exhaustive", target_mse=2e-4)
    assert auto.coder.levels == full.coder.levels
    assert np.array_equal(auto.measure.bytes, full.measure.bytes)
    with pytest.raises(Exception, match="plane search 'fast'"):
        _plan(tiles, codec, "fast", target_mse=2e-4)


def test_sample_bands_stay_bounded_and_aligned():
    rows = np.arange(1000.0).reshape(1, 1000, 1)
    s = SampleBands(band=4, stride=20, max_values=60)
    for a in range(0, 1000, 100):
        s.add(rows[:, a : a + 100])
    got = s.image()[0, :, 0]
    assert got.size <= 60 + 4 * 2  # thinned as it grew
    first = got.reshape(-1, 4)[:, 0]  # whole bands, evenly spaced
    assert np.all(got.reshape(-1, 4) - first[:, None] == np.arange(4.0))
    assert len(set(np.diff(first).tolist())) == 1
    assert window([3, 1], pc.DROP) == [3] and window([], 2) == []
