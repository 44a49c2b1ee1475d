"""Live runs: the recognizer fed by a websocket (or the demo simulator), stored as it goes.

- ``RunWriter``: one thread writes every accepted sample, transition and run update, many
  messages per transaction (group commit). A message is answered only after its samples are
  committed, so whatever a client has been told is in the database. SQLite is written through
  the writer's own DBAPI connection, with WAL checkpoints on a thread of their own; other
  databases through SQLAlchemy Core.
- ``LiveRun``: one run's recognizer and bookkeeping. ``RunManager.submit_samples`` validates a
  whole message first, so a malformed sample changes nothing, then recognizes it at once (no
  ``await`` in between: on the event loop nothing interleaves) and queues it for the writer.
- ``RunManager``: opens, resumes (from memory, or by replaying the stored samples after a
  restart), runs the stall watchdog and the watcher broadcast, and drives demo runs.
"""

from __future__ import annotations

import asyncio
import contextlib
import gc
import logging
import math
import queue
import threading
import time
from collections import deque
from collections.abc import Awaitable, Callable, Sequence
from typing import Any

from sqlalchemy import Boolean, Float, insert, update
from sqlalchemy.engine import Engine

from app import plans, schemas
from app.db import PlanRow, RunRow, SampleRow, TransitionRow, utcnow
from app.store import Conflict, Store, new_id
from services import recognizer, wrench_sim
from services.errors import DomainError, InvalidSample
from services.recognizer import DrillState, Recognizer, RecognizerEvent, Sample

log = logging.getLogger("bonedrill.live")

MAX_IDLE_RUNS = 64
"""Released runs kept in memory (the current run of each plan always is)."""

MAX_BATCH = 2_000
"""Most samples accepted in one message (2 s at 1 kHz). A message is recognized in one go on
the event loop, 10-15 us a sample, and stored in one job: beside messages of 20 000 another
session's answers took 0.8 s (p99), beside 2000 0.2 s; the stall timeout is 0.1 s."""
MAX_ABS_WRENCH = 1e6
"""Largest accepted force (N) or torque (N m) component: far beyond any drilling sensor, and
small enough that the recognizer's sums of them stay finite and exact to 1e-9 N."""
MAX_ABS_T_S = 1e9
"""Largest accepted |t| (s)."""
MAX_ABS_DEPTH_MM = 1e6
"""Largest accepted |depth_mm| (mm)."""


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
    """Rows of one message (or one watchdog stop) for the writer; ``done`` once committed.

    ``samples`` are tuples in :data:`SAMPLE_COLUMNS` order, ``transitions`` dicts of
    ``run_transitions`` columns, ``run_update`` the run's new column values.
    """

    __slots__ = ("done", "run_id", "run_update", "samples", "transitions")

    def __init__(
        self,
        run_id: str,
        samples: list[tuple[Any, ...]],
        transitions: list[dict[str, Any]],
        run_update: dict[str, Any],
    ) -> None:
        self.run_id = run_id
        self.samples = samples
        self.transitions = transitions
        self.run_update = run_update
        self.done: asyncio.Future[None] | None = None


