"""Encoding on a Dask cluster: the views of a multi-view encode spread over workers.

``encode --dask ADDRESS`` connects to a running ``dask.distributed`` scheduler;
``encode --workers N`` starts a local cluster of ``N`` worker processes (one
thread each) for the encode and closes it afterwards. What goes to the workers
is the expensive, independent part: reading a view and projecting it onto the
light model (and, after the file is written, decoding it again to measure the
PSNR). Everything that decides the file's bytes in common (learning a
data-driven model, on a sample, the cross-view PCA, the quantisation steps, the
writing) happens once, in the calling process, so the file is byte-identical
to the single-process encode (``tests/test_distributed.py`` checks it on a
two-worker ``LocalCluster``).

What a worker needs: the same btfcompress and torch versions as the client
(planes are computed by the same code), and read access to the input at the
same path (a shared file system or a mount of the object store; an in-memory
BTF is sent to the workers instead). The output is assembled and written by
the client only, so only the client needs to write.
"""

from __future__ import annotations

import contextlib
from collections.abc import Callable, Iterator
from typing import Any

from ..errors import BtfError

__all__ = ["dask_mapper", "local_mapper"]

#: Seconds to wait for a scheduler before giving up.
CONNECT_TIMEOUT = 5


def local_mapper(fn: Callable, items: list) -> list:
    """The single-process map: ``[fn(x) for x in items]``."""
    return [fn(x) for x in items]


def _import_distributed():
    try:
        import distributed
    except ImportError:  # pragma: no cover - depends on the installation
        raise BtfError(
            "--dask/--workers: needs dask.distributed (pip install 'btfcompress[dask]')"
        ) from None
    return distributed


@contextlib.contextmanager
def dask_mapper(address: str | None = None, workers: int | None = None) -> Iterator[Callable]:
    """A ``map(fn, items) -> list`` that runs on a Dask cluster, results in order.

    Exactly one of ``address`` (an existing scheduler, ``tcp://host:port``) or
    ``workers`` (a local cluster of that many processes).
    """
    if (address is None) == (workers is None):
        raise BtfError("--dask/--workers: give exactly one")
    distributed = _import_distributed()
    cluster = None
    if workers is not None:
        if workers < 1:
            raise BtfError(f"--workers: expected >= 1, got {workers}")
        cluster = distributed.LocalCluster(
            n_workers=workers,
            threads_per_worker=1,
            processes=True,
            dashboard_address=None,
            silence_logs=50,
        )
        address = cluster.scheduler_address
    try:
        client = distributed.Client(address, timeout=CONNECT_TIMEOUT, set_as_default=False)
    except (OSError, TimeoutError) as exc:
        if cluster is not None:
            cluster.close()
        reason = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
        raise BtfError(f"--dask {address}: cannot reach the scheduler ({reason})") from None

    def run(fn: Callable, items: list) -> list:
        data = client.scatter(list(items))  # payloads go as data, not in the task graph
        return client.gather(client.map(fn, data, pure=False))

    try:
        yield run
    finally:
        client.close()
        if cluster is not None:
            cluster.close()


def worker_threads(n: int = 1) -> Any:
    """Pin torch to ``n`` threads in a worker (workers are one process per core)."""
    import torch

    if torch.get_num_threads() != n:
        torch.set_num_threads(n)
