"""The sRGB transfer (:mod:`btfcompress.core.color`): the in-place form computes the same
bits as the textbook expression, at every 8- and 16-bit code and beyond; both are within
float rounding of the exact curve in float64; the encoder's decoded-error check (which
evaluates no curve for sRGB captures) agrees with an independent float64 measurement."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from btfcompress.core.color import linear_to_srgb, srgb_to_linear


def _to_linear_ref(x):
    return torch.where(x > 0.04045, ((x.clamp(min=0.0) + 0.055) / 1.055) ** 2.4, x / 12.92)


def _to_srgb_ref(x):
    return torch.where(
        x > 0.0031308, 1.055 * x.clamp(min=0.0031308) ** (1 / 2.4) - 0.055, 12.92 * x
    )


def _codes(bits: int, dtype) -> torch.Tensor:
    full = 2**bits - 1
    return torch.arange(full + 1, dtype=torch.float64).div(full).to(dtype)


def _exact_to_linear(s: float) -> float:
    return ((s + 0.055) / 1.055) ** 2.4 if s > 0.04045 else s / 12.92


def _exact_to_srgb(v: float) -> float:
    return 1.055 * v ** (1 / 2.4) - 0.055 if v > 0.0031308 else 12.92 * v


@pytest.mark.parametrize("bits", [8, 16])
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_same_bits_as_the_textbook_expression_at_every_code(bits, dtype):
    s = _codes(bits, dtype)
    lin = srgb_to_linear(s)
    assert torch.equal(lin, _to_linear_ref(s))
    assert torch.equal(linear_to_srgb(lin), _to_srgb_ref(lin))
    assert torch.equal(linear_to_srgb(s), _to_srgb_ref(s))  # codes read as linear values


def test_same_bits_beyond_the_unit_range_and_for_views():
    gen = torch.Generator().manual_seed(0)
    x = torch.randn(4, 1000, generator=gen) * 2
    x[0, :5] = torch.tensor([float("nan"), float("inf"), -float("inf"), 0.0031308, 0.04045])
    view = x[:, ::3]  # a strided view
    for f, ref in ((srgb_to_linear, _to_linear_ref), (linear_to_srgb, _to_srgb_ref)):
        np.testing.assert_array_equal(f(view).numpy(), ref(view).numpy())  # NaN == NaN here
        np.testing.assert_array_equal(f(x.half()).float().numpy(), ref(x.half()).float().numpy())
    ints = torch.arange(3)  # integers are promoted, as before
    assert torch.equal(linear_to_srgb(ints), _to_srgb_ref(ints))


@pytest.mark.parametrize("bits", [8, 16])
def test_within_rounding_of_the_exact_curve_in_float64(bits):
    full = 2**bits - 1
    exact_lin = np.array([_exact_to_linear(c / full) for c in range(full + 1)])
    lin32 = srgb_to_linear(_codes(bits, torch.float32)).double().numpy()
    lin64 = srgb_to_linear(_codes(bits, torch.float64)).numpy()
    np.testing.assert_allclose(lin64, exact_lin, rtol=1e-14, atol=1e-300)
    np.testing.assert_allclose(lin32, exact_lin, rtol=1e-6, atol=1e-12)  # float32 codes
    exact_back = np.array([_exact_to_srgb(v) for v in exact_lin])
    np.testing.assert_allclose(exact_back, np.arange(full + 1) / full, atol=1e-14)
    # the float32 round trip (what the decoded-error check no longer evaluates for sRGB
    # captures): within 2.5e-7 of the code, so it moved the measured PSNR by ~1e-8 relative
    back32 = linear_to_srgb(srgb_to_linear(_codes(bits, torch.float32))).double().numpy()
    assert np.abs(back32 - np.arange(full + 1) / full).max() < 2.5e-7
    assert math.isclose(float(linear_to_srgb(torch.tensor(1.0))), 1.0, rel_tol=1e-7)


def test_gradients_flow_through_both_curves():
    x = torch.linspace(0.0, 1.0, 11, dtype=torch.float64, requires_grad=True)
    linear_to_srgb(srgb_to_linear(x)).sum().backward()
    np.testing.assert_allclose(x.grad[1:].numpy(), 1.0, rtol=1e-9)  # the identity's slope


def test_decoded_error_check_matches_a_float64_measurement(tmp_path):
    """An 8-bit sRGB capture: ``psnr_db`` is that of what the file decodes to, on the
    stored scale, measured here in float64 from the decoded planes."""
    from btfcompress import codec
    from btfcompress.codec.decode import CompressedStack
    from btfcompress.core.btf import BTF
    from btfcompress.simulate import simulate

    sim = simulate("gravel", size=24, lights=40, seed=2, quiet=True)
    codes = torch.round(_to_srgb_ref(sim.values.clamp(0, 1).double()) * 255) / 255
    btf = BTF(
        values=srgb_to_linear(codes).float(),
        light_dirs=sim.light_dirs,
        color_space="srgb",
        bit_depth=8,
    )
    path = tmp_path / "s.btfc"
    report = codec.encode(btf, path, basis="pca", coeffs=6, quiet=True)
    stack = CompressedStack(path)
    planes = stack.planes().double()  # (P, H, W)
    model = stack.model
    p, h, w = planes.shape
    # fitting domain = stored scale (sRGB values); the model's tables in float64
    fitted = model.decode_planes(planes.reshape(p, -1).float(), stack.light_dirs).double()
    fitted = fitted.reshape(-1, h, w, 3).clamp(0.0, 1.0)
    stored = _to_srgb_ref(btf.values.double()).clamp(0.0, 1.0)
    mse = float((fitted - stored).square().mean())
    assert 10 * math.log10(1 / mse) == pytest.approx(report["psnr_db"], rel=1e-6)
    assert report["psnr_db"] < report["psnr_unquantised_db"]  # the coding's loss is in it
