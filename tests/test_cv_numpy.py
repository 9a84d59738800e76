"""auto's cross-validation in NumPy (:mod:`btfcompress.strategies.cv`): leave-one-out against
brute-force refits, the texel sample both engines take, and the default encode in the NumPy
engine (the same choice and estimates as the torch engine; no torch imported)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from btfcompress import BTF
from btfcompress.codec import open_compressed
from btfcompress.codec.numpy_engine import _linear_sample, _Planar
from btfcompress.core import directions
from btfcompress.core.design import design_matrix
from btfcompress.io import open_stack, write_native, write_stack
from btfcompress.models import build_light_model
from btfcompress.models.pca import PCAModel, auto_extension, pca_fit
from btfcompress.settings import EncodeSettings
from btfcompress.strategies import auto, cv

REPO = Path(__file__).resolve().parents[1]


def _values(lights: int, h: int, w: int, rank: int = 4, seed: int = 0, pca: bool | str = False):
    """A low-rank light stack in [0, 1] plus noise: (L, H, W, 3) float64, and its lights.

    The shading functions are low-order polynomials (auto chooses ptm), or with ``pca``
    three random functions of legendre-fourier order 3 (+ the constant), which PCA's
    extension spans and which every texel mixes: auto chooses PCA (``pca="hsh"``: of hsh
    order 3, and auto chooses PCA extended by hsh 3)."""
    gen = torch.Generator().manual_seed(seed)
    dirs = directions.fibonacci_hemisphere(lights)
    shade = torch.stack([dirs[:, 2], dirs[:, 0], dirs[:, 1], dirs[:, 2] ** 3], 1)[:, :rank]
    if pca:
        rank = 3
        if pca == "hsh":
            b = torch.from_numpy(design_matrix("hsh", 3, dirs.numpy()))
        else:
            b = torch.from_numpy(design_matrix("legendre-fourier", 3, dirs.numpy(), constant=True))
        shade = b @ torch.randn(b.shape[1], rank, generator=gen, dtype=torch.float64)
        shade = (shade - shade.min(0).values) / (shade.max(0).values - shade.min(0).values)
    albedo = torch.rand(h, w, 3, rank, generator=gen, dtype=torch.float64)
    if pca:
        v = 0.05 + 0.3 * torch.einsum("lk,hwck->lhwc", shade, albedo)
        v += 0.01 * torch.randn(lights, h, w, 3, generator=gen, dtype=torch.float64)
        return v.clamp(0, 1), dirs
    v = 0.15 + 0.2 * torch.einsum("lk,hwck->lhwc", shade, albedo)
    v += 0.02 * torch.randn(lights, h, w, 3, generator=gen, dtype=torch.float64)
    return v.clamp(0, 1), dirs


def _stack(tmp_path: Path, kind: str, lights: int = 24, h: int = 30, w: int = 26) -> Path:
    values, dirs = _values(lights, h, w)
    btf = BTF(values.float(), dirs)
    if kind == "btfd":
        return write_native(btf, tmp_path / "s.btfd")
    fmt, transfer = {"png8": ("png8", "srgb"), "png16": ("png16", "linear")}[kind]
    return write_stack(btf, tmp_path / kind, format=fmt, transfer=transfer, quiet=True)


# --------------------------------------------------------------------------- conventions


def test_linspace_is_torchs_float32_linspace():
    for h in range(1, 500, 7):
        for n in range(1, h + 1, 3):
            want = torch.linspace(0, h - 1, n).tolist()
            assert cv._linspace32(0.0, h - 1.0, n) == want, (h, n)


@pytest.mark.parametrize("kind", ["png8", "png16", "btfd"])
def test_the_numpy_engines_sample_is_the_torch_sample(tmp_path, kind):
    src = open_stack(_stack(tmp_path, kind))
    for texels in (40, 300, 10_000):
        want = auto._sample(src, texels)
        got = _linear_sample(src, _Planar(src), texels)
        assert got.dtype == np.float32
        np.testing.assert_array_equal(got.astype(np.float64), want)


def test_stored_bytes_divide_as_the_readers_table():
    from btfcompress.codec.numpy_engine import _stored_values

    class _Raw:
        raw = np.arange(256, dtype=np.uint8)[None, :]
        integer = exact = True

    table = (np.arange(256, dtype=np.float64) / 255.0).astype(np.float32)
    np.testing.assert_array_equal(_stored_values(_Raw, slice(None)), table[None, :])


def test_colour_and_transfer_are_the_torch_stages():
    from btfcompress.codec.stages import Colour, Transfer
    from btfcompress.core.color import color_matrix

    x = torch.rand(50, 3, dtype=torch.float64)
    for mode in ("ycbcr", "ycocg"):
        y = Colour(mode).forward(x)
        np.testing.assert_allclose(cv.color_forward(x.numpy(), mode), y.numpy(), atol=1e-15)
        back = Colour(mode).inverse(y * 1.3)
        np.testing.assert_allclose(cv.color_inverse(y.numpy() * 1.3, mode), back, atol=1e-12)
        np.testing.assert_allclose(cv.color_matrix(mode), color_matrix(mode), atol=1e-14)
    for name in ("srgb", "linear"):
        t = Transfer(name)
        np.testing.assert_allclose(cv.transfer_forward(x.numpy(), name), t.forward(x), atol=1e-15)
        np.testing.assert_allclose(cv.transfer_inverse(x.numpy(), name), t.inverse(x), atol=1e-15)


def test_pca_learn_and_extension_are_the_models():
    gen = torch.Generator().manual_seed(1)
    for t in (40, 400):  # the SVD path (T < 4 D) and the Gram path
        x = torch.rand(t, 30, generator=gen)
        mean, comps, _, _ = pca_fit(x, 5)
        m, c = cv.pca_learn(x.numpy(), 5)
        np.testing.assert_allclose(m, mean.numpy(), atol=1e-12)
        np.testing.assert_allclose(c, comps.numpy(), atol=1e-9)
    from btfcompress.models.pca import RBF_SIGMA
    from btfcompress.strategies.candidates import default_extension

    for n in range(1, 400):
        assert auto_extension(n)["order"] == cv.extension_order(n)
        assert auto_extension(n) == default_extension(n)
    assert PCAModel(channels=3, num_coeffs=2).extension_ridge == cv.EXTENSION_RIDGE
    assert RBF_SIGMA == cv.RBF_SIGMA


# --------------------------------------------------------------------------- the estimates


def test_analytic_loo_is_a_refit_without_each_light():
    """Every analytic candidate's CV error is the error of least-squares refits that
    leave each light out in turn (brute force, NumPy lstsq), luma and chroma prefixes
    included; the fitted-light error is the fit to every light."""
    values, dirs = _values(30, 6, 5)
    vals = values.reshape(30, -1, 3).numpy()
    d = dirs.numpy()
    fams = [("hsh", {}, [1, 2]), ("legendre-fourier", {"constant": True}, [1, 2])]
    cands, _ = cv.cross_validate_sample(
        vals, d, color_space="linear", bit_depth=32, quant="f32", families=fams, data_driven=[]
    )
    assert len(cands) == 5  # hsh 1, 2, 2 with ycbcr chroma 1; lf+const 1, 2 (rgb)
    for cand in cands:
        if cand.options.get("constant"):
            b = np.concatenate([np.ones((30, 1)), design_matrix(cand.basis, cand.order, d)], 1)
        else:
            b = design_matrix(cand.basis, cand.order, d)
        y = cv.color_forward(vals, cand.color)
        m = cv.color_matrix(cand.color)
        chroma = cand.chroma_coeffs or b.shape[1]
        sse = fit_sse = 0.0
        for i in range(31):  # light i left out; i = 30: every light fitted and scored
            at = list(range(30)) if i == 30 else [i]
            fit = at if i == 30 else [j for j in range(30) if j != i]
            pred = np.empty((len(at), y.shape[1], 3))
            for ch in range(3):
                cols = b.shape[1] if ch == 0 else chroma
                coef = np.linalg.lstsq(b[fit][:, :cols], y[fit][..., ch], rcond=None)[0]
                pred[..., ch] = b[at][:, :cols] @ coef
            err = float(np.square(pred @ m.T - vals[at]).sum())
            if i < 30:
                sse += err
            else:
                fit_sse = err
        count = vals.size
        assert cand.cv_psnr_db == pytest.approx(10 * np.log10(count / sse), abs=1e-4)
        assert cand.fit_psnr_db == pytest.approx(10 * np.log10(count / fit_sse), abs=1e-4)


def test_pca_loo_is_a_refit_without_each_light():
    """The PCA candidates: each light's latents refitted on the others, its mean and
    components from the extension's ridge fit to the others (brute force)."""
    from btfcompress.fit import FitOperator

    values, dirs = _values(26, 8, 8, rank=3)
    x = values.reshape(26, -1, 3).numpy()
    n, k = 26, 3
    model = build_light_model("pca", channels=3, coeffs=k)
    model.learn(dirs, torch.from_numpy(x).permute(1, 2, 0).float())
    mean, comps = cv.pca_learn(x.astype(np.float32).transpose(1, 2, 0).reshape(-1, 3 * n), k)
    np.testing.assert_allclose(comps, model.components[0, 0].numpy(), atol=1e-9)
    unit = model.light_dirs.numpy()
    err, _ = cv.pca_loo(mean, comps, unit, x, x, "linear", "linear", 32)
    mu, v = mean.reshape(3, n), comps.reshape(k, 3, n)
    for i in (0, 7, 25):
        keep = [j for j in range(n) if j != i]
        op = FitOperator(model._ext_basis, model.light_dirs[keep], ridge=model.extension_ridge)
        at_i = model._ext_basis.evaluate(model.light_dirs[i : i + 1])[0].numpy()
        m = op.matrix.numpy()
        mu_i = (mu[:, keep] @ m.T) @ at_i
        v_i = (v[:, :, keep] @ m.T) @ at_i
        a = v[:, :, keep].reshape(k, -1).T
        rhs = (x[keep] - mu[:, keep].T[:, None, :]).transpose(1, 2, 0).reshape(x.shape[1], -1)
        z = np.linalg.lstsq(a, rhs.T, rcond=None)[0].T
        want = float(np.square(mu_i + z @ v_i - x[i]).sum())
        assert err[i] == pytest.approx(want, rel=1e-8)


