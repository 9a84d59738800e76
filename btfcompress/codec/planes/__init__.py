"""Coding coefficient planes with image codecs, with the bits allocated by rate and distortion.

The spatial coding stage (the default since header version 2). It takes float
coefficient planes ``(P, H, W)`` (in row tiles) and stores each plane of each
tile as one image codestream, so a texel region still decodes from the tiles
that cover its rows. One concern per module:

1. **Where the error is measured** (:mod:`.rotation`). :class:`LatentRotation`
   makes the stored planes of an analytic basis orthonormal over the captured
   lights (``z = R c`` from the QR of the design matrix); PCA scores are
   orthonormal already. :func:`plane_gains` gives the reconstruction MSE per unit
   plane MSE, so the coding error is predicted as ``sum_p gain_p * mse_p``
   (:func:`predicted_mse`). What a model's planes are comes from
   :meth:`~btfcompress.models.LightModel.plane_layout` alone
   (:func:`setup_for_model`).
2. **The image codecs** (:mod:`.codecs`): one class per codec behind
   :class:`PlaneCodec`, in the registry :data:`CODECS` (``jpegxl``, ``jpeg2k``,
   ``zstd``, from ``imagecodecs``), each with the ``zq`` levels (uniform
   quantisation + zstd) besides its own.
3. **Mapping to integers and measuring** (:mod:`.measure`). Every plane is
   mapped to 16 bits over its own range; in the rotated coordinates the 16-bit
   step costs ``gain * scale^2 / 12``, far below any coding error chosen here.
   :func:`measure_tile` codes each plane of a tile at the codec's levels and keeps
   the codestreams, their bytes and their squared error, plus "drop" (the plane
   replaced by its mean).
4. **Allocation** (:mod:`.allocate`): one level per plane minimising
   ``D + lambda R`` on the measured curves, ``lambda`` bisected to meet
   ``max_bytes`` or ``target_mse``.
5. **The stage** (:mod:`.coder`): :func:`plan_coding` -> :class:`CodingPlan`,
   :class:`PlaneCoder` (the header's ``coding`` entry, tile coding and decoding).
   How a tile's planes become codestreams (:mod:`.streams`): one per level, the
   planes sharing it stacked in one image (``coding.streams = "level"``; files
   written before hold one per plane). The allocation's per-plane measures then
   predict the file's bytes and error (the grouped ones are smaller, and measured:
   :meth:`CodingPlan.report`); a budget is met on the grouped bytes.
   Which levels it measures (:mod:`.search`): every one, or, on larger images, those
   near the choice made on a sample of rows (the chosen codestreams are measured
   either way).
6. **Per-texel orders** (:mod:`.texelorders`, header version 3).

``lossless=True`` codes every plane losslessly (the only error left is the
16-bit step). Every public name of the modules is importable from here.

The stage computes with NumPy and imports no torch (:mod:`.arrays`): planes may be
arrays or torch tensors, and a function given a tensor returns one. A caller without
a torch model builds its set-up with :func:`plane_setup`; the file around the planes
is :mod:`btfcompress.codec.coded`'s.
"""

from ...infra.lazy import lazy_package

#: Public name -> the module defining it, imported on first use (PEP 562): the CLI reads
#: the codec registry (:mod:`.codecs`, no torch) without loading the stage.
_LAZY = {
    "color_matrix": "...core.color",
    "Allocation": ".allocate",
    "allocate": ".allocate",
    "best_under_budget": ".allocate",
    "predicted_mse": ".allocate",
    "rd_frontier": ".allocate",
    "CODECS": ".codecs",
    "DEFAULT_CODEC": ".codecs",
    "Jpeg2k": ".codecs",
    "JpegXL": ".codecs",
    "PlaneCodec": ".codecs",
    "Zstd": ".codecs",
    "get_codec": ".codecs",
    "register_codec": ".codecs",
    "KEEP_BLOBS_TEXELS": ".coder",
    "SEARCH": ".coder",
    "SEARCHES": ".coder",
    "CodingPlan": ".coder",
    "PlaneCoder": ".coder",
    "decode_tile": ".coder",
    "plan_coding": ".coder",
    "BITS": ".measure",
    "DROP": ".measure",
    "LEVELS_16": ".measure",
    "TileMeasure": ".measure",
    "_from_uint": ".measure",
    "_to_uint": ".measure",
    "measure_tile": ".measure",
    "merge_measures": ".measure",
    "plane_map": ".measure",
    "F16_TOLERANCE": ".rotation",
    "LatentRotation": ".rotation",
    "PlaneSetup": ".rotation",
    "plane_gains": ".rotation",
    "plane_setup": ".rotation",
    "setup_for_model": ".rotation",
    "spatial_setup": ".rotation",
    "STREAMS": ".streams",
    "STREAM_LAYOUTS": ".streams",
    "BLOCK": ".texelorders",
    "MAX_GROUPS": ".texelorders",
    "MODES": ".texelorders",
    "TENSOR": ".texelorders",
    "TRIALS": ".texelorders",
    "BlockStats": ".texelorders",
    "TexelOrders": ".texelorders",
    "check_meta": ".texelorders",
    "choose": ".texelorders",
    "map_bytes": ".texelorders",
    "plan_with_orders": ".texelorders",
    "plane_ranks": ".texelorders",
}

__getattr__ = lazy_package(__name__, _LAZY)

__all__ = [
    "BITS",
    "BLOCK",
    "CODECS",
    "DEFAULT_CODEC",
    "DROP",
    "F16_TOLERANCE",
    "KEEP_BLOBS_TEXELS",
    "LEVELS_16",
    "SEARCH",
    "SEARCHES",
    "STREAMS",
    "STREAM_LAYOUTS",
    "MAX_GROUPS",
    "MODES",
    "TENSOR",
    "TRIALS",
    "Allocation",
    "BlockStats",
    "CodingPlan",
    "Jpeg2k",
    "JpegXL",
    "LatentRotation",
    "PlaneCodec",
    "PlaneCoder",
    "PlaneSetup",
    "TexelOrders",
    "TileMeasure",
    "Zstd",
    "_from_uint",
    "_to_uint",
    "allocate",
    "best_under_budget",
    "check_meta",
    "choose",
    "color_matrix",
    "decode_tile",
    "get_codec",
    "map_bytes",
    "measure_tile",
    "merge_measures",
    "plan_coding",
    "plan_with_orders",
    "plane_gains",
    "plane_map",
    "plane_ranks",
    "predicted_mse",
    "rd_frontier",
    "register_codec",
    "plane_setup",
    "setup_for_model",
    "spatial_setup",
]
