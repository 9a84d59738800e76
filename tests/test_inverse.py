"""Inverse lighting (btfcompress.lighting.inverse, ``btfcompress light``)."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import torch

from btfcompress.codec import encode, open_compressed
from btfcompress.core.btf import BTF
from btfcompress.core.directions import fibonacci_hemisphere
from btfcompress.infra.errors import BtfError
from btfcompress.lighting.inverse import LightEstimator, angular_error_deg, objective
from btfcompress.simulate import simulate_surface


@pytest.fixture(scope="module")
def gravel_file(tmp_path_factory):
    """A simulated gravel texture (cast shadows), 48 lights, hsh 3 in f32 (no quantisation)."""
    btf = simulate_surface("gravel", size=24, lights=48, seed=1, quiet=True)
    path = tmp_path_factory.mktemp("inv") / "gravel.btfc"
    encode(btf, path, basis="hsh", order=3, quant="f32", quiet=True)
    return path


@pytest.fixture(scope="module")
def srgb_file(tmp_path_factory):
    """The same texture as an 8-bit sRGB capture (fitted in the stored sRGB domain)."""
    btf = simulate_surface("moss", size=24, lights=48, seed=2, quiet=True)
    btf = BTF(btf.values.clamp(0, 1), btf.light_dirs, color_space="srgb", bit_depth=8)
    path = tmp_path_factory.mktemp("inv") / "moss.btfc"
    encode(
        btf,
        path,
        basis="legendre-fourier",
        order=3,
        quant="f32",
        quiet=True,
        model_options={"constant": True},
    )
    return path


UNFITTED = [
    torch.tensor([0.31, -0.42, 0.85]),
    torch.tensor([-0.7, 0.2, 0.4]),
    torch.tensor([0.05, 0.9, 0.25]),
]


def _unit(v):
    return (v / v.norm()).to(torch.float64)


@pytest.mark.parametrize("light", UNFITTED)
def test_recovers_a_decoded_light_exactly(gravel_file, light):
    stack = open_compressed(gravel_file)
    w = _unit(light)
    assert float(torch.min(angular_error_deg(stack.light_dirs, w))) > 3  # not a fitted light
    img = stack.decode(w[None]).values[0].to(torch.float64)
    est = LightEstimator(stack).estimate(img)
    assert float(angular_error_deg(est.direction, w)) < 0.05
    theta = math.degrees(math.acos(float(w[2])))
    assert est.elevation_deg == pytest.approx(90 - theta, abs=0.05)
    assert est.azimuth_deg == pytest.approx(math.degrees(math.atan2(w[1], w[0])), abs=0.1)
    assert est.intensity == pytest.approx(1.0, abs=1e-3)
    assert est.residual_rms < 1e-4


def _at_elevation(elev_deg: float, azimuth_deg: float) -> torch.Tensor:
    th, ph = math.radians(90.0 - elev_deg), math.radians(azimuth_deg)
    return torch.tensor(
        [math.sin(th) * math.cos(ph), math.sin(th) * math.sin(ph), math.cos(th)],
        dtype=torch.float64,
    )


@pytest.mark.slow
@pytest.mark.parametrize("elev", [85.0, 45.0, 20.0, 8.0, 3.0])
def test_exact_recovery_at_elevations_down_to_grazing(gravel_file, elev):
    """A decoded image at a known light: recovered within 0.01 degrees, down to 3 degrees
    of elevation, and its region is as tight (an exact image leaves no residual)."""
    stack = open_compressed(gravel_file)
    w = _at_elevation(elev, 40.0)
    img = stack.decode(w[None]).values[0].to(torch.float64)
    est = LightEstimator(stack).estimate(img)
    assert float(angular_error_deg(est.direction, w)) < 0.01
    assert est.elevation_deg == pytest.approx(elev, abs=0.01)
    assert est.uncertainty_deg < 0.01


@pytest.mark.slow
def test_robust_loss_beats_least_squares_on_planted_highlights(gravel_file):
    """8 % of the texels brightened (unsaturated, so not left out): plain least squares
    is pulled away by degrees; the Cauchy reweighting recovers the light."""
    stack = open_compressed(gravel_file)
    est = LightEstimator(stack)
    gen = torch.Generator().manual_seed(5)
    for w in (_at_elevation(60.0, 30.0), _at_elevation(25.0, -120.0)):
        img = stack.decode(w[None]).values[0].to(torch.float64)
        mask = torch.rand(img.shape[:2], generator=gen) < 0.08
        bad = img.clone()
        bad[mask] += 2.4 * float(img.mean())
        plain = float(angular_error_deg(est.estimate(bad).direction, w))
        robust = float(angular_error_deg(est.estimate(bad, robust=True).direction, w))
        assert plain > 0.5
        assert robust < 0.05
        assert robust < plain / 10


@pytest.mark.slow
def test_uncertainty_coverage_on_simulated_noise(gravel_file):
    """White noise, exact model: the reported uncertainty (noise term + model tolerance)
    covers the true light for at least 95 % of photos. The noise term alone (the
    likelihood-ratio region) is tighter and covers less than its nominal 95 % here
    (measured 80-88 % at this noise): the photo samples clipped at 0 in the cast
    shadows are left out, which truncates the noise there; it must still cover most
    photos and not be vacuous."""
    from btfcompress.lighting.inverse import MODEL_TOLERANCE

    stack = open_compressed(gravel_file)
    est = LightEstimator(stack)
    gen = torch.Generator().manual_seed(11)
    errs, radii, covered, covered_full = [], [], 0, 0
    trials = 40
    for k in range(trials):
        w = _at_elevation(15.0 + 70.0 * ((k * 0.618) % 1.0), 360.0 * k / trials)
        img = stack.decode(w[None]).values[0].to(torch.float64)
        noisy = img + 0.02 * torch.randn(img.shape, generator=gen, dtype=torch.float64)
        e = est.estimate(noisy)
        err = float(angular_error_deg(e.direction, w))
        radius = est.region_radius([e.tolerance - MODEL_TOLERANCE])[0]
        errs.append(err)
        radii.append(radius)
        covered += err <= radius
        covered_full += err <= e.uncertainty_deg
        assert e.uncertainty_deg >= radius
    assert 0.75 <= covered / trials <= 1.0
    assert covered_full >= 0.95 * trials
    assert sorted(radii)[trials // 2] < 5 * sorted(errs)[trials // 2]


def test_srgb_domain_exposure_and_colour_scale(srgb_file):
    """Half the light in linear terms is found as intensity 0.5, the direction kept."""
    stack = open_compressed(srgb_file)
    assert stack.transfer == "srgb"
    w = _unit(torch.tensor([0.4, 0.3, 0.6]))
    img = stack.decode(w[None]).values[0].to(torch.float64).clamp(0, 1)
    est = LightEstimator(stack)
    half = est.estimate(img * 0.5)
    assert float(angular_error_deg(half.direction, w)) < 0.05
    assert half.intensity == pytest.approx(0.5, rel=1e-3)
    tint = torch.tensor([1.0, 0.8, 0.6], dtype=torch.float64)
    col = est.estimate(img * 0.5 * tint, gain="colour")
    assert float(angular_error_deg(col.direction, w)) < 0.1
    scale = torch.tensor(col.colour_scale, dtype=torch.float64) * col.intensity
    assert torch.allclose(scale, 0.5 * tint, rtol=2e-3)


def test_noise_robustness_and_uncertainty(gravel_file):
    stack = open_compressed(gravel_file)
    est = LightEstimator(stack, blocks=6)
    gen = torch.Generator().manual_seed(3)
    errs, sig = [], []
    for light in UNFITTED:
        w = _unit(light)
        img = stack.decode(w[None]).values[0].to(torch.float64)
        noisy = img + 0.02 * torch.randn(img.shape, generator=gen, dtype=torch.float64)
        e = est.estimate(noisy)
        errs.append(float(angular_error_deg(e.direction, w)))
        sig.append(e.jackknife_deg)
        assert e.formal_deg is not None and e.formal_deg > 0
    assert max(errs) < 1.5
    # the jackknife sigma is of the size of the actual errors (not 10x off either way)
    rms_err = math.sqrt(sum(x * x for x in errs) / len(errs))
    rms_sig = math.sqrt(sum(x * x for x in sig) / len(sig))
    assert rms_sig / 10 < rms_err < 10 * rms_sig


def test_against_brute_force_grid(gravel_file):
    """An independent reference: decode full images on a dense grid, sum squared errors."""
    stack = open_compressed(gravel_file)
    w = _unit(torch.tensor([0.2, 0.5, 0.7]))
    img = stack.decode(w[None]).values[0].to(torch.float64)
    gen = torch.Generator().manual_seed(5)
    img = img + 0.01 * torch.randn(img.shape, generator=gen, dtype=torch.float64)
    grid = fibonacci_hemisphere(3000)
    best, arg = math.inf, None
    for s in range(0, grid.shape[0], 500):
        vals = stack.decode(grid[s : s + 500]).values.to(torch.float64)
        err = ((vals - img[None]) ** 2).sum(dim=(1, 2, 3))
        i = int(err.argmin())
        if float(err[i]) < best:
            best, arg = float(err[i]), grid[s + i]
    est = LightEstimator(stack).estimate(img, gain="none")
    spacing = math.degrees(math.sqrt(2 * math.pi / 3000))
    assert float(angular_error_deg(est.direction, arg)) < spacing
    # and the estimate's residual is no worse than the grid's best (it refines it)
    e_img = stack.decode(torch.tensor(est.direction)[None]).values[0].to(torch.float64)
    assert float(((e_img - img) ** 2).sum()) <= best * (1 + 1e-9)


def test_objective_matches_direct_residual(gravel_file):
    """The O(P^2) objective from sums equals the residual of decoded images."""
    stack = open_compressed(gravel_file)
    est = LightEstimator(stack, blocks=1)
    img = stack.decode(_unit(UNFITTED[0])[None]).values[0].to(torch.float64)
    fit = est.fitting_domain(img.reshape(-1, 3))
    stats = est.statistics(fit, torch.ones_like(fit)).total()
    dirs = fibonacci_hemisphere(5)
    a, b = est.parts(dirs)
    f, g = objective(stats, a, b, "grey")
    vals = stack.decode(dirs).values.to(torch.float64).reshape(5, -1, 3)
    gain = (vals * fit[None]).sum(dim=(1, 2)) / (vals * vals).sum(dim=(1, 2))
    direct = ((fit[None] - gain[:, None, None] * vals) ** 2).sum(dim=(1, 2))
    assert torch.allclose(f[0], direct, rtol=1e-5)  # decode is float32
    assert torch.allclose(g[0, 0], gain, rtol=1e-5)


def test_refusals(gravel_file, tmp_path):
    stack = open_compressed(gravel_file)
    est = LightEstimator(stack)
    with pytest.raises(BtfError, match="expected a 24 x 24 image with 3 channels"):
        est.estimate(torch.zeros(20, 24, 3))
    with pytest.raises(BtfError, match="NaN"):
        est.estimate(torch.full((24, 24, 3), float("nan")))
    with pytest.raises(BtfError, match="--gain"):
        est.estimate(torch.zeros(24, 24, 3), gain="bogus")
    with pytest.raises(BtfError, match="unclipped"):
        est.estimate(torch.ones(24, 24, 3))


def _cli(argv, capsys):
    from btfcompress.cli import main

    code = main(argv)
    out = capsys.readouterr()
    return code, out.out, out.err


def test_cli_light_png_and_refusals(gravel_file, tmp_path, capsys):
    from btfcompress.io.writers import write_png16

    stack = open_compressed(gravel_file)
    w = _unit(UNFITTED[1])
    img = stack.decode(w[None]).values[0].clamp(0, 1).numpy()  # linear capture: no sRGB
    photo = tmp_path / "photo.png"
    write_png16(photo, np.round(img * 65535).astype(np.uint16), transfer="linear")
    code, out, err = _cli(["light", str(gravel_file), str(photo), "--json"], capsys)
    assert code == 0, err
    doc = json.loads(out)
    assert float(angular_error_deg(doc["direction"], w)) < 0.1
    assert set(doc) >= {"elevation_deg", "azimuth_deg", "uncertainty_deg", "intensity"}
    assert doc["robust"] is False and doc["uncertainty_deg"] >= 0
    code, out, err = _cli(["light", str(gravel_file), str(photo), "--json", "--robust"], capsys)
    assert code == 0, err
    doc = json.loads(out)
    assert doc["robust"] is True and float(angular_error_deg(doc["direction"], w)) < 0.1
    small = tmp_path / "small.png"
    write_png16(small, np.zeros((10, 12, 3), np.uint16), transfer="linear")
    code, out, err = _cli(["light", str(gravel_file), str(small)], capsys)
    assert code == 2 and out == ""
    assert len(err.strip().splitlines()) == 1 and "small.png" in err and "24 x 24" in err
    code, _, err = _cli(["light", str(photo), str(photo)], capsys)
    assert code == 2 and "photo.png" in err and len(err.strip().splitlines()) == 1
    code, _, err = _cli(["light", str(gravel_file), str(tmp_path / "none.png")], capsys)
    assert code == 2 and "not found" in err
    code, _, err = _cli(["light", str(gravel_file), str(photo), "--region", "1,2"], capsys)
    assert code == 2 and "--region" in err


@pytest.mark.slow
def test_withheld_real_photo(shared_data, tmp_path):
    """Loewenkopf: encode without some lights, find them from their photos."""
    from btfcompress.core.protocol import stratified_folds
    from btfcompress.io import read

    btf = read(shared_data / "loewenkopf_rti")
    fit_idx, held = stratified_folds(btf.light_dirs, 5)[0]
    path = tmp_path / "loew.btfc"
    encode(btf.select_lights(fit_idx), path, basis="hsh", order=3, quant="u8", quiet=True)
    est = LightEstimator(open_compressed(path))
    picks = held[::6]
    errs = [
        float(angular_error_deg(est.estimate(btf.values[i].double()).direction, btf.light_dirs[i]))
        for i in picks
    ]
    assert sorted(errs)[len(errs) // 2] < 4.0
    assert max(errs) < 20.0


# --------------------------------------------------------------------------- environment lighting


@pytest.fixture(scope="module")
def linear_file(tmp_path_factory):
    btf = simulate_surface("sponge", size=12, lights=80, seed=0, quiet=True)
    path = tmp_path_factory.mktemp("env") / "sponge.btfc"
    encode(btf, path, basis="hsh", order=3, quant="f32", domain="linear", quiet=True)
    return path


def test_lighting_from_known_hsh_coefficients(linear_file):
    """A lighting made of order <= 2 harmonics is recovered from its relit image."""
    from btfcompress.core.directions import gauss_hemisphere
    from btfcompress.lighting.inverse import file_transfer, lighting_basis, solve_lighting
    from btfcompress.lighting.relight import relight
    from btfcompress.lighting.scene import Lighting

    stack = open_compressed(linear_file)
    gen = torch.Generator().manual_seed(1)
    lam = 0.3 * torch.randn(3, 9, generator=gen, dtype=torch.float64)
    lam[:, 0] = 2.0
    dirs, wq = gauss_hemisphere(24)
    radiance = lighting_basis(2).evaluate(dirs) @ lam.T  # (N, 3)
    lighting = Lighting("hsh2", lambda _n: iter([(dirs, radiance * wq[:, None])]))
    photo = relight(stack, lighting, method="coefficients")
    transfer = file_transfer(stack, 2, n_theta=24)
    est = solve_lighting(transfer, photo, ridge=1e-12)
    assert torch.allclose(est, lam, atol=1e-4 * float(lam.abs().max()))


def test_envmap_through_relight_path(linear_file, tmp_path):
    """relight --envmap's path renders a smooth sky; its low orders come back."""
    from btfcompress.io.writers import write_exr
    from btfcompress.lighting.inverse import (
        error_per_order,
        file_transfer,
        project_lighting,
        solve_lighting,
    )
    from btfcompress.lighting.relight import relight
    from btfcompress.lighting.scene import envmap_lighting, read_envmap
    from eval.inverse_lighting import synthetic_envmap

    env = synthetic_envmap(16)
    sky = env.clamp(max=1.0)  # no sun: a smooth map
    path = tmp_path / "sky.exr"
    write_exr(path, sky.float().numpy(), half=False)
    lighting = envmap_lighting(read_envmap(path))
    stack = open_compressed(linear_file)
    photo = relight(stack, lighting)
    transfer = file_transfer(stack, 2, n_theta=16)
    est = solve_lighting(transfer, photo, ridge=1e-9)
    errs = error_per_order(est, project_lighting(lighting, 2))
    assert errs[0] < 0.05 and errs[1] < 0.2


