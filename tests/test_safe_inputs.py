"""Inputs that once gave wrong results, tracebacks or misleading messages ([safe] issue).

Each test names the case; each failed on the code before the fix.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from PIL import Image

from btfcompress import BTF
from btfcompress.cli import main
from btfcompress.core import directions
from btfcompress.infra.errors import BtfError, CaptureWarning
from btfcompress.io import open_stack, write_native

REPO = Path(__file__).resolve().parents[1]
DATA = Path(__file__).parent / "data"
DIRS = [(0.0, 0.0, 1.0), (0.5, 0.1, 0.86), (-0.4, 0.3, 0.87), (0.1, -0.6, 0.79)]


def _run(capsys, *argv):
    code = main([*argv, "--quiet"])
    out, err = capsys.readouterr()
    return code, out, err


def _btfd(path: Path, lights: int = 6, size=(5, 4)) -> Path:
    dirs = directions.fibonacci_hemisphere(lights)
    values = torch.rand(lights, *size, 3, generator=torch.Generator().manual_seed(1))
    write_native(BTF(values, dirs), path)
    return path


def _rti(folder: Path, names: list[str], *, seed: int = 3) -> Path:
    """A folder with ``dirs.lp`` listing ``names`` (one per light of DIRS) and the images."""
    folder.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(seed)
    for name in sorted(set(names)):
        target = folder / name
        target.parent.mkdir(parents=True, exist_ok=True)
        Image.fromarray(rng.integers(0, 256, (4, 5, 3), dtype=np.uint8)).save(target)
    lp = f"{len(names)}\n" + "".join(
        f"{n} {x} {y} {z}\n" for n, (x, y, z) in zip(names, DIRS, strict=False)
    )
    (folder / "dirs.lp").write_text(lp)
    return folder / "dirs.lp"


# --------------------------------------------------------------------------- item 6


@pytest.mark.slow
@pytest.mark.parametrize("spelling", ["False", "false", "FALSE"])
def test_option_false_turns_the_option_off(tmp_path, capsys, spelling):
    """``--option even=False`` (as ``btfcompress bases`` prints it) gave even terms."""
    src = _btfd(tmp_path / "s.btfd", lights=30)
    base = ["encode", str(src), "--basis", "legendre-fourier", "--order", "2", "--json"]
    code, out, err = _run(capsys, *base, "-o", str(tmp_path / "a.btfc"))
    assert code == 0, err
    plain = json.loads(out)["num_coeffs"]
    code, out, err = _run(
        capsys, *base, "-o", str(tmp_path / "b.btfc"), "--option", f"even={spelling}"
    )
    assert code == 0, err
    assert json.loads(out)["num_coeffs"] == plain
    code, out, err = _run(capsys, *base, "-o", str(tmp_path / "c.btfc"), "--option", "even=True")
    assert code == 0, err
    assert json.loads(out)["num_coeffs"] > plain  # the even terms, when asked for


@pytest.mark.parametrize("value", ["maybe", "1", "yes", "0", "off"])
def test_a_boolean_option_refuses_anything_but_true_or_false(tmp_path, capsys, value):
    src = _btfd(tmp_path / "s.btfd")
    code, _, err = _run(
        capsys, "encode", str(src), "-o", str(tmp_path / "x.btfc"),
        "--basis", "legendre-fourier", "--order", "2", "--option", f"constant={value}",
    )  # fmt: skip
    assert code == 2 and "--option constant: expected true or false" in err
    assert len(err.splitlines()) == 1 and not (tmp_path / "x.btfc").exists()


# --------------------------------------------------------------------------- item 9, 15


def test_every_line_naming_one_image_is_refused(tmp_path):
    lp = _rti(tmp_path / "cap", ["a.png"] * 4)
    with pytest.raises(BtfError, match=r"dirs.lp: all 4 lines name one image \(a.png\)"):
        open_stack(lp.parent)


def test_an_image_on_two_lines_is_warned(tmp_path):
    lp = _rti(tmp_path / "cap", ["a.png", "b.png", "a.png", "c.png"])
    with pytest.warns(CaptureWarning, match=r"dirs.lp:4: image a.png is also listed on line 2"):
        src = open_stack(lp.parent)
    assert src.num_lights == 4


def test_images_outside_the_capture_are_named_and_refused_under_confine(tmp_path, capsys):
    cap = tmp_path / "cap" / "assembly-files"
    _rti(tmp_path / "cap" / "jpeg-exports", ["0.png", "1.png", "2.png", "3.png"])
    cap.mkdir(parents=True)
    (cap / "dirs.lp").write_text(
        "4\n"
        + "".join(f"../jpeg-exports/{i}.png {x} {y} {z}\n" for i, (x, y, z) in enumerate(DIRS))
    )
    # RTIBuilder's layout reads, with a warning naming the files
    with pytest.warns(CaptureWarning, match=r"4 image\(s\) lie outside the capture folder"):
        src = open_stack(cap)
    assert src.num_lights == 4
    with pytest.raises(BtfError, match=r"dirs.lp:2: image .*0.png lies outside .*--confine"):
        open_stack(cap, confine=True)
    out = tmp_path / "x.btfc"
    code, _, err = _run(
        capsys, "encode", str(cap), "-o", str(out), "--basis", "ptm", "--order", "1", "--confine"
    )
    assert code == 2 and "lies outside" in err and len(err.splitlines()) == 1
    assert not out.exists()
    code, _, err = _run(capsys, "info", str(cap))
    assert code == 0 and "warning" in err and "outside the capture folder" in err
    assert "../jpeg-exports/0.png" in err or "jpeg-exports/0.png" in err


def test_an_absolute_name_is_outside_too(tmp_path):
    _rti(tmp_path / "elsewhere", ["secret.png"])
    cap = tmp_path / "cap"
    _rti(cap, ["0.png", "1.png", "2.png"])
    text = (cap / "dirs.lp").read_text().replace("3\n", "4\n", 1)
    (cap / "dirs.lp").write_text(text + f"{tmp_path / 'elsewhere' / 'secret.png'} 0.1 0.6 0.79\n")
    with pytest.raises(BtfError, match="secret.png lies outside"):
        open_stack(cap, confine=True)


# --------------------------------------------------------------------------- item 10


@pytest.mark.slow
def test_a_ridge_fit_with_more_coefficients_than_lights_encodes(tmp_path, capsys):
    """The underdetermined message advises a ridge; the ridge then crashed in the rotation."""
    src = _btfd(tmp_path / "s.btfd", lights=20, size=(8, 8))
    out = tmp_path / "r.btfc"
    code, stdout, err = _run(
        capsys, "encode", str(src), "-o", str(out), "--basis", "hsh", "--order", "6",
        "--ridge", "0.01", "--json",
    )  # fmt: skip
    assert code == 0, err
    report = json.loads(stdout)
    assert report["num_coeffs"] == 3 * 49 and 49 > 20  # per channel: 49 functions, 20 lights
    # the image coding costs no more than its budget (the rotation is the ridge's metric)
    assert report["psnr_db"] > report["psnr_unquantised_db"] - 0.5


def test_the_ridge_rotation_is_the_augmented_design():
    from btfcompress.codec.planes import LatentRotation

    a = torch.randn(5, 9, dtype=torch.float64, generator=torch.Generator().manual_seed(2))
    rot = LatentRotation.for_design(a, [9, 4], ridge=0.25)
    r = rot.blocks[0]
    assert r.shape == (9, 9) and rot.blocks[1].shape == (4, 4)
    gram = (a.T @ a + 0.25 * torch.eye(9, dtype=torch.float64)).numpy()
    np.testing.assert_allclose(r.T @ r, gram, rtol=1e-5, atol=1e-5)  # float32-rounded R
    planes = torch.randn(13, 2, 3)
    torch.testing.assert_close(rot.inverse(rot.forward(planes)), planes, rtol=1e-4, atol=1e-4)


# --------------------------------------------------------------------------- item 12


def _forge(src: Path, dst: Path, edit) -> Path:
    import zlib

    from btfcompress.codec.container import TRAILER, TRAILER_MAGIC

    data = src.read_bytes()
    offset, length, _, _ = TRAILER.unpack(data[-TRAILER.size :])
    header = json.loads(data[offset : offset + length])
    edit(header["meta"])
    blob = json.dumps(header, separators=(",", ":")).encode()
    tail = TRAILER.pack(offset, len(blob), zlib.crc32(blob), TRAILER_MAGIC)
    dst.write_bytes(data[:offset] + blob + tail)
    return dst


def _huge(meta):
    meta["source"]["height"] = meta["source"]["width"] = 60000
    meta["tiles"] = [[0, 60000]]
    meta["coding"]["lengths"] = meta["coding"]["lengths"][:1]


def _lengths(meta):
    meta["coding"]["lengths"][0][0] = 27000000000000


@pytest.mark.parametrize("forgery", [_huge, _lengths], ids=["60000x60000", "lengths"])
def test_a_forged_header_is_refused_by_decode_and_info(tmp_path, capsys, forgery):
    bad = _forge(DATA / "v2_lf2_jxl_16x16.btfc", tmp_path / "bad.btfc", forgery)
    for argv in (["info", str(bad)], ["decode", str(bad), "-o", str(tmp_path / "d")]):
        code, out, err = _run(capsys, *argv)
        assert code == 2 and out == "" and len(err.splitlines()) == 1, (argv, err)
        assert str(bad) in err and ("forged" in err or "expected an integer" in err), err
    assert not (tmp_path / "d").exists()


def test_a_decode_is_capped(monkeypatch):
    from btfcompress.codec import limits, open_compressed

    stack = open_compressed(DATA / "v2_lf2_jxl_16x16.btfc")
    monkeypatch.setattr(limits, "MAX_DECODE_BYTES", 100_000)
    with pytest.raises(BtfError, match=r"needs .* GiB; at most .* \(decode a --region"):
        stack.decode()
    assert stack.decode(region=(0, 2, 0, 2)).values.shape == (150, 2, 2, 3)


# --------------------------------------------------------------------------- item 13, 14


def test_export_exr_on_a_full_disk_is_one_line(tmp_path, capsys, monkeypatch):
    pytest.importorskip("OpenEXR")
    import OpenEXR

    def full(self, path):
        raise RuntimeError(
            f'Failed to write pixel data to image file "{path}". No space left on device.'
        )

    monkeypatch.setattr(OpenEXR.File, "write", full)
    out = tmp_path / "exr"
    code, _, err = _run(capsys, "export", str(DATA / "v1_lf2_u8_16x16.btfc"), "-o", str(out),
                        "--target", "exr")  # fmt: skip
    assert code == 2 and len(err.splitlines()) == 1, err
    assert "No space left on device" in err and "Traceback" not in err
    assert str(out) in err and ".tmp" not in err  # names the output, not the temporary
    assert not out.exists() and os.listdir(tmp_path) == []


@pytest.mark.slow
def test_a_real_full_disk(tmp_path, capsys):
    """A 64 KiB tmpfs (root only): the decode's PNG writes fail with ENOSPC."""
    disk = tmp_path / "disk"
    disk.mkdir()
    done = subprocess.run(
        ["mount", "-t", "tmpfs", "-o", "size=64k", "tmpfs", str(disk)], capture_output=True
    )
    if done.returncode != 0:
        pytest.skip("mounting a tmpfs needs root")
    try:
        src = _btfd(tmp_path / "s.btfd", lights=40, size=(64, 64))
        btfc = tmp_path / "s.btfc"
        assert (
            _run(capsys, "encode", str(src), "-o", str(btfc), "--basis", "ptm", "--order", "2")[0]
            == 0
        )
        code, _, err = _run(capsys, "decode", str(btfc), "-o", str(disk / "out"), "--format", "exr")
        assert code == 2 and len(err.splitlines()) == 1 and "No space left" in err, err
        assert os.listdir(disk) == []
    finally:
        subprocess.run(["umount", str(disk)], check=False)


