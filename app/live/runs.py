"""Live runs: one run's recognizer and bookkeeping (``LiveRun``) and the app's ``RunManager``.

Answer first, store alongside: ``RunManager.submit_samples`` validates a whole message (a
malformed sample changes nothing), recognizes it at once (no ``await`` in between: on the
event loop nothing interleaves), queues it for the writer and returns the answer to send
now. What is committed is learnt from the writer's outcomes (group commits, at most one
every 20 ms): ``LiveRun.stored_through`` (the last sample number committed, every earlier one
committed too) goes out with each answer. A
failed commit stops the run ("storage failed"), told to the robot at once; the writer then
drops the run's later jobs, so what is stored is always a prefix, and a resume continues
from the highest stored sample number + 1.

One connected run per plan: a second one is refused (:class:`~app.store.Conflict`) unless it
asks to take over, which stops the old one ("taken over by run ..."). The manager publishes
typed events (:mod:`app.live.events`) that the watchers, the viewer and the OpenIGTLink
publisher subscribe to; they are delivered on the watch tick, once the robot's answer is out.

Stall watchdog: see :meth:`RunManager._watchdog` (deadlines, not a tick; a loop that was late
is never the robot's stall).

Falling behind: a robot's messages wait in its connection's queue until the event loop reads
them; when the server cannot keep up (too many sessions for its cores), that wait grows
without any sample missing, the recognizer sees the drill's state later and later, and the
watchdog, on the same loop, cannot tell. :meth:`RunManager.check_lag` measures it from each
message's last sample time against its arrival and stops the run when the samples reach the
recognizer ``max_lag_s`` later than when drilling began (origin ``"lag"``).
"""

from __future__ import annotations

import asyncio
import contextlib
import functools
import gc
import logging
import sys
import threading
import time
from collections import deque
from collections.abc import Awaitable, Callable, Sequence
from dataclasses import dataclass
from typing import Any

from anyio import to_thread

from app import schemas
from app.db import PlanRow, RunRow, utcnow
from app.live.events import (
    EventBus,
    RegistrationChanged,
    RunEnded,
    RunEvent,
    SamplesRecognized,
    StateChanged,
    StopIssued,
    StopOrigin,
)
from app.live.messages import dumps
from app.live.writer import RunWriter, WriteJob
from app.plans import Plans, SimulationCache
from app.store import Conflict, Store, new_id
from services.errors import InvalidSample
from services.recognizer import DrillState, Recognizer, RecognizerEvent, Sample

log = logging.getLogger("bonedrill.live")

MAX_IDLE_RUNS = 64
"""Released runs kept in memory (the current run of each plan always is)."""

RECOGNIZE_CHUNK = 250
"""Samples recognized at once before the event loop is let go (about 3 ms of work)."""

STORAGE_FAILED = "storage failed"
"""The start of the reason of a STOP issued because a commit failed."""

WATCHDOG_IDLE_S = 0.25
"""The stall watchdog's longest sleep (it wakes at deadlines and when poked, see
``RunManager._watchdog``; this is a safety net, not a tick)."""

STOP_RETRY_S = 1.0
"""How often a stop whose commit failed (a full disk) is tried again, until it is stored."""


class Busy(RuntimeError):
    """A limit of the real-time path was reached (HTTP 429, websocket close 4429)."""


@dataclass(frozen=True, slots=True)
class LiveLimits:
    """Limits of the real-time path (from :class:`app.config.Settings`)."""

    rate_hz: float = 14_000.0
    """Samples per second one session (a connection or a demo run) may send."""
    max_live_sessions: int = 16
    max_demo_runs: int = 2
    max_watchers: int = 128
    max_lag_s: float = 0.5
    """How much later than when drilling began a connection's samples may reach the
    recognizer before its run is stopped (s; the plan's stall timeout when that is longer):
    see :meth:`RunManager.check_lag`."""
    worker_threads: int = 2
    """Threads of the default worker pool (sync routes, simulations): each CPU-bound thread
    competes for the GIL with the event loop, so fewer of them keep the answers quick."""
    switch_interval_s: float = 0.0005
    """The interpreter's GIL switch interval: how long the event loop may wait for the GIL
    behind a CPU-bound thread (Python's default is 0.005 s)."""


class RateLimit:
    """A token bucket of samples: ``rate_hz`` a second, bursts of ``burst`` samples."""

    def __init__(self, rate_hz: float, *, burst: float) -> None:
        self.rate_hz = rate_hz
        self.burst = burst
        self._tokens = burst
        self._t = time.monotonic()

    def _refill(self) -> None:
        now = time.monotonic()
        self._tokens = min(self.burst, self._tokens + (now - self._t) * self.rate_hz)
        self._t = now

    def empty(self) -> bool:
        """No sample may pass now (a message may be refused before it is parsed)."""
        if self._tokens >= 1:  # tokens only grow until taken: no clock needed
            return False
        self._refill()
        return self._tokens < 1

    def take(self, n: int) -> bool:
        """Whether ``n`` samples may pass now (and if so, count them)."""
        self._refill()
        if n > self._tokens:
            return False
        self._tokens -= n
        return True


