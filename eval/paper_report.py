"""Reproduce the paper's figures: ``.venv/bin/python -m eval.paper_report -o DIR``.

Writes PNGs and ``report.md`` (numbers inline). Sections whose real-capture
reader is not registered yet are skipped with a visible note.
"""

from __future__ import annotations

import argparse
import math
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import torch  # noqa: E402

from btfcompress.atomic import atomic_file  # noqa: E402
from btfcompress.bases.legendre import legendre_table  # noqa: E402
from btfcompress.directions import dirs_to_angles, paper_grid  # noqa: E402
from btfcompress.simulate import simulate_surface, vgroove_btf  # noqa: E402
from btfcompress.simulate.vgroove import (  # noqa: E402
    clamped_cosine_coefficients,
    heaviside_coefficients,
    step_operator_singular_values,
)
from btfcompress.spectrum import (  # noqa: E402
    azimuthal_spectrum,
    compute_spectrum,
    detect_clusters,
    energy_fractions,
    legendre_correlations,
    loglog_slope,
)
from eval.paths import shared_data_dir  # noqa: E402

REAL = {
    "loewenkopf": "loewenkopf_rti",
    "realrti item7 (clay)": "realrti/item7",
    "realrti item8 (clay)": "realrti/item8",
    "diligent cat": "diligent_cat",
}


