"""Multi-view helpers of the commands (``simulate --views``); parsing stays in each command."""

from __future__ import annotations

import argparse
from pathlib import Path

from ..errors import BtfError


def simulate_views_command(args: argparse.Namespace) -> dict:
    """``simulate KIND --views N -o OUT``: a ``.btfm`` directory, or a UBO2003-named ``.zip``."""
    from ..io.multiview import write_btfm, write_ubo2003_zip
    from ..simulate import simulate_views, view_set

    out = Path(args.output)
    as_zip = out.suffix.lower() == ".zip"
    if args.views < 1:
        raise BtfError(f"--views: expected a positive count, got {args.views}")
    if as_zip:
        if args.lights is not None:
            raise BtfError(
                "--lights: a UBO2003 zip samples its lights with its view directions; drop --lights"
            )
        if out.exists():
            raise BtfError(f"{out}: already exists; not overwriting it")
        dirs = view_set(args.views)
        btf = simulate_views(
            args.kind, views=dirs, lights=dirs, size=args.size, seed=args.seed, quiet=args.quiet
        )
        write_ubo2003_zip(btf, out)
    else:
        lights = "fibonacci" if args.lights is None else args.lights
        btf = simulate_views(
            args.kind,
            views=args.views,
            lights=lights,
            size=args.size,
            seed=args.seed,
            quiet=args.quiet,
        )
        write_btfm(btf, out, overwrite=getattr(args, "overwrite", False))
    return {
        "output": str(out),
        "kind": args.kind,
        "format": "ubo2003" if as_zip else "btfm",
        "shape": list(btf.values.shape),
        "views": btf.num_views,
        "lights": btf.num_lights,
    }


def is_multiview_file(path) -> bool:
    """A multi-view ``.btfc``."""
    from ..codec.multiview import is_multiview_file as check

    return check(path)


def wants_all_views(args: argparse.Namespace) -> bool:
    """``encode``: every view for ``--all-views``, a ``.btf`` / ``.btfm`` input, or view options."""
    suffix = Path(args.input).suffix.lower()
    multi = bool(
        args.all_views
        or suffix in (".btf", ".btfm")
        or args.view_rank is not None
        or args.view_energy is not None
    )
    return multi


def encode_views_command(args: argparse.Namespace, options: dict, model_options: dict) -> dict:
    """``encode --all-views``: one multi-view ``.btfc``, on a Dask cluster with --dask/--workers."""
    import contextlib

    from ..codec.distributed import dask_mapper
    from ..io.multiview import open_btf

    if args.spatial_rank is not None or args.spatial_energy is not None:
        raise BtfError("--spatial-rank/--spatial-energy: not available with multi-view encoding")

    source = open_btf(args.input, **options)
    remote = args.dask is not None or args.workers is not None
    with (
        dask_mapper(address=args.dask, workers=args.workers) if remote else contextlib.nullcontext()
    ) as mapper:
        return _encode(source, args, model_options, mapper)


def _encode(source, args, model_options, mapper) -> dict:
    from ..codec.multiview import encode_multiview

    return encode_multiview(
        source,
        args.output,
        mapper=mapper,
        basis=args.basis,
        order=args.order,
        coeffs=args.coeffs,
        chroma_coeffs=args.chroma_coeffs,
        quant=args.quant or "u8",  # multi-view planes are quantised, not image-coded (yet)
        color=args.color,
        domain=args.domain,
        ridge=args.ridge,
        view_rank=args.view_rank,
        view_energy=args.view_energy,
        tile_rows=args.tile_rows or 64,
        model_options=model_options or None,
        quiet=args.quiet or None,
    )


def describe_btfc(path) -> dict:
    """``info`` of a ``.btfc``: single-view (the codec's ``describe``) or multi-view."""
    from ..container import ContainerReader

    if ContainerReader(path).meta.get("kind") == "btfc-multiview":
        from ..codec.multiview import describe_multiview

        return describe_multiview(path)
    from ..codec.header import describe  # the header only: no torch

    return describe(path)
