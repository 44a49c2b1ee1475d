"""The live runs' writer: one thread, group commit, into a sink (SQLite by hand, or Core).

Jobs are queued from the event loop and committed many to a transaction, at most one commit
every :data:`COMMIT_INTERVAL_S` (a 1 kHz robot's messages go ten to a transaction: a commit
costs the same for one sample as for ten); a job someone waits for (a stop, a replay, a
reader's barrier) is committed at once. Each job is settled on its own loop once its rows are
committed, or with the failure: a future (:meth:`RunWriter.submit`) or a plain callback
(:meth:`RunWriter.submit_nowait`, the answer path: no future per message). Answers to the
robot never wait for it: the run manager learns what is stored from these outcomes
(``stored_through``) and stops a run whose commit failed.

SQLite is written through the writer's own DBAPI connection, with WAL checkpoints on a thread
of their own; other databases through SQLAlchemy Core. A test (or a future backend) may pass
any :class:`Sink`.
"""

from __future__ import annotations

import asyncio
import collections
import contextlib
import logging
import queue
import threading
import time
from collections.abc import Callable
from typing import Any, Protocol

from sqlalchemy import Boolean, Float, insert, update
from sqlalchemy.engine import Engine

from app.db import RunRow, SampleRow, TransitionRow, utcnow
from app.store import Store

log = logging.getLogger("bonedrill.live")

MAX_GROUP = 2000
"""Most jobs committed in one transaction."""
MAX_GROUP_SAMPLES = 20_000
"""Most sample rows committed in one transaction (the rest go in the next one)."""
COMMIT_INTERVAL_S = 0.02
"""Least time from the end of one commit to the start of the next, unless a job is waited
for. A commit cycle (the thread's wake-up, the transaction) costs ~0.2 ms of CPU here, more
than its rows (~4 us a sample): one commit a message made the writer a third of a 1 kHz
session's CPU (issue 18.5). The price: ``stored_through`` lags the answers by up to this (20
samples at 1 kHz), and a crash loses up to this of samples not yet acknowledged as stored;
what is acknowledged is committed."""


class Sink(Protocol):
    """Where the writer commits a group: all of it, or nothing (then it raises)."""

    def write(
        self,
        samples: list[tuple[Any, ...]],
        transitions: list[dict[str, Any]],
        updates: dict[str, dict[str, Any]],
    ) -> None: ...

    def close(self) -> None: ...


SAMPLE_COLUMNS: tuple[str, ...] = (
    "run_id",
    "seq",
    "t_s",
    "depth_mm",
    "fx",
    "fy",
    "fz",
    "tx",
    "ty",
    "tz",
    "est_depth_mm",
    "thrust_n",
    "state",
    "stop",
)
"""The order of the values in a sample row of a :class:`WriteJob` (``run_samples`` columns)."""


class WriteJob:
    """Rows of one message (or one stop) for the writer; ``done`` once committed.

    ``samples`` are tuples in :data:`SAMPLE_COLUMNS` order, ``transitions`` dicts of
    ``run_transitions`` columns, ``run_update`` the run's new column values. ``epoch``: once
    a commit of the run failed, its later jobs of that epoch or earlier are dropped (failed
    without writing), so the stored samples stay a prefix; None = always tried (a stop).
    """

    __slots__ = (
        "done",
        "epoch",
        "loop",
        "on_done",
        "run_id",
        "run_update",
        "samples",
        "transitions",
        "urgent",
    )

    def __init__(
        self,
        run_id: str,
        samples: list[tuple[Any, ...]],
        transitions: list[dict[str, Any]],
        run_update: dict[str, Any],
        *,
        epoch: int | None = 0,
    ) -> None:
        self.run_id = run_id
        self.samples = samples
        self.transitions = transitions
        self.run_update = run_update
        self.epoch = epoch
        self.done: asyncio.Future[None] | None = None
        self.on_done: Callable[[BaseException | None], None] | None = None
        """Called on ``loop`` with the outcome (None: committed), instead of a future."""
        self.loop: asyncio.AbstractEventLoop | None = None
        self.urgent = False
        """Someone waits for it: commit without waiting out the interval."""


class StorageFailed(RuntimeError):
    """A job dropped because an earlier commit of its run failed."""