def _save(fig, path: Path) -> None:
    with atomic_file(path) as tmp:
        fig.savefig(tmp, dpi=90, format="png")
    plt.close(fig)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m eval.paper_report")
    ap.add_argument("-o", "--output", required=True)
    ap.add_argument("--grooves", type=int, default=300)
    ap.add_argument("--points", type=int, default=40)
    ap.add_argument("--data", default=str(shared_data_dir()))
    args = ap.parse_args(argv)
    out = Path(args.output)
    out.mkdir(parents=True, exist_ok=True)
    md = [
        "# Paper reproduction: A Fourier Theory for Cast Shadows",
        "",
        f"Regenerate: `.venv/bin/python -m eval.paper_report -o {out}`",
        "",
    ]

    # Fig. 5
    k = np.arange(1, 64)
    h, c = np.abs(heaviside_coefficients(k)), np.abs(clamped_cosine_coefficients(k))
    odd = h > 0
    sh = np.polyfit(np.log(k[odd]), np.log(h[odd]), 1)[0]
    sc = np.polyfit(np.log(k), np.log(c), 1)[0]
    fig, ax = plt.subplots(1, 2, figsize=(10, 4))
    ax[0].stem(k[:20], h[:20], label="Heaviside |H_k|")
    ax[0].plot(k[:20], c[:20], "rs", label="clamped cosine")
    ax[0].legend()
    ax[1].loglog(k[odd], h[odd], "o", label=f"Heaviside, slope {sh:.3f}")
    ax[1].loglog(k, c, "s", label=f"clamped cosine, slope {sc:.3f}")
    ax[1].set_xlabel("k")
    ax[1].legend()
    _save(fig, out / "fig5_coefficients.png")
    md += [
        "## Fig. 5: Fourier coefficient decay",
        "",
        "![](fig5_coefficients.png)",
        "",
        f"Log-log slopes: Heaviside {sh:.3f} (paper: -1), clamped cosine {sc:.3f} (paper: -2).",
        "",
    ]

    # 2D singular values
    span = math.pi / 2 - 0.3
    s2 = step_operator_singular_values(span, samples=1000)[:20]
    n = np.arange(20)
    fig, ax = plt.subplots(figsize=(5, 4))
    ax.loglog(n + 1, s2 / s2[0], "o", label="numerical sigma_n / sigma_0")
    ax.loglog(n + 1, 1 / (2 * n + 1), "-", label="1/(2n+1)")
    ax.set_xlabel("n + 1")
    ax.legend()
    _save(fig, out / "svd2d.png")
    err = np.abs(s2[:10] / s2[0] * (2 * n[:10] + 1) - 1).max()
    md += [
        "## 2D singular values",
        "",
        "![](svd2d.png)",
        "",
        f"Max relative deviation from 1/(2n+1), n < 10: {err:.2e}.",
        "",
    ]

    # Fig. 7-9
    b = vgroove_btf(paper_grid(), grooves=args.grooves, points=args.points, seed=0)
    spec = compute_spectrum(b, top=256, method="lanczos")
    sig = spec.singular_values.numpy()
    slope = loglog_slope(sig)
    clusters = detect_clusters(sig, max_order=8)
    fig, ax = plt.subplots(1, 2, figsize=(10, 4))
    ax[0].plot(np.arange(1, 50), sig[:49], "o-")
    for kk in range(1, 7):
        ax[0].axvline(kk * kk + 0.5, color="gray", lw=0.5)
    ax[0].set_title("linear (gray: order boundaries k^2)")
    idx = np.arange(1, len(sig) + 1)
    ax[1].loglog(np.sqrt(idx), sig, ".")
    fit = np.polyfit(np.log(np.sqrt(idx[1:])), np.log(sig[1:]), 1)
    ax[1].loglog(
        np.sqrt(idx),
        np.exp(np.polyval(fit, np.log(np.sqrt(idx)))),
        "r-",
        label=f"slope {slope:.3f}",
    )
    ax[1].set_xlabel("k = sqrt(index)")
    ax[1].legend()
    _save(fig, out / "fig7_spectrum3d.png")
    md += [
        f"## Fig. 7: 3D V-groove spectrum ({args.grooves} grooves x {args.points} points, "
        "6,840 paper-grid lights)",
        "",
        "![](fig7_spectrum3d.png)",
        "",
        f"Slope over indices 2..256: **{slope:.3f}** (paper: about -1.5). 2k+1 clusters "
        f"separated by a larger gap than any inside: {clusters['separated_orders']} of "
        f"{clusters['tested_orders']} orders; groups from the largest gaps: "
        f"{clusters['best_group_sizes']} (paper: 1, 3, 5, ...).",
        "",
    ]
    rows = legendre_correlations(spec, modes=9)
    theta, phi = dirs_to_angles(paper_grid())
    th = theta.reshape(38, 180)[:, 0].numpy()
    fig, ax = plt.subplots(3, 3, figsize=(10, 8))
    fig2, ax2 = plt.subplots(3, 3, figsize=(10, 8))
    table = legendre_table(torch.cos(torch.as_tensor(th)), 19).numpy()
    for i, r in enumerate(rows):
        grid = r["mode"].reshape(38, 180)
        a = ax.flat[i]
        a.imshow(grid.numpy(), aspect="auto", cmap="RdYlGn", extent=[-180, 178, 88, 14])
        a.set_title(f"mode {i + 1}: (m={r['m']}, n={r['n']})", fontsize=9)
        p = table[:, 2 * r["m"] + 1]
        u = r["theta_factor"].numpy()
        a2 = ax2.flat[i]
        a2.plot(np.degrees(th), u / np.abs(u).max(), label="U_m")
        a2.plot(
            np.degrees(th), p * np.sign(p @ u) / np.abs(p).max(), "--", label=f"P_{2 * r['m'] + 1}"
        )
        a2.set_title(
            f"({r['m']},{r['n']}): corr {r['correlation']:.2f}, "
            f"sep {r['separability']:.2f}->{r['separability_resolved']:.2f}",
            fontsize=9,
        )
        a2.legend(fontsize=7)
    _save(fig, out / "fig8_eigenmodes.png")
    _save(fig2, out / "fig9_factors.png")
    md += [
        "## Figs. 8-9: eigenmodes and their theta factors",
        "",
        "![](fig8_eigenmodes.png)",
        "",
        "![](fig9_factors.png)",
        "",
        "Modes are rotated inside groups of close singular values into definite-|n| "
        "components before factoring (`legendre_correlations(resolve=True)`); labels come "
        "from the azimuthal frequency, not from an assumed 2k+1 grouping.",
        "",
        "| mode | k | n | m | separability (SVD -> resolved) | corr(U_m, P_2m+1) |",
        "|---|---|---|---|---|---|",
    ]
    md += [
        f"| {r['index'] + 1} | {r['order']} | {r['n']} | {r['m']} | {r['separability']:.3f} -> "
        f"{r['separability_resolved']:.3f} | {r['correlation']:.3f} |"
        for r in rows
    ]
    az = azimuthal_spectrum(b)
    md += [
        "",
        "Rotation-averaged (exact +-n degeneracy) spectrum of the same ensemble, "
        "sigma / sigma_1 with (m, n): "
        + ", ".join(f"({a['m']},{a['n']}) {a['sigma'] / az[0]['sigma']:.3f}" for a in az[:12])
        + ". The |n| = 2 pair sits with order 1 and |n| = 4 with order 2, so the groups "
        "are not 2k+1 in this model (see tests/test_spectrum.py).",
    ]
    md.append("")

    # Figs. 6c / 10
    from btfcompress.io import read

    curves = {}
    notes = []
    flat = simulate_surface("flat", size=32, lights=150, seed=0)
    curves["flat control (simulated)"] = compute_spectrum(flat, top=None).singular_values
    for name in ("gravel", "moss", "sponge"):
        curves[f"{name} (simulated)"] = compute_spectrum(
            simulate_surface(name, size=48, lights=150, seed=0), top=None
        ).singular_values
    for name, rel in REAL.items():
        try:
            curves[name] = compute_spectrum(read(Path(args.data) / rel), top=None).singular_values
        except Exception as exc:  # a reader not registered yet: a visible skip
            notes.append(f"- {name}: skipped ({str(exc).splitlines()[0]})")
    fig, ax = plt.subplots(figsize=(6, 4.5))
    md += [
        "## Figs. 6c/10: spectra of textures and captures",
        "",
        "![](fig10_real.png)",
        "",
        "| stack | slope 2..256 | energy_first |",
        "|---|---|---|",
    ]
    for name, s in curves.items():
        s = s.numpy()
        ax.loglog(np.sqrt(np.arange(1, len(s) + 1)), s / s[0], ".-", ms=3, label=name)
        e1 = float(energy_fractions(torch.as_tensor(s))[0])
        md.append(f"| {name} | {loglog_slope(s):.3f} | {e1:.5f} |")
    ax.set_xlabel("sqrt(index)")
    ax.set_ylabel("sigma / sigma_1")
    ax.legend(fontsize=7)
    _save(fig, out / "fig10_real.png")
    md += [""] + notes + [""]
    with atomic_file(out / "report.md") as tmp:
        tmp.write_text("\n".join(md) + "\n")
    print(out / "report.md")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
