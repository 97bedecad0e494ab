"""Where the runs fly: serially in this process, or on Dask distributed workers.

``workers=0`` runs every run here, one after the other (no Dask at all). ``workers=N`` starts a
:class:`distributed.LocalCluster` of N single-threaded worker processes on the loopback
interface, every port ephemeral and no dashboard (the default 8787 may be another user's);
``scheduler=ADDRESS`` uses a cluster someone already runs (``dask scheduler`` and
``dask worker ADDRESS`` on each machine, which needs this package installed). Either way the
rows come back in the order runs finish; the store sorts them.

Single-threaded workers because one run is one thread of Python and CasADi: a second thread per
process would only fight the first for the GIL. For the same reason the local workers run without
Dask's statistical profiler (:data:`WORKER_CONFIG`); the close-down chatter of a cluster
(heartbeats to a scheduler already gone) is silenced, failed runs are rows anyway. Processes
start with one BLAS thread (``OPENBLAS_NUM_THREADS=1``, set by the command line before NumPy
loads): the matrices are tiny.
"""

from __future__ import annotations

import logging
import os
import signal
import threading
import time
from collections.abc import Callable, Iterator, Sequence
from contextlib import AbstractContextManager, contextmanager
from typing import Any

from nmpc_offboard.campaign.expand import RunSpec
from nmpc_offboard.campaign.metrics import STATUS_ERROR, empty_metrics
from nmpc_offboard.campaign.runner import execute_run, spec_columns
from nmpc_offboard.errors import NmpcError

POLL_S = 0.2  # longest wait for a finished run before the store may flush what it holds
CONNECT_TIMEOUT_S = 10.0
RUNNER_MODULE = "nmpc_offboard.campaign.runner"
# The workers' statistical profiler samples every thread's stack every 10 ms, under the GIL:
# measured at 30 % of the throughput of short runs on 2 cores (bench/campaign_scaling.py).
WORKER_CONFIG = {"distributed.worker.profile.enabled": False}


class ClusterError(NmpcError, ConnectionError):
    """The Dask cluster cannot be started or reached, or its workers cannot fly runs."""


def default_workers() -> int:
    """The cores this process may use."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # pragma: no cover - not on Linux
        return max(1, os.cpu_count() or 1)


class SerialExecutor(AbstractContextManager):
    """Every run in this process, in the given order."""

    description = "serial, in-process"

    def __exit__(self, *exc: object) -> None:
        return None

    def rows(self, runs: Sequence[RunSpec], idle: Callable[[], None]) -> Iterator[dict[str, Any]]:
        for run in runs:
            yield execute_run(run)


class DaskExecutor(AbstractContextManager):
    """Runs as tasks of a Dask distributed cluster: a new local one, or one at ``address``."""

    def __init__(self, workers: int | None = None, address: str | None = None):
        import dask
        from distributed import Client, LocalCluster

        self.cluster = None
        try:
            if address is None:
                n = default_workers() if workers is None else int(workers)
                with sigint_ignored(), dask.config.set(WORKER_CONFIG):
                    self.cluster = LocalCluster(n_workers=n, threads_per_worker=1, processes=True,
                                                host="127.0.0.1", scheduler_port=0,
                                                dashboard_address="127.0.0.1:0",
                                                scheduler_kwargs={"dashboard": False},
                                                silence_logs=logging.CRITICAL)
                self.client = Client(self.cluster)
                self.description = f"Dask LocalCluster, {n} worker process{'es' if n != 1 else ''}"
            else:
                self.client = Client(address, timeout=f"{CONNECT_TIMEOUT_S}s")
                self.description = f"Dask scheduler {address}"
        except OSError as exc:
            self._close()
            raise ClusterError(f"cannot reach the Dask scheduler at {address}: {exc}") from None
        try:
            self._check_workers(address)
        except BaseException:
            self._close()
            raise

    def _check_workers(self, address: str | None) -> None:
        if address is not None:
            try:
                self.client.wait_for_workers(1, timeout=CONNECT_TIMEOUT_S)
            except TimeoutError:
                raise ClusterError(f"the Dask scheduler at {address} has no workers (start some with "
                                   f"`dask worker {address}`)") from None
        # A closure is shipped by value, so the check itself needs nothing on the workers.
        module = RUNNER_MODULE

        def can_import() -> bool:
            import importlib.util

            return importlib.util.find_spec(module) is not None

        missing = [w for w, ok in self.client.run(can_import).items() if not ok]
        if missing:
            raise ClusterError(f"workers {', '.join(missing)} cannot import {module}: install "
                               "nmpc-offboard on every worker (pip install nmpc-offboard)")

    @property
    def workers(self) -> int:
        return len(self.client.scheduler_info().get("workers", {}))

    def rows(self, runs: Sequence[RunSpec], idle: Callable[[], None]) -> Iterator[dict[str, Any]]:
        """Submit every run; yield each row as it finishes (a task that died with its worker is
        an error row); cancel what is left when the caller stops early (Ctrl-C)."""
        from distributed import as_completed

        by_key = {f"run-{r.run_id}": r for r in runs}
        futures = self.client.map(execute_run, list(runs), key=list(by_key), retries=0)
        pending = {f.key: f for f in futures}
        done = as_completed(futures, with_results=True, raise_errors=False)
        try:
            while pending:
                batch = done.next_batch(block=False)
                if not batch:
                    idle()
                    time.sleep(POLL_S)
                    continue
                for future, result in batch:
                    pending.pop(future.key, None)
                    future.release()
                    yield result if isinstance(result, dict) else lost_row(by_key[future.key], result)
        finally:
            if pending:
                self.client.cancel(list(pending.values()), force=True)

    def __exit__(self, *exc: object) -> None:
        self._close()

    def _close(self) -> None:
        client = getattr(self, "client", None)
        if client is not None:
            client.close()
        if self.cluster is not None:
            self.cluster.close()


@contextmanager
def sigint_ignored() -> Iterator[None]:
    """SIGINT ignored while worker processes start (an ignored signal stays ignored in a child).

    A terminal's Ctrl-C goes to the whole process group; without this every worker would die
    with a KeyboardInterrupt traceback while the driver is cancelling its tasks cleanly.
    """
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    previous = signal.signal(signal.SIGINT, signal.SIG_IGN)
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, previous)


def lost_row(run: RunSpec, error: object) -> dict[str, Any]:
    """The row of a run whose task failed outside :func:`execute_run` (its worker died)."""
    row = spec_columns(run)
    row.update(empty_metrics())
    row.update({"status": STATUS_ERROR, "success": False, "wall_s": None,
                "error": f"task lost: {type(error).__name__}: {error}"[:2000]})
    return row


def make_executor(workers: int | None, scheduler: str | None) -> SerialExecutor | DaskExecutor:
    """Serial for ``workers == 0``, else Dask (a local cluster, or the scheduler given)."""
    if scheduler is None and workers == 0:
        return SerialExecutor()
    return DaskExecutor(workers=workers, address=scheduler)
