"""Where the coding error is measured: the rotation of a model's planes and their gains.

:class:`LatentRotation` rotates the coefficients of an analytic basis into
coordinates that are orthonormal over the captured lights: per channel, with
``A = Q R`` the QR factorisation of the design matrix at the fitted lights (in
the fitting domain), it stores ``z = R c``. The reconstruction at the captured
lights is ``A c = Q z``, so an error ``dz`` in the stored planes costs exactly
``|dz|^2`` summed over the lights. PCA eigenvectors are orthonormal already.
:func:`plane_gains` gives, per stored plane, the reconstruction MSE (mean over
lights, texels and channels, on the RGB side of the colour stage) per unit of
plane MSE, so the coding error of a file is predicted as ``sum_p gain_p * mse_p``.

:func:`setup_for_model` reads what it needs of a light model from
:meth:`~btfcompress.models.LightModel.plane_layout` only.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from .arrays import as_array, like

__all__ = [
    "LatentRotation",
    "PlaneSetup",
    "plane_gains",
    "plane_setup",
    "setup_for_model",
    "spatial_setup",
]


@dataclass
class LatentRotation:
    """Per-channel upper-triangular ``R`` blocks: stored planes ``z = R c``.

    ``blocks[c]`` is ``(k_c, k_c)`` float64 (rounded through the precision it is stored
    in, :func:`storage_round`, so encoder and decoder use the same matrix);
    latents of channel ``c`` occupy ``offsets[c] : offsets[c] + k_c``. Blocks (and
    the mix) given as torch tensors are kept as float64 arrays.
    """

    blocks: list[np.ndarray]
    #: Optional colour mix ``(K, C, C)`` float64, orthonormal, applied after ``R`` across the
    #: channels of each coefficient (a KLT of the colour triplets; needs equal counts).
    mix: np.ndarray | None = None

    def __post_init__(self):
        self.blocks = [np.asarray(as_array(b), np.float64) for b in self.blocks]
        if self.mix is not None:
            self.mix = np.asarray(as_array(self.mix), np.float64)

    @classmethod
    def for_design(
        cls, design: Any, counts: Sequence[int], *, ridge: float = 0.0
    ) -> LatentRotation:
        """From the design matrix ``(L, K)`` at the fitted lights and the per-channel counts.

        The QR of the first ``k`` columns is the leading ``k x k`` block of the
        full QR, so one factorisation serves every count. With fewer lights than
        coefficients (a ridge fit, ``L < k``) ``R`` of ``A`` alone has only ``L``
        rows; the rotation is then the QR of the ridge's augmented design
        ``[A; sqrt(ridge) I]``, square and invertible (``|R c|^2 = |A c|^2 + ridge |c|^2``).

        >>> a = np.random.default_rng(0).standard_normal((30, 4))
        >>> r = LatentRotation.for_design(a, [4]).blocks[0]
        >>> q = a @ np.linalg.inv(r)  # reconstruction A c = q z: q is orthonormal
        >>> bool(np.allclose(q.T @ q, np.eye(4), atol=2e-3))  # R stored in float16
        True
        """
        a = np.asarray(as_array(design), np.float64)
        if a.shape[0] < max(counts):
            eps = math.sqrt(ridge) if ridge > 0 else 1e-6 * max(float(np.abs(a).max()), 1.0)
            a = np.concatenate([a, eps * np.eye(a.shape[1])])
        r = np.linalg.qr(a, mode="r")
        return cls([storage_round(r[:k, :k]) for k in counts])

    @property
    def counts(self) -> list[int]:
        return [int(b.shape[0]) for b in self.blocks]

    def _split(self, planes: np.ndarray):
        o = 0
        for b in self.blocks:
            k = b.shape[0]
            yield b, planes[o : o + k]
            o += k

    def forward(self, planes: Any) -> Any:
        """Coefficient planes ``(P, H, W)`` -> rotated planes, same shape, float32 (an array,
        or a tensor for a tensor)."""
        x = as_array(planes)
        p, h, w = x.shape
        out = [
            (b @ xb.reshape(b.shape[0], -1).astype(np.float64)).reshape(-1, h, w)
            for b, xb in self._split(x)
        ]
        z = np.concatenate(out)
        if self.mix is not None:
            c, k = len(self.blocks), self.blocks[0].shape[0]
            z = np.einsum("kde,ekt->dkt", self.mix, z.reshape(c, k, h * w)).reshape(p, h, w)
        return like(z.astype(np.float32), planes)

    def inverse(self, planes: Any) -> Any:
        """Rotated planes -> coefficient planes (a triangular solve), float32 (an array, or a
        tensor for a tensor)."""
        x = as_array(planes)
        p, h, w = x.shape
        x = x.astype(np.float64)
        if self.mix is not None:
            c, k = len(self.blocks), self.blocks[0].shape[0]
            x = np.einsum("kde,dkt->ekt", self.mix, x.reshape(c, k, h * w)).reshape(p, h, w)
        out = [
            _solve_upper(b, z.reshape(b.shape[0], -1)).reshape(-1, h, w) for b, z in self._split(x)
        ]
        return like(np.concatenate(out).astype(np.float32), planes)

    def can_mix(self) -> bool:
        """Equal counts in several channels: the colour mix applies."""
        return len(self.blocks) > 1 and len(set(self.counts)) == 1

    def fit_mix(self, tiles: Any, num_tiles: int) -> None:
        """The colour KLT of the ``R``-rotated planes of ``tiles`` (centred, per coefficient).

        Orthonormal, so the reconstruction error of noise in the stored planes is unchanged
        when every channel has the same gain (RGB): it only compacts the energy.
        """
        self.mix = None
        c, k = len(self.blocks), self.blocks[0].shape[0]
        moment = np.zeros((k, c, c))
        total = np.zeros((k, c))
        n = 0
        for i in range(num_tiles):
            z = as_array(self.forward(as_array(tiles[i]))).astype(np.float64)
            z = z.reshape(c, k, -1)
            moment += np.einsum("ckt,dkt->kcd", z, z)
            total += z.sum(axis=2).T
            n += z.shape[2]
        mean = total / max(n, 1)
        cov = moment / max(n, 1) - mean[:, :, None] * mean[:, None, :]
        _, vecs = np.linalg.eigh(cov)  # ascending
        mix = np.flip(vecs, -1).transpose(0, 2, 1)  # rows: components, strongest first
        lead = np.take_along_axis(mix, np.abs(mix).argmax(2)[:, :, None], 2)
        sign = np.sign(lead)
        mix = mix * np.where(sign == 0, 1.0, sign)
        self.mix = mix.astype(np.float32).astype(np.float64)

    def state(self) -> dict[str, np.ndarray]:
        """The tensors ``r{c}``: each block's upper triangle, row by row (:func:`pack_upper`),
        in float16 when the block is exact in it (:func:`storage_round`), else float32; and
        the ``mix``."""
        out = {f"r{c}": pack_upper(b) for c, b in enumerate(self.blocks)}
        if self.mix is not None:
            out["mix"] = self.mix.astype(np.float32)
        return out

    @classmethod
    def from_state(cls, tensors: dict[str, np.ndarray], channels: int) -> LatentRotation:
        """From :meth:`state`, or the full ``(k, k)`` float32 blocks of older files."""
        blocks = [unpack_upper(tensors[f"r{c}"], f"coding/r{c}") for c in range(channels)]
        mix = tensors.get("mix")
        return cls(blocks, None if mix is None else np.asarray(mix, np.float64))


#: A rotation block is stored in float16 when the reconstruction's orthonormality moves by at
#: most this (the eigenvalues of ``Q^T Q``, ``Q = A R16^-1``, within ``1 +- F16_TOLERANCE``:
#: the error of noise in the stored planes changes by at most 0.005 dB). On loewenkopf
#: (hsh K=5, 240 lights, R of condition 2.0) the deviation is 7e-4, and the 36 x 36 block
#: takes 1,322 bytes instead of 2,676.
F16_TOLERANCE = 1e-3


def storage_round(r: np.ndarray) -> np.ndarray:
    """``r`` (upper triangular) rounded to the precision it is stored in: float16 when that
    keeps ``R R16^-1`` within :data:`F16_TOLERANCE` of orthonormal, else float32.

    >>> r = np.array([[2.0, 0.1], [0.0, 1.5]])
    >>> storage_round(r).tolist()  # float16
    [[2.0, 0.0999755859375], [0.0, 1.5]]
    >>> pack_upper(storage_round(np.array([[1.0, 1000.1], [0.0, 1e-2]]))).dtype  # ill-conditioned
    dtype('float32')
    """
    r = np.asarray(r, np.float64)
    r16 = np.triu(r).astype(np.float16).astype(np.float64)
    if np.all(np.isfinite(r16)) and np.all(np.diag(r16) != 0):
        m = r @ np.linalg.inv(r16)
        eig = np.linalg.eigvalsh(m.T @ m)
        if eig.size and abs(eig[0] - 1) <= F16_TOLERANCE and abs(eig[-1] - 1) <= F16_TOLERANCE:
            return r16
    return np.triu(r).astype(np.float32).astype(np.float64)


def pack_upper(r: np.ndarray) -> np.ndarray:
    """The upper triangle of ``r`` ``(k, k)`` row by row, ``(k (k + 1) / 2,)``, float16 if
    ``r`` is exact in it, else float32.

    >>> pack_upper(np.array([[1.0, 2.0], [0.0, 3.0]])).tolist()
    [1.0, 2.0, 3.0]
    """
    r = np.asarray(r, np.float64)
    tri = r[np.triu_indices(r.shape[0])]
    half = tri.astype(np.float16)
    return half if np.array_equal(half.astype(np.float64), tri) else tri.astype(np.float32)


def unpack_upper(packed: Any, where: str = "coding/r") -> np.ndarray:
    """``(k, k)`` float64 from :func:`pack_upper` output, or a full ``(k, k)`` block (files
    before the packed triangle); one-line :class:`BtfError` for any other shape.

    >>> unpack_upper(np.array([1.0, 2.0, 3.0])).tolist()
    [[1.0, 2.0], [0.0, 3.0]]
    """
    from ...infra.errors import BtfError

    a = np.asarray(packed)
    if a.dtype.kind != "f":
        raise BtfError(f"{where}: expected floats, got {a.dtype.str}")
    if a.ndim == 2 and a.shape[0] == a.shape[1]:
        return a.astype(np.float64)
    k = int(round((math.sqrt(8 * a.size + 1) - 1) / 2)) if a.ndim == 1 else -1
    if k < 1 or k * (k + 1) // 2 != a.size:
        raise BtfError(f"{where}: shape {list(a.shape)} is not a packed triangle or a square")
    out = np.zeros((k, k))
    out[np.triu_indices(k)] = a.astype(np.float64)
    return out


def _solve_upper(r: np.ndarray, y: np.ndarray) -> np.ndarray:
    """``R^-1 y`` for upper-triangular ``r`` ``(k, k)`` and ``y`` ``(k, N)``: back substitution,
    one row at a time (float64).

    >>> r = np.array([[2.0, 1.0], [0.0, 4.0]])
    >>> _solve_upper(r, r @ np.array([[1.0], [3.0]])).ravel().tolist()
    [1.0, 3.0]
    """
    k = r.shape[0]
    out = np.empty(y.shape, np.float64)
    for i in range(k - 1, -1, -1):
        row = y[i] - r[i, i + 1 :] @ out[i + 1 :] if i + 1 < k else y[i].copy()
        out[i] = row / r[i, i]
    return out


def plane_gains(
    num_planes: int,
    *,
    num_lights: int,
    channels: int,
    plane_channels: Sequence[int] | None = None,
    color_matrix: Any = None,
) -> np.ndarray:
    """Reconstruction MSE per unit plane MSE, ``(P,)`` float64, for orthonormal planes.

    The reconstruction MSE is the mean over ``num_lights x channels`` values
    per texel. A plane of decorrelated channel ``c`` reaches RGB through
    column ``c`` of the inverse colour matrix ``M`` (``rgb = M y``), so its
    gain is ``|M[:, c]|^2 / (L C)``; without a colour matrix (RGB, or joint PCA)
    the gain is ``1 / (L C)``.

    >>> plane_gains(2, num_lights=10, channels=3).tolist()
    [0.03333333333333333, 0.03333333333333333]
    """
    base = 1.0 / (num_lights * channels)
    gains = np.full(num_planes, base)
    if color_matrix is not None and plane_channels is not None:
        col = np.square(np.asarray(as_array(color_matrix), np.float64)).sum(axis=0)
        for p, c in enumerate(plane_channels):
            if c is not None and c >= 0:
                gains[p] = base * col[c]
    return gains


@dataclass
class PlaneSetup:
    """How a light model's planes are coded: the rotation (or None), gains, exact planes."""

    rotation: LatentRotation | None
    gains: np.ndarray
    exact: list[int]