def test_eval_calibration_leaves_each_capture_out():
    """eval.inverse's calibration on hand-made rows: the radius grows as 10 tau, so 95 %
    of errors 1..20 within it needs tau >= 1.9 (the grid's next value 10^(3/8)); each
    capture's coverage uses the tolerance of the *other* capture only."""
    from eval.inverse import TAUS, calibrate, coverage, radius_at

    def result(label, scale):
        rows = [
            {
                "error_deg": scale * k,
                "radius_profile": [10 * t for t in TAUS],
                "truth_excess": 0.0,
                "noise_tolerance": 0.0,
            }
            for k in range(1, 21)
        ]
        return {"capture": label, "basis": "b", "rows": rows}

    a, b = result("a", 1.0), result("b", 0.1)
    assert calibrate([a]) == pytest.approx(10 ** (3 / 8), rel=1e-5)
    assert calibrate([b]) == pytest.approx(10 ** (-5 / 8), rel=1e-5)
    assert radius_at(a["rows"][0], 10 ** (-5 / 8)) == pytest.approx(10 * 10 ** (-5 / 8), rel=1e-5)
    cov = {c["capture"]: c for c in coverage([a, b])}
    assert cov["a"]["tolerance_others"] == pytest.approx(10 ** (-5 / 8), rel=1e-5)
    assert cov["a"]["within_radius"] == pytest.approx(2 / 20)  # errors 1, 2 <= 2.37
    assert cov["b"]["within_radius"] == 1.0
    assert cov["a"]["in_region"] == 1.0 and cov["a"]["truth_fits_worse"] == 0.0


