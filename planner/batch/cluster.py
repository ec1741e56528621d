"""A Dask client: on a local cluster of worker processes by default, or on an existing scheduler by address.

Every worker limits BLAS to one thread (threadpoolctl), as the service's workers do: one refinement's small
matrix products run fastest single-threaded, and the cores go to the worker processes instead.
"""

from __future__ import annotations

import contextlib
import logging
import os
from collections.abc import Iterator

from distributed import Client, LocalCluster
from distributed.diagnostics.plugin import WorkerPlugin

LOCAL_HOST = "127.0.0.1"  # the local cluster listens on loopback only
CONNECT_TIMEOUT_S = 10.0  # an existing scheduler that does not answer in this time is reported, not waited for
SCHEDULER_HTTP = f"{LOCAL_HOST}:0"  # the scheduler's health routes on a free loopback port (8787 may be taken)
CLUSTER_LOGS = logging.ERROR  # the local cluster's own log lines: errors only, the progress bar says the rest


class ClusterUnavailable(Exception):
    """The scheduler at the address cannot be reached (or the address is malformed)."""


class SingleThreadedBlas(WorkerPlugin):
    """Limits BLAS (OpenBLAS, MKL, ...) to one thread in each worker process, on start and on every new worker."""

    name = "planner-single-threaded-blas"

    def setup(self, worker) -> None:
        from threadpoolctl import threadpool_limits

        threadpool_limits(limits=1)


def default_workers() -> int:
    """One worker process per core this process may run on."""
    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1


@contextlib.contextmanager
def connect(address: str | None = None, workers: int | None = None, threads_per_worker: int = 1) -> Iterator[Client]:
    """A client on the scheduler at `address` (e.g. tcp://host:8786), else on a new local cluster of `workers`
    processes (default: one per core) with `threads_per_worker` threads each, on loopback, dashboard off.
    Raises ClusterUnavailable when the scheduler cannot be reached."""
    with contextlib.ExitStack() as stack:
        if address is None:
            cluster = stack.enter_context(LocalCluster(
                n_workers=workers or default_workers(), threads_per_worker=threads_per_worker, processes=True,
                host=LOCAL_HOST, dashboard_address=None, silence_logs=CLUSTER_LOGS,
                scheduler_kwargs={"dashboard": False, "dashboard_address": SCHEDULER_HTTP},
            ))
            client = stack.enter_context(Client(cluster))
        else:
            try:
                client = stack.enter_context(Client(address, timeout=CONNECT_TIMEOUT_S))
            except (OSError, ValueError) as exc:  # timed out, refused; no port, unknown scheme
                raise ClusterUnavailable(f"scheduler {address}: {exc}") from None
        client.register_plugin(SingleThreadedBlas())
        yield client
