"""One codestream per level and tile (``coding.streams = "level"``), the ``lq`` levels and the
packed rotation: round trips at every codec and layout, older files, budgets, forged headers.

``v4_hsh3_zq_16x16.btfc`` was written by btfcompress at commit ca58f84 (compact header, one
codestream per plane, ``zq`` levels, the rotation as a full float32 block), from
``simulate("gravel", size=16, lights=40, seed=0)`` with ``encode(btf, path, basis="hsh",
order=3, color="ycbcr", chroma_coeffs=4)``; the expected values were decoded by that version
right after it wrote the file.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from btfcompress.codec import planes as pc
from btfcompress.codec.container import ContainerReader, ContainerWriter
from btfcompress.codec.planes import coder as coder_module
from btfcompress.codec.planes.rotation import pack_upper, unpack_upper
from btfcompress.codec.planes.streams import groups
from btfcompress.infra.errors import BtfError

DATA = Path(__file__).parent / "data"
OLD = DATA / "v4_hsh3_zq_16x16.btfc"
DIRS = torch.tensor([[0.0, 0.0, 1.0], [0.6, 0.0, 0.8]], dtype=torch.float64)
RECORDED = {
    "bytes": 4822,
    "sum": 2210.231416090377,
    "sq": 318.54215729974186,
    "px": [
        [0.13851213455200195, 0.11942645162343979, 0.10127300769090652],
        [0.11115182936191559, 0.09550614655017853, 0.08080948889255524],
        [0.0, 0.0, 0.0],
    ],
    "wsum": 197.76395930722356,
    "wpx": [
        [0.1461554616689682, 0.12695704400539398, 0.10752204805612564],
        [0.11718501895666122, 0.10200115293264389, 0.08661772310733795],
    ],
}


def _planes(p=6, h=40, w=48, seed=0) -> list[np.ndarray]:
    """Smooth planes of decaying amplitude plus texture, in two row tiles."""
    gen = torch.Generator().manual_seed(seed)
    coarse = torch.randn(p, 1, h // 8, w // 8, generator=gen)
    smooth = torch.nn.functional.interpolate(coarse, size=(h, w), mode="bicubic")[:, 0]
    x = (smooth + 0.05 * torch.randn(p, h, w, generator=gen)) * (0.6 ** torch.arange(p))[
        :, None, None
    ]
    x = x.numpy().astype(np.float32)
    return [x[:, :24].copy(), x[:, 24:].copy()]


def _decoded(plan, tiles):
    """What a decoder rebuilt from the header entry decodes each tile to, and the bytes."""
    coder = pc.PlaneCoder.from_meta(plan.coder.to_meta(), plan.coder.tensors())
    out, nbytes = [], 0
    for i, t in enumerate(tiles):
        blobs = plan.tile_blobs(i)
        nbytes += sum(map(len, blobs))
        out.append(coder.decode_tile(b"".join(blobs), [len(b) for b in blobs], t.shape[1:]))
    return out, nbytes


@pytest.mark.parametrize("layout", ["plane", "level"])
@pytest.mark.parametrize("codec", ["jpegxl", "jpeg2k", "zstd"])
def test_every_codec_and_layout_round_trips_to_the_reported_error(monkeypatch, codec, layout):
    monkeypatch.setattr(coder_module, "STREAMS", layout)
    tiles = _planes()
    setup = pc.PlaneSetup(None, np.full(6, 1 / 6), [])
    plan = pc.plan_coding(tiles, 2, setup, pc.get_codec(codec), target_mse=1e-4)
    report = plan.report()
    assert report["streams"] == layout == plan.coder.to_meta().get("streams", "plane")
    back, nbytes = _decoded(plan, tiles)
    sse = sum(
        float((np.square(b.astype(np.float64) - t).sum(axis=(1, 2)) * setup.gains).sum())
        for b, t in zip(back, tiles)
    )
    assert nbytes == report["bytes"]
    assert sse / (40 * 48) == pytest.approx(report["coding_mse"], rel=1e-6)
    assert report["coding_mse"] <= 1.1e-4  # the prediction was within the target
    blobs = plan.tile_blobs(0)
    values = [pc.DROP if lv == pc.DROP else plan.coder.codec.levels[lv] for lv in plan.coder.levels]
    assert len(blobs) == (6 if layout == "plane" else len(groups(values)))
    lossless = pc.plan_coding(tiles, 2, setup, pc.get_codec(codec), lossless=True)
    back, _ = _decoded(lossless, tiles)
    step = float(np.max(lossless.coder.scale))
    assert max(float(np.abs(b - t).max()) for b, t in zip(back, tiles)) <= step


@pytest.mark.parametrize("target", [{"target_mse": 1e-4}, {"max_bytes": 3000}])
def test_the_encoder_keeps_the_layout_that_measures_better(monkeypatch, target):
    tiles = _planes()
    setup = pc.PlaneSetup(None, np.full(6, 1 / 6), [])
    plans = {}
    for layout in ("plane", "level", "best"):
        monkeypatch.setattr(coder_module, "STREAMS", layout)
        plans[layout] = pc.plan_coding(tiles, 2, setup, pc.get_codec("jpegxl"), **target)
    reports = {k: p.report() for k, p in plans.items()}
    key = "coding_mse" if "max_bytes" in target else "bytes"
    best = min(reports[k][key] for k in ("plane", "level"))
    assert reports["best"][key] == best
    assert reports["best"]["streams"] in ("plane", "level")
    if "max_bytes" in target:
        assert all(r["bytes"] <= 3000 for r in reports.values())


@pytest.mark.parametrize("codec", ["jpegxl", "jpeg2k", "zstd"])
def test_lq_quantises_as_zq_and_codes_it_losslessly(codec):
    c = pc.get_codec(codec)
    image = (np.add.outer(np.arange(40), np.arange(48)) * 600 % 65536).astype(np.uint16)
    for bits in (5, 8, 12):
        z = c.decode(c.encode(image, f"zq{bits}"), image.shape, f"zq{bits}")
        lq = c.decode(c.encode(image, f"lq{bits}"), image.shape, f"lq{bits}")
        assert np.array_equal(z, lq)  # the same quantisation, another coder
        assert int(np.abs(z.astype(int) - image).max()) <= 2 ** (15 - bits)
    with pytest.raises(BtfError, match="zq1..zq15 or lq1..lq15"):
        c.with_levels(("lq16",))


def test_a_group_is_the_planes_of_one_level_value_in_plane_order():
    assert groups([1.5, pc.DROP, "lq5", 1.5, "zq5", "lq5", None]) == [
        (0, [0, 3]),
        (2, [2, 5]),
        (4, [4]),
        (6, [6]),
    ]
    assert groups([pc.DROP, pc.DROP]) == []


def test_the_rotation_is_a_packed_triangle_and_old_square_blocks_still_read():
    r = np.triu(np.random.default_rng(0).standard_normal((5, 5))) + 4 * np.eye(5)
    r16 = pc.LatentRotation.for_design(np.linalg.qr(r)[0] @ r, [5]).blocks[0]
    packed = pack_upper(r16)
    assert packed.shape == (15,) and packed.dtype == np.float16  # condition ~2: float16
    assert np.array_equal(unpack_upper(packed), np.triu(r16))
    square = r16.astype(np.float32)
    assert np.array_equal(unpack_upper(square), r16)  # files before: (k, k) float32
    with pytest.raises(BtfError, match="coding/r: shape \\[14\\] is not a packed triangle"):
        unpack_upper(np.zeros(14, np.float32))


def test_a_file_written_before_the_level_layout_decodes_as_then():
    from btfcompress.codec import open_compressed

    assert OLD.stat().st_size == RECORDED["bytes"]
    reader = ContainerReader(OLD)
    assert "streams" not in reader.meta["coding"] and reader.tensors["coding/r0"]["shape"] == [
        16,
        16,
    ]
    stack = open_compressed(OLD)
    v = stack.decode().values.double()
    assert abs(float(v.sum()) - RECORDED["sum"]) < 1e-6
    assert abs(float(v.square().sum()) - RECORDED["sq"]) < 1e-6
    assert torch.equal(v[[0, 7, 39], 5, 9], torch.tensor(RECORDED["px"], dtype=torch.float64))
    w = stack.decode(DIRS).values.double()
    assert abs(float(w.sum()) - RECORDED["wsum"]) < 1e-6
    assert torch.equal(w[:, 3, 12], torch.tensor(RECORDED["wpx"], dtype=torch.float64))


def _rewrite(src: Path, dst: Path, edit) -> Path:
    """A copy of ``src`` with its (compact) meta edited by ``edit(meta)``."""
    reader = ContainerReader(src)
    with ContainerWriter(dst, compact_header=True) as writer:
        for name in reader.tensors:
            writer.add(name, reader.read(name), compress=not name.startswith("tile/"))
        meta = dict(reader.meta)
        edit(meta)
        writer.meta.update(meta)
    return dst


@pytest.fixture(scope="module")
def level_file(tmp_path_factory):
    from btfcompress.codec import encode
    from btfcompress.simulate import simulate

    path = tmp_path_factory.mktemp("streams") / "level.btfc"
    btf = simulate("gravel", size=16, lights=40, seed=0)
    encode(btf, path, basis="hsh", order=3, color="ycbcr", chroma_coeffs=4, quiet=True)
    return path


def test_a_new_file_groups_its_planes_and_is_smaller_than_the_old(level_file):
    meta = ContainerReader(level_file).meta
    assert meta["coding"]["streams"] == "level"
    assert len(meta["coding"]["lengths"][0]) < meta["num_latents"]
    assert level_file.stat().st_size < RECORDED["bytes"]  # the same encode at ca58f84


def _swap(meta):
    first = meta["coding"]["lengths"][0]
    first[0], first[-1] = first[-1] + 1, first[0] - 1  # the same sum, misplaced streams


def _fewer(meta):
    first = meta["coding"]["lengths"][0]
    meta["coding"]["lengths"][0] = [first[0] + first[1], *first[2:]]


def _layout(meta):
    meta["coding"]["streams"] = "mosaic"


@pytest.mark.parametrize("forgery", [_swap, _fewer, _layout], ids=["swapped", "fewer", "layout"])
def test_a_corrupt_group_length_is_refused_in_one_line(tmp_path, capsys, level_file, forgery):
    from btfcompress.cli import main

    bad = _rewrite(level_file, tmp_path / "bad.btfc", forgery)
    code = main(["decode", str(bad), "-o", str(tmp_path / "d")])
    err = capsys.readouterr().err
    assert code == 2 and len(err.strip().splitlines()) == 1, err
    assert ("forged" in err or "damaged" in err or "streams" in err) and "Traceback" not in err
    assert not (tmp_path / "d").exists()


@pytest.mark.slow
@pytest.mark.filterwarnings("ignore::btfcompress.infra.errors.CodingLossWarning")  # the budget
def test_grouped_codestreams_are_smaller_on_a_real_capture(shared_data, tmp_path, monkeypatch):
    """loewenkopf, hsh K=5 YCbCr (the default's model): the default keeps the level layout,
    which takes at least 10 %
    fewer bytes at the same fitted PSNR (within 0.05 dB), its real coding error stays within
    5 % of the allocation's prediction, and a budget is spent to >= 95 %."""
    from btfcompress import EncodeSettings, compress, open_stack

    source = open_stack(shared_data / "loewenkopf_rti")
    model = {"basis": "hsh", "order": 5, "color": "ycbcr", "chroma_coeffs": 9}
    reports = {}
    for layout in ("plane", "best"):  # one codestream per plane; the default
        monkeypatch.setattr(coder_module, "STREAMS", layout)
        out = tmp_path / f"{layout}.btfc"
        reports[layout] = compress(source, out, EncodeSettings(**model), quiet=True)
        assert reports[layout]["bytes"] == out.stat().st_size
    plane, level = reports["plane"], reports["best"]
    assert level["coding"]["streams"] == "level"
    assert level["bytes"] < 0.9 * plane["bytes"]
    assert abs(level["psnr_db"] - plane["psnr_db"]) < 0.05
    coding = level["coding"]
    assert coding["coding_mse"] == pytest.approx(coding["predicted_coding_mse"], rel=0.05)
    assert coding["bytes"] < coding["predicted_bytes"]
    budget = 30000
    out = tmp_path / "budget.btfc"
    rep = compress(source, out, EncodeSettings(**model, max_bytes=budget), quiet=True)
    assert 0.95 * budget <= out.stat().st_size == rep["bytes"] <= budget
