"""Multi-view encoding on a two-worker Dask LocalCluster: the same bytes as one process."""

from __future__ import annotations

import pytest

from btfcompress.codec.multiview import encode_multiview
from btfcompress.errors import BtfError
from btfcompress.io.multiview import write_btfm
from btfcompress.simulate import simulate_views

distributed = pytest.importorskip("distributed")


@pytest.fixture(scope="module")
def mapper():
    from btfcompress.codec.distributed import dask_mapper

    with dask_mapper(workers=2) as run:
        yield run


@pytest.mark.filterwarnings("ignore::DeprecationWarning")
@pytest.mark.filterwarnings("ignore::ResourceWarning")
@pytest.mark.parametrize("on_disk", [True, False])
def test_dask_encode_is_byte_identical(tmp_path, mapper, on_disk):
    m = simulate_views("gravel", views=4, size=12, lights=20, seed=5, quiet=True)
    data = m
    if on_disk:
        data = write_btfm(m, tmp_path / "g.btfm")
    kw = {"basis": "legendre-fourier", "order": 3, "quant": "u8", "view_energy": 0.99}
    one = encode_multiview(data, tmp_path / "one.btfc", **kw)
    two = encode_multiview(data, tmp_path / "two.btfc", mapper=mapper, **kw)
    assert (tmp_path / "one.btfc").read_bytes() == (tmp_path / "two.btfc").read_bytes()
    assert one["psnr_db"] == two["psnr_db"]


def test_unreachable_scheduler_is_one_line():
    from btfcompress.codec.distributed import dask_mapper

    with pytest.raises(BtfError, match="cannot reach the scheduler"):
        with dask_mapper(address="tcp://127.0.0.1:9"):
            pass


def test_cli_dask_errors_are_one_line(tmp_path):
    import subprocess
    import sys

    m = simulate_views("flat", views=2, size=8, lights=6, quiet=True)
    write_btfm(m, tmp_path / "f.btfm")
    from btfcompress.io import write_native

    write_native(m.view(0), tmp_path / "f.btfd")
    base = [
        sys.executable,
        "-m",
        "btfcompress",
        "encode",
        "--basis",
        "legendre-fourier",
        "--order",
        "1",
    ]
    cases = [
        (
            [
                str(tmp_path / "f.btfm"),
                "-o",
                str(tmp_path / "a.btfc"),
                "--dask",
                "tcp://127.0.0.1:9",
            ],
            "cannot reach the scheduler",
        ),
        (
            [str(tmp_path / "f.btfd"), "-o", str(tmp_path / "b.btfc"), "--workers", "2"],
            "multi-view",
        ),
    ]
    for extra, needle in cases:
        r = subprocess.run(base + extra, capture_output=True, text=True)
        assert r.returncode == 2, r.stderr
        assert needle in r.stderr and len(r.stderr.strip().splitlines()) == 1
    assert not (tmp_path / "a.btfc").exists() and not (tmp_path / "b.btfc").exists()