@pytest.mark.parametrize(
    "extension",
    [{"name": "hsh", "order": 3}, {"name": "hsh", "order": 5}, {"name": "rbf", "sigma": 0.4}],
)
def test_pca_loo_with_another_extension_is_a_refit_without_each_light(extension):
    """The extension is a parameter of the leave-one-out: with hsh (a ridge fit in another
    basis) or relight's rbf (interpolation), each light's prediction is that of the model
    rebuilt without the light (brute force: the torch model's own extension, refitted on
    the other lights), and it differs from the default extension's."""
    from btfcompress.fit import FitOperator
    from btfcompress.models.pca import RBFExtension

    values, dirs = _values(26, 8, 8, rank=3)
    x = values.reshape(26, -1, 3).numpy()
    n, k = 26, 3
    model = build_light_model("pca", channels=3, coeffs=k, options={"extension": extension})
    model.learn(dirs, torch.from_numpy(x).permute(1, 2, 0).float())
    mean, comps = model.mean[0, 0].numpy(), model.components[0, 0].numpy()
    unit = model.light_dirs.numpy()
    err, _ = cv.pca_loo(mean, comps, unit, x, x, "linear", "linear", 32, extension=extension)
    default, _ = cv.pca_loo(mean, comps, unit, x, x, "linear", "linear", 32)
    assert not np.allclose(err, default, rtol=1e-3)
    mu, v = mean.reshape(3, n), comps.reshape(k, 3, n)
    for i in (0, 7, 25):
        keep = [j for j in range(n) if j != i]
        if extension["name"] == "rbf":  # the values at the other lights, interpolated
            w = RBFExtension(model.light_dirs[keep], extension["sigma"])
            at_i = w.evaluate(model.light_dirs[i : i + 1])[0].numpy()
            mu_i, v_i = mu[:, keep] @ at_i, v[:, :, keep] @ at_i
        else:
            basis = model._ext_basis
            op = FitOperator(basis, model.light_dirs[keep], ridge=model.extension_ridge)
            at_i = basis.evaluate(model.light_dirs[i : i + 1])[0].numpy()
            mu_i = (mu[:, keep] @ op.matrix.numpy().T) @ at_i
            v_i = (v[:, :, keep] @ op.matrix.numpy().T) @ at_i
        a = v[:, :, keep].reshape(k, -1).T
        rhs = (x[keep] - mu[:, keep].T[:, None, :]).transpose(1, 2, 0).reshape(x.shape[1], -1)
        z = np.linalg.lstsq(a, rhs.T, rcond=None)[0].T
        want = float(np.square(mu_i + z @ v_i - x[i]).sum())
        assert err[i] == pytest.approx(want, rel=1e-8)


