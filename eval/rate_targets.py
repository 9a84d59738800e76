"""Rate targets of the image-coded planes, by real encodes: ``python -m eval.rate_targets``.

Each row is one ``btfcompress.codec.encode`` (the library's default coding unless
the row says otherwise) of a shared capture, scored on its fitted lights:

* ``captures``: every shared capture, legendre-fourier order 3 + constant, default
  coding; ``smaller`` = the file is smaller than the input files on disk, ``loss_db`` =
  PSNR of the same model unquantised minus the file's PSNR;
* ``budgets``: RealRTI item3 at ``--max-bytes`` 250,000 / 300,000 / 500,000 (PCA 16,
  joint RGB), against relight-cli's rbf 9 (290,893 B, 32.76 dB) and rbf 18
  (639,309 B, 34.28 dB) on the same capture;
* ``legacy``: the old u8 + zstd storage of the same model, for comparison.

Writes ``rate_targets.json`` and ``rate_targets.md`` to ``-o DIR`` and prints the
Markdown table.
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
import warnings
from pathlib import Path

CAPTURES = [
    "loewenkopf_rti",
    *(f"realrti/item{i}" for i in range(1, 9)),
    "ubo2003_wallpaper_tv000_pv000",
    "diligent_cat/catPNG",
]
LF3C = {"basis": "legendre-fourier", "order": 3, "model_options": {"constant": True}}
PCA16 = {"basis": "pca", "coeffs": 16}


def _encode(source_path: Path, tmp: Path, **kw) -> dict:
    from btfcompress import io
    from btfcompress.codec import encode

    source = io.open_stack(source_path)
    out = tmp / "x.btfc"
    start = time.perf_counter()
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        report = encode(source, out, quiet=True, **kw)
    report["warnings"] = [str(w.message) for w in caught]
    report["seconds"] = time.perf_counter() - start
    out.unlink()
    return report


def _row(name: str, what: str, r: dict) -> dict:
    files = r.get("files_bytes")
    unq = r.get("psnr_unquantised_db")
    return {
        "capture": name,
        "what": what,
        "bytes": r["bytes"],
        "files_bytes": files,
        "ratio": r["ratio"],
        "ratio_vs_files": r.get("ratio_vs_files"),
        "psnr_db": r["psnr_db"],
        "psnr_unquantised_db": unq,
        "loss_db": None if unq is None else unq - r["psnr_db"],
        "smaller": None if not files else r["bytes"] < files,
        "warned": bool(r["warnings"]),
        "seconds": r["seconds"],
    }


def run(args) -> list[dict]:
    root = Path(args.data)
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        for name in args.captures:
            path = root / name
            if not path.exists():
                continue
            rows.append(_row(name, "lf3c default", _encode(path, tmp, **LF3C)))
            print(json.dumps(rows[-1]), flush=True)
            if args.legacy:
                rows.append(_row(name, "lf3c u8+zstd", _encode(path, tmp, quant="u8", **LF3C)))
                print(json.dumps(rows[-1]), flush=True)
        item3 = root / "realrti" / "item3"
        if item3.exists() and not args.no_budgets:
            for budget in (250_000, 300_000, 500_000):
                r = _encode(item3, tmp, max_bytes=budget, **PCA16)
                rows.append(_row("realrti/item3", f"pca16 --max-bytes {budget}", r))
                print(json.dumps(rows[-1]), flush=True)
    return rows


def markdown(rows: list[dict]) -> str:
    lines = [
        "| capture | encode | bytes | input files | ratio | ratio_vs_files | PSNR (dB) "
        "| unquantised (dB) | loss (dB) |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        unq = "" if r["psnr_unquantised_db"] is None else f"{r['psnr_unquantised_db']:.2f}"
        loss = "" if r["loss_db"] is None else f"{r['loss_db']:.2f}"
        files = "" if not r["files_bytes"] else f"{r['files_bytes']:,}"
        rvf = "" if r["ratio_vs_files"] is None else f"{r['ratio_vs_files']:.2f}"
        lines.append(
            f"| {r['capture']} | {r['what']} | {r['bytes']:,} | {files} | {r['ratio']:.1f} "
            f"| {rvf} | {r['psnr_db']:.2f} | {unq} | {loss} |"
        )
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m eval.rate_targets", description=__doc__)
    parser.add_argument("--data", default="../shared/data")
    parser.add_argument("--captures", nargs="*", default=CAPTURES)
    parser.add_argument("--legacy", action="store_true", help="also the old u8 + zstd rows")
    parser.add_argument("--no-budgets", action="store_true")
    parser.add_argument("-o", "--out", required=True)
    args = parser.parse_args(argv)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    rows = run(args)
    (out / "rate_targets.json").write_text(json.dumps(rows, indent=1, allow_nan=False))
    table = markdown(rows)
    (out / "rate_targets.md").write_text(table + "\n")
    print(table)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
