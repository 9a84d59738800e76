"""EncodeSettings (validated once, library terms), btfcompress.compress (the one front door),
the CLI's field -> flag messages, and native formats read by content, not by name."""

from __future__ import annotations

import ast
import json
from pathlib import Path

import pytest

import btfcompress
from btfcompress import codec
from btfcompress.cli import main as cli_main
from btfcompress.cli.encode import FLAGS, flag_message
from btfcompress.infra.errors import BtfError
from btfcompress.settings import DEFAULTS, GROUPS, EncodeSettings, SettingError

REPO = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def small(tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("door") / "g.btfd"
    assert (
        cli_main(
            ["simulate", "gravel", "--size", "12", "--lights", "30", "-o", str(path), "--quiet"]
        )
        == 0
    )
    return path


def _encode(capsys, *argv) -> tuple[int, str]:
    capsys.readouterr()
    rc = cli_main(["encode", *map(str, argv), "--quiet"])
    return rc, capsys.readouterr().err.strip()


@pytest.mark.parametrize(
    "fields, named, words",
    [
        ({"basis": "hsh", "order": 2, "chroma_coeffs": 3}, ("chroma_coeffs",), "colour"),
        (
            {"basis": "hsh", "order": 2, "max_bytes": 9, "target_psnr": 30.0},
            ("target_psnr", "max_bytes"),
            "only one",
        ),
        ({"basis": "hsh", "order": 2, "codec_effort": 0}, ("codec_effort",), "1..9"),
        (
            {"basis": "hsh", "order": 2, "codec": "zstd", "codec_effort": 3},
            ("codec_effort",),
            "only the jpegxl",
        ),
        (
            {"basis": "hsh", "order": 2, "quant": "u8", "lossless": True},
            ("lossless", "quant"),
            "quant",
        ),
        ({"basis": "ptm-lrgb", "order": 3}, ("order",), "order 2"),
        ({"basis": "hsh"}, ("order", "coeffs"), "give order"),
        ({"basis": "hsh", "order": 2, "spatial_block": 2}, ("spatial_block",), "spatial_rank"),
        ({"basis": "hsh", "order": 2, "cv": True}, ("cv",), "target_psnr"),
        ({"basis": "hsh", "order": 2, "scene_tol": 0.1}, ("scene_tol",), "scene"),
    ],
)
def test_validate_refuses_in_library_terms(fields, named, words):
    with pytest.raises(SettingError) as info:
        EncodeSettings(**fields).validate()
    message = str(info.value)
    assert info.value.fields == named and words in message
    assert "--" not in message and "\n" not in message
    assert named[0] in message.partition(":")[0] or f"{named[0]}=" in message


def test_the_cli_names_the_flags(small, tmp_path, capsys):
    out = tmp_path / "x.btfc"
    rc, err = _encode(
        capsys,
        small,
        "-o",
        out,
        "--basis",
        "hsh",
        "--order",
        "2",
        "--max-bytes",
        "100",
        "--target-psnr",
        "30",
    )
    assert rc == 2 and err == (
        "btfcompress: error: --target-psnr and --max-bytes: give only one (a quality target "
        "or a size limit)"
    )
    rc, err = _encode(
        capsys, small, "-o", out, "--basis", "hsh", "--order", "2", "--codec-effort", "0"
    )
    assert rc == 2 and err.endswith("--codec-effort: expected an integer 1..9, got 0")
    rc, err = _encode(
        capsys, small, "-o", out, "--basis", "hsh", "--order", "2", "--chroma-coeffs", "3"
    )
    assert rc == 2 and "--chroma-coeffs: needs a colour transform (--color ycbcr" in err
    assert not out.exists()


def test_flag_message_leaves_paths_and_words_alone():
    assert flag_message("data/basis.btfd: the basis is bad") == "data/basis.btfd: the basis is bad"
    assert flag_message("quant f16: latents exceed") == "--quant f16: latents exceed"
    assert flag_message("no colon, quant=u8") == "no colon, --quant u8"


def test_ptm_needs_no_order_and_gives_the_order_2_file(small, tmp_path, capsys):
    a, b = tmp_path / "a.btfc", tmp_path / "b.btfc"
    assert _encode(capsys, small, "-o", a, "--basis", "ptm")[0] == 0
    assert _encode(capsys, small, "-o", b, "--basis", "ptm", "--order", "2")[0] == 0
    assert a.read_bytes() == b.read_bytes()
    c = tmp_path / "c.btfc"
    assert _encode(capsys, small, "-o", c, "--basis", "ptm-lrgb")[0] == 0
    assert codec.open_compressed(c).num_latents == 9


def test_compress_is_the_door_the_cli_uses(small, tmp_path, capsys):
    """The library call and the command write the same bytes; fields change settings."""
    lib, cli = tmp_path / "lib.btfc", tmp_path / "cli.btfc"
    settings = EncodeSettings(basis="legendre-fourier", order=2, color="ycbcr", chroma_coeffs=4)
    rep = btfcompress.compress(small, lib, settings, quiet=True)
    assert rep["strategy"] == "fixed" and rep["layout"] == "single" and rep["engine"] == "torch"
    rc, _ = _encode(
        capsys,
        small,
        "-o",
        cli,
        "--basis",
        "legendre-fourier",
        "--order",
        "2",
        "--color",
        "ycbcr",
        "--chroma-coeffs",
        "4",
    )
    assert rc == 0
    # the same file but for the input identity the command records (infra.outputs)
    from btfcompress.codec.container import ContainerReader

    a, b = ContainerReader(lib), ContainerReader(cli)
    assert a.meta == b.meta and sorted(a.tensors) == sorted(b.tensors)
    assert all(a.read(n).tobytes() == b.read(n).tobytes() for n in a.tensors)
    assert a.origin is None and b.origin is not None
    again = tmp_path / "again.btfc"
    btfcompress.compress(
        small, again, basis="legendre-fourier", order=2, color="ycbcr", chroma_coeffs=4, quiet=True
    )
    assert again.read_bytes() == lib.read_bytes()
    with pytest.raises(SettingError, match="^colour: not an encode setting"):
        btfcompress.compress(small, tmp_path / "n.btfc", colour="rgb")


def test_the_numpy_engine_is_chosen_inside(small, tmp_path):
    rep = btfcompress.compress(small, tmp_path / "n.btfc", basis="pca", coeffs=4, quant="u8")
    assert rep["engine"] == "numpy"
    rep = btfcompress.compress(
        small, tmp_path / "t.btfc", basis="pca", coeffs=4, quant="u8", engine="torch"
    )
    assert rep["engine"] == "torch"
    a, b = (codec.open_compressed(tmp_path / n) for n in ("n.btfc", "t.btfc"))
    assert a.num_latents == b.num_latents == 4


def test_settings_defaults_are_written_once_and_grouped():
    grouped = [name for names in GROUPS.values() for name in names]
    assert sorted(grouped) == sorted(DEFAULTS) and len(grouped) == len(set(grouped))
    assert set(FLAGS) >= set(DEFAULTS)
    s = EncodeSettings()
    assert s.changed() == {} and s.validate() is s
    import dataclasses

    with pytest.raises(dataclasses.FrozenInstanceError):
        s.basis = "hsh"  # frozen


def _messages(tree):
    """The string parts of every ``...Error(...)`` and ``warn(...)`` call."""
    for call in ast.walk(tree):
        if not isinstance(call, ast.Call):
            continue
        name = getattr(call.func, "id", None) or getattr(call.func, "attr", "")
        if name.endswith("Error") or name == "warn":
            for node in ast.walk(call):
                if isinstance(node, ast.Constant) and isinstance(node.value, str):
                    yield node.lineno, node.value


def test_library_messages_name_no_encode_flags():
    """Outside cli/ (and export/, whose own flags are another command's), no error or
    warning names an encode flag: the library names settings fields, the CLI maps them."""
    flags = set(FLAGS.values())
    offenders = []
    for path in (REPO / "btfcompress").rglob("*.py"):
        parts = path.relative_to(REPO / "btfcompress").parts
        if parts[0] in ("cli", "export") or path.name == "planecoding.py":
            continue
        for line, text in _messages(ast.parse(path.read_text())):
            if any(flag in text for flag in flags):
                offenders.append(f"{path.name}:{line}: {text[:60]}")
    assert offenders == []


# ------------------------------------------------------------------ formats by content


@pytest.mark.slow
def test_a_multiview_directory_named_btfd_is_read_by_content(tmp_path, capsys):
    odd = tmp_path / "odd.btfd"
    args = ["gravel", "--views", "3", "--size", "12", "--lights", "30", "--quiet"]
    assert cli_main(["simulate", *args, "-o", str(odd)]) == 0
    capsys.readouterr()
    assert cli_main(["info", str(odd), "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["views"] == 3
    out = tmp_path / "odd.btfc"
    rc, err = _encode(capsys, odd, "-o", out, "--basis", "hsh", "--order", "2")
    assert rc == 0, err
    from btfcompress.codec.multiview import open_multiview

    assert open_multiview(out).num_views == 3
    default = tmp_path / "default.btfc"
    assert _encode(capsys, odd, "-o", default)[0] == 0  # no basis: auto on a few views
    assert open_multiview(default).num_views == 3
    with pytest.raises(BtfError, match="multi-view btfm directory"):
        btfcompress.open_stack(odd)


def test_a_single_stack_named_btfm_is_read_by_content(small, tmp_path, capsys):
    import shutil

    named = tmp_path / "single.btfm"
    shutil.copytree(small, named)
    out, ref = tmp_path / "s.btfc", tmp_path / "r.btfc"
    assert _encode(capsys, named, "-o", out, "--basis", "hsh", "--order", "2")[0] == 0
    assert _encode(capsys, small, "-o", ref, "--basis", "hsh", "--order", "2")[0] == 0
    assert codec.open_compressed(out).num_latents == codec.open_compressed(ref).num_latents
    capsys.readouterr()
    assert cli_main(["info", str(named), "--json"]) == 0
    assert "views" not in json.loads(capsys.readouterr().out)


def test_the_docs_page_shows_the_table_of_the_code():
    from btfcompress.cli.encode import settings_markdown

    page = (REPO / "docs" / "encode-settings.md").read_text()
    assert settings_markdown() in page
    for name in DEFAULTS:
        assert f"| `{name}` | `{FLAGS[name]}` |" in page


@pytest.mark.parametrize(
    "fields",
    [{"basis": "hsh", "order": 2}, {"basis": "pca", "coeffs": 4, "quant": "u8"}, {}],
    ids=["fixed", "pca-u8", "auto"],
)
def test_compress_takes_an_in_memory_btf(fields, tmp_path):
    # an in-memory BTF has no path: the engine choice must not need one (it went to torch
    # through an AttributeError on the missing .path before)
    import torch

    from btfcompress.core import directions
    from btfcompress.core.btf import BTF

    gen = torch.Generator().manual_seed(3)
    btf = BTF(
        torch.rand(30, 8, 8, 3, generator=gen),
        directions.fibonacci_hemisphere(30),
        color_space="srgb",
        bit_depth=8,
    )
    out = tmp_path / "m.btfc"
    report = btfcompress.compress(btf, out, EncodeSettings(**fields))
    assert out.stat().st_size == report["bytes"]
    decoded = codec.decode(out)
    assert decoded.values.shape == btf.values.shape
