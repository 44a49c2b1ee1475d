"""One bounded, niced process pool for the application's CPU work (issue 18.3, issue 14.2).

Simulations, material fits, force plots and the local trajectory sweeps run in the
:class:`ComputePool`'s worker processes, never in the server's: a job there cannot hold the
server's GIL against the live path (a numpy call of 5-50 ms is not preempted by the GIL's
switch interval). The pool is a ``ProcessPoolExecutor`` started with ``forkserver`` (a fork
of a threaded server could inherit a held lock) of ``BONEDRILL_COMPUTE_WORKERS`` processes,
each of which

- lowers its own priority by ``BONEDRILL_COMPUTE_NICE`` (``os.nice``): when the cores are
  busy, the server's live path wins them over a simulation;
- runs BLAS/OpenMP with one thread (the parallelism is across processes);
- opens a scan's index once, memory-mapped (``services.sweep.load_index_files``, an LRU of
  four), from ``scans/<id>/sweep-index/``; :func:`open_index` writes that directory from the
  scan's ``index.npz`` the first time a worker needs it (in the worker: the server never
  loads the index for a pooled simulation).

Bounded: at most ``BONEDRILL_COMPUTE_MAX_PENDING`` jobs admitted and not finished; one more
is refused with :class:`ComputeBusy` (a 429 naming the limit), never an unbounded backlog
that makes every answer late. Jobs the live path depends on (the simulation that arms a
run's recognizer) are admitted past the bound (``bounded=False``): they wait their turn in
the queue, they are not refused. A job whose worker dies (``BrokenProcessPool``: killed,
out of memory) fails with :class:`ComputeFailed` (a 503) and the pool is replaced, so the
next job runs on fresh workers.

The pool starts with the application's lifespan (in a thread: the forkserver's start-up
imports the core, ~1 s) and the lifespan closes it.
"""

from __future__ import annotations

import asyncio
import logging
import multiprocessing
import os
import threading
import time
from collections.abc import Callable
from concurrent.futures import Future, ProcessPoolExecutor
from concurrent.futures.process import BrokenProcessPool
from multiprocessing import forkserver
from pathlib import Path
from typing import Any, TypeVar

import numpy as np
from fastapi import FastAPI, Request
from fastapi.responses import JSONResponse

from services import force
from services import sweep as sweep_core
from services.path import CloudIndex

log = logging.getLogger("bonedrill")
T = TypeVar("T")

INDEX_DIR = "sweep-index"
"""Name of the memory-mappable index directory in a scan's folder."""

ONE_THREAD = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")
"""BLAS/OpenMP thread counts pinned to 1 in the workers (as Dask's nanny does): the work is
parallel across processes, and each worker's BLAS threads would only oversubscribe the cores."""

WORKER_MALLOC = {"MALLOC_TRIM_THRESHOLD_": str(1 << 27), "MALLOC_MMAP_THRESHOLD_": str(1 << 25)}
"""glibc malloc settings of the workers (read when the forkserver starts): a simulation's
per-point buffers (MBs, freed after each job) stay in the heap instead of being mapped and
faulted in again per job (400 k page faults in a 1,000-candidate sweep otherwise)."""

_PRELOAD = ["app.plans", "app.plots"]
"""Imported once by the forkserver, so every worker (and a replacement after a crash) starts
with the core loaded instead of importing it per process."""


class ComputeBusy(Exception):
    """The pool has as many jobs as it admits; the answer is a 429."""


class ComputeFailed(Exception):
    """A worker died under the job (``BrokenProcessPool``); the answer is a 503."""


def install_handlers(app: FastAPI) -> None:
    """Map a full pool to 429 (with Retry-After) and a dead worker to 503, on every route."""

    @app.exception_handler(ComputeBusy)
    async def _busy(_: Request, exc: ComputeBusy) -> JSONResponse:
        return JSONResponse({"detail": str(exc)}, status_code=429, headers={"Retry-After": "2"})

    @app.exception_handler(ComputeFailed)
    async def _failed(_: Request, exc: ComputeFailed) -> JSONResponse:
        return JSONResponse({"detail": str(exc)}, status_code=503, headers={"Retry-After": "2"})


# --- in the workers ------------------------------------------------------------------------


