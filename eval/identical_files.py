"""Byte-identical files across a refactoring: ``python -m eval.identical_files record|check FILE``.

Encodes a fixed set of configurations (a simulated gravel texture, 32 x 32, and
the shared loewenkopf capture when present) through the CLI in this process and
writes the sha256 of every ``.btfc`` to ``FILE`` (``record``), or compares them
with ``FILE`` (``check``: prints each configuration, ``same`` or ``DIFFERENT``,
and exits 1 if any differs). Run ``record`` on the code before a change and
``check`` after it.

The digest covers every byte of the file but the header's ``origin`` (a digest of the
input's real path, which differs with each run's temporary input): the tensors' bytes as
written, then the header's JSON without that key (:func:`file_digest`).
"""

from __future__ import annotations

import argparse
import hashlib
import json
import sys
import tempfile
from pathlib import Path

from .paths import shared_data_dir

#: (name, input key, encode arguments).
CONFIGS: list[tuple[str, str, list[str]]] = [
    ("lf3c", "gravel", ["--basis", "legendre-fourier", "--order", "3", "--constant"]),
    ("hsh2", "gravel", ["--basis", "hsh", "--order", "2"]),
    ("pca9", "gravel", ["--basis", "pca", "--coeffs", "9"]),
    ("ptm", "gravel", ["--basis", "ptm", "--order", "2"]),
    ("ptm-lrgb", "gravel", ["--basis", "ptm-lrgb", "--order", "2"]),
    ("j2k", "gravel", ["--basis", "hsh", "--order", "2", "--codec", "jpeg2k"]),
    ("zstd", "gravel", ["--basis", "hsh", "--order", "2", "--codec", "zstd"]),
    ("lossless", "gravel", ["--basis", "hsh", "--order", "2", "--lossless"]),
    ("u8", "gravel", ["--basis", "pca", "--coeffs", "6", "--quant", "u8"]),
    ("spatial4", "gravel", ["--basis", "hsh", "--order", "2", "--spatial-rank", "4"]),
    (
        "ycbcr",
        "gravel",
        ["--basis", "hsh", "--order", "3", "--color", "ycbcr", "--chroma-coeffs", "4"],
    ),
    ("maxbytes", "gravel", ["--basis", "hsh", "--order", "3", "--max-bytes", "21000"]),
    ("psnr", "gravel", ["--basis", "hsh", "--order", "3", "--target-psnr", "38"]),
    ("auto", "gravel", []),
    ("lion-lf3c", "lion", ["--basis", "legendre-fourier", "--order", "3", "--constant"]),
    ("lion-pca9", "lion", ["--basis", "pca", "--coeffs", "9"]),
    ("lion-orders", "lion", ["--basis", "hsh", "--order", "4", "--texel-orders", "always"]),
    ("lion-ycocg", "lion", ["--basis", "pca", "--coeffs", "6", "--color", "ycocg"]),
]


def file_digest(path: Path) -> str:
    """sha256 of a ``.btfc``'s bytes before its header, then of its header's JSON without
    ``origin`` (the input path's digest); the same as the whole file's for files that
    differ only there."""
    import zstandard

    from btfcompress.codec.container import TRAILER

    data = path.read_bytes()
    offset, length, _, _ = TRAILER.unpack(data[-TRAILER.size :])
    blob = data[offset : offset + length]
    if blob[:1] != b"{":  # a compact header: zstd
        blob = zstandard.ZstdDecompressor().decompress(blob)
    header = json.loads(blob)
    header.pop("origin", None)
    text = json.dumps(header, allow_nan=False, separators=(",", ":")).encode()
    return hashlib.sha256(data[:offset] + text).hexdigest()


def _inputs(tmp: Path, data: Path | None) -> dict[str, str]:
    from btfcompress.cli import main

    gravel = tmp / "gravel.btfd"
    main(["simulate", "gravel", "--size", "32", "-o", str(gravel), "--quiet"])
    out = {"gravel": str(gravel)}
    lion = (data or shared_data_dir()) / "loewenkopf_rti" / "dirs.lp"
    if lion.exists():
        out["lion"] = str(lion)
    return out


def digests(only: list[str] | None = None, data: Path | None = None) -> dict[str, str]:
    """``{config name: sha256 of its .btfc}`` (configurations without their input left out;
    ``only``: these configurations; ``data``: the shared captures' folder)."""
    from btfcompress.cli import main

    out = {}
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        inputs = _inputs(tmp, data)
        for name, key, args in CONFIGS:
            if key not in inputs or (only and name not in only):
                continue
            path = tmp / f"{name}.btfc"
            code = main(["encode", inputs[key], "-o", str(path), "--quiet", *args])
            if code not in (0, None):
                out[name] = f"exit {code}"
            else:
                out[name] = file_digest(path)
            print(f"{name}: {out[name][:16]}", file=sys.stderr, flush=True)
    return out


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("mode", choices=("record", "check"))
    parser.add_argument("file")
    parser.add_argument("--only", nargs="+", help="these configurations only")
    parser.add_argument("--data", type=Path, help="the shared captures (default ../shared/data)")
    args = parser.parse_args(argv)
    got = digests(args.only, args.data)
    if args.mode == "record":
        old = json.loads(Path(args.file).read_text()) if args.only else {}
        Path(args.file).write_text(json.dumps({**old, **got}, indent=1) + "\n")
        return 0
    want = json.loads(Path(args.file).read_text())
    bad = 0
    for name, digest in got.items():
        same = want.get(name) == digest
        bad += not same
        print(f"{name}: {'same' if same else 'DIFFERENT'}")
    print(f"{len(got) - bad} of {len(got)} identical")
    return 1 if bad else 0


if __name__ == "__main__":
    raise SystemExit(main())
