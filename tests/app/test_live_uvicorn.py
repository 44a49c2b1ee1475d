"""The live websocket on a real uvicorn (a subprocess on 127.0.0.1) with the ``websockets`` client.

A phantom plan's simulated wrench stream (spec section 9: ``simulate_wrench`` over the plan's
simulation, rebuilt in this process exactly as the server has it) is sent at full rate, in
batches of 10 with a few messages in flight. The unbroken run is the reference: a run cut
halfway and resumed with ``?run_id=``, and runs resumed after the server was stopped or
killed and started again on the same data directory, give the very same answers, switch
positions and stored samples.
"""

from __future__ import annotations

import asyncio
import json
from collections.abc import Callable, Sequence
from typing import Any

import httpx
import pytest
from websockets.asyncio.client import ClientConnection, connect
from websockets.exceptions import ConnectionClosedError, InvalidStatus

from services.recognizer import Sample
from tests.app.uvicorn_server import (
    LiveServer,
    batch_text,
    plan_simulation,
    plan_stream,
    send_windowed,
)

PHANTOM = {"seed": 2, "lateral_mm": 5.0}
BATCH = 10
WINDOW = 8
"""Messages in flight: as fast as the server answers, without waiting for each answer."""


# --- client helpers ----------------------------------------------------------------------------


def _no_stall_stop(a: dict[str, Any]) -> None:
    assert not a.get("watchdog"), f"a stall stop while streaming at full rate: {a}"


async def _send_all(ws: ClientConnection, samples: Sequence[Sample]) -> list[dict[str, Any]]:
    """Stream ``samples`` in batches with ``WINDOW`` messages in flight; the answers in order."""
    return await send_windowed(ws, samples, batch=BATCH, window=WINDOW, check=_no_stall_stop)


def stream(url: str, samples: Sequence[Sample]) -> list[dict[str, Any]]:
    async def run() -> list[dict[str, Any]]:
        async with connect(url, compression=None, max_queue=None) as ws:
            return await _send_all(ws, samples)

    return asyncio.run(run())


