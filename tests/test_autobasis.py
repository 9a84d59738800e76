"""--basis auto: nested-QR cross-validation against plain per-fold fits, choices, targets."""

from __future__ import annotations

import contextlib
import io
import json

import pytest
import torch

from btfcompress import codec, get_basis
from btfcompress.cli import main as cli_main
from btfcompress.core import metrics, protocol
from btfcompress.core.directions import fibonacci_hemisphere
from btfcompress.infra.errors import BtfError
from btfcompress.io import write_native
from btfcompress.settings import EncodeSettings
from btfcompress.simulate.ensemble import vgroove_btf
from btfcompress.strategies import auto as autobasis
from btfcompress.strategies import cv


@pytest.fixture(scope="module")
def grooves():
    btf = vgroove_btf(fibonacci_hemisphere(90), grooves=10, points=10, seed=4)
    # three channels with different albedo, so colour candidates exist
    btf.values = (btf.values * torch.tensor([0.9, 0.6, 0.3])).contiguous()
    return btf


def _plain_cv(btf, basis, order, options, chroma=None, color="rgb"):
    """Per-fold least squares with the library's own fit, RGB or YCbCr, clipped like decoding."""
    from btfcompress.lighting.relight import color_matrix

    fn = get_basis(basis, order=order, **options)
    m = color_matrix(color)
    y_all = btf.values.to(torch.float64) @ torch.linalg.inv(m).T  # decorrelated
    sse, n = 0.0, 0
    for fit_idx, held_idx in protocol.stratified_folds(btf.light_dirs, 5):
        a = fn.evaluate(btf.light_dirs[fit_idx])
        b = fn.evaluate(btf.light_dirs[held_idx])
        pred = torch.empty(len(held_idx), *y_all.shape[1:], dtype=torch.float64)
        for c in range(3):
            k = fn.num_coeffs if (chroma is None or c == 0) else chroma
            y = y_all[fit_idx][..., c].reshape(len(fit_idx), -1)
            coef = torch.linalg.lstsq(a[:, :k], y).solution
            pred[..., c] = (b[:, :k] @ coef).reshape(len(held_idx), *y_all.shape[1:3])
        rgb = pred @ m.T
        sse += float((rgb - btf.values[held_idx].to(torch.float64)).square().sum())
        n += rgb.numel()
    return metrics.psnr_from_mse(sse / n)


@pytest.mark.slow
def test_nested_qr_matches_plain_fits(grooves):
    cands, info = autobasis.cross_validate(
        grooves, quant="f32", texels=10_000, method="kfold", data_driven=[]
    )
    assert info["texels"] == 100 and info["folds"] == 5 and info["method"] == "kfold"
    by = {c.label(): c for c in cands}
    checks = [
        ("legendre-fourier K=2", ("legendre-fourier", 2, {}, None, "rgb")),
        ("legendre-fourier K=3 +const", ("legendre-fourier", 3, {"constant": True}, None, "rgb")),
        ("hsh K=3", ("hsh", 3, {}, None, "rgb")),
        ("ptm K=2", ("ptm", 2, {}, None, "rgb")),
        ("hsh K=3 ycbcr chroma=4", ("hsh", 3, {}, 4, "ycbcr")),
    ]
    for label, (basis, order, opts, chroma, color) in checks:
        want = _plain_cv(grooves, basis, order, opts, chroma, color)
        assert by[label].cv_psnr_db == pytest.approx(want, abs=1e-3), label
        assert by[label].quant_mse == 0.0


def _brute_loo(btf, basis, order, options, chroma=None, color="rgb"):
    """Leave-one-out by refitting: numpy lstsq on every light but one, predict that one."""
    import numpy as np

    from btfcompress.lighting.relight import color_matrix

    fn = get_basis(basis, order=order, **options)
    a_all = fn.evaluate(btf.light_dirs).numpy()
    if basis == "legendre-fourier" and options.get("constant"):  # constant first, as auto's
        a_all = np.concatenate([a_all[:, -1:], a_all[:, :-1]], 1)
    m = color_matrix(color).numpy()
    y_all = btf.values.to(torch.float64).numpy() @ np.linalg.inv(m).T
    n = y_all.shape[0]
    err = np.zeros(n)
    for i in range(n):
        keep = [j for j in range(n) if j != i]
        pred = np.empty(y_all.shape[1:])
        for c in range(3):
            k = fn.num_coeffs if (chroma is None or c == 0) else chroma
            y = y_all[keep][..., c].reshape(n - 1, -1)
            coef = np.linalg.lstsq(a_all[keep][:, :k], y, rcond=None)[0]
            pred[..., c] = (a_all[i, :k] @ coef).reshape(y_all.shape[1:3])
        rgb = pred @ m.T
        err[i] = ((rgb - btf.values[i].double().numpy()) ** 2).sum()
    return err


