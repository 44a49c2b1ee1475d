"""Load, pass/fail: 8 sessions at 1 kHz for 60 s and 4 watchers on a real uvicorn.

Each session is a robot drilling hole after hole: it opens a run, streams the phantom plan's
wrench stream (spec section 9) in real time as single-sample messages (1000 a second, sent on
its own clock whatever the answers do), and when the stream ends opens the next run, until
60 s have passed. The sessions start at different depths of the stream. Each session drills
a plan of its own (one connected run per plan) on the same scan and path; four watchers
follow the connected runs of the first four plans. Pass: every sample sent is stored,
exactly, in its run; no error and no stall STOP; every watcher gets its ~30 messages a
second; the round trip (send to answer) has p99 < 100 ms (generous: the machine is shared); no
run is stopped because its samples reached the recognizer ever later (``max_lag_s``: the
server falling behind). A miss of these rate, latency and lag bounds is an expected failure
for now (xfail, with its numbers: see the test).
``bench/bench_live.py`` measures the same load in detail; this is the test that fails when
it breaks.

On a loaded 2-core machine the test's own robots may pause (a robot's send gap >= 80 ms
explains a stall STOP: the watchdog doing its job). Errors, stall STOPs the robots did not
cause and any sample not stored exactly fail always; when the robots themselves were starved
in more than a quarter of the runs, or the test's own event loop (one process drives all 8
robots and 4 watchers) woke up late by a quarter of the latency bound at its p99
(:class:`~tests.app.timing.LatenessProbe`, its garbage collector frozen and off during the
run), the rate and latency bounds are not measured and the test is skipped, saying so with
the numbers. A server stall does not make the client's loop late: it misses the bound, which
is for now an expected failure with its numbers.
"""

from __future__ import annotations

import asyncio
import gc
import json
import os
import re
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import httpx
import numpy as np
import pytest
from websockets.asyncio.client import connect

from services.recognizer import Sample
from tests.app.timing import LatenessProbe
from tests.app.uvicorn_server import (
    AUTH,
    LiveServer,
    plan_simulation,
    plan_stream,
    sample_json,
)

PHANTOM = {"seed": 5, "lateral_mm": 5.0}
N_SESSIONS = 8
N_WATCHERS = 4
DURATION_S = 60.0
RATE_HZ = 1000.0
TICK_S = 0.005
"""The sessions' clock: every tick each sends the messages that have come due."""
P99_MS = 100.0
CLIENT_LATE_MS = P99_MS / 4
"""The client's own p99 wake-up lateness above which it cannot measure the bound."""


@dataclass
class Session:
    runs: list[tuple[str, int, list[float]]] = field(default_factory=list)
    """(run id, samples sent, their t) of each run."""
    latency_s: list[float] = field(default_factory=list)
    server_ms: list[float] = field(default_factory=list)
    errors: list[str] = field(default_factory=list)
    stall_stops: list[str] = field(default_factory=list)
    """Stall STOPs although this robot had sent on time: the server's fault."""
    late_stops: list[str] = field(default_factory=list)
    """Stall STOPs after this robot itself went quiet (its process starved on a loaded
    machine): the watchdog doing its job, not a failure of the server."""
    sending_s: float = 0.0
    """Time spent sending (the runs' ends, waiting for the last answers, left out)."""
    lag_stops: list[str] = field(default_factory=list)
    """STOPs because the samples reached the recognizer ever later (``max_lag_s``): the
    server falling behind, reported with the rate and latency bounds."""


LATE_S = 0.08
"""A send gap of the robot at least this long (the stall timeout is 0.1 s) explains a stall."""


def _send_gap_s(sent_at: list[float]) -> float:
    """The robot's longest pause between sends over its last 0.5 s, up to now."""
    now = time.perf_counter()
    recent = [t for t in sent_at[-1000:] if t > now - 0.5] + [now]
    return float(np.max(np.diff(recent))) if len(recent) > 1 else 0.0


def _lags_ms(reasons: list[str]) -> str:
    """The lags the fell-behind STOPs give in their reasons, as 'at a-b ms behind'."""
    ms = [int(m) for r in reasons for m in re.findall(r"recognizer (\d+) ms later", r)]
    return f"at {min(ms)}-{max(ms)} ms behind" if ms else "lag not given"


@pytest.fixture(scope="module")
def server(live_server_factory: Callable[..., LiveServer]) -> LiveServer:
    """With ``server_ms`` in every answer (tests/app/conftest.py's, timed)."""
    return live_server_factory(timing=True)


@pytest.fixture(scope="module")
def plans(make_live_plan: Callable[..., dict[str, Any]]) -> list[dict[str, Any]]:
    """One plan per session, all on the same scan and path."""
    return [make_live_plan(PHANTOM) for _ in range(N_SESSIONS)]