def test_each_pca_size_is_a_candidate_with_each_extension():
    """Every PCA size is scored with every extension of ``PCA_EXTENSIONS`` (one equal to
    the default counted once, as the default); the candidates of one size share their
    fitted estimate, and each one's CV estimate is :func:`cv.pca_loo`'s with its extension;
    ``reaching`` keeps one per fitted model."""
    from btfcompress.strategies.candidates import PCA_EXTENSIONS, default_extension

    values, dirs = _values(30, 8, 8, rank=3)
    vals = values.reshape(30, -1, 3).numpy()
    exts = [None, default_extension(30), {"name": "hsh", "order": 2}]
    cands, _ = cv.cross_validate_sample(
        vals, dirs.numpy(), color_space="linear", bit_depth=32, quant="f32", families=[],
        data_driven=[("pca", [2, 3])], extensions=exts,
    )  # fmt: skip
    assert [c.label() for c in cands] == [
        "pca k=2", "pca k=2 ext=hsh K=2", "pca k=3", "pca k=3 ext=hsh K=2"
    ]  # fmt: skip
    assert cands[0].fit_psnr_db == cands[1].fit_psnr_db != cands[2].fit_psnr_db
    assert cands[1].settings(EncodeSettings()).model_options == {"extension": exts[2]}
    mean, comps = cv.pca_learn(vals.astype(np.float32).transpose(1, 2, 0).reshape(-1, 90), 3)
    unit = dirs.numpy() / np.linalg.norm(dirs.numpy(), axis=1, keepdims=True)
    for cand in cands:
        ext = cand.options.get("extension")
        sse, _ = cv.pca_loo(mean, comps[: cand.num_coeffs], unit, vals, vals, "linear",
                            "linear", 32, extension=ext)  # fmt: skip
        assert cand.cv_psnr_db == pytest.approx(10 * np.log10(vals.size / sse.sum()), abs=1e-9)
    both = [c for c in cands if c.num_coeffs == 3]
    assert auto.reaching(both, 0.0) == [max(both, key=lambda c: c.cv_psnr_db)]
    assert len(PCA_EXTENSIONS) == len({repr(e) for e in PCA_EXTENSIONS}) and None in PCA_EXTENSIONS