def test_view_port_out_of_range_is_one_line(capsys):
    with pytest.raises(SystemExit) as exc:
        main(["view", str(DATA / "v1_lf2_u8_16x16.btfc"), "--port", "99999"])
    _, err = capsys.readouterr()
    assert exc.value.code == 2 and len(err.splitlines()) == 1 and "0..65535" in err


@pytest.mark.parametrize(
    "argv, needle",
    [
        (["decode", "x.btfc", "-o", "d", "--threads", "abc"], "invalid int value: 'abc'"),
        (["decode", "x.btfc"], "the following arguments are required: -o/--output"),
        (["decode", "x.btfc", "-o", "d", "--format", "jpg"], "invalid choice: 'jpg'"),
        (["nonsense"], "invalid choice: 'nonsense'"),
    ],
)
def test_usage_errors_are_one_line(capsys, argv, needle):
    with pytest.raises(SystemExit) as exc:
        main(argv)
    out, err = capsys.readouterr()
    assert exc.value.code == 2 and out == ""
    assert len(err.splitlines()) == 1 and needle in err and "--help" in err, err


@pytest.mark.slow
def test_a_closed_pipe_on_stdout_is_quiet():
    """``btfcompress info X | head -1``: the reader is gone before the output is written."""
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    for _ in range(2):
        proc = subprocess.Popen(
            [sys.executable, "-m", "btfcompress", "info", str(DATA / "v1_lf2_u8_16x16.btfc")],
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            env=env,
            cwd=REPO,
        )
        proc.stdout.close()  # before the child prints anything
        with proc.stderr:
            err = proc.stderr.read().decode()
        proc.wait(timeout=120)
        assert proc.returncode == 0 and "Traceback" not in err and "BrokenPipe" not in err, err