def _init_worker(nice: int, server_pid: int) -> None:
    os.environ.update(dict.fromkeys(ONE_THREAD, "1"))
    if nice > 0:
        try:
            os.nice(nice)
        except OSError:  # not permitted: the worker runs at the server's priority
            log.warning("a compute worker could not lower its priority by %d", nice)
    threading.Thread(
        target=_exit_with, args=(server_pid,), name="server-watch", daemon=True
    ).start()
    # the core's compiled kernels, from numba's on-disk cache (compiled once on a new machine):
    # no job pays for them
    force.warm_up()


def _exit_with(server_pid: int, period_s: float = 0.5) -> None:
    """End this worker once the server process is gone (killed: no shutdown told it).

    A worker holds the write ends of its own call queue and of the forkserver's liveness
    pipe, so neither it nor the forkserver ever sees the server's death by EOF: without
    this they would outlive a ``kill -9`` of the server, forever."""
    while True:
        time.sleep(period_s)
        try:
            os.kill(server_pid, 0)
        except ProcessLookupError:
            os._exit(1)
        except PermissionError:  # the pid was reused by another user's process
            os._exit(1)


def worker_info() -> dict[str, Any]:
    """What a worker is: its pid, niceness and BLAS thread settings (for tests and health)."""
    return {
        "pid": os.getpid(),
        "nice": os.nice(0),
        "threads": {k: os.environ.get(k) for k in ONE_THREAD},
    }


def index_files_of(scan_dir: str | os.PathLike[str]) -> sweep_core.IndexFiles:
    """The memory-mappable index of the scan stored in ``scan_dir`` (not checked here)."""
    return sweep_core.IndexFiles(str(Path(scan_dir) / INDEX_DIR))


def ensure_index_files(files: sweep_core.IndexFiles) -> sweep_core.IndexFiles:
    """Write ``files`` from the scan's ``index.npz`` beside it when it is not there yet.

    Runs where the index is needed (a worker); several writers at once are safe
    (``write_index_files`` renames a complete directory into place, the first one wins).
    """
    target = Path(files.directory)
    if (target / "points_mm.npy").is_file():
        return files
    npz = target.parent / "index.npz"
    if not npz.is_file():
        return files  # load_index_files will say that there is no index
    with np.load(npz, allow_pickle=False) as z:
        index = CloudIndex.from_arrays({k: z[k] for k in z.files})
    return sweep_core.write_index_files(index, target)


def open_index(source: CloudIndex | sweep_core.IndexFiles) -> CloudIndex:
    """``source`` itself, or the index its files hold (memory-mapped, opened once a process)."""
    if isinstance(source, CloudIndex):
        return source
    return sweep_core.load_index_files(ensure_index_files(source))


# --- the pool ------------------------------------------------------------------------------


