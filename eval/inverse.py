"""Light directions of withheld photos, estimated from a compressed texture.

``python -m eval.inverse -o DIR [--captures NAME ...] [--bases NAME ...] [--crop 128]
[--sample stride|crop] [--light-errors off K ...]``

For every shared capture and basis (``auto``: the encoder's default, its
light model chosen by cross-validation on each fold's fitted lights only):
stratified 5-fold over the lights
(:func:`btfcompress.core.protocol.stratified_folds`); each fold's fitted lights
are encoded (``--quant u8``, a ``.btfc`` in a temporary folder) and the light
of each withheld photo is estimated by :class:`btfcompress.lighting.inverse.LightEstimator`
(gain model ``--gain``, default ``none``: the capture's own exposure). The
angular error is against the capture's own light file. For time, each capture is
sampled at about ``--crop`` x ``--crop`` texels: by default (``--sample stride``)
the whole image, every ``k``-th texel in both axes (``k = floor(sqrt(H W) /
crop)``; Loewenkopf, 64 x 43, is used whole), as a user's photo shows the whole
surface; ``--sample crop`` takes the central ``--crop`` x ``--crop`` texels (the
protocol before, which on the gilded icons is mostly gold leaf).

Writes ``DIR/inverse.json`` (every photo's estimate and error), ``DIR/inverse.md``
(median, 95th percentile and worst per capture and basis; the uncertainty's
calibration, each capture left out in turn) and ``DIR/inverse_dome.png``
(errors on the dome); prints the median over all captures. Per-capture results
are cached in ``DIR/cache/`` (a rerun with the same settings reuses them; delete
the folder to recompute).
"""

from __future__ import annotations

import argparse
import json
import math
import tempfile
import time
from dataclasses import replace
from pathlib import Path

import torch

from btfcompress import compress
from btfcompress.codec import encode, open_compressed
from btfcompress.core.protocol import stratified_folds
from btfcompress.infra.atomic import atomic_file
from btfcompress.io import read
from btfcompress.lighting.inverse import (
    ERROR_MODEL_TOLERANCE,
    MODEL_TOLERANCE,
    LightEstimator,
    angular_error_deg,
    smallest_uncertainty,
)
from eval.paths import shared_data_dir
from eval.plotting import pyplot

#: Capture label -> folder under the shared data.
CAPTURES = {
    "loewenkopf": "loewenkopf_rti",
    **{f"realrti item{i}": f"realrti/item{i}" for i in range(1, 9)},
    "diligent cat": "diligent_cat",
    "ubo2003 wallpaper": "ubo2003_wallpaper_tv000_pv000",
}

#: Basis label -> encode keywords.
BASES = {
    "pca 9": {"basis": "pca", "coeffs": 9},
    "lf 3 + const": {"basis": "legendre-fourier", "order": 3, "model_options": {"constant": True}},
    "hsh 3": {"basis": "hsh", "order": 3},
    # the encoder's default: the light model chosen by cross-validation on the fitted lights
    "auto": {"basis": "auto"},
}

FOLDS = 5
#: Lights below this elevation (degrees) are tabulated apart.
LOW_DEG = 20.0
#: The hemisphere search grid (finer than the default: its cost is paid once per fold).
GRID = 16384
#: Model tolerances at which each photo's region radius is recorded (for the calibration).
TAUS = [0.0] + [round(10 ** (k / 8), 6) for k in range(-32, 9)]
#: Bumped when a cached result's rows change meaning (v2: the 95 % region).
CACHE_VERSION = "v2"
#: The stated level of the uncertainty.
LEVEL = 0.95