def plane_setup(
    num_planes: int,
    *,
    num_lights: int,
    channels: int,
    plane_channels: Sequence[int] | None = None,
    color_matrix: Any = None,
    design: Any = None,
    counts: Sequence[int] = (),
    ridge: float = 0.0,
    exact: Sequence[int] = (),
) -> PlaneSetup:
    """The rotation and gains of ``num_planes`` latent planes (NumPy in, no model needed).

    ``design`` ``(L, K)`` (an analytic basis at the fitted lights, in the fitting domain):
    the planes are its least-squares coefficients, ``counts[c]`` per channel, rotated by
    the design's ``R`` (:meth:`LatentRotation.for_design`, ``ridge`` as fitted). None (PCA
    scores, orthonormal already): stored as they are; ``exact`` planes (a cluster index)
    get gain 0. ``plane_channels`` and ``color_matrix``: as :func:`plane_gains`.

    >>> s = plane_setup(9, num_lights=40, channels=3)  # a joint PCA of 9 scores
    >>> s.rotation is None, float(s.gains[0]) == 1 / 120, s.exact
    (True, True, [])
    """
    gains = plane_gains(
        num_planes,
        num_lights=num_lights,
        channels=channels,
        plane_channels=plane_channels,
        color_matrix=color_matrix,
    )
    if design is not None:  # per-channel least-squares coefficients
        rotation = LatentRotation.for_design(design, list(counts), ridge=ridge)
        return PlaneSetup(rotation, gains, [])
    exact = [int(i) for i in exact]
    for i in exact:
        gains[i] = 0.0
    return PlaneSetup(None, gains, exact)


