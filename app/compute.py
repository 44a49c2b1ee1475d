"""One bounded, niced process pool for the application's CPU work (issue 18.3, issue 14.2).

Simulations, material fits, force plots and the local trajectory sweeps run in the
:class:`ComputePool`'s worker processes, never in the server's: a job there cannot hold the
server's GIL against the live path (a numpy call of 5-50 ms is not preempted by the GIL's
switch interval). The pool is ``BONEDRILL_COMPUTE_WORKERS`` processes started with
``forkserver`` (a fork of a threaded server could inherit a held lock), each with a pipe of
its own to the server (no executor's manager and feeder threads between a job and its
worker), each of which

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
the queue, they are not refused. A job whose worker dies (killed, out of memory) fails with
:class:`ComputeFailed` (a 503); that worker is replaced, and the jobs queued behind it run on
the replacement.

The pool starts with the application's lifespan (in a thread: the forkserver's start-up
imports the core, ~1 s) and the lifespan closes it.
"""

from __future__ import annotations

import asyncio
import ctypes
import logging
import multiprocessing
import os
import pickle
import signal
import threading
import time
import traceback
from collections import deque
from collections.abc import Callable
from concurrent.futures import Executor, Future
from dataclasses import dataclass
from multiprocessing import forkserver
from multiprocessing.connection import Connection, wait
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

_PRELOAD = ["app.plans", "app.plots", "app.warm"]
"""Imported once by the forkserver, so every worker (and a replacement after a crash) starts
with the core loaded, and its compiled kernels (``app.warm``), instead of loading them per
process."""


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
    # no job pays for them (microseconds: the forkserver loaded them, app.warm)
    force.warm_up()


def trimmed(fn: Callable[..., T], /, *args: Any, **kwargs: Any) -> T:
    """``fn(*args, **kwargs)``, then the heap it freed handed back to the system (glibc's
    ``malloc_trim``): for a large job in a worker, such as building a scan of millions of
    points, whose freed heap would otherwise stay resident in the worker until it ends."""
    try:
        return fn(*args, **kwargs)
    finally:
        if _LIBC is not None:
            _LIBC.malloc_trim(0)


def _libc() -> Any:
    try:
        libc = ctypes.CDLL("libc.so.6")
        libc.malloc_trim  # noqa: B018 - glibc only
    except (OSError, AttributeError):
        return None
    return libc


_LIBC = _libc()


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


def _serve(conn: Connection, nice: int, server_pid: int) -> None:
    """A worker's life: initialise, say so, then run one job at a time from ``conn``.

    A job is the pickle of ``(fn, args, kwargs)``; the answer is the pickle of
    ``(True, result)`` or ``(False, exception)`` (an exception that does not pickle is sent
    as a RuntimeError naming it). ``None``, or the server's end closing, ends the worker.

    Ctrl-C in the terminal reaches the whole process group: a worker ignores it, and the
    server, shutting down, closes the pool (a worker dying of it would be replaced first)."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    _init_worker(nice, server_pid)
    conn.send_bytes(pickle.dumps(("ready", os.getpid())))
    while True:
        try:
            data = conn.recv_bytes()
        except (EOFError, OSError):
            return
        try:
            job = pickle.loads(data)
            if job is None:
                return
            fn, args, kwargs = job
            answer = pickle.dumps((True, fn(*args, **kwargs)))
        except BaseException as exc:  # the job's failure is its caller's: sent back
            answer = _failure(exc)
        try:
            conn.send_bytes(answer)
        except (EOFError, OSError):
            return


def _failure(exc: BaseException) -> bytes:
    exc.add_note("(in compute worker " + str(os.getpid()) + ")\n" + traceback.format_exc())
    try:
        return pickle.dumps((False, exc))
    except Exception:  # noqa: BLE001 - an exception that cannot travel is named instead
        return pickle.dumps((False, RuntimeError(f"{type(exc).__name__}: {exc}")))


_DIED = (
    "a computation worker stopped unexpectedly (killed or out of memory) while working on "
    "this request; the workers were restarted: try again"
)


@dataclass
class _Job:
    payload: bytes
    future: Future[Any]
    counted: bool


class _Worker:
    """One worker process, the server's end of its pipe, and the job it runs."""

    def __init__(self, ctx: Any, nice: int, number: int) -> None:
        self.conn, child = ctx.Pipe()
        self.process = ctx.Process(
            target=_serve,
            args=(child, nice, os.getpid()),
            name=f"bonedrill-compute-{number}",
            daemon=True,
        )
        self.process.start()
        child.close()
        self.ready = False
        self.pid: int | None = None
        self.job: _Job | None = None
        self.started = 0.0
        """When its job was written to it (monotonic s)."""
        self.overdue = False
        """Stopped for running past the pool's ``timeout_s``."""