# --------------------------------------------------------------------------- error model


def test_loo_residuals_match_brute_force_refits():
    """The closed form ``r_i / (1 - h_ii)`` against refitting without each light."""
    from btfcompress.bases import get_basis
    from btfcompress.lighting.error_model import loo_residuals

    gen = torch.Generator().manual_seed(3)
    dirs = fibonacci_hemisphere(30)
    values = torch.rand(30, 7, 3, generator=gen, dtype=torch.float64)
    loo = loo_residuals(values, dirs, order=3)
    design = get_basis("hsh", order=3).evaluate(dirs)
    for i in (0, 11, 29):
        keep = [j for j in range(30) if j != i]
        coef = torch.linalg.lstsq(design[keep], values[keep].reshape(29, -1)).solution
        pred = (design[i] @ coef).reshape(7, 3)
        assert torch.allclose(loo[i], values[i] - pred, atol=1e-10)


def _random_error_model(est, k=4, seed=0):
    from btfcompress.lighting.error_model import ErrorModel

    gen = torch.Generator().manual_seed(seed)
    t, c = est.z.shape[1], est.shape[2]
    resid = torch.randn(12, t, c, generator=gen, dtype=torch.float64)
    resid = resid * (0.5 + torch.rand(t, c, generator=gen, dtype=torch.float64))
    return ErrorModel.from_residuals(resid, modes=k)