def without_run(answers: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """Answers without what differs between runs and timings (run id, storage progress)."""
    return [{k: v for k, v in a.items() if k not in ("run_id", "stored_through")} for a in answers]


def states_seen(answers: list[dict[str, Any]]) -> list[int]:
    seen: list[int] = []
    for a in answers:
        if not seen or seen[-1] != a["state"]:
            seen.append(a["state"])
    return seen


# --- fixtures ----------------------------------------------------------------------------------


# server, http, make_live_plan: tests/app/conftest.py


@pytest.fixture(scope="module")
def plan(make_live_plan: Callable[..., dict[str, Any]]) -> dict[str, Any]:
    # a loaded test machine must not stall a run that is compared sample by sample
    return make_live_plan(PHANTOM, stall_timeout_s=5.0)


@pytest.fixture(scope="module")
def samples(plan: dict[str, Any]) -> list[Sample]:
    result = plan_simulation(PHANTOM, plan)
    summary = plan["simulation_summary"]
    # the same simulation as the server's: the same boundaries and predicted switches
    assert result.boundaries.as_dict() == summary["boundaries_mm"]
    assert result.predicted_switch_mm == summary["predicted_switch_mm"]
    return plan_stream(result, plan)


@pytest.fixture(scope="module")
def unbroken(server: LiveServer, plan: dict[str, Any], samples: list[Sample]) -> list[dict]:
    """The whole stream on one connection: the reference run."""
    return stream(server.ws_url(f"/api/plans/{plan['id']}/live"), samples)


def stored_run(server: LiveServer, http: httpx.Client, run_id: str) -> dict[str, Any]:
    r = http.get(server.url(f"/api/runs/{run_id}"), params={"wrench": "true"})
    assert r.status_code == 200, r.text
    return r.json()


def assert_stored_exactly(run: dict[str, Any], samples: Sequence[Sample]) -> None:
    assert run["n_samples"] == len(samples)
    stored = run["samples"]
    assert stored["t_s"] == [s.t_s for s in samples]
    assert stored["depth_mm"] == [s.depth_mm for s in samples]
    assert stored["wrench"] == [list(s.wrench) for s in samples]


# --- tests -------------------------------------------------------------------------------------


def test_a_full_rate_run_reaches_every_state_and_stop(server, http, plan, samples, unbroken):
    assert len(unbroken) == -(-len(samples) // BATCH)  # one answer per message
    assert {a["run_id"] for a in unbroken} == {unbroken[0]["run_id"]}
    assert states_seen(unbroken) == [1, 2, 3, 4, 5]
    first_stop = next(k for k, a in enumerate(unbroken) if a["stop"])
    assert unbroken[first_stop]["state"] == plan["recognition"]["stop_at"] == 4
    assert unbroken[first_stop]["reason"] == "reached cortical 2 (stop_at=4)"
    assert all(a["stop"] for a in unbroken[first_stop:])
    predicted = plan["simulation_summary"]["predicted_switch_mm"]
    recognized = unbroken[-1]["switch_positions"]
    for name, p in predicted.items():
        assert abs(recognized[name] - p) < 0.3, (name, recognized[name], p)
    run = stored_run(server, http, unbroken[0]["run_id"])
    assert_stored_exactly(run, samples)
    assert run["switch_positions"] == recognized
    assert [t["state"] for t in run["transitions"] if t["kind"] == "state"] == [2, 3, 4, 5]


def test_a_disconnect_halfway_and_resume_change_nothing(server, http, plan, samples, unbroken):
    url = server.ws_url(f"/api/plans/{plan['id']}/live")
    split = len(samples) // 2 // BATCH * BATCH
    first = stream(url, samples[:split])
    run_id = first[0]["run_id"]
    rest = stream(server.ws_url(f"/api/plans/{plan['id']}/live", run_id=run_id), samples[split:])
    assert {a["run_id"] for a in rest} == {run_id}
    assert without_run(first + rest) == without_run(unbroken)
    assert rest[-1]["switch_positions"] == unbroken[-1]["switch_positions"]
    assert_stored_exactly(stored_run(server, http, run_id), samples)


@pytest.mark.parametrize("how", ["stopped", "killed"])
def test_a_server_restart_resumes_the_run_from_the_database(
    server, http, plan, samples, unbroken, how
):
    url = server.ws_url(f"/api/plans/{plan['id']}/live")
    predicted = plan["simulation_summary"]["predicted_switch_mm"]
    mid_cortex = (predicted["P_s2"] + predicted["P_s3"]) / 2
    split = next(i for i, s in enumerate(samples) if (s.depth_mm or 0.0) > mid_cortex)
    split = split // BATCH * BATCH
    first = stream(url, samples[:split])
    run_id = first[0]["run_id"]
    assert first[-1]["state"] == 2
    acked = first[-1]["stored_through"] + 1  # answers go first; storage is acked apart
    server.stop(kill=how == "killed")  # killed: what was acknowledged stored is (WAL)
    server.start()
    r = http.get(server.url(f"/api/runs/{run_id}"), params={"samples": "false"})
    n = r.json()["n_samples"]
    if how == "stopped":  # a graceful stop commits everything recognized
        assert n == split
    assert acked <= n <= split
    assert n % BATCH == 0  # whole messages
    # the robot goes on from the highest stored sample + 1
    resumed = server.ws_url(f"/api/plans/{plan['id']}/live", run_id=run_id)
    rest = stream(resumed, samples[n:])
    assert without_run(first[: n // BATCH] + rest) == without_run(unbroken)
    run = stored_run(server, http, run_id)
    assert_stored_exactly(run, samples)
    assert run["switch_positions"] == unbroken[-1]["switch_positions"]


def test_refusals_reach_a_real_client_with_their_reason(server, plan, samples):
    async def close_of(url: str) -> ConnectionClosedError:
        async with connect(url) as ws:
            with pytest.raises(ConnectionClosedError) as info:
                await ws.recv()
        return info.value

    async def run() -> None:
        gone = await close_of(server.ws_url("/api/plans/no-such-plan/live"))
        assert gone.rcvd is not None
        assert gone.rcvd.code == 4404
        assert "no-such-plan" in gone.rcvd.reason
        url = server.ws_url(f"/api/plans/{plan['id']}/live")
        async with connect(url) as ws:
            await ws.send(batch_text(samples[:5]))
            run_id = json.loads(await ws.recv())["run_id"]
            taken = await close_of(server.ws_url(f"/api/plans/{plan['id']}/live", run_id=run_id))
            assert taken.rcvd is not None
            assert taken.rcvd.code == 4409
            assert "already streaming" in taken.rcvd.reason
        with pytest.raises(InvalidStatus) as bad:  # a bad token: the handshake is refused
            async with connect(url.replace("token=", "token=x")):
                pass
        assert bad.value.response.status_code == 403

    asyncio.run(run())