class ComputePool:
    """The application's worker processes, with a bound on admitted jobs.

    Each worker has a pipe of its own to the server: a job is written to an idle worker's pipe
    by the thread that submits it (or, when every worker is busy, queued here and written by
    the pool's reader thread as one finishes), and one reader thread waits on every worker's
    pipe and process at once. A job's round trip is thus one wake-up of the worker and one of
    the reader (and the awaiting event loop's), where a ``ProcessPoolExecutor`` adds its
    manager and queue-feeder threads (0.6-1.0 against 0.27 ms measured on 2 cores for a
    48 KB answer).

    A worker that dies fails the job it was running (:class:`ComputeFailed`) and only that
    one; it is replaced, and the queued jobs run on the replacement.

    Parameters
    ----------
    workers : int
        Processes (>= 1).
    nice : int
        Niceness each worker adds to its own (0: none).
    max_pending : int
        Jobs admitted and not finished (queued or running) at most; one more bounded job is
        refused with :class:`ComputeBusy`.
    timeout_s : float, optional
        A job running longer is stopped with its worker (which is replaced) and fails with
        :class:`ComputeFailed` saying so; None: no limit.
    """

    def __init__(
        self,
        *,
        workers: int,
        nice: int = 10,
        max_pending: int = 64,
        timeout_s: float | None = None,
    ) -> None:
        self.workers = max(1, int(workers))
        self.nice = int(nice)
        self.max_pending = max(1, int(max_pending))
        self.timeout_s = None if timeout_s is None else float(timeout_s)
        self._lock = threading.Lock()
        self._workers: list[_Worker] = []
        self._queue: deque[_Job] = deque()
        self._pending = 0
        self._closed = True
        """No workers (not started yet, or closed)."""
        self._closed_by_close = False
        """Closed by :meth:`close`: only :meth:`start` opens it again (a late job is refused)."""
        self._reader: threading.Thread | None = None
        self._wake_r, self._wake_w = -1, -1
        self._spawned = 0
        self.restarts = 0
        """How many workers died and were replaced."""

    @property
    def pending(self) -> int:
        """Jobs admitted (and counted) and not finished."""
        return self._pending

    def pids(self) -> list[int]:
        """The workers' process ids (of those that are up)."""
        with self._lock:
            return [w.pid for w in self._workers if w.pid is not None]

    # lifecycle

    def start(self) -> None:
        """Start the workers and wait until every one is ready (blocking: call from a thread).

        A closed pool starts again (an application's second lifespan)."""
        self._ensure_running(reopen=True)
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline:
            with self._lock:
                if self._closed:
                    raise ComputeFailed("the compute pool was closed while starting")
                if sum(w.ready for w in self._workers) >= self.workers:
                    return
            time.sleep(0.01)
        raise ComputeFailed("the compute workers did not start within 120 s")

    def _ensure_running(self, *, reopen: bool = False) -> None:
        """Start the workers on first use; a pool closed by :meth:`close` only with ``reopen``."""
        with self._lock:
            if not self._closed:
                return
            if self._closed_by_close and not reopen:
                raise ComputeFailed("the compute pool is closed (the server is shutting down)")
            self._closed = self._closed_by_close = False
            self._wake_r, self._wake_w = os.pipe()
            for _ in range(self.workers):
                self._workers.append(self._spawn())
            self._reader = threading.Thread(target=self._read, name="compute-reader", daemon=True)
            self._reader.start()

    def _spawn(self) -> _Worker:
        """A new worker process (forkserver: the server is threaded, a fork could inherit a
        held lock). The forkserver is started with one BLAS thread in its environment."""
        ctx = _context()
        self._spawned += 1
        return _Worker(ctx, self.nice, self._spawned)

    def executor(self) -> Executor:
        """The pool as a ``concurrent.futures.Executor`` (for the sweeps' chunks): its jobs
        are admitted past the bound and not counted in :attr:`pending`."""
        self._ensure_running()
        return _PoolExecutor(self)

    def close(self) -> None:
        """Stop the workers; jobs queued or running fail with :class:`ComputeFailed`."""
        with self._lock:
            if self._closed:
                return
            self._closed = self._closed_by_close = True
            workers, self._workers = self._workers, []
            jobs = list(self._queue) + [w.job for w in workers if w.job is not None]
            self._queue.clear()
            self._pending = 0
            os.write(self._wake_w, b"x")
        for job in jobs:
            _fail(job.future, ComputeFailed("the computation was cancelled (server shutting down)"))
        for w in workers:
            try:
                w.conn.send_bytes(pickle.dumps(None))
            except OSError:
                pass
        for w in workers:
            w.process.join(timeout=0.5 if w.job is None else 0)
            if w.process.is_alive():
                w.process.terminate()
            w.conn.close()
        if self._reader is not None:
            self._reader.join(timeout=5)
        for fd in (self._wake_r, self._wake_w):
            os.close(fd)

    # jobs

    def submit(
        self, fn: Callable[..., T], /, *args: Any, bounded: bool = True, **kwargs: Any
    ) -> Future[T]:
        """Run ``fn(*args, **kwargs)`` in a worker; its future.

        The future fails with :class:`ComputeFailed` when the worker dies under the job.
        Raises :class:`ComputeBusy` when ``bounded`` and the pool holds ``max_pending`` jobs.
        """
        return self._submit(fn, args, kwargs, bounded=bounded, counted=True)

    def _submit(
        self,
        fn: Callable[..., T],
        args: tuple[Any, ...],
        kwargs: dict[str, Any],
        *,
        bounded: bool,
        counted: bool,
    ) -> Future[T]:
        self._ensure_running()
        future: Future[T] = Future()
        future.set_running_or_notify_cancel()
        job = _Job(pickle.dumps((fn, args, kwargs)), future, counted)
        with self._lock:
            if self._closed:
                raise ComputeFailed("the compute pool is closed (the server is shutting down)")
            if bounded and self._pending >= self.max_pending:
                raise ComputeBusy(
                    f"the server is busy: {self._pending} computations are waiting or running "
                    f"(the limit is {self.max_pending}, BONEDRILL_COMPUTE_MAX_PENDING); "
                    "try again in a few seconds"
                )
            if counted:
                self._pending += 1
            self._queue.append(job)
            sends = self._assign_locked()
        self._send(sends)
        return future

    def run(self, fn: Callable[..., T], /, *args: Any, bounded: bool = True, **kwargs: Any) -> T:
        """``submit`` and wait (blocking; the waiting thread holds no GIL)."""
        return self.submit(fn, *args, bounded=bounded, **kwargs).result()

    async def run_async(
        self, fn: Callable[..., T], /, *args: Any, bounded: bool = True, **kwargs: Any
    ) -> T:
        """``submit`` and await it on the event loop."""
        return await asyncio.wrap_future(self.submit(fn, *args, bounded=bounded, **kwargs))

    # the dispatch (under the lock) and the sends (outside it)

    def _assign_locked(self) -> list[tuple[_Worker, _Job]]:
        sends = []
        for w in self._workers:
            if not self._queue:
                break
            if w.ready and w.job is None:
                w.job, w.started = self._queue.popleft(), time.monotonic()
                sends.append((w, w.job))
        return sends

    def _send(self, sends: list[tuple[_Worker, _Job]]) -> None:
        for w, job in sends:
            try:
                w.conn.send_bytes(job.payload)
            except OSError:  # it died: the reader sees its process end and fails the job
                pass

    def _finish(self, job: _Job) -> None:
        if job.counted:
            self._pending -= 1

    # the reader thread

    def _read(self) -> None:
        while True:
            with self._lock:
                if self._closed:
                    return
                by_conn = {w.conn: w for w in self._workers}
                by_sentinel = {w.process.sentinel: w for w in self._workers}
                wake = self._wake_r
                wait_s = self._stop_overdue_locked()
            try:
                ready = wait([*by_conn, *by_sentinel, wake], timeout=wait_s)
            except (OSError, ValueError):  # closed under the wait: the pool is closing
                continue
            for r in ready:
                if r == wake:
                    os.read(wake, 64)
                    continue
                w = by_conn.get(r) or by_sentinel.get(r)
                if w is None:
                    continue
                try:
                    while w.conn.poll():
                        self._answered(w, w.conn.recv_bytes())
                except (EOFError, OSError):
                    self._died(w)
                    continue
                if r in by_sentinel:
                    self._died(w)

    def _stop_overdue_locked(self) -> float | None:
        """Kill the workers whose job ran past ``timeout_s`` (their ends are seen as deaths);
        how long the reader may wait: until the next job is due, or (none running) at most
        ``timeout_s`` or 5 s, so that a job started meanwhile is checked in time without a
        wake-up of the reader per job. None: no limit."""
        if self.timeout_s is None:
            return None
        now, due = time.monotonic(), min(self.timeout_s, 5.0)
        for w in self._workers:
            if w.job is None or w.overdue:
                continue
            left = w.started + self.timeout_s - now
            if left <= 0:
                w.overdue = True
                log.warning("a compute job ran past %.0f s: its worker is stopped", self.timeout_s)
                w.process.kill()
            else:
                due = min(due, left)
        return due

    def _answered(self, w: _Worker, data: bytes) -> None:
        try:
            answer = pickle.loads(data)
        except BaseException as exc:  # e.g. a result of a class the server cannot import
            answer = (False, exc)
        if answer[0] == "ready":
            with self._lock:
                w.ready, w.pid = True, int(answer[1])
                sends = self._assign_locked()
            self._send(sends)
            return
        with self._lock:
            job, w.job = w.job, None
            if job is not None:
                self._finish(job)
            sends = self._assign_locked()
        self._send(sends)
        if job is None:
            return
        ok, value = answer
        if ok:
            job.future.set_result(value)
        else:
            _fail(job.future, value)

    def _died(self, w: _Worker) -> None:
        with self._lock:
            if w not in self._workers:
                return
            self._workers.remove(w)
            job, w.job = w.job, None
            if job is not None:
                self._finish(job)
            self.restarts += 1
            if not self._closed:
                self._workers.append(self._spawn())
        w.conn.close()
        w.process.join(timeout=1)
        log.warning("compute worker %s died (exit code %s): replaced", w.pid, w.process.exitcode)
        if job is not None:
            _fail(
                job.future,
                ComputeFailed(
                    f"the computation took longer than {self.timeout_s:g} s (the limit, "
                    "BONEDRILL_COMPUTE_TIMEOUT_S) and was stopped"
                    if w.overdue
                    else _DIED
                ),
            )


