"""Where trajectory sweeps run: a local process pool, or a Dask cluster (issue 18.4).

One :class:`SweepRunner` per application, opened lazily on the first sweep and closed by the
lifespan. ``BONEDRILL_DASK_SCHEDULER`` set: the chunks go to that Dask scheduler
(``distributed.Client(address).get_executor()``); otherwise to a ``ProcessPoolExecutor`` of
``BONEDRILL_SWEEP_WORKERS`` processes started with ``forkserver`` (a fork of a threaded
server could inherit a held lock). Either way the server's event loop and the live path's
threads only wait: the simulations run in other processes, the GIL stays free.

The scan's index goes to the workers as ``services.sweep.IndexFiles`` under the data
directory (``scans/<id>/sweep-index/``), memory-mapped by each worker once.
"""

from __future__ import annotations

import logging
import multiprocessing
import os
import threading
from concurrent.futures import Executor, ProcessPoolExecutor
from pathlib import Path
from typing import Any

from services import sweep as sweep_core
from services.geometry import ScrewPath
from services.path import CloudIndex

log = logging.getLogger("bonedrill")


class SweepBusy(Exception):
    """As many sweeps as the runner allows are already running."""


class SweepRunner:
    """The executor sweeps run on, and a bound on how many run at once.

    Parameters
    ----------
    data_dir : Path
        The server's data directory (the index files go under ``scans/<id>/sweep-index``).
    workers : int
        Processes of the local pool.
    dask_scheduler : str, optional
        Address of a Dask scheduler (``tcp://host:8786``); None: the local pool.
    max_running : int
        Sweeps at once; one more is refused with :class:`SweepBusy` (a 429).
    """

    def __init__(
        self,
        data_dir: Path,
        *,
        workers: int,
        dask_scheduler: str | None = None,
        max_running: int = 1,
    ) -> None:
        self.data_dir = Path(data_dir)
        self.workers = max(1, int(workers))
        self.dask_scheduler = dask_scheduler or None
        self._slots = threading.BoundedSemaphore(max_running)
        self._lock = threading.Lock()
        self._executor: Executor | None = None
        self._client: Any = None

    @property
    def kind(self) -> str:
        return "dask" if self.dask_scheduler else "process-pool"

    def executor(self) -> Executor:
        """The executor, started on first use."""
        with self._lock:
            if self._executor is None:
                if self.dask_scheduler:
                    import distributed  # the optional extra "cluster"

                    self._client = distributed.Client(self.dask_scheduler)
                    self._executor = self._client.get_executor()
                    log.info("sweeps run on the Dask scheduler at %s", self.dask_scheduler)
                else:
                    ctx = multiprocessing.get_context("forkserver")
                    self._executor = ProcessPoolExecutor(max_workers=self.workers, mp_context=ctx)
            return self._executor

    def index_files(self, scan_id: str, index: CloudIndex) -> sweep_core.IndexFiles:
        """The scan's index as memory-mappable files (written once per scan)."""
        return sweep_core.write_index_files(
            index, self.data_dir / "scans" / scan_id / "sweep-index"
        )

    def run(
        self,
        scan_id: str,
        index: CloudIndex,
        path: ScrewPath,
        *,
        options: sweep_core.SimulationOptions,
        radius_mm: float,
        cone_deg: float,
        n_candidates: int,
    ) -> sweep_core.SweepResult:
        """One sweep on the executor (blocking: call it from a worker thread)."""
        if not self._slots.acquire(blocking=False):
            raise SweepBusy("another trajectory sweep is running; try again when it has finished")
        try:
            files = self.index_files(scan_id, index)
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

    def close(self) -> None:
        with self._lock:
            if self._executor is not None:
                self._executor.shutdown(wait=False, cancel_futures=True)
            if self._client is not None:
                self._client.close()
            self._executor, self._client = None, None


def default_workers() -> int:
    return os.cpu_count() or 1