def _settle(outcomes: list[tuple[WriteJob, BaseException | None]]) -> None:
    """On the jobs' loop, in commit order: their callbacks run, their futures resolve."""
    for job, exc in outcomes:
        if job.on_done is not None:
            try:
                job.on_done(exc)
            except Exception:  # one broken callback never keeps the others from their outcome
                log.exception("a write job's callback failed")
        f = job.done
        if f is None or f.done():  # no future, or its connection went away
            continue
        if exc is None:
            f.set_result(None)
        else:
            f.set_exception(exc)


class _CoreSink:
    """Any SQLAlchemy database: one Core transaction per group."""

    def __init__(self, engine: Engine) -> None:
        self._engine = engine

    def write(
        self,
        samples: list[tuple[Any, ...]],
        transitions: list[dict[str, Any]],
        updates: dict[str, dict[str, Any]],
    ) -> None:
        with self._engine.begin() as conn:
            if samples:
                rows = [dict(zip(SAMPLE_COLUMNS, r, strict=True)) for r in samples]
                conn.execute(insert(SampleRow), rows)
            if transitions:
                conn.execute(insert(TransitionRow), transitions)
            for run_id, values in updates.items():
                conn.execute(update(RunRow).where(RunRow.id == run_id).values(**values))

    def close(self) -> None:
        pass


_INSERT_POWERS = 10
"""Multi-row INSERTs of 1, 2, 4, ... 512 rows (512 x 14 = 7168 parameters, within SQLite's
32766)."""


class _SqliteSink:
    """A SQLite file through the writer's own DBAPI connection.

    About a tenth of Core's cost per transaction (0.03 against 0.3 ms for a one-sample
    message), which is most of a live answer's latency. The writer's connection does no
    automatic checkpoint, which would put a WAL checkpoint (several ms, fsyncs) in front of
    some answers; a checkpointer thread with its own connection runs passive checkpoints
    instead, concurrently with the writes.
    """

    CHECKPOINT_S = 0.25

    def __init__(self, engine: Engine) -> None:
        dialect = engine.dialect
        self._procs = {  # the dialect's own, e.g. a datetime to SQLite's text form
            c.name: c.type.dialect_impl(dialect).bind_processor(dialect)
            for c in RunRow.__table__.columns
        }
        cols = ", ".join(SAMPLE_COLUMNS)
        row = "(" + ", ".join("?" * len(SAMPLE_COLUMNS)) + ")"
        self._insert_samples = {  # n rows in one statement, n a power of two
            n: f"INSERT INTO {SampleRow.__tablename__} ({cols}) VALUES " + ", ".join([row] * n)
            for n in (2**k for k in range(_INSERT_POWERS))
        }
        self._transition_cols = tuple(
            c.name for c in TransitionRow.__table__.columns if c.name != "id"
        )
        cols = ", ".join(self._transition_cols)
        marks = ", ".join("?" * len(self._transition_cols))
        self._insert_transitions = (
            f"INSERT INTO {TransitionRow.__tablename__} ({cols}) VALUES ({marks})"
        )
        self._raws: list[Any] = []
        self._db = self._connect(engine)
        self._db.execute("PRAGMA wal_autocheckpoint=0")
        self._checkpoint_db = self._connect(engine)
        self._stop = threading.Event()
        self._checkpointer = threading.Thread(
            target=self._checkpoints, name="bonedrill-checkpoint", daemon=True
        )
        self._checkpointer.start()

    @staticmethod
    def fits(engine: Engine) -> bool:
        """A SQLite file whose sample and transition columns take Python values as they are."""
        url = engine.url
        if url.get_backend_name() != "sqlite" or url.database in (None, "", ":memory:"):
            return False
        for table in (SampleRow.__table__, TransitionRow.__table__):
            for c in table.columns:
                # sqlite3 stores a bool as 0/1 by itself, and a float (or, with REAL affinity,
                # an int) as REAL: the only processing these columns would get
                if isinstance(c.type, Boolean | Float):
                    continue
                if c.type.dialect_impl(engine.dialect).bind_processor(engine.dialect):
                    return False
        return True

    def _connect(self, engine: Engine) -> Any:
        raw = engine.raw_connection()  # through the engine's hooks: WAL, synchronous, FKs
        db = raw.driver_connection
        if db is None:
            raise RuntimeError("the SQLite engine gave no DBAPI connection")
        raw.detach()  # the writer's own, never back to the pool
        self._raws.append(raw)
        db.isolation_level = None  # transactions by hand
        return db

    def write(
        self,
        samples: list[tuple[Any, ...]],
        transitions: list[dict[str, Any]],
        updates: dict[str, dict[str, Any]],
    ) -> None:
        db = self._db
        db.execute("BEGIN IMMEDIATE")
        try:
            if samples:
                self._insert(db, samples)
            if transitions:
                cols = self._transition_cols
                db.executemany(
                    self._insert_transitions, [tuple(t[c] for c in cols) for t in transitions]
                )
            for run_id, values in updates.items():
                names = sorted(values)
                params = []
                for n in names:
                    to_db = self._procs[n]
                    params.append(values[n] if to_db is None else to_db(values[n]))
                sets = ", ".join(f"{n} = ?" for n in names)
                db.execute(
                    f"UPDATE {RunRow.__tablename__} SET {sets} WHERE id = ?", [*params, run_id]
                )
            db.execute("COMMIT")
        except BaseException:
            with contextlib.suppress(Exception):
                db.execute("ROLLBACK")
            raise

    def _insert(self, db: Any, samples: list[tuple[Any, ...]]) -> None:
        """The rows in a few multi-row statements (power-of-two sizes, so a handful of cached
        statements): ``executemany`` steps once a row and takes the GIL back each time, and a
        group of a few hundred rows then made the event loop hand the GIL over hundreds of
        times in a burst (8 sessions at 1 kHz: round trip p99 0.3-1.3 s instead of 0.1 s)."""
        i, n = 0, len(samples)
        while i < n:
            k = min(n - i, 2 ** (_INSERT_POWERS - 1))
            k = 1 << (k.bit_length() - 1)  # the largest power of two that fits
            db.execute(self._insert_samples[k], [v for r in samples[i : i + k] for v in r])
            i += k

    def _checkpoints(self) -> None:
        while not self._stop.wait(self.CHECKPOINT_S):
            try:
                self._checkpoint_db.execute("PRAGMA wal_checkpoint(PASSIVE)").fetchall()
            except Exception:  # a busy or failing checkpoint is retried next time
                log.debug("WAL checkpoint failed", exc_info=True)

    def close(self) -> None:
        self._stop.set()
        self._checkpointer.join(timeout=10)
        with contextlib.suppress(Exception):
            self._checkpoint_db.execute("PRAGMA wal_checkpoint(PASSIVE)").fetchall()
        for raw in self._raws:
            with contextlib.suppress(Exception):
                raw.close()