# --------------------------------------------------------------------------- the engines


def test_a_file_with_another_extension_decodes_as_the_model_predicts(tmp_path):
    """A PCA file whose extension is hsh 3: the torch encoder's and the NumPy engine's
    (:func:`_pca_coded`, the default encode's PCA path) store the same model config, and
    both decode at unseen lights as the torch ``PCAModel`` with that extension predicts
    (not as the default extension does)."""
    from btfcompress.codec import encode
    from btfcompress.codec.container import ContainerReader
    from btfcompress.codec.numpy_engine import _pca_coded

    ext = {"name": "hsh", "order": 3}
    values, dirs = _values(40, 12, 10, pca=True)
    src = write_stack(BTF(values.float(), dirs), tmp_path / "s", format="png16", quiet=True)
    stack = open_stack(src)
    encode(stack, tmp_path / "t.btfc", basis="pca", coeffs=3, quant="f32",
           model_options={"extension": ext}, quiet=True)  # fmt: skip
    _pca_coded(stack, tmp_path / "n.btfc", _Planar(stack), 3, EncodeSettings(), 1, ext)
    config = {}
    for name in ("t.btfc", "n.btfc"):  # (the image-coded file reads light_dirs from its source)
        config[name] = dict(ContainerReader(tmp_path / name).meta["model"]["config"])
        config[name].pop("from_source", None)
    assert config["t.btfc"]["extension"] == ext and config["n.btfc"] == config["t.btfc"]
    x = stack.read().values  # (L, H, W, C) as the encoders read it
    texels = x.permute(1, 2, 3, 0).reshape(-1, 3, 40).double()
    unseen = directions.fibonacci_hemisphere(11) * torch.tensor([1.0, -1.0, 1.0])
    want = {}
    for name, options in (("hsh", {"extension": ext}), ("default", {})):
        model = build_light_model("pca", channels=3, coeffs=3, options=options)
        model.learn(stack.light_dirs, texels)
        pred = model.decode(model.encode(stack.light_dirs, texels), unseen, dtype=torch.float64)
        want[name] = pred.reshape(12, 10, 3, 11).permute(3, 0, 1, 2)
    gap = float((want["hsh"] - want["default"]).abs().max())
    assert gap > 0.02  # the extension matters at these lights
    for name, tol in (("t.btfc", 2e-3), ("n.btfc", 2e-2)):  # f32 planes; image-coded planes
        got = open_compressed(tmp_path / name).decode(unseen).values.double()
        assert float((got - want["hsh"]).abs().max()) < min(tol, gap / 2), name


