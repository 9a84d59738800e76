"""PCA of the per-texel light functions: the data-driven light model ``"pca"``.

PCA is a **light model** (:class:`PCAModel`, kind ``"pca"``, built through
``build_light_model("pca", ...)``), not a :class:`~btfcompress.bases.Basis`:
it has a mean, it can couple the colour channels (joint RGB), and it is
defined by the data rather than by a formula, so it does not fit the per-channel
``evaluate(dirs)`` contract.

Model
-----
Texel vectors: joint RGB (default) stacks a texel's ``C`` light functions into
one vector of length ``D = C * L`` (channel-major: entry ``c * L + l``) with one
eigenbasis and ``k = num_coeffs`` latents per texel; per channel
(``joint=False``) each channel has its own eigenbasis over ``D = L`` and ``k``
latents, ``C * k`` in all. The data are centred (the mean is stored); the
eigenbasis is the float64 eigendecomposition of the centred Gram matrix
``(X - mu)^T (X - mu)`` (``D x D``, 216 x 216 for 72 RGB lights), accumulated
over row chunks in float64 (one reused buffer), so any number
of texels costs one pass (``method="gram"``); ``method="svd"`` takes the float64
thin SVD of the centred matrix instead (the default ``"auto"`` uses it when ``T < 4 D``). Either way
float32 input gives float64-accurate components. Signs are deterministic: each
component's largest-magnitude loading (first on ties) is positive. The
explained variances (eigenvalue / (T - 1), as scikit-learn reports them) and
the total variance are kept.

Clustered (local) PCA, ``clusters=G > 1``: k-means (k-means++ seeding from
``seed``, Lloyd iterations) on the texels' coordinates in the global joint
PCA, then one mean and eigenbasis per cluster and block. The **cluster index
is the last latent column** (``P = blocks * k + 1``), stored as a float holding
an integer; :attr:`PCAModel.index_columns` names it, so a codec must keep it
exact (uniform 8-bit quantisation over ``[0, G - 1]`` does so for
``G <= 255``). Decoding rounds it. Encoding new values assigns each texel to the
cluster whose subspace reconstructs it best.

Evaluation at new light directions
----------------------------------
An eigenvector is known only at the measured lights. It (and the mean) is
extended to every direction by a ridge least-squares fit, per channel, in an
analytic basis over the measured lights: by default legendre-fourier with the
constant term, of the largest order ``K <= 8`` with ``(K + 1)^2 + 1 <= L / 2``
coefficients (order 4 for 58 or 72 lights), ridge ``1e-3``
(``extension=`` takes any basis config, e.g. ``{"name": "hsh", "order": 4}``),
or relight's RBF interpolant, ``{"name": "rbf", "sigma": 0.125}``
(:class:`RBFExtension`: normalised Gaussians ``exp(-|l - l_i|^2 / sigma^2)``
over the measured lights, weights under 0.001 dropped and the rest
renormalised; the interpolation of relight's ``rbf`` type, so such a file
exports to relight's format as it decodes). ``--basis auto`` chooses the extension
by leave-one-out among :data:`btfcompress.strategies.candidates.PCA_EXTENSIONS`
(the default and hsh orders 2-5; docs/auto.md).
:meth:`PCAModel.decode` uses the **exact** eigenvectors at every requested
direction that equals a measured light (to ``1e-9``) and the extension
elsewhere, so decoding at the measured lights is exactly the PCA
reconstruction, and relighting or held-out lights work too. The extension is
recomputed from the stored components when a model is rebuilt, so it costs
no bytes.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import torch

from ..bases.base import basis_from_config, check_dirs
from ..bases.legendre_fourier import LegendreFourier
from ..core.directions import unit
from ..core.principal import fix_signs, gram_pca, principal_axes
from ..fit import FitOperator, check_finite
from ..infra.errors import BtfError
from ..infra.progress import progress
from .base import LightModel, PlaneLayout, register_model

__all__ = ["PCAModel", "RBFExtension", "kmeans", "pca_fit"]

#: Rows per float64 chunk of the Gram accumulation (16384 x 216 doubles: 28 MB).
CHUNK_ROWS = 16384

#: Column blocks of the upper-triangle Gram product (:func:`_shifted_gram`).
GRAM_BLOCKS = 3

#: The ``method`` values of :func:`pca_fit` and :class:`PCAModel`.
METHODS = ("auto", "gram", "gram32", "svd")

#: The highest order of the automatic extension basis.
MAX_EXTENSION_ORDER = 8

#: Two directions closer than this are the same light.
#: (2e-4: a compact file stores its light directions within 1e-4 rad, and a light
#: that close to a measured one is that light.)
MATCH_TOL = 2e-4

#: relight's default RBF width (``relight-cli -S``, "for ~100 images").
RBF_SIGMA = 0.125


class RBFExtension:
    """relight's RBF interpolation over the measured lights, as a basis of ``L`` functions.

    ``evaluate(dirs)`` ``(N, L)``: at the unit direction ``d``, ``w_i = exp(-|d - l_i|^2 /
    sigma^2)``, normalised to sum 1, those ``<= 0.001`` set to 0 and the rest
    renormalised (relight's ``src/rti.cpp`` ``lightWeightsRbf`` and
    ``js/relight-core.js`` ``computeLightWeightsRbf``). The extended function is
    ``sum_i w_i(d) f(l_i)``: its values at the lights are its coefficients.

    >>> ext = RBFExtension(torch.eye(3, dtype=torch.float64), 0.5)
    >>> ext.evaluate(torch.tensor([[0.0, 0.0, 1.0]], dtype=torch.float64)).tolist()
    [[0.0, 0.0, 1.0]]
    """

    name = "rbf"

    def __init__(self, lights: torch.Tensor, sigma: float):
        if not (isinstance(sigma, int | float) and math.isfinite(sigma) and sigma > 0):
            raise BtfError(f"pca: extension rbf: sigma must be a number > 0, got {sigma!r}")
        self.lights = unit(lights.to(torch.float64))
        self.sigma = float(sigma)

    @property
    def num_coeffs(self) -> int:
        return int(self.lights.shape[0])

    def evaluate(self, dirs: torch.Tensor) -> torch.Tensor:
        d = unit(dirs.to(torch.float64))
        d2 = torch.cdist(d, self.lights, compute_mode="donot_use_mm_for_euclid_dist").square()
        w = torch.exp(-d2 / self.sigma**2)
        w = w / w.sum(dim=1, keepdim=True)
        w = torch.where(w > 0.001, w, torch.zeros_like(w))
        return w / w.sum(dim=1, keepdim=True)


def pca_fit(
    x: torch.Tensor, num_coeffs: int, *, method: str = "auto"
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """Centred PCA of the rows of ``x`` in float64, with deterministic signs.

    Parameters
    ----------
    x : (T, D) torch.Tensor
        Any floating dtype; never copied whole to float64 on the Gram path.
    num_coeffs : int
        k, ``1 <= k <= D``.
    method : {"auto", "gram", "gram32", "svd"}
        ``"gram32"``: the Gram path with float32 chunk products (the chunks
        centred on a float32 shift, their Gram matrices summed in float64):
        fewer bytes and faster BLAS, components accurate to about ``1e-5``
        (float32, as scikit-learn's on float32 input) instead of float64.

    Returns
    -------
    mean : (D,) torch.Tensor, float64
    components : (k, D) torch.Tensor, float64
        Orthonormal rows, by decreasing variance; largest-magnitude loading positive.
    explained_variance : (k,) torch.Tensor, float64
        Eigenvalues of the covariance, ``/ (T - 1)``.
    total_variance : () torch.Tensor, float64
        Sum of all ``D`` eigenvalues, ``/ (T - 1)``.

    >>> x = torch.tensor([[0.0, 0.0], [2.0, 0.0], [0.0, 1.0], [2.0, 1.0]])
    >>> mean, comps, var, total = pca_fit(x, 1)
    >>> mean.tolist(), comps.tolist(), round(float(var[0]), 6), round(float(total), 6)
    ([1.0, 0.5], [[1.0, 0.0]], 1.333333, 1.666667)
    """
    if x.ndim != 2:
        raise BtfError(f"pca: expected a (T, D) matrix, got {tuple(x.shape)}")
    t, d = x.shape
    if not 1 <= num_coeffs <= d:
        raise BtfError(f"pca: num_coeffs must be in 1..{d} (the vector length), got {num_coeffs}")
    if t < 2:
        raise BtfError(f"pca: needs at least 2 texels, got {t}")
    if method not in METHODS:
        raise BtfError(f"pca: method must be one of {', '.join(METHODS)}, got {method!r}")
    if method == "svd" or (method == "auto" and t < 4 * d):
        xd = x.to(torch.float64)
        mean = xd.mean(dim=0)
        s, vh = principal_axes(xd - mean)
        eig = s.square()
        vecs = vh[:num_coeffs]
        total = eig.sum()
    else:
        # One pass: Gram of (x - shift), shift = mean of the first chunk (keeps
        # the cancellation of the mean correction small), then centre exactly.
        shift = x[: min(t, 1024)].to(torch.float64).mean(dim=0)
        if method == "gram32":  # a float32 shift: then x - shift is the float32 centring
            shift = shift.to(torch.float32).to(torch.float64)
        dtype = torch.float32 if method == "gram32" else torch.float64
        gram, total_sum = _shifted_gram(x.detach(), shift, dtype)
        # the centring, eigendecomposition and signs: the NumPy core the NumPy engine uses
        mean, vecs, eig, total = (
            torch.from_numpy(np.asarray(v))
            for v in gram_pca(gram.numpy(), total_sum.numpy(), shift.numpy(), t, num_coeffs)
        )
    vecs = fix_signs(vecs)
    return mean, vecs.contiguous(), eig[:num_coeffs] / (t - 1), total / (t - 1)


def _shifted_gram(
    x: torch.Tensor, shift: torch.Tensor, dtype: torch.dtype = torch.float64
) -> tuple[torch.Tensor, torch.Tensor]:
    """``(x - shift)^T (x - shift)`` and the column sums of ``x - shift``, float64 results.

    Row chunks are shifted into one reused buffer of ``dtype`` (no temporaries, no
    fresh pages per chunk): a plain copy (the exact conversion to ``dtype``) and
    an in-place subtraction in ``dtype``, which rounds like ``torch.sub`` of the
    mixed dtypes (bit for bit) but about 1.2x faster. The product is symmetric, so only
    its upper triangle is multiplied, as :data:`GRAM_BLOCKS` column blocks
    (``G[a:b, a:] += B[:, a:b]^T B[:, a:]``: two thirds of the multiply-adds
    for 3 blocks; a ``syrk`` in torch's own BLAS, on torch's threads), and then
    mirrored: the result is exactly symmetric. With float64 each chunk is float64
    arithmetic on the input values, as before. (numpy's ``b.T @ b`` would be a
    ``syrk``, but its BLAS threads beside torch's stalled it 5-10x on a loaded
    2-core machine.)
    """
    t, d = x.shape
    gram = torch.zeros(d, d, dtype=torch.float64)
    total = torch.zeros(d, dtype=torch.float64)
    buf = torch.empty(min(t, CHUNK_ROWS), d, dtype=dtype)
    s = shift.to(dtype)
    blocks = max(1, min(GRAM_BLOCKS, d // 32))  # narrow blocks lose BLAS efficiency
    edges = [round(i * d / blocks) for i in range(blocks + 1)]
    for start in range(0, t, CHUNK_ROWS):
        chunk = x[start : start + CHUNK_ROWS]
        b = buf[: chunk.shape[0]]
        if chunk.dtype.itemsize > b.dtype.itemsize:  # float64 into gram32: one rounding
            torch.sub(chunk, s, out=b)
        else:
            b.copy_(chunk)  # exact
            b.sub_(s)
        for a0, a1 in zip(edges[:-1], edges[1:]):
            if dtype == torch.float64:
                gram[a0:a1, a0:].addmm_(b[:, a0:a1].T, b[:, a0:])
            else:
                gram[a0:a1, a0:] += (b[:, a0:a1].T @ b[:, a0:]).to(torch.float64)
        total += b.sum(dim=0, dtype=torch.float64)
    upper = torch.triu(gram)
    return upper + torch.triu(gram, diagonal=1).T, total


def kmeans(
    features: torch.Tensor,
    clusters: int,
    *,
    iters: int = 20,
    seed: int = 0,
    quiet: bool | None = None,
) -> torch.Tensor:
    """k-means labels of the rows of ``features``: k-means++ seeding, Lloyd iterations.

    Parameters
    ----------
    features : (T, F) torch.Tensor
    clusters : int
    iters : int
    seed : int
        Seeds the k-means++ draws (a private generator; global RNG untouched).

    Returns
    -------
    labels : (T,) torch.Tensor of int64, in ``0 .. clusters - 1``; every cluster non-empty.

    >>> f = torch.tensor([[0.0], [0.1], [5.0], [5.1]], dtype=torch.float64)
    >>> kmeans(f, 2).tolist() in ([0, 0, 1, 1], [1, 1, 0, 0])
    True
    """
    x = features.to(torch.float64)
    t = x.shape[0]
    if not 1 <= clusters <= t:
        raise BtfError(f"pca: clusters must be in 1..{t} (the texel count), got {clusters}")
    gen = torch.Generator().manual_seed(int(seed))
    centres = [x[int(torch.randint(t, (1,), generator=gen))]]
    dist = (x - centres[0]).square().sum(dim=1)
    for _ in range(1, clusters):
        p = dist / dist.sum() if float(dist.sum()) > 0 else torch.full_like(dist, 1.0 / t)
        centres.append(x[int(torch.multinomial(p, 1, generator=gen))])
        dist = torch.minimum(dist, (x - centres[-1]).square().sum(dim=1))
    c = torch.stack(centres)
    labels = torch.zeros(t, dtype=torch.long)
    for _ in progress(range(iters), desc="k-means", quiet=quiet):
        d2 = torch.cdist(x, c).square()
        new = d2.argmin(dim=1)
        counts = torch.bincount(new, minlength=clusters)
        for g in torch.nonzero(counts == 0).flatten().tolist():  # reseed empty clusters
            far = int(d2.gather(1, new[:, None]).squeeze(1).argmax())
            new[far] = g
            d2[far] = 0.0
        counts = torch.bincount(new, minlength=clusters).to(torch.float64)
        c = torch.zeros_like(c).index_add_(0, new, x) / counts[:, None]
        if torch.equal(new, labels):
            break
        labels = new
    return labels


def auto_extension(num_lights: int) -> dict[str, Any]:
    """Default extension basis for ``num_lights`` measured lights (module docstring).

    >>> auto_extension(58)
    {'name': 'legendre-fourier', 'order': 4, 'constant': True, 'even': False}
    """
    order = 0
    # the next order's basis (with the constant) must have at most half as many functions
    # as there are lights
    while (
        order < MAX_EXTENSION_ORDER
        and LegendreFourier(order + 1, constant=True).num_coeffs <= num_lights / 2
    ):
        order += 1
    return {"name": "legendre-fourier", "order": order, "constant": True, "even": False}


@register_model
class PCAModel(LightModel):
    """Centred PCA, joint RGB or per channel, optionally clustered (module docstring).

    Parameters
    ----------
    channels : int
        C.
    num_coeffs : int
        k, latents per texel (joint) or per channel (``joint=False``).
    joint : bool
    clusters : int
        G >= 1; G > 1 is clustered PCA with the cluster index as the last latent.
    method : {"auto", "gram", "gram32", "svd"}
        See :func:`pca_fit`.
    extension : dict, optional
        Basis config for extending eigenvectors to new directions; default
        chosen from the light count by :func:`auto_extension`.
    extension_ridge : float
    kmeans_iters, seed : int

    >>> from btfcompress.core import directions
    >>> d = directions.fibonacci_hemisphere(30)
    >>> v = torch.rand(200, 3, 30, dtype=torch.float64)
    >>> m = PCAModel(channels=3, num_coeffs=5)
    >>> m.learn(d, v)
    >>> lat = m.encode(d, v)
    >>> lat.shape, m.decode(lat, d).shape, m.decode(lat, directions.paper_grid()[:7]).shape
    (torch.Size([200, 5]), torch.Size([200, 3, 30]), torch.Size([200, 3, 7]))
    """

    kind = "pca"
    data_driven = True

    def __init__(
        self,
        *,
        channels: int,
        num_coeffs: int,
        joint: bool = True,
        clusters: int = 1,
        method: str = "auto",
        extension: dict[str, Any] | None = None,
        extension_ridge: float = 1e-3,
        kmeans_iters: int = 20,
        seed: int = 0,
    ):
        for name, value, low in (
            ("channels", channels, 1),
            ("num_coeffs", num_coeffs, 1),
            ("clusters", clusters, 1),
            ("kmeans_iters", kmeans_iters, 0),
        ):
            if not isinstance(value, int) or isinstance(value, bool) or value < low:
                raise BtfError(f"pca: {name} must be an integer >= {low}, got {value!r}")
        if method not in METHODS:
            raise BtfError(f"pca: method must be one of {', '.join(METHODS)}, got {method!r}")
        if not math.isfinite(extension_ridge) or extension_ridge < 0:
            raise BtfError(f"pca: extension_ridge must be finite and >= 0, got {extension_ridge}")
        self._channels, self.k, self.joint = channels, num_coeffs, bool(joint)
        self.clusters, self.method, self.seed = clusters, method, int(seed)
        self.extension = None if extension is None else dict(extension)
        self.extension_ridge, self.kmeans_iters = float(extension_ridge), kmeans_iters
        self.light_dirs: torch.Tensor | None = None
        self.mean = self.components = self.explained_variance = self.total_variance = None
        self._table_dtype = torch.float64  # what state() stores (see compact_tables)

    # -- shapes ---------------------------------------------------------------
    @property
    def channels(self) -> int:
        return self._channels

    @property
    def blocks(self) -> int:
        """Independent eigenbases per cluster: 1 (joint) or C (per channel)."""
        return 1 if self.joint else self._channels

    @property
    def block_channels(self) -> int:
        """Channels per block: C (joint) or 1."""
        return self._channels if self.joint else 1

    @property
    def num_latents(self) -> int:
        return self.blocks * self.k + (1 if self.clusters > 1 else 0)

    @property
    def index_columns(self) -> list[int]:
        """Latent columns that hold integers (the cluster index) and must be stored exactly."""
        return [self.blocks * self.k] if self.clusters > 1 else []

    def plane_layout(self) -> PlaneLayout:
        """Scores of orthonormal eigenvectors (per channel, or joint: no single channel),
        ordered by variance (nested) unless clustered; the cluster index is exact.

        >>> PCAModel(channels=3, num_coeffs=2, joint=False, clusters=2).plane_layout().channels
        (0, 0, 1, 1, 2, 2, -1)
        """
        exact = tuple(self.index_columns)
        if self.joint:
            channels = (-1,) * self.num_latents
        else:
            channels = tuple(c for c in range(self._channels) for _ in range(self.k))
            channels += (-1,) * len(exact)
        ranks = None if exact else tuple(r for _ in range(self.blocks) for r in range(self.k))
        return PlaneLayout(channels=channels, orthonormal=True, exact=exact, ranks=ranks)

    @property
    def explained_variance_ratio(self) -> torch.Tensor:
        """``(blocks, clusters, k)``: explained variance over the total."""
        self._check_learned()
        return self.explained_variance / self.total_variance[..., None]

    def _check_learned(self) -> None:
        if self.components is None:
            raise BtfError("pca: the model has not learned anything yet; call learn() first")

    def _blocks_of(self, values: torch.Tensor) -> torch.Tensor:
        """``(T, C, L)`` -> ``(B, T, C_b * L)``."""
        t, c, n = values.shape
        if self.joint:
            return values.reshape(1, t, c * n)
        return values.permute(1, 0, 2)

    def _check_values(self, values: torch.Tensor, dirs: torch.Tensor) -> None:
        if not torch.is_tensor(values) or values.ndim != 3 or values.shape[1] != self._channels:
            shape = tuple(values.shape) if torch.is_tensor(values) else type(values).__name__
            raise BtfError(f"pca: values: expected (T, {self._channels}, L), got {shape}")
        if values.shape[2] != dirs.shape[0]:
            raise BtfError(
                f"pca: values have {values.shape[2]} lights but dirs has {dirs.shape[0]}"
            )
        check_finite(values, "values")

    # -- learning -------------------------------------------------------------
    def learn(self, dirs: torch.Tensor, values: torch.Tensor, *, quiet: bool | None = None) -> None:
        """Learn means and eigenbases from ``values`` ``(T, C, L)`` measured at ``dirs``."""
        dirs = check_dirs(dirs, "pca")
        self._check_values(values, dirs)
        t, _, n = values.shape
        d = self.block_channels * n
        if self.k > d:
            raise BtfError(
                f"pca: num_coeffs {self.k} exceeds the vector length {d} "
                f"({self.block_channels} channel(s) x {n} lights)"
            )
        self.light_dirs = unit(dirs.to(torch.float64))
        blocks = self._blocks_of(values)
        if self.clusters > 1:
            glob_mean, glob_comp, _, _ = pca_fit(
                values.reshape(t, -1), min(self.k, d), method=self.method
            )
            feats = (values.reshape(t, -1).to(torch.float64) - glob_mean) @ glob_comp.T
            labels = kmeans(
                feats, self.clusters, iters=self.kmeans_iters, seed=self.seed, quiet=quiet
            )
        else:
            labels = None
        b, g = self.blocks, self.clusters
        mean = torch.zeros(b, g, d, dtype=torch.float64)
        comps = torch.zeros(b, g, self.k, d, dtype=torch.float64)
        var = torch.zeros(b, g, self.k, dtype=torch.float64)
        total = torch.zeros(b, g, dtype=torch.float64)
        for gi in range(g):
            rows = None if labels is None else torch.nonzero(labels == gi).flatten()
            for bi in range(b):
                x = blocks[bi] if rows is None else blocks[bi][rows]
                if x.shape[0] < 2:  # a one-texel cluster: its mean only
                    mean[bi, gi] = x.to(torch.float64).mean(dim=0)
                    continue
                k = min(self.k, x.shape[0])
                mu, vec, ev, tot = pca_fit(x, k, method=self.method)
                mean[bi, gi], comps[bi, gi, :k], var[bi, gi, :k], total[bi, gi] = mu, vec, ev, tot
        self.mean, self.components, self.explained_variance = mean, comps, var
        self.total_variance = total
        self._build_extension()

    def _build_extension(self) -> None:
        n = self.light_dirs.shape[0]
        if self.extension is None:
            self.extension = auto_extension(n)
        if self.extension.get("name") == "rbf":  # the values at the lights are the coefficients
            unknown = set(self.extension) - {"name", "sigma"}
            if unknown:
                raise BtfError(f"pca: extension rbf takes only 'sigma', got {sorted(unknown)}")
            basis = RBFExtension(self.light_dirs, self.extension.get("sigma", RBF_SIGMA))
            mat = torch.eye(n, dtype=torch.float64)
        else:
            basis = basis_from_config(self.extension)
            mat = FitOperator(basis, self.light_dirs, ridge=self.extension_ridge).matrix.T
        self._ext_basis = basis
        b, g, cb = self.blocks, self.clusters, self.block_channels
        self._ext_mean = self.mean.reshape(b, g, cb, n) @ mat
        self._ext_comps = self.components.reshape(b, g, self.k, cb, n) @ mat

    def extension_tables(self):
        """The extension: ``(basis, mean (B, G, C_b, Kb), components (B, G, k, C_b, Kb))``.

        Away from the measured lights, mean and eigenvectors are
        ``table @ basis.evaluate(dirs).T`` (float64); exports fold them into
        coefficient planes of ``basis``.
        """
        self._check_learned()
        return self._ext_basis, self._ext_mean, self._ext_comps

    # -- evaluation at any directions ----------------------------------------
    def _match(self, dirs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """For each of ``dirs``: the index of the equal measured light, and whether there is one."""
        u = unit(dirs.to(torch.float64))
        dist = torch.cdist(u, self.light_dirs, compute_mode="donot_use_mm_for_euclid_dist")
        best, idx = dist.min(dim=1)
        return idx, best <= MATCH_TOL

    def functions_at(
        self, dirs: torch.Tensor, *, dtype: torch.dtype = torch.float64
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Mean and eigenvectors at ``dirs``: exact at measured lights, extended elsewhere.

        Returns
        -------
        mean : (B, G, C_b * N) torch.Tensor
        components : (B, G, k, C_b * N) torch.Tensor
        """
        self._check_learned()
        dirs = check_dirs(dirs, "pca")
        idx, exact = self._match(dirs)
        b, g, cb, n_meas = self.blocks, self.clusters, self.block_channels, self.light_dirs.shape[0]
        n = dirs.shape[0]
        mean = self.mean.reshape(b, g, cb, n_meas)[..., idx]
        comps = self.components.reshape(b, g, self.k, cb, n_meas)[..., idx]
        if not bool(exact.all()):
            design = self._ext_basis.evaluate(dirs.to(torch.float64)).T  # (Kb, N)
            mean = torch.where(exact, mean, self._ext_mean @ design)
            comps = torch.where(exact, comps, self._ext_comps @ design)
        return (mean.reshape(b, g, cb * n).to(dtype), comps.reshape(b, g, self.k, cb * n).to(dtype))

    def encode(self, dirs: torch.Tensor, values: torch.Tensor) -> torch.Tensor:
        """Latents ``(T, P)``, float64, of ``values`` ``(T, C, N)`` at ``dirs``.

        At the learned lights (any order) this is the orthogonal projection; at
        other or fewer lights, least squares on the (extended) eigenvectors.
        """
        self._check_learned()
        dirs = check_dirs(dirs, "pca")
        self._check_values(values, dirs)
        mean, comps = self.functions_at(dirs)
        _, exact = self._match(dirs)
        full = bool(exact.all()) and dirs.shape[0] == self.light_dirs.shape[0]
        x = self._blocks_of(values)
        t = values.shape[0]
        b, g, k = self.blocks, self.clusters, self.k
        lat = torch.zeros(g, b, t, k, dtype=torch.float64)
        err = torch.zeros(g, t, dtype=torch.float64)
        for gi in range(g):
            for bi in range(b):
                m = comps[bi, gi]  # (k, D)
                op = m if full else torch.linalg.pinv(m.T)  # (k, D)
                centred = x[bi].to(torch.float64) - mean[bi, gi]
                lat[gi, bi] = centred @ op.T
                if g > 1:
                    err[gi] += (centred - lat[gi, bi] @ m).square().sum(dim=1)
        if g == 1:
            return lat[0].permute(1, 0, 2).reshape(t, b * k)
        label = err.argmin(dim=0)
        chosen = lat[label, :, torch.arange(t)]  # (T, B, k)
        return torch.cat([chosen.reshape(t, b * k), label[:, None].to(torch.float64)], dim=1)

    def _full_match(self, dirs: torch.Tensor) -> bool:
        """Whether ``dirs`` are exactly the learned lights (any order)."""
        _, exact = self._match(dirs)
        return bool(exact.all()) and dirs.shape[0] == self.light_dirs.shape[0]

    def encode_planes(
        self, dirs: torch.Tensor, values: torch.Tensor, *, out: torch.Tensor | None = None
    ) -> torch.Tensor:
        """Latent planes ``(P, H, W)`` of ``values`` ``(L, H, W, C)`` at the learned lights.

        One float32 product ``(C k, L) @ (L, H W C)`` on the block as it lies in
        memory, then the channel diagonal summed (joint) or picked (per channel):
        no transposed copy of the block. Clustered models and other lights take
        the general path (float64, per texel).
        """
        dirs = check_dirs(dirs, "pca")
        self._check_learned()
        num_lights, h, w, c = values.shape
        if self.clusters != 1 or c != self._channels or not self._full_match(dirs):
            return super().encode_planes(dirs, values)
        mean, comps = self.functions_at(dirs)  # float64, ordered as dirs
        k, b, cb = self.k, self.blocks, self.block_channels
        comps, mean = comps[:, 0], mean[:, 0]  # (B, k, Cb N), (B, Cb N)
        bias = (comps * mean[:, None, :]).sum(-1)  # (B, k): the centring, folded in
        per = comps.reshape(b, k, cb, num_lights)
        stack = per[0].permute(1, 0, 2) if self.joint else per[:, :, 0]  # (C, k, L)
        flat = values.reshape(num_lights, h * w * c).to(torch.float32)
        out = torch.matmul(stack.reshape(c * k, num_lights).to(torch.float32), flat)
        out = out.view(c, k, h * w, c)
        if self.joint:
            lat = out[0, :, :, 0].clone()
            for ch in range(1, c):
                lat += out[ch, :, :, ch]
            lat -= bias[0].to(torch.float32)[:, None]
        else:
            lat = torch.empty(c * k, h * w, dtype=torch.float32)
            for ch in range(c):
                lat[ch * k : (ch + 1) * k] = out[ch, :, :, ch] - bias[ch].to(torch.float32)[:, None]
        if not math.isfinite(float(lat.sum())):  # NaN / Inf propagate through the sum
            check_finite(values, "input values")
            raise BtfError("input values: the projection overflowed float32")
        return lat.view(self.num_latents, h, w)

    def decode_planes(self, flat: torch.Tensor, dirs: torch.Tensor) -> torch.Tensor:
        """Values ``(N, T, C)`` float32 of latent planes ``(P, T)`` at ``dirs``.

        One float32 product ``(N, (P + 1) C) @ ((P + 1) C, T C)``: the latents
        spread over the channels (a Kronecker product with the identity, plus
        one row of ones per channel for the mean), so the output is written in
        its final layout. Clustered models take the general path.
        """
        if self.clusters != 1:
            return super().decode_planes(flat, dirs)
        dirs = check_dirs(dirs, "pca")
        mean, comps = self.functions_at(dirs, dtype=torch.float32)
        n, c, k, b, cb = dirs.shape[0], self._channels, self.k, self.blocks, self.block_channels
        t, p = flat.shape[1], self.num_latents
        weights = torch.zeros(n, p + 1, c, dtype=torch.float32)  # [n, latent (+ mean), channel]
        per = comps[:, 0].reshape(b, k, cb, n)
        means = mean[:, 0].reshape(b, cb, n)
        if self.joint:
            weights[:, :k, :] = per[0].permute(2, 0, 1)
            weights[:, p, :] = means[0].T
        else:
            for ch in range(c):
                weights[:, ch * k : (ch + 1) * k, ch] = per[ch, :, 0].T
                weights[:, p, ch] = means[ch, 0]
        spread = torch.zeros(p + 1, c, t, c, dtype=torch.float32)  # [latent, channel, t, c]
        lat = flat.to(torch.float32)
        for ch in range(c):
            spread[:p, ch, :, ch] = lat
            spread[p, ch, :, ch] = 1.0
        out = torch.matmul(weights.view(n, (p + 1) * c), spread.view((p + 1) * c, t * c))
        return out.view(n, t, c)

    def decode(
        self, latents: torch.Tensor, dirs: torch.Tensor, *, dtype: torch.dtype = torch.float32
    ) -> torch.Tensor:
        """Values ``(T, C, N)`` at any ``dirs`` ``(N, 3)``, in ``dtype``."""
        if latents.ndim != 2 or latents.shape[1] != self.num_latents:
            raise BtfError(
                f"pca: latents: expected (T, {self.num_latents}), got {tuple(latents.shape)}"
            )
        mean, comps = self.functions_at(dirs, dtype=dtype)
        t, n = latents.shape[0], dirs.shape[0]
        b, g, k = self.blocks, self.clusters, self.k
        lat = latents[:, : b * k].to(dtype).reshape(t, b, k)
        out = torch.empty(b, t, mean.shape[-1], dtype=dtype)
        if g == 1:
            for bi in range(b):
                out[bi] = mean[bi, 0] + lat[:, bi] @ comps[bi, 0]
        else:
            label = latents[:, -1].round().clamp(0, g - 1).long()
            for gi in range(g):
                rows = torch.nonzero(label == gi).flatten()
                for bi in range(b):
                    out[bi, rows] = mean[bi, gi] + lat[rows, bi] @ comps[bi, gi]
        if self.joint:
            return out[0].reshape(t, self._channels, n)
        return out.permute(1, 0, 2)

    # -- persistence ----------------------------------------------------------
    def compact_tables(self, *, half: bool, dirs: torch.Tensor | None = None) -> None:
        """Round the learned tables to what a compact file stores, and use them from now on.

        ``mean`` and ``components`` become float16 when ``half`` (values in [0, 1]: an
        integer source; relative error <= 2^-11), else float32. ``dirs``: the file's own
        light directions, taken as the learned ones when they agree to 1e-12 (they differ
        by a rounding of the unit length), so the file stores them once.
        The model then projects and decodes with exactly the tables :meth:`state`
        returns, so a decoder rebuilds the encoder's model.
        """
        self._check_learned()
        table = torch.float16 if half else torch.float32
        if half and max(float(self.mean.abs().max()), float(self.components.abs().max())) > 1e4:
            table = torch.float32  # float16 tops out at 65504
        self.mean = self.mean.to(table).to(torch.float64)
        self.components = self.components.to(table).to(torch.float64)
        if dirs is not None and dirs.shape == self.light_dirs.shape:
            if float((dirs.to(torch.float64) - self.light_dirs).abs().max()) < 1e-12:
                self.light_dirs = dirs.to(torch.float64).clone()
        self._table_dtype = table
        self._build_extension()

    def state(self) -> tuple[dict[str, Any], dict[str, torch.Tensor]]:
        self._check_learned()
        table = self._table_dtype  # float64 unless compact_tables rounded them
        small = torch.float64 if table == torch.float64 else torch.float32
        return self.state_config(), {
            "light_dirs": self.light_dirs,
            "mean": self.mean.to(table),
            "components": self.components.to(table),
            "explained_variance": self.explained_variance.to(small),
            "total_variance": self.total_variance.to(small),
        }

    def state_config(self) -> dict[str, Any]:
        """The JSON config of :meth:`state`."""
        config = {
            "kind": self.kind,
            "channels": self._channels,
            "num_coeffs": self.k,
            "joint": self.joint,
            "clusters": self.clusters,
            "method": self.method,
            "extension": self.extension,
            "extension_ridge": self.extension_ridge,
            "kmeans_iters": self.kmeans_iters,
            "seed": self.seed,
        }
        return config

    @classmethod
    def build(
        cls, *, channels: int, num_coeffs: int, joint: bool = True, **options: Any
    ) -> PCAModel:
        """The model for ``build_light_model("pca", coeffs=...)``."""
        try:
            return cls(channels=channels, num_coeffs=num_coeffs, joint=joint, **options)
        except TypeError as exc:
            raise BtfError(f"pca: {exc}") from None

    @classmethod
    def from_state(cls, config: dict[str, Any], tensors: dict[str, torch.Tensor]) -> PCAModel:
        options = {k: v for k, v in config.items() if k != "kind"}
        try:
            model = cls(**options)
        except TypeError as exc:
            raise BtfError(f"pca: bad model config: {exc}") from None
        missing = [name for name in ("light_dirs", "mean", "components") if name not in tensors]
        if missing:
            raise BtfError(f"pca: model state lacks tensor(s) {', '.join(missing)}")
        model.light_dirs = tensors["light_dirs"].to(torch.float64)
        n = model.light_dirs.shape[0]
        d = model.block_channels * n
        model.mean = tensors["mean"].to(torch.float64)
        model.components = tensors["components"].to(torch.float64)
        shape = (model.blocks, model.clusters, model.k, d)
        if tuple(model.components.shape) != shape or tuple(model.mean.shape) != shape[:2] + (d,):
            raise BtfError(
                f"pca: model state: components {tuple(model.components.shape)} / "
                f"mean {tuple(model.mean.shape)} do not match the config {shape}"
            )
        zeros = torch.zeros(shape[:3], dtype=torch.float64)
        model.explained_variance = tensors.get("explained_variance", zeros).to(torch.float64)
        model.total_variance = tensors.get("total_variance", zeros[..., 0]).to(torch.float64)
        model._build_extension()
        return model
