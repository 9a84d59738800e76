"""``--target ptm``: a PTM_1.2 file (HP Labs' format, read by RTIViewer) for ptm files.

A ``ptm`` file becomes ``PTM_FORMAT_RGB`` (six coefficients per channel), a
``ptm-lrgb`` file ``PTM_FORMAT_LRGB`` (six luminance coefficients and an RGB
colour per pixel). Layout (text header, then bytes)::

    PTM_1.2
    PTM_FORMAT_RGB | PTM_FORMAT_LRGB
    <width>
    <height>
    <scale_0 .. scale_5>
    <bias_0 .. bias_5>          (integers 0..255)
    RGB:  for R, G, B: for each row, BOTTOM row first: for each pixel: a0..a5 bytes
    LRGB: for each row (bottom first), pixel: a0..a5 bytes; then the same for R, G, B bytes

``a_i = (byte_i - bias_i) * scale_i`` multiplies ``lu^2, lv^2, lu lv, lu, lv, 1``
with ``(lu, lv) = (lx, ly)`` of the unit light (+x image right, +y image up).
The sum ``L`` is on the 0..255 scale: RGB gives ``value_c = L_c / 255``, LRGB
``value_c = (RGB_c / 255) * (L / 255)``. Values are the file's fitted values
(sRGB-encoded for ``transfer == "srgb"``, what a viewer displays). For LRGB the
colour bytes are the chroma divided by its largest channel, and the luminance is
multiplied by it, so the colour fits in a byte.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from . import exr
from .coefficients import Export
from .quant8 import ptm_bytes
from .rtibasis import change_of_basis, ptm_file_weights

__all__ = ["write"]


def _header(kind: str, w: int, h: int, scales, biases) -> bytes:
    return (
        f"PTM_1.2\nPTM_FORMAT_{kind}\n{w}\n{h}\n"
        + " ".join(f"{s:.9g}" for s in scales)
        + "\n"
        + " ".join(str(int(b)) for b in biases)
        + "\n"
    ).encode("ascii")


def _quantise(a: np.ndarray) -> tuple[np.ndarray, list, list]:
    raws, scales, biases = [], [], []
    for plane in a:
        raw, scale, bias = ptm_bytes(plane)
        raws.append(raw)
        scales.append(scale)
        biases.append(bias)
    return np.stack(raws), scales, biases


def write(export: Export, out: Path) -> dict:
    t = change_of_basis(export.basis, export.spec["num_coeffs"], ptm_file_weights, "--target ptm")
    h, w = export.height, export.width
    if export.kind == "lrgb":
        chroma = export.chroma
        s = chroma.max(axis=2)
        s = np.where(s > 0, s, 1.0)
        rgb = np.clip(np.rint(255 * chroma / s[..., None]), 0, 255).astype(np.uint8)
        a = 255.0 * np.einsum("mk,khw->mhw", t, export.luminance[: t.shape[1]]) * s
        raw, scales, biases = _quantise(a)  # (6, H, W)
        body = raw[:, ::-1].transpose(1, 2, 0).tobytes() + rgb[::-1].tobytes()
        kind = "LRGB"
    else:
        a = 255.0 * np.einsum("mk,khwc->mhwc", t, export.coeffs.astype(np.float64))
        raw, scales, biases = _quantise(a)  # (6, H, W, 3)
        body = b"".join(raw[:, ::-1, :, c].transpose(1, 2, 0).tobytes() for c in range(3))
        kind = "RGB"
    name = f"{export.path.stem}.ptm"
    (out / name).write_bytes(_header(kind, w, h, scales, biases) + body)
    meta = export.sidecar()
    meta.update({"target": "ptm", "files": {"ptm": name}, "ptm_format": f"PTM_FORMAT_{kind}"})
    exr.write_sidecar(out, meta)
    return {"file": name, "ptm_format": f"PTM_FORMAT_{kind}", "transfer": export.transfer}