def _fail(future: Future[Any], exc: BaseException) -> None:
    if not future.done():
        future.set_exception(exc)


class _PoolExecutor(Executor):
    """:meth:`ComputePool.executor`: ``submit`` admitted past the bound, not counted."""

    def __init__(self, pool: ComputePool) -> None:
        self._pool = pool

    def submit(self, fn: Callable[..., T], /, *args: Any, **kwargs: Any) -> Future[T]:
        return self._pool._submit(fn, args, kwargs, bounded=False, counted=False)

    def shutdown(self, wait: bool = True, *, cancel_futures: bool = False) -> None:
        """Nothing: the pool belongs to the application, which closes it."""


def _context() -> Any:
    """The forkserver context, its server started with one BLAS thread and the workers'
    malloc settings in its environment and the core preloaded (the server's own
    environment is restored)."""
    ctx = multiprocessing.get_context("forkserver")
    saved = {k: os.environ.get(k) for k in (*ONE_THREAD, *WORKER_MALLOC)}
    os.environ.update(dict.fromkeys(ONE_THREAD, "1") | WORKER_MALLOC)
    try:
        ctx.set_forkserver_preload(_PRELOAD)
        forkserver.ensure_running()  # now, with this environment (a no-op once it runs)
    finally:
        for k, v in saved.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v
    return ctx
