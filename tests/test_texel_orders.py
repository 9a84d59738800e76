"""Per-texel orders: nested cuts, the file format, the choice, bad files."""

from __future__ import annotations

import json
import warnings

import numpy as np
import pytest
import torch

from btfcompress.cli import main
from btfcompress.codec import encode
from btfcompress.codec.container import ContainerReader, ContainerWriter
from btfcompress.codec.decode import CompressedStack
from btfcompress.codec.planes import TENSOR, LatentRotation, TexelOrders, check_meta
from btfcompress.core.btf import BTF
from btfcompress.core.directions import fibonacci_hemisphere
from btfcompress.infra.errors import BtfError, CodingLossWarning
from btfcompress.simulate import simulate

LF4 = {"basis": "legendre-fourier", "order": 4, "model_options": {"constant": True}}


def _encode(btf, path, **kw):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", CodingLossWarning)  # a low target on purpose
        return encode(btf, path, **LF4, target_psnr=30.0, quiet=True, **kw)


def test_cut_rotated_planes_is_the_order_k_least_squares_fit():
    """Keeping the first k rotated planes of a texel = numpy lstsq on the first k functions."""
    from btfcompress import get_basis

    basis = get_basis("legendre-fourier", order=3)
    dirs = fibonacci_hemisphere(40).to(torch.float64)
    a = basis.evaluate(dirs)  # (L, K)
    k_full = a.shape[1]
    gen = torch.Generator().manual_seed(1)
    values = torch.rand(dirs.shape[0], 2, 4, generator=gen, dtype=torch.float64)  # (L, h, w)
    full = np.linalg.lstsq(a.numpy(), values.reshape(dirs.shape[0], -1).numpy(), rcond=None)[0]
    rot = LatentRotation([torch.linalg.qr(a, mode="r").R])  # float64, no rounding
    z = rot.forward(torch.from_numpy(full).reshape(k_full, 2, 4).to(torch.float64))
    counts = [1, 3, 6, k_full]
    labels = np.array([[0, 1, 2, 3]], np.uint8)  # one texel column per block (block 1)
    labels = np.repeat(labels, 2, axis=0)
    orders = TexelOrders(1, counts, list(range(k_full)), labels)
    cut = rot.inverse(orders.apply(z.clone(), 0)).to(torch.float64).numpy()
    for x, k in enumerate(counts):
        ref = np.linalg.lstsq(a[:, :k].numpy(), values[:, :, x].numpy(), rcond=None)[0]
        np.testing.assert_allclose(cut[:k, :, x], ref, rtol=2e-4, atol=2e-5)
        np.testing.assert_allclose(cut[k:, :, x], 0.0, atol=2e-5)


def _flat_and_gravel(size: int = 32) -> BTF:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        flat = simulate("flat", size=size, quiet=True)
        gravel = simulate("gravel", size=size, quiet=True)
    values = torch.cat([flat.values, gravel.values], dim=2)
    return BTF(values=values, light_dirs=flat.light_dirs, color_space="linear", bit_depth=32)


@pytest.fixture(scope="module")
def always_file(tmp_path_factory):
    path = tmp_path_factory.mktemp("to") / "fg.btfc"
    btf = _flat_and_gravel()
    report = _encode(btf, path, texel_orders="always")
    return btf, path, report


@pytest.mark.slow
def test_always_writes_a_valid_count_map(always_file):
    """(The flat half is not expected to keep fewer terms than the gravel half: a cut
    plane decodes as its global mean, which the gravel half pulls away from the flat
    half's values, so at 33 dB the flat half keeps more terms; at this 30 dB every plane
    of rank >= 8 is dropped globally and every block keeps 8. Before header v4 the flat
    half "won" by rounding noise in those ties: :func:`test_a_tie_keeps_the_fewest_terms`.)"""
    btf, path, report = always_file
    t = report["texel_orders"]
    assert t["used"] and t["groups"] >= 1 and abs(sum(t["fractions"]) - 1) < 1e-9
    stack = CompressedStack(path)
    k = stack.coder.orders.count_map(0, btf.height, btf.width)
    assert k.min() >= 1 and k.max() <= t["full_count"]
    assert sorted({int(v) for v in k.ravel()}) == t["counts"]


