"""Where trajectory sweeps run: a local process pool, or a Dask cluster (issue 18.4).

One :class:`SweepRunner` per application, opened lazily on the first sweep and closed by the
lifespan. ``BONEDRILL_DASK_SCHEDULER`` set: the chunks go to that Dask scheduler
(``distributed.Client(address).get_executor()``); otherwise to a ``ProcessPoolExecutor`` of
``BONEDRILL_SWEEP_WORKERS`` processes started with ``forkserver`` (a fork of a threaded
server could inherit a held lock). Either way the server's event loop and the live path's
threads only wait: the simulations run in other processes, the GIL stays free.

The scan's index goes to the workers as ``services.sweep.IndexFiles`` under the data
directory (``scans/<id>/sweep-index/``, written by the scan's first sweep), memory-mapped by
each worker once. The sweep's own thread only submits chunks and waits.
"""

from __future__ import annotations

import asyncio
import logging
import multiprocessing
import os
import threading
from collections.abc import Callable
from concurrent.futures import Executor, ProcessPoolExecutor, ThreadPoolExecutor
from pathlib import Path
from typing import Any, TypeVar

from services import sweep as sweep_core
from services.geometry import ScrewPath
from services.path import CloudIndex

log = logging.getLogger("bonedrill")
T = TypeVar("T")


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
    workers : int
        Processes of the local pool.
    dask_scheduler : str, optional
        Address of a Dask scheduler (``tcp://host:8786``); None: the local pool.
    max_running : int
        Sweeps at once; one more is refused with :class:`SweepBusy` (a 429).
    """

    def __init__(
        self,
        *,
        workers: int,
        dask_scheduler: str | None = None,
        max_running: int = 1,
    ) -> None:
        self.workers = max(1, int(workers))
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

    def executor(self) -> Executor:
        """The executor, started on first use."""
        with self._lock:
            if self._executor is None:
                if self.dask_scheduler:
                    self._client = _dask_client(self.dask_scheduler)
                    self._executor = self._client.get_executor()
                    log.info("sweeps run on the Dask scheduler at %s", self.dask_scheduler)
                else:
                    self._executor = start_pool(self.workers)
            return self._executor

    def run(
        self,
        index_dir: Path,
        index: CloudIndex,
        path: ScrewPath,
        *,
        options: sweep_core.SimulationOptions,
        radius_mm: float,
        cone_deg: float,
        n_candidates: int,
    ) -> sweep_core.SweepResult:
        """One sweep on the executor (blocking: see :meth:`submit` for the event loop).

        ``index_dir`` receives the index as memory-mappable files on the scan's first sweep.
        """
        if not self._slots.acquire(blocking=False):
            raise SweepBusy("another trajectory sweep is running; try again when it has finished")
        try:
            files = sweep_core.write_index_files(index, index_dir)
            return sweep_core.sweep(
                files,
                path,
                options=options,
                radius_mm=radius_mm,
                cone_deg=cone_deg,
                n_candidates=n_candidates,
                executor=self.executor(),
                chunk_size=max(1, min(50, -(-n_candidates // (4 * self.workers)))),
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
        """Stop the pool (or leave the cluster); the next sweep starts them again."""
        with self._lock:
            if self._thread is not None:
                self._thread.shutdown(wait=False, cancel_futures=True)
            self._thread = None
            if self._client is not None:  # its executor has nothing of its own to stop
                self._client.close()
            elif self._executor is not None:
                self._executor.shutdown(wait=False, cancel_futures=True)
            self._executor, self._client = None, None


_ONE_THREAD = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")
"""BLAS/OpenMP thread counts pinned to 1 in the pool's workers (as Dask's nanny does): the
sweep is parallel across processes, and each worker's BLAS threads would only oversubscribe
the cores."""


def _pid() -> int:
    return os.getpid()


def start_pool(workers: int) -> ProcessPoolExecutor:
    """A forkserver pool with every worker started and one BLAS thread each.

    The forkserver takes the environment it starts with, and its workers take it from it; the
    server's own environment is restored once they run.
    """
    saved = {k: os.environ.get(k) for k in _ONE_THREAD}
    os.environ.update(dict.fromkeys(_ONE_THREAD, "1"))
    try:
        ctx = multiprocessing.get_context("forkserver")
        pool = ProcessPoolExecutor(max_workers=workers, mp_context=ctx)
        pids: set[int] = set()
        for _ in range(20):
            pids |= {f.result() for f in [pool.submit(_pid) for _ in range(2 * workers)]}
            if len(pids) >= workers:
                break
        return pool
    finally:
        for k, v in saved.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v
