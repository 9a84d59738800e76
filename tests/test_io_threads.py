"""The reading path's speed features keep the values exact.

* the imagecodecs JPEG path is bit-identical to Pillow (every shared JPEG
  stack, and a synthetic grey JPEG);
* the stored-sample cache: the stack is decoded once, later row reads are
  equal to uncached ones, and a stack over the budget is not cached;
* the decoding pool gives the same values with 1 and 2 threads;
* ``--threads N`` sets torch's threads and the pool size.
"""

from __future__ import annotations

import io
import json

import numpy as np
import pytest
import torch
from PIL import Image

from btfcompress import threads
from btfcompress.errors import BtfError
from btfcompress.io import images as images_mod
from btfcompress.io import open_stack
from btfcompress.io.images import ImageRef, decode


def _pil(path) -> np.ndarray:
    with Image.open(path) as im:
        arr = np.asarray(im.convert("RGB") if im.mode != "L" else im)
    return arr[..., None] if arr.ndim == 2 else arr


@pytest.mark.parametrize(
    "folder",
    ["loewenkopf_rti/jpg", "realrti/item3", "realrti/item7", "ubo2003_wallpaper_tv000_pv000"],
)
def test_fast_jpeg_equals_pillow(shared_data, folder):
    files = sorted((shared_data / folder).glob("*.jpg"))[:12]
    if not files:
        pytest.skip(f"no JPEGs in {folder}")
    for f in files:
        fast = images_mod._decode_jpeg_fast(f.read_bytes())
        assert fast is not None, f
        np.testing.assert_array_equal(fast, _pil(f), err_msg=str(f))


def test_fast_jpeg_grey_and_fallbacks(tmp_path):
    rng = np.random.default_rng(0)
    grey = rng.integers(0, 256, size=(9, 11), dtype=np.uint8)
    buf = io.BytesIO()
    Image.fromarray(grey).save(buf, format="JPEG", quality=90)
    fast = images_mod._decode_jpeg_fast(buf.getvalue())
    assert fast.shape == (9, 11, 1)
    with Image.open(io.BytesIO(buf.getvalue())) as im:
        np.testing.assert_array_equal(fast[..., 0], np.asarray(im))
    # CMYK goes to Pillow (which converts it), a truncated file to Pillow's error
    cmyk = io.BytesIO()
    Image.fromarray(rng.integers(0, 256, (8, 8, 4), dtype=np.uint8), "CMYK").save(cmyk, "JPEG")
    assert images_mod._decode_jpeg_fast(cmyk.getvalue()) is None
    (tmp_path / "c.jpg").write_bytes(cmyk.getvalue())
    assert decode(ImageRef(tmp_path / "c.jpg")).shape == (8, 8, 3)
    (tmp_path / "t.jpg").write_bytes(buf.getvalue()[:40])
    with pytest.raises(BtfError, match="t.jpg"):
        decode(ImageRef(tmp_path / "t.jpg"))


def _stack(tmp_path, n=5, h=6, w=7):
    rng = np.random.default_rng(1)
    folder = tmp_path / "stack"
    folder.mkdir()
    for i in range(n):
        Image.fromarray(rng.integers(0, 256, (h, w, 3), dtype=np.uint8)).save(folder / f"{i}.png")
    lights = [{"image": f"{i}.png", "dir": [0.1 * i, 0.0, 1.0]} for i in range(n)]
    (folder / "lights.json").write_text(json.dumps({"lights": lights}))
    return folder


def test_cache_decodes_once_and_reads_equal(tmp_path, monkeypatch):
    folder = _stack(tmp_path)
    calls = []
    real = images_mod.decode

    def counting(ref, data=None, **kw):
        calls.append(ref.name)
        return real(ref, data, **kw)

    monkeypatch.setattr("btfcompress.io.stack.decode", counting)
    cached = open_stack(folder)
    blocks = [cached.read_rows(y0, min(6, y0 + 2)) for y0 in range(0, 6, 2)]
    again = cached.read_rows(1, 5)
    assert len(calls) == 5  # every image once, for four reads
    uncached = open_stack(folder)
    uncached.cache_bytes = 0
    calls.clear()
    whole = uncached.read_rows(0, 6)
    uncached.read_rows(0, 2)
    assert len(calls) == 10  # over the budget: decoded per read
    torch.testing.assert_close(torch.cat(blocks, 1), whole, rtol=0, atol=0)
    torch.testing.assert_close(again, whole[:, 1:5], rtol=0, atol=0)


def test_pool_sizes_agree(tmp_path):
    folder = _stack(tmp_path, n=9)
    one = open_stack(folder)
    one.workers = 1
    two = open_stack(folder)
    two.workers = 2
    torch.testing.assert_close(one.read_rows(0, 6), two.read_rows(0, 6), rtol=0, atol=0)
    assert one.check() == two.check()


def test_threads_option(tmp_path):
    from btfcompress.cli import main

    before = torch.get_num_threads()
    try:
        folder = _stack(tmp_path)
        assert main(["info", str(folder), "--json", "--threads", "1"]) == 0
        assert torch.get_num_threads() == 1 and threads.get_threads() == 1
        src = open_stack(folder)
        assert src._pool_size() == 1
        with pytest.raises(BtfError, match="--threads"):
            threads.set_threads(0)
    finally:
        threads.set_threads(before)