class LiveRun:
    """One run in memory: its recognizer, sample counter, stop, storage progress, trace."""

    def __init__(
        self,
        row: RunRow,
        rec: Recognizer,
        *,
        n_samples: int,
        last_t: float | None,
        stop_reason: str | None = None,
    ) -> None:
        self.id = row.id
        self.plan_id = row.plan_id
        self.source = row.source
        self.rec = rec
        self.n_samples = n_samples
        """The next sample's number (every earlier one recognized)."""
        self.stored_through = n_samples - 1
        """The last sample number committed (all earlier ones too); -1 for none."""
        self.epoch = 0
        """The writer's epoch of this run's jobs (a resume after a storage failure: +1)."""
        self.storage_failed = False
        self.gaps: list[tuple[int, int]] = []
        """Sample numbers recognized but not stored (first, last), while storage failed."""
        self.last_t = last_t
        self.last_event: RecognizerEvent | None = None
        self.stop_reason = stop_reason
        """The run's first stop reason, from the recognizer or a halt (manual, storage...)."""
        self.connected = False
        self.evicted: str | None = None
        """Why the connection must close (another run of the plan took over)."""
        self.last_arrival = time.monotonic()
        self.pending_trace: list[tuple[float, float]] = []
        self.history: deque[tuple[float, float]] = deque(maxlen=6000)
        self.dirty = True
        self.notify: Callable[[dict[str, Any]], Awaitable[None]] | None = None
        """Set by the connection: how a stop outside an answer reaches the client."""
        self.task: asyncio.Task[None] | None = None
        self.lag_base_s: float | None = None
        """The reference (arrival - sample time) of this connection's messages, in s
        (monotonic clock minus the robot's): the last message's while the run is not drilling,
        the least since drilling began; see :meth:`RunManager.check_lag`."""

    @property
    def stopped(self) -> bool:
        return self.stop_reason is not None or self.rec.stopped

    @property
    def reason(self) -> str | None:
        return self.stop_reason if self.stop_reason is not None else self.rec.reason

    @property
    def drilling(self) -> bool:
        return self.rec.state in (
            DrillState.CORTICAL_1,
            DrillState.CANCELLOUS,
            DrillState.CORTICAL_2,
        )

    @property
    def streaming(self) -> bool:
        """Connected, or a demo feeder still running."""
        return self.connected or (self.task is not None and not self.task.done())

    def answer(self, ev: RecognizerEvent | None, n_accepted: int) -> dict[str, Any]:
        """The answer to a message (``n_samples`` counts the run's samples up to its last)."""
        body: dict[str, Any] = (
            ev.to_dict()
            if ev is not None
            else {
                "t": self.last_t,
                "state": int(self.rec.state),
                "state_name": self.rec.state.label,
                "thrust_N": None,
                "switch_positions": self.rec.switch_positions,
                "depth_mm": None if self.last_event is None else self.last_event.depth_mm,
            }
        )
        body["stop"] = self.stopped
        body["reason"] = self.reason
        body["run_id"] = self.id
        body["n_accepted"] = n_accepted
        body["n_samples"] = self.n_samples
        body["stored_through"] = self.stored_through
        return body

    def error_answer(self, error: str, *, code: str = "invalid") -> dict[str, Any]:
        """The answer to a refused message: where the run is, a reconnected robot goes on."""
        return {
            "error": error,
            "code": code,
            "run_id": self.id,
            "stop": self.stopped,
            "reason": self.reason,
            "state": int(self.rec.state),
            "n_samples": self.n_samples,
            "stored_through": self.stored_through,
        }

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
            "switch_positions": dict(self.rec.switch_positions),
            "stop": self.stopped,
            "reason": self.reason,
            "n_samples": self.n_samples,
            "stored_through": self.stored_through,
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


def _stop_stored(run_id: str, exc: BaseException | None) -> None:
    if exc is not None:  # the run stays stopped; only its record of the stop is missing
        log.error("run %s: storing its watchdog stop failed: %r", run_id, exc)


def _resolve(fut: asyncio.Future[None]) -> None:
    if not fut.done():
        fut.set_result(None)


Refusal = Callable[[PlanRow], str | None]
"""A check before a run of the plan opens: a sentence (refused, HTTP 409) or None."""


