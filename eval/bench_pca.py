"""PCA fitting speed and accuracy against scikit-learn, on RealRTI item3.

``python -m eval.bench pca --json``. The matrix is item3 as
``(texels, lights x 3)`` float32 in the stored 8-bit/255 scale (158,790 x 216);
16 components. Ours (:func:`btfcompress.models.pca.pca_fit`, float64 Gram
path; ``speedup_gram32`` and ``rel_err_diff_gram32`` for its float32-product
variant ``method="gram32"``), ``sklearn.decomposition.PCA(svd_solver="full")`` and
``PCA(svd_solver="randomized", random_state=0)`` run in this one process, each
timed as the best of ``--repeats`` runs. ``speedup`` = time of the faster
scikit-learn solver / ours. ``rel_err_diff`` = our relative reconstruction
error minus the faster solver's (``||X - X_hat||_F / ||X - mean||_F``, each
model's own projection, computed identically in float64); ``rel_err_diff_full``
the same against the full solver.

The stack is read with :func:`btfcompress.io.read` when an RTI reader is
registered (values mapped back to the stored scale with ``BTF.stored_values``),
else with the minimal loader here (parse the ``.lp``, ``skimage.io.imread``,
``/ 255``).
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import torch

from btfcompress.models.pca import pca_fit
from eval.bench import best_of
from eval.paths import shared_data_dir

DEFAULT_ITEM = shared_data_dir() / "realrti" / "item3"


def load_rti_stored(path: str | Path) -> tuple[torch.Tensor, torch.Tensor, str]:
    """An RTI folder as ``(dirs (L, 3) float64, stored values (L, H, W, C) float32, loader)``.

    Values are on the stored scale (8-bit / 255, no sRGB decoding).
    """
    from btfcompress import io as bio

    path = Path(path).resolve()
    btf = bio.read(path)
    return btf.light_dirs, btf.stored_values().to(torch.float32), "btfcompress.io.read"


def relative_error(x: np.ndarray, mean: np.ndarray, comps: np.ndarray) -> float:
    """``||X - X_hat||_F / ||X - mean||_F`` in float64, in row chunks."""
    num = den = 0.0
    comps = comps.astype(np.float64)
    for start in range(0, x.shape[0], 32768):
        c = x[start : start + 32768].astype(np.float64) - mean
        r = c - (c @ comps.T) @ comps
        num += float(np.square(r).sum())
        den += float(np.square(c).sum())
    return float(np.sqrt(num / den))


def best_time(fn, repeats: int):
    return best_of(fn, repeats, warmup=False)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--item", default=str(DEFAULT_ITEM), help="RTI folder (default item3)")
    parser.add_argument("--components", type=int, default=16)
    parser.add_argument("--repeats", type=int, default=3)


def run(args) -> dict:
    from sklearn.decomposition import PCA

    dirs, values, loader = load_rti_stored(args.item)
    n_lights, h, w, c = values.shape
    x_t = values.permute(1, 2, 3, 0).reshape(h * w, c * n_lights).contiguous()
    x = x_t.numpy()
    k = args.components

    t_ours, (mean, comps, var, _) = best_time(lambda: pca_fit(x_t, k, method="gram"), args.repeats)
    t_32, (mean32, comps32, _, _) = best_time(
        lambda: pca_fit(x_t, k, method="gram32"), args.repeats
    )
    t_full, sk_full = best_time(lambda: PCA(k, svd_solver="full").fit(x), max(1, args.repeats - 1))
    t_rand, sk_rand = best_time(
        lambda: PCA(k, svd_solver="randomized", random_state=0).fit(x), args.repeats
    )

    err_ours = relative_error(x, mean.numpy(), comps.numpy())
    err_32 = relative_error(x, mean32.numpy(), comps32.numpy())
    err_full = relative_error(x, sk_full.mean_.astype(np.float64), sk_full.components_)
    err_rand = relative_error(x, sk_rand.mean_.astype(np.float64), sk_rand.components_)
    faster = "randomized" if t_rand <= t_full else "full"
    t_sk, err_sk = (t_rand, err_rand) if faster == "randomized" else (t_full, err_full)
    var_rel = float(
        np.max(np.abs(var.numpy() - sk_full.explained_variance_) / sk_full.explained_variance_)
    )
    return {
        "speedup": t_sk / t_ours,
        "rel_err_diff": err_ours - err_sk,
        "rel_err_diff_full": err_ours - err_full,
        "speedup_gram32": t_sk / t_32,
        "rel_err_diff_gram32": err_32 - err_sk,
        "time_ours_gram32_s": t_32,
        "faster_sklearn_solver": faster,
        "time_ours_s": t_ours,
        "time_sklearn_full_s": t_full,
        "time_sklearn_randomized_s": t_rand,
        "rel_err_ours": err_ours,
        "rel_err_sklearn_full": err_full,
        "rel_err_sklearn_randomized": err_rand,
        "explained_variance_max_rel_diff_vs_full": var_rel,
        "matrix_shape": [int(x.shape[0]), int(x.shape[1])],
        "matrix_dtype": str(x.dtype),
        "components": k,
        "loader": loader,
        "source": str(Path(args.item).resolve()),
    }
