"""The capability table (btfcompress.compress), run cell by cell through the CLI.

Every settings field (enumerated from ``EncodeSettings`` itself) x every (strategy, engine,
layout) cell: the table says "works" or why not, and the command does exactly that. A
"works" cell writes a file that decodes; a refused one exits 2 with one line naming the
flag, and writes nothing. The inputs are tiny: a 12 x 12 simulated stack and a 2-view
``.btfm`` of the same size.
"""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from btfcompress.cli import main as cli_main
from btfcompress.cli.encode import FLAGS
from btfcompress.compress import (
    ENGINES,
    LAYOUTS,
    SELECTORS,
    STRATEGIES,
    capability,
    capability_table,
)
from btfcompress.settings import DEFAULTS, EncodeSettings

pytestmark = pytest.mark.slow

SCENE = {
    "format": "btfcompress-scene",
    "version": 1,
    "regions": [{"kind": "cone", "axis": [0, 0, 1], "half_angle_deg": 30, "samples": 8}],
}

#: One non-default value per option (with what it needs). A new settings field fails
#: test_every_field_has_an_example until it gets one here.
EXAMPLES: dict[str, dict] = {
    "order": {"order": 3, "coeffs": None},
    "coeffs": {"coeffs": 6, "order": None},
    "chroma_coeffs": {"chroma_coeffs": 4, "color": "ycbcr"},
    "constant": {"constant": True},
    "model_options": {"model_options": {"even": True}},
    "ridge": {"ridge": 0.01},
    "quant": {"quant": "u16"},
    "codec": {"codec": "zstd"},
    "coding_loss": {"coding_loss": 0.5},
    "lossless": {"lossless": True},
    "codec_effort": {"codec_effort": 5},
    "texel_orders": {"texel_orders": "always"},
    "color": {"color": "ycocg"},
    "domain": {"domain": "linear"},
    "spatial_rank": {"spatial_rank": 4},
    "spatial_energy": {"spatial_energy": 0.9},
    "spatial_block": {"spatial_block": 2, "spatial_rank": 4},
    "tile_rows": {"tile_rows": 8},
    "target_psnr": {"target_psnr": 20.0},
    "cv": {"cv": True, "target_psnr": 20.0},
    "max_bytes": {"max_bytes": 60000},
    "scene_tol": {"scene_tol": 0.01},
    "view_rank": {"view_rank": 0},
    "view_energy": {"view_energy": 0.9},
    "light_errors": {"light_errors": 2},
    "workers": {"workers": 2},
    "dask": {"dask": "tcp://127.0.0.1:9"},  # not run: the same cells as workers
}

#: The cell each base settings stand for (the selectors: basis, scene, engine).
BASES = {
    ("fixed", "torch"): {"basis": "legendre-fourier", "order": 2},
    ("auto", "torch"): {"basis": "auto"},
    ("scene", "torch"): {"basis": "legendre-fourier", "order": 2, "scene": "SCENE"},
    ("fixed", "numpy"): {"basis": "pca", "coeffs": 4, "quant": "u8", "engine": "numpy"},
    ("auto", "numpy"): {"basis": "auto", "engine": "numpy"},
    ("scene", "numpy"): {"basis": "pca", "coeffs": 4, "scene": "SCENE", "engine": "numpy"},
}
CELLS = [(s, e, v) for s in STRATEGIES for e in ENGINES for v in LAYOUTS]
FIELDS = [f for f in DEFAULTS if f not in SELECTORS]


def test_every_field_has_an_example_and_a_row():
    assert set(EXAMPLES) == set(FIELDS)
    assert set(FLAGS) >= set(DEFAULTS)
    rows = {r["field"]: r for r in capability_table()}
    assert set(rows) == set(DEFAULTS)
    for row in rows.values():
        assert set(row["cells"]) == {f"{s}/{e}/{v}" for s, e, v in CELLS}
    assert set(SELECTORS) <= {k for base in BASES.values() for k in base} | {"all_views"}