def setup_for_model(model: Any, dirs: Any, *, color_matrix: Any = None) -> PlaneSetup:
    """The rotation and gains for ``model`` (a torch light model) at ``dirs`` ``(L, 3)``,
    from its :meth:`~btfcompress.models.LightModel.plane_layout` (:func:`plane_setup`).

    * a layout with a ``basis`` (analytic models): rotated by the design's ``R`` at
      ``dirs``; gains exact (colour included);
    * otherwise (PCA: orthonormal already): no rotation; ``exact`` planes (a cluster
      index) get gain 0; planes of no single channel get ``1 / (L C)`` (for a model
      whose planes are not orthonormal, neural, an approximation: the encoder
      measures the real error afterwards).

    ``color_matrix`` ``M`` (3, 3) maps decorrelated channels to RGB (None: RGB).
    """
    layout = model.plane_layout()
    design = None
    if layout.basis is not None:
        import torch  # the model's basis evaluates torch directions

        design = layout.basis.evaluate(torch.as_tensor(dirs).to(torch.float64))
    return plane_setup(
        model.num_latents,
        num_lights=int(dirs.shape[0]),
        channels=model.channels,
        plane_channels=layout.channels,
        color_matrix=color_matrix,
        design=design,
        counts=layout.counts,
        ridge=float(getattr(model, "ridge", 0.0)),
        exact=layout.exact,
    )


def spatial_setup(setup: PlaneSetup, components: Any, block: int) -> PlaneSetup:
    """The setup of spatial-PCA score planes, from the latents' ``setup``.

    A score error ``e`` spreads over a ``b x b`` patch as ``e`` times its component
    (``P`` latents at ``b^2`` texels); through the latents' rotation and gains its
    reconstruction MSE per texel is ``e^2 sum_(p, i, j) gain_p (R comp)_(p, i, j)^2 / b^2``.
    The scores are coded as they are (no rotation); exact latent planes are not
    supported through the spatial stage.
    """
    components = np.asarray(as_array(components), np.float64)
    r = components.shape[0]
    p = len(setup.gains)
    comp = components.reshape(r, p, block * block).transpose(1, 0, 2)
    if setup.rotation is not None:
        comp = setup.rotation.forward(comp.astype(np.float32)).astype(np.float64)
    g = setup.gains[:, None, None]
    gains = (g * np.square(comp)).sum(axis=(0, 2)) / (block * block)
    return PlaneSetup(None, gains, [])
