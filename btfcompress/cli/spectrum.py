"""``btfcompress spectrum INPUT``: the solid-angle-weighted SVD spectrum of a light stack.

Rows = texels x channels, columns = lights scaled by sqrt(solid angle). Prints
the singular values (largest first), the log-log slope against
k = sqrt(index) over indices 2..256 (or what is available), the energy in the
first mode and the 2k+1 cluster test.
"""

from __future__ import annotations

import argparse

from . import common_options


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "spectrum",
        help="weighted SVD spectrum of a light stack",
        description="The solid-angle-weighted SVD spectrum of a light stack: rows are texels x "
        "channels, columns are lights scaled by sqrt(solid angle). Prints the singular values, "
        "their log-log slope against k = sqrt(index), the energy in the first modes and the "
        "2k+1 cluster test.",
    )
    p.add_argument("input", help="any stack btfcompress reads (.btfd, RTI .lp, ...)")
    p.add_argument("--top", type=int, default=256, help="singular values to compute")
    p.add_argument(
        "--method",
        choices=["auto", "gram", "lanczos"],
        default="auto",
        help="gram: exact eigen-decomposition of the light Gram matrix; lanczos: block Lanczos "
        "for large stacks; auto picks by size",
    )
    common_options(p)
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> dict:
    from ..io import read
    from ..spectrum import compute_spectrum, detect_clusters, energy_fractions, loglog_slope

    btf = read(args.input)
    spec = compute_spectrum(btf, top=args.top, method=args.method)
    sigma = spec.singular_values
    energy = energy_fractions(sigma)
    clusters = detect_clusters(sigma, max_order=6)
    return {
        "input": str(args.input),
        "rows": spec.shape[0],
        "lights": spec.shape[1],
        "method": spec.method,
        "slope": loglog_slope(sigma, first=2, last=256) if sigma.shape[0] >= 3 else None,
        "energy_first": float(energy[0]),
        "energy_first9": float(energy[:9].sum()),
        "clusters_separated": clusters["separated_orders"],
        "clusters_tested": clusters["tested_orders"],
        "singular_values": [float(x) for x in sigma],
    }
