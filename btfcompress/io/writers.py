"""Write a light stack as images plus a lights file, readable by the generic reader.

:func:`write_stack` writes a folder (atomically, through
:func:`btfcompress.atomic.atomic_dir`, under the output policy of
:mod:`btfcompress.outputs`) holding one image per light, a ``lights.json`` in
the schema of :mod:`btfcompress.io.generic`, and the marker
``.btfcompress-decode.json`` (the files written):

* ``format="png16"``: 16-bit PNGs of the **linear** values, ``round(v * 65535)``
  after clipping to [0, 1] (the number of clipped samples is in
  ``lights.json`` as ``"clipped_samples"``); ``color_space`` is ``"linear"``.
* ``format="exr-half"`` / ``"exr-float"``: OpenEXR, ZIP-compressed, channels
  ``R, G, B`` (or ``Y`` for one channel), values as given (no clipping).

Reading it back (``btfcompress.io.read(path)``) gives the values to within
half a 16-bit step (png16), half precision (exr-half), or exactly (exr-float).
"""

from __future__ import annotations

import json
import struct
import zlib
from pathlib import Path

import numpy as np
import torch

from ..atomic import atomic_dir
from ..btf import BTF
from ..errors import BtfError
from ..progress import progress

WRITE_FORMATS = ("png16", "exr-half", "exr-float")

__all__ = ["WRITE_FORMATS", "write_exr", "write_png16", "write_stack"]


def _chunk(kind: bytes, data: bytes) -> bytes:
    return (
        struct.pack(">I", len(data))
        + kind
        + data
        + struct.pack(">I", zlib.crc32(kind + data) & 0xFFFFFFFF)
    )


def write_png16(path: Path, samples: np.ndarray) -> None:
    """Write ``(H, W, C)`` uint16 samples (C = 1 or 3) as a 16-bit PNG.

    Rows use the PNG "Sub" filter (vectorised), then zlib level 6.
    """
    h, w, c = samples.shape
    if c not in (1, 3):
        raise BtfError(f"{path}: PNG needs 1 or 3 channels, got {c}")
    raw = samples.astype(">u2").view(np.uint8).reshape(h, w * c * 2)
    bpp = c * 2
    filtered = raw.copy()
    filtered[:, bpp:] = raw[:, bpp:] - raw[:, :-bpp]  # uint8 arithmetic wraps mod 256
    body = np.concatenate([np.ones((h, 1), np.uint8), filtered], axis=1)  # filter type 1
    ihdr = struct.pack(">IIBBBBB", w, h, 16, 2 if c == 3 else 0, 0, 0, 0)
    png = (
        b"\x89PNG\r\n\x1a\n"
        + _chunk(b"IHDR", ihdr)
        + _chunk(b"IDAT", zlib.compress(body.tobytes(), 6))
        + _chunk(b"IEND", b"")
    )
    path.write_bytes(png)


def write_exr(path: Path, values: np.ndarray, *, half: bool) -> None:
    """Write ``(H, W, C)`` float values (C = 1 or 3) as a ZIP-compressed EXR."""
    import OpenEXR

    c = values.shape[2]
    if c not in (1, 3):
        raise BtfError(f"{path}: EXR writer needs 1 or 3 channels, got {c}")
    dtype = np.float16 if half else np.float32
    names = ("R", "G", "B") if c == 3 else ("Y",)
    channels = {n: np.ascontiguousarray(values[..., k].astype(dtype)) for k, n in enumerate(names)}
    header = {"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage}
    with OpenEXR.File(header, channels) as f:
        f.write(str(path))


def write_stack(
    stack: BTF | torch.Tensor | np.ndarray,
    path: str | Path,
    *,
    format: str = "png16",
    light_dirs=None,
    mask=None,
    quiet: bool | None = None,
    overwrite: bool = False,
    command: str = "decode",
    inputs=(),
) -> Path:
    """Write a light stack as a folder of images plus ``lights.json``.

    Parameters
    ----------
    stack : BTF or (L, H, W, C) torch.Tensor or numpy.ndarray
        Linear values; with a bare array, ``light_dirs`` is required.
    path : str or Path
        The folder to create. An existing non-empty folder must hold a previous
        output of ``command`` (its marker file) unless ``overwrite``; either way
        only the files written here are replaced (:mod:`btfcompress.outputs`).
    format : {"png16", "exr-half", "exr-float"}
    light_dirs : (L, 3) array_like, optional
        Light directions (taken from the BTF when ``stack`` is one).
    mask : (H, W) array_like of bool, optional
        Written as ``mask.png`` (default: the BTF's mask).
    overwrite, command, inputs
        The output policy (:func:`btfcompress.outputs.check_dir`).

    Returns
    -------
    path : Path
    """
    if format not in WRITE_FORMATS:
        raise BtfError(f"format: expected one of {', '.join(WRITE_FORMATS)}, got {format!r}")
    if isinstance(stack, BTF):
        values = stack.values
        light_dirs = stack.light_dirs if light_dirs is None else light_dirs
        mask = stack.mask if mask is None else mask
    else:
        values = stack
        if light_dirs is None:
            raise BtfError("write_stack: light_dirs is required with a bare values array")
    values = values.detach().cpu().numpy() if torch.is_tensor(values) else np.asarray(values)
    if values.ndim != 4:
        raise BtfError(f"write_stack: values must be (L, H, W, C), got {values.shape}")
    dirs = np.asarray(torch.as_tensor(light_dirs, dtype=torch.float64).cpu(), dtype=np.float64)
    if dirs.shape != (values.shape[0], 3):
        raise BtfError(f"write_stack: light_dirs must be ({values.shape[0]}, 3), got {dirs.shape}")
    if not np.isfinite(values).all():
        raise BtfError("write_stack: values contain NaN or infinity")
    n = values.shape[0]
    digits = max(3, len(str(n - 1)))
    ext = ".png" if format == "png16" else ".exr"
    path = Path(path)
    clipped = 0
    with atomic_dir(path, command=command, overwrite=overwrite, inputs=inputs) as tmp:
        entries = []
        for i in progress(range(n), desc="writing images", total=n, quiet=quiet):
            name = f"{i:0{digits}d}{ext}"
            img = values[i]
            if format == "png16":
                clipped += int(((img < 0) | (img > 1)).sum())
                q = np.rint(np.clip(img, 0.0, 1.0) * 65535.0).astype(np.uint16)
                write_png16(tmp / name, q)
            else:
                write_exr(tmp / name, img, half=format == "exr-half")
            entries.append({"image": name, "dir": dirs[i].tolist()})
        doc = {
            "format": "btfcompress-stack",
            "version": 1,
            "color_space": "linear",
            "encoding": format,
            "lights": entries,
        }
        if format == "png16":
            doc["clipped_samples"] = clipped
        if mask is not None:
            m = np.asarray(torch.as_tensor(mask).cpu()).astype(bool)
            write_png16(tmp / "mask.png", (m * 65535).astype(np.uint16)[..., None])
            doc["mask"] = "mask.png"
        (tmp / "lights.json").write_text(json.dumps(doc, indent=1))
    return path
