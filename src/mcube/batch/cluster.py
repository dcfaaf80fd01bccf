"""Batch cases on a Dask cluster (``--scheduler``): a shared filesystem is assumed."""
from __future__ import annotations

import logging
import os
import time

from ..errors import UsageError
from .case import WORKER_DIED, empty_row, run_case


# ---------------------------------------------------------------------------
# Dask
# ---------------------------------------------------------------------------
def dask_client(scheduler: str | None, client, workers: int):
    """(client or None, things to close afterwards) for ``--scheduler`` / ``client``."""
    if client is not None:
        return client, []
    if not scheduler:
        return None, []
    try:
        from distributed import Client, LocalCluster
    except ImportError:
        raise UsageError("--scheduler needs dask.distributed: pip install 'dask[distributed]'") from None
    # Dask logs every connection at INFO; mcube's own lines are what matter here.
    logging.getLogger("distributed").setLevel(logging.WARNING)
    if scheduler == "local":
        cluster = LocalCluster(n_workers=workers, threads_per_worker=1, processes=False, dashboard_address=None)
        c = Client(cluster)
        return c, [c, cluster]
    if "://" not in scheduler:
        raise UsageError(f"--scheduler takes tcp://HOST:PORT or 'local', got {scheduler!r}")
    try:
        c = Client(scheduler, timeout=10)
    except (OSError, TimeoutError) as exc:
        raise UsageError(f"cannot reach the Dask scheduler at {scheduler} ({type(exc).__name__}); "
                         "start one with `dask scheduler` and workers with `dask worker ADDRESS`") from None
    return c, [c]


def run_dask(client, tasks: list[dict], finished) -> None:
    """Submit every task to the cluster; a task's exception or a killed worker becomes a failed row."""
    from distributed import as_completed

    futures = {client.submit(run_case, t, key=f"mcube-case-{i}-{os.getpid()}-{time.time_ns()}", pure=False): t
               for i, t in enumerate(tasks)}
    try:
        for fut in as_completed(list(futures)):
            task = futures.pop(fut)
            try:
                row = fut.result()
            except Exception as exc:  # noqa: BLE001 - KilledWorker, lost connection, ...
                row = empty_row(task["case"], task["rel_input"], "failed")
                killed = type(exc).__name__ == "KilledWorker"
                row["error"] = WORKER_DIED if killed else f"{type(exc).__name__}: {exc}"
            finished(row)
    except KeyboardInterrupt:
        client.cancel(list(futures))
        raise
