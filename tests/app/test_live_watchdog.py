"""The stall watchdog on a real uvicorn (in a thread of this process, so that the test can block
the server's event loop): a loop that was held up is not the robot's stall, a robot that went
silent is.

The robot streams a phantom plan's wrench stream (spec section 9) in real time, 10 samples every
10 ms, from this process's own event loop; the plan's stall timeout is the spec's default 0.1 s.
The server's loop is blocked with ``time.sleep`` (what a long collection, a thread holding the
GIL or a blocking call does to it): the robot's samples keep arriving in the socket buffer
meanwhile. Timing on a loaded machine: a trial in which this client itself paused long enough
to stall its stream is run again (that stall would be a true one); bounds are widened by this
client's own lateness over the same wait (tests/app/timing.py).
"""

from __future__ import annotations

import asyncio
import contextlib
import itertools
import json
import threading
import time
from collections.abc import AsyncIterator, Callable, Coroutine, Iterator
from pathlib import Path
from typing import Any, TypeVar

import httpx
import pytest
import uvicorn
from websockets.asyncio.client import ClientConnection, connect

from app.main import create_app
from services.recognizer import Sample
from tests.app.conftest import AUTH, TOKEN, free_socket, make_settings, wait_until
from tests.app.timing import LatenessProbe
from tests.app.uvicorn_server import batch_text, plan_simulation, plan_stream

T = TypeVar("T")

PHANTOM = {"seed": 2, "lateral_mm": 5.0}
BATCH = 10
STALL_S = 0.1
CLIENT_PAUSE_S = 0.08
"""A pause of this client's own sends at least this long explains a stall STOP."""
BLOCK_S = 0.3
"""How long the server's loop is blocked at a time: three stall timeouts."""


class _Server:
    """The app on uvicorn in a thread; ``block(s)`` holds its event loop for ``s`` seconds."""

    def __init__(self, data_dir: Path) -> None:
        self.app = create_app(make_settings(data_dir))
        sock = free_socket()
        self.port = sock.getsockname()[1]
        self._srv = uvicorn.Server(
            uvicorn.Config(self.app, log_level="warning", ws="websockets-sansio")
        )
        self._thread = threading.Thread(
            target=self._srv.run, kwargs={"sockets": [sock]}, daemon=True
        )
        self._thread.start()
        wait_until(lambda: self._srv.started or not self._thread.is_alive(), 60, "uvicorn start")
        if not self._srv.started:
            pytest.fail("uvicorn did not start")
        self._sock = sock

    def url(self, path: str) -> str:
        return f"http://127.0.0.1:{self.port}{path}"

    def ws_url(self, path: str) -> str:
        return f"ws://127.0.0.1:{self.port}{path}?token={TOKEN}"

    @property
    def loop(self) -> asyncio.AbstractEventLoop:
        loop = self.app.state.manager._loop
        assert loop is not None
        return loop

    def block(self, s: float, *, again_after_s: float | None = None) -> None:
        """Hold the server's loop for ``s`` (from the next pass of it); with ``again_after_s``,
        once more that long after the first block ended (two late wake-ups in a row)."""

        def hold() -> None:
            time.sleep(s)
            if again_after_s is not None:
                self.loop.call_later(again_after_s, time.sleep, s)

        self.loop.call_soon_threadsafe(hold)

    def close(self) -> None:
        self._srv.should_exit = True
        self._thread.join(timeout=15)
        self._sock.close()


@pytest.fixture(scope="module")
def server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[_Server]:
    srv = _Server(tmp_path_factory.mktemp("watchdog"))
    yield srv
    srv.close()


@pytest.fixture(scope="module")
def plan(server: _Server) -> dict[str, Any]:
    with httpx.Client(base_url=server.url(""), headers=AUTH, timeout=60) as http:
        scan = http.post("/api/scans/phantom", json=PHANTOM).json()
        path = scan["ground_truth"]["default_path"]
        r = http.post(
            "/api/plans",
            json={
                "scan_id": scan["id"],
                "entry_mm": path["entry_mm"],
                "target_mm": path["target_mm"],
                "recognition": {"stall_timeout_s": STALL_S, "stop_at": None},
            },
        )
        assert r.status_code == 201, r.text
        return r.json()


@pytest.fixture(scope="module")
def samples(plan: dict[str, Any]) -> list[Sample]:
    return plan_stream(plan_simulation(PHANTOM, plan), plan)


def _drilling_index(plan: dict[str, Any], samples: list[Sample]) -> int:
    """A sample well inside cortex 1 (drilling: the watchdog is armed)."""
    p_s2 = plan["simulation_summary"]["predicted_switch_mm"]["P_s2"]
    i = next(i for i, s in enumerate(samples) if (s.depth_mm or 0) > p_s2 + 0.3)
    return i // BATCH * BATCH