# --------------------------------------------------------------------------- item 16


def test_relight_with_a_scene_file_beside_the_output(tmp_path, capsys):
    btfc = tmp_path / "s.btfc"
    src = _btfd(tmp_path / "s.btfd")
    assert (
        _run(capsys, "encode", str(src), "-o", str(btfc), "--basis", "ptm", "--order", "2")[0] == 0
    )
    folder = tmp_path / "dir"
    folder.mkdir()
    scene = {
        "format": "btfcompress-scene",
        "version": 1,
        "lights": [{"direction": [0, 0, 1], "intensity": [1, 1, 1]}],
    }
    (folder / "s.json").write_text(json.dumps(scene))
    code, _, err = _run(
        capsys, "relight", str(btfc), "--scene", str(folder / "s.json"), "-o", str(folder / "o.png")
    )
    assert code == 0, err
    assert (folder / "o.png").read_bytes().startswith(b"\x89PNG")
    # the scene file itself is still never an output
    code, _, err = _run(
        capsys, "relight", str(btfc), "--scene", str(folder / "s.json"), "-o",
        str(folder / "s.json"), "--overwrite",
    )  # fmt: skip
    assert code == 2


# --------------------------------------------------------------------------- messages


def test_a_damaged_coding_tensor_says_so_plainly(tmp_path):
    from btfcompress.codec import open_compressed
    from btfcompress.codec.container import ContainerReader

    data = bytearray((DATA / "v2_lf2_jxl_16x16.btfc").read_bytes())
    entry = ContainerReader(DATA / "v2_lf2_jxl_16x16.btfc").tensors["coding/r0"]
    data[entry["offset"]] ^= 0xFF
    bad = tmp_path / "bad.btfc"
    bad.write_bytes(bytes(data))
    with pytest.raises(BtfError) as exc:
        open_compressed(bad)
    msg = str(exc.value)
    assert "coding/r0" in msg and "checksum" in msg and str(bad) in msg
    assert "BtfError(" not in msg and "incomplete" not in msg