def _decoded_close(a: Path, b: Path) -> None:
    """Two files decode to the same values within one 8-bit step, but for a few values
    where the image codec's own output moved (on item3: 319 of 34 million values, 100 of
    158,790 texels, at most 3.3 steps)."""
    da = open_compressed(a).decode().values.numpy()
    db = open_compressed(b).decode().values.numpy()
    diff = np.abs(da - db)
    assert float(np.mean(diff > 1 / 255)) <= 1e-4 and float(diff.max()) <= 4 / 255


def _spy_planes(monkeypatch) -> list:
    """Record the planes ``(P, H, W)`` each encode hands the coding stage, and the
    stage's ``(low, high)`` range per plane."""
    from btfcompress.codec import coded

    seen = []
    real = coded.encode_planes

    def spy(path, planes, parts, setup, **kw):
        tiles = [planes] if getattr(planes, "ndim", 0) == 3 else list(planes)
        seen.append(np.concatenate([np.asarray(t) for t in tiles], axis=1).astype(np.float64))
        return real(path, planes, parts, setup, **kw)

    monkeypatch.setattr(coded, "encode_planes", spy)
    return seen


def _choice(report: dict) -> tuple:
    a = report["auto"]
    return a["choice"]["label"], a["cv_psnr_db"], a["fit_psnr_estimate_db"]