@pytest.mark.parametrize("seed", range(6))
def test_a_tie_keeps_the_fewest_terms(seed):
    """Ranks whose planes the global plan drops decode the same kept or cut (their fill),
    so the chooser's cost ties exactly over them: every block keeps 1 + the highest rank
    with a coded plane, not a count picked by the rounding of two differently ordered sums
    (the old cost gave counts up to 11 here)."""
    from btfcompress.codec.planes.texelorders import BlockStats, choose

    rng = np.random.default_rng(seed)
    blocks, ranks = 64, list(range(12)) * 3  # 3 channels of 12 nested ranks
    p = len(ranks)
    scale = np.logspace(0, -3, p)[:, None]
    n = np.full(blocks, 256.0)
    s1 = rng.normal(0, 50, (p, blocks)) * scale
    s2 = s1**2 / 256 + rng.uniform(0, 10, (p, blocks)) * scale
    dropped = np.array([r >= 5 for r in ranks])  # ranks 5.. dropped by the global plan
    plane_bytes = np.where(dropped, 0.0, rng.uniform(1, 5, p))
    fill = rng.normal(0, 0.1, p) + np.where(dropped, 0.0, 5.0)  # a cut coded plane costs
    gains, mse = rng.uniform(0.1, 3, p), rng.uniform(1e-4, 1e-2, p)
    stats = BlockStats(n, s1, s2, (8, 8))
    orders, err = choose(stats, ranks, gains, plane_bytes, mse, dropped, fill, 1e-3, 16)
    assert orders.counts == [5]
    # the ranks >= 5 are cut everywhere: the cut error is their drop error, summed
    g = gains[:, None] / n.sum()
    drop = g * np.maximum(s2 - 2 * fill[:, None] * s1 + n * fill[:, None] ** 2, 0)
    assert err == pytest.approx(drop[dropped].sum(), rel=1e-12)


@pytest.mark.slow
def test_round_trip_from_the_file_alone(always_file):
    btf, path, report = always_file
    meta = ContainerReader(path).meta
    # compact layout (header version 4) of version 3
    assert meta["header_version"] == 4 and meta["coding"]["layout"] == 3
    assert meta["coefficients"]["texel_groups"]["block"] == 16
    stack = CompressedStack(path)
    planes = stack.planes()
    # the cut stored planes are exactly the plane's mean (the coding's fill)
    z = stack.coder.rotation.forward(planes)
    orders = stack.coder.orders
    k = torch.from_numpy(orders.count_map(0, btf.height, btf.width))
    for p, r in enumerate(orders.ranks):
        sel = k <= r
        if sel.any():
            np.testing.assert_allclose(z[p][sel].numpy(), stack.coder.fill[p], atol=1e-4)
    # the reported PSNR is that of what the file decodes to
    out = stack.decode().values
    mse = float((out - btf.values).square().mean(dtype=torch.float64))  # float source: no clip
    assert abs(-10 * np.log10(mse) - report["psnr_db"]) < 0.02


@pytest.mark.slow
def test_auto_never_writes_a_predicted_loss(tmp_path):
    btf = _flat_and_gravel(16)
    off = _encode(btf, tmp_path / "off.btfc")
    auto = _encode(btf, tmp_path / "a.btfc", texel_orders="auto")
    t = auto["texel_orders"]
    assert off["texel_orders"] is None and t["mode"] == "auto"
    if not t["used"]:  # the global plan is written unchanged: the same bytes
        assert auto["bytes"] == off["bytes"]
        assert ContainerReader(tmp_path / "a.btfc").meta["coding"]["layout"] == 2
    else:
        assert t["predicted_texel_orders"]["bytes"] < t["predicted_global"]["bytes"]


def test_off_writes_version_2_without_groups(always_file, tmp_path):
    btf, _, _ = always_file
    _encode(btf, tmp_path / "o.btfc")
    r = ContainerReader(tmp_path / "o.btfc")
    assert r.meta["coding"]["layout"] == 2 and r.meta["coefficients"]["texel_groups"] is None
    assert TENSOR not in r