def test_a_huge_light_vector_is_a_direction(tmp_path, capsys):
    """``--light 1e308,0,1e308`` overflowed the norm: 'write_stack: values contain NaN'."""
    out = tmp_path / "d"
    code, _, err = _run(capsys, "decode", str(DATA / "v1_lf2_u8_16x16.btfc"), "-o", str(out),
                        "--light", "1e308,0,1e308", "--format", "exr")  # fmt: skip
    assert code == 0, err
    doc = json.loads((out / "lights.json").read_text())
    np.testing.assert_allclose(doc["lights"][0]["dir"], [2**-0.5, 0, 2**-0.5], rtol=1e-12)


def test_write_stack_names_the_output_and_the_image(tmp_path):
    from btfcompress.io import write_stack

    values = np.zeros((3, 2, 2, 3), np.float32)
    values[1, 0, 0, 0] = np.nan
    with pytest.raises(BtfError, match=r"out: the values of image 1 .* NaN or infinity"):
        write_stack(values, tmp_path / "out", light_dirs=directions.fibonacci_hemisphere(3))


def test_a_non_finite_exr_is_named(tmp_path):
    from btfcompress.io.writers import write_exr

    cap = tmp_path / "cap"
    cap.mkdir()
    rng = np.random.default_rng(5)
    for i in range(4):
        img = rng.random((3, 4, 3)).astype(np.float32)
        if i == 3:
            img[2, 2, 1] = np.inf
        write_exr(cap / f"img{i:02d}.exr", img, half=False)
    lp = "4\n" + "".join(f"img{i:02d}.exr {x} {y} {z}\n" for i, (x, y, z) in enumerate(DIRS))
    (cap / "dirs.lp").write_text(lp)
    with pytest.raises(BtfError, match=r"img03.exr: 1 non-finite value\(s\).*row 2, column 2"):
        open_stack(cap).read()


def test_a_light_below_the_horizon_names_its_line(tmp_path):
    cap = tmp_path / "cap"
    _rti(cap, ["0.png", "1.png", "2.png", "3.png"])
    lines = (cap / "dirs.lp").read_text().splitlines()
    lines[4] = "3.png 0.5 0.1 -0.8"  # line 5 of the file, the 4th light
    (cap / "dirs.lp").write_text("\n".join(lines) + "\n")
    with pytest.raises(BtfError, match=r"dirs.lp:5: light is .* deg below the horizon"):
        open_stack(cap)


@pytest.mark.skipif(not hasattr(os, "mkfifo"), reason="FIFOs (POSIX)")
def test_a_fifo_listed_as_an_image_is_not_missing(tmp_path):
    cap = tmp_path / "cap"
    _rti(cap, ["0.png", "1.png", "2.png", "3.png"])
    (cap / "2.png").unlink()
    os.mkfifo(cap / "2.png")
    with pytest.raises(BtfError, match=r"dirs.lp:4: .*2.png: is not a regular file"):
        open_stack(cap)
