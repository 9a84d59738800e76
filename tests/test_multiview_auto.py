"""Multi-view ``basis="auto"``: the single-view rules of docs/auto.md on every view.

The default codes against the multi-view CV estimate (the mean leave-one-light-out MSE
over the views scored), not the fitted lights; ``max_bytes`` is spent; ``target_psnr``
is met only by models whose CV estimate is within 0.5 dB of the best, else refused in
one line. A simulated gravel BTF, 4 views x 60 lights, 24 x 24: there the chosen model
predicts unseen lights about 2.7 dB worse than it fits the captured ones.
"""

from __future__ import annotations

import json

import pytest

from btfcompress.cli import main as cli_main
from btfcompress.codec.multiview import _model_fields, encode_multiview, scored_views
from btfcompress.core.protocol import psnr_from_mse
from btfcompress.infra.errors import BtfError
from btfcompress.io.multiview import write_btfm
from btfcompress.settings import EncodeSettings
from btfcompress.simulate import simulate_views
from btfcompress.strategies import auto as autobasis

# the chooser's trial encodes may warn of their coding loss
pytestmark = pytest.mark.filterwarnings("ignore::btfcompress.infra.errors.CodingLossWarning")


def _mse(db: float) -> float:
    return 10 ** (-db / 10)


@pytest.fixture(scope="module")
def mv():
    return simulate_views("gravel", views=4, size=24, lights=60, seed=1, quiet=True)


@pytest.fixture(scope="module")
def btfm(mv, tmp_path_factory):
    return write_btfm(mv, tmp_path_factory.mktemp("mva") / "m.btfm")


@pytest.fixture(scope="module")
def scored(mv):
    """The candidates as a target or a budget scores them (image-coded: quant None)."""
    return scored_views(mv, quant=None, targeted=True, quiet=True)


@pytest.fixture(scope="module")
def default(btfm, tmp_path_factory):
    """The default encode's report (the front door, as the command calls it)."""
    import btfcompress

    return btfcompress.compress(btfm, tmp_path_factory.mktemp("mvd") / "a.btfc", quiet=True)


def _report(capsys_out: str) -> dict:
    return json.loads(capsys_out)


def test_default_codes_against_the_cv_estimate(mv, btfm, tmp_path, capsys):
    """Against the CV estimate (0.2 dB there), not the fitted lights: a smaller file than
    the old rule's (0.2 dB on the fitted lights), the JSON saying both losses."""
    out = tmp_path / "a.btfc"
    capsys.readouterr()
    assert cli_main(["encode", str(btfm), "-o", str(out), "--json", "--quiet"]) == 0
    rep = _report(capsys.readouterr().out)
    auto = rep["auto"]
    assert rep["layout"] == "multi" and rep["bytes"] == out.stat().st_size
    # the multi-view CV estimate: the mean leave-one-light-out MSE over the views scored,
    # each view cross-validated alone (the single-view function)
    per_view = []
    for v in auto["views"]:
        cands, _ = autobasis.cross_validate(mv.view(v), quant=None, quiet=True)
        (c,) = [c for c in cands if c.label() == auto["choice"]["label"]]
        per_view.append(_mse(c.cv_psnr_db))
    assert len(auto["views"]) == 3
    assert auto["cv_psnr_db"] == pytest.approx(psnr_from_mse(sum(per_view) / 3), abs=1e-9)
    # the file's estimate adds the coding's measured error over every (view, light)
    coding = _mse(rep["psnr_db"]) - _mse(rep["psnr_unquantised_db"])
    want = psnr_from_mse(_mse(auto["cv_psnr_db"]) + coding)
    assert auto["file_cv_estimate_db"] == pytest.approx(want, abs=1e-9)
    # the rule: 0.2 dB on the CV estimate, more on the fitted lights (the same function)
    chosen = autobasis.Candidate(
        **{k: v for k, v in auto["choice"].items() if k != "label"}
    )  # fmt: skip
    kw, rule = autobasis.default_coding(chosen, EncodeSettings())
    assert auto["rule"] == rule and kw["coding_loss"] > 0.3
    assert auto["coding_loss_fitted_db"] == rep["coding_loss_db"] > 0.25
    assert 0.1 < auto["coding_loss_cv_db"] <= 0.2 + 0.01
    assert auto["coding_loss_cv_db"] == pytest.approx(
        auto["cv_psnr_db"] - auto["file_cv_estimate_db"], abs=1e-9
    )
    # the old rule (0.2 dB on the fitted lights) on the same model: larger
    # (the same input file: the header names it)
    old = encode_multiview(btfm, tmp_path / "old.btfc", quiet=True, **_model_fields(chosen))
    assert old["coding_loss_db"] <= 0.2 + 1e-9 and old["psnr_db"] > rep["psnr_db"]
    planes, old_planes = rep["coding"]["bytes"], old["coding"]["bytes"]
    assert planes < old_planes and rep["bytes"] < old["bytes"], (planes, old_planes)


