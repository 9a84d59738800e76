"""The plane-coding stage: orthonormal rotation, codec round trips, measured allocation."""

from __future__ import annotations

import itertools

import numpy as np
import pytest
import torch

from btfcompress import get_basis
from btfcompress.codec import planes as pc
from btfcompress.core import directions
from btfcompress.models import BasisModel, build_light_model


@pytest.mark.parametrize("color", ["rgb", "ycbcr"])
def test_noise_in_rotated_planes_costs_exactly_its_variance(color):
    """Noise in the stored planes gives the reconstruction MSE that the gains predict."""
    gen = torch.Generator().manual_seed(1)
    dirs = directions.fibonacci_hemisphere(45)
    model = BasisModel(get_basis("legendre-fourier", order=3, constant=True), [17, 10, 10])
    m = pc.color_matrix(color)
    setup = pc.setup_for_model(model, dirs, color_matrix=m)
    h = w = 120
    z = torch.randn(model.num_latents, h, w, generator=gen, dtype=torch.float64)
    sigma = torch.rand(model.num_latents, generator=gen, dtype=torch.float64) * 0.1
    noise = torch.randn(model.num_latents, h, w, generator=gen, dtype=torch.float64)
    noise = noise * sigma[:, None, None]

    def rec(planes):
        c = setup.rotation.inverse(planes.to(torch.float32)).reshape(model.num_latents, -1)
        y = model.decode(c.T.to(torch.float64), dirs, dtype=torch.float64)  # (T, C, L)
        return y if m is None else torch.einsum("ij,tjl->til", m, y)

    err = (rec(z + noise).to(torch.float64) - rec(z).to(torch.float64)).square().mean()
    plane_mse = noise.square().mean(dim=(1, 2)).numpy()
    predicted = pc.predicted_mse(plane_mse, setup.gains)
    # RGB: exact per texel (Q orthonormal up to R's storage in float16, F16_TOLERANCE), up
    # to the float32 planes; YCbCr: the cross terms between channels vanish in expectation
    rel = pc.F16_TOLERANCE + 2e-4 if color == "rgb" else 2e-2
    assert float(err) == pytest.approx(predicted, rel=rel)


def test_colour_mix_keeps_the_error_exact():
    gen = torch.Generator().manual_seed(3)
    dirs = directions.fibonacci_hemisphere(45)
    model = BasisModel(get_basis("legendre-fourier", order=3, constant=True), [17, 17, 17])
    setup = pc.setup_for_model(model, dirs)
    c = torch.randn(17, 60, 60, generator=gen)
    c = torch.cat([c, 0.9 * c + 0.1 * torch.randn(c.shape, generator=gen), 0.8 * c])
    setup.rotation.fit_mix([c], 1)
    z = setup.rotation.forward(c)
    # energy compaction: the second and third colour components are small
    assert float(z[17:].square().mean()) < 0.05 * float(z[:17].square().mean())
    noise = 0.01 * torch.randn(z.shape, generator=gen)
    back = setup.rotation.inverse(z + noise).reshape(51, -1).T.double()
    clean = setup.rotation.inverse(z).reshape(51, -1).T.double()
    err = model.decode(back, dirs, dtype=torch.float64) - model.decode(
        clean, dirs, dtype=torch.float64
    )
    predicted = pc.predicted_mse(noise.double().square().mean(dim=(1, 2)).numpy(), setup.gains)
    assert float(err.square().mean()) == pytest.approx(predicted, rel=2e-4)


def test_pca_planes_are_orthonormal():
    gen = torch.Generator().manual_seed(2)
    dirs = directions.fibonacci_hemisphere(30)
    values = torch.rand(4000, 3, 30, generator=gen, dtype=torch.float64)
    model = build_light_model("pca", channels=3, coeffs=6)
    model.learn(dirs, values)
    setup = pc.setup_for_model(model, dirs)
    lat = model.encode(dirs, values)
    noise = torch.randn(lat.shape, generator=gen, dtype=torch.float64) * 0.01
    err = model.decode(lat + noise, dirs, dtype=torch.float64) - model.decode(
        lat, dirs, dtype=torch.float64
    )
    predicted = pc.predicted_mse(noise.square().mean(0).numpy(), setup.gains)
    assert setup.rotation is None
    assert float(err.square().mean()) == pytest.approx(predicted, rel=1e-9)


