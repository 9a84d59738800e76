"""The multi-view codec: every (view, light) pair round-trips within the quantisation bound."""

from __future__ import annotations

import json
import math
import re
import subprocess
import sys

import pytest
import torch

from btfcompress.codec import encode
from btfcompress.codec.decode import reconstruct_planes
from btfcompress.codec.multiview import encode_multiview, multiview_bound, open_multiview
from btfcompress.infra.errors import BtfError
from btfcompress.models import build_light_model
from btfcompress.simulate import simulate_views


@pytest.fixture(scope="module")
def mv():
    return simulate_views("gravel", views=5, size=12, lights=24, seed=4, quiet=True)


def unquantised(m, order):
    """Per view, the light model's reconstruction of the unquantised planes (no view PCA)."""
    model = build_light_model("legendre-fourier", channels=3, order=order)
    out = []
    for v in range(m.num_views):
        d = m.light_dirs[v]
        planes = model.encode_planes(d, m.values[v])
        out.append(reconstruct_planes(model, planes, d, "rgb", "linear"))
    return torch.stack(out)


@pytest.mark.parametrize("quant", ["u8", "u16", "f16", "f32"])
def test_every_view_light_pair_within_the_bound(tmp_path, mv, quant):
    p = tmp_path / "m.btfc"
    rep = encode_multiview(
        mv, p, basis="legendre-fourier", order=3, quant=quant, view_rank=mv.num_views - 1
    )
    assert rep["view_rank"] == 4 and rep["views"] == 5
    ref = unquantised(mv, 3)
    stack = open_multiview(p)
    for v in range(mv.num_views):
        dec = stack.decode(v).values
        bound = multiview_bound(stack, v)  # (L, C)
        err = (dec - ref[v]).abs().amax(dim=(1, 2)).double()
        assert bool((err <= bound + 2e-6).all()), (v, float((err - bound).max()))
        if quant == "u8":
            assert float(bound.max()) > 1e-4  # the bound is not vacuous
    assert stack.decode_pair(2, mv.light_dirs[2][7]).shape == (12, 12, 3)
    torch.testing.assert_close(
        stack.decode_pair(2, mv.light_dirs[2][7]), stack.decode(2).values[7], atol=1e-6, rtol=0
    )


def test_rank_zero_is_the_mean_view(tmp_path, mv):
    p = tmp_path / "m.btfc"
    encode_multiview(mv, p, basis="legendre-fourier", order=2, quant="f32", view_rank=0)
    s = open_multiview(p)
    lat = [s.latents(v) for v in range(mv.num_views)]
    assert all(torch.equal(lat[0], x) for x in lat[1:])


def test_interpolated_view_blends_its_three_neighbours(tmp_path, mv):
    p = tmp_path / "m.btfc"
    encode_multiview(mv, p, basis="legendre-fourier", order=2, quant="u8", view_energy=0.99)
    s = open_multiview(p)
    theta, phi = 33.0, 100.0
    target = torch.tensor(
        [
            math.sin(math.radians(theta)) * math.cos(math.radians(phi)),
            math.sin(math.radians(theta)) * math.sin(math.radians(phi)),
            math.cos(math.radians(theta)),
        ],
        dtype=torch.float64,
    )
    ang = torch.arccos((s.view_dirs @ target).clamp(-1, 1))
    near = torch.argsort(ang)[:3]
    w = 1 / ang[near] ** 2
    w = w / w.sum()
    lights = mv.light_dirs[0][:5]
    blend = sum(float(w[k]) * s.decode(int(near[k]), lights).values for k in range(3))
    got = s.decode((theta, phi), lights).values
    torch.testing.assert_close(got, blend, atol=1e-5, rtol=0)
    # a measured view's own direction decodes as that view
    d3 = s.view_dirs[3]
    torch.testing.assert_close(s.decode(d3).values, s.decode(3).values)


def test_cross_view_beats_per_view_at_equal_psnr(tmp_path, mv):
    rep = encode_multiview(
        mv,
        tmp_path / "m.btfc",
        basis="legendre-fourier",
        order=3,
        quant="u8",
        view_rank=mv.num_views - 1,
    )
    total, sse = 0, 0.0
    for v in range(mv.num_views):
        r = encode(
            mv.view(v),
            tmp_path / f"v{v}.btfc",
            basis="legendre-fourier",
            order=3,
            quant="u8",
            quiet=True,
        )
        total += r["bytes"]
        sse += 10 ** (-r["psnr_db"] / 10)
    per_view_psnr = -10 * math.log10(sse / mv.num_views)
    assert rep["psnr_db"] >= per_view_psnr - 0.1
    assert rep["bytes"] < total


def test_bad_inputs(tmp_path, mv):
    with pytest.raises(BtfError, match="view rank"):
        encode_multiview(mv, tmp_path / "a.btfc", basis="legendre-fourier", order=2, view_rank=5)
    assert not (tmp_path / "a.btfc").exists()
    single = tmp_path / "s.btfc"
    encode(mv.view(0), single, basis="legendre-fourier", order=2, quiet=True)
    with pytest.raises(BtfError, match="not a multi-view"):
        open_multiview(single)
    p = tmp_path / "m.btfc"
    encode_multiview(mv, p, basis="legendre-fourier", order=2)
    with pytest.raises(BtfError, match="view"):
        open_multiview(p).decode((100.0, 0.0))