@pytest.mark.slow
def test_loo_matches_brute_force_refits(grooves):
    """The closed form y_i - e_i / (1 - h_ii) equals a refit without light i, per fold group."""
    cands, info = autobasis.cross_validate(grooves, quant="f32", texels=10_000, data_driven=[])
    assert info["method"] == "loo"
    by = {c.label(): c for c in cands}
    folds = protocol.stratified_folds(grooves.light_dirs, 5)
    per_light = grooves.values[0].numel()
    checks = [
        ("legendre-fourier K=3", ("legendre-fourier", 3, {}, None, "rgb")),
        ("legendre-fourier K=4 +const", ("legendre-fourier", 4, {"constant": True}, None, "rgb")),
        ("hsh K=4", ("hsh", 4, {}, None, "rgb")),
        ("ptm K=2", ("ptm", 2, {}, None, "rgb")),
        ("hsh K=3 ycbcr chroma=4", ("hsh", 3, {}, 4, "ycbcr")),
    ]
    for label, (basis, order, opts, chroma, color) in checks:
        err = _brute_loo(grooves, basis, order, opts, chroma, color)
        want = metrics.psnr_from_mse(err.sum() / (len(err) * per_light))
        assert by[label].cv_psnr_db == pytest.approx(want, abs=1e-4), label
        fold_db = [metrics.psnr_from_mse(err[h].sum() / (len(h) * per_light)) for _, h in folds]
        assert by[label].cv_fold_psnr_db == pytest.approx(fold_db, abs=1e-4), label


def test_loo_undefined_where_a_light_has_full_leverage():
    """With as many lights as coefficients, removing one leaves the fit underdetermined."""
    dirs = fibonacci_hemisphere(10)
    btf = vgroove_btf(dirs, grooves=2, points=4, seed=1)
    fams = [("legendre-fourier", {}, [1, 2])]  # 4 and 9 coefficients on 10 lights
    cands, _ = autobasis.cross_validate(btf, families=fams, colors=[("rgb", None)], data_driven=[])
    assert [c.order for c in cands] == [1, 2]
    fams = [("legendre-fourier", {"constant": True}, [1, 2])]  # 5 and 10: K=2 is exact
    cands, _ = autobasis.cross_validate(btf, families=fams, colors=[("rgb", None)], data_driven=[])
    assert [c.order for c in cands] == [1]