@pytest.mark.slow
def test_max_bytes_is_spent_for_the_best_cv_estimate(btfm, default, tmp_path, capsys):
    """``--max-bytes B`` above the default's size: 95-100 % of B, a CV estimate no worse
    than the default file's; below the header: one line, nothing written."""
    capsys.readouterr()
    budget = int(1.5 * default["bytes"])
    out = tmp_path / "b.btfc"
    argv = ["encode", str(btfm), "-o", str(out), "--json", "--quiet"]
    assert cli_main([*argv, "--max-bytes", str(budget)]) == 0
    rep = _report(capsys.readouterr().out)
    auto = rep["auto"]
    assert rep["bytes"] == out.stat().st_size <= budget
    assert auto["budget_used"] == rep["bytes"] / budget >= 0.95 and auto["budget_note"] is None
    assert len(auto["tried"]) >= 2 and auto["rule"].startswith(f"max-bytes {budget}")
    best = max(t["cv_estimate_db"] for t in auto["tried"] if "bytes" in t)
    assert auto["file_cv_estimate_db"] == pytest.approx(best)
    assert auto["file_cv_estimate_db"] >= default["auto"]["file_cv_estimate_db"] - 0.01
    small = tmp_path / "s.btfc"
    assert cli_main(["encode", str(btfm), "-o", str(small), "--quiet", "--max-bytes", "2000"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "--max-bytes 2000: impossible" in err, err
    assert not small.exists()


@pytest.fixture(scope="module")
def mixed(mv):
    """``mv`` with other lights in every view (48 of the 60, each view leaving out another
    fifth): no data-driven candidate (one learned model needs the same lights), so the
    best-fitting candidates are the high orders that predict unseen lights worst."""
    import torch

    from btfcompress.core.multiview_btf import MultiViewBTF

    keep = [[i for i in range(60) if (i + v) % 5] for v in range(mv.num_views)]
    values = torch.stack([mv.values[v, k] for v, k in enumerate(keep)])
    dirs = torch.stack([mv.light_dirs[v, k] for v, k in enumerate(keep)])
    return MultiViewBTF(values.contiguous(), mv.view_dirs, dirs.contiguous())


@pytest.mark.slow
def test_target_bought_with_unseen_quality_is_refused(mixed, tmp_path):
    """A target only models that predict unseen lights > 0.5 dB worse than the best reach
    on the fitted lights: refused in one line, though such a fixed model meets it."""
    cands, _ = scored_views(mixed, quant=None, targeted=True, quiet=True)
    best = max(c.cv_psnr_db for c in cands)
    pool = autobasis.eligible(cands)
    target = round(max(c.fit_psnr_db for c in pool) + 0.5, 1)
    worse = [c for c in cands if c.fit_psnr_db > target + 0.5 and c not in pool]
    assert worse, "the data must have a model that buys fitted PSNR with unseen PSNR"
    out = tmp_path / "t.btfc"
    with pytest.raises(BtfError, match=f"target_psnr {target:g}: impossible") as e:
        encode_multiview(mixed, out, basis="auto", target_psnr=target, quiet=True)
    assert "\n" not in str(e.value) and not out.exists() and list(tmp_path.iterdir()) == []
    cheat = min(worse, key=lambda c: c.num_coeffs)  # the fixed model meets it, worse unseen
    rep = encode_multiview(
        mixed, tmp_path / "f.btfc", target_psnr=target, quiet=True, **_model_fields(cheat)
    )
    assert rep["psnr_db"] >= target and cheat.cv_psnr_db < best - autobasis.TARGET_MARGIN_DB


@pytest.mark.slow
def test_target_met_on_fitted_lights_and_on_the_cv_estimate(mv, scored, tmp_path):
    """A reachable fitted target is met (decoded), the file's CV estimate within 0.5 dB of
    the best model's; ``cv=True`` meets the target on the file's CV estimate."""
    from btfcompress.codec.multiview import open_multiview

    cands, _ = scored
    best = max(c.cv_psnr_db for c in cands)
    chosen, _ = autobasis.choose(cands)
    target = round(chosen.fit_psnr_db - 1.0, 2)
    rep = encode_multiview(mv, tmp_path / "t.btfc", basis="auto", target_psnr=target, quiet=True)
    auto = rep["auto"]
    sse, n = 0.0, 0
    stack = open_multiview(tmp_path / "t.btfc")
    for v in range(mv.num_views):
        d = stack.decode(v).values.double() - mv.values[v].double()
        sse, n = sse + float(d.square().sum()), n + d.numel()
    assert psnr_from_mse(sse / n) == pytest.approx(rep["psnr_db"], abs=1e-6)
    assert rep["psnr_db"] >= target
    assert auto["file_cv_estimate_db"] >= best - autobasis.TARGET_MARGIN_DB - 0.05
    goal = round(best - 0.3, 2)
    rep = encode_multiview(
        mv, tmp_path / "c.btfc", basis="auto", target_psnr=goal, cv=True, quiet=True
    )
    assert rep["auto"]["file_cv_estimate_db"] >= goal and "(cv)" in rep["auto"]["rule"]
    with pytest.raises(BtfError, match="cv: only with basis='auto'"):
        encode_multiview(mv, tmp_path / "x.btfc", target_psnr=30.0, cv=True, basis="hsh", order=2)


@pytest.mark.slow
def test_target_met_where_the_views_scored_overstate_the_file(tmp_path):
    """Views 1 and 3 of 5, not scored (the estimate is over views 0, 2 and 4), get noise
    of three times the chosen model's fitted MSE: the file's unquantised error is above
    the scored views' fitted one plus the floor's room. The floor is a cap on the coding
    MSE (``extra["coding_mse"]``), met against the file's own unquantised error, so a
    target the file's model reaches is met (the old fitted goal was unreachable: every
    trial refused)."""
    import torch

    from btfcompress.core.multiview_btf import MultiViewBTF

    mv = simulate_views("gravel", views=5, size=24, lights=60, seed=2, quiet=True)
    cands, info = scored_views(mv, quant=None, targeted=True, quiet=True)
    assert info["views"] == [0, 2, 4]
    best = max(c.cv_psnr_db for c in cands)
    floor = best - autobasis.TARGET_MARGIN_DB
    chosen, _ = autobasis.choose(cands)
    gen = torch.Generator().manual_seed(3)
    values = mv.values.clone()
    sigma = (3 * _mse(chosen.fit_psnr_db)) ** 0.5
    for v in (1, 3):
        values[v] += sigma * torch.randn(values[v].shape, generator=gen)
    noisy = MultiViewBTF(values, mv.view_dirs, mv.light_dirs)
    fixed = encode_multiview(noisy, tmp_path / "f.btfc", quant="f32", **_model_fields(chosen))
    target = round(fixed["psnr_db"] - 1.0, 2)
    rep = encode_multiview(noisy, tmp_path / "t.btfc", basis="auto", target_psnr=target)
    auto = rep["auto"]
    assert target <= rep["psnr_db"] <= rep["psnr_unquantised_db"]
    assert auto["file_cv_estimate_db"] >= floor - 1e-6
    (picked,) = [c for c in cands if c.label() == auto["choice"]["label"]]
    room = _mse(floor) - _mse(picked.cv_psnr_db)
    old_goal = psnr_from_mse(_mse(picked.fit_psnr_db) + room)  # from the scored views
    assert old_goal > rep["psnr_unquantised_db"] + 0.3  # the case above
    coding = _mse(rep["psnr_db"]) - _mse(rep["psnr_unquantised_db"])
    assert 0 < coding <= room * 1.02
