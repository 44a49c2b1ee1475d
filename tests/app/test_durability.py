"""Durability: kill -9 the server in the middle of a 1 kHz run; every acknowledged sample survives.

A client streams a phantom plan's wrench stream (spec section 9) into a real uvicorn at 1 kHz
in real time, 10 samples a message, without waiting for answers (as a robot does), and notes
the highest ``stored_through`` the server acknowledged (answers go out on recognition;
``stored_through`` is the last sample number committed). In cortex 1 the server is killed with
SIGKILL (no shutdown, the writer thread dies mid-flight), then started again on the same data
directory. The stored run must hold every acknowledged sample, exactly as sent and in order
(only whole unacknowledged messages may be missing, none may be half stored); the run then
resumes with ``?run_id=`` from where the database says and goes on to the plan's STOP with
the same switch positions and stored samples as an unbroken run.
"""

from __future__ import annotations

import asyncio
import json
import threading
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import httpx
import pytest
from websockets.asyncio.client import ClientConnection, connect
from websockets.exceptions import ConnectionClosed

from services.recognizer import Sample
from tests.app.uvicorn_server import (
    LiveServer,
    batch_text,
    plan_simulation,
    plan_stream,
    send_windowed,
)

PHANTOM = {"seed": 4, "lateral_mm": 5.0}
BATCH = 10
RATE_HZ = 1000.0


def _ws(url: str) -> Any:
    return connect(url, compression=None, max_queue=None)


async def _send_fast(ws: ClientConnection, samples: Sequence[Sample]) -> list[dict[str, Any]]:
    """As fast as the server answers, 8 messages in flight; the answers in order."""
    return await send_windowed(ws, samples, batch=BATCH, window=8, timeout_s=120)


# server, http, make_live_plan: tests/app/conftest.py


@pytest.fixture(scope="module")
def plan(make_live_plan: Callable[..., dict[str, Any]]) -> dict[str, Any]:
    # 1 s: the restart is a gap the run must survive; a loaded machine must not stall it later
    return make_live_plan(PHANTOM, stall_timeout_s=1.0)


@pytest.fixture(scope="module")
def samples(plan: dict[str, Any]) -> list[Sample]:
    return plan_stream(plan_simulation(PHANTOM, plan), plan)


def _stored(server: LiveServer, http: httpx.Client, run_id: str) -> dict[str, Any]:
    r = http.get(server.url(f"/api/runs/{run_id}"), params={"wrench": "true"})
    assert r.status_code == 200, r.text
    return r.json()


def _assert_prefix(run: dict[str, Any], samples: Sequence[Sample]) -> None:
    n = run["n_samples"]
    stored = run["samples"]
    assert len(stored["t_s"]) == n
    assert stored["t_s"] == [s.t_s for s in samples[:n]]
    assert stored["wrench"] == [list(s.wrench) for s in samples[:n]]