@pytest.mark.slow
def test_choose_rules(grooves):
    cands, _ = autobasis.cross_validate(grooves)
    chosen, runner = autobasis.choose(cands)
    best = max(c.cv_psnr_db for c in cands)
    assert chosen.cv_psnr_db >= best - autobasis.KNEE_DB
    assert all(
        c.num_coeffs >= chosen.num_coeffs for c in cands if c.cv_psnr_db >= best - autobasis.KNEE_DB
    )
    assert runner is not None and runner is not chosen
    pool = autobasis.eligible(cands)
    assert pool and all(c.cv_psnr_db >= best - autobasis.TARGET_MARGIN_DB for c in pool)
    target = sorted(c.fit_psnr_db for c in pool)[len(pool) // 2]
    pick, _ = autobasis.choose(cands, target_psnr=target)
    assert pick in pool and pick.fit_psnr_db > target
    assert all(c.num_coeffs >= pick.num_coeffs for c in pool if c.fit_psnr_db > target)
    with pytest.raises(BtfError, match="impossible"):
        autobasis.choose(cands, target_psnr=99.0, cv=True)


def _cand(label_order, coeffs, cv, fit):
    c = autobasis.Candidate("hsh", label_order, {}, "rgb", None, coeffs)
    c.cv_psnr_db, c.fit_psnr_db = cv, fit
    return c


def test_a_target_is_never_met_by_a_model_that_predicts_unseen_lights_worse():
    """The overfitting candidate (fitted 45 dB, CV 14 dB) reaches the target on the fitted
    lights, but only models within the margin of the best CV estimate may meet it."""
    good = _cand(2, 9, 30.0, 33.0)
    better = _cand(3, 16, 30.2, 36.5)
    overfit = _cand(5, 36, 14.0, 45.0)
    cands = [good, better, overfit]
    assert autobasis.reaching(cands, 35.0) == [better]
    with pytest.raises(BtfError, match=r"target_psnr 40: impossible; .* 36.50 dB \(hsh K=3\)"):
        autobasis.reaching(cands, 40.0)
    assert autobasis.reaching(cands, 30.1, cv=True) == [better]
    assert autobasis.frontier(cands) == [better, good]


@pytest.mark.slow
def test_encode_auto_targets_and_budget(grooves, tmp_path):
    rep = autobasis.encode_auto(grooves, tmp_path / "a.btfc", quant=None)
    a = rep["auto"]
    assert a["choice"]["label"] and a["runner_up"]["label"] != a["choice"]["label"]
    assert codec.open_compressed(tmp_path / "a.btfc").num_latents == a["choice"]["num_coeffs"]
    assert rep["encode_seconds"] >= a["search_seconds"] > 0
    target = rep["psnr_db"] + 1.0
    rep_t = autobasis.encode_auto(grooves, tmp_path / "t.btfc", quant=None, target_psnr=target)
    assert rep_t["psnr_db"] >= target
    # budgets: spent (>= 95 %, or the note says why) and monotone in the CV estimate
    estimates = []
    for budget in (rep["bytes"] // 2, rep["bytes"], 2 * rep["bytes"]):
        rep_m = autobasis.encode_auto(grooves, tmp_path / "m.btfc", quant=None, max_bytes=budget)
        m = rep_m["auto"]
        assert rep_m["bytes"] <= budget and (tmp_path / "m.btfc").stat().st_size == rep_m["bytes"]
        assert m["budget_used"] == rep_m["bytes"] / budget
        assert m["budget_used"] >= 0.95 or m["budget_note"]
        estimates.append(m["file_cv_estimate_db"])
        (tmp_path / "m.btfc").unlink()
    assert estimates == sorted(estimates)
    with pytest.raises(BtfError, match="max_bytes 10: impossible"):
        autobasis.encode_auto(grooves, tmp_path / "x.btfc", quant=None, max_bytes=10)
    with pytest.raises(BtfError, match="target_psnr 99: impossible"):
        autobasis.encode_auto(grooves, tmp_path / "x.btfc", quant=None, target_psnr=99.0)
    assert not (tmp_path / "x.btfc").exists()


@pytest.mark.slow
def test_cli_default_is_auto(grooves, tmp_path):
    src = tmp_path / "g.btfd"
    write_native(grooves, src)
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        code = cli_main(["encode", str(src), "-o", str(tmp_path / "a.btfc"), "--json"])
    assert code == 0, err.getvalue()
    rep = json.loads(out.getvalue())
    assert rep["auto"]["cv_psnr_db"] is not None and rep["auto"]["candidates"] > 10
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        code = cli_main(
            [
                "encode",
                str(src),
                "-o",
                str(tmp_path / "b.btfc"),
                "--basis",
                "hsh",
                "--order",
                "2",
                "--cv",
                "--target-psnr",
                "30",
            ]
        )
    assert code == 2 and "only with --basis auto" in err.getvalue()


@pytest.mark.slow
def test_pca_candidates_scored_by_real_encodes(grooves, tmp_path):
    """The PCA candidate's CV figure is a per-fold encode + decode of the texel sample."""
    cands, _ = autobasis.cross_validate(
        grooves,
        quant="f32",
        texels=10_000,
        families=[],
        data_driven=[("pca", [4])],
        method="kfold",
    )
    (pca,) = cands
    assert pca.label() == "pca k=4" and pca.settings(EncodeSettings()).coeffs == 4
    sse, n = 0.0, 0
    for fit_idx, held_idx in protocol.stratified_folds(grooves.light_dirs, 5):
        path = tmp_path / "p.btfc"
        path.unlink(missing_ok=True)
        codec.encode(
            grooves.select_lights(fit_idx), path, basis="pca", coeffs=4, quant="f32", quiet=True
        )
        dec = codec.open_compressed(path).decode(grooves.light_dirs[held_idx]).values
        sse += float((dec.double() - grooves.values[held_idx].double()).square().sum())
        n += dec.numel()
    assert pca.cv_psnr_db == pytest.approx(metrics.psnr_from_mse(sse / n), abs=1e-3)


@pytest.mark.slow
def test_report_has_the_auto_choice_table(tmp_path):
    """A small eval.report run carries 'what auto chose' with one row per dataset."""
    import math

    from eval import auto_check, report

    btf = vgroove_btf(fibonacci_hemisphere(45), grooves=6, points=6, seed=2)
    btf.values = (btf.values * torch.tensor([0.9, 0.6, 0.3])).contiguous()
    write_native(btf, tmp_path / "g.btfd")
    spec = {
        "datasets": [{"name": "g", "path": str(tmp_path / "g.btfd")}],
        "configs": [{"basis": "hsh", "orders": [2]}],
        "repeats": 1,
        "ssim_max_lights": None,
    }
    (tmp_path / "sweep.json").write_text(json.dumps(spec))
    code = report.main(
        ["--sweep", str(tmp_path / "sweep.json"), "-o", str(tmp_path / "r"), "--no-stability"]
        + ["--quiet"]
    )
    assert code == 0
    md = (tmp_path / "r" / "summary.md").read_text()
    assert "What auto chose, and what the best fixed choice would have scored" in md
    (res,) = json.loads((tmp_path / "r" / "auto.json").read_text())
    row = auto_check.choice_row(res)
    assert row["dataset"] == "g" and len(res["auto"]["choices"]) == 5
    fixed = [e["fixed_heldout_db"] for e in res["equal_bytes"] if "fixed_heldout_db" in e]
    assert row["best_fixed_heldout_db"] == max(fixed)
    assert math.isclose(
        row["auto_minus_best_fixed_db"], row["auto_heldout_psnr_db"] - max(fixed), abs_tol=1e-12
    )
    lines = md.splitlines()
    at = lines.index("## What auto chose, and what the best fixed choice would have scored")
    line = next(ln for ln in lines[at:] if ln.startswith("| g |"))
    assert row["best_fixed"] in line and f"{row['auto_heldout_psnr_db']:.2f}" in line


@pytest.mark.slow
def test_pca_loo_matches_refits_with_the_components_held(grooves):
    """PCA leave-one-out: latents refitted on the other lights, the extension refitted too;
    a smaller size is the prefix of one learned PCA."""
    from btfcompress.fit import FitOperator
    from btfcompress.models import build_light_model

    n, k = grooves.num_lights, 5
    x = grooves.values.reshape(n, -1, 3).double()  # linear capture: the fitting domain
    model = build_light_model("pca", channels=3, coeffs=k)
    model.learn(grooves.light_dirs, x.permute(1, 2, 0).float())
    cs, bd = grooves.color_space, 32

    def loo(m, size):  # the NumPy leave-one-out of the model's first ``size`` components
        mean, comps = m.mean[0, 0].numpy(), m.components[0, 0, :size].numpy()
        got = cv.pca_loo(mean, comps, m.light_dirs.numpy(), x.numpy(), x.numpy(), "linear", cs, bd)
        return torch.from_numpy(got[0]), got[1]

    err, fit_mse = loo(model, k)
    mu = model.mean[0, 0].reshape(3, n)
    v = model.components[0, 0].reshape(k, 3, n)
    z_all = torch.einsum("ltc,kcl->tk", x - mu.T[:, None, :], v)
    want = torch.empty(n, dtype=torch.float64)
    for i in range(n):
        keep = [j for j in range(n) if j != i]
        op = FitOperator(model._ext_basis, model.light_dirs[keep], ridge=model.extension_ridge)
        at_i = model._ext_basis.evaluate(model.light_dirs[i : i + 1])[0]  # (Kb,)
        mu_i = (mu[:, keep] @ op.matrix.T) @ at_i  # (C,)
        v_i = (v[:, :, keep] @ op.matrix.T) @ at_i  # (k, C)
        a = v[:, :, keep].reshape(k, -1).T  # (3 (L-1), k), channel-major
        rhs = (x[keep] - mu[:, keep].T[:, None, :]).permute(1, 2, 0).reshape(x.shape[1], -1)
        z = torch.linalg.lstsq(a, rhs.T).solution.T  # (T, k)
        pred = mu_i + z @ v_i
        want[i] = (pred - x[i]).square().sum()
    assert torch.allclose(err, want, rtol=1e-6, atol=1e-10)
    full = mu.T[:, None, :] + torch.einsum("tk,kcl->ltc", z_all, v)
    assert fit_mse == pytest.approx(float((full - x).square().mean()), rel=1e-9)
    # the prefix of the k = 5 PCA is the k = 3 PCA learned on its own
    small = build_light_model("pca", channels=3, coeffs=3)
    small.learn(grooves.light_dirs, x.permute(1, 2, 0).float())
    e3, f3 = loo(small, 3)
    p3, pf3 = loo(model, 3)
    assert torch.allclose(e3, p3, rtol=1e-6, atol=1e-10) and f3 == pytest.approx(pf3, rel=1e-6)


def test_pca_loo_refuses_a_flat_stack_instead_of_crashing(tmp_path):
    """An all-black or all-grey stack (no variance: a light alone fixes a latent) is encoded
    by auto without a traceback (issue [safe] 11)."""
    from btfcompress.core.btf import BTF

    d = fibonacci_hemisphere(20)
    for value in (0.0, 0.5):
        btf = BTF(torch.full((20, 8, 8, 3), value), d, color_space="srgb", bit_depth=8)
        rep = autobasis.encode_auto(btf, tmp_path / f"{value}.btfc", quant=None, quiet=True)
        dec = codec.open_compressed(tmp_path / f"{value}.btfc").decode().values
        assert float((dec - value).abs().max()) < 1e-3, rep["auto"]["choice"]["label"]


def test_loo_ranks_a_known_truth_first():
    """Data from hsh order 2 plus noise: LOO peaks at order 2, falls on either side, and
    predicts the error at lights never seen (fresh directions of the same model)."""
    from btfcompress.core.btf import BTF

    gen = torch.Generator().manual_seed(3)
    dirs = fibonacci_hemisphere(70)
    fresh = fibonacci_hemisphere(301)[::7]  # other directions, spread over the dome
    truth = get_basis("hsh", order=2)
    coef = torch.randn(truth.num_coeffs, 30 * 30, 1, dtype=torch.float64, generator=gen) * 0.2
    sigma = 0.01

    def stack(d):
        clean = torch.einsum("lk,ktc->ltc", truth.evaluate(d), coef)
        return clean + sigma * torch.randn(clean.shape, dtype=torch.float64, generator=gen)

    btf = BTF(stack(dirs).reshape(70, 30, 30, 1).float(), dirs, color_space="linear", bit_depth=32)
    fams = [("hsh", {}, [1, 2, 3, 4])]
    cands, _ = autobasis.cross_validate(
        btf, families=fams, data_driven=[], quant="f32", texels=900, colors=[("rgb", None)]
    )
    by = {c.order: c.cv_psnr_db for c in cands}
    assert by[1] < by[2] - 3.0 and by[2] > by[3] > by[4]
    chosen, _ = autobasis.choose(cands)
    assert chosen.order == 2
    # the estimate against the error at fresh lights of a fit on every light
    fn = get_basis("hsh", order=2)
    y = btf.values.reshape(70, -1).double()
    c2 = torch.linalg.lstsq(fn.evaluate(dirs), y).solution
    new = stack(fresh).reshape(len(fresh), -1)
    held = metrics.psnr_from_mse(float((fn.evaluate(fresh) @ c2 - new).square().mean()))
    assert by[2] == pytest.approx(held, abs=0.15)