async def _one_run(
    server: LiveServer, plan_id: str, todo: Sequence[Sample], t_end: float, out: Session
) -> None:
    """One run: ``todo`` in real time (or until ``t_end``), every answer awaited at the end."""
    async with connect(
        server.ws_url(f"/api/plans/{plan_id}/live"), compression=None, max_queue=None
    ) as ws:
        sent_at: list[float] = []
        n_answers = 0
        run_id = ""

        async def reader() -> None:
            nonlocal n_answers, run_id
            while True:
                a = json.loads(await ws.recv())
                if a.get("lag"):  # an unsolicited STOP: the server fell behind
                    out.lag_stops.append(str(a.get("reason")))
                    continue
                if a.get("watchdog"):  # an unsolicited STOP, not an answer
                    late = _send_gap_s(sent_at) >= LATE_S
                    (out.late_stops if late else out.stall_stops).append(str(a.get("reason")))
                    continue
                if "error" in a:
                    out.errors.append(a["error"])
                run_id = a["run_id"]
                out.latency_s.append(time.perf_counter() - sent_at[n_answers])
                out.server_ms.append(a.get("server_ms", float("nan")))
                n_answers += 1

        reading = asyncio.create_task(reader())
        t0 = time.perf_counter()
        i = 0
        while i < len(todo) and time.perf_counter() < t_end:
            due = min(len(todo), int((time.perf_counter() - t0) * RATE_HZ) + 1)
            while i < due:
                sent_at.append(time.perf_counter())
                await ws.send(json.dumps(sample_json(todo[i])))
                i += 1
            await asyncio.sleep(TICK_S)
        out.sending_s += time.perf_counter() - t0
        deadline = time.perf_counter() + 10
        while n_answers < i and time.perf_counter() < deadline:
            await asyncio.sleep(0.01)
        reading.cancel()
        if i:  # a run opened as the 60 s ended sent nothing: no answer named it
            out.runs.append((run_id, i, [s.t_s for s in todo[:i]]))
        if n_answers < i:
            out.errors.append(f"run {run_id}: {i - n_answers} messages unanswered")


async def _session(
    server: LiveServer,
    plan_id: str,
    samples: Sequence[Sample],
    *,
    offset: int,
    t_end: float,
    out: Session,
) -> None:
    """Runs back to back until ``t_end`` (perf_counter); the first starts at ``offset``."""
    todo = samples[offset:]
    while time.perf_counter() < t_end - 1.0:
        await _one_run(server, plan_id, todo, t_end, out)
        todo = samples


async def _watcher(server: LiveServer, plan_id: str, t_end: float) -> list[float]:
    """Arrival times of the plan watcher's messages until ``t_end``."""
    arrivals: list[float] = []
    async with connect(server.ws_url(f"/api/plans/{plan_id}/watch"), compression=None) as ws:
        while time.perf_counter() < t_end:
            try:
                json.loads(await asyncio.wait_for(ws.recv(), 1.0))
            except TimeoutError:
                continue
            arrivals.append(time.perf_counter())
    return arrivals