@pytest.fixture(scope="module")
def inputs(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("cap")
    single, multi = tmp / "s.btfd", tmp / "m.btfm"
    args = ["gravel", "--size", "12", "--lights", "30", "--quiet"]
    assert cli_main(["simulate", *args, "-o", str(single)]) == 0
    assert cli_main(["simulate", *args, "--views", "2", "-o", str(multi)]) == 0
    scene = tmp / "scene.json"
    scene.write_text(json.dumps(SCENE))
    return {"single": single, "multi": multi, "scene": scene}


def to_argv(changes: dict, scene: Path) -> list[str]:
    """Flags for settings ``changes`` (through the CLI's own field -> flag table)."""
    argv = []
    for name, value in changes.items():
        if value is None or value is False:
            continue
        if name == "model_options":
            argv += [arg for k, v in value.items() for arg in ("--option", f"{k}={json.dumps(v)}")]
        elif value is True:
            argv.append(FLAGS[name])
        else:
            argv += [FLAGS[name], str(scene if value == "SCENE" else value)]
    return argv


def expected(settings: EncodeSettings, layout: str) -> str | None:
    """The table's verdict for these settings: the first refusal of a changed field."""
    engine = "numpy" if settings.engine == "numpy" else "torch"
    for name, value in settings.changed().items():
        reason = capability(name, settings.strategy, engine, layout, value)
        if reason is not None:
            return reason
    return None


def _decodes(path: Path, layout: str) -> None:
    if layout == "multi":
        from btfcompress.codec.multiview import open_multiview

        btf = open_multiview(path).decode(0)
    else:
        from btfcompress import codec

        stack = codec.open_compressed(path)
        btf = stack.decode(stack.light_dirs[:2])
    assert btf.values.isfinite().all() and btf.values.shape[-1] == 3


@pytest.mark.parametrize("field", FIELDS)
@pytest.mark.parametrize("cell", CELLS, ids=lambda c: "/".join(c))
def test_cell(inputs, tmp_path, capsys, cell, field):
    strategy, engine, layout = cell
    if field == "dask":  # needs a scheduler: its cells are the workers' cells
        assert all(capability("dask", *c) == capability("workers", *c) for c in CELLS)
        return
    changes = {**BASES[strategy, engine], **EXAMPLES[field]}
    settings = EncodeSettings(**{k: v for k, v in changes.items()})
    assert settings.strategy == strategy
    why = expected(settings, layout)
    out = tmp_path / "o.btfc"
    argv = ["encode", str(inputs[layout]), "-o", str(out), "--quiet"]
    capsys.readouterr()
    rc = cli_main(argv + to_argv(changes, inputs["scene"]))
    err = capsys.readouterr().err
    errors = [line for line in err.splitlines() if "error" in line]
    if why is None:
        assert rc == 0, f"{cell} {field}: the table says it works; got {err}"
        _decodes(out, layout)
    else:
        assert rc == 2, f"{cell} {field}: the table refuses it ({why}); got rc {rc}"
        assert len(err.strip().splitlines()) == 1 and len(errors) == 1, err
        assert not out.exists() and list(tmp_path.iterdir()) == []
        named = [FLAGS[n] for n in settings.changed()]
        assert any(flag in err for flag in named), err


#: Options that work but cannot change this input's multi-view file (why), in
#: :func:`test_multi_view_options_take_effect`.
NO_OP = {
    "domain": "the simulated input is linear: its stored scale is the linear one",
    "view_energy": "two views: one component holds all the variance, at any energy",
    "workers": "the same bytes by design (tests/test_determinism.py)",
    "dask": "the same bytes by design",
}


@pytest.mark.parametrize("strategy", ["fixed", "auto"])
def test_multi_view_options_take_effect(inputs, tmp_path, strategy):
    """No option the table lets through on a multi-view input is silently ignored: each
    one changes the file (or, in :data:`NO_OP`, cannot on this input)."""
    import hashlib

    import btfcompress

    base = BASES[strategy, "torch"]

    def digest(changes: dict, name: str) -> str:
        out = tmp_path / f"{name}.btfc"
        btfcompress.compress(inputs["multi"], out, quiet=True, **changes)
        return hashlib.sha256(out.read_bytes()).hexdigest()

    plain = digest(base, "base")
    for field in FIELDS:
        changes = {**base, **EXAMPLES[field]}
        settings = EncodeSettings(**changes)
        if field in NO_OP or expected(settings, "multi") is not None:
            continue
        assert digest(changes, field) != plain, f"{strategy}: {field} changed nothing"