@pytest.mark.timing  # a 1 kHz real-time stream killed in cortex 1 (1 s stall timeout)
def test_kill_9_mid_run_keeps_every_acknowledged_sample_and_the_run_resumes(
    server: LiveServer, http: httpx.Client, plan: dict[str, Any], samples: list[Sample]
) -> None:
    predicted = plan["simulation_summary"]["predicted_switch_mm"]
    # real time from 0.3 mm before the cortex; the kill comes 1.5 s later, in cortex 1
    start = next(i for i, s in enumerate(samples) if (s.depth_mm or 0) > predicted["P_s2"] - 0.3)
    start = start // BATCH * BATCH
    kill_after_s = 1.5

    async def unbroken() -> list[dict[str, Any]]:
        async with _ws(server.ws_url(f"/api/plans/{plan['id']}/live")) as ws:
            return await _send_fast(ws, samples)

    reference = asyncio.run(unbroken())
    assert reference[-1]["stop"]

    killed = threading.Event()

    def kill() -> None:
        server.stop(kill=True)
        killed.set()

    async def until_killed() -> tuple[str, int, int, int]:
        """Stream in real time until the server dies: (run id, acked, sent, answers)."""
        ws = await _ws(server.ws_url(f"/api/plans/{plan['id']}/live"))
        first = await _send_fast(ws, samples[:start])
        run_id = first[0]["run_id"]
        acked = first[-1]["stored_through"] + 1  # answers go first; storage is acked apart
        sent = start
        n_answers = 0

        async def reader() -> None:
            nonlocal acked, n_answers
            try:
                while True:
                    a = json.loads(await ws.recv())
                    assert "error" not in a, a
                    assert a["stored_through"] + 1 >= acked  # never goes back
                    assert a["stored_through"] < a["n_samples"]
                    acked = a["stored_through"] + 1
                    n_answers += 1
            except ConnectionClosed:
                pass

        reading = asyncio.create_task(reader())
        t0 = time.perf_counter()
        timer = threading.Timer(kill_after_s, kill)
        timer.start()
        try:
            for i in range(start, len(samples), BATCH):
                due = t0 + (i - start) / RATE_HZ
                await asyncio.sleep(max(0.0, due - time.perf_counter()))
                if killed.is_set():
                    break
                try:
                    await ws.send(batch_text(samples[i : i + BATCH]))
                except ConnectionClosed:
                    break
                sent = i + BATCH
            await asyncio.wait_for(reading, 10)
        finally:
            timer.cancel()
            ws.transport.abort()
        return run_id, acked, sent, n_answers

    run_id, acked, sent, n_answers = asyncio.run(until_killed())
    # the client sees the connection drop before the killing thread has reaped the process
    assert killed.wait(timeout=30), "the server was not killed while the run was streaming"
    assert server.proc is None
    t0 = time.perf_counter()
    server.start()
    restart_s = time.perf_counter() - t0
    run = _stored(server, http, run_id)
    stored = run["n_samples"]
    print(
        f"killed after {sent - start} real-time samples ({n_answers} answers): acknowledged "
        f"{acked}, sent {sent}, stored {stored}; restart {restart_s:.1f} s"
    )
    assert acked > start + 500  # the kill came mid-stream, well after the real-time start
    assert acked <= stored <= sent  # every acknowledged sample, nothing never sent
    assert (stored - start) % BATCH == 0  # whole messages: none half stored
    _assert_prefix(run, samples)
    assert run["state"] == 2  # killed in cortex 1

    async def resume() -> list[dict[str, Any]]:
        url = server.ws_url(f"/api/plans/{plan['id']}/live", run_id=run_id)
        async with _ws(url) as ws:
            return await _send_fast(ws, samples[stored:])

    rest = asyncio.run(resume())
    assert {a["run_id"] for a in rest} == {run_id}
    assert all("error" not in a for a in rest)
    assert rest[-1]["n_samples"] == len(samples)
    assert rest[-1]["stop"]
    assert rest[-1]["reason"] == reference[-1]["reason"]
    assert rest[-1]["switch_positions"] == reference[-1]["switch_positions"]
    final = _stored(server, http, run_id)
    assert final["n_samples"] == len(samples)
    _assert_prefix(final, samples)
    ref_run = _stored(server, http, reference[0]["run_id"])
    assert final["switch_positions"] == ref_run["switch_positions"]
    assert final["samples"]["state"] == ref_run["samples"]["state"]
    assert final["samples"]["thrust_N"] == ref_run["samples"]["thrust_N"]
    assert [(t["kind"], t["state"], t["depth_mm"]) for t in final["transitions"]] == [
        (t["kind"], t["state"], t["depth_mm"]) for t in ref_run["transitions"]
    ]


def test_the_data_directory_holds_no_debris_after_the_kill(server: LiveServer) -> None:
    tmp = Path(server.data_dir) / "tmp"
    assert not tmp.exists() or list(tmp.iterdir()) == []
