"""Where trajectory sweeps run: the application's compute pool, or a Dask cluster (issue 18.4).

One :class:`SweepRunner` per application, closed by the lifespan. ``BONEDRILL_DASK_SCHEDULER``
set: the chunks go to that Dask scheduler (``distributed.Client(address).get_executor()``);
otherwise to the workers of the application's :class:`app.compute.ComputePool` (forkserver,
niced, one BLAS thread each), the same processes that run simulations. Either way the
server's event loop and the live path's threads only wait: the simulations run in other
processes, the GIL stays free.

A Dask cluster's workers should not keep Dask's own ``MALLOC_TRIM_THRESHOLD_=65536`` (the
nanny's ``distributed.nanny.pre-spawn-environ``): it also fixes glibc's mmap threshold at
128 kB, so each candidate's per-point buffers are mapped afresh and fault in again (~1,100
faults a candidate), which costs ~30 % more CPU than the local pool. On connecting, the
runner logs a warning naming the workers that do; bench/README.md ("Trajectory sweep") gives
the workers' configuration (:data:`DASK_WORKER_ENVIRON`).

The scan's index goes to the workers as ``services.sweep.IndexFiles`` under the data
directory (``scans/<id>/sweep-index/``, written from the scan's ``index.npz`` by a worker the
first time one needs it), memory-mapped by each worker once. The sweep's own thread only
submits chunks and waits. A sweep's chunks do not count against the pool's bound on pending
jobs (a sweep is one admitted job; at most ``max_running`` run at once); simulations queued
behind a running sweep's chunks wait for them.
"""

from __future__ import annotations

import asyncio
import logging
import os
import threading
from collections.abc import Callable
from concurrent.futures import Executor, ThreadPoolExecutor
from pathlib import Path
from typing import Any, TypeVar

from app.compute import (
    WORKER_MALLOC,
    ComputePool,
    ensure_index_files,
    index_files_of,
)
from services import sweep as sweep_core
from services.geometry import ScrewPath

log = logging.getLogger("bonedrill")
T = TypeVar("T")


DASK_WORKER_ENVIRON = dict(WORKER_MALLOC)
"""What a Dask worker's nanny should set (``distributed.nanny.pre-spawn-environ``), as the
compute pool's workers have it: trim the heap only above 128 MB, map only above 32 MB
(glibc's largest threshold)."""

_DASK_DEFAULT_TRIM = "65536"


def _check_dask_workers(client: Any) -> None:
    """Log a warning for workers started with Dask's 64 kB trim threshold (see above)."""
    try:
        # os.getenv: a function every worker has (they need not have the app installed)
        trims = client.run(os.getenv, "MALLOC_TRIM_THRESHOLD_")
    except Exception as exc:  # noqa: BLE001 - a check only: the sweep itself says what fails
        log.info("could not read the Dask workers' malloc settings: %s", exc)
        return
    slow = sorted(w for w, trim in trims.items() if trim == _DASK_DEFAULT_TRIM)
    if slow:
        log.warning(
            "%d Dask worker(s) run with MALLOC_TRIM_THRESHOLD_=65536 (Dask's default): sweeps "
            "there cost ~30 %% more CPU; set distributed.nanny.pre-spawn-environ to %s on the "
            "workers (%s)",
            len(slow),
            DASK_WORKER_ENVIRON,
            ", ".join(slow),
        )