@pytest.mark.parametrize("gain", ["none", "grey", "colour"])
def test_gls_objective_matches_dense_covariance(gravel_file, gain):
    """``F`` with an error model equals ``min_g r^T Sigma^-1 r`` with the dense
    ``Sigma^-1 = V^1/2 (I - U D U^T) V^1/2`` (and the gain that minimises it)."""
    stack = open_compressed(gravel_file)
    base = LightEstimator(stack, blocks=1)
    em = _random_error_model(base)
    est = LightEstimator(stack, blocks=1, error_model=em)
    img = stack.decode(_unit(UNFITTED[1])[None]).values[0].to(torch.float64)
    gen = torch.Generator().manual_seed(8)
    img = img * 0.8 + 0.02 * torch.rand(img.shape, generator=gen, dtype=torch.float64)
    fit = est.fitting_domain(img.reshape(-1, 3))
    v = em.weights
    stats = est.statistics(fit, v).total()
    dirs = fibonacci_hemisphere(4)
    a, b = est.parts(dirs)
    f, g = objective(stats, a, b, gain, em.shrink)
    vals = stack.decode(dirs).values.to(torch.float64).reshape(4, -1, 3)
    sv = v.sqrt().reshape(-1)
    u = em.modes.reshape(em.modes.shape[0], -1)
    prec = (
        torch.diag(sv)
        @ (torch.eye(sv.shape[0], dtype=torch.float64) - u.T @ torch.diag(em.shrink) @ u)
        @ torch.diag(sv)
    )
    ch = torch.arange(3).repeat(vals.shape[1])  # the channel of each flattened sample
    for n in range(4):
        y = vals[n].reshape(-1)
        p = fit.reshape(-1)
        if gain == "none":
            gn = torch.ones(3, dtype=torch.float64)
        else:
            basis = torch.stack([(ch == c).to(torch.float64) * y for c in range(3)], 1)
            if gain == "grey":
                basis = basis.sum(1, keepdim=True)
            gn = torch.linalg.solve(basis.T @ prec @ basis, basis.T @ prec @ p)
            gn = gn.expand(3) if gain == "grey" else gn
        r = p - gn[ch] * y
        assert math.isclose(float(f[0, n]), float(r @ prec @ r), rel_tol=1e-6)
        assert torch.allclose(g[0, :, n], gn, rtol=1e-6)