async def _reader(ws: ClientConnection, into: list[dict[str, Any]]) -> None:
    while True:
        a = json.loads(await ws.recv())
        a["_received"] = time.perf_counter()
        into.append(a)


@contextlib.asynccontextmanager
async def _at_the_cortex(
    server: _Server, plan: dict[str, Any], samples: list[Sample], start: int
) -> AsyncIterator[tuple[ClientConnection, list[dict[str, Any]]]]:
    """A live connection to ``plan`` whose robot has sent every sample before ``start`` at
    once (to the cortex), its answers read into the list as they come."""
    async with connect(
        server.ws_url(f"/api/plans/{plan['id']}/live"), compression=None, max_queue=None
    ) as ws:
        answers: list[dict[str, Any]] = []
        reading = asyncio.create_task(_reader(ws, answers))
        for i in range(0, start, 100):
            await ws.send(batch_text(samples[i : min(i + 100, start)]))
        await asyncio.sleep(0.05)
        try:
            yield ws, answers
        finally:
            reading.cancel()


async def _real_time(
    ws: ClientConnection, samples: list[Sample], first: int, n: int
) -> tuple[float, float]:
    """``n`` samples from ``first`` at 1 kHz in messages of BATCH; (the longest gap between
    two of this client's sends, the time of the last send) (s, perf_counter)."""
    t0 = t_prev = time.perf_counter()
    gap = 0.0
    for k, i in enumerate(range(first, first + n, BATCH)):
        await asyncio.sleep(max(0.0, t0 + k * BATCH / 1000 - time.perf_counter()))
        now = time.perf_counter()
        gap, t_prev = max(gap, now - t_prev), now
        await ws.send(batch_text(samples[i : i + BATCH]))
    return gap, t_prev


def _first_clean(trial: Callable[[], Coroutine[Any, Any, T | None]]) -> T:
    """The first of up to 3 runs of ``trial`` in which this client did not stall its own
    stream (``trial`` returns None for such a run)."""
    for _ in range(3):
        result = asyncio.run(trial())
        if result is not None:
            return result
    raise AssertionError("this client paused >= 80 ms in each of 3 runs: too loaded")