@pytest.mark.slow
@pytest.mark.parametrize(
    ("pca", "kind", "basis"),
    [
        (True, "png8", "pca"),
        (False, "png8", "ptm"),
        (True, "btfd", None),
        (True, "png16", None),
        ("hsh", "png8", "pca"),
    ],
)
def test_both_engines_make_the_same_choice(tmp_path, pca, kind, basis):
    """The default encode in the NumPy engine and in the torch engine: the same choice and
    estimates, and files that decode to the same values within one code step (a PCA
    choice and an analytic one; 8-bit sRGB, 16-bit linear and float linear stacks)."""
    from btfcompress.compress import compress

    values, dirs = _values(40, 30, 26, pca=pca)
    btf = BTF(values.float(), dirs)
    if kind == "btfd":
        src = write_native(btf, tmp_path / "s.btfd")
    else:
        transfer = "srgb" if kind == "png8" else "linear"
        src = write_stack(btf, tmp_path / "s", format=kind, transfer=transfer, quiet=True)
    a = compress(src, tmp_path / "a.btfc", quiet=True)
    t = compress(src, tmp_path / "t.btfc", engine="torch", quiet=True)
    assert a["auto"]["search_engine"] == "numpy" and "search_engine" not in t["auto"]
    assert _choice(a)[0] == _choice(t)[0]
    assert basis is None or a["auto"]["choice"]["basis"] == basis
    if pca == "hsh":  # the extension is chosen too, and both files carry it
        ext = a["auto"]["choice"]["options"]["extension"]
        assert ext["name"] == "hsh" and t["auto"]["choice"]["options"]["extension"] == ext
        for name in ("a.btfc", "t.btfc"):
            assert open_compressed(tmp_path / name).model.extension == ext
    assert a["engine"] == "numpy" and t["engine"] == "torch"
    assert _choice(a)[1:] == pytest.approx(_choice(t)[1:], abs=1e-6)
    assert a["auto"]["rule"] == t["auto"]["rule"]  # one default coding rule (auto.default_coding)
    assert a["psnr_db"] == pytest.approx(t["psnr_db"], abs=0.02)
    _decoded_close(tmp_path / "a.btfc", tmp_path / "t.btfc")


@pytest.mark.slow
@pytest.mark.parametrize("name", ["loewenkopf_rti", "realrti/item3"])
def test_same_estimates_as_the_torch_search_on_real_captures(shared_data, name):
    src = open_stack(shared_data / name)
    want, _ = auto.cross_validate(src, quant=None, quiet=True)
    values = _linear_sample(src, _Planar(src), auto.SAMPLE_TEXELS)
    got, _ = cv.cross_validate_sample(
        values,
        src.light_dirs_array,
        color_space=src.color_space,
        bit_depth=src.bit_depth,
        quant=None,
        data_driven=auto.DATA_DRIVEN,
        quiet=True,
    )
    by = {c.label(): c for c in want}
    assert sorted(by) == sorted(c.label() for c in got)
    for c in got:
        assert c.cv_psnr_db == pytest.approx(by[c.label()].cv_psnr_db, abs=1e-9)
        assert c.fit_psnr_db == pytest.approx(by[c.label()].fit_psnr_db, abs=1e-9)
    assert auto.choose(got)[0].label() == auto.choose(want)[0].label()
    expected = {"loewenkopf_rti": "hsh K=5 ycbcr chroma=9", "realrti/item3": "pca k=9"}[name]
    assert auto.choose(got)[0].label() == expected


def _run(*argv: str) -> tuple[int, dict | None, str, list[str]]:
    """The CLI in a fresh process: exit code, JSON report, stderr, torch modules loaded."""
    script = (
        "import json, sys\n"
        "from btfcompress.cli import main\n"
        "rc = main(sys.argv[1:])\n"
        "print('@@' + json.dumps({'rc': rc, 'torch': sorted(m for m in sys.modules "
        "if m.split('.')[0] == 'torch')}))\n"
    )
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    proc = subprocess.run(
        [sys.executable, "-c", script, *argv], capture_output=True, text=True, env=env, timeout=900
    )
    lines = proc.stdout.splitlines()
    tail = json.loads(lines[-1][2:]) if lines and lines[-1].startswith("@@") else None
    report = json.loads(lines[0]) if len(lines) > 1 and lines[0].startswith("{") else None
    return (tail or {}).get("rc", proc.returncode), report, proc.stderr, (tail or {}).get("torch")