class ComputePool:
    """The application's process pool, with a bound on admitted jobs.

    Parameters
    ----------
    workers : int
        Processes (>= 1).
    nice : int
        Niceness each worker adds to its own (0: none).
    max_pending : int
        Jobs admitted and not finished (queued or running) at most; one more bounded job is
        refused with :class:`ComputeBusy`.
    """

    def __init__(self, *, workers: int, nice: int = 10, max_pending: int = 64) -> None:
        self.workers = max(1, int(workers))
        self.nice = int(nice)
        self.max_pending = max(1, int(max_pending))
        self._lock = threading.Lock()
        self._executor: ProcessPoolExecutor | None = None
        self._pending = 0
        self._closed = False
        self.restarts = 0
        """How many times a broken pool was replaced."""

    @property
    def pending(self) -> int:
        """Jobs admitted and not finished."""
        return self._pending

    # lifecycle

    def start(self) -> None:
        """Start the workers and wait until every one answers (blocking: call from a thread).

        A closed pool starts again (an application's second lifespan)."""
        with self._lock:
            self._closed = False
        warm_up(self.executor(), self.workers)

    def executor(self) -> ProcessPoolExecutor:
        """The running executor (started on first use, replaced when broken)."""
        with self._lock:
            return self._executor_locked()

    def _executor_locked(self) -> ProcessPoolExecutor:
        if self._closed:
            raise ComputeFailed("the compute pool is closed (the server is shutting down)")
        ex = self._executor
        if ex is not None and getattr(ex, "_broken", False):
            ex.shutdown(wait=False, cancel_futures=True)
            ex, self._executor = None, None
            self.restarts += 1
            log.warning("a compute worker died: the pool was replaced")
        if ex is None:
            ex = self._executor = new_executor(self.workers, self.nice)
        return ex

    def close(self) -> None:
        """Stop the workers; jobs not started are cancelled."""
        with self._lock:
            self._closed = True
            ex, self._executor = self._executor, None
        if ex is not None:
            ex.shutdown(wait=False, cancel_futures=True)

    # jobs

    def submit(
        self, fn: Callable[..., T], /, *args: Any, bounded: bool = True, **kwargs: Any
    ) -> Future[T]:
        """Run ``fn(*args, **kwargs)`` in a worker; its future.

        The future fails with :class:`ComputeFailed` when the worker dies under the job.
        Raises :class:`ComputeBusy` when ``bounded`` and the pool holds ``max_pending`` jobs.
        """
        with self._lock:
            if bounded and self._pending >= self.max_pending:
                raise ComputeBusy(
                    f"the server is busy: {self._pending} computations are waiting or running "
                    f"(the limit is {self.max_pending}, BONEDRILL_COMPUTE_MAX_PENDING); "
                    "try again in a few seconds"
                )
            ex = self._executor_locked()
            try:
                inner = ex.submit(fn, *args, **kwargs)
            except BrokenProcessPool:  # broken between the check and the submit
                ex.shutdown(wait=False, cancel_futures=True)
                self._executor = new_executor(self.workers, self.nice)
                self.restarts += 1
                inner = self._executor.submit(fn, *args, **kwargs)
            self._pending += 1
        out: Future[T] = Future()
        out.set_running_or_notify_cancel()
        inner.add_done_callback(lambda f: self._finished(f, out))
        return out

    def _finished(self, inner: Future[T], out: Future[T]) -> None:
        with self._lock:
            self._pending -= 1
        if inner.cancelled():
            out.set_exception(ComputeFailed("the computation was cancelled (server shutting down)"))
            return
        exc = inner.exception()
        if isinstance(exc, BrokenProcessPool):
            # the executor marks itself broken; the next submit replaces it
            out.set_exception(
                ComputeFailed(
                    "a computation worker stopped unexpectedly (killed or out of memory) while "
                    "working on this request; the workers were restarted: try again"
                )
            )
        elif exc is not None:
            out.set_exception(exc)
        else:
            out.set_result(inner.result())

    def run(self, fn: Callable[..., T], /, *args: Any, bounded: bool = True, **kwargs: Any) -> T:
        """``submit`` and wait (blocking; the waiting thread holds no GIL)."""
        return self.submit(fn, *args, bounded=bounded, **kwargs).result()

    async def run_async(
        self, fn: Callable[..., T], /, *args: Any, bounded: bool = True, **kwargs: Any
    ) -> T:
        """``submit`` and await it on the event loop."""
        return await asyncio.wrap_future(self.submit(fn, *args, bounded=bounded, **kwargs))


def warm_up(executor: ProcessPoolExecutor, workers: int) -> set[int]:
    """Have every worker of ``executor`` started (their pids)."""
    pids: set[int] = set()
    for _ in range(20):
        pids |= {
            f.result()["pid"] for f in [executor.submit(worker_info) for _ in range(2 * workers)]
        }
        if len(pids) >= workers:
            break
    return pids


def new_executor(workers: int, nice: int) -> ProcessPoolExecutor:
    """A forkserver executor whose workers run ``_init_worker(nice, <this process>)``.

    The forkserver takes the environment it starts with (one BLAS thread) and the server's
    own environment is restored once it runs.
    """
    ctx = multiprocessing.get_context("forkserver")
    saved = {k: os.environ.get(k) for k in (*ONE_THREAD, *WORKER_MALLOC)}
    os.environ.update(dict.fromkeys(ONE_THREAD, "1") | WORKER_MALLOC)
    try:
        ctx.set_forkserver_preload(_PRELOAD)
        forkserver.ensure_running()  # now, with this environment (a no-op once it runs)
        return ProcessPoolExecutor(
            max_workers=workers,
            mp_context=ctx,
            initializer=_init_worker,
            initargs=(nice, os.getpid()),
        )
    finally:
        for k, v in saved.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v