def test_error_model_keeps_exact_recovery(gravel_file):
    """A decoded light is still found exactly with an error model (any weights/modes)."""
    stack = open_compressed(gravel_file)
    base = LightEstimator(stack)
    est = LightEstimator(stack, error_model=_random_error_model(base, k=6, seed=4))
    for light in UNFITTED:
        w = _unit(light)
        img = stack.decode(w[None]).values[0].to(torch.float64)
        e = est.estimate(img, gain="grey")
        assert float(angular_error_deg(e.direction, w)) < 0.02


def test_error_model_projects_out_a_known_error_pattern(gravel_file):
    """A photo off the model by a pattern the error model knows: plain least squares is
    pulled away by degrees, the generalised least squares is not."""
    from btfcompress.lighting.error_model import ErrorModel

    stack = open_compressed(gravel_file)
    base = LightEstimator(stack)
    w = _unit(torch.tensor([0.4, -0.2, 0.6]))
    img = stack.decode(w[None]).values[0].to(torch.float64)
    # the pattern: a quarter of the image brighter (a lamp's uneven beam, a moved reflector)
    quarter = torch.zeros(img.shape[:2], dtype=torch.float64)
    quarter[: img.shape[0] // 2, : img.shape[1] // 2] = 1.0
    pattern = (img * quarter[..., None]).reshape(-1, 3)
    gen = torch.Generator().manual_seed(2)
    amp = torch.randn(20, 1, 1, generator=gen, dtype=torch.float64)
    noise = 1e-3 * torch.randn(20, *pattern.shape, generator=gen, dtype=torch.float64)
    em = ErrorModel.from_residuals(amp * pattern[None] + noise, modes=2)
    photo = (img.reshape(-1, 3) + 0.5 * pattern).reshape(img.shape)
    plain = base.estimate(photo, gain="none")
    gls = LightEstimator(stack, error_model=em).estimate(photo, gain="none")
    assert float(angular_error_deg(plain.direction, w)) > 2.0
    assert float(angular_error_deg(gls.direction, w)) < 0.5


def test_light_errors_stored_through_the_front_door(tmp_path):
    """``light_errors=K`` stores the error model of the fitted lights (quantised) in the
    file, at the reported byte cost; the estimator reads it by default."""
    import btfcompress
    from btfcompress.codec.container import ContainerReader
    from btfcompress.lighting.error_model import estimate_error_model, read_error_model

    btf = simulate_surface("gravel", size=16, lights=40, seed=4, quiet=True)
    plain, withe = tmp_path / "p.btfc", tmp_path / "e.btfc"
    btfcompress.compress(btf, plain, basis="hsh", order=2, quant="u8", quiet=True)
    rep = btfcompress.compress(
        btf, withe, basis="hsh", order=2, quant="u8", quiet=True, light_errors=3
    )
    assert rep["light_errors_bytes"] == withe.stat().st_size - plain.stat().st_size > 0
    assert rep["bytes"] == withe.stat().st_size  # the report counts the whole file
    a, b = open_compressed(plain), open_compressed(withe)
    w = _unit(UNFITTED[0])[None]
    assert torch.equal(a.decode(w).values, b.decode(w).values)  # the model is untouched
    stored = read_error_model(ContainerReader(withe))
    exact = estimate_error_model(btf, b.transfer, modes=3)
    assert stored.modes.shape == (3, 16 * 16, 3)
    assert torch.allclose(stored.strength, exact.strength)
    assert float((stored.weights / exact.weights - 1).abs().max()) < 0.05  # 8-bit log scale
    assert float((stored.modes - exact.modes).abs().max()) < 0.01 * float(exact.modes.abs().max())
    est = LightEstimator(b)
    assert est.error is not None and LightEstimator(b, error_model=False).error is None
    assert LightEstimator(a).error is None
    img = b.decode(w).values[0].to(torch.float64)
    assert float(angular_error_deg(est.estimate(img, gain="none").direction, w[0])) < 0.05


def test_light_errors_refused_for_multiview():
    from btfcompress.compress import capability

    assert capability("light_errors", "fixed", "torch", "multi") is not None
    assert capability("light_errors", "fixed", "numpy", "single") is None


def test_streamed_error_model_matches_the_in_memory_svd():
    """The encoder's three passes over row blocks (variances, the lights' Gram matrix,
    the modes) give the weights, strengths and modes of one SVD of all residuals."""
    from btfcompress.codec.stages import Transfer
    from btfcompress.lighting.error_model import (
        ErrorModel,
        estimate_error_model,
        loo_residuals,
    )

    btf = simulate_surface("moss", size=40, lights=30, seed=6, quiet=True)  # 40 rows: 2 blocks
    streamed = estimate_error_model(btf, "linear", modes=5)
    vals = Transfer("linear").forward(btf.values.to(torch.float64).clamp(min=0.0))
    whole = ErrorModel.from_residuals(
        loo_residuals(vals.reshape(30, -1, 3), btf.light_dirs), modes=5
    )
    assert torch.allclose(streamed.weights, whole.weights, rtol=1e-9)
    assert torch.allclose(streamed.strength, whole.strength, rtol=1e-6)
    dots = (streamed.modes * whole.modes).sum(dim=(1, 2)).abs()  # modes up to their sign
    assert torch.allclose(dots, torch.ones(5, dtype=torch.float64), atol=1e-6)


def test_eval_error_model_sees_only_the_fitted_lights(monkeypatch):
    """eval.inverse: each fold's file (and so its error model) is made from that fold's
    fitted lights only; altering a photo withheld in fold 0 changes neither fold 0's file
    nor the estimates of fold 0's other withheld photos (the other folds fit that light)."""
    import eval.inverse as ev

    btf = simulate_surface("gravel", size=12, lights=30, seed=7, quiet=True)
    monkeypatch.setattr(ev, "read", lambda path: btf)
    monkeypatch.setattr(ev, "CAPTURES", {"sim": "sim"})
    monkeypatch.setattr(ev, "GRID", 1024)
    seen = []
    real = ev.compress

    def spy(source, path, **kw):
        seen.append((source.light_dirs.clone(), source.values.clone()))
        return real(source, path, **kw)

    monkeypatch.setattr(ev, "compress", spy)
    first = ev.run_capture("sim", "hsh 3", crop=0, gain="none", light_errors=2, folds=3)
    assert len(seen) == 3
    for (dirs, _), (fit_idx, held_idx) in zip(seen, ev.stratified_folds(btf.light_dirs, 3)):
        assert torch.equal(dirs, btf.light_dirs[fit_idx])
        assert not any(bool((dirs == btf.light_dirs[i]).all(1).any()) for i in held_idx)
    # a photo withheld in fold 0 altered
    held = ev.stratified_folds(btf.light_dirs, 3)[0][1][0]
    values = btf.values.clone()
    values[held] = values[held] * 0.5 + 0.1
    altered = type(btf)(
        values, btf.light_dirs, color_space=btf.color_space, bit_depth=btf.bit_depth
    )
    monkeypatch.setattr(ev, "read", lambda path: altered)
    files = list(seen)
    second = ev.run_capture("sim", "hsh 3", crop=0, gain="none", light_errors=2, folds=3)
    assert torch.equal(files[0][0], seen[3][0]) and torch.equal(files[0][1], seen[3][1])
    assert not torch.equal(files[1][1], seen[4][1])  # fold 1 fits the altered light
    rows = [(a, b) for a, b in zip(first["rows"], second["rows"]) if a["fold"] == 0]
    assert len(rows) == 10
    for a, b in rows:  # the same up to rounding (the encode is not bit-reproducible)
        moved = float(angular_error_deg(a["direction"], b["direction"]))
        assert (moved < 1e-4) == (a["light"] != held), (a["light"], moved)


def test_eval_stride_samples_the_whole_image():
    """eval.inverse --sample stride: every k-th texel of the whole image, k =
    floor(sqrt(H W) / size); the central crop is the old protocol; small images whole."""
    from eval.inverse import _crop

    values = torch.arange(3 * 12 * 10 * 1, dtype=torch.float32).reshape(3, 12, 10, 1)
    btf = BTF(values, torch.tensor([[0.0, 0.0, 1.0]] * 3, dtype=torch.float64))
    sub, box = _crop(btf, 4, "stride")  # isqrt(120) = 10, k = 2
    assert box == (0, 12, 0, 10, 2)
    assert torch.equal(sub.values, values[:, ::2, ::2])
    crop, box = _crop(btf, 4, "crop")
    assert box == (4, 8, 3, 7) and torch.equal(crop.values, values[:, 4:8, 3:7])
    whole, box = _crop(btf, 12, "stride")
    assert box == (0, 12, 0, 10) and whole is btf


def test_cli_light_several_files_reports_the_smallest_radius(gravel_file, tmp_path, capsys):
    """``light A B PHOTO``: each file estimates the light; the one with the smaller
    uncertainty radius is reported whatever the order (here the file the photo was decoded
    from, against an order-1 fit of the same texture); a missing file is refused in one line."""
    from btfcompress.io.writers import write_png16

    btf = simulate_surface("gravel", size=24, lights=48, seed=1, quiet=True)
    coarse = tmp_path / "coarse.btfc"
    encode(btf, coarse, basis="hsh", order=1, quant="f32", quiet=True)
    w = _unit(UNFITTED[0])
    img = open_compressed(gravel_file).decode(w[None]).values[0].clamp(0, 1).numpy()
    photo = tmp_path / "photo.png"
    write_png16(photo, np.round(img * 65535).astype(np.uint16), transfer="linear")
    for files in ([coarse, gravel_file], [gravel_file, coarse]):
        code, out, err = _cli(["light", *map(str, files), str(photo), "--json"], capsys)
        assert code == 0, err
        doc = json.loads(out)
        assert doc["file"] == str(gravel_file)
        assert [f["file"] for f in doc["files"]] == [str(f) for f in files]
        radii = {f["file"]: f["uncertainty_deg"] for f in doc["files"]}
        assert radii[str(gravel_file)] < radii[str(coarse)]
        assert float(angular_error_deg(doc["direction"], w)) < 0.1
    code, out, err = _cli(["light", str(gravel_file), str(photo), "--json"], capsys)
    assert code == 0 and "files" not in json.loads(out)
    code, out, err = _cli(["light", str(gravel_file), str(tmp_path / "x.btfc"), str(photo)], capsys)
    assert code == 2 and out == "" and "x.btfc" in err and len(err.strip().splitlines()) == 1


def test_eval_smaller_radius_picks_per_photo_without_the_truth():
    """eval.inverse.smaller_radius: per light, the row of the result whose radius at the
    code's tolerance is smaller, whatever the errors (the truth is not read)."""
    from eval.inverse import TAUS, smaller_radius

    def result(basis, radii, errors):
        rows = [
            {"light": i, "error_deg": e, "radius_profile": [r] * len(TAUS)}
            for i, (r, e) in enumerate(zip(radii, errors))
        ]
        return {"capture": "c", "basis": basis, "light_errors": 16, "seconds": 1.0, "rows": rows}

    a = result("a", [1.0, 5.0, 2.0], [9.0, 0.1, 3.0])
    b = result("b", [2.0, 4.0, 3.0], [0.5, 8.0, 0.2])
    out = smaller_radius([a, b])
    assert [r["picked"] for r in out["rows"]] == ["a", "b", "a"]
    assert [r["error_deg"] for r in out["rows"]] == [9.0, 8.0, 3.0]
    assert out["basis"] == "a or b (smaller radius)" and out["light_errors"] == 16