@pytest.mark.slow
def test_cli_multiview_round_trip(tmp_path):
    from btfcompress.io.multiview import write_btfm

    m = simulate_views("gravel", views=3, size=8, lights=12, seed=1, quiet=True)
    write_btfm(m, tmp_path / "g.btfm")
    run = [sys.executable, "-m", "btfcompress"]
    out = tmp_path / "g.btfc"
    r = subprocess.run(
        [
            *run,
            "encode",
            str(tmp_path / "g.btfm"),
            "-o",
            str(out),
            "--basis",
            "legendre-fourier",
            "--order",
            "2",
            "--view-rank",
            "2",
            "--json",
        ],
        capture_output=True,
        text=True,
    )
    assert r.returncode == 0, r.stderr
    assert json.loads(r.stdout)["views"] == 3
    r = subprocess.run([*run, "info", str(out), "--json"], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    info = json.loads(r.stdout)
    assert (info["views"], info["view_rank"]) == (3, 2)
    r = subprocess.run(
        [*run, "decode", str(out), "-o", str(tmp_path / "d"), "--view", "0,0", "--json"],
        capture_output=True,
        text=True,
    )
    assert r.returncode == 0, r.stderr
    assert json.loads(r.stdout)["num_lights"] == 12
    r = subprocess.run(
        [*run, "decode", str(out), "-o", str(tmp_path / "e")], capture_output=True, text=True
    )
    assert r.returncode == 2 and "--view" in r.stderr and len(r.stderr.splitlines()) == 1


def test_data_driven_model_learns_once_across_views(tmp_path, mv):
    p = tmp_path / "pca.btfc"
    rep = encode_multiview(mv, p, basis="pca", coeffs=6, quant="f32", view_rank=4)
    assert rep["num_coeffs"] == 6  # joint RGB latents
    s = open_multiview(p)
    assert s.decode(1).values.shape == (24, 12, 12, 3)
    assert rep["psnr_db"] > 40  # 6 learned latents, f32, every view exact (rank V - 1)


def _forge(good, out, edit):
    """Copy ``good`` through the container's writer with its meta edited."""
    from btfcompress.codec.container import ContainerReader, ContainerWriter

    r = ContainerReader(good)
    with ContainerWriter(out) as w:
        for name in r.tensors:
            w.add(name, r.read(name))
        w.meta.update(json.loads(json.dumps(r.meta)))
        edit(w.meta)
    return out


def _huge(meta):
    meta["source"]["height"] = meta["source"]["width"] = 10**6


def _views(meta):
    meta["source"]["num_views"] = 10**7


def _rank(meta):
    meta["view_rank"] = 50


def _lights(meta):
    meta["source"]["light_dirs"] = meta["source"]["light_dirs"][:-1]


def _kind(meta):
    meta["model"]["config"]["kind"] = "os.system"


def _width(meta):
    meta["source"]["width"] = 7


def _lengths(meta):
    meta["coding"]["lengths"][0] = meta["coding"]["lengths"][0][:-1]


@pytest.mark.parametrize(
    ("edit", "match"),
    [
        (_huge, r"1000000 x 1000000 = 1000000000000 texels"),
        (_views, r"num_views: expected an integer in \[1, 65536\]"),
        (_rank, r"view_rank: expected an integer in \[0, 4\], got 50"),
        (_lights, r"light_dirs: expected one light list per view \(5\), got 4"),
        (_kind, r"model kind 'os.system' is unknown"),
        (_width, r"tile 0 has shape .*; expected \["),
        (_lengths, r"header coding: expected a level for each of the 135 stored planes and"),
    ],
)
def test_forged_multiview_header_is_refused_before_reading(
    tmp_path, mv, monkeypatch, capsys, edit, match
):
    from btfcompress.cli import main
    from btfcompress.codec.container import ContainerReader
    from btfcompress.codec.multiview import describe_multiview

    good = tmp_path / "good.btfc"
    quant = None if edit is _lengths else "u8"  # version 2 (image-coded) or 1
    encode_multiview(mv, good, basis="legendre-fourier", order=2, quant=quant, quiet=True)
    open_multiview(good)  # a well-formed file passes the limits
    bad = _forge(good, tmp_path / "bad.btfc", edit)
    reads = []
    orig = ContainerReader.read
    monkeypatch.setattr(ContainerReader, "read", lambda self, n: reads.append(n) or orig(self, n))
    for fn in (open_multiview, describe_multiview):
        with pytest.raises(BtfError, match=match):
            fn(bad)
    assert reads == []  # refused from the header alone
    for argv in (
        ["decode", str(bad), "-o", str(tmp_path / "d"), "--view", "0,0"],
        ["info", str(bad)],
    ):
        assert main(argv) == 2
        assert re.search(match, capsys.readouterr().err)
    assert not (tmp_path / "d").exists()
