"""Multi-view BTFs on disk: ``open_btf`` and the formats that hold every view.

``open_btf(path)`` returns a lazy :class:`~btfcompress.core.multiview_btf.MultiViewSource`:

* ``ubo2014``: a Bonn ``.btf`` (DFMF, FMF, BDIF; :mod:`.ubo2014`);
* ``ubo2003``: a UBO2003 folder or zip, **every** view (:mod:`.ubo` reads one);
* ``btfm``: the project's own multi-view directory (what ``simulate --views``
  writes): ``header.json`` (``format``, ``version``, ``shape`` ``[V, L, H, W, C]``,
  ``view_dirs`` ``(V, 3)``, ``light_dirs`` ``(V, L, 3)``, ``color_space``,
  ``bit_depth``, ``metadata``) and ``values.npy``, float32, memory-mapped;
* any single-view light stack :func:`btfcompress.io.open_stack` reads, as one
  view (its ``view_dir`` from the reader's metadata, else the normal).

UBO2003 archives sample views with the light directions (the database's 81
directions serve both). An archive with more than one view must hold the same
lights in every view, and when its views are a proper subset of its lights
some views are missing: both are errors. :func:`write_ubo2003_zip` writes a
multi-view BTF as such an archive (16-bit PNG, views = lights).
"""

from __future__ import annotations

import json
import math
import zipfile
from pathlib import Path

import numpy as np
import torch

from ..core.directions import dirs_to_angles, normalize_lights
from ..core.multiview_btf import MultiViewBTF, MultiViewSource
from ..infra.atomic import atomic_dir, atomic_file
from ..infra.errors import BtfError
from .native import _jsonable
from .ubo2014 import describe_ubo2014, is_ubo2014, open_ubo2014

FORMAT = "btfm"
VERSION = 1

__all__ = ["describe_btf", "is_btfm", "open_btf", "write_btfm", "write_ubo2003_zip"]


def is_btfm(path: Path) -> bool:
    """A directory with ``values.npy`` and a ``header.json`` of format ``btfm``."""
    if not (path.is_dir() and (path / "header.json").is_file() and (path / "values.npy").is_file()):
        return False
    try:
        return json.loads((path / "header.json").read_text()).get("format") == FORMAT
    except (OSError, ValueError, AttributeError):
        return False


class NativeViewsSource(MultiViewSource):
    """A ``.btfm`` directory, values memory-mapped."""

    def read_view_values(self, index: int) -> torch.Tensor:
        return torch.from_numpy(np.array(self._values[index], dtype=np.float32, copy=True))


def open_btfm(path: str | Path) -> NativeViewsSource:
    path = Path(path)
    hp = path / "header.json"
    try:
        header = json.loads(hp.read_text())
    except (OSError, json.JSONDecodeError) as exc:
        raise BtfError(f"{hp}: not a readable JSON header ({exc})") from None
    if header.get("format") != FORMAT:
        raise BtfError(f"{hp}: expected format 'btfm', got {header.get('format')!r}")
    if int(header.get("version", 0)) > VERSION:
        raise BtfError(
            f"{hp}: version {header.get('version')} is newer than this reads ({VERSION})"
        )
    try:
        values = np.load(path / "values.npy", mmap_mode="r")
    except (OSError, ValueError) as exc:
        raise BtfError(f"{path / 'values.npy'}: unreadable ({exc})") from None
    shape = tuple(header.get("shape", ()))
    if values.ndim != 5 or tuple(values.shape) != shape:
        raise BtfError(f"{path / 'values.npy'}: expected shape {shape}, got {values.shape}")
    v, l = shape[:2]
    try:
        views = torch.tensor(header["view_dirs"], dtype=torch.float64).reshape(v, 3)
        lights = torch.tensor(header["light_dirs"], dtype=torch.float64).reshape(v, l, 3)
    except (KeyError, RuntimeError, TypeError, ValueError) as exc:
        raise BtfError(
            f"{hp}: view_dirs ({v}, 3) and light_dirs ({v}, {l}, 3) expected ({exc})"
        ) from None
    views = normalize_lights(views, below_horizon="error", source=f"{hp} view_dirs")
    lights = normalize_lights(lights.reshape(-1, 3), source=f"{hp} light_dirs").reshape(v, l, 3)
    src = NativeViewsSource(
        path=str(path),
        format=FORMAT,
        view_dirs=views,
        light_dirs=lights,
        height=shape[2],
        width=shape[3],
        channels=shape[4],
        color_space=header.get("color_space", "linear"),
        bit_depth=int(header.get("bit_depth", 32)),
        metadata=dict(header.get("metadata", {})),
    )
    src._values = values
    return src