class RunWriter:
    """A single writer thread with group commit (SQLite allows one writer at a time anyway).

    :meth:`submit` and :meth:`submit_nowait` are called on the event loop. The thread waits
    out :data:`COMMIT_INTERVAL_S` after each commit (cut short by a job someone waits for)
    and commits whatever has queued up in one transaction. Between commits a queued job
    wakes nobody: a message costs the loop a queue append, not a thread switch. The
    outcomes of a plain commit wait for the loop to take them (:meth:`settle_ready`, which
    the run manager calls at each message and watch tick); a failure, or a job someone
    waits for, wakes the loop at once (one ``call_soon_threadsafe`` a commit).
    """

    def __init__(
        self,
        store: Store,
        *,
        sink: Sink | None = None,
        commit_interval_s: float = COMMIT_INTERVAL_S,
    ) -> None:
        engine = store.engine
        if sink is None:
            sink = _SqliteSink(engine) if _SqliteSink.fits(engine) else _CoreSink(engine)
        self.sink: Sink = sink
        self.commit_interval_s = commit_interval_s
        self.n_commits = 0
        """Transactions tried so far (a test's and a benchmark's figure)."""
        self._q: queue.SimpleQueue[WriteJob | None] = queue.SimpleQueue()
        self._urgent = threading.Event()
        self._ready: dict[
            asyncio.AbstractEventLoop,
            collections.deque[list[tuple[WriteJob, BaseException | None]]],
        ] = {}
        """Per loop: outcomes of commits not yet settled (appended by the thread)."""
        self._failed: dict[str, int] = {}
        """Run id -> the newest epoch of it whose commit failed."""
        self._failed_lock = threading.Lock()
        self._thread = threading.Thread(target=self._loop, name="bonedrill-writer", daemon=True)
        self._thread.start()

    def submit(self, job: WriteJob) -> asyncio.Future[None]:
        """Queue ``job`` to be committed at once (call from the event loop); the future
        resolves once it is committed (with every job queued before it)."""
        job.loop = asyncio.get_running_loop()
        job.done = job.loop.create_future()
        job.urgent = True
        self._q.put(job)
        self._urgent.set()
        return job.done

    def submit_nowait(
        self, job: WriteJob, on_done: Callable[[BaseException | None], None] | None = None
    ) -> None:
        """Queue ``job`` for the next group commit (call from the event loop); ``on_done(exc)``
        is called on this loop once it is committed (``exc`` None) or failed."""
        job.loop = asyncio.get_running_loop()
        job.on_done = on_done
        self._q.put(job)

    def barrier(self) -> asyncio.Future[None]:
        """A future resolved once every job queued so far is committed (or failed)."""
        return self.submit(WriteJob("", [], [], {}, epoch=None))

    def next_epoch(self, run_id: str) -> int:
        """The epoch a resumed run writes in: past any that failed (call on resume)."""
        with self._failed_lock:
            return self._failed.get(run_id, -1) + 1

    def close(self) -> None:
        self._q.put(None)
        self._urgent.set()
        self._thread.join(timeout=10)
        self.sink.close()

    def _loop(self) -> None:
        last = 0.0
        while True:
            # Streaming: one wake-up a commit (the end of the interval). Idle: blocked on the
            # queue until the next job, which is then committed at once.
            wait = last + self.commit_interval_s - time.monotonic()
            if wait > 0:
                self._urgent.wait(wait)
            self._urgent.clear()  # whatever urgent job set it is queued: taken below
            try:
                job = self._q.get_nowait()
            except queue.Empty:
                job = self._q.get()
            if job is None:
                return
            jobs = [job]
            n = len(job.samples)
            while len(jobs) < MAX_GROUP and n < MAX_GROUP_SAMPLES:
                try:
                    nxt = self._q.get_nowait()
                except queue.Empty:
                    break
                if nxt is None:
                    self._commit(jobs)
                    return
                jobs.append(nxt)
                n += len(nxt.samples)
            self._commit(jobs)
            last = time.monotonic()

    def _commit(self, jobs: list[WriteJob]) -> None:
        with self._failed_lock:
            failed = dict(self._failed)
        late = [j.epoch is not None and j.epoch <= failed.get(j.run_id, -1) for j in jobs]
        todo = [j for j, d in zip(jobs, late, strict=True) if not d]
        samples = [r for j in todo for r in j.samples]
        transitions = [r for j in todo for r in j.transitions]
        updates: dict[str, dict[str, Any]] = {}
        for j in todo:
            if j.run_update:
                updates.setdefault(j.run_id, {}).update(j.run_update)
        now = utcnow()
        for values in updates.values():
            values["updated_at"] = now
        error: Exception | None = None
        if samples or transitions or updates:
            self.n_commits += 1
            try:
                self.sink.write(samples, transitions, updates)
            except Exception as exc:  # the outcomes carry it to the runs
                log.exception("writing %d samples failed", len(samples))
                error = exc
                with self._failed_lock:
                    for j in todo:
                        if j.epoch is not None:
                            self._failed[j.run_id] = max(j.epoch, self._failed.get(j.run_id, -1))
        skipped = StorageFailed("an earlier commit of this run failed; resume the run")
        by_loop: dict[asyncio.AbstractEventLoop, list[tuple[WriteJob, BaseException | None]]] = {}
        for j, d in zip(jobs, late, strict=True):  # in queue order: stored_through only grows
            if j.loop is not None:
                by_loop.setdefault(j.loop, []).append((j, skipped if d else error))
        wake = error is not None or any(d or j.urgent for j, d in zip(jobs, late, strict=True))
        for loop, outcomes in by_loop.items():
            ready = self._ready.get(loop)
            if ready is None:
                ready = self._ready.setdefault(loop, collections.deque())
            ready.append(outcomes)
            if wake:  # someone waits, or a run must stop: now
                with contextlib.suppress(RuntimeError):  # that loop has closed meanwhile
                    loop.call_soon_threadsafe(self.settle_ready, loop)
            # else the loop takes them at its next message or watch tick (settle_ready):
            # waking it for a plain commit would cost a wake-up of the loop per commit

    def settle_ready(self, loop: asyncio.AbstractEventLoop | None = None) -> None:
        """Settle the outcomes of the commits done so far, in order (on ``loop``, the
        running one by default): advance what is stored, resolve futures."""
        ready = self._ready.get(loop or asyncio.get_running_loop())
        while ready:
            _settle(ready.popleft())
