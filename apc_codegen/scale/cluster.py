"""The Dask cluster that campaigns and sweeps run on: a loopback LocalCluster or a given one.

Campaigns and sweeps submit plain functions of plain data to a :class:`distributed.Client`;
this module only opens that client. Without a scheduler address it starts a
:class:`distributed.LocalCluster` on ``127.0.0.1`` (one single-threaded worker process per
core by default, no dashboard) and shuts it down afterwards; with an address it connects to
that cluster and leaves it running.
"""

from __future__ import annotations

import argparse
import logging
import os
from contextlib import contextmanager
from typing import Iterator

from apc_codegen.errors import ApcError

__all__ = ["ClusterError", "dask_client", "worker_count", "progress", "positive_int",
           "add_cluster_arguments"]

#: Seconds to wait for the workers of a given scheduler before giving up.
CONNECT_TIMEOUT = 30


class ClusterError(ApcError, ConnectionError):
    """The Dask cluster cannot be reached or has no workers (exit 8: README, "Exit codes")."""

    exit_code = 8


@contextmanager
def dask_client(scheduler: str | None = None, n_workers: int | None = None) -> Iterator:
    """A connected :class:`distributed.Client`, closed (with its LocalCluster) on exit.

    Parameters
    ----------
    scheduler : str, optional
        Address of a running scheduler (``tcp://HOST:8786``). Without it a LocalCluster is
        started on ``127.0.0.1``.
    n_workers : int, optional
        Worker processes of the LocalCluster (default: one per core), one thread each.

    Raises
    ------
    ClusterError
        The scheduler cannot be reached, or it has no worker within :data:`CONNECT_TIMEOUT`.
    """
    from distributed import Client, LocalCluster

    if scheduler is None:
        with LocalCluster(host="127.0.0.1", n_workers=n_workers or os.cpu_count() or 1,
                          threads_per_worker=1, processes=True, dashboard_address=None,
                          silence_logs=logging.ERROR) as cluster, Client(cluster) as client:
            yield client
        return
    try:
        client = Client(scheduler, timeout=CONNECT_TIMEOUT)
        client.wait_for_workers(1, timeout=CONNECT_TIMEOUT)
    except (OSError, TimeoutError) as exc:
        raise ClusterError(f"cannot use the Dask scheduler at {scheduler}: {exc}") from None
    try:
        yield client
    finally:
        client.close()


def worker_count(client) -> int:
    """Threads the cluster runs tasks on (workers × threads per worker)."""
    return int(sum(client.nthreads().values()))


def progress(futures: list, sizes: list[int], unit: str, enabled: bool = True) -> None:
    """Wait for ``futures`` with a tqdm bar that advances by ``sizes[i]`` when future i ends."""
    from distributed import as_completed
    from tqdm import tqdm

    size = dict(zip((f.key for f in futures), sizes))
    with tqdm(total=sum(sizes), unit=unit, disable=not enabled, dynamic_ncols=True) as bar:
        for fut in as_completed(futures):
            bar.update(size[fut.key])


def positive_int(text: str) -> int:
    """An :mod:`argparse` type: an integer of at least 1."""
    try:
        value = int(text)
    except ValueError:
        value = 0
    if value < 1:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {text!r}")
    return value


def add_cluster_arguments(parser: argparse.ArgumentParser) -> None:
    """``--scheduler`` and ``--workers``, shared by the subcommands that run on Dask."""
    parser.add_argument("--scheduler", help="address of a running Dask scheduler "
                        "(tcp://HOST:8786); default: a LocalCluster on 127.0.0.1")
    parser.add_argument("--workers", type=positive_int,
                        help="workers of the LocalCluster (default: one per core)")
