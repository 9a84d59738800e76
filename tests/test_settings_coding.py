"""The coding-fields validator (``settings.check_coding``): the same one-line errors as
``EncodeSettings.validate``, on the coding fields alone, and the multi-view encoder uses it."""

from __future__ import annotations

import pytest

from btfcompress.settings import CODING_FIELDS, GROUPS, EncodeSettings, SettingError, check_coding

#: One bad value (or bad combination) of the coding fields per case.
BAD = [
    {"quant": "u4"},
    {"codec": "webp"},
    {"texel_orders": "sometimes"},
    {"max_bytes": 0},
    {"max_bytes": 2.5},
    {"coding_loss": 0.0},
    {"coding_loss": float("nan")},
    {"target_psnr": -1.0},
    {"codec_effort": 10},
    {"codec_effort": True},
    {"codec_effort": 5, "codec": "zstd"},
    {"quant": "u8", "lossless": True},
    {"quant": "u8", "codec": "zstd"},
    {"quant": "f16", "coding_loss": 0.5},
    {"quant": "u16", "codec_effort": 3},
    {"quant": "u8", "target_psnr": 30.0},
    {"quant": "u8", "max_bytes": 10_000},
    {"texel_orders": "auto", "quant": "u8"},
    {"texel_orders": "auto", "lossless": True},
    {"target_psnr": 30.0, "max_bytes": 10_000},
]


def _message(fn) -> tuple[str, tuple[str, ...]]:
    with pytest.raises(SettingError) as info:
        fn()
    return str(info.value), info.value.fields


@pytest.mark.parametrize("bad", BAD, ids=lambda b: ",".join(f"{k}={v}" for k, v in b.items()))
def test_same_error_as_the_whole_settings(bad):
    """The reference: the same fields validated with a fixed light model around them."""
    whole = _message(lambda: EncodeSettings(basis="hsh", order=2, **bad).validate())
    alone = _message(lambda: check_coding(bad))
    assert alone == whole
    assert "\n" not in alone[0] and set(alone[1]) & set(bad)


def test_auto_meets_a_target_with_quantised_planes():
    """A target with ``quant``: refused for a fixed model, taken by auto (its choice)."""
    fields = {"quant": "u8", "max_bytes": 10_000}
    with pytest.raises(SettingError, match="max_bytes: is for image-coded planes"):
        check_coding(fields)
    assert check_coding(fields, strategy="auto")["max_bytes"] == 10_000
    EncodeSettings(basis="auto", **fields).validate()  # the same rule in the whole settings


def test_texel_orders_need_no_spatial_stage():
    with pytest.raises(SettingError, match="not spatial PCA"):
        check_coding({"texel_orders": "always"}, spatial=True)
    check_coding({"texel_orders": "always"})


def test_defaults_filled_in_and_unknown_refused():
    got = check_coding({"codec": "zstd"})
    assert set(got) == set(CODING_FIELDS)
    assert got["codec"] == "zstd" and got["coding_loss"] == EncodeSettings().coding_loss
    with pytest.raises(SettingError, match="^order: not a coding setting$"):
        check_coding({"order": 2})


def test_coding_fields_are_the_coding_group_and_the_targets():
    assert set(CODING_FIELDS) == set(GROUPS["coding"]) | {"target_psnr", "max_bytes"}


@pytest.mark.parametrize(
    "bad",
    [{"quant": "u8", "lossless": True}, {"codec": "webp"}, {"target_psnr": 30.0, "max_bytes": 9}],
)
def test_multiview_encoder_refuses_with_the_same_line(tmp_path, bad):
    """The multi-view encoder takes loose keywords: it refuses them as the settings do,
    before writing anything."""
    from btfcompress.codec.multiview import encode_multiview
    from btfcompress.simulate import simulate_views

    mv = simulate_views("gravel", views=2, size=8, lights=12, seed=1, quiet=True)
    want = _message(lambda: check_coding(bad))
    got = _message(
        lambda: encode_multiview(mv, tmp_path / "m.btfc", basis="hsh", order=1, quiet=True, **bad)
    )
    assert got == want
    assert list(tmp_path.iterdir()) == []