def _settle(futures: list[asyncio.Future[None]], exc: BaseException | None) -> None:
    for f in futures:
        if f.done():  # its connection went away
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
        marks = ", ".join("?" * len(SAMPLE_COLUMNS))
        self._insert_samples = f"INSERT INTO {SampleRow.__tablename__} ({cols}) VALUES ({marks})"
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
                db.executemany(self._insert_samples, samples)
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

    :meth:`submit` is called on the event loop and returns a future of that loop, resolved once
    the job is committed. The thread commits whatever has queued up in one transaction and
    settles all of its jobs with a single ``call_soon_threadsafe``, so a message costs the loop
    a plain future, not a thread-safe future chained to one.
    """

    def __init__(self, store: Store) -> None:
        engine = store.engine
        self._sink: _CoreSink | _SqliteSink = (
            _SqliteSink(engine) if _SqliteSink.fits(engine) else _CoreSink(engine)
        )
        self._q: queue.SimpleQueue[WriteJob | None] = queue.SimpleQueue()
        self._thread = threading.Thread(target=self._loop, name="bonedrill-writer", daemon=True)
        self._thread.start()

    def submit(self, job: WriteJob) -> asyncio.Future[None]:
        """Queue ``job`` (call from the event loop); the future resolves once it is committed."""
        job.done = asyncio.get_running_loop().create_future()
        self._q.put(job)
        return job.done

    async def write(self, job: WriteJob) -> None:
        await self.submit(job)

    def close(self) -> None:
        self._q.put(None)
        self._thread.join(timeout=10)
        self._sink.close()

    def _loop(self) -> None:
        while True:
            job = self._q.get()
            if job is None:
                return
            jobs = [job]
            while len(jobs) < 2000:
                try:
                    nxt = self._q.get_nowait()
                except queue.Empty:
                    break
                if nxt is None:
                    self._commit(jobs)
                    return
                jobs.append(nxt)
            self._commit(jobs)

    def _commit(self, jobs: list[WriteJob]) -> None:
        samples = [r for j in jobs for r in j.samples]
        transitions = [r for j in jobs for r in j.transitions]
        updates: dict[str, dict[str, Any]] = {}
        for j in jobs:
            updates.setdefault(j.run_id, {}).update(j.run_update)
        now = utcnow()
        for values in updates.values():
            values["updated_at"] = now
        error: Exception | None = None
        try:
            self._sink.write(samples, transitions, updates)
        except Exception as exc:  # the futures carry it to the connections
            log.exception("writing %d samples failed", len(samples))
            error = exc
        by_loop: dict[asyncio.AbstractEventLoop, list[asyncio.Future[None]]] = {}
        for j in jobs:
            if j.done is not None:
                by_loop.setdefault(j.done.get_loop(), []).append(j.done)
        for loop, futures in by_loop.items():
            with contextlib.suppress(RuntimeError):  # that loop has closed meanwhile
                loop.call_soon_threadsafe(_settle, futures, error)


def parse_samples(message: Any) -> list[Sample]:
    """Samples of one client message (spec section 10): one sample or ``{"samples": [...]}``."""
    if not isinstance(message, dict):
        raise InvalidSample('a message must be a JSON object: a sample or {"samples": [...]}')
    if "samples" in message:
        raw = message["samples"]
        if not isinstance(raw, list) or not raw:
            raise InvalidSample("'samples' must be a non-empty list of samples")
        if len(raw) > MAX_BATCH:
            raise InvalidSample(f"a batch holds at most {MAX_BATCH} samples, got {len(raw)}")
    else:
        raw = [message]
    out = []
    for i, item in enumerate(raw):
        if not isinstance(item, dict):
            raise InvalidSample(f"sample {i}: must be an object with t, depth_mm and wrench")
        try:
            s = Sample.from_dict(item)
        except InvalidSample as exc:
            raise InvalidSample(f"sample {i}: {exc}") from None
        except (TypeError, ValueError, OverflowError) as exc:  # e.g. an integer beyond float
            raise InvalidSample(f"sample {i}: not usable as numbers ({exc})") from None
        _check_range(i, s)
        out.append(s)
    return out


def _check_range(i: int, s: Sample) -> None:
    """Refuse finite but absurd values: their sums would overflow or swamp the filter."""
    if not -MAX_ABS_T_S <= s.t_s <= MAX_ABS_T_S:
        raise InvalidSample(f"sample {i}: t {s.t_s!r} s is outside +-{MAX_ABS_T_S:g} s")
    d = s.depth_mm
    if d is not None and not -MAX_ABS_DEPTH_MM <= d <= MAX_ABS_DEPTH_MM:
        raise InvalidSample(f"sample {i}: depth_mm {d!r} is outside +-{MAX_ABS_DEPTH_MM:g} mm")
    w = s.wrench
    if max(w) > MAX_ABS_WRENCH or min(w) < -MAX_ABS_WRENCH:
        raise InvalidSample(
            f"sample {i}: wrench {list(w)!r} has a component outside +-{MAX_ABS_WRENCH:g} "
            "(N or N m)"
        )


class LiveRun:
    """One run in memory: its recognizer, sample counter, watchers' trace."""

    def __init__(
        self, row: RunRow, rec: Recognizer, *, n_samples: int, last_t: float | None
    ) -> None:
        self.id = row.id
        self.plan_id = row.plan_id
        self.source = row.source
        self.rec = rec
        self.n_samples = n_samples
        self.last_t = last_t
        self.last_event: RecognizerEvent | None = None
        self.connected = False
        self.last_arrival = time.monotonic()
        self.pending_trace: list[tuple[float, float]] = []
        self.history: deque[tuple[float, float]] = deque(maxlen=6000)
        self.dirty = True
        self.notify: Callable[[dict[str, Any]], Awaitable[None]] | None = None
        """Set by the connection: how the watchdog reaches the client."""
        self.task: asyncio.Task[None] | None = None

    @property
    def drilling(self) -> bool:
        return self.rec.state in (
            DrillState.CORTICAL_1,
            DrillState.CANCELLOUS,
            DrillState.CORTICAL_2,
        )

    def answer(
        self, ev: RecognizerEvent | None, n_accepted: int, *, n_samples: int | None = None
    ) -> dict[str, Any]:
        """The answer to a message; ``n_samples`` counts the run's samples up to its last."""
        body: dict[str, Any] = (
            ev.to_dict()
            if ev is not None
            else {
                "t": self.last_t,
                "state": int(self.rec.state),
                "state_name": self.rec.state.label,
                "thrust_N": None,
                "switch_positions": self.rec.switch_positions,
                "stop": self.rec.stopped,
                "reason": self.rec.reason,
            }
        )
        body["run_id"] = self.id
        body["n_accepted"] = n_accepted
        body["n_samples"] = self.n_samples if n_samples is None else n_samples
        return body

    def watch_message(self) -> dict[str, Any]:
        """The watchers' next message; takes the trace gathered since the previous one."""
        trace = self.pending_trace
        self.pending_trace = []
        if len(trace) > 40:
            step = len(trace) / 40
            trace = [trace[int(i * step)] for i in range(40)] + [trace[-1]]
        self.history.extend(trace[:: max(1, len(trace) // 8)])
        return self.state_message(trace)

    def state_message(self, trace: list[tuple[float, float]]) -> dict[str, Any]:
        ev = self.last_event
        return {
            "type": "state",
            "run_id": self.id,
            "plan_id": self.plan_id,
            "source": self.source,
            "t": None if ev is None else ev.t_s,
            "depth_mm": None if ev is None else ev.depth_mm,
            "thrust_N": None if ev is None else ev.thrust_n,
            "state": int(self.rec.state),
            "state_name": self.rec.state.label,
            "switch_positions": self.rec.switch_positions,
            "stop": self.rec.stopped,
            "reason": self.rec.reason,
            "n_samples": self.n_samples,
            "connected": self.connected,
            "trace": [[d, f] for d, f in trace],
        }


def _transition(
    run_id: str, seq: int, ev: RecognizerEvent, kind: str, watchdog: bool = False
) -> dict[str, Any]:
    """A transition row; for a state change its depth is the recognized switch position."""
    depth = ev.depth_mm
    if kind == "state":
        depth = ev.switch_positions.get(f"P_s{int(ev.state)}") or depth
    return {
        "run_id": run_id,
        "seq": seq,
        "t_s": ev.t_s,
        "depth_mm": depth,
        "kind": kind,
        "state": int(ev.state),
        "reason": ev.reason if kind == "stop" else None,
        "watchdog": watchdog,
    }


def replay(row: RunRow, samples: Sequence[Any], watchdog_stops: Sequence[Any]) -> Recognizer:
    """Rebuild a run's recognizer from its first state and its stored samples (deterministic)."""
    rec = Recognizer.from_state(row.recognizer)
    stops = sorted(watchdog_stops, key=lambda t: t.seq)
    k = 0
    for s in samples:
        while k < len(stops) and stops[k].seq <= s.seq:
            rec.check_stall(stops[k].t_s)
            k += 1
        rec.update(Sample(s.t_s, s.depth_mm, (s.fx, s.fy, s.fz, s.tx, s.ty, s.tz)))
    for st in stops[k:]:
        rec.check_stall(st.t_s)
    return rec


class RunManager:
    """All live runs of the app, their watchers and background tasks."""

    def __init__(
        self,
        store: Store,
        writer: RunWriter,
        sims: plans.SimulationCache,
        *,
        watch_hz: float,
        stall_check_s: float,
    ) -> None:
        self.store = store
        self.writer = writer
        self.sims = sims
        self.watch_hz = watch_hz
        self.stall_check_s = stall_check_s
        self.runs: dict[str, LiveRun] = {}
        self.plan_current: dict[str, str] = {}
        self.plan_watchers: dict[str, set[asyncio.Queue[dict[str, Any]]]] = {}
        self.run_watchers: dict[str, set[asyncio.Queue[dict[str, Any]]]] = {}
        self._tasks: list[asyncio.Task[None]] = []
        self._stop_notices: set[asyncio.Task[None]] = set()
        """Watchdog stops being stored and told (kept referenced until done)."""
        self._open_lock = threading.Lock()
        """open_run runs in worker threads: two resumes of one run must not both succeed."""

    # --- lifecycle -----------------------------------------------------------------------

    def start(self) -> None:
        # What is alive at start (modules, routes, the store) is never garbage, yet a full
        # collection walks all of it (180k objects: 20-100 ms with the event loop stopped,
        # answers and the stall watchdog waiting). Frozen, it is left out of collections.
        gc.collect()
        gc.freeze()
        self._tasks = [
            asyncio.create_task(self._watchdog(), name="bonedrill-watchdog"),
            asyncio.create_task(self._broadcast(), name="bonedrill-broadcast"),
        ]

    async def stop(self) -> None:
        for lr in list(self.runs.values()):
            if lr.task is not None:
                lr.task.cancel()
        for t in self._tasks + list(self._stop_notices):
            t.cancel()
        for t in self._tasks + [lr.task for lr in self.runs.values() if lr.task is not None]:
            with contextlib.suppress(asyncio.CancelledError, Exception):
                await t
        gc.unfreeze()  # what start froze may be garbage now (an app of a test, say)

    # --- opening runs --------------------------------------------------------------------

    def _plan_recognizer(self, plan: PlanRow) -> Recognizer:
        service = plans.Plans(self.store, self.sims)
        return service.recognizer_for(service.of_row(plan))

    def open_run(self, plan_id: str, *, run_id: str | None = None, source: str = "live") -> LiveRun:
        """A new run of the plan, or the run ``run_id`` resumed where it was left."""
        plan = self.store.plan(plan_id)
        if run_id is not None:
            with self._open_lock:
                return self._resume(plan_id, run_id)
        rec = self._plan_recognizer(plan)
        now = utcnow()
        row = RunRow(
            id=new_id(),
            plan_id=plan_id,
            source=source,
            created_at=now,
            updated_at=now,
            n_samples=0,
            state=1,
            stop=False,
            reason=None,
            recognizer=rec.to_state(),
        )
        self.store.add_run(row)
        lr = LiveRun(row, rec, n_samples=0, last_t=None)
        with self._open_lock:
            self.runs[row.id] = lr
            return self._take(lr)

    def _resume(self, plan_id: str, run_id: str) -> LiveRun:
        lr = self.runs.get(run_id)
        if lr is None:
            row = self.store.run(run_id)
            if row.plan_id != plan_id:
                raise Conflict(f"run {run_id!r} belongs to plan {row.plan_id!r}, not {plan_id!r}")
            samples = self.store.samples(run_id)
            stops = [t for t in self.store.transitions(run_id) if t.watchdog]
            rec = replay(row, samples, stops)
            lr = LiveRun(
                row, rec, n_samples=len(samples), last_t=samples[-1].t_s if samples else None
            )
            self.runs[run_id] = lr
        elif lr.plan_id != plan_id:
            raise Conflict(f"run {run_id!r} belongs to plan {lr.plan_id!r}, not {plan_id!r}")
        if lr.connected:
            raise Conflict(f"run {run_id!r} is already streaming on another connection")
        return self._take(lr)

    def _take(self, lr: LiveRun) -> LiveRun:
        lr.connected = True
        lr.last_arrival = time.monotonic()
        lr.dirty = True
        self.plan_current[lr.plan_id] = lr.id
        return lr

    def release(self, lr: LiveRun) -> None:
        lr.connected = False
        lr.notify = None
        lr.dirty = True
        self._forget_idle_runs()

    def _forget_idle_runs(self) -> None:
        """Keep at most MAX_IDLE_RUNS released runs in memory; a resume replays the others."""
        idle = [
            r
            for r in self.runs.values()
            if not r.connected
            and (r.task is None or r.task.done())
            and self.plan_current.get(r.plan_id) != r.id
        ]
        idle.sort(key=lambda r: r.last_arrival)
        for r in idle[: max(0, len(idle) - MAX_IDLE_RUNS)]:
            del self.runs[r.id]

    # --- samples -------------------------------------------------------------------------

    def submit_samples(
        self, lr: LiveRun, samples: list[Sample]
    ) -> tuple[asyncio.Future[None], dict[str, Any]]:
        """Feed a message's samples to the run and queue them for storage.

        Returns the commit's future and the answer to send once it is done. The whole message
        is checked before the recognizer sees any of it, so a refused message changes nothing.
        There is no ``await`` in here: on the event loop this runs whole, so the samples of
        concurrent messages (and the watchdog's stop) never interleave.
        """
        last = lr.last_t
        for i, s in enumerate(samples):
            if last is not None and not s.t_s > last:
                raise InvalidSample(
                    f"sample {i}: t {s.t_s!r} s does not come after the previous sample's "
                    f"t {last!r} s (time must increase)"
                )
            last = s.t_s
        rows: list[tuple[Any, ...]] = []
        transitions: list[dict[str, Any]] = []
        ev: RecognizerEvent | None = None
        run_id = lr.id
        update_rec = lr.rec.update
        state_before = int(lr.rec.state)
        stopped_before = lr.rec.stopped
        seq = lr.n_samples
        trace = lr.pending_trace
        for s in samples:
            ev = update_rec(s)
            w = s.wrench
            state = int(ev.state)
            rows.append(
                (run_id, seq, s.t_s, s.depth_mm, *w, ev.depth_mm, ev.thrust_n, state, ev.stop)
            )
            if state != state_before:
                transitions.append(_transition(run_id, seq, ev, "state"))
                state_before = state
            if ev.stop and not stopped_before:
                transitions.append(_transition(run_id, seq, ev, "stop"))
                stopped_before = True
            trace.append((ev.depth_mm, ev.thrust_n))
            seq += 1
        lr.n_samples = seq
        lr.last_t = last
        lr.last_event = ev
        lr.last_arrival = time.monotonic()
        lr.dirty = True
        job = WriteJob(
            run_id,
            rows,
            transitions,
            {
                "n_samples": seq,
                "state": state_before,
                "stop": stopped_before,
                "reason": lr.rec.reason,
            },
        )
        return self.writer.submit(job), lr.answer(ev, len(samples), n_samples=seq)

    async def ingest(self, lr: LiveRun, samples: list[Sample]) -> dict[str, Any]:
        """Feed a message's samples to the run; the answer, once they are committed."""
        done, answer = self.submit_samples(lr, samples)
        await done
        return answer

    # --- background: watchdog and watchers -----------------------------------------------

    async def _watchdog(self) -> None:
        due = time.monotonic()
        skipped = False
        while True:
            due += self.stall_check_s
            await asyncio.sleep(max(0.0, due - time.monotonic()))
            now = time.monotonic()
            if now - due > self.stall_check_s and not skipped:
                # The event loop itself was held up: samples may wait unread in the sockets.
                # Judge one period later, once they have been read (never twice in a row, so
                # a loop that is always late still gets its stalls stopped).
                due, skipped = now, True
                continue
            skipped = False
            for lr in list(self.runs.values()):
                if not lr.connected or lr.rec.stopped or lr.last_t is None or not lr.drilling:
                    continue
                await self.check_stall(lr)

    async def check_stall(self, lr: LiveRun) -> None:
        """Stop the run when its stream has stalled; tell its client once that is stored.

        Storing and telling go on in a task of their own: a client that stopped reading blocks
        its own answers, never the watchdog (and with it every other run's stall stop).
        """
        if lr.last_t is None or lr.rec.stopped:
            return
        t_now = lr.last_t + (time.monotonic() - lr.last_arrival)
        ev = lr.rec.check_stall(t_now)
        if ev is None:
            return
        lr.last_event = ev
        lr.dirty = True
        job = WriteJob(
            lr.id,
            [],
            [_transition(lr.id, lr.n_samples, ev, "stop", watchdog=True)],
            {"stop": True, "reason": ev.reason},
        )
        done = self.writer.submit(job)
        msg = lr.answer(ev, 0)
        msg["watchdog"] = True
        task = asyncio.create_task(self._tell_stop(done, lr.notify, msg))
        self._stop_notices.add(task)
        task.add_done_callback(self._stop_notices.discard)

    @staticmethod
    async def _tell_stop(
        done: asyncio.Future[None],
        notify: Callable[[dict[str, Any]], Awaitable[None]] | None,
        msg: dict[str, Any],
    ) -> None:
        try:
            await done
        except Exception:  # the writer logged it; the client is told nothing unstored
            return
        if notify is not None:
            with contextlib.suppress(Exception):
                await notify(msg)

    def subscribe(
        self, *, plan_id: str | None = None, run_id: str | None = None
    ) -> asyncio.Queue[dict[str, Any]]:
        q: asyncio.Queue[dict[str, Any]] = asyncio.Queue(maxsize=256)
        if run_id is not None:
            self.run_watchers.setdefault(run_id, set()).add(q)
        elif plan_id is not None:
            self.plan_watchers.setdefault(plan_id, set()).add(q)
        return q

    def unsubscribe(self, q: asyncio.Queue[dict[str, Any]]) -> None:
        for group in (*self.plan_watchers.values(), *self.run_watchers.values()):
            group.discard(q)

    def hello(self, *, plan_id: str | None = None, run_id: str | None = None) -> dict[str, Any]:
        rid = run_id if run_id is not None else self.plan_current.get(plan_id or "")
        lr = self.runs.get(rid or "")
        if lr is None:
            return {"type": "hello", "run": None, "history": []}
        return {
            "type": "hello",
            "run": lr.state_message([]),  # the pending trace stays for the next broadcast
            "history": [[d, f] for d, f in lr.history],
        }

    async def _broadcast(self) -> None:
        period = 1.0 / self.watch_hz
        while True:
            await asyncio.sleep(period)
            for lr in list(self.runs.values()):
                if not lr.dirty:
                    continue
                lr.dirty = False
                targets = self.run_watchers.get(lr.id, set())
                if self.plan_current.get(lr.plan_id) == lr.id:
                    targets = targets | self.plan_watchers.get(lr.plan_id, set())
                msg = lr.watch_message()
                for q in targets:
                    if q.full():  # a slow watcher loses old messages, never slows the run
                        with contextlib.suppress(asyncio.QueueEmpty):
                            q.get_nowait()
                    q.put_nowait(msg)

    # --- demo drilling -------------------------------------------------------------------

    def prepare_demo(self, plan_id: str, opts: schemas.DemoRunIn) -> tuple[LiveRun, Any]:
        """Open a demo run and its wrench stream (blocking work: call from a thread)."""
        plan = self.store.plan(plan_id)
        params = plans.Plans(self.store, self.sims).of_row(plan).params
        true_material = schemas.MaterialIn(
            **{k: v * opts.material_scale for k, v in params.material.model_dump().items()}
        )
        truth = self.sims.get(
            self.store.index(plan.scan_id),
            plan.scan_id,
            params.model_copy(update={"material": true_material}),
        )
        ax = params.recognition.axis_sensor
        stream = wrench_sim.simulate_wrench(
            truth,
            rate_hz=opts.rate_hz,
            seed=opts.seed,
            noise_n=opts.noise_n,
            vibration_n=opts.vibration_n,
            bias_n=opts.bias_n,
            axis_sensor=(ax[0], ax[1], ax[2]),
        )
        return self.open_run(plan_id, source="demo"), stream

    def launch_demo(self, lr: LiveRun, stream: Any, opts: schemas.DemoRunIn) -> LiveRun:
        """Stream the prepared demo into its run in the background (call from the loop)."""
        lr.task = asyncio.create_task(self._feed(lr, stream, opts), name=f"demo-{lr.id}")
        return lr

    async def _feed(self, lr: LiveRun, stream: Any, opts: schemas.DemoRunIn) -> None:
        """Send the stream on a wall-clock schedule (``speed`` x real time), as a robot would.

        Like a robot, the feeder keeps streaming while earlier samples are being stored: it
        does not wait for each commit, so a slow disk never looks like a stalled sensor.
        """
        tick = 0.01
        rate = opts.rate_hz * opts.speed
        pending: set[asyncio.Task[dict[str, Any]]] = set()
        start, sent = time.monotonic(), 0
        try:
            while not lr.rec.stopped:
                n = int((time.monotonic() - start) * rate) - sent
                batch = [s for _, s in zip(range(n), stream, strict=False)]
                if batch:
                    task = asyncio.create_task(self.ingest(lr, batch))
                    pending.add(task)
                    task.add_done_callback(pending.discard)
                    sent += len(batch)
                if len(batch) < n:
                    break
                await asyncio.sleep(tick)
        except asyncio.CancelledError:
            pass
        except Exception:
            log.exception("demo run %s failed", lr.id)
        finally:
            for result in await asyncio.gather(*pending, return_exceptions=True):
                if isinstance(result, Exception) and not isinstance(result, DomainError):
                    log.error("demo run %s: storing samples failed: %r", lr.id, result)
            self.release(lr)


def event_json_safe(msg: dict[str, Any]) -> dict[str, Any]:
    """Replace non-finite floats (which JSON cannot carry) by None."""
    for k, v in list(msg.items()):
        if isinstance(v, float) and not math.isfinite(v):
            msg[k] = None
    return msg


__all__ = ["LiveRun", "RunManager", "RunWriter", "parse_samples", "recognizer"]