def _stride(btf, size: int) -> int:
    """The texel stride that samples the whole image with at least ``size`` x ``size``
    texels (1: every texel)."""
    if size <= 0:
        return 1
    return max(1, int(math.isqrt(btf.height * btf.width) // size))


def _crop(btf, size: int, sample: str = "crop"):
    """``(btf, box)``: the central ``size`` x ``size`` texels (``sample="crop"``), or the whole
    image sampled every ``k``-th texel in both axes at about that cost (``"stride"``; ``box``
    is then ``(0, H, 0, W, k)``)."""
    h, w = btf.height, btf.width
    if sample == "stride":
        k = _stride(btf, size)
        if k == 1:
            return btf, (0, h, 0, w)
        mask = None if btf.mask is None else btf.mask[::k, ::k]
        return replace(btf, values=btf.values[:, ::k, ::k].contiguous(), mask=mask), (0, h, 0, w, k)
    if size <= 0 or (h <= size and w <= size):
        return btf, (0, h, 0, w)
    y0, x0 = max(0, (h - size) // 2), max(0, (w - size) // 2)
    box = (y0, min(h, y0 + size), x0, min(w, x0 + size))
    return btf.crop(*box), box


def run_capture(
    label: str,
    basis: str,
    *,
    crop: int,
    gain: str,
    sample: str = "crop",
    robust: bool = False,
    folds: int = FOLDS,
    light_errors: int | None = None,
) -> dict:
    """Every withheld photo's estimate for one capture and basis (``light_errors``: the
    files hold the error model of that many modes, and the search uses it)."""
    btf = read(shared_data_dir() / CAPTURES[label])
    btf, box = _crop(btf, crop, sample)
    rows, sizes = [], []
    start = time.perf_counter()
    with tempfile.TemporaryDirectory(prefix="inverse-") as tmp:
        for f, (fit_idx, held_idx) in enumerate(stratified_folds(btf.light_dirs, folds)):
            path = Path(tmp) / f"fold{f}.btfc"
            fit = btf.select_lights(fit_idx)
            # auto goes through the front door (its cross-validation); a fixed basis is encoded
            # there too when the file gets an error model (the front door's post-step)
            if basis == "auto" or light_errors is not None:
                rep = compress(
                    fit, path, quant="u8", quiet=True, light_errors=light_errors, **BASES[basis]
                )
            else:
                rep = encode(fit, path, quant="u8", quiet=True, **BASES[basis])
            # the file's bytes and those of its error model
            sizes.append([path.stat().st_size, (rep or {}).get("light_errors_bytes", 0)])
            est = LightEstimator(open_compressed(path), grid=GRID)
            for i in held_idx:
                e = est.estimate(btf.values[i].to(torch.float64), gain=gain, robust=robust)
                truth = btf.light_dirs[i]
                err = float(angular_error_deg(e.direction, truth))
                unit = (truth / truth.norm()).to(torch.float64)
                noise_tau = e.tolerance - e.model_tolerance
                elev = 90.0 - math.degrees(math.acos(max(-1.0, min(1.0, float(truth[2])))))
                rows.append(
                    {
                        "light": int(i),
                        "fold": f,
                        "truth": truth.tolist(),
                        "truth_elevation_deg": elev,
                        "truth_azimuth_deg": math.degrees(math.atan2(truth[1], truth[0])),
                        "error_deg": err,
                        # F(truth) / F_min - 1: the truth is in the region iff this <= tau
                        "truth_excess": float(est.excess(unit[None])[0]),
                        "noise_tolerance": noise_tau,
                        "radius_profile": est.region_radius([noise_tau + t for t in TAUS]),
                        **e.to_dict(),
                    }
                )
    return {
        "capture": label,
        "basis": method_label(basis, light_errors),
        "light_errors": light_errors,
        "crop": list(box),
        "sample": sample,
        "lights": btf.num_lights,
        "gain": gain,
        "robust": robust,
        "seconds": time.perf_counter() - start,
        "file_bytes": sizes,
        "rows": rows,
    }


def method_label(basis: str, light_errors: int | None) -> str:
    """``"hsh 3"``, or ``"hsh 3 + errors 16"`` with the file's error model."""
    return basis if light_errors is None else f"{basis} + errors {light_errors}"


def smaller_radius(results: list[dict]) -> dict:
    """Per withheld photo, the estimate of whichever of ``results`` (one capture, several
    files of it, the same folds) reports the smaller uncertainty radius at the code's
    tolerance: what ``btfcompress light A.btfc B.btfc PHOTO`` does. Reads no truth."""
    rows = []
    by_light = [{r["light"]: (r, res) for r in res["rows"]} for res in results]
    for light in by_light[0]:
        cands = [b[light] for b in by_light]
        row, res = cands[
            smallest_uncertainty([radius_at(r, _model_tolerance(x)) for r, x in cands])
        ]
        rows.append({**row, "picked": res["basis"]})
    first = results[0]
    return {
        "capture": first["capture"],
        "basis": " or ".join(r["basis"] for r in results) + " (smaller radius)",
        "light_errors": first.get("light_errors"),
        "derived": True,
        "seconds": sum(r["seconds"] for r in results),
        "rows": rows,
    }


def _model_tolerance(result: dict) -> float:
    return MODEL_TOLERANCE if result.get("light_errors") is None else ERROR_MODEL_TOLERANCE


def _quantile(values: list[float], q: float) -> float:
    return float(torch.quantile(torch.tensor(values, dtype=torch.float64), q))


def calibrate(results: list[dict], level: float = LEVEL) -> float:
    """The smallest recorded model tolerance at which the error of at least ``level`` of
    these withheld photos is within their region's radius (:data:`TAUS`)."""
    rows = [r for res in results for r in res["rows"]]
    if not rows:
        return math.nan
    for k, tau in enumerate(TAUS):
        within = sum(r["error_deg"] <= r["radius_profile"][k] for r in rows)
        if within >= level * len(rows):
            return tau
    return math.inf


def radius_at(row: dict, tau: float) -> float:
    """A photo's region radius at model tolerance ``tau``: the recorded radius at the
    smallest recorded tolerance >= ``tau`` (so never smaller than the exact one)."""
    for t, r in zip(TAUS, row["radius_profile"]):
        if t >= tau * (1 - 1e-5):  # TAUS are rounded to 6 digits
            return r
    return 180.0


def coverage(results: list[dict], level: float = LEVEL) -> list[dict]:
    """Per capture (its bases pooled): the tolerance calibrated on the **other** captures,
    how often the truth is in the region and the error within its radius, and the radius."""
    out = []
    for label in dict.fromkeys(r["capture"] for r in results):
        own = [r for r in results if r["capture"] == label]
        tau = calibrate([r for r in results if r["capture"] != label], level)
        rows = [row for r in own for row in r["rows"]]
        inside = [row["truth_excess"] <= row["noise_tolerance"] + tau for row in rows]
        radii = [radius_at(row, tau) for row in rows]
        within = [row["error_deg"] <= rad for row, rad in zip(rows, radii)]
        out.append(
            {
                "capture": label,
                "photos": len(rows),
                "tolerance_others": tau,
                "in_region": sum(inside) / len(rows),
                "within_radius": sum(within) / len(rows),
                "median_radius_deg": _quantile(radii, 0.5),
                # F(truth) > F(estimate): the search found a better fit than the truth, so
                # the error is the model's (or the light file's), not the search's
                "truth_fits_worse": sum(row["truth_excess"] > 0 for row in rows) / len(rows),
            }
        )
    return out


def summarize(result: dict) -> dict:
    errs = [r["error_deg"] for r in result["rows"]]
    # the radius at the code's tolerance, from the recorded profile (a cached result
    # re-tabulated after MODEL_TOLERANCE changed stays consistent)
    unc = [(r["error_deg"], radius_at(r, _model_tolerance(result))) for r in result["rows"]]
    within = [e <= u for e, u in unc if u is not None]
    low = [r["error_deg"] for r in result["rows"] if r["truth_elevation_deg"] < LOW_DEG]
    high = [r["error_deg"] for r in result["rows"] if r["truth_elevation_deg"] >= LOW_DEG]
    jack = [r["jackknife_deg"] for r in result["rows"] if r.get("jackknife_deg") is not None]
    return {
        "capture": result["capture"],
        "basis": result["basis"],
        "photos": len(errs),
        "median_deg": _quantile(errs, 0.5),
        "p95_deg": _quantile(errs, 0.95),
        "worst_deg": max(errs),
        "median_low_deg": _quantile(low, 0.5) if low else None,
        "median_high_deg": _quantile(high, 0.5) if high else None,
        "within_uncertainty": sum(within) / len(within) if within else None,
        "median_uncertainty_deg": _quantile([u for _, u in unc if u is not None], 0.5)
        if within
        else None,
        "median_jackknife_deg": _quantile(jack, 0.5) if jack else None,
    }


def figure(results: list[dict], basis: str, path: Path) -> None:
    plt = pyplot()
    chosen = [r for r in results if r["basis"] == basis]
    n = len(chosen)
    cols = min(4, n)
    rows = -(-n // cols)
    fig, axes = plt.subplots(
        rows, cols, subplot_kw={"projection": "polar"}, figsize=(3.2 * cols, 3.4 * rows)
    )
    axes = [axes] if n == 1 else list(getattr(axes, "flat", axes))
    sc = None
    for ax, res in zip(axes, chosen):
        phi = [math.radians(r["truth_azimuth_deg"]) for r in res["rows"]]
        theta = [90.0 - r["truth_elevation_deg"] for r in res["rows"]]
        err = [r["error_deg"] for r in res["rows"]]
        sc = ax.scatter(phi, theta, c=err, cmap="viridis", vmin=0, vmax=6, s=14)
        ax.set_ylim(0, 90)
        ax.set_yticks([30, 60, 90])
        ax.set_yticklabels(["30", "60", "90"], fontsize=6)
        ax.tick_params(labelsize=6)
        med = _quantile(err, 0.5)
        ax.set_title(f"{res['capture']}\nmedian {med:.2f} deg", fontsize=8)
    for ax in axes[n:]:
        ax.set_visible(False)
    if sc is not None:
        cb = fig.colorbar(sc, ax=axes[:n], shrink=0.6)
        cb.set_label("angular error (deg), clipped at 6")
    fig.suptitle(
        f"{basis}: error of each withheld light on the dome (radius = angle from the normal)",
        fontsize=9,
    )
    with atomic_file(path) as tmp:
        fig.savefig(tmp, dpi=110, format="png")
    plt.close(fig)


def surface_figure(
    label: str, basis: str, path: Path, *, crop: int, gain: str, sample: str = "crop", photos=4
):
    """The residual ``F`` over the hemisphere for the first ``photos`` withheld photos of
    fold 0 (``log10 F / F_min``; red +: the light file's direction, white x: the estimate)."""
    btf = read(shared_data_dir() / CAPTURES[label])
    btf, _ = _crop(btf, crop, sample)
    fit_idx, held_idx = stratified_folds(btf.light_dirs, FOLDS)[0]
    plt = pyplot()
    fig, axes = plt.subplots(
        1, photos, subplot_kw={"projection": "polar"}, figsize=(3.4 * photos, 3.6)
    )
    with tempfile.TemporaryDirectory(prefix="inverse-") as tmp:
        file = Path(tmp) / "fold0.btfc"
        (compress if basis == "auto" else encode)(
            btf.select_lights(fit_idx), file, quant="u8", quiet=True, **BASES[basis]
        )
        est = LightEstimator(open_compressed(file), grid=GRID)
        for ax, i in zip(list(getattr(axes, "flat", [axes])), held_idx[:photos]):
            e = est.estimate(btf.values[i].to(torch.float64), gain=gain)
            d = est.grid_dirs
            rel = (1.0 + est.excess(d)).clamp(min=1e-12).log10()  # log10 F / F_min
            theta = torch.rad2deg(torch.acos(d[:, 2].clamp(-1, 1)))
            sc = ax.scatter(torch.atan2(d[:, 1], d[:, 0]), theta, c=rel, s=2, cmap="viridis")
            t = btf.light_dirs[i] / btf.light_dirs[i].norm()
            ax.plot([math.atan2(t[1], t[0])], [math.degrees(math.acos(t[2]))], "r+", ms=12)
            w = e.direction
            ax.plot([math.atan2(w[1], w[0])], [math.degrees(math.acos(w[2]))], "wx", ms=9)
            err = float(angular_error_deg(w, t))
            ax.set_ylim(0, 90)
            ax.set_yticks([30, 60, 90])
            ax.tick_params(labelsize=6)
            ax.set_title(f"light {i}: error {err:.1f} deg", fontsize=8)
            fig.colorbar(sc, ax=ax, shrink=0.6).set_label("log10 F / F_min", fontsize=7)
    fig.suptitle(f"{label}, {basis}: the residual over the hemisphere", fontsize=9)
    with atomic_file(path) as tmp_png:
        fig.savefig(tmp_png, dpi=90, format="png")
    plt.close(fig)


def markdown(summaries: list[dict], overall: dict, settings: dict) -> str:
    lines = [
        "# Light direction of withheld photos (eval.inverse)",
        "",
        f"Command: `python -m eval.inverse -o DIR --crop {settings['crop']} "
        f"--sample {settings['sample']} --gain {settings['gain']}`. Stratified {FOLDS}-fold "
        "over the lights; each fold's fitted lights encoded with `--quant u8`; every withheld "
        f"photo's light estimated from the file (gain model `{settings['gain']}`); "
        + (
            "whole images"
            if not settings["crop"]
            else f"the whole image, every k-th texel (about {settings['crop']} x "
            f"{settings['crop']} texels; Loewenkopf whole)"
            if settings["sample"] == "stride"
            else f"crop: the central {settings['crop']} x {settings['crop']} texels "
            "(Loewenkopf whole)"
        )
        + ". Error: the angle to the light file's direction.",
        "",
        "| capture | basis | photos | median (deg) | 95th pct (deg) | worst (deg) | "
        f"median below / above {LOW_DEG:.0f} deg elevation | "
        "median jackknife sigma (deg) | median uncertainty (deg) | error <= uncertainty |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for s in summaries:
        within = (
            "-" if s["within_uncertainty"] is None else f"{100 * s['within_uncertainty']:.0f} %"
        )
        sig = "-" if s["median_uncertainty_deg"] is None else f"{s['median_uncertainty_deg']:.2f}"
        jk = "-" if s["median_jackknife_deg"] is None else f"{s['median_jackknife_deg']:.2f}"
        lo = "-" if s["median_low_deg"] is None else f"{s['median_low_deg']:.2f}"
        hi = "-" if s["median_high_deg"] is None else f"{s['median_high_deg']:.2f}"
        lines.append(
            f"| {s['capture']} | {s['basis']} | {s['photos']} | {s['median_deg']:.2f} | "
            f"{s['p95_deg']:.2f} | {s['worst_deg']:.2f} | {lo} / {hi} | {jk} | {sig} | {within} |"
        )
    lines += ["", "Over all captures (every withheld photo pooled):", ""]
    lines += [
        "| basis | photos | median (deg) | 95th pct (deg) | worst (deg) |",
        "|---|---|---|---|---|",
    ]
    for basis, o in overall.items():
        lines.append(
            f"| {basis} | {o['photos']} | {o['median_deg']:.2f} | {o['p95_deg']:.2f} | "
            f"{o['worst_deg']:.2f} |"
        )
    for group, cal in settings.get("calibrations", {}).items():
        lines += [
            "",
            f"Uncertainty, {group} ({', '.join(cal['methods'])}): "
            f"`uncertainty_deg`, the radius of the region "
            "`F <= (1 + tau) F_min`, `tau` = the white-noise term + the model tolerance): "
            f"the code's tolerance is {cal['code_tolerance']:g} ("
            + ("`MODEL_TOLERANCE`" if group.startswith("plain") else "`ERROR_MODEL_TOLERANCE`")
            + "); calibrated on every photo "
            "here (the smallest recorded tolerance at which the error of "
            f"{100 * LEVEL:.0f} % of the photos is within the radius, pooled) it is "
            f"**{cal['tolerance_all']:.4g}**. Per capture, the "
            "tolerance calibrated on the *other* captures, and how often the truth then lies "
            "in the region and the error within its radius (bases pooled):",
            "",
            "| capture | photos | tolerance from the others | truth in region | "
            "error <= radius | median radius (deg) | F(truth) > F(estimate) |",
            "|---|---|---|---|---|---|---|",
        ]
        for c in cal["per_capture"]:
            lines.append(
                f"| {c['capture']} | {c['photos']} | {c['tolerance_others']:.4g} | "
                f"{100 * c['in_region']:.0f} % | {100 * c['within_radius']:.0f} % | "
                f"{c['median_radius_deg']:.2f} | {100 * c['truth_fits_worse']:.0f} % |"
            )
        lines.append(
            f"| all (each capture left out in turn) | {cal['photos']} | - | "
            f"{100 * cal['in_region']:.0f} % | {100 * cal['within_radius']:.0f} % | - | - |"
        )
    lines += ["", "![errors on the dome](inverse_dome.png)", ""]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m eval.inverse", description=__doc__.split("\n")[0])
    ap.add_argument("-o", "--output", required=True, type=Path)
    ap.add_argument("--captures", nargs="*", default=list(CAPTURES), choices=list(CAPTURES))
    ap.add_argument("--bases", nargs="*", default=list(BASES), choices=list(BASES))
    ap.add_argument(
        "--crop",
        type=int,
        default=128,
        help="texels per side: the central crop's size, or with --sample stride the whole "
        "image's per-side sample count (at least); 0: whole images",
    )
    ap.add_argument(
        "--sample",
        default="stride",
        choices=["crop", "stride"],
        help="stride (default): the whole image, every k-th texel in both axes (k = "
        "floor(sqrt(H W) / crop)), as a user's photo shows the whole surface; crop: the "
        "central --crop x --crop texels (the protocol before)",
    )
    ap.add_argument("--gain", default="none", choices=["grey", "colour", "none"])
    ap.add_argument("--robust", action="store_true", help="Cauchy reweighting of residuals")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument(
        "--cached-only",
        action="store_true",
        help="tabulate only the captures and bases already in DIR/cache (compute nothing)",
    )
    ap.add_argument(
        "--surfaces",
        nargs="*",
        default=[],
        choices=list(CAPTURES),
        metavar="CAPTURE",
        help="also plot the residual over the hemisphere for 4 withheld photos of each "
        "(DIR/surface_<capture>.png, the first basis)",
    )
    ap.add_argument(
        "--light-errors",
        nargs="*",
        default=["off"],
        metavar="K",
        help="encode each fold's file with the error model of K modes (EncodeSettings."
        "light_errors) and estimate with it; 'off': plain least squares (default); several "
        "values: each is a method of the table",
    )
    args = ap.parse_args(argv)
    try:
        errors_list = [None if v == "off" else int(v) for v in args.light_errors]
    except ValueError:
        ap.error(f"--light-errors: expected integers or 'off', got {args.light_errors}")
    torch.set_num_threads(args.threads)
    out = args.output
    out.mkdir(parents=True, exist_ok=True)
    for label in args.surfaces:
        name = label.replace(" ", "_")
        surface_figure(
            label,
            args.bases[0],
            out / f"surface_{name}.png",
            crop=args.crop,
            gain=args.gain,
            sample=args.sample,
        )
        print(f"wrote {out / f'surface_{name}.png'}", flush=True)
    cache = out / "cache"
    cache.mkdir(parents=True, exist_ok=True)
    results = []
    methods = [(b, k) for k in errors_list for b in args.bases]
    for label in args.captures:
        for basis, k in methods:
            robust = "-robust" if args.robust else ""
            errs = "" if k is None else f"-errors{k}"
            samp = "" if args.sample == "crop" else f"-{args.sample}"
            key = f"{label}-{basis}-crop{args.crop}{samp}-{args.gain}{robust}{errs}-{CACHE_VERSION}"
            key = key.replace(" ", "_").replace("+", "p")
            path = cache / f"{key}.json"
            if path.is_file():
                res = json.loads(path.read_text())
            elif args.cached_only:
                continue
            else:
                res = run_capture(
                    label,
                    basis,
                    crop=args.crop,
                    gain=args.gain,
                    sample=args.sample,
                    robust=args.robust,
                    light_errors=k,
                )
                with atomic_file(path) as tmp:
                    Path(tmp).write_text(json.dumps(res))
            s = summarize(res)
            print(
                f"{label:20s} {res['basis']:22s} median {s['median_deg']:.2f}  "
                f"p95 {s['p95_deg']:.2f}  worst {s['worst_deg']:.2f} deg  ({res['seconds']:.0f} s)",
                flush=True,
            )
            results.append(res)
    # the smaller-radius choice between the bases' files of each capture (light A B PHOTO)
    derived = []
    if len(args.bases) > 1:
        for label in args.captures:
            for k in errors_list:
                own = [r for r in results if r["capture"] == label and r.get("light_errors") == k]
                if len(own) == len(args.bases):
                    derived.append(smaller_radius(own))
    summaries = [summarize(r) for r in results + derived]
    overall = {}
    labels = [method_label(b, k) for b, k in methods] + [r["basis"] for r in derived]
    for basis in dict.fromkeys(labels):
        errs = [
            row["error_deg"] for r in results + derived if r["basis"] == basis for row in r["rows"]
        ]
        if errs:
            overall[basis] = {
                "photos": len(errs),
                "median_deg": _quantile(errs, 0.5),
                "p95_deg": _quantile(errs, 0.95),
                "worst_deg": max(errs),
            }
    settings = {
        "crop": args.crop,
        "sample": args.sample,
        "gain": args.gain,
        "robust": args.robust,
        "folds": FOLDS,
    }
    # the uncertainty's calibration, apart for plain least squares and the error model
    settings["calibrations"] = {}
    groups = (
        ("plain", MODEL_TOLERANCE, results),
        ("errors", ERROR_MODEL_TOLERANCE, results),
        ("plain, smaller radius", MODEL_TOLERANCE, derived),
        ("errors, smaller radius", ERROR_MODEL_TOLERANCE, derived),
    )
    for group, tol, pool in groups:
        plain = group.startswith("plain")
        own = [r for r in pool if (r.get("light_errors") is None) == plain]
        if len({r["capture"] for r in own}) > 1:
            per = coverage(own)
            n = sum(c["photos"] for c in per)
            settings["calibrations"][group] = {
                "code_tolerance": tol,
                "methods": sorted({r["basis"] for r in own}),
                "tolerance_all": calibrate(own),
                "per_capture": per,
                "photos": n,
                "in_region": sum(c["in_region"] * c["photos"] for c in per) / n,
                "within_radius": sum(c["within_radius"] * c["photos"] for c in per) / n,
            }
    doc = {"settings": settings, "summary": summaries, "overall": overall, "results": results}
    with atomic_file(out / "inverse.json") as tmp:
        Path(tmp).write_text(json.dumps(doc, allow_nan=False))
    with atomic_file(out / "inverse.md") as tmp:
        Path(tmp).write_text(markdown(summaries, overall, settings))
    if results:
        figure(results, results[0]["basis"], out / "inverse_dome.png")
    for basis, o in overall.items():
        print(
            f"OVERALL {basis}: median angular error {o['median_deg']:.2f} deg over "
            f"{o['photos']} withheld photos (p95 {o['p95_deg']:.2f}, worst {o['worst_deg']:.2f})"
        )
    for group, cal in settings["calibrations"].items():
        print(
            f"UNCERTAINTY ({group}: {', '.join(cal['methods'])}): model tolerance calibrated "
            f"on all photos {cal['tolerance_all']:.4g} "
            f"(code: {cal['code_tolerance']:g}); each capture left out in turn: truth in the "
            f"{100 * LEVEL:.0f} % region for {100 * cal['in_region']:.0f} %, error <= radius "
            f"for {100 * cal['within_radius']:.0f} % of {cal['photos']} photos"
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