def test_the_default_encode_of_a_pca_choice_imports_no_torch(tmp_path):
    """A stack whose choice is PCA: the plain ``encode`` runs in the NumPy engine whole."""
    values, dirs = _values(40, 30, 26, pca=True)
    src = write_stack(BTF(values.float(), dirs), tmp_path / "s", format="png8", quiet=True)
    out = tmp_path / "o.btfc"
    code, report, err, loaded = _run("encode", str(src), "-o", str(out), "--json", "--quiet")
    assert code == 0, err
    assert report["auto"]["choice"]["basis"] == "pca", report["auto"]["choice"]
    assert report["engine"] == "numpy" and loaded == []
    assert open_compressed(out).decode().values.shape == (40, 30, 26, 3)


def _keys(x):
    """The nested key structure of a JSON value (values ignored)."""
    if isinstance(x, dict):
        return {k: _keys(v) for k, v in x.items()}
    return type(x).__name__


@pytest.mark.slow
@pytest.mark.parametrize(
    ("name", "label"),
    [("realrti/item3", "pca k=9"), ("loewenkopf_rti", "hsh K=5 ycbcr chroma=9")],
)
def test_default_file_is_the_torch_engines(shared_data, tmp_path, monkeypatch, name, label):
    """RealRTI item3 (auto chooses PCA 9) and loewenkopf (hsh 5, YCbCr, 9 chroma
    coefficients): the NumPy engine's default file against the torch engine's: the same
    header schema, model config and tensors (shapes), the same coding levels, PSNR within
    0.02 dB, the coded planes within one step of the 16-bit map, decoded values within one
    8-bit step (:func:`_decoded_close`)."""
    from btfcompress.codec.container import ContainerReader
    from btfcompress.compress import compress

    src = shared_data / name
    seen = _spy_planes(monkeypatch)
    a = compress(src, tmp_path / "a.btfc", quiet=True)
    t = compress(src, tmp_path / "t.btfc", engine="torch", quiet=True)
    # the planes both hand the coding stage: within one step of its 16-bit map
    pa, pt = seen
    step = (pt.max(axis=(1, 2)) - pt.min(axis=(1, 2))) / 65535
    assert float((np.abs(pa - pt).max(axis=(1, 2)) / step).max()) <= 1.0
    assert a["engine"] == "numpy" and t["engine"] == "torch"
    assert _choice(a)[0] == _choice(t)[0] == label
    assert _keys(a) == _keys({**t, "auto": {**t["auto"], "search_engine": "numpy"}})
    assert a["psnr_db"] == pytest.approx(t["psnr_db"], abs=0.02)
    assert a["coding"]["levels"] == t["coding"]["levels"]
    assert a["auto"]["rule"] == t["auto"]["rule"]  # coded against the CV estimate in both
    fitted = a["auto"]["coding_loss_fitted_db"], t["auto"]["coding_loss_fitted_db"]
    assert fitted[0] == pytest.approx(fitted[1], abs=0.01)
    ra, rt = ContainerReader(tmp_path / "a.btfc"), ContainerReader(tmp_path / "t.btfc")
    assert _keys(ra.meta) == _keys(rt.meta) and ra.meta["model"] == rt.meta["model"]
    assert sorted(ra.tensors) == sorted(rt.tensors)
    for name in ra.tensors:  # the tiles' codestreams: their lengths may differ by a byte
        if not name.startswith("tile/"):
            assert ra.tensors[name]["shape"] == rt.tensors[name]["shape"], name
    _decoded_close(tmp_path / "a.btfc", tmp_path / "t.btfc")