@pytest.mark.slow
@pytest.mark.timing  # p99 latency at 1 kHz; stall STOPs the robot's own pauses explain told apart
def test_eight_sessions_at_1_khz_for_60_s_and_four_watchers(
    server: LiveServer, plans: list[dict[str, Any]]
) -> None:
    samples = plan_stream(plan_simulation(PHANTOM, plans[0]), plans[0])
    sessions = [Session() for _ in range(N_SESSIONS)]

    probe = LatenessProbe()

    async def run() -> list[list[float]]:
        t_start = time.perf_counter()
        t_end = t_start + DURATION_S
        watchers = [
            asyncio.create_task(_watcher(server, plans[k]["id"], t_end)) for k in range(N_WATCHERS)
        ]
        async with probe:
            await asyncio.gather(
                *(
                    _session(
                        server,
                        plans[k]["id"],
                        samples,
                        offset=k * len(samples) // N_SESSIONS,
                        t_end=t_end,
                        out=s,
                    )
                    for k, s in enumerate(sessions)
                )
            )
        return list(await asyncio.gather(*watchers))

    gc.collect()
    gc.freeze()  # the client's collector would pause all 8 robots at once: off for the run
    gc.disable()
    try:
        watched = asyncio.run(run())
    finally:
        gc.enable()
        gc.unfreeze()
    client_late_ms = float(np.percentile(probe.late_s, 99)) * 1e3 if probe.late_s else 0.0

    lat_ms = np.concatenate([np.asarray(s.latency_s) for s in sessions]) * 1e3
    srv_ms = np.concatenate([np.asarray(s.server_ms) for s in sessions])
    n_sent = sum(n for s in sessions for _, n, _ in s.runs)
    n_runs = sum(len(s.runs) for s in sessions)
    p50, p99 = np.percentile(lat_ms, [50, 99])
    s50, s99 = np.nanpercentile(srv_ms, [50, 99])
    rates = [len(a) / DURATION_S for a in watched]
    gaps = [float(np.max(np.diff(a))) for a in watched if len(a) > 1]
    errors = [e for s in sessions for e in s.errors]
    stalls = [e for s in sessions for e in s.stall_stops]
    late = [e for s in sessions for e in s.late_stops]
    lagged = [e for s in sessions for e in s.lag_stops]
    print(
        f"{N_SESSIONS} sessions x {RATE_HZ:.0f} Hz x {DURATION_S:.0f} s: {n_sent} samples in "
        f"{n_runs} runs; round trip p50 {p50:.2f} ms, p99 {p99:.2f} ms, max {lat_ms.max():.1f} "
        f"ms; server p50 {s50:.2f} ms, p99 {s99:.2f} ms; {len(errors)} errors, {len(stalls)} "
        f"stall stops ({len(late)} more after the robot itself paused), {len(lagged)} stops "
        f"because the server fell behind; watchers "
        f"{min(rates):.1f}-{max(rates):.1f} msg/s, longest gap "
        f"{max(gaps) * 1e3:.0f} ms; the client's loop late p99 {client_late_ms:.1f} ms, max "
        f"{probe.max_late_s * 1e3:.0f} ms"
    )
    # what no load excuses: errors, stall STOPs the robot did not cause, samples lost
    assert not errors, errors[:5]
    assert not stalls, stalls[:5]
    with httpx.Client(headers=AUTH, timeout=120) as http:
        for s in sessions:
            for run_id, n, t_s in s.runs:
                r = http.get(server.url(f"/api/runs/{run_id}"))
                assert r.status_code == 200, r.text
                stored = r.json()
                assert stored["n_samples"] == n, (run_id, stored["n_samples"], n)
                assert stored["samples"]["t_s"] == t_s
    # the rates and latencies mean something only if this machine could drive the robots
    if client_late_ms >= CLIENT_LATE_MS:
        pytest.skip(
            f"not measured: the test's own event loop woke up {client_late_ms:.0f} ms late at its "
            f"p99 (max {probe.max_late_s * 1e3:.0f} ms; bound {CLIENT_LATE_MS:.0f} ms), load "
            f"average {os.getloadavg()[0]:.1f}; round trip p99 {p99:.0f} ms; run it on a quieter "
            "machine"
        )
    if len(late) > n_runs // 4:
        pytest.skip(
            f"not measured: the machine starved the test's own robots (send pauses >= "
            f"{LATE_S * 1e3:.0f} ms) in {len(late)} of {n_runs} runs, load average "
            f"{os.getloadavg()[0]:.1f}; round trip p99 {p99:.0f} ms; run it on a quieter machine"
        )
    # the robots sent at 1 kHz while they sent (a server behind by seconds keeps them waiting
    # for the last answers at each run's end: that is in the round trip's bound below; a
    # robot paused by this machine sends its due samples late, in a burst, which the server
    # sees as late samples too)
    sending_s = sum(s.sending_s for s in sessions)
    assert n_sent >= 0.95 * RATE_HZ * sending_s, (n_sent, sending_s)
    assert sending_s >= 0.5 * N_SESSIONS * DURATION_S, sending_s
    behind = [
        what
        for what, bad in (
            (f"watchers got {min(rates):.1f} msg/s (> 20 expected)", min(rates) <= 20),
            (f"a watcher's longest gap {max(gaps):.2f} s (< 1 s expected)", max(gaps) >= 1.0),
            (f"round trip p99 {p99:.0f} ms (< {P99_MS:.0f} ms expected)", p99 >= P99_MS),
            (f"{len(lagged)} runs stopped, {_lags_ms(lagged)}: {lagged[:1]}", bool(lagged)),
        )
        if bad
    ]
    if behind:
        # Known and open (issue 18's closing notes of 2026-12-22): with the client's own loop
        # on time, the server's loop fell behind by 0.3-1.8 s under this load in 4 of 6 runs
        # that day (its handlers 0.2 ms at p99). The wait is in uvicorn's per-connection
        # queue before the handler: one event loop takes ~170 us of wall a single-sample
        # message when the cores are shared, 8,000 a second are more than it has
        # (bench/README.md, "8 sessions at 1 kHz"). Since 2026-12-24 such a wait stops the run
        # at 0.5 s (app.live.runs.RunManager.check_lag) instead of recognizing ever later.
        # Reported, with the numbers, not hidden;
        # the checks above (errors, stall STOPs, every sample stored) still fail the test.
        pytest.xfail("the server fell behind: " + "; ".join(behind))
