"""Image-coded multi-view planes (header version 2): the same coding stage as single view.

The predicted coding error (the allocation's, from the measured plane errors and the
gains of the rotated mean and component planes) must be the measured one over every
(view, light); the targets hold on the whole file; the file decodes to what the
encoder measured; threads do not change a byte.
"""

from __future__ import annotations

import math

import pytest
import torch

from btfcompress.codec.container import ContainerReader
from btfcompress.codec.multiview import encode_multiview, open_multiview
from btfcompress.infra.errors import BtfError
from btfcompress.simulate import simulate_views

LF = {"basis": "legendre-fourier", "order": 2, "quiet": True}


@pytest.fixture(scope="module")
def mv():
    return simulate_views("gravel", views=4, size=12, lights=20, seed=3, quiet=True)


def _psnr(mse: float) -> float:
    return -10 * math.log10(mse)


def decoded_mse(path, m) -> float:
    """MSE of every decoded (view, light) against the source (linear float: stored scale)."""
    s = open_multiview(path)
    sse, n = 0.0, 0
    for v in range(m.num_views):
        d = s.decode(v).values.double()
        sse += float((d - m.values[v].double()).square().sum())
        n += d.numel()
    return sse / n


@pytest.mark.parametrize(
    "kw",
    [
        {},  # every component, RGB
        {"color": "ycbcr"},  # gains from the colour matrix
        {"view_rank": 1},  # the left-out components' error in the base
        {"coding_loss": 2.0, "codec": "jpeg2k"},
    ],
)
def test_predicted_coding_error_is_the_measured_one(tmp_path, mv, kw):
    p = tmp_path / "m.btfc"
    rep = encode_multiview(mv, p, **LF, **kw)
    mse = decoded_mse(p, mv)
    assert rep["psnr_db"] == pytest.approx(_psnr(mse), abs=1e-6)  # what the file decodes to
    base = 10 ** (-rep["psnr_unquantised_db"] / 10)
    measured, predicted = mse - base, rep["coding"]["coding_mse"]
    if "color" in kw:  # cross-channel terms of the colour matrix are not modelled (as single view)
        assert 0.85 * predicted < measured < 1.03 * predicted
    else:
        assert predicted > 0 and measured == pytest.approx(predicted, rel=0.03)
    loss = kw.get("coding_loss", 0.2)
    assert 0.75 * loss < rep["coding_loss_db"] <= loss + 0.01  # the target, met (discrete levels)
    assert ContainerReader(p).meta["version"] == 2 and rep["quant"] is None


def test_unquantised_base_is_the_light_model_and_view_rank(tmp_path, mv):
    """Lossless planes decode to the light model's fit plus the left-out components."""
    from btfcompress.codec.decode import reconstruct_planes
    from btfcompress.models import build_light_model

    model = build_light_model("legendre-fourier", channels=3, order=2)
    sse, n = 0.0, 0
    for v in range(mv.num_views):
        d = mv.light_dirs[v]
        rec = reconstruct_planes(model, model.encode_planes(d, mv.values[v]), d, "rgb")
        sse += float((rec.double() - mv.values[v].double()).square().sum())
        n += rec.numel()
    rep = encode_multiview(mv, tmp_path / "l.btfc", lossless=True, **LF)
    assert rep["psnr_unquantised_db"] == pytest.approx(_psnr(sse / n), abs=1e-6)
    assert rep["psnr_db"] == pytest.approx(_psnr(sse / n), abs=0.01)  # 16-bit step only
    cut = encode_multiview(mv, tmp_path / "c.btfc", lossless=True, view_rank=0, **LF)
    assert cut["psnr_unquantised_db"] < rep["psnr_unquantised_db"] - 1
    assert cut["psnr_db"] == pytest.approx(cut["psnr_unquantised_db"], abs=0.01)


