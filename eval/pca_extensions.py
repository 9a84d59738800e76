"""The PCA model's extensions to unseen lights, as auto scores them: ``python -m
eval.pca_extensions CAPTURE ...``.

Per shared capture, on the lights of a stratified fold's fitted part (fold 0 by default,
``--fold``; the lights :mod:`eval.rate_targets` encodes from), auto's cross-validation
(:func:`btfcompress.strategies.auto.cross_validate`, unquantised, every PCA size) scores
each PCA size with each extension of
:data:`btfcompress.strategies.candidates.PCA_EXTENSIONS`. Prints one Markdown row per
capture and size: the leave-one-out estimate with the default extension, with each other
one, and the best analytic candidate's (label and coefficients) for comparison
(``--more``: also legendre-fourier 2 and 3 with the constant and relight's rbf, which
auto does not score). ``--withheld K ...``: also encode ``--basis pca --coeffs K``
(``f32`` planes: the model, not the coding) with each extension from the fold's fitted
lights and print its PSNR on the fitted and on the withheld lights (the stored 8-bit
scale, as :mod:`eval.rate_targets`).
"""

from __future__ import annotations

import argparse
from pathlib import Path

SIZES = (3, 6, 9, 12, 16, 20, 24)


#: ``--more``: extensions scored beside :data:`PCA_EXTENSIONS` (not auto's candidates).
MORE = [
    {"name": "legendre-fourier", "order": 2, "constant": True, "even": False},
    {"name": "legendre-fourier", "order": 3, "constant": True, "even": False},
    {"name": "rbf", "sigma": 0.125},
]


def rows(root: Path, name: str, fold: int = 0, more: bool = False) -> list[dict]:
    """``[{"capture", "k", "default", "<extension label>": dB, ..., "analytic", "analytic_db",
    "analytic_coeffs"}]`` for every PCA size the sample supports (``more``: the
    :data:`MORE` extensions too)."""
    from btfcompress import codec, io
    from btfcompress.core.protocol import split_btf
    from btfcompress.strategies import auto as autobasis
    from btfcompress.strategies import cv
    from btfcompress.strategies.candidates import PCA_EXTENSIONS, extension_label

    btf = io.open_stack(root / name).read()
    fit, _ = split_btf(btf, {"scheme": "stratified", "folds": 5})[fold]
    source = codec.as_source(fit)
    cands, _ = cv.cross_validate_sample(
        autobasis._sample(source, autobasis.SAMPLE_TEXELS),
        source.light_dirs.double().numpy(),
        color_space=source.color_space,
        bit_depth=source.bit_depth,
        quant=None,
        data_driven=[("pca", list(SIZES))],
        extensions=PCA_EXTENSIONS + (MORE if more else []),
    )
    analytic = max((c for c in cands if c.order is not None), key=lambda c: c.cv_psnr_db)
    out = []
    for k in SIZES:
        row = {"capture": name, "k": k}
        for c in cands:
            if c.basis == "pca" and c.num_coeffs == k:
                ext = c.options.get("extension")
                row["default" if ext is None else extension_label(ext)] = c.cv_psnr_db
        if len(row) > 2:
            row.update(
                analytic=analytic.label(),
                analytic_db=analytic.cv_psnr_db,
                analytic_coeffs=analytic.num_coeffs,
            )
            out.append(row)
    return out


def markdown(table: list[dict]) -> str:
    """One row per capture and size; the best of each row in bold."""
    exts = list(dict.fromkeys(k for r in table for k in r if k not in _FIXED))
    lines = [
        "| capture | PCA k | " + " | ".join(exts) + " | best analytic (coefficients) |",
        "|---|---|" + "---|" * len(exts) + "---|",
    ]
    for r in table:
        best = max(r[e] for e in exts if e in r)
        cells = [
            "" if e not in r else (f"**{r[e]:.2f}**" if r[e] == best else f"{r[e]:.2f}")
            for e in exts
        ]
        lines.append(
            f"| {r['capture']} | {r['k']} | " + " | ".join(cells) + f" | {r['analytic']} "
            f"({r['analytic_coeffs']}): {r['analytic_db']:.2f} |"
        )
    return "\n".join(lines)


_FIXED = {"capture", "k", "analytic", "analytic_db", "analytic_coeffs"}


def withheld(root: Path, name: str, sizes, fold: int = 0) -> list[str]:
    """Markdown rows ``| capture | k | extension | fitted dB | withheld dB |`` of fixed PCA
    files (f32 planes) with each extension, made from the fold's fitted lights."""
    import tempfile

    from btfcompress import codec, io
    from btfcompress.core.protocol import psnr_from_mse, split_btf
    from btfcompress.strategies.candidates import PCA_EXTENSIONS, extension_label

    from .rate_targets import _score_file

    btf = io.open_stack(root / name).read()
    fit, held = split_btf(btf, {"scheme": "stratified", "folds": 5})[fold]
    out = []
    with tempfile.TemporaryDirectory(prefix="btfc-ext-") as tmp:
        path = Path(tmp) / "p.btfc"
        for k in sizes:
            for ext in PCA_EXTENSIONS:
                options = None if ext is None else {"extension": ext}
                path.unlink(missing_ok=True)
                codec.encode(fit, path, basis="pca", coeffs=k, quant="f32",
                             model_options=options, quiet=True)  # fmt: skip
                f, h = (psnr_from_mse(m) for m in _score_file(path, fit, held))
                label = "default" if ext is None else extension_label(ext)
                out.append(f"| {name} | {k} | {label} | {f:.2f} | {h:.2f} |")
    return out


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m eval.pca_extensions", description=__doc__)
    parser.add_argument("captures", nargs="+", help="names under --data, e.g. realrti/item8")
    parser.add_argument(
        "--data", default=str(Path(__file__).resolve().parents[1] / ".." / "shared" / "data")
    )
    parser.add_argument("--fold", type=int, default=0)
    parser.add_argument("--withheld", type=int, nargs="*", default=[], metavar="K")
    parser.add_argument("--more", action="store_true", help="also score the MORE extensions")
    args = parser.parse_args(argv)
    table = []
    for name in args.captures:
        table += rows(Path(args.data), name, args.fold, args.more)
    print(markdown(table))
    if args.withheld:
        print("\n| capture | PCA k | extension | fitted (dB) | withheld (dB) |")
        print("|---|---|---|---|---|")
        for name in args.captures:
            print("\n".join(withheld(Path(args.data), name, args.withheld, args.fold)))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
