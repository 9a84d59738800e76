"""Principal axes with deterministic signs: the one sign convention of every PCA here.

A singular or eigen vector is defined up to sign; every PCA in the project
(the ``pca`` light model, the codec's spatial PCA, the neural model's initial
PCA, the spectra) flips each vector so that its largest-magnitude entry is
positive, so results do not depend on the LAPACK build.
"""

from __future__ import annotations

import torch

__all__ = ["fix_signs", "principal_axes"]


def fix_signs(vectors: torch.Tensor) -> torch.Tensor:
    """Flip rows of ``vectors`` ``(..., k, D)`` so each largest-magnitude entry is positive.

    >>> fix_signs(torch.tensor([[0.25, -0.5], [0.5, 0.25]])).tolist()
    [[-0.25, 0.5], [0.5, 0.25]]
    """
    idx = vectors.abs().argmax(dim=-1, keepdim=True)
    sign = torch.sign(torch.gather(vectors, -1, idx))
    sign = torch.where(sign == 0, torch.ones_like(sign), sign)
    return vectors * sign


def principal_axes(centred: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Singular values ``(r,)`` and sign-fixed right singular vectors ``(r, D)`` of ``(N, D)``.

    >>> s, vt = principal_axes(torch.tensor([[-1.0, 0.0], [1.0, 0.0]], dtype=torch.float64))
    >>> s.tolist(), vt[0].tolist()
    ([1.4142135623730951, 0.0], [1.0, 0.0])
    """
    _, s, vt = torch.linalg.svd(centred, full_matrices=False)
    return s, fix_signs(vt)