class RunManager:
    """All live runs of the app, their events and background tasks."""

    def __init__(
        self,
        store: Store,
        writer: RunWriter,
        sims: SimulationCache,
        *,
        watch_hz: float,
        stall_check_s: float,
        limits: LiveLimits | None = None,
    ) -> None:
        self.store = store
        self.writer = writer
        self.sims = sims
        self.plans = Plans(store, sims)
        self.watch_hz = watch_hz
        self.stall_check_s = stall_check_s
        self.limits = limits or LiveLimits()
        self.runs: dict[str, LiveRun] = {}
        self.plan_current: dict[str, str] = {}
        self.events = EventBus()
        self.refusals: list[Refusal] = []
        """Checks called before a run opens (e.g. the plan's stop is not feasible)."""
        self.n_watchers = 0
        self._loop: asyncio.AbstractEventLoop | None = None
        self._halted: dict[str, str] = {}
        """Stop reasons of runs dropped from memory after a storage failure (for the resume)."""
        self.unstored: dict[str, list[tuple[int, int]]] = {}
        """Gaps (first, last sample number recognized but not stored) of those runs."""
        self._stops_unstored: dict[str, int] = {}
        """Run id -> stops of it whose commit failed and is being tried again."""
        self._retries: dict[str, list[tuple[asyncio.TimerHandle, Callable[[], None]]]] = {}
        """Run id -> its stops waiting to be tried again (the timer, and the retry itself)."""
        self._tasks: list[asyncio.Task[None]] = []
        self._notices: set[asyncio.Task[None]] = set()
        """Stops being told outside an answer (kept referenced until done)."""
        self._watch_period = 1.0 / watch_hz
        self._last_fan_out = 0.0
        self._wake: asyncio.Future[None] | None = None
        """What the watchdog sleeps on (resolved by its timer or a poke)."""
        self.watchdog_late_s = 0.0
        """The longest the watchdog's re-check overslept: how late the loop itself was."""
        self._open_lock = threading.Lock()
        """open_run runs in worker threads: two opens on one plan must not both succeed."""

    # --- lifecycle -----------------------------------------------------------------------

    def start(self) -> None:
        # What is alive at start (modules, routes, the store) is never garbage, yet a full
        # collection walks all of it (180k objects: 20-100 ms with the event loop stopped,
        # answers and the stall watchdog waiting). Frozen, it is left out of collections.
        gc.collect()
        gc.freeze()
        self._loop = asyncio.get_running_loop()
        self.events.bind(self._loop)
        # The real-time path shares the interpreter with simulations and uploads in worker
        # threads: bound them, and let the loop take the GIL back sooner.
        sys.setswitchinterval(self.limits.switch_interval_s)
        to_thread.current_default_thread_limiter().total_tokens = self.limits.worker_threads
        self._tasks = [
            asyncio.create_task(self._watchdog(), name="bonedrill-watchdog"),
            asyncio.create_task(self._broadcast(), name="bonedrill-broadcast"),
        ]

    async def stop(self) -> None:
        for lr in list(self.runs.values()):
            if lr.task is not None:
                lr.task.cancel()
        for t in self._tasks + list(self._notices):
            t.cancel()
        for pending in self._retries.values():
            for handle, _ in pending:
                handle.cancel()
        self._retries.clear()
        for t in self._tasks + [lr.task for lr in self.runs.values() if lr.task is not None]:
            with contextlib.suppress(asyncio.CancelledError, Exception):
                await t
        gc.unfreeze()  # what start froze may be garbage now (an app of a test, say)

    # --- opening runs --------------------------------------------------------------------

    def _plan_recognizer(self, plan: PlanRow) -> Recognizer:
        return self.plans.recognizer_for(self.plans.of_row(plan))

    def _check_refusals(self, plan: PlanRow) -> None:
        for check in self.refusals:
            why = check(plan)
            if why:
                raise Conflict(why)

    def connected_run(self, plan_id: str) -> LiveRun | None:
        """The plan's run that is streaming now (connected, or a demo feeding), if any."""
        rid = self.plan_current.get(plan_id)
        lr = self.runs.get(rid or "")
        if lr is not None and lr.streaming and lr.evicted is None:
            return lr
        for lr in list(self.runs.values()):
            if lr.plan_id == plan_id and lr.streaming and lr.evicted is None:
                return lr
        return None

    def _claim_plan(self, plan_id: str, new_id_: str, *, takeover: bool) -> None:
        """Refuse a second connected run of the plan, or stop the old one (takeover)."""
        old = self.connected_run(plan_id)
        if old is None or old.id == new_id_:
            return
        if not takeover:
            raise Conflict(  # short: a websocket close reason holds 123 bytes
                f"run {old.id} ({old.source}) is connected: one connected run per plan "
                "(stop it, or takeover=true)"
            )
        old.evicted = f"taken over by run {new_id_}"
        old.connected = False
        self._call_on_loop(self._evict, old)

    def _evict(self, old: LiveRun) -> None:
        if old.task is not None:
            old.task.cancel()
        self.halt(old, old.evicted or "taken over", origin="takeover")

    def _call_on_loop(self, fn: Callable[..., Any], *args: Any) -> None:
        loop = self._loop
        try:
            running = asyncio.get_running_loop()
        except RuntimeError:
            running = None
        if loop is None or running is loop:
            fn(*args)
        else:
            with contextlib.suppress(RuntimeError):
                loop.call_soon_threadsafe(fn, *args)

    def _wait_released(self, plan_id: str, run_id: str | None, timeout_s: float = 0.25) -> None:
        """A robot that closed and at once reconnects may be quicker than the server's
        reading of its close: give the plan's connected run a moment to be released."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            old = self.connected_run(plan_id)
            if old is None or old.id == run_id:
                return
            time.sleep(0.01)

    def _check_sessions(self, source: str) -> None:
        lim = self.limits
        if source == "demo":
            n = sum(1 for r in self.runs.values() if r.source == "demo" and r.streaming)
            if n >= lim.max_demo_runs:
                raise Busy(
                    f"{n} demo runs are streaming, the most allowed at once "
                    f"(max_demo_runs = {lim.max_demo_runs}); wait for one to end"
                )
        elif source == "live":
            n = sum(1 for r in self.runs.values() if r.source == "live" and r.connected)
            if n >= lim.max_live_sessions:
                raise Busy(
                    f"{n} live sessions are connected, the most allowed at once "
                    f"(max_live_sessions = {lim.max_live_sessions})"
                )

    def open_run(
        self,
        plan_id: str,
        *,
        run_id: str | None = None,
        source: str = "live",
        takeover: bool = False,
    ) -> LiveRun:
        """A new run of the plan, or the run ``run_id`` resumed where it was left.

        Blocking (simulation, replay): call from a worker thread. Raises Conflict when
        another run of the plan is connected (unless ``takeover``), Busy at a session cap.
        A ``source="replay"`` run (a recording, fed at once) never claims the plan.
        """
        plan = self.store.plan(plan_id)
        self._check_refusals(plan)
        if source != "replay":
            self._wait_released(plan_id, run_id)
        if run_id is not None:
            with self._open_lock:
                self._check_sessions(source)
                lr = self._resume(plan_id, run_id)
                self._claim_plan(plan_id, lr.id, takeover=takeover)
                return self._take(lr)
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
        with self._open_lock:  # refuse before the row is stored: no orphan runs
            if source != "replay":
                self._check_sessions(source)
                self._claim_plan(plan_id, row.id, takeover=takeover)
            self.store.add_run(row)
            lr = LiveRun(row, rec, n_samples=0, last_t=None)
            self.runs[row.id] = lr
            return self._take(lr, claim=source != "replay")

    def _resume(self, plan_id: str, run_id: str) -> LiveRun:
        lr = self.runs.get(run_id)
        if lr is None:
            row = self.store.run(run_id)
            if row.plan_id != plan_id:
                raise Conflict(f"run {run_id!r} belongs to plan {row.plan_id!r}, not {plan_id!r}")
            samples = self.store.samples(run_id)
            transitions = self.store.transitions(run_id)
            rec = replay(row, samples, [t for t in transitions if t.watchdog])
            stop_reasons = [t.reason for t in transitions if t.kind == "stop" and t.reason]
            halted = self._halted.pop(run_id, None)
            self.unstored.pop(run_id, None)  # the resume sends them again
            lr = LiveRun(
                row,
                rec,
                # the highest stored sample number + 1: the next sample's number
                n_samples=samples[-1].seq + 1 if samples else 0,
                last_t=samples[-1].t_s if samples else None,
                stop_reason=halted or (stop_reasons[0] if stop_reasons else None),
            )
            lr.epoch = self.writer.next_epoch(run_id)
            if (
                halted is not None
                and halted not in stop_reasons
                and not self._stops_unstored.get(run_id)
            ):
                # the stop of a failed commit could not be stored then (and is not being
                # tried again): store it now
                self._call_on_loop(self._store_stop, lr, halted)
            elif self._stops_unstored.get(run_id):
                # a resume says storage works again: the stops waiting go first, now
                self._call_on_loop(self._retry_stops_now, run_id)
            self.runs[run_id] = lr
        elif lr.plan_id != plan_id:
            raise Conflict(f"run {run_id!r} belongs to plan {lr.plan_id!r}, not {plan_id!r}")
        if lr.connected:
            raise Conflict(f"run {run_id!r} is already streaming on another connection")
        return lr

    def _take(self, lr: LiveRun, *, claim: bool = True) -> LiveRun:
        lr.connected = True
        lr.evicted = None
        lr.lag_base_s = None  # a new connection: its own way here
        lr.last_arrival = time.monotonic()
        lr.dirty = True
        self._call_on_loop(self._poke_watchdog)  # a resumed run may be drilling already
        if claim or lr.plan_id not in self.plan_current:
            self.plan_current[lr.plan_id] = lr.id
        return lr

    def release(self, lr: LiveRun) -> None:
        """The run's connection (or feeder) ended; it stays resumable."""
        was = lr.connected
        lr.connected = False
        lr.notify = None
        lr.dirty = True
        if was or lr.task is not None or lr.evicted is not None:
            self.events.publish(
                RunEnded(lr.id, lr.plan_id, lr.n_samples, lr.stored_through, lr.stopped, lr.reason)
            )
            self._fan_out_soon()
        if lr.storage_failed and self.runs.get(lr.id) is lr:
            # What is stored is a prefix of what was recognized: a resume replays it and
            # continues from the highest stored sample number + 1, still stopped.
            del self.runs[lr.id]
            if lr.reason is not None:
                self._halted[lr.id] = lr.reason
            self.unstored[lr.id] = lr.gaps  # the same list: outcomes still due extend it
            if self.plan_current.get(lr.plan_id) == lr.id:
                del self.plan_current[lr.plan_id]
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

    def check_order(self, lr: LiveRun, samples: Sequence[Sample]) -> None:
        """Refuse a message whose times do not increase (nothing of it is recognized)."""
        last = lr.last_t
        for i, s in enumerate(samples):
            if last is not None and not s.t_s > last:
                raise InvalidSample(
                    f"sample {i}: t {s.t_s!r} s does not come after the previous sample's "
                    f"t {last!r} s (time must increase)"
                )
            last = s.t_s

    async def submit_message(self, lr: LiveRun, samples: list[Sample]) -> dict[str, Any]:
        """A message's samples recognized, in chunks of RECOGNIZE_CHUNK with the loop free
        in between (a 2000-sample message would hold it ~20 ms); the answer to send now.

        The whole message is checked first, so a refused message changes nothing. Chunks of
        one message may be committed in different transactions; ``stored_through`` says.
        """
        self.check_order(lr, samples)
        n = len(samples)
        if n and lr.connected:
            self.check_lag(lr, samples[-1].t_s, time.monotonic())
        if n <= RECOGNIZE_CHUNK:
            return self.submit_samples(lr, samples, checked=True)[1]
        answer: dict[str, Any] = {}
        for i in range(0, n, RECOGNIZE_CHUNK):
            if i:
                await asyncio.sleep(0)
            _, answer = self.submit_samples(lr, samples[i : i + RECOGNIZE_CHUNK], checked=True)
        answer["n_accepted"] = n
        return answer

    def submit_samples(
        self, lr: LiveRun, samples: list[Sample], *, checked: bool = False, wait: bool = False
    ) -> tuple[asyncio.Future[None] | None, dict[str, Any]]:
        """Feed a message's samples to the run and queue them for storage.

        Returns the commit's future (``wait``: committed at once; else None, the samples go
        in the next group commit) and the answer to send now (it carries the state, any
        stop, and ``stored_through``). The whole message is checked before the recognizer
        sees any of it, so a refused message changes nothing. There is no ``await`` in here:
        on the event loop this runs whole, so the samples of concurrent messages (and the
        watchdog's stop) never interleave.
        """
        if not checked:
            self.check_order(lr, samples)
        self.writer.settle_ready(self._loop)  # commits done meanwhile: a fresh stored_through
        last = samples[-1].t_s if samples else lr.last_t
        rows: list[tuple[Any, ...]] = []
        transitions: list[dict[str, Any]] = []
        ev: RecognizerEvent | None = None
        run_id, plan_id = lr.id, lr.plan_id
        update_rec = lr.rec.update
        state_before = int(lr.rec.state)
        stopped_before = lr.rec.stopped
        first = seq = lr.n_samples
        trace = lr.pending_trace
        poke = False
        publish = self.events.publish
        for s in samples:
            ev = update_rec(s)
            w = s.wrench
            state = int(ev.state)
            rows.append(
                (run_id, seq, s.t_s, s.depth_mm, *w, ev.depth_mm, ev.thrust_n, state, ev.stop)
            )
            if state != state_before:
                t = _transition(run_id, seq, ev, "state")
                transitions.append(t)
                publish(StateChanged(run_id, plan_id, seq, state, ev.state_name, t["depth_mm"]))
                state_before = state
                poke = True
            if ev.stop and not stopped_before:
                transitions.append(_transition(run_id, seq, ev, "stop"))
                stopped_before = True
                if lr.stop_reason is None:
                    lr.stop_reason = ev.reason
                    publish(StopIssued(run_id, plan_id, seq, ev.reason or "", "recognizer"))
            trace.append((ev.depth_mm, ev.thrust_n))
            seq += 1
        lr.n_samples = seq
        lr.last_t = last
        lr.last_event = ev
        lr.last_arrival = time.monotonic()
        lr.dirty = True
        if poke:  # it may have started drilling: a stall deadline the watchdog must know
            self._poke_watchdog()
        job = WriteJob(
            run_id,
            rows,
            transitions,
            {"n_samples": seq, "state": state_before, "stop": lr.stopped, "reason": lr.reason},
            epoch=lr.epoch,
        )
        committed = functools.partial(self._committed, lr, first, seq)
        done: asyncio.Future[None] | None = None
        if wait:
            job.on_done = committed
            done = self.writer.submit(job)
        else:
            self.writer.submit_nowait(job, committed)
        return done, lr.answer(ev, len(samples))

    def _committed(self, lr: LiveRun, first: int, end: int, exc: BaseException | None) -> None:
        """A job's commit settled (``exc`` None: committed): advance ``stored_through``, or
        stop the run."""
        if exc is None:
            if end - 1 > lr.stored_through:
                lr.stored_through = end - 1
                lr.dirty = True
            return
        if end > first:
            if lr.gaps and lr.gaps[-1][1] == first - 1:
                lr.gaps[-1] = (lr.gaps[-1][0], end - 1)
            else:
                lr.gaps.append((first, end - 1))
        if not lr.storage_failed:
            lr.storage_failed = True
            log.error("run %s: storing samples %d-%d failed: %r", lr.id, first, end - 1, exc)
            self.halt(
                lr,
                f"{STORAGE_FAILED} ({type(exc).__name__}): samples from {first} on are not "
                f"stored (stored through {lr.stored_through}); resume once storage works",
                origin="storage",
            )

    async def flushed(self, run_id: str, *, timeout_s: float = 10.0) -> None:
        """Wait until what the run has recognized so far is committed (or failed): every
        job queued before now is settled (their outcomes run first, in order)."""
        with contextlib.suppress(Exception):
            await asyncio.wait_for(self.writer.barrier(), timeout_s)

    async def ingest(self, lr: LiveRun, samples: list[Sample]) -> dict[str, Any]:
        """Feed a message's samples to the run; the answer, once they are committed."""
        done, answer = self.submit_samples(lr, samples, wait=True)
        if done is not None:
            await done
        answer["stored_through"] = lr.stored_through
        return answer

    # --- stops outside the recognizer ----------------------------------------------------

    def check_lag(self, lr: LiveRun, t_s: float, arrived_s: float) -> float:
        """Stop the run when its samples reach the recognizer too late (call on the loop).

        ``t_s`` is the message's last sample time (the robot's clock), ``arrived_s`` when
        the connection read the message (monotonic). Their difference is the robot's clock
        offset plus the message's way here, including its wait in the connection's queue.
        While the run is not drilling the baseline follows each message (a robot may pause
        there); from the first drilling message on it is the least difference seen, and the
        lag is how much later than that a message arrives. At ``max_lag_s`` (0.5 s by
        default, or the plan's stall timeout if longer) the run is stopped: the server is
        not keeping up with the stream, or the robot sends late. A loop blocked once for a
        few stall timeouts is not stopped for (its backlog drains in ms, and the recognizer
        sees it all); a server already behind when drilling began is not seen, a growing wait is.

        ``t_s`` must be the robot's clock: a client that sends its samples later than their
        times say (a paused sender, a slow replay) is stopped the same way; the server cannot
        tell its own queue from the robot's. Returns the lag in s.
        """
        offset = arrived_s - t_s
        base = lr.lag_base_s
        if base is None or offset < base or not lr.drilling:
            lr.lag_base_s = offset
            return 0.0
        lag = offset - base
        limit = max(self.limits.max_lag_s, lr.rec.settings.stall_timeout_s)
        if lag >= limit and not lr.stopped:
            self.halt(
                lr,
                f"the samples arrive late: they reach the recognizer {lag * 1e3:.0f} ms "
                f"later than when drilling began (limit {limit * 1e3:.0f} ms), so its states "
                f"and stop would come late; the server is not keeping up with its sessions, "
                f"or the robot sends its samples late",
                origin="lag",
            )
        return lag

    def halt(self, lr: LiveRun, reason: str, *, origin: StopOrigin) -> asyncio.Future[None] | None:
        """Stop the run now (call on the loop): tell its client at once, store the stop.

        A manual stop is stored even when the run had stopped already (the first reason
        stays the run's). Returns the commit of the stop (None if nothing new to store).
        """
        first = lr.stop_reason is None and not lr.rec.stopped
        if not first and origin != "manual":
            return None
        if lr.stop_reason is None:
            lr.stop_reason = reason if first else lr.rec.reason
        lr.dirty = True
        if first:
            self.events.publish(StopIssued(lr.id, lr.plan_id, lr.n_samples, reason, origin))
        done = self._store_stop(lr, reason)
        msg = lr.answer(None, 0)
        msg[origin] = True
        self._tell(lr, msg)
        self._fan_out_soon()
        return done

    def _store_stop(self, lr: LiveRun, reason: str) -> asyncio.Future[None]:
        """Queue a stop transition (and the run's stop) for the writer (on the loop)."""
        ev = lr.last_event
        row = {
            "run_id": lr.id,
            "seq": lr.n_samples,
            "t_s": lr.last_t if lr.last_t is not None else 0.0,
            "depth_mm": ev.depth_mm if ev is not None else 0.0,
            "kind": "stop",
            "state": int(lr.rec.state),
            "reason": reason,
            "watchdog": False,
        }
        # always tried, even after a failed commit of the run (epoch None)
        job = WriteJob(lr.id, [], [row], {"stop": True, "reason": lr.reason}, epoch=None)
        done = self.writer.submit(job)
        done.add_done_callback(lambda f: self._stop_settled(job, f, retried=False))
        return done

    def _stop_settled(self, job: WriteJob, fut: asyncio.Future[None], *, retried: bool) -> None:
        """A stop's commit settled; a failed one is tried again every STOP_RETRY_S (on the
        loop): the run's record must say that it was stopped, and why, once storage works."""
        failed = not fut.cancelled() and fut.exception() is not None
        n = self._stops_unstored.get(job.run_id, 0) + (int(failed) - int(retried))
        if n > 0:
            self._stops_unstored[job.run_id] = n
        else:
            self._stops_unstored.pop(job.run_id, None)
        if not failed:
            if retried:
                log.info("run %s: its stop is stored now", job.run_id)
            return
        if not retried:
            log.error(
                "run %s: storing its stop failed; trying again every %g s", job.run_id, STOP_RETRY_S
            )
        pending = self._retries.setdefault(job.run_id, [])

        def again() -> None:
            pending[:] = [p for p in pending if p[1] is not again]
            if not pending:
                self._retries.pop(job.run_id, None)
            retry = WriteJob(job.run_id, [], job.transitions, job.run_update, epoch=None)
            done = self.writer.submit(retry)
            done.add_done_callback(lambda f: self._stop_settled(retry, f, retried=True))

        pending.append((asyncio.get_running_loop().call_later(STOP_RETRY_S, again), again))

    def _retry_stops_now(self, run_id: str) -> None:
        """Try the run's unstored stops again at once (on the loop)."""
        for handle, again in list(self._retries.get(run_id, ())):
            handle.cancel()
            again()

    def _tell(self, lr: LiveRun, msg: dict[str, Any]) -> None:
        notify = lr.notify
        if notify is None:
            return
        task = asyncio.create_task(self._send_notice(notify, msg))
        self._notices.add(task)
        task.add_done_callback(self._notices.discard)

    @staticmethod
    async def _send_notice(
        notify: Callable[[dict[str, Any]], Awaitable[None]], msg: dict[str, Any]
    ) -> None:
        with contextlib.suppress(Exception):
            await notify(msg)

    async def manual_stop(self, run_id: str, reason: str) -> dict[str, Any]:
        """Stop a live run from the monitor (or the API); once its stop is stored."""
        lr = self.runs.get(run_id)
        if lr is None or not lr.streaming:
            self.store.run(run_id)  # NotFound for an unknown run
            raise Conflict(f"run {run_id!r} is not streaming: there is nothing to stop")
        done = self.halt(lr, f"manual stop: {reason}", origin="manual")
        stored = False
        if done is not None:
            try:
                await done
                stored = True
            except Exception:
                log.exception("run %s: storing the manual stop failed", run_id)
        return {"run_id": run_id, "stop": True, "reason": lr.reason, "stored": stored}

    def registration_changed(self, plan_id: str, bone_T_image: Any) -> None:
        """Tell subscribers the plan's registration changed (any thread)."""
        m = None
        if bone_T_image is not None:
            m = tuple(tuple(float(v) for v in row) for row in bone_T_image)
        self.events.publish_threadsafe(RegistrationChanged(plan_id, m))

    # --- background: watchdog and event fan-out ------------------------------------------

    async def _watchdog(self) -> None:
        """Stop connected runs whose stream stalled while drilling, and never for the loop.

        It sleeps until the earliest stall deadline (a drilling run's last arrival + its
        stall timeout), or until poked (a run starts drilling, or connects), or
        WATCHDOG_IDLE_S at most: no periodic tick. Past a deadline it does not judge at
        once: the event loop may itself have been held up (a collection, a thread holding
        the GIL), with the robot's samples waiting unread in its socket. It notes the time
        ``t0``, sleeps ``stall_check_s`` (the loop polls the sockets in between and the
        connections read what waits; it measures its own oversleep) and only then judges
        the silence up to ``t0``: everything sent before ``t0`` has been read by then. A
        loop that was late costs a STOP no more than its lateness; a robot that stopped
        sending is stopped ``stall_check_s`` after its deadline (plus the loop's lateness).
        """
        loop = asyncio.get_running_loop()
        while True:
            now = time.monotonic()
            deadline = self._next_deadline()
            delay = WATCHDOG_IDLE_S if deadline is None else min(WATCHDOG_IDLE_S, deadline - now)
            if delay > 0:
                wake = self._wake = loop.create_future()
                timer = loop.call_later(delay, _resolve, wake)
                await wake
                timer.cancel()
                self._wake = None
                continue  # a poke or a deadline: look again
            t0 = now
            await asyncio.sleep(self.stall_check_s)
            late_s = time.monotonic() - t0 - self.stall_check_s
            if late_s > self.watchdog_late_s:
                self.watchdog_late_s = late_s
            for lr in list(self.runs.values()):
                if lr.connected and lr.drilling and not lr.stopped and lr.last_t is not None:
                    self.check_stall(lr, at=t0)

    def _next_deadline(self) -> float | None:
        """The earliest stall deadline (monotonic s) of a connected drilling run, if any."""
        deadline: float | None = None
        for lr in self.runs.values():
            if lr.connected and lr.drilling and not lr.stopped and lr.last_t is not None:
                d = lr.last_arrival + lr.rec.settings.stall_timeout_s
                if deadline is None or d < deadline:
                    deadline = d
        return deadline

    def _poke_watchdog(self) -> None:
        """A deadline may have come nearer (a run started drilling or connected): the
        watchdog looks again (on the loop)."""
        wake = self._wake
        if wake is not None and not wake.done():
            wake.set_result(None)

    def check_stall(self, lr: LiveRun, *, at: float | None = None) -> None:
        """Stop the run when its stream has stalled by ``at`` (monotonic s; default now):
        tell its client at once, store it."""
        if lr.last_t is None or lr.stopped:
            return
        self.writer.settle_ready(self._loop)
        t_now = lr.last_t + ((time.monotonic() if at is None else at) - lr.last_arrival)
        ev = lr.rec.check_stall(t_now)
        if ev is None:
            return
        lr.last_event = ev
        lr.stop_reason = ev.reason
        lr.dirty = True
        reason = ev.reason or ""
        self.events.publish(StopIssued(lr.id, lr.plan_id, lr.n_samples, reason, "watchdog"))
        job = WriteJob(
            lr.id,
            [],
            [_transition(lr.id, lr.n_samples, ev, "stop", watchdog=True)],
            {"stop": True, "reason": ev.reason},
            epoch=lr.epoch,
        )
        self.writer.submit_nowait(job, functools.partial(_stop_stored, lr.id))
        msg = lr.answer(ev, 0)
        msg["watchdog"] = True
        self._tell(lr, msg)
        self._fan_out_soon()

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

    def fan_out(self) -> int:
        """Deliver the queued events and one SamplesRecognized per changed run."""
        self._last_fan_out = time.monotonic()
        self.writer.settle_ready(self._loop)
        snapshots: list[RunEvent] = []
        for lr in list(self.runs.values()):
            if not lr.dirty:
                continue
            lr.dirty = False
            msg = lr.watch_message()
            snapshots.append(
                SamplesRecognized(
                    lr.id,
                    lr.plan_id,
                    lr.n_samples,
                    lr.stored_through,
                    self.plan_current.get(lr.plan_id) == lr.id,
                    msg,
                    dumps(msg),  # encoded once for every watcher
                )
            )
        return self.events.deliver(snapshots)

    def fan_out_due(self) -> None:
        """The watchers' tick, if one is due (called after a robot's answer is sent): while
        samples flow the tick rides on their wake-ups instead of waking the loop itself."""
        if time.monotonic() - self._last_fan_out >= self._watch_period:
            self.fan_out()

    def _fan_out_soon(self) -> None:
        """A stop or an end the watchers should see now, after the current step (on the loop)."""
        loop = self._loop
        if loop is not None and not loop.is_closed():
            loop.call_soon(self.fan_out)

    async def _broadcast(self) -> None:
        """The tick while no samples flow (a stalled, stopped or idle run, a demo between its
        batches): at the watch rate; while they flow, it only checks every few periods that
        :meth:`fan_out_due` keeps up (each wake-up of the loop costs CPU, ~10 us a message
        at 1 kHz for a 30 Hz tick on this machine)."""
        period = self._watch_period
        sleep = period
        while True:
            await asyncio.sleep(sleep)
            if time.monotonic() - self._last_fan_out >= period * 0.99:
                self.fan_out()
                sleep = period
            else:
                sleep = 4 * period

    # --- demo drilling (app.live.demo) ---------------------------------------------------

    def prepare_demo(self, plan_id: str, opts: schemas.DemoRunIn) -> tuple[LiveRun, Any]:
        """Open a demo run and its wrench stream (blocking work: call from a thread)."""
        from app.live import demo

        return demo.prepare(self, plan_id, opts)

    def launch_demo(self, lr: LiveRun, stream: Any, opts: schemas.DemoRunIn) -> LiveRun:
        """Stream the prepared demo into its run in the background (call from the loop)."""
        from app.live import demo

        return demo.launch(self, lr, stream, opts)