@pytest.mark.timing
def test_a_blocked_server_loop_is_not_a_stall_of_the_robot(
    server: _Server, plan: dict[str, Any], samples: list[Sample]
) -> None:
    """The server's loop is blocked twice for 3x the stall timeout, 5 ms apart, while the robot
    drills on at 1 kHz: no stall STOP (its samples were waiting in the socket), every sample
    is answered, the run goes on."""
    start = _drilling_index(plan, samples)
    sent = start + 1400

    async def trial() -> tuple[list[dict[str, Any]], float, int] | None:
        async with _at_the_cortex(server, plan, samples, start) as (ws, answers):
            gap0, _ = await _real_time(ws, samples, start, 200)
            server.block(BLOCK_S, again_after_s=0.005)
            gap1, _ = await _real_time(ws, samples, start + 200, 1200)
            n_msgs = -(-start // 100) + 140
            wait_end = time.perf_counter() + 5
            while len([a for a in answers if not a.get("watchdog")]) < n_msgs:
                if time.perf_counter() > wait_end:
                    break
                await asyncio.sleep(0.005)
        if max(gap0, gap1) >= CLIENT_PAUSE_S:  # this client stalled its own stream
            print(f"this client paused {max(gap0, gap1) * 1e3:.0f} ms itself: run again")
            return None
        return (
            [a for a in answers if not a.get("watchdog") or a["n_samples"] < sent],
            max(gap0, gap1),
            n_msgs,
        )

    answers, gap, n_msgs = _first_clean(trial)
    late_s = server.app.state.manager.watchdog_late_s
    print(
        f"{len(answers)} answers; this client's longest send gap {gap * 1e3:.0f} ms; the "
        f"watchdog's longest oversleep {late_s * 1e3:.0f} ms"
    )
    waits = sorted(b["_received"] - a["_received"] for a, b in itertools.pairwise(answers))
    print(f"the longest waits between two answers: {[round(w * 1e3) for w in waits[-3:]]} ms")
    # a stall STOP after the last sample is the watchdog doing its job
    stalls = [a for a in answers if a.get("watchdog") and a["n_samples"] < sent]
    assert stalls == [], [(a["reason"], a["n_samples"]) for a in stalls]
    assert all("error" not in a for a in answers)
    assert len(answers) == n_msgs
    assert not answers[-1]["stop"]
    assert answers[-1]["state"] >= 2  # still drilling, past where the blocks were
    assert waits[-2] >= BLOCK_S * 0.9  # the loop was held up twice: answers waited


@pytest.mark.timing
def test_a_robot_that_goes_silent_is_stopped_even_while_the_loop_is_held_up(
    server: _Server, plan: dict[str, Any], samples: list[Sample]
) -> None:
    """The robot drills, then stops sending; 20 ms later the server's loop is blocked for
    150 ms (across the stall deadline). The stall STOP comes anyway, within the timeout + the
    block + 100 ms of the last sample (+ this client's own lateness)."""
    start = _drilling_index(plan, samples)
    block_s = 0.15

    async def trial() -> tuple[dict[str, Any], float, float] | None:
        async with _at_the_cortex(server, plan, samples, start) as (ws, answers):
            async with LatenessProbe() as probe:
                gap, t_last = await _real_time(ws, samples, start, 300)
                await asyncio.sleep(max(0.0, t_last + 0.02 - time.perf_counter()))
                server.block(block_s)
                deadline = time.perf_counter() + 3
                while not any(a.get("watchdog") for a in answers):
                    if time.perf_counter() > deadline:
                        break
                    await asyncio.sleep(0.001)
                t_stop = time.perf_counter()
        if gap >= CLIENT_PAUSE_S:
            print(f"this client paused {gap * 1e3:.0f} ms itself: run again")
            return None
        stops = [a for a in answers if a.get("watchdog")]
        assert stops, "no stall STOP within 3 s of the last sample"
        return stops[0], t_stop - t_last, probe.max_late_s

    stop, after_s, client_late_s = _first_clean(trial)
    print(
        f"stall STOP {after_s * 1e3:.0f} ms after the last sample (timeout {STALL_S * 1e3:.0f}"
        f" ms, the loop blocked {block_s * 1e3:.0f} ms); this client's lateness "
        f"{client_late_s * 1e3:.0f} ms"
    )
    assert stop["stop"]
    assert stop["reason"].startswith("stream stalled")
    assert after_s >= STALL_S
    assert after_s <= STALL_S + block_s + 0.1 + client_late_s


@pytest.mark.timing
def test_a_server_that_cannot_keep_up_stops_the_run_instead_of_recognizing_late(
    server: _Server, plan: dict[str, Any], samples: list[Sample], monkeypatch: pytest.MonkeyPatch
) -> None:
    """The server takes 15 ms over each of the robot's 10 ms messages (a server with more
    sessions than cores): the robot's messages wait longer and longer in the socket, every
    sample arrives and the stall watchdog cannot see it. Its samples reach the recognizer
    later and later; at 0.5 s (``max_lag_s``, the default) behind where they were when
    drilling began, the run is stopped, saying why, and the stop is stored."""
    manager = server.app.state.manager
    assert manager.limits.max_lag_s == 0.5
    start = _drilling_index(plan, samples)
    n = 1400
    check_order = manager.check_order
    slow = threading.Event()

    def slow_check_order(lr: Any, batch: Any) -> None:
        if slow.is_set():
            time.sleep(0.015)  # holds the loop, as too many sessions on two cores do
        check_order(lr, batch)

    monkeypatch.setattr(manager, "check_order", slow_check_order)

    async def trial() -> tuple[list[dict[str, Any]], float] | None:
        async with _at_the_cortex(server, plan, samples, start) as (ws, answers):
            slow.set()
            try:
                gap, _ = await _real_time(ws, samples, start, n)
                deadline = time.perf_counter() + 10
                while not any(a.get("lag") for a in answers) and time.perf_counter() < deadline:
                    await asyncio.sleep(0.005)
            finally:
                slow.clear()
        if gap >= CLIENT_PAUSE_S:
            print(f"this client paused {gap * 1e3:.0f} ms itself: run again")
            return None
        return answers, gap

    answers, _ = _first_clean(trial)
    lag_stops = [a for a in answers if a.get("lag")]
    assert lag_stops, "no STOP though the samples reached the recognizer ever later"
    stop = lag_stops[0]
    print(f"lag STOP at sample {stop['n_samples']}: {stop['reason']}")
    assert stop["stop"]
    assert stop["reason"].startswith("the samples arrive late")
    assert "limit 500 ms" in stop["reason"]
    assert not any(a.get("watchdog") for a in answers)  # not blamed on the robot
    # the lag grows 5 ms a message (15 ms handling, 10 ms apart): 0.5 s after ~100 messages
    # of drilling; the drilling began at `start` (the burst before it was at the cortex)
    n_at_stop = stop["n_samples"] - start
    assert 600 <= n_at_stop <= n, n_at_stop
    # every later answer says stop, and the run's record says why
    after = [a for a in answers if "error" not in a and a["n_samples"] > stop["n_samples"]]
    assert after
    assert all(a["stop"] for a in after)
    run_id = stop["run_id"]
    with httpx.Client(base_url=server.url(""), headers=AUTH, timeout=30) as http:
        wait_until(
            lambda: http.get(f"/api/runs/{run_id}").json().get("stop"), 10, "the stop stored"
        )
        run = http.get(f"/api/runs/{run_id}").json()
    assert run["reason"].startswith("the samples arrive late")
