"""The Lambertian photometric-stereo baseline of eval.lambertian."""

from __future__ import annotations

import torch

from btfcompress.core.directions import fibonacci_hemisphere
from btfcompress.lighting.inverse import angular_error_deg
from eval.lambertian import lambertian_light, pseudo_normals


def _texture(texels=400, seed=0):
    """Normals within 30 degrees of +z, albedo 0.2-1, 40 lights above 45 degrees of
    elevation: no texel is ever in attached shadow, so ``I = b . l`` holds exactly."""
    g = torch.Generator().manual_seed(seed)
    tilt = torch.rand(texels, generator=g, dtype=torch.float64) * 0.5
    az = torch.rand(texels, generator=g, dtype=torch.float64) * 6.283
    n = torch.stack([tilt.sin() * az.cos(), tilt.sin() * az.sin(), tilt.cos()], 1)
    albedo = 0.2 + 0.8 * torch.rand(texels, generator=g, dtype=torch.float64)
    dirs = fibonacci_hemisphere(120)
    dirs = dirs[dirs[:, 2] > 0.75][:40].to(torch.float64)
    b = albedo[:, None] * n
    return b, dirs, (dirs @ b.T).clamp(min=0.0)


def test_exact_on_a_lambertian_texture():
    """Pseudo-normals and an unseen light are recovered exactly (no shadow, no noise)."""
    b, dirs, values = _texture()
    assert bool((values > 0).all())
    fitted = pseudo_normals(values, dirs)
    torch.testing.assert_close(fitted, b, atol=1e-10, rtol=0)
    light = torch.tensor([0.3, -0.2, 0.9], dtype=torch.float64)
    light = light / light.norm()
    est = lambertian_light(fitted, b @ light)
    assert float(angular_error_deg(est, light)) < 1e-6


def test_trim_ignores_shadows_and_highlights_of_the_fitted_photos():
    """A texel's darkest quarter set to 0 (shadows) and brightest light tripled (a
    highlight) leave its pseudo-normal exact: the trim leaves them out; untrimmed least
    squares is pulled far off."""
    b, dirs, values = _texture(texels=50, seed=1)
    v = values.clone()
    order = v.argsort(0)
    n = v.shape[0]
    for t in range(v.shape[1]):
        v[order[: n // 5, t], t] = 0.0  # 20 %: below the 25 % quantile
        v[order[-1, t], t] *= 3.0  # the brightest: above the 90 % quantile
    torch.testing.assert_close(pseudo_normals(v, dirs), b, atol=1e-10, rtol=0)
    plain = pseudo_normals(v, dirs, trim=(0.0, 1.0))
    assert float((plain - b).norm(dim=1).max()) > 0.05


def test_planted_highlight_in_the_photo():
    """8 % of the photo's texels brightened: one plain least-squares round moves the light
    by more than a degree, the clipped refits recover it to 1e-6 degrees."""
    b, _, _ = _texture(seed=2)
    light = torch.tensor([-0.4, 0.1, 0.8], dtype=torch.float64)
    light = light / light.norm()
    photo = b @ light
    photo[::12] += 0.8
    plain = lambertian_light(b, photo, rounds=1)
    assert float(angular_error_deg(plain, light)) > 1.0
    assert float(angular_error_deg(lambertian_light(b, photo), light)) < 1e-6


def test_float32_matches_float64():
    """float32 inputs give the float64 estimate to within float32 rounding."""
    b, dirs, values = _texture(seed=3)
    light = torch.tensor([0.5, 0.5, 0.7], dtype=torch.float64)
    photo = b @ (light / light.norm())
    photo[::10] *= 1.5
    e64 = lambertian_light(pseudo_normals(values, dirs), photo)
    e32 = lambertian_light(pseudo_normals(values.float(), dirs.float()), photo.float())
    assert e32.dtype == torch.float64
    assert float(angular_error_deg(e32, e64)) < 1e-3
