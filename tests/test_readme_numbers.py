"""The numbers README.md prints, re-measured (shared captures; skipped without them)."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from eval import harness

SWEEP = Path(__file__).resolve().parents[1] / "eval" / "sweeps" / "item3_domain.json"
#: README prints two decimals; the fits are deterministic float64/float32, so half a
#: printed unit covers summation-order differences between machines.
TOLERANCE_DB = 0.005


@pytest.mark.slow
def test_readme_domain_numbers(shared_data):
    """README: item3, legendre-fourier order 3 + constant, f32, held out: 30.20 dB stored
    domain, 23.12 dB linear domain."""
    spec = json.loads(SWEEP.read_text())
    spec["datasets"][0]["path"] = str(shared_data / "realrti" / "item3")
    spec.update({"repeats": 1, "ssim_max_lights": None})
    rows = {r["domain"]: r for r in harness.run_sweep(spec, quiet=True)["results"]}
    assert rows["stored"]["heldout_psnr_db"] == pytest.approx(30.20, abs=TOLERANCE_DB)
    assert rows["linear"]["heldout_psnr_db"] == pytest.approx(23.12, abs=TOLERANCE_DB)
    assert rows["stored"]["label"] != rows["linear"]["label"]