def test_rotation_round_trip_and_state():
    dirs = directions.fibonacci_hemisphere(40)
    basis = get_basis("legendre-fourier", order=2)
    rot = pc.LatentRotation.for_design(basis.evaluate(dirs), [9, 4, 4])
    c = torch.randn(17, 6, 7)
    back = pc.LatentRotation.from_state(rot.state(), 3).inverse(rot.forward(c))
    assert torch.allclose(back, c, atol=1e-5)


def _smooth_planes(p=3, h=40, w=48, seed=0):
    rng = np.random.default_rng(seed)
    yy, xx = np.mgrid[0:h, 0:w] / 10.0
    planes = [
        np.sin(xx * (i + 1)) * np.cos(yy) * 10**-i + rng.normal(0, 1e-3, (h, w)) for i in range(p)
    ]
    return np.stack(planes).astype(np.float32)


@pytest.mark.parametrize("name", list(pc.CODECS))
def test_lossless_level_is_exact_in_16_bits(name):
    codec = pc.get_codec(name)
    q = np.random.default_rng(0).integers(0, 65536, (37, 53)).astype(np.uint16)
    assert np.array_equal(codec.decode(codec.encode(q, None), q.shape), q)


@pytest.mark.parametrize("bits", [5, 8, 12])
def test_uniform_levels_round_to_the_nearest_step(bits):
    codec = pc.get_codec("zstd")
    q = np.random.default_rng(1).integers(0, 65536, (20, 30)).astype(np.uint16)
    level = f"zq{bits}"
    back = codec.decode(codec.encode(q, level), q.shape, level).astype(np.int64)
    step = 2 ** (16 - bits)
    err = np.abs(back - q)
    assert (err[q < 65535 - step] <= step // 2).all() and (back % step == 0).all()


@pytest.mark.parametrize("name", ["jpegxl", "jpeg2k"])
def test_measured_blobs_decode_to_the_measured_error(name):
    codec = pc.get_codec(name)
    x = _smooth_planes()
    offset, scale = pc.plane_map(x.reshape(3, -1).min(1), x.reshape(3, -1).max(1))
    fill = x.reshape(3, -1).mean(1)
    m = pc.measure_tile(x, codec, offset, scale, fill)
    lossy = [i for i, lv in enumerate(codec.levels) if isinstance(lv, float)]
    assert (np.diff(m.bytes[0, lossy]) >= -16).all()  # finer levels cost (about) more bytes
    levels = [lossy[0], pc.DROP, lossy[-1]]
    blobs = [m.blobs[p][lv] for p, lv in enumerate(levels) if lv != pc.DROP]
    lengths = [len(m.blobs[p][lv]) if lv != pc.DROP else 0 for p, lv in enumerate(levels)]
    out = pc.decode_tile(b"".join(blobs), lengths, levels, codec, offset, scale, fill, x.shape[1:])
    for p, lv in enumerate(levels):
        sse = float(np.square(out[p].astype(np.float64) - x[p]).sum())
        want = m.drop_sse[p] if lv == pc.DROP else m.sse[p, lv]
        assert sse == pytest.approx(want, rel=1e-4, abs=1e-9)


def _toy_measure(seed=0):
    rng = np.random.default_rng(seed)
    p, n = 4, 5
    nbytes = np.sort(rng.integers(10, 1000, (p, n)), axis=1)
    sse = np.sort(rng.uniform(0.01, 1.0, (p, n)), axis=1)[:, ::-1].copy()
    drop = sse[:, 0] * 3
    return pc.TileMeasure(nbytes, sse, drop, texels=1)


def _all_choices(m, gains):
    p, n = m.bytes.shape
    for combo in itertools.product(range(-1, n), repeat=p):
        nb = sum(0 if j < 0 else m.bytes[i, j] for i, j in enumerate(combo))
        d = sum((m.drop_sse[i] if j < 0 else m.sse[i, j]) * gains[i] for i, j in enumerate(combo))
        yield combo, nb, d


@pytest.mark.parametrize("seed", range(4))
def test_allocation_meets_targets_and_sits_on_the_hull(seed):
    m = _toy_measure(seed)
    gains = np.array([1.0, 0.5, 2.0, 1.0])
    choices = list(_all_choices(m, gains))
    for budget in (200, 800, 2000):
        a = pc.allocate(m, gains, max_bytes=budget)
        assert a.bytes <= budget
        # Lagrangian solutions are optimal on the lower convex hull: no choice is both
        # cheaper and better
        assert not any(nb < a.bytes and d < a.mse - 1e-12 for _, nb, d in choices)
    targets = sorted({d for _, _, d in choices})
    for target in targets[:: max(1, len(targets) // 5)]:
        a = pc.allocate(m, gains, target_mse=target)
        assert a.mse <= target + 1e-12
        assert not any(nb < a.bytes and d <= a.mse - 1e-12 for _, nb, d in choices)
    mses = [pc.allocate(m, gains, max_bytes=b).mse for b in (100, 400, 1600, 6400)]
    assert all(a >= b for a, b in zip(mses, mses[1:]))


def test_exact_planes_are_never_dropped():
    m = _toy_measure()
    a = pc.allocate(m, np.ones(4), max_bytes=0, exact=[2])
    assert a.levels[2] == m.bytes.shape[1] - 1
    assert all(lv == pc.DROP for p, lv in enumerate(a.levels) if p != 2)


def test_unknown_codec_is_a_one_line_error():
    from btfcompress.infra.errors import BtfError

    with pytest.raises(BtfError, match="codec: expected one of"):
        pc.get_codec("gif")


def test_plan_codes_tiles_and_the_header_decodes_them():
    """The coding plan's report is the error and bytes of the written codestreams, and the
    allocation's per-plane prediction is close to them (one codestream per level)."""
    dirs = directions.fibonacci_hemisphere(40)
    model = BasisModel(get_basis("legendre-fourier", order=2), [9])
    setup = pc.setup_for_model(model, dirs)
    x = torch.from_numpy(np.concatenate([_smooth_planes(3, 50, 40, seed=s) for s in range(3)]))
    tiles = [x[:, :32], x[:, 32:]]
    codec = pc.get_codec("jpegxl")
    plan = pc.plan_coding(tiles, 2, setup, codec, target_mse=1e-6)
    assert plan.allocation.mse <= 1e-6
    coder = pc.PlaneCoder.from_meta(plan.coder.to_meta(), plan.coder.tensors())
    sse = 0.0
    nbytes = 0
    for i, t in enumerate(tiles):
        blobs = plan.tile_blobs(i)
        nbytes += sum(map(len, blobs))
        back = coder.decode_tile(b"".join(blobs), [len(b) for b in blobs], t.shape[1:])
        dz = setup.rotation.forward(back) - setup.rotation.forward(t.numpy())
        sse += float((np.square(dz.astype(np.float64)).sum(axis=(1, 2)) * setup.gains).sum())
    report = plan.report()
    assert report["streams"] == "level" and len(blobs) < 9  # planes share codestreams
    assert nbytes == report["bytes"] == plan.stream_bytes() < plan.allocation.bytes
    assert sse / (50 * 40) == pytest.approx(report["coding_mse"], rel=1e-9)
    assert report["coding_mse"] == pytest.approx(plan.allocation.mse, rel=0.1)
    lossless = pc.plan_coding(tiles, 2, setup, codec, lossless=True)
    assert all(codec.levels[lv] is None for lv in lossless.coder.levels)


def test_files_bytes_counts_the_images_on_disk(shared_data):
    from btfcompress.io import open_stack

    root = shared_data / "realrti" / "item3"
    want = sum(p.stat().st_size for p in root.glob("*.jpg"))
    assert open_stack(root).files_bytes() == want
