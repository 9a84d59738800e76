"""The error of a file's light model at lights it never saw, for the light search.

A ``.btfc`` predicts the image at an unseen light with an error that is far
from white: some texels (highlights, shadow edges) are predicted much worse
than others, and the errors of neighbouring texels move together. The light
search (:mod:`btfcompress.lighting.inverse`) weighs the residual by the
inverse of that error's covariance (generalised least squares), which an
:class:`ErrorModel` holds:

    Sigma = V^(-1/2) (I + U diag(lam) U^T) V^(-1/2)

``V = diag(v)`` the inverse variance of each sample (texel, channel), ``U``
the ``K`` orthonormal **modes** of the whitened errors, ``lam`` their
**strength**. It is estimated at encode time (:func:`estimate_error_model`,
``EncodeSettings.light_errors``) from the **fitted** lights only: the
leave-one-light-out residuals of a per-texel hemispherical-harmonic least
squares of order :data:`ERROR_ORDER` in the file's fitting domain
(:func:`loo_residuals`, closed form), a stand-in for the file's own model at an
unseen light. The file stores it as ``light_errors/weights`` (``(T, C)``
uint8, log scale), ``light_errors/modes`` (``(K, T, C)`` uint8, a scale per
mode) and ``light_errors/strength`` (``(K,)`` float64), see
:func:`append_error_model`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from ..infra.errors import BtfError

__all__ = [
    "ERROR_FLOOR",
    "ERROR_MODES",
    "ERROR_ORDER",
    "ErrorModel",
    "append_error_model",
    "store_error_model",
    "estimate_error_model",
    "loo_residuals",
    "read_error_model",
]

#: Modes kept by default (``EncodeSettings.light_errors`` gives the number).
ERROR_MODES = 8
#: The variance floor, relative to the median per-sample variance (keeps a texel the
#: stand-in fits perfectly from taking all the weight).
ERROR_FLOOR = 0.03
#: The order of the hemispherical-harmonic least squares whose leave-one-light-out
#: residuals stand for the model's error at unseen lights.
ERROR_ORDER = 3
#: Image rows per block when the residuals are computed from a source.
ROWS = 32
#: Tensor names in the file.
PREFIX = "light_errors/"


def loo_residuals(values: torch.Tensor, dirs: torch.Tensor, order: int = ERROR_ORDER):
    """Leave-one-light-out residuals ``(N, T, C)`` of a per-texel least-squares fit.

    Each texel's values ``values`` ``(N, T, C)`` at the lights ``dirs`` ``(N, 3)``
    are fitted by hemispherical harmonics of ``order`` (lowered until there are
    fewer coefficients than lights); the residual at light ``i`` of the fit
    without light ``i`` is ``r_i / (1 - h_ii)`` (``h`` the hat matrix), the
    closed form of refitting ``N`` times.
    """
    from ..bases import get_basis

    n = values.shape[0]
    d = dirs.to(torch.float64)
    d = d / torch.linalg.vector_norm(d, dim=1, keepdim=True)
    while order > 0 and (order + 1) ** 2 >= n:
        order -= 1
    design = get_basis("hsh", order=order).evaluate(d)  # (N, K)
    hat = design @ torch.linalg.pinv(design)
    h = hat.diagonal().clamp(max=1.0 - 1e-9)
    resid = values.to(torch.float64) - torch.einsum("ij,jtc->itc", hat, values.to(torch.float64))
    return resid / (1.0 - h)[:, None, None]


def _weights(var: torch.Tensor, floor: float) -> torch.Tensor:
    """Inverse variances ``(T, C)``, the variances floored at ``floor`` times their median,
    scaled to mean 1."""
    weights = 1.0 / (var + floor * float(var.median()) + 1e-30)
    return weights / weights.mean()


@dataclass
class ErrorModel:
    """The file's error at unseen lights, as a covariance over the samples.

    ``Sigma = V^(-1/2) (I + U diag(lam) U^T) V^(-1/2)``: ``V = diag(weights)``
    the inverse per-sample variances (mean 1), ``U`` the ``K`` orthonormal
    ``modes`` of the whitened errors, ``lam`` their ``strength``. The light search
    minimises ``r^T Sigma^-1 r = sum v r^2 - sum_k d_k (u_k . V^(1/2) r)^2``,
    ``d_k = lam_k / (1 + lam_k)`` (:func:`objective`): samples the model predicts
    badly count less, and the error patterns it typically makes at an unseen
    light are projected out.

    Attributes
    ----------
    weights : (T, C) torch.Tensor
    modes : (K, T, C) torch.Tensor
    strength : (K,) torch.Tensor
    """

    weights: torch.Tensor
    modes: torch.Tensor
    strength: torch.Tensor

    @property
    def shrink(self) -> torch.Tensor:
        return self.strength / (1.0 + self.strength)

    @classmethod
    def weights_only(cls, weights: torch.Tensor) -> ErrorModel:
        """Per-sample weights and no error modes."""
        empty = torch.zeros(0, dtype=torch.float64)
        return cls(weights, torch.zeros(0, *weights.shape, dtype=torch.float64), empty)

    @classmethod
    def from_residuals(
        cls, residuals: torch.Tensor, *, modes: int = ERROR_MODES, floor: float = ERROR_FLOOR
    ) -> ErrorModel:
        """From errors at unseen lights ``(N, T, C)`` (:func:`loo_residuals`)."""
        e = residuals.to(torch.float64)
        n = e.shape[0]
        weights = _weights((e * e).mean(0), floor)
        white = (e * weights.sqrt()).reshape(n, -1) / math.sqrt(n)  # (N, T C)
        k = max(0, min(modes, n - 1))
        if k == 0:
            return cls.weights_only(weights)
        _, sv, vh = torch.linalg.svd(white, full_matrices=False)
        return cls(weights, vh[:k].reshape(k, *weights.shape), sv[:k] ** 2)

    def crop(self, shape: tuple[int, int], region) -> ErrorModel:
        """The model over ``region`` ``(y0, y1, x0, x1)`` of a ``shape`` ``(H, W)`` image.

        The modes are restricted, not re-orthonormalised (an approximation).
        """
        h, w = shape
        y0, y1, x0, x1 = region
        c = self.weights.shape[-1]
        wt = self.weights.reshape(h, w, c)[y0:y1, x0:x1].reshape(-1, c)
        k = self.modes.shape[0]
        md = self.modes.reshape(k, h, w, c)[:, y0:y1, x0:x1].reshape(k, -1, c)
        return ErrorModel(wt, md, self.strength)


def _blocks(source, rows: int = ROWS):
    """``(y0, y1, linear values (L, rows, W, C))`` of an in-memory BTF or a StackSource."""
    if hasattr(source, "iter_row_blocks"):
        yield from source.iter_row_blocks(rows)
        return
    for y0 in range(0, source.height, rows):
        y1 = min(source.height, y0 + rows)
        yield y0, y1, source.values[:, y0:y1]


def estimate_error_model(source, transfer: str, *, modes: int) -> ErrorModel:
    """The :class:`ErrorModel` of ``source``'s lights (the fitted ones), ``modes`` modes.

    ``transfer`` is the file's fitting domain (:class:`btfcompress.codec.stages.Transfer`);
    three passes over the rows: the variances, the whitened errors' Gram matrix (its
    top eigenvectors over the lights), the modes.
    """
    from ..codec.stages import Transfer

    tr = Transfer(transfer)
    dirs = torch.as_tensor(np.asarray(source.light_dirs), dtype=torch.float64)
    n = dirs.shape[0]

    def residuals():
        for y0, y1, vals in _blocks(source):
            v = vals.to(torch.float64)
            v = tr.forward(v.clamp(min=0.0)).reshape(n, -1, v.shape[-1])
            yield y0, y1, loo_residuals(v, dirs)

    weights = _weights(torch.cat([(e * e).mean(0) for _, _, e in residuals()]), ERROR_FLOOR)
    k = max(0, min(modes, n - 1))
    if k == 0:
        return ErrorModel.weights_only(weights)
    gram = torch.zeros(n, n, dtype=torch.float64)
    sq = weights.sqrt()
    starts = []
    t0 = 0
    for _, _, e in residuals():
        t1 = t0 + e.shape[1]
        white = (e * sq[t0:t1][None]).reshape(n, -1)
        gram += white @ white.T
        starts.append((t0, t1))
        t0 = t1
    eig, vec = torch.linalg.eigh(gram)
    eig, vec = eig.flip(0)[:k].clamp(min=1e-300), vec.flip(1)[:, :k]
    out = torch.zeros(k, *weights.shape, dtype=torch.float64)
    for (t0, t1), (_, _, e) in zip(starts, residuals()):
        white = (e * sq[t0:t1][None]).reshape(n, -1)  # (N, t C)
        out[:, t0:t1] = ((vec.T @ white) / eig.sqrt()[:, None]).reshape(k, t1 - t0, -1)
    return ErrorModel(weights, out, eig / n)


def _quantised(em: ErrorModel) -> dict[str, np.ndarray]:
    lw = em.weights.log()
    lo, hi = float(lw.min()), float(lw.max())
    span = max(hi - lo, 1e-12)
    qw = torch.round((lw - lo) / span * 255).to(torch.uint8)
    out = {
        "weights": qw.numpy(),
        "weights_range": np.array([lo, hi], dtype=np.float64),
        "strength": em.strength.numpy().astype(np.float64),
    }
    if em.modes.shape[0]:
        scale = em.modes.abs().amax(dim=(1, 2)).clamp(min=1e-300)  # (K,)
        q = torch.round(em.modes / scale[:, None, None] * 127).to(torch.int8)
        out["modes"] = q.numpy()
        out["modes_scale"] = (scale / 127).numpy().astype(np.float64)
    return out


def _dequantised(arrays: dict[str, np.ndarray]) -> ErrorModel:
    lo, hi = (float(v) for v in arrays["weights_range"])
    weights = torch.exp(
        lo + torch.from_numpy(arrays["weights"].astype(np.float64)) / 255 * (hi - lo)
    )
    strength = torch.from_numpy(arrays["strength"].astype(np.float64))
    if "modes" in arrays:
        scale = torch.from_numpy(arrays["modes_scale"].astype(np.float64))
        modes = torch.from_numpy(arrays["modes"].astype(np.float64)) * scale[:, None, None]
    else:
        modes = torch.zeros(0, *weights.shape, dtype=torch.float64)
    return ErrorModel(weights, modes, strength)


def append_error_model(path: str | Path, em: ErrorModel) -> int:
    """Add ``em`` to the ``.btfc`` at ``path`` (rewritten atomically; the encoder's own
    output) and return the bytes it adds."""
    from ..codec.container import ContainerReader, ContainerWriter

    reader = ContainerReader(path)
    before = reader.size
    blobs = {}
    with open(reader.path, "rb") as f:
        for name, entry in reader.tensors.items():
            f.seek(int(entry["offset"]))
            blobs[name] = (
                entry["dtype"],
                entry["shape"],
                entry["codec"],
                f.read(int(entry["nbytes"])),
            )
    compact = reader.size > 0 and _compact(reader)
    with ContainerWriter(path, compact_header=compact) as writer:
        writer.meta.update(reader.meta)
        writer.origin = reader.origin
        for name, enc in blobs.items():
            writer.add_encoded(name, enc)
        for name, array in _quantised(em).items():
            writer.add(PREFIX + name, array)
    return Path(path).stat().st_size - before


def _compact(reader) -> bool:
    """Whether the file's header is zstd-compressed (kept so on rewriting)."""
    from ..codec.container import _ZSTD_MAGIC, TRAILER

    with open(reader.path, "rb") as f:
        f.seek(reader.size - TRAILER.size)
        offset = TRAILER.unpack(f.read(TRAILER.size))[0]
        f.seek(offset)
        return f.read(4) == _ZSTD_MAGIC


def read_error_model(reader) -> ErrorModel | None:
    """The :class:`ErrorModel` a file holds (a :class:`ContainerReader`), or None."""
    names = [n for n in reader.tensors if n.startswith(PREFIX)]
    if not names:
        return None
    arrays = {n[len(PREFIX) :]: reader.read(n) for n in names}
    need = {"weights", "weights_range", "strength"}
    if not need <= set(arrays):
        raise BtfError(f"{reader.path}: incomplete light_errors tensors ({sorted(arrays)})")
    return _dequantised(arrays)


def store_error_model(path: str | Path, source, modes: int) -> int:
    """Estimate the error model of ``source`` (the lights the file at ``path`` was fitted
    to) in that file's fitting domain and add it to the file; the bytes added."""
    from ..codec import open_compressed

    stack = open_compressed(path)
    if (stack.height, stack.width) != (source.height, source.width):
        raise BtfError(f"{path}: light_errors: the file's size differs from its source's")
    return append_error_model(path, estimate_error_model(source, stack.transfer, modes=modes))
