"""The coding stage's seams: the codec registry, a model's plane layout, one colour matrix."""

from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar

import numpy as np
import pytest
import torch

from btfcompress import get_basis
from btfcompress.codec import Colour
from btfcompress.codec import planes as pc
from btfcompress.core import color, directions
from btfcompress.infra.errors import BtfError
from btfcompress.lighting import relight
from btfcompress.models import BasisModel, LightModel, PlaneLayout, build_light_model


@dataclass(frozen=True)
class _Raw(pc.PlaneCodec):
    """A codec the stage has never heard of: the plane's bytes, uncompressed."""

    name: ClassVar[str] = "raw-test"
    knob: ClassVar[str] = "lossless"

    def _encode(self, image, level):
        return image.astype("<u2").tobytes()

    def _decode(self, data, shape):
        return np.frombuffer(data, dtype="<u2").reshape(shape)


def test_a_registered_codec_runs_through_the_stage_without_a_branch_on_its_name():
    pc.register_codec(_Raw(("zq8", None)))
    try:
        codec = pc.get_codec("raw-test")
        gen = torch.Generator().manual_seed(0)
        planes = torch.rand(3, 16, 20, generator=gen)
        dirs = directions.fibonacci_hemisphere(30)
        model = BasisModel(get_basis("hsh", order=1), [3])
        setup = pc.setup_for_model(model, dirs)
        plan = pc.plan_coding([planes], 1, setup, codec, lossless=True)
        blobs = plan.tile_blobs(0)
        # the raw bytes: its own encode (stacking saves nothing here, so one per plane)
        assert [len(b) for b in blobs] == [2 * 16 * 20] * 3
        meta = plan.coder.to_meta()
        coder = pc.PlaneCoder.from_meta(meta, plan.coder.tensors())
        back = coder.decode_tile(b"".join(blobs), [len(b) for b in blobs], (16, 20))
        step = float(np.max(plan.coder.scale))
        assert float(np.abs(back - planes.numpy()).max()) <= step  # lossless up to the 16-bit map
    finally:
        del pc.CODECS["raw-test"]


def test_cli_codec_choices_are_the_registry():
    import argparse

    from btfcompress.cli import build_parser

    sub = next(a for a in build_parser()._actions if isinstance(a, argparse._SubParsersAction))
    option = next(a for a in sub.choices["encode"]._actions if "--codec" in a.option_strings)
    assert list(option.choices) == list(pc.CODECS) == ["jpegxl", "jpeg2k", "zstd"]


def test_codec_effort_is_refused_where_a_codec_has_none():
    assert pc.get_codec("jpegxl", effort=7).effort == 7
    with pytest.raises(BtfError, match="only jpegxl 1..9 has an effort"):
        pc.get_codec("jpeg2k", effort=3)
    with pytest.raises(BtfError, match="only jpegxl"):
        pc.get_codec("jpegxl", effort=12)
    with pytest.raises(BtfError, match="zq1..zq15 or lq1..lq15"):
        pc.get_codec("zstd").with_levels(("zq99",))


def test_plane_layouts_of_the_library_models():
    lf = get_basis("legendre-fourier", order=2)
    layout = BasisModel(lf, [9, 4, 4]).plane_layout()
    assert layout.basis is lf and layout.counts == (9, 4, 4) and layout.orthonormal
    assert layout.channels == (0,) * 9 + (1,) * 4 + (2,) * 4
    assert layout.ranks == tuple(range(9)) + tuple(range(4)) * 2
    joint = build_light_model("pca", channels=3, coeffs=5).plane_layout()
    assert joint.channels == (-1,) * 5 and joint.ranks == tuple(range(5)) and joint.orthonormal
    per = build_light_model(
        "pca", channels=3, coeffs=2, options={"joint": False, "clusters": 3}
    ).plane_layout()
    assert per.channels == (0, 0, 1, 1, 2, 2, -1) and per.exact == (6,) and per.ranks is None
    lrgb = build_light_model("ptm-lrgb", channels=3, coeffs=9).plane_layout()
    assert lrgb.basis is None and not lrgb.orthonormal and lrgb.ranks is None
    with pytest.raises(BtfError, match="counts"):
        PlaneLayout(channels=(0, 0), basis=lf, counts=(3,))


class _ThirdParty(LightModel):
    """A model outside the library: least squares in a basis, named nothing the stage knows."""

    kind = "third-party-test"

    def __init__(self, basis, k):
        self.design_basis, self.k = basis, k

    @property
    def num_latents(self):
        return self.k

    @property
    def channels(self):
        return 1

    def plane_layout(self):
        return PlaneLayout(
            channels=(0,) * self.k, basis=self.design_basis, counts=(self.k,), orthonormal=True
        )


def test_setup_reads_only_the_layout_and_makes_the_planes_orthonormal():
    dirs = directions.fibonacci_hemisphere(40)
    basis = get_basis("hsh", order=2)
    setup = pc.setup_for_model(_ThirdParty(basis, 9), dirs)
    a = basis.evaluate(dirs.to(torch.float64))
    q = a.numpy() @ np.linalg.inv(setup.rotation.blocks[0])
    eig = np.linalg.eigvalsh(q.T @ q)  # R is stored in float16 when it keeps this within
    assert np.abs(eig - 1).max() <= pc.F16_TOLERANCE  # F16_TOLERANCE (else float32)
    assert setup.gains.tolist() == [1 / 40] * 9
    # the same numbers as the library's own analytic model
    same = pc.setup_for_model(BasisModel(basis, [9]), dirs)
    assert np.array_equal(same.rotation.blocks[0], setup.rotation.blocks[0])
    assert pc.plane_ranks(BasisModel(basis, [9])) == list(range(9))
    with pytest.raises(BtfError, match="nested light model"):
        pc.plane_ranks(_ThirdParty(basis, 9))  # no ranks declared


@pytest.mark.parametrize("mode", ["rgb", "ycbcr", "ycocg"])
def test_one_colour_matrix(mode):
    m = color.color_matrix(mode)
    assert relight.color_matrix is color.color_matrix and pc.color_matrix is color.color_matrix
    assert torch.equal(Colour(mode).matrix(), m)
    rgb = torch.rand(20, 3, dtype=torch.float64) * 0.6 + 0.2  # inside the cube: no clamp
    y = Colour(mode).forward(rgb)
    assert torch.allclose(y @ m.T, rgb, atol=1e-12)
    assert torch.allclose(Colour(mode).inverse(y), rgb, atol=1e-12)
