"""auto's operating rules: the default codes against the CV estimate, a target keeps the
file's CV estimate within the margin, budgets are monotone; eval.rate_targets' measures."""

from __future__ import annotations

import math

import pytest
import torch

from btfcompress import codec, get_basis
from btfcompress.core.btf import BTF
from btfcompress.core.directions import fibonacci_hemisphere
from btfcompress.core.protocol import psnr_from_mse
from btfcompress.settings import EncodeSettings
from btfcompress.strategies import auto as autobasis

FAMILIES = [("hsh", {}, [1, 2, 3, 4])]
COLORS = [("rgb", None)]


@pytest.fixture(scope="module")
def known():
    """hsh order 2 plus noise at 30 lights: the model is known, and it fits the captured
    lights visibly better than it predicts unseen ones (9 of 30 degrees of freedom)."""
    gen = torch.Generator().manual_seed(5)
    dirs = fibonacci_hemisphere(30)
    fn = get_basis("hsh", order=2)
    coef = torch.randn(fn.num_coeffs, 24 * 24, 3, dtype=torch.float64, generator=gen) * 0.15
    clean = torch.einsum("lk,ktc->ltc", fn.evaluate(dirs), coef) + 0.5
    noisy = clean + 0.02 * torch.randn(clean.shape, dtype=torch.float64, generator=gen)
    return BTF(noisy.reshape(30, 24, 24, 3).float(), dirs, color_space="linear", bit_depth=32)


def _scored(btf):
    return autobasis.cross_validate(
        btf, families=FAMILIES, colors=COLORS, data_driven=[], quant=None, quiet=True
    )


@pytest.mark.parametrize(("fit", "cv"), [(40.0, 30.0), (33.0, 32.0), (30.0, 30.0)])
@pytest.mark.parametrize("loss", [0.1, 0.2, 0.5])
def test_coding_loss_for_costs_exactly_that_on_the_cv_estimate(fit, cv, loss):
    c = autobasis.Candidate("hsh", 2, {}, "rgb", None, 27, cv_psnr_db=cv, fit_psnr_db=fit)
    fitted = autobasis.coding_loss_for(c, loss)
    noise = 10 ** (-fit / 10) * (10 ** (fitted / 10) - 1)  # what the encoder then allows
    assert psnr_from_mse(10 ** (-cv / 10) + noise) == pytest.approx(cv - loss, abs=1e-9)
    assert fitted >= loss - 1e-12  # a model never predicts unseen lights better than it fits


def test_coding_room_is_where_the_file_reaches_a_cv_goal():
    """The file's CV estimate (:func:`file_cv_mse`) with ``coding_room`` of coding MSE is
    the goal, whatever the fitted error (the encoder measures that on the whole image)."""
    c = autobasis.Candidate("hsh", 2, {}, "rgb", None, 27, cv_psnr_db=30.0, fit_psnr_db=36.0)
    room = autobasis.coding_room(c, 29.5)
    for unq in (33.0, 36.0):  # the whole image's unquantised PSNR, below or at the sample's
        report = {"psnr_unquantised_db": unq, "psnr_db": psnr_from_mse(10 ** (-unq / 10) + room)}
        assert psnr_from_mse(autobasis.file_cv_mse(c, report)) == pytest.approx(29.5, abs=1e-9)
    assert autobasis.coding_room(c, 30.0) == 0.0
    assert autobasis.coding_room(c, 30.5) is None  # the model alone is below the goal


def test_the_default_codes_against_the_cv_estimate(known, tmp_path):
    """The known order is chosen; its coding costs ``coding_loss`` (0.2 dB) on the CV
    estimate, so more than 0.2 dB on the fitted lights, and the file is smaller than one
    coded at 0.2 dB on the fitted lights (the old rule)."""
    scored = _scored(known)
    rep = autobasis.encode_auto(known, tmp_path / "d.btfc", quant=None, scored=scored, quiet=True)
    a = rep["auto"]
    assert a["choice"]["label"] == "hsh K=2"
    chosen = next(c for c in scored[0] if c.label() == "hsh K=2")
    expected = autobasis.coding_loss_for(chosen, 0.2)
    assert expected > 0.3 and "0.2 dB of its CV estimate" in a["rule"]
    assert 0.1 < a["coding_loss_cv_db"] <= 0.2 + 0.03
    assert a["coding_loss_fitted_db"] > 0.25 and a["coding_loss_fitted_db"] <= expected + 0.05
    old = codec.encode(known, tmp_path / "o.btfc", basis="hsh", order=2, quiet=True)
    assert old["coding_loss_db"] <= 0.2 + 0.02 and rep["bytes"] < old["bytes"]
    # the user's coding_loss is on the CV estimate too
    rep1 = autobasis.encode_auto(
        known, tmp_path / "d1.btfc", quant=None, scored=scored, coding_loss=0.5, quiet=True
    )
    assert rep1["auto"]["coding_loss_cv_db"] <= 0.5 + 0.05 and rep1["bytes"] < rep["bytes"]


