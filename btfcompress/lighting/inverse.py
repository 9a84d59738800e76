"""Inverse lighting: the directional light of a photo, from a compressed texture.

A ``.btfc`` file is a map from a light direction ``w`` to an image. A photo of
the same surface from the same view, lit by one distant light, is explained
by the direction whose decoded image matches it best. Everything happens in the
file's **fitting domain** (:class:`btfcompress.codec.stages.Transfer`: sRGB
"stored" values for 8-bit captures encoded by default, linear otherwise),
where the file's model is affine in its latents ``z``:

    y_c(x, w) = a_c(w) . z(x) + b_c(w)

(``a``, ``b`` read off the model by decoding unit latents, then the inverse
colour matrix: :func:`btfcompress.lighting.relight.color_matrix`). With the photo
``p_c(x)`` in the same domain and a gain ``g`` (the photo's exposure), the
weighted residual

    F(w) = sum_c sum_x v_cx (p_cx - g_c y_c(x, w))^2

depends on the texels only through a few sums (:class:`Statistics`: the Gram
matrix ``sum v z z^T``, ``sum v p z``, ...), so evaluating it at a direction
costs ``O(P^2)``, not one decoded image. The gain is eliminated in closed form
(``gain="grey"``: one gain for all channels; ``"colour"``: one per channel;
``"none"``: the capture's own exposure, ``g = 1``). Samples that are
clipped in the photo (stored value 0, or at least :data:`SATURATED`) get
``v = 0``: they only say the value is at or beyond the end of the range.

With an **error model** (:mod:`btfcompress.lighting.error_model`, stored in the file
by ``EncodeSettings.light_errors``), ``v`` also holds each sample's inverse
error variance at unseen lights, and ``K`` error modes ``u_k`` are projected out:
``F = sum v r^2 - sum_k d_k (u~_k . r)^2`` (generalised least squares; the
sums ``sum u~ p``, ``sum u~ z``, ``sum u~`` join the statistics, so ``F`` still
costs ``O(K P + P^2)`` per direction).

Search (:meth:`LightEstimator.estimate`): ``F`` on a Fibonacci grid of the
hemisphere (:data:`GRID` directions, all at once), the best few separated
minima refined together by a pattern search in the tangent plane (3 x 3
stencils, the step halved when the centre is best, down to :data:`REFINE_TOL_DEG`),
polished by Newton steps on quadratics fitted to 3 x 3 stencils; then a
quadratic fitted on a 3 x 3 stencil (step :data:`STENCIL_DEG`) at the
optimum gives the curvature. For sRGB-domain files a gain on stored values is
only approximately an exposure: the linear scale is estimated at the optimum,
undone on the photo, and the search refined again (twice).

Uncertainty, three numbers:

* ``uncertainty_deg``: the radius of a **95 % region**, the directions whose
  residual is within a factor ``1 + tau`` of the minimum,
  ``F(w) <= (1 + tau) F_min``: the largest angle from the estimate to a grid
  direction in that set, or the local quadratic's ``sqrt(2 tau F_min /
  lambda_min(H))``, whichever is larger. ``tau = chi2_2(0.95) / (n - dof) +``
  :data:`MODEL_TOLERANCE`: the first term is the likelihood-ratio region of
  white noise (``F(truth) - F_min ~ s^2 chi2_2``), the second the model's own
  error at a light it never saw, calibrated on the withheld photos of the
  shared captures (``python -m eval.inverse``: the 95th percentile of
  ``F(truth) / F_min - 1`` less the noise term, pooled; its coverage per
  capture, leaving that capture out of the calibration, is in docs/inverse.md).
  The true direction lies in the region when ``F(truth) <= (1 + tau) F_min``,
  so the error is then at most the radius.
* ``jackknife_deg``: a **block jackknife** RMS angular deviation ``sqrt(trace
  cov)`` over ``blocks x blocks`` spatial blocks of texels (the
  leave-one-block-out optimum by one Newton step on the stencil). It misses
  the model error all blocks share, so it is too small on real captures.
* ``formal_deg``: the curvature at the optimum with white noise of the
  residual's variance, ``cov = 2 s^2 H^-1``. It assumes independent errors per
  sample and is far too small when model error dominates.

Intensity: after the direction, the linear photo against the file's linear
decode at it, least squares per channel (``colour_scale``) and over all
channels (``intensity``), on the unsaturated samples.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from ..infra.errors import BtfError
from .error_model import read_error_model

__all__ = [
    "GAINS",
    "LightEstimate",
    "LightEstimator",
    "Statistics",
    "angular_error_deg",
    "estimate_light",
    "read_photo",
    "smallest_uncertainty",
]

#: Gain models: one gain for all channels, one per channel, or the capture's exposure.
GAINS = ("grey", "colour", "none")
#: Fibonacci directions of the hemisphere search (spacing about 2.3 degrees).
GRID = 4096
#: Separated grid minima refined (at least 10 degrees apart).
CANDIDATES = 3
#: Pattern-search iterations after which only the best start is refined further.
PRUNE_AFTER = 3
#: Newton steps polishing the pattern search's optimum.
NEWTON_STEPS = 4
#: The pattern search stops when its step is below this, degrees.
REFINE_TOL_DEG = 0.01
#: The stencil step of the curvature fit, degrees.
STENCIL_DEG = 0.25
#: Reweighting rounds (robust weights and/or the exposure of sRGB-domain files).
ROUNDS = 3
#: The Cauchy weight's scale in robust standard deviations.
CAUCHY_C = 2.385
#: Photo samples at or above this stored value are treated as saturated (weight 0).
SATURATED = 0.998
#: chi-square with 2 degrees of freedom, 95 % quantile (``-2 ln 0.05``).
CHI2_2_95 = -2.0 * math.log(0.05)
#: The model-error part of the 95 % region's tolerance ``tau`` (relative residual):
#: the smallest recorded tolerance (``10^(-2/8)``) at which the error of 95 % of the
#: withheld photos of every shared capture (bases ``hsh 3`` and ``auto``, 1,704 photos)
#: is within the radius, by ``python -m eval.inverse --bases "hsh 3" auto``
#: (docs/inverse.md, "Uncertainty").
MODEL_TOLERANCE = 0.562341
#: The same with the file's error model (``light_errors``: the generalised least squares
#: residual), calibrated the same way (``10^(-5/8)``) on the files encoded with
#: ``light_errors=16`` (1,704 photos) by ``python -m eval.inverse --bases "hsh 3" auto
#: --light-errors 16`` (docs/inverse.md, "Uncertainty").
ERROR_MODEL_TOLERANCE = 0.237137


@dataclass
class LightEstimate:
    """One photo's light.

    Attributes
    ----------
    direction : list of 3 float
        Unit vector in the frame of :mod:`btfcompress.core.directions`.
    elevation_deg, azimuth_deg : float
        ``90 - theta`` and ``phi`` in degrees.
    uncertainty_deg : float
        Radius of the 95 % region (see the module docstring), degrees.
    tolerance : float
        The region's ``tau``: the white-noise term plus ``model_tolerance``.
    model_tolerance : float
        :data:`MODEL_TOLERANCE`, or :data:`ERROR_MODEL_TOLERANCE` with an error model.
    jackknife_deg : float or None
        Block-jackknife RMS angular standard error (None with one block).
    formal_deg : float or None
        White-noise curvature RMS standard error (None if the curvature is not positive).
    gain : list of float
        The fitting-domain gain(s) of the direction search.
    intensity : float
        Linear light intensity relative to the capture's (1 = same exposure).
    colour_scale : list of float
        Per channel linear scale over ``intensity``.
    residual_rms : float
        RMS residual in the fitting domain at the optimum (weighted samples).
    samples : int
        Photo samples used (unsaturated, over channels).
    """

    direction: list[float]
    elevation_deg: float
    azimuth_deg: float
    uncertainty_deg: float
    tolerance: float
    model_tolerance: float
    jackknife_deg: float | None
    formal_deg: float | None
    gain: list[float]
    intensity: float
    colour_scale: list[float]
    residual_rms: float
    samples: int

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


def angular_error_deg(a, b) -> torch.Tensor:
    """Angle in degrees between directions ``a`` and ``b`` ``(..., 3)`` (any length).

    >>> round(float(angular_error_deg([0.0, 0.0, 1.0], [1.0, 0.0, 1.0])), 6)
    45.0
    """
    a = torch.as_tensor(a, dtype=torch.float64)
    b = torch.as_tensor(b, dtype=torch.float64)
    a, b = torch.broadcast_tensors(a, b)
    cross = torch.linalg.vector_norm(torch.linalg.cross(a, b, dim=-1), dim=-1)
    return torch.rad2deg(torch.atan2(cross, (a * b).sum(-1)))


@dataclass
class Statistics:
    """Sufficient statistics of a photo against a file's planes, per block and channel.

    Shapes ``(B, C, ...)``: ``gram`` ``(B, C, P, P)`` = ``sum v z z^T``, ``zsum``
    ``(B, C, P)`` = ``sum v z``, ``count`` ``(B, C)`` = ``sum v``, ``pz``
    ``(B, C, P)`` = ``sum v p z``, ``psum`` ``(B, C)`` = ``sum v p``, ``pp``
    ``(B, C)`` = ``sum v p^2``. Block sums add; :meth:`total` and
    :meth:`leave_one_out` are sums over blocks.
    """

    gram: torch.Tensor
    zsum: torch.Tensor
    count: torch.Tensor
    pz: torch.Tensor
    psum: torch.Tensor
    pp: torch.Tensor
    #: with an :class:`ErrorModel`'s modes ``u_k`` (whitened, ``u~ = u sqrt(v)``):
    #: ``qp`` ``(B, C, K)`` = ``sum u~ p``, ``qz`` ``(B, C, K, P)`` = ``sum u~ z``,
    #: ``qs`` ``(B, C, K)`` = ``sum u~``; None without modes
    qp: torch.Tensor | None = None
    qz: torch.Tensor | None = None
    qs: torch.Tensor | None = None

    def _map(self, fn) -> Statistics:
        return Statistics(
            *(
                None if getattr(self, k) is None else fn(getattr(self, k))
                for k in self.__dataclass_fields__
            )
        )

    def total(self) -> Statistics:
        return self._map(lambda t: t.sum(0, keepdim=True))

    def leave_one_out(self) -> Statistics:
        return self._map(lambda t: t.sum(0, keepdim=True) - t)


def objective(
    stats: Statistics,
    a: torch.Tensor,
    b: torch.Tensor,
    gain: str = "grey",
    shrink: torch.Tensor | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """``F`` ``(S, N)`` and the gains ``(S, C, N)`` at ``N`` directions for ``S`` statistics.

    ``a`` ``(C, N, P)``, ``b`` ``(C, N)``: the affine parts at the directions. With
    ``shrink`` ``(K,)`` (an :class:`ErrorModel`'s ``d_k``) and the modes' sums in
    ``stats``, ``F = sum v r^2 - sum_k d_k (u~_k . r)^2``: the generalised least
    squares of the error model's covariance; the gain minimises that ``F``.
    """
    py = torch.einsum("scp,cnp->scn", stats.pz, a) + stats.psum[..., None] * b
    ag = torch.einsum("cnp,scpq->scnq", a, stats.gram)
    yy = (
        (ag * a).sum(-1)
        + 2 * b * torch.einsum("scp,cnp->scn", stats.zsum, a)
        + b * b * stats.count[..., None]
    )
    pp = stats.pp.sum(1)[:, None]  # (S, 1)
    if gain not in GAINS:
        raise BtfError(f"--gain: expected one of {', '.join(GAINS)}, got {gain!r}")
    if shrink is None or stats.qp is None:
        if gain == "none":
            g = torch.ones_like(py)
        elif gain == "colour":
            g = (py / yy.clamp(min=1e-300)).clamp(min=0.0)
        else:
            g = (py.sum(1, keepdim=True) / yy.sum(1, keepdim=True).clamp(min=1e-300)).clamp(min=0.0)
            g = g.expand_as(py)
        f = pp - (2 * g * py - g * g * yy).sum(1)
        return f, g
    # F(g) = const - 2 g . lin + g^T quad g (per statistics and direction)
    d = shrink.to(py)
    qy = torch.einsum("sckp,cnp->sckn", stats.qz, a) + stats.qs[..., None] * b[:, None]
    qp = stats.qp.sum(1)  # (S, K): u~ . p over channels
    lin = py - torch.einsum("k,sk,sckn->scn", d, qp, qy)
    quad = torch.diag_embed(yy.transpose(1, 2)) - torch.einsum(
        "k,sckn,sekn->snce", d, qy, qy
    )  # (S, N, C, C)
    const = pp - (d * qp * qp).sum(1)[:, None]
    if gain == "none":
        g = torch.ones_like(py)
    elif gain == "colour":
        eye = torch.eye(quad.shape[-1], dtype=quad.dtype) * 1e-300
        g = torch.linalg.solve(quad + eye, lin.transpose(1, 2)[..., None])[..., 0]
        g = g.transpose(1, 2).clamp(min=0.0)
    else:
        den = quad.sum((-1, -2)).clamp(min=1e-300)  # (S, N)
        g = (lin.sum(1) / den).clamp(min=0.0)[:, None].expand_as(py)
    f = const - 2 * (g * lin).sum(1) + torch.einsum("scn,snce,sen->sn", g, quad, g)
    return f, g


def _tangent(w0: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Two unit vectors orthogonal to ``w0`` and to each other."""
    helper = torch.tensor([1.0, 0.0, 0.0] if abs(float(w0[0])) < 0.9 else [0.0, 1.0, 0.0])
    e1 = torch.linalg.cross(w0, helper.to(w0))
    e1 = e1 / e1.norm()
    return e1, torch.linalg.cross(w0, e1)


def _on_hemisphere(w0, e1, e2, uv: torch.Tensor) -> torch.Tensor:
    """Directions ``(N, 3)`` at tangent coordinates ``uv`` ``(N, 2)`` (radians), z >= 0."""
    d = w0[None] + uv[:, :1] * e1[None] + uv[:, 1:] * e2[None]
    d = d / torch.linalg.vector_norm(d, dim=1, keepdim=True)
    d = torch.cat([d[:, :2], d[:, 2:].clamp(min=0.0)], dim=1)
    return d / torch.linalg.vector_norm(d, dim=1, keepdim=True)


#: The 3 x 3 stencil (in steps) and its quadratic design.
_STENCIL = torch.tensor([[i, j] for i in (-1, 0, 1) for j in (-1, 0, 1)], dtype=torch.float64)


def _quadratic(uv: torch.Tensor, f: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Gradient ``(S, 2)`` and Hessian ``(S, 2, 2)`` at 0 of quadratics fitted to ``f`` (S, 9)."""
    u, v = uv[:, 0], uv[:, 1]
    design = torch.stack([torch.ones_like(u), u, v, u * u / 2, u * v, v * v / 2], dim=1)
    coef = torch.linalg.lstsq(design[None].expand(f.shape[0], -1, -1), f[..., None]).solution[
        ..., 0
    ]
    grad = coef[:, 1:3]
    hess = torch.stack(
        [torch.stack([coef[:, 3], coef[:, 4]], 1), torch.stack([coef[:, 4], coef[:, 5]], 1)], 1
    )
    return grad, hess


class LightEstimator:
    """The light of photos of the surface of a ``.btfc`` (see the module docstring).

    Parameters
    ----------
    stack : CompressedStack
        From :func:`btfcompress.codec.open_compressed`; single view, an affine model.
    region : (y0, y1, x0, x1), optional
        Use only these texels (the photo then covers just the region).
    grid : int
        Fibonacci directions of the hemisphere search.
    blocks : int
        The jackknife uses ``blocks x blocks`` spatial blocks.
    error_model : ErrorModel or False, optional
        The model's error at unseen lights (:mod:`btfcompress.lighting.error_model`);
        default: the one the file holds (``EncodeSettings.light_errors``), if any;
        False: plain least squares.
    """

    def __init__(self, stack, *, region=None, grid: int = GRID, blocks: int = 8, error_model=None):
        from ..core.directions import fibonacci_hemisphere
        from .relight import _affine_parts, color_matrix

        self.stack = stack
        h, w = stack.height, stack.width
        self.region = y0, y1, x0, x1 = region if region is not None else (0, h, 0, w)
        if not (0 <= y0 < y1 <= h and 0 <= x0 < x1 <= w):
            raise BtfError(f"region {region}: expected inside the file's {h} x {w} texels")
        self.shape = (y1 - y0, x1 - x0, stack.channels)
        planes = stack.planes(y0, y1)[:, :, x0:x1].to(torch.float64)  # (P, h, w)
        self.z = planes.reshape(planes.shape[0], -1)  # (P, T)
        self.p = self.z.shape[0]
        self._matrix = color_matrix(stack.color, stack.channels)
        self._affine = _affine_parts
        # checks affinity once (a neural model is refused in one line)
        try:
            self.parts(fibonacci_hemisphere(8), check=True)
        except BtfError as exc:
            raise BtfError(
                f"{stack.path}: {str(exc).replace('relight: ', '')}; light estimation needs one"
            ) from None
        self.grid_dirs = fibonacci_hemisphere(grid)
        self.grid_a, self.grid_b = self.parts(self.grid_dirs)
        hh, ww = self.shape[:2]
        nb = max(1, min(blocks, hh, ww))
        by = torch.div(torch.arange(hh) * nb, hh, rounding_mode="floor")
        bx = torch.div(torch.arange(ww) * nb, ww, rounding_mode="floor")
        self.block_of = (by[:, None] * nb + bx[None]).reshape(-1)  # (T,)
        self.num_blocks = nb * nb
        if error_model is None:  # the file's own, if it holds one
            error_model = read_error_model(stack.reader) if hasattr(stack, "reader") else None
        if error_model is False:
            error_model = None
        if error_model is not None:
            full = (0, h, 0, w)
            if error_model.weights.shape[0] == h * w and self.region != full:
                error_model = error_model.crop((h, w), self.region)
            if tuple(error_model.weights.shape) != (hh * ww, stack.channels):
                raise BtfError(
                    f"error model: expected {hh * ww} x {stack.channels} weights, got "
                    f"{tuple(error_model.weights.shape)}"
                )
        self.error = error_model
        self._shrink = None if error_model is None else error_model.shrink

    def parts(self, dirs: torch.Tensor, *, check: bool = False):
        """Affine parts ``a`` ``(C, N, P)``, ``b`` ``(C, N)`` at ``dirs`` in the fitting domain."""
        if check:
            a, b = self._affine(self.stack.model, dirs, self.p, check=True)
        else:  # one decode of [0; I]: the offset and the columns
            lat = torch.cat([torch.zeros(1, self.p), torch.eye(self.p)]).to(torch.float64)
            vals = self.stack.model.decode(lat, dirs, dtype=torch.float64)  # (P + 1, C, N)
            b = vals[0]
            a = (vals[1:] - b[None]).permute(1, 2, 0)
        m = self._matrix
        return torch.einsum("ck,knp->cnp", m, a), m @ b

    # ------------------------------------------------------------------ photo
    def fitting_domain(self, linear: torch.Tensor) -> torch.Tensor:
        """Linear values to the file's fitting domain."""
        from ..codec.stages import Transfer

        return Transfer(self.stack.transfer).forward(linear.clamp(min=0.0))

    def check_photo(self, photo: torch.Tensor, name: str = "photo") -> torch.Tensor:
        photo = torch.as_tensor(photo)
        if tuple(photo.shape) != self.shape:
            h, w, c = self.shape
            got = tuple(photo.shape)
            whole = self.region == (0, self.stack.height, 0, self.stack.width)
            raise BtfError(
                f"{name}: expected a {w} x {h} image with {c} channels (the file's "
                f"{'size' if whole else 'region'}), got shape {got} (H, W, C)"
            )
        if not bool(torch.isfinite(photo).all()):
            raise BtfError(f"{name}: NaN or infinite values")
        return photo.to(torch.float64)

    def statistics(self, fit: torch.Tensor, weights: torch.Tensor) -> Statistics:
        """Per-block :class:`Statistics` of ``fit`` (T, C), fitting domain, ``weights`` (T, C)."""
        b, c, p = self.num_blocks, fit.shape[1], self.p
        z = self.z.T  # (T, P)
        f64 = torch.float64
        gram = torch.zeros(b, c, p, p, dtype=f64)
        step = max(1, (1 << 22) // (c * p * p))
        for s in range(0, z.shape[0], step):
            zs, vs = z[s : s + step], weights[s : s + step]
            outer = torch.einsum("tc,tp,tq->tcpq", vs, zs, zs)
            gram.index_add_(0, self.block_of[s : s + step], outer)
        vz = torch.einsum("tc,tp->tcp", weights, z)
        zsum = torch.zeros(b, c, p, dtype=f64).index_add_(0, self.block_of, vz)
        pz = torch.zeros(b, c, p, dtype=f64).index_add_(0, self.block_of, vz * fit[..., None])
        count = torch.zeros(b, c, dtype=f64).index_add_(0, self.block_of, weights)
        psum = torch.zeros(b, c, dtype=f64).index_add_(0, self.block_of, weights * fit)
        pp = torch.zeros(b, c, dtype=f64).index_add_(0, self.block_of, weights * fit * fit)
        if self.error is None:
            return Statistics(gram, zsum, count, pz, psum, pp)
        u = self.error.modes * weights.clamp(min=0.0).sqrt()[None]  # (K, T, C)
        k = u.shape[0]
        qp = torch.zeros(b, c, k, dtype=f64).index_add_(
            0, self.block_of, (u * fit[None]).permute(1, 2, 0)
        )
        qs = torch.zeros(b, c, k, dtype=f64).index_add_(0, self.block_of, u.permute(1, 2, 0))
        qz = torch.zeros(b, c, k, p, dtype=f64).index_add_(
            0, self.block_of, torch.einsum("ktc,tp->tckp", u, z)
        )
        return Statistics(gram, zsum, count, pz, psum, pp, qp, qz, qs)

    # ------------------------------------------------------------------ search
    def _f(self, stats: Statistics, dirs: torch.Tensor, gain: str) -> torch.Tensor:
        a, b = self.parts(dirs)
        return objective(stats, a, b, gain, self._shrink)[0]

    def estimate(
        self, photo: torch.Tensor, *, gain: str = "grey", robust: bool = False, name: str = "photo"
    ):
        """The :class:`LightEstimate` of ``photo`` ``(H, W, C)``, **linear** values.

        ``H, W`` are the file's (or the region's) size; values as any reader returns
        them (:func:`read_photo`).
        """
        if gain not in GAINS:
            raise BtfError(f"--gain: expected one of {', '.join(GAINS)}, got {gain!r}")
        linear = self.check_photo(photo, name).reshape(-1, self.shape[2])
        stored = self._stored(linear)
        # clipped samples say only "at or beyond the end of the range": left out
        weights = ((stored > 0) & (stored < SATURATED)).to(torch.float64)
        used = int(weights.sum())
        if self.error is not None:  # the error model's inverse variances
            weights = weights * self.error.weights
        if used < 8:
            raise BtfError(f"{name}: fewer than 8 unclipped samples; nothing to fit")
        fit = self.fitting_domain(linear)
        blocks = self.statistics(fit, weights)
        total = blocks.total()
        f_grid = objective(total, self.grid_a, self.grid_b, gain, self._shrink)[0][0]  # (N,)
        starts: list[torch.Tensor] = []
        cos_sep = math.cos(math.radians(10.0))
        for i in torch.argsort(f_grid).tolist():
            d = self.grid_dirs[i]
            if all(float(d @ s) < cos_sep for s in starts):
                starts.append(d)
            if len(starts) == CANDIDATES:
                break
        spacing = math.sqrt(2 * math.pi / self.grid_dirs.shape[0])
        w = self._refine(total, torch.stack(starts), gain, spacing / 2)
        exposure = self.stack.transfer == "srgb" and gain != "none"
        saturated = weights
        for _ in range(ROUNDS if (robust or exposure) else 0):
            if exposure:
                # an exposure is a linear scale, a gain on sRGB values only approximately
                # one: undo the scale found at w on the photo, then refine again
                scale = self._linear_scale(w, linear, saturated, per_channel=gain == "colour")
                if bool((scale > 0).all()):
                    fit = self.fitting_domain(linear / scale)
            if robust:
                weights = saturated * self._robust_weights(fit, saturated, total, w, gain)
            blocks = self.statistics(fit, weights)
            total = blocks.total()
            w = self._refine(total, w[None], gain, 4 * math.radians(STENCIL_DEG))
        w = self._newton(total, w, gain)
        return self._finish(w, blocks, total, linear, weights, gain, used)

    def _newton(self, stats: Statistics, w: torch.Tensor, gain: str, steps: int = NEWTON_STEPS):
        """Newton steps on quadratics fitted to 3 x 3 stencils, each kept only if it lowers F."""
        h = math.radians(STENCIL_DEG) / 4
        for _ in range(steps):
            e1, e2 = _tangent(w)
            uv = _STENCIL * h
            f = self._f(stats, _on_hemisphere(w, e1, e2, uv), gain)
            grad, hess = _quadratic(uv, f)
            if float(torch.linalg.eigvalsh(hess[0]).min()) <= 0:
                break
            step = -torch.linalg.solve(hess[0], grad[0])
            cand = _on_hemisphere(w, e1, e2, step[None])
            if float(self._f(stats, cand, gain)[0, 0]) >= float(f[0, 4]):
                break
            w = cand[0]
            h = max(min(h, float(step.norm())), math.radians(1e-4))
        return w

    def _robust_weights(self, fit, saturated, total, w, gain) -> torch.Tensor:
        """Cauchy weights ``1 / (1 + (r / (c s))^2)`` of the residuals at ``w``.

        ``s`` is the robust scale ``1.4826 median |r|`` of the unsaturated samples,
        ``c`` = :data:`CAUCHY_C` (95 % efficiency under Gaussian noise).
        """
        a, b = self.parts(w[None])
        g = objective(total, a, b, gain, self._shrink)[1][0, :, 0]  # (C,)
        y = torch.einsum("cp,pt->tc", a[:, 0], self.z) + b[:, 0]
        r = fit - g * y
        sigma = 1.4826 * float(r.abs()[saturated > 0].median())
        if sigma <= 0:
            return torch.ones_like(r)
        return 1.0 / (1.0 + (r / (CAUCHY_C * sigma)) ** 2)

    def _refine(self, stats: Statistics, starts: torch.Tensor, gain: str, step: float):
        """The best of a pattern search (3 x 3 stencils, halving) from each start."""
        frames = [(w0, *_tangent(w0)) for w0 in starts]
        uv = torch.zeros(len(frames), 2, dtype=torch.float64)
        h = torch.full((len(frames),), step, dtype=torch.float64)
        tol = math.radians(REFINE_TOL_DEG)
        best = torch.full((len(frames),), math.inf, dtype=torch.float64)
        for it in range(200):
            if it == PRUNE_AFTER and len(frames) > 1:  # keep the best start only
                k = int(best.argmin())
                frames, uv, h, best = (
                    frames[k : k + 1],
                    uv[k : k + 1],
                    h[k : k + 1],
                    best[k : k + 1],
                )
            active = h > tol
            if not bool(active.any()):
                break
            pts = uv[:, None] + h[:, None, None] * _STENCIL[None]  # (K, 9, 2)
            dirs = torch.cat(
                [_on_hemisphere(w0, e1, e2, pts[k]) for k, (w0, e1, e2) in enumerate(frames)]
            )
            f = self._f(stats, dirs, gain)[0].reshape(len(frames), 9)
            arg = f.argmin(1)
            for k in range(len(frames)):
                if not bool(active[k]):
                    continue
                best[k] = f[k, arg[k]]
                if int(arg[k]) == 4:
                    h[k] /= 2
                else:
                    uv[k] = pts[k, arg[k]]
        k = int(best.argmin())
        w0, e1, e2 = frames[k]
        return _on_hemisphere(w0, e1, e2, uv[k : k + 1])[0]

    def excess(self, dirs: torch.Tensor) -> torch.Tensor:
        """``F(dirs) / F_min - 1`` ``(N,)`` for the last photo :meth:`estimate` saw."""
        last = self._last
        f = self._f(last["total"], torch.as_tensor(dirs, dtype=torch.float64), last["gain"])[0]
        return f / max(last["f_min"], 1e-300) - 1.0

    def region_radius(self, taus) -> list[float]:
        """Radii (degrees) of the regions ``F <= (1 + tau) F_min`` of the last estimate.

        The largest angle from the estimate to a search-grid direction inside the
        region, or the local quadratic's ``sqrt(2 tau F_min / lambda_min(H))``,
        whichever is larger (half the grid spacing when the curvature is not positive).
        """
        last = self._last
        f = objective(last["total"], self.grid_a, self.grid_b, last["gain"], self._shrink)[0][0]
        ang = angular_error_deg(self.grid_dirs, last["w"][None].expand_as(self.grid_dirs))
        lam = float(torch.linalg.eigvalsh(last["hess"]).min())
        f_min = max(last["f_min"], 0.0)
        spacing = math.degrees(math.sqrt(2 * math.pi / self.grid_dirs.shape[0]))
        out = []
        for tau in taus:
            inside = f <= (1.0 + tau) * f_min
            r = float(ang[inside].max()) if bool(inside.any()) else 0.0
            if lam > 0:
                local = math.degrees(math.sqrt(2.0 * tau * f_min / lam))
            else:
                local = spacing / 2
            out.append(max(r, local))
        return out

    def _linear_scale(self, w, linear, weights, *, per_channel: bool) -> torch.Tensor:
        """Least-squares linear scale(s) of the photo over the file's decode at ``w``."""
        lin = self.stack.decode(w[None], region=self.region).values[0].to(torch.float64)
        lin = lin.reshape(-1, self.shape[2])
        num = (weights * linear * lin).sum(0)
        den = (weights * lin * lin).sum(0).clamp(min=1e-300)
        return num / den if per_channel else (num.sum() / den.sum()).expand(num.shape)

    def _stored(self, linear: torch.Tensor) -> torch.Tensor:
        from ..core.color import linear_to_srgb

        return linear_to_srgb(linear.clamp(min=0)) if self.stack.color_space == "srgb" else linear

    def _finish(self, w, blocks, total, linear, weights, gain, used) -> LightEstimate:
        from ..core.directions import dirs_to_angles

        e1, e2 = _tangent(w)
        h = math.radians(STENCIL_DEG)
        uv = _STENCIL * h
        d9 = _on_hemisphere(w, e1, e2, uv)
        a, b = self.parts(d9)
        f_all, g_all = objective(total, a, b, gain, self._shrink)
        grad, hess = _quadratic(uv, f_all)
        f_min = float(f_all[0, 4])
        g = g_all[0, :, 4]
        dof = 2 + {"grey": 1, "colour": self.shape[2], "none": 0}[gain]
        formal = None
        eig = torch.linalg.eigvalsh(hess[0])
        if float(eig.min()) > 0:
            s2 = max(f_min, 0.0) / max(used - dof, 1)
            cov = 2 * s2 * torch.linalg.inv(hess[0])
            formal = math.degrees(math.sqrt(float(torch.trace(cov))))
        jack = None
        if self.num_blocks > 1:
            loo = blocks.leave_one_out()
            keep = loo.count.sum(1) > 0
            f_loo, _ = objective(loo, a, b, gain, self._shrink)
            gl, hl = _quadratic(uv, f_loo[keep])
            ok = torch.linalg.eigvalsh(hl).min(dim=1).values > 0
            if int(ok.sum()) >= 2:
                step = -torch.linalg.solve(hl[ok], gl[ok][..., None])[..., 0]  # (B', 2)
                nb = step.shape[0]
                dev = step - step.mean(0, keepdim=True)
                cov = dev.T @ dev * (nb - 1) / nb
                jack = math.degrees(math.sqrt(float(torch.trace(cov))))
        self._last = {"total": total, "gain": gain, "w": w, "f_min": f_min, "hess": hess[0]}
        model_tol = MODEL_TOLERANCE if self.error is None else ERROR_MODEL_TOLERANCE
        tau = CHI2_2_95 / max(used - dof, 1) + model_tol
        radius = self.region_radius([tau])[0]
        theta, phi = dirs_to_angles(w)
        per = self._linear_scale(w, linear, weights, per_channel=True)
        intensity = float(self._linear_scale(w, linear, weights, per_channel=False)[0])
        colour = (per / intensity).tolist() if intensity > 0 else [0.0] * len(per)
        return LightEstimate(
            direction=w.tolist(),
            elevation_deg=90.0 - math.degrees(float(theta)),
            azimuth_deg=math.degrees(float(phi)),
            uncertainty_deg=radius,
            tolerance=tau,
            model_tolerance=model_tol,
            jackknife_deg=jack,
            formal_deg=formal,
            gain=[float(v) for v in (g[:1] if gain != "colour" else g)],
            intensity=intensity,
            colour_scale=[float(v) for v in colour],
            residual_rms=math.sqrt(max(f_min, 0.0) / used),
            samples=used,
        )


def read_photo(path: str | Path, stack) -> torch.Tensor:
    """A photo as linear ``(H, W, C)`` float64 values, by :mod:`btfcompress.io.images`.

    Integer samples (8/16-bit JPEG, PNG, TIFF) are on the scale of the file's
    source (:attr:`CompressedStack.color_space`: sRGB-decoded for sRGB
    captures); float images (EXR, float TIFF) are linear.
    """
    from ..core.color import srgb_to_linear
    from ..io.images import IMAGE_SUFFIXES, ImageRef, decode

    path = Path(path)
    if path.suffix.lower() not in IMAGE_SUFFIXES:
        raise BtfError(
            f"{path}: expected an image ({', '.join(IMAGE_SUFFIXES)}), got {path.suffix!r}"
        )
    if not path.is_file():
        raise BtfError(f"{path}: photo not found")
    arr = decode(ImageRef(path))
    if arr.dtype == np.uint8:
        values = torch.from_numpy(arr.astype(np.float64) / 255.0)
    elif arr.dtype == np.uint16:
        values = torch.from_numpy(arr.astype(np.float64) / 65535.0)
    else:
        return torch.from_numpy(np.asarray(arr, dtype=np.float64))
    return srgb_to_linear(values) if stack.color_space == "srgb" else values


def smallest_uncertainty(radii) -> int:
    """The index of the smallest ``uncertainty_deg`` (the first of equals): of several
    files' estimates of one photo, the best-determined one (``btfcompress light A B PHOTO``).

    On the shared captures, the smaller radius of an ``hsh 3`` and an ``auto`` file (both
    with ``light_errors=16``) gives a pooled median error of 1.91 degrees against 2.56 and
    2.08 for either alone (docs/inverse.md).

    >>> smallest_uncertainty([3.0, 1.5, 1.5])
    1
    """
    radii = [float(r) for r in radii]
    if not radii:
        raise BtfError("light: expected at least one estimate")
    return min(range(len(radii)), key=lambda i: (radii[i], i))


def estimate_light(path_btfc, photo, *, gain: str = "grey") -> LightEstimate:
    """:class:`LightEstimate` of ``photo`` (a path, or linear ``(H, W, C)`` values)."""
    from ..codec import open_compressed

    stack = open_compressed(path_btfc)
    est = LightEstimator(stack)
    if isinstance(photo, (str, Path)):
        return est.estimate(read_photo(photo, stack), gain=gain, name=str(photo))
    return est.estimate(photo, gain=gain)


# --------------------------------------------------------------------------- environment lighting


def lighting_basis(order: int):
    """The lighting's basis: hemispherical harmonics of ``order`` (orthonormal on the hemisphere).

    Coefficient ``j`` has order ``floor(sqrt(j))`` (HSH are ordered by ``l``, then ``m``).
    """
    from ..bases import get_basis

    return get_basis("hsh", order=order)


def orders_of(num: int) -> torch.Tensor:
    """The order ``l`` of each of ``num`` HSH coefficients.

    >>> orders_of(9).tolist()
    [0, 1, 1, 1, 2, 2, 2, 2, 2]
    """
    return torch.floor(torch.sqrt(torch.arange(num, dtype=torch.float64) + 0.5)).long()


def transfer_matrix(values: torch.Tensor, dirs: torch.Tensor, weights: torch.Tensor, order: int):
    """The lighting-to-image map ``T`` ``(H W C, J)`` of responses at quadrature nodes.

    ``values`` ``(N, H, W, C)``: the linear image under a unit light from each node
    ``dirs`` ``(N, 3)`` with solid angles ``weights`` ``(N,)``. Lighting
    ``L_c(w) = sum_j lambda_cj Y_j(w)`` gives the image ``I_c = T_c lambda_c`` with
    ``T[x, j] = sum_q f(x, w_q) Y_j(w_q) w_q``; the rows are ordered (texel, channel).
    """
    y = lighting_basis(order).evaluate(dirs.to(torch.float64))  # (N, J)
    v = values.to(torch.float64).reshape(values.shape[0], -1)  # (N, H W C)
    return v.T @ (y * weights.to(torch.float64)[:, None])


def file_transfer(stack, order: int, *, n_theta: int = 16, region=None) -> torch.Tensor:
    """``T`` ``(H, W, C, J)`` of a ``.btfc`` by decoding it at Gauss hemisphere nodes.

    Exact for the file's (linear) responses when ``n_theta`` integrates their
    product with order-``order`` harmonics (a polynomial degree ``< 2 n_theta``).
    """
    from ..core.directions import gauss_hemisphere

    dirs, wq = gauss_hemisphere(n_theta)
    y = lighting_basis(order).evaluate(dirs) * wq[:, None]  # (N, J)
    out = None
    for s in range(0, dirs.shape[0], 64):
        vals = stack.decode(dirs[s : s + 64], region=region).values.to(torch.float64)
        part = torch.einsum("nhwc,nj->hwcj", vals, y[s : s + 64])
        out = part if out is None else out + part
    return out


def project_lighting(lighting, order: int) -> torch.Tensor:
    """HSH coefficients ``(3, J)`` of a :class:`btfcompress.lighting.scene.Lighting` (by its
    quadrature)."""
    basis = lighting_basis(order)
    out = torch.zeros(3, basis.num_coeffs, dtype=torch.float64)
    for d, w in lighting.chunks():
        out += w.T @ basis.evaluate(d)
    return out


def solve_lighting(
    transfer: torch.Tensor, photo: torch.Tensor, *, ridge: float = 1e-6
) -> torch.Tensor:
    """Lighting coefficients ``(C, J)`` from one linear photo, per channel.

    ``argmin ||T_c lambda - I_c||^2 + ridge * s_1^2 ||lambda||^2`` (Tikhonov; ``s_1`` the
    largest singular value of ``T_c``, so ``ridge`` is relative and dimensionless).

    Parameters
    ----------
    transfer : (H, W, C, J) torch.Tensor
        From :func:`file_transfer` (or :func:`transfer_matrix` reshaped).
    photo : (H, W, C) torch.Tensor
        Linear values.
    """
    h, w, c, j = transfer.shape
    if tuple(photo.shape) != (h, w, c):
        raise BtfError(f"photo: expected shape {(h, w, c)}, got {tuple(photo.shape)}")
    out = torch.zeros(c, j, dtype=torch.float64)
    for ch in range(c):
        t = transfer[:, :, ch].reshape(-1, j).to(torch.float64)
        u, s, vh = torch.linalg.svd(t, full_matrices=False)
        alpha = ridge * float(s[0]) ** 2
        filt = s / (s * s + alpha)
        out[ch] = vh.T @ (filt * (u.T @ photo[:, :, ch].reshape(-1).to(torch.float64)))
    return out


def error_per_order(estimate: torch.Tensor, truth: torch.Tensor) -> list[float]:
    """Relative error ``||est_k - true_k|| / ||true_k||`` of each order ``k`` (all channels)."""
    orders = orders_of(truth.shape[-1])
    out = []
    for k in range(int(orders.max()) + 1):
        sel = orders == k
        den = float(truth[..., sel].norm())
        out.append(float((estimate[..., sel] - truth[..., sel]).norm()) / den if den else math.nan)
    return out