def _is_btfm(path: Path) -> bool:
    try:
        return json.loads((Path(path) / "header.json").read_text()).get("format") == FORMAT
    except (OSError, ValueError, AttributeError):
        return False


def write_btfm(btf: MultiViewBTF, path: str | Path, *, overwrite: bool = False) -> Path:
    """Write ``btf`` as a ``.btfm`` directory, atomically, under the output policy
    (:func:`btfcompress.infra.outputs.check_dir`: a previous ``.btfm`` or ``simulate`` output,
    or ``overwrite``)."""
    from ..infra.outputs import check_dir

    path = Path(path)
    check_dir(path, command="simulate", overwrite=overwrite, recognise=_is_btfm)
    header = {
        "format": FORMAT,
        "version": VERSION,
        "shape": list(btf.values.shape),
        "view_dirs": btf.view_dirs.tolist(),
        "light_dirs": btf.light_dirs.tolist(),
        "color_space": btf.color_space,
        "bit_depth": btf.bit_depth,
        "metadata": {k: v for k, v in btf.metadata.items() if _jsonable(v)},
    }
    # a .btfm is recognised by its header (also one written before markers existed)
    with atomic_dir(
        path, command="simulate", overwrite=overwrite or _is_btfm(path), thin=True
    ) as tmp:
        np.save(tmp / "values.npy", btf.values.detach().to(torch.float32).contiguous().numpy())
        (tmp / "header.json").write_text(json.dumps(header))
    return path


class StackViewsSource(MultiViewSource):
    """Views read through single-view stack sources, one per view."""

    def read_view_values(self, index: int) -> torch.Tensor:
        return self._sources[index].read_rows(0, self.height)


def _from_sources(path: Path, fmt: str, sources: list, view_dirs: torch.Tensor, meta: dict):
    first = sources[0]
    for s in sources[1:]:
        if (s.height, s.width, s.channels, s.bit_depth) != (
            first.height,
            first.width,
            first.channels,
            first.bit_depth,
        ):
            raise BtfError(f"{path}: views differ in size or bit depth; expected one image size")
    src = StackViewsSource(
        path=str(path),
        format=fmt,
        view_dirs=view_dirs,
        light_dirs=torch.stack([s.light_dirs for s in sources]),
        height=first.height,
        width=first.width,
        channels=first.channels,
        color_space=first.color_space,
        bit_depth=first.bit_depth,
        metadata=meta,
        mask=first.mask,
    )
    src._sources = sources
    return src


def _deg_dir(t: float, p: float) -> list[float]:
    t, p = math.radians(t), math.radians(p)
    return [math.sin(t) * math.cos(p), math.sin(t) * math.sin(p), math.cos(t)]


def open_ubo2003_views(path: str | Path, **options) -> StackViewsSource:
    """Every view of a UBO2003 folder or zip (missing views or lights are errors)."""
    from .ubo import NAME, _members, open_ubo

    path = Path(path)
    entries = _members(path)
    if not entries:
        raise BtfError(f"{path}: no images named 'NNNNN tlTTT plPPP tvVVV pvWWW.jpg'")
    lights_of: dict[tuple[int, int], set] = {}
    for base, _ in entries:
        _, tl, pl, tv, pv = (int(g) for g in NAME.match(base).groups()[:5])
        lights_of.setdefault((tv, pv), set()).add((tl, pl))
    views = sorted(lights_of)
    all_lights = set().union(*lights_of.values())
    for v in views:
        if lights_of[v] != all_lights:
            gone = sorted(all_lights - lights_of[v])
            raise BtfError(
                f"{path}: view tv{v[0]:03d}_pv{v[1]:03d} has {len(lights_of[v])} of the "
                f"{len(all_lights)} lights; missing tl{gone[0][0]:03d}_pl{gone[0][1]:03d}"
                f"{' and more' if len(gone) > 1 else ''}"
            )
    norm = {(t, p % 360 if t else 0) for t, p in views}
    light_set = {(t, p % 360 if t else 0) for t, p in all_lights}
    if len(views) > 1 and norm < light_set:
        gone = sorted(light_set - norm)
        raise BtfError(
            f"{path}: holds {len(views)} of the {len(light_set)} views its light sampling "
            f"implies; missing tv{gone[0][0]:03d}_pv{gone[0][1]:03d}"
            f"{f' and {len(gone) - 1} more' if len(gone) > 1 else ''}"
        )
    sources = [open_ubo(path, view=v, **options) for v in views]
    dirs = torch.tensor([_deg_dir(*v) for v in views], dtype=torch.float64)
    return _from_sources(path, "ubo2003", sources, dirs, {"views": [list(v) for v in views]})