def test_a_low_target_keeps_the_file_within_the_margin_of_the_best_cv(known, tmp_path):
    """Asked for far less than the model fits, the coding may not take the file's CV
    estimate below the best model's minus TARGET_MARGIN_DB: the target is exceeded."""
    scored = _scored(known)
    best = max(c.cv_psnr_db for c in scored[0])
    target = best - 6.0
    rep = autobasis.encode_auto(
        known, tmp_path / "t.btfc", quant=None, scored=scored, target_psnr=target, quiet=True
    )
    a = rep["auto"]
    assert rep["psnr_db"] >= target
    assert a["file_cv_estimate_db"] >= best - autobasis.TARGET_MARGIN_DB - 0.05
    # the same target with --cv: met on the CV estimate, same floor
    rep_cv = autobasis.encode_auto(
        known, tmp_path / "c.btfc", quant=None, scored=scored, target_psnr=target, cv=True
    )
    assert rep_cv["auto"]["file_cv_estimate_db"] >= best - autobasis.TARGET_MARGIN_DB - 0.05


def test_budgets_are_monotone_and_spent(known, tmp_path):
    scored = _scored(known)
    default = autobasis.encode_auto(known, tmp_path / "d.btfc", quant=None, scored=scored)
    estimates = []
    for frac in (0.5, 1.0, 2.0):
        budget = int(default["bytes"] * frac)
        rep = autobasis.encode_auto(
            known, tmp_path / f"m{frac}.btfc", quant=None, scored=scored, max_bytes=budget
        )
        assert rep["bytes"] <= budget
        assert rep["auto"]["budget_used"] >= 0.9 or rep["auto"]["budget_note"]
        estimates.append(rep["auto"]["file_cv_estimate_db"])
        if budget >= default["bytes"]:  # the default's model is among the trials
            tried = {t["label"] for t in rep["auto"]["tried"]}
            assert default["auto"]["choice"]["label"] in tried
            # at B = the default's bytes the allocation lands within a level of its file
            assert estimates[-1] >= default["auto"]["file_cv_estimate_db"] - 0.05
    assert estimates == sorted(estimates)
    assert estimates[-1] >= default["auto"]["file_cv_estimate_db"] - 1e-9


def _row(what, bytes_, fitted, withheld, **kw):
    return {"capture": "c", "what": what, "bytes": bytes_, "fitted_db": fitted,
            "withheld_db": withheld, **kw}  # fmt: skip


def test_rate_targets_measures():
    from eval.rate_targets import measures

    rows = [
        _row("relight rbf 9", 1000, 30.0, 25.0),
        _row("default", 900, 33.0, 25.6),
        _row("max-bytes 1.5D", 1350, 33.5, 25.55, budget=1400),
        _row("max-bytes 0.5D", 440, 31.0, 24.0, budget=450),  # below the default: not judged
        _row("target", 800, 33.1, 25.2, target=33.0),
        _row("pca 9 target", 700, 33.0, 24.0, target=33.0),
        _row("pca 12 target", 500, 32.9, 24.0, target=33.0),  # misses T: not counted
    ]
    (m,) = measures(rows)
    assert m["default"] and math.isclose(m["default_vs_relight_db"], 0.6)
    assert m["max_bytes"] and math.isclose(m["budget_used_min"], 1350 / 1400)
    assert m["target_met"] and math.isclose(m["pca_ratio"], 800 / 700) and m["target"]
    rows[1] = _row("default", 1001, 33.0, 25.6)  # one byte above relight's
    rows[4] = _row("target", 900, 33.1, 25.2, target=33.0)  # 1.29 x the PCA file
    (m,) = measures(rows)
    assert not m["default"] and not m["target"] and m["target_met"]
    rows[4] = {"capture": "c", "what": "target", "folds": 1, "error": "target_psnr 33: impossible"}
    (m,) = measures(rows)
    assert m["target_met"] is False and m["target"] is False and "impossible" in m["target_error"]


def test_rate_targets_measures_pooled_folds():
    """Rows pooled over several folds hold one budget per fold: the mean one is judged."""
    from eval.rate_targets import measures

    rows = [
        _row("relight rbf 9", 1000, 30.0, 25.0),
        _row("default", 900, 33.0, 25.6),
        _row("max-bytes 1B", 950, 33.5, 25.7, budget=[990, 1010]),
    ]
    (m,) = measures(rows)
    assert m["max_bytes"] and math.isclose(m["budget_used_min"], 950 / 1000)
    rows[2] = _row("max-bytes 1B", 850, 33.5, 25.7, budget=[800, 880])  # below the default
    (m,) = measures(rows)
    assert "budget_used_min" not in m