@pytest.mark.slow
def test_max_bytes_is_spent_on_the_whole_file(tmp_path, mv):
    """A budget is a target, as for one stack: the file takes 95-100 % of it (header
    included), more bytes give a better file, and a budget below the header is refused."""
    import re

    with pytest.raises(BtfError, match=r"max_bytes 3000: the model and header alone take \d+"):
        encode_multiview(mv, tmp_path / "x.btfc", max_bytes=3000, **LF)
    with pytest.raises(BtfError) as e:
        encode_multiview(mv, tmp_path / "x.btfc", max_bytes=3000, **LF)
    assert "\n" not in str(e.value) and not (tmp_path / "x.btfc").exists()
    smallest = int(re.search(r"take (\d+) bytes", str(e.value)).group(1))
    free = encode_multiview(mv, tmp_path / "f.btfc", **LF)  # the coding loss's bytes
    lossless = encode_multiview(mv, tmp_path / "l.btfc", lossless=True, **LF)
    previous = -math.inf
    for budget in ((smallest + free["bytes"]) // 2, (free["bytes"] + lossless["bytes"]) // 2):
        rep = encode_multiview(mv, tmp_path / "b.btfc", max_bytes=budget, **LF)
        size = (tmp_path / "b.btfc").stat().st_size
        assert size == rep["bytes"] <= budget and size >= 0.95 * budget, (size, budget)
        assert rep["psnr_db"] > previous
        previous = rep["psnr_db"]
        (tmp_path / "b.btfc").unlink()
    assert previous > free["psnr_db"]  # above the coding loss's size: spent, not ignored
    assert sorted(q.name for q in tmp_path.iterdir()) == ["f.btfc", "l.btfc"]  # no trial left


def test_target_psnr_is_met_or_refused(tmp_path, mv):
    rep = encode_multiview(mv, tmp_path / "t.btfc", target_psnr=38.0, **LF)
    assert 38.0 <= rep["psnr_db"] < 39.0  # met, with the fewest bytes of the levels measured
    assert _psnr(decoded_mse(tmp_path / "t.btfc", mv)) >= 38.0
    with pytest.raises(BtfError, match=r"target_psnr 80.0: .* reach at most \d+\.\d\d dB") as e:
        encode_multiview(mv, tmp_path / "y.btfc", target_psnr=80.0, **LF)
    assert "\n" not in str(e.value) and not (tmp_path / "y.btfc").exists()


def test_quant_files_stay_version_1(tmp_path, mv):
    encode_multiview(mv, tmp_path / "q.btfc", quant="u8", **LF)
    meta = ContainerReader(tmp_path / "q.btfc").meta
    assert meta["version"] == 1 and "coding" not in meta and "rotation" not in meta
    with pytest.raises(BtfError, match="combine with quant"):
        encode_multiview(mv, tmp_path / "z.btfc", quant="u8", max_bytes=10**6, **LF)


def test_coded_interpolated_view_blends_its_neighbours(tmp_path, mv):
    """Between views the scores blend: the latents are the weighted sum of the measured
    views' latents (the inverse rotation is linear)."""
    p = tmp_path / "m.btfc"
    encode_multiview(mv, p, **LF)
    s = open_multiview(p)
    idx, wts = s.view_weights((33.0, 100.0))
    assert len(idx) == 3
    blend = sum(w * s.latents(i) for i, w in zip(idx, wts))
    torch.testing.assert_close(s.latents((33.0, 100.0)), blend, atol=1e-5, rtol=1e-5)
    assert s.decode((33.0, 100.0)).values.shape == (20, 12, 12, 3)


@pytest.mark.slow
def test_threads_do_not_change_a_byte(tmp_path):
    """At this size a float32 product on 2 threads rounds differently from 1 (MKL): the
    version before this one wrote different u8 files with --threads 1 and 2."""
    from btfcompress.core.directions import fibonacci_hemisphere
    from btfcompress.core.multiview_btf import MultiViewBTF
    from btfcompress.infra.threads import get_threads, set_threads

    g = torch.Generator().manual_seed(1)
    views = torch.tensor([[0, 0, 1.0], [0.5, 0, 0.866], [0, 0.5, 0.866]], dtype=torch.float64)
    values = torch.rand(3, 60, 24, 24, 3, generator=g)
    m = MultiViewBTF(values, views, fibonacci_hemisphere(60).to(torch.float64))
    kw = {"basis": "hsh", "order": 2, "quiet": True}
    before = get_threads()
    files = []
    try:
        for n in (1, 2):
            set_threads(n)
            files.append(tmp_path / f"t{n}.btfc")
            encode_multiview(m, files[-1], view_rank=1, coding_loss=1.0, **kw)
            files.append(tmp_path / f"q{n}.btfc")
            encode_multiview(m, files[-1], quant="u8", **kw)
    finally:
        set_threads(before)
    assert files[0].read_bytes() == files[2].read_bytes()
    assert files[1].read_bytes() == files[3].read_bytes()


# the chooser's trial encodes may warn of their coding loss
@pytest.mark.filterwarnings("ignore::btfcompress.infra.errors.CodingLossWarning")
def test_auto_chooses_as_the_single_view_chooser(tmp_path):
    """Every view the same: the choice is the single-view chooser's on that view, and the
    file is the one its keywords give."""
    from btfcompress.codec.multiview import _model_fields, choose_model
    from btfcompress.core.multiview_btf import MultiViewBTF
    from btfcompress.settings import EncodeSettings
    from btfcompress.strategies import auto as autobasis

    one = simulate_views("gravel", views=1, size=10, lights=20, seed=2, quiet=True)
    m = MultiViewBTF(
        one.values.expand(3, -1, -1, -1, -1).contiguous(),
        one.view_dirs.expand(3, -1).contiguous(),
        one.light_dirs.expand(3, -1, -1).contiguous(),
    )
    got = choose_model(m)
    want, _ = autobasis.choose(autobasis.cross_validate(one.view(0))[0])
    assert got["choice"] == want.label() and got["encode"] == _model_fields(want)
    # the encode scores as the single-view default does (image-coded: quant None), and
    # codes by its rule (autobasis.default_coding: against the CV estimate)
    want, _ = autobasis.choose(autobasis.cross_validate(one.view(0), quant=None)[0])
    kw, rule = autobasis.default_coding(want, EncodeSettings())
    assert kw["coding_loss"] > 0.2
    rep = encode_multiview(m, tmp_path / "a.btfc", basis="auto", view_rank=0, quiet=True)
    assert rep["auto"]["choice"]["label"] == want.label() and rep["auto"]["rule"] == rule
    fields = _model_fields(want)
    encode_multiview(m, tmp_path / "b.btfc", view_rank=0, quiet=True, **fields, **kw)
    assert (tmp_path / "a.btfc").read_bytes() == (tmp_path / "b.btfc").read_bytes()
    with pytest.raises(BtfError, match="basis 'auto' chooses the order"):
        encode_multiview(m, tmp_path / "c.btfc", basis="auto", order=2)