def chunk_size_for(n_candidates: int, workers: int) -> int:
    """Most candidates per task of a sweep on ``workers`` processes: about four tasks per
    worker, at most 50 candidates each (the tasks shrink towards the end on top of this)."""
    return max(1, min(50, -(-n_candidates // (4 * workers))))


class SweepBusy(Exception):
    """As many sweeps as the runner allows are already running."""


class SweepUnavailable(Exception):
    """The configured Dask cluster cannot be used (not installed, not reachable)."""


def _dask_client(address: str) -> Any:
    try:
        import distributed  # the optional extra "cluster"
    except ImportError as exc:
        raise SweepUnavailable(
            "BONEDRILL_DASK_SCHEDULER is set but dask[distributed] is not installed on the "
            "server (install the 'cluster' extra: pip install -e '.[cluster]')"
        ) from exc
    try:
        return distributed.Client(address, timeout=10)
    except (OSError, TimeoutError, ValueError) as exc:
        raise SweepUnavailable(
            f"the Dask scheduler at {address!r} (BONEDRILL_DASK_SCHEDULER) cannot be reached: {exc}"
        ) from exc


class SweepRunner:
    """The executor sweeps run on, and a bound on how many run at once.

    Parameters
    ----------
    pool : ComputePool
        The application's compute pool (the local executor).
    owns_pool : bool
        Whether :meth:`close` closes ``pool`` (a pool of the sweeps' own).
    dask_scheduler : str, optional
        Address of a Dask scheduler (``tcp://host:8786``); None: the local pool.
    max_running : int
        Sweeps at once; one more is refused with :class:`SweepBusy` (a 429).
    """

    def __init__(
        self,
        *,
        pool: ComputePool,
        owns_pool: bool = False,
        dask_scheduler: str | None = None,
        max_running: int = 1,
    ) -> None:
        self.pool = pool
        self._owns_pool = owns_pool
        self.dask_scheduler = dask_scheduler or None
        self._slots = threading.BoundedSemaphore(max_running)
        self._lock = threading.Lock()
        self._executor: Executor | None = None
        self._client: Any = None
        self._max_running = max_running
        self._thread: ThreadPoolExecutor | None = None

    @property
    def kind(self) -> str:
        return "dask" if self.dask_scheduler else "process-pool"

    @property
    def workers(self) -> int:
        return self.pool.workers

    def executor(self) -> Executor:
        """The executor: the Dask client's (connected on first use) or the compute pool's."""
        if not self.dask_scheduler:
            return self.pool.executor()
        with self._lock:
            if self._executor is None:
                self._client = _dask_client(self.dask_scheduler)
                _check_dask_workers(self._client)
                self._executor = self._client.get_executor()
                log.info("sweeps run on the Dask scheduler at %s", self.dask_scheduler)
            return self._executor

    def run(
        self,
        scan_dir: Path,
        path: ScrewPath,
        *,
        options: sweep_core.SimulationOptions,
        radius_mm: float,
        cone_deg: float,
        n_candidates: int,
    ) -> sweep_core.SweepResult:
        """One sweep of the scan stored in ``scan_dir`` on the executor (blocking: see
        :meth:`submit` for the event loop). A pool worker writes the scan's index files on
        their first use (for Dask, this thread: the cluster's workers read them from the
        shared data directory). A worker that dies under a chunk fails the sweep with
        ComputeFailed."""
        if not self._slots.acquire(blocking=False):
            raise SweepBusy("another trajectory sweep is running; try again when it has finished")
        try:
            executor = self.executor()
            files = index_files_of(scan_dir)
            if self.dask_scheduler:  # here: a Dask worker needs nothing but ``services``
                files = ensure_index_files(files)
            else:  # in a worker: the server's process never loads the index for it
                files = executor.submit(ensure_index_files, files).result()
            return sweep_core.sweep(
                files,
                path,
                options=options,
                radius_mm=radius_mm,
                cone_deg=cone_deg,
                n_candidates=n_candidates,
                executor=executor,
                chunk_size=chunk_size_for(n_candidates, self.workers),
            )
        finally:
            self._slots.release()

    async def submit(self, fn: Callable[[], T]) -> T:
        """Run ``fn`` (which calls :meth:`run`) on the runner's own thread and await it, so
        neither the event loop nor the route worker threads wait for a sweep."""
        with self._lock:
            if self._thread is None:
                self._thread = ThreadPoolExecutor(self._max_running, thread_name_prefix="sweep")
            thread = self._thread
        return await asyncio.wrap_future(thread.submit(fn))

    def close(self) -> None:
        """Stop the sweep thread and leave the cluster (the lifespan closes the pool)."""
        with self._lock:
            if self._thread is not None:
                self._thread.shutdown(wait=False, cancel_futures=True)
            self._thread = None
            if self._client is not None:  # its executor has nothing of its own to stop
                self._client.close()
            self._executor, self._client = None, None
        if self._owns_pool:
            self.pool.close()