@pytest.fixture(scope="module")
def clean_sample():
    """hsh order 2 plus noise at 30 lights, 32 x 32, the noise larger (0.03 against 0.02)
    off the 8 x 8 texels of the cross-validation's sample (``texels=64``): the sample's
    fitted PSNR overstates the whole image's unquantised one by about 3 dB, as the
    2,048-texel sample did on DiLiGenT cat (docs/auto.md)."""
    from btfcompress.strategies.cv import sample_layout

    gen = torch.Generator().manual_seed(11)
    dirs = fibonacci_hemisphere(30)
    fn = get_basis("hsh", order=2)
    coef = torch.randn(fn.num_coeffs, 32 * 32, 3, dtype=torch.float64, generator=gen) * 0.15
    clean = torch.einsum("lk,ktc->ltc", fn.evaluate(dirs), coef).reshape(30, 32, 32, 3) + 0.5
    rows, step = sample_layout(32, 32, 64)
    sigma = torch.full((32, 32), 0.03, dtype=torch.float64)
    sigma[torch.tensor(rows)[:, None], torch.arange(0, 32, step)[None, :]] = 0.02
    noise = torch.randn(clean.shape, dtype=torch.float64, generator=gen) * sigma[..., None]
    return BTF((clean + noise).float(), dirs, color_space="linear", bit_depth=32)


@pytest.mark.parametrize("cv", [False, True])
def test_a_target_is_met_where_the_sample_overstates_the_fitted_psnr(clean_sample, tmp_path, cv):
    """The floor's coding room is a cap on the coding MSE, met against the whole image's
    unquantised error: a target the whole model reaches is met, though the fitted-light
    goal the sample's estimate gives for the floor is above what the model reaches (the
    old rule refused every trial as unreachable)."""
    cands, info = autobasis.cross_validate(
        clean_sample, texels=64, families=FAMILIES, colors=COLORS, data_driven=[], quant=None,
        quiet=True,
    )  # fmt: skip
    best = max(c.cv_psnr_db for c in cands)
    floor = best - autobasis.TARGET_MARGIN_DB
    chosen = next(c for c in cands if c.label() == "hsh K=2")
    fixed = codec.encode(clean_sample, tmp_path / "f.btfc", chosen.settings(
        EncodeSettings(quant="f32")), quiet=True)  # fmt: skip
    whole = fixed["psnr_unquantised_db"]
    room = 10 ** (-floor / 10) - 10 ** (-chosen.cv_psnr_db / 10)
    old_goal = psnr_from_mse(10 ** (-chosen.fit_psnr_db / 10) + room)  # the sample's
    assert chosen.fit_psnr_db > whole + 2.0 and old_goal > whole + 0.5  # the case above
    target = round(best - 0.3, 2) if cv else round(whole - 1.0, 2)
    rep = autobasis.encode_auto(
        clean_sample, tmp_path / "t.btfc", quant=None, scored=(cands, info),
        target_psnr=target, cv=cv, quiet=True,
    )  # fmt: skip
    a = rep["auto"]
    assert a["choice"]["label"] == "hsh K=2"
    assert a["file_cv_estimate_db"] >= floor - 1e-6
    if cv:
        assert a["file_cv_estimate_db"] >= target
    else:
        assert target <= rep["psnr_db"] <= rep["psnr_unquantised_db"]
    # the coding took the room the floor left, no more: its MSE is the room (within the
    # allocation's last level), measured on the file, against the whole image's model
    coding = 10 ** (-rep["psnr_db"] / 10) - 10 ** (-rep["psnr_unquantised_db"] / 10)
    assert 0 < coding <= room * 1.02
    assert rep["psnr_unquantised_db"] == pytest.approx(whole, abs=0.01)


def test_a_target_is_met_with_quantised_planes(known, tmp_path):
    """``quant=u8``: the planes' error is fixed by the model, so each trial is encoded as
    it is and judged (a trial asked to meet the target was refused: no fixed basis meets
    a target with quantised planes)."""
    scored = autobasis.cross_validate(
        known, families=FAMILIES, colors=COLORS, data_driven=[], quant="u8", quiet=True
    )
    chosen, _ = autobasis.choose(scored[0])
    target = round(chosen.fit_psnr_db - 0.5, 2)
    rep = autobasis.encode_auto(
        known, tmp_path / "q.btfc", quant="u8", scored=scored, target_psnr=target, quiet=True
    )
    best = max(c.cv_psnr_db for c in scored[0])
    assert rep["quant"] == "u8" and rep["psnr_db"] >= target
    assert rep["auto"]["file_cv_estimate_db"] >= best - autobasis.TARGET_MARGIN_DB
    dec = codec.open_compressed(tmp_path / "q.btfc").decode(known.light_dirs).values
    mse = float((dec.double() - known.values.double()).square().mean())
    assert psnr_from_mse(mse) == pytest.approx(rep["psnr_db"], abs=1e-4)