def open_btf(path: str | Path, **options) -> MultiViewSource:
    """Open any BTF lazily as views x lights x texels (header now, a view on request).

    ``options`` go to the single-view readers (e.g. ``assume_linear``).
    """
    from . import detect_format, open_stack

    path = Path(path)
    if not path.exists():
        raise BtfError(f"{path}: no such file or directory")
    if is_ubo2014(path):
        return open_ubo2014(path)
    if is_btfm(path):
        return open_btfm(path)
    fmt = detect_format(path)
    if fmt == "ubo2003":
        src = open_ubo2003_views(path, **options)
    else:
        one = open_stack(path, format=fmt, **options)
        vd = one.metadata.get("view_dir", [0.0, 0.0, 1.0])
        src = _from_sources(path, fmt, [one], torch.tensor([vd], dtype=torch.float64), {})
    src.metadata["open_options"] = dict(options)  # how a worker opens it again
    return src


def describe_btf(path: str | Path, **options) -> dict:
    """Views, lights, size of a BTF, from headers only."""
    from .describe import image_fields

    path = Path(path)
    if is_ubo2014(path):
        return describe_ubo2014(path)
    src = open_btf(path, **options)
    theta, _ = dirs_to_angles(src.view_dirs)
    return {
        "path": str(path),
        "format": src.format,
        "views": src.num_views,
        **image_fields(src),
        "view_theta_deg": [
            round(float(torch.rad2deg(theta).min()), 4),
            round(float(torch.rad2deg(theta).max()), 4),
        ],
        "file_bytes": _size_on_disk(path),
        "raw_bytes": src.raw_bytes(),
    }


def _size_on_disk(path: Path) -> int:
    if path.is_file():
        return path.stat().st_size
    return sum(f.stat().st_size for f in path.rglob("*") if f.is_file())


def _whole_degrees(dirs: torch.Tensor, what: str) -> list[tuple[int, int]]:
    theta, phi = dirs_to_angles(dirs)
    t = torch.rad2deg(theta).numpy()
    p = np.remainder(torch.rad2deg(phi).numpy(), 360.0)
    p[np.round(t) == 0] = 0.0
    ti, pi = np.round(t).astype(int), np.round(p).astype(int) % 360
    exact = np.array(_deg_dirs(ti, pi))
    if np.abs(exact - dirs.numpy()).max() > 1e-6:
        raise BtfError(
            f"{what}: UBO2003 names hold whole degrees; these directions are not on them"
        )
    return list(zip(ti.tolist(), pi.tolist()))


def _deg_dirs(t, p):
    return [_deg_dir(a, b) for a, b in zip(t, p)]


def write_ubo2003_zip(btf: MultiViewBTF, path: str | Path) -> Path:
    """Write a UBO2003-named zip: one 16-bit PNG per (view, light), a folder inside.

    Directions must lie on whole degrees (the names hold integers) and every
    view must use the same lights. Values are clipped to [0, 1] and stored
    linear (16-bit PNGs read back as linear).
    """
    from .writers import write_png16

    path = Path(path)
    if path.exists():
        raise BtfError(f"{path}: already exists; not overwriting it")
    if not torch.equal(btf.light_dirs, btf.light_dirs[:1].expand_as(btf.light_dirs)):
        raise BtfError(f"{path}: a UBO2003 archive uses the same lights in every view")
    views = _whole_degrees(btf.view_dirs, f"{path} views")
    lights = _whole_degrees(btf.light_dirs[0], f"{path} lights")
    import tempfile

    stem = path.stem
    vals = np.clip(btf.values.numpy(), 0.0, 1.0)
    vals = np.round(vals * 65535.0).astype(np.uint16)
    with (
        atomic_file(path) as tmp,
        tempfile.TemporaryDirectory() as scratch,
        zipfile.ZipFile(tmp, "w", zipfile.ZIP_STORED) as zf,
    ):
        png = Path(scratch) / "x.png"
        n = 0
        for vi, (tv, pv) in enumerate(views):
            for li, (tl, pl) in enumerate(lights):
                write_png16(png, vals[vi, li])
                name = f"{stem}/{n:05d} tl{tl:03d} pl{pl:03d} tv{tv:03d} pv{pv:03d}.png"
                zf.writestr(name, png.read_bytes())
                n += 1
    return path