def _rewrite(src, dst, meta_fn=None, labels=None, skip=()):
    r = ContainerReader(src)
    meta = json.loads(json.dumps(r.meta))
    if meta_fn:
        meta_fn(meta)
    with ContainerWriter(dst) as w:
        for name in r.tensors:
            if name in skip:
                continue
            array = r.read(name)
            if name == TENSOR and labels is not None:
                array = labels
            w.add(name, array, compress=not name.startswith("tile/"))
        w.meta.update(meta)
    return dst


def test_bad_group_map_is_a_one_line_error(always_file, tmp_path):
    _, path, _ = always_file
    labels = ContainerReader(path).read(TENSOR)
    bad = np.full_like(labels, 200)
    with pytest.raises(BtfError, match="texel group map has label 200") as e:
        CompressedStack(_rewrite(path, tmp_path / "a.btfc", labels=bad))
    assert "\n" not in str(e.value)
    with pytest.raises(BtfError, match=r"texel_groups is .*expected uint8"):
        CompressedStack(_rewrite(path, tmp_path / "b.btfc", labels=labels.astype(np.uint16)))

    with pytest.raises(BtfError, match="header lists texel groups but coding/texel_groups is not"):
        CompressedStack(_rewrite(path, tmp_path / "e.btfc", skip=(TENSOR,)))

    def drop(meta):
        meta["coefficients"]["texel_groups"]["shape"] = [1, 1]

    with pytest.raises(BtfError, match=r"texel_groups.shape"):
        CompressedStack(_rewrite(path, tmp_path / "c.btfc", drop))

    def v2(meta):
        meta["coding"]["layout"] = 2  # a compact file standing for version 2

    with pytest.raises(BtfError, match="texel-group counts come with header version 3"):
        CompressedStack(_rewrite(path, tmp_path / "d.btfc", v2))


def test_header_fields_are_checked():
    good = {"block": 16, "counts": [1, 4], "planes": [4], "shape": [2, 3]}
    check_meta(good, "f", planes=4, height=32, width=40)
    for change, match in [
        ({"block": True}, "block"),
        ({"counts": []}, "counts"),
        ({"counts": [5]}, r"counts: expected integers in \[1, 4\]"),
        ({"counts": list(range(1, 300))}, "counts"),
        ({"planes": [2]}, "planes: 2 planes in all; the file stores 4"),
        ({"planes": [2, 0, 2]}, "planes"),
        ({"planes": "4"}, "planes"),
        ({"shape": [2]}, "shape"),
        ({"shape": [2, 2]}, r"shape: \[2, 2\] blocks"),
    ]:
        with pytest.raises(BtfError, match=match):
            check_meta({**good, **change}, "f", planes=4, height=32, width=40)
    with pytest.raises(BtfError, match="expected an object"):
        check_meta([1], "f")


def test_cli_refuses_texel_orders_where_they_do_not_apply(tmp_path, capsys):
    from btfcompress.io import write_native

    src = write_native(_flat_and_gravel(8), tmp_path / "in.btfd")
    for extra in (["--quant", "u8"], ["--lossless"], ["--spatial-rank", "2"]):
        code = main(
            ["encode", str(src), "-o", str(tmp_path / "x.btfc"), "--basis", "hsh", "--order", "2"]
            + ["--texel-orders", "auto", "--quiet", *extra]
        )
        err = capsys.readouterr().err
        assert code == 2 and "--texel-orders auto: needs lossy image-coded planes" in err
        assert len(err.strip().splitlines()) == 1
    assert not (tmp_path / "x.btfc").exists()


def test_eval_interpolates_the_global_rate_curve_in_log_bytes():
    from eval.texel_orders import _interp_bytes

    curve = [(31.0, 200), (30.0, 100), (32.0, 400)]
    assert _interp_bytes(curve, 30.5) == pytest.approx(100 * 2**0.5)
    assert _interp_bytes(curve, 31.5) == pytest.approx(200 * 2**0.5)
    assert _interp_bytes(curve, 33.0) == pytest.approx(800)  # extrapolated, log-linear
    assert _interp_bytes([(30.0, 100)], 35.0) == 100
