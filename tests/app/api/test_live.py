"""The live websocket (spec section 10) through the TestClient: answers, errors, resume, stops,
the stall watchdog, watchers, the stored run and demo drilling.

The stream is the wrench simulator over the plan's own simulation (seed 0, true material =
plan material), so the recognized switch positions land near the predicted ones.
"""

from __future__ import annotations

import json
import math
import time
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from typing import Any

import anyio
import pytest
from fastapi.testclient import TestClient
from starlette.testclient import WebSocketTestSession
from starlette.websockets import WebSocketDisconnect

from app import schemas
from app.live import MAX_BATCH, MAX_IDLE_RUNS
from app.main import create_app
from services.recognizer import SWITCH_NAMES, Sample
from tests.app.conftest import AUTH, TOKEN, make_settings
from tests.app.uvicorn_server import batch_text, plan_stream, sample_json

SPEC_FIELDS = {"t", "state", "state_name", "thrust_N", "switch_positions", "stop", "reason"}
SURGEONS_MM = 0.5
"""The surgeons' tolerance (spec section 8)."""
PAPER_MM = 0.3
"""The paper's bar (spec section 8)."""


# --- helpers ---------------------------------------------------------------------------------


@contextmanager
def live(client: TestClient, plan_id: str, **query: str) -> Iterator[WebSocketTestSession]:
    q = "&".join(f"{k}={v}" for k, v in {"token": TOKEN, **query}.items())
    with client.websocket_connect(f"/api/plans/{plan_id}/live?{q}") as ws:
        yield ws


def receive(ws: WebSocketTestSession, timeout_s: float = 10.0) -> dict[str, Any]:
    """The next message, failing (not hanging) when none comes in ``timeout_s``."""

    async def get() -> Any:
        with anyio.fail_after(timeout_s):
            return await ws._send_rx.receive()  # the TestClient's queue has no timeout itself

    message = ws.portal.call(get)
    ws._raise_on_close(message)
    return json.loads(message["text"])


def stream(
    ws: WebSocketTestSession, samples: Sequence[Sample], *, batch: int, window: int = 1
) -> list[dict[str, Any]]:
    """Send ``samples`` in messages of ``batch``, at most ``window`` of them unanswered."""
    answers: list[dict[str, Any]] = []
    n_sent = 0

    def take() -> None:
        a = receive(ws)
        assert not a.get("watchdog"), f"a stall stop while streaming: {a}"
        answers.append(a)

    for i in range(0, len(samples), batch):
        ws.send_text(batch_text(samples[i : i + batch]))
        n_sent += 1
        if n_sent - len(answers) >= window:
            take()
    while len(answers) < n_sent:
        take()
    return answers


def closed_with(ws_cm: Any) -> WebSocketDisconnect:
    """The close a refused connection gets (at the handshake or as its first message)."""
    with pytest.raises(WebSocketDisconnect) as info, ws_cm as ws:
        receive(ws)
    return info.value


def index_past(samples: Sequence[Sample], depth_mm: float) -> int:
    """Index of the first sample deeper than ``depth_mm``."""
    return next(i for i, s in enumerate(samples) if (s.depth_mm or -math.inf) > depth_mm)


def without_run(answer: dict[str, Any]) -> dict[str, Any]:
    """The answer without what differs between runs and timings (its run, storage progress)."""
    return {k: v for k, v in answer.items() if k not in ("run_id", "stored_through")}


def make_plan(client: TestClient, scan: dict[str, Any], **recognition: Any) -> dict[str, Any]:
    path = scan["ground_truth"]["default_path"]
    body = {"scan_id": scan["id"], "entry_mm": path["entry_mm"], "target_mm": path["target_mm"]}
    r = client.post("/api/plans", json=body | {"recognition": recognition})
    assert r.status_code == 201, r.text
    return r.json()


def get_run(client: TestClient, run_id: str, **query: Any) -> dict[str, Any]:
    r = client.get(f"/api/runs/{run_id}", params=query)
    assert r.status_code == 200, r.text
    return r.json()


# --- fixtures --------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def plan(client: TestClient, phantom_scan: dict[str, Any]) -> dict[str, Any]:
    """The default plan, but a stall only after 2 s: a busy test machine must not stop runs
    that are compared sample by sample (the watchdog's own tests use ``stall_plan``)."""
    return make_plan(client, phantom_scan, stall_timeout_s=2.0)


STALL_S = 0.5
"""The watchdog tests' stall timeout: 5x the default 0.1 s, so that a loaded 2-core machine
pausing the test client while it streams does not fake a stall (the timing itself is measured
on a real uvicorn in tests/app/test_stream_faults.py, marked slow and timing)."""


@pytest.fixture(scope="module")
def stall_plan(client: TestClient, phantom_scan: dict[str, Any]) -> dict[str, Any]:
    """The default plan with a stall timeout of STALL_S."""
    p = make_plan(client, phantom_scan, stall_timeout_s=STALL_S)
    assert p["recognition"]["stall_timeout_s"] == STALL_S
    return p


@pytest.fixture(scope="module")
def samples(client: TestClient, plan: dict[str, Any]) -> list[Sample]:
    """The whole wrench stream of the plan (25 001 samples at 1 kHz, -1 .. 11.5 mm)."""
    state = client.app.state  # type: ignore[attr-defined]
    row = state.store.plan(plan["id"])
    params = schemas.PlanParams.model_validate(row.params)
    result = state.sims.get(state.store.index(row.scan_id), row.scan_id, params)
    return plan_stream(result, plan)


@pytest.fixture(scope="module")
def into_cortex(samples: list[Sample], plan: dict[str, Any]) -> int:
    """Number of samples that take the run well into state 2 (cortical 1)."""
    p_s2 = plan["simulation_summary"]["predicted_switch_mm"]["P_s2"]
    return index_past(samples, p_s2) + 300  # past the 0.1 s debounce


@pytest.fixture(scope="module")
def reference(client: TestClient, plan: dict[str, Any], samples: list[Sample]) -> dict[str, Any]:
    """The whole stream in one connection, batches of 100: the run every other is compared to."""
    with live(client, plan["id"]) as ws:
        answers = stream(ws, samples, batch=100)
    return {"run_id": answers[0]["run_id"], "answers": answers}


# --- answers ---------------------------------------------------------------------------------


def test_single_samples_get_one_answer_each(client, plan, samples):
    with live(client, plan["id"]) as ws:
        answers = stream(ws, samples[:300], batch=1)
    assert len(answers) == 300
    run_ids = {a["run_id"] for a in answers}
    assert len(run_ids) == 1
    for i, (a, s) in enumerate(zip(answers, samples, strict=False)):
        assert SPEC_FIELDS | {"run_id"} <= a.keys()
        assert a["t"] == s.t_s
        assert a["n_accepted"] == 1
        assert a["n_samples"] == i + 1
        assert a["state"] == 1
        assert a["state_name"] == "non-contact"
        assert set(a["switch_positions"]) == set(SWITCH_NAMES)
        assert a["stop"] is False
        assert a["reason"] is None
        assert math.isfinite(a["thrust_N"])
    # the tare (0.2 s) takes the 1.3 N sensor bias away: the thrust in air is ~0
    assert abs(answers[-1]["thrust_N"]) < 0.1


def test_batches_get_one_answer_each_and_the_same_state(client, plan, samples):
    part = samples[:2500]  # the tare, then the filter at work
    with live(client, plan["id"]) as ws:
        singles = stream(ws, part, batch=1, window=200)  # pipelined
    with live(client, plan["id"]) as ws:
        batched = stream(ws, part, batch=37)
    assert len(singles) == len(part)
    assert len(batched) == math.ceil(len(part) / 37)
    assert [a["n_accepted"] for a in batched[:-1]] == [37] * (len(batched) - 1)
    assert batched[-1]["n_samples"] == len(part)
    for k, a in enumerate(batched):  # each answer is the state after its last sample
        last = min((k + 1) * 37, len(part)) - 1
        assert a["t"] == part[last].t_s
        assert without_run(a) | {"n_accepted": 1} == without_run(singles[last])
    one = get_run(client, singles[0]["run_id"])["samples"]
    many = get_run(client, batched[0]["run_id"])["samples"]
    assert one == many  # every sample recognized, not only each message's last
    assert len(set(one["thrust_N"])) > 2000


def test_a_binary_frame_of_json_is_a_message(client, plan, samples):
    with live(client, plan["id"]) as ws:
        ws.send_bytes(json.dumps({"samples": [sample_json(s) for s in samples[:5]]}).encode())
        a = receive(ws)
    assert a["n_accepted"] == 5
    assert a["t"] == samples[4].t_s


# --- malformed messages change nothing -------------------------------------------------------


def _good(t: float) -> dict[str, Any]:
    return {"t": t, "depth_mm": 1.0, "wrench": [0.0, 0.0, 1.0, 0.0, 0.0, 0.0]}


BAD_MESSAGES = {
    "missing wrench": (lambda t: json.dumps({"t": t, "depth_mm": 1.0}), "'wrench'"),
    "missing t": (lambda t: json.dumps({"depth_mm": 1.0, "wrench": [0] * 6}), "'t'"),
    "NaN force": (lambda t: f'{{"t": {t}, "wrench": [NaN, 0, 0, 0, 0, 0]}}', "finite"),
    "infinite depth": (
        lambda t: f'{{"t": {t}, "depth_mm": 1e400, "wrench": [0,0,0,0,0,0]}}',
        "finite",
    ),
    "NaN time": (lambda t: '{"t": NaN, "wrench": [0, 0, 0, 0, 0, 0]}', "finite"),
    "five wrench values": (lambda t: json.dumps({"t": t, "wrench": [0.0] * 5}), "six numbers"),
    "seven wrench values": (lambda t: json.dumps({"t": t, "wrench": [0.0] * 7}), "six numbers"),
    "wrench a string": (lambda t: json.dumps({"t": t, "wrench": "000000"}), "six numbers"),
    "time a string": (lambda t: json.dumps({"t": str(t), "wrench": [0] * 6}), "number"),
    "time a boolean": (lambda t: json.dumps({"t": True, "wrench": [0] * 6}), "number"),
    "time too large for a float": (
        lambda t: '{"t": 1' + "0" * 400 + ', "wrench": [0, 0, 0, 0, 0, 0]}',
        "out of range",
    ),
    "absurd force": (lambda t: json.dumps({"t": t, "wrench": [1e300, 0, 0, 0, 0, 0]}), "outside"),
    "time going backwards": (lambda t: json.dumps(_good(t - 0.5)), "time must increase"),
    "time repeated": (lambda t: json.dumps(_good(t)), "time must increase"),
    "bad sample inside a batch": (
        lambda t: json.dumps(
            {"samples": [_good(t + 0.0001), _good(t + 0.0002), {"t": t + 0.0003, "wrench": []}]}
        ),
        "sample 2",
    ),
    "batch going backwards": (
        lambda t: json.dumps({"samples": [_good(t + 0.0002), _good(t + 0.0001)]}),
        "sample 1",
    ),
    "not JSON": (lambda t: "{t: 1", "not JSON"),
    "a JSON list": (lambda t: "[1, 2, 3]", "JSON object"),
    "a JSON number": (lambda t: "42", "JSON object"),
    "null": (lambda t: "null", "JSON object"),
    "samples not a list": (lambda t: '{"samples": {"t": 1}}', "non-empty list"),
    "empty batch": (lambda t: '{"samples": []}', "non-empty list"),
    "sample not an object": (lambda t: '{"samples": [[1, 2, 3]]}', "must be an object"),
    "over-large batch": (
        lambda t: json.dumps(
            {"samples": [_good(t + 1e-6 * (i + 1)) for i in range(MAX_BATCH + 1)]}
        ),
        f"at most {MAX_BATCH}",
    ),
    "deeply nested": (lambda t: "[" * 100_000 + "]" * 100_000, "JSON"),
}


@pytest.fixture(scope="module")
def clean(client, plan, samples, into_cortex):
    """The first samples into cortex 1 with no bad message: answers and stored samples."""
    good = samples[: into_cortex + 200]
    with live(client, plan["id"]) as ws:
        answers = stream(ws, good, batch=100)
    stored = get_run(client, answers[0]["run_id"], wrench=True)["samples"]
    return {"samples": good, "answers": answers, "stored": stored}


@pytest.mark.parametrize("case", list(BAD_MESSAGES), ids=list(BAD_MESSAGES))
def test_a_malformed_message_is_answered_and_changes_nothing(client, plan, clean, case):
    make, expected = BAD_MESSAGES[case]
    good = clean["samples"]
    split = (len(good) - 200) // 100 * 100  # in state 2, debounce under way; a batch boundary
    with live(client, plan["id"]) as ws:
        before = stream(ws, good[:split], batch=100)
        # good[split - 1] was the last accepted; the bad message is built around its time
        ws.send_text(make(good[split - 1].t_s))
        err = receive(ws)
        after = stream(ws, good[split:], batch=100)
    assert "error" in err, err
    assert expected in err["error"], err["error"]
    assert err["run_id"] == before[-1]["run_id"]
    assert err["state"] == before[-1]["state"] == 2
    assert err["stop"] is False
    assert [without_run(a) for a in before + after] == [without_run(a) for a in clean["answers"]]
    stored = get_run(client, err["run_id"], wrench=True)["samples"]
    assert stored == clean["stored"]
    assert stored["t_s"] == [s.t_s for s in good]


def test_a_binary_frame_not_utf8_is_refused(client, plan, samples):
    with live(client, plan["id"]) as ws:
        ws.send_bytes(b"\xff\xfe{}")
        err = receive(ws)
        ok = stream(ws, samples[:3], batch=3)
    assert "UTF-8" in err["error"]
    assert ok[0]["n_samples"] == 3


# --- access and resume -------------------------------------------------------------------------


@pytest.mark.parametrize("query", ["", "?token=", "?token=wrong", f"?token={TOKEN}x"])
@pytest.mark.parametrize("endpoint", ["live", "watch"])
def test_a_bad_or_missing_token_is_refused(client, plan, query, endpoint):
    exc = closed_with(client.websocket_connect(f"/api/plans/{plan['id']}/{endpoint}{query}"))
    assert exc.code == 1008
    assert "token" in exc.reason


def test_an_unknown_plan_or_run_is_refused(client, plan, reference):
    exc = closed_with(live(client, "no-such-plan"))
    assert exc.code == 4404
    assert "no-such-plan" in exc.reason
    exc = closed_with(live(client, plan["id"], run_id="no-such-run"))
    assert exc.code == 4404
    assert "no-such-run" in exc.reason
    exc = closed_with(client.websocket_connect(f"/api/runs/no-such-run/watch?token={TOKEN}"))
    assert exc.code == 4404


def test_resume_continues_with_the_same_recognizer_state(client, plan, samples, reference):
    p_s3 = plan["simulation_summary"]["predicted_switch_mm"]["P_s3"]
    split = index_past(samples, p_s3 + 0.3) // 100 * 100  # in the cancellous layer
    with live(client, plan["id"]) as ws:
        first = stream(ws, samples[:split], batch=100)
    run_id = first[0]["run_id"]
    assert first[-1]["state"] == 3
    with live(client, plan["id"], run_id=run_id) as ws:
        rest = stream(ws, samples[split:], batch=100)
    assert {a["run_id"] for a in rest} == {run_id}
    assert [without_run(a) for a in first + rest] == [without_run(a) for a in reference["answers"]]


def test_resume_after_a_restart_replays_the_stored_samples(
    client, plan, samples, reference, data_dir
):
    p_s4 = plan["simulation_summary"]["predicted_switch_mm"]["P_s4"]
    split = index_past(samples, p_s4 - 0.2) // 100 * 100  # cancellous, cortex 2 about to start
    with live(client, plan["id"]) as ws:
        first = stream(ws, samples[:split], batch=100)
    run_id = first[0]["run_id"]
    # a second app on the same data directory has nothing in memory: it replays the database
    with TestClient(create_app(make_settings(data_dir))) as restarted:
        restarted.headers.update(AUTH)
        with live(restarted, plan["id"], run_id=run_id) as ws:
            rest = stream(ws, samples[split:], batch=100)
        run = get_run(restarted, run_id, samples=False)
    assert [without_run(a) for a in first + rest] == [without_run(a) for a in reference["answers"]]
    assert run["n_samples"] == len(samples)
    assert run["switch_positions"] == reference["answers"][-1]["switch_positions"]


def test_a_run_of_another_plan_is_refused(client, phantom_scan, plan, reference):
    other = make_plan(client, phantom_scan)
    exc = closed_with(live(client, other["id"], run_id=reference["run_id"]))
    assert exc.code == 4409
    assert "belongs to plan" in exc.reason


def test_two_resumes_at_once_after_a_restart_one_wins(plan, reference, data_dir):
    """open_run runs in worker threads; a run replayed from the database is taken once."""
    import threading

    from app.store import Conflict

    with TestClient(create_app(make_settings(data_dir))) as restarted:
        manager = restarted.app.state.manager  # type: ignore[attr-defined]
        barrier = threading.Barrier(2)
        outcomes: list[str] = []

        def resume() -> None:
            barrier.wait()
            try:
                manager.open_run(plan["id"], run_id=reference["run_id"])
                outcomes.append("taken")
            except Conflict as exc:
                outcomes.append(str(exc))

        threads = [threading.Thread(target=resume) for _ in range(2)]
        for t in threads:
            t.start()
        for t in threads:
            t.join(timeout=30)
        manager.release(manager.runs[reference["run_id"]])
    assert sorted(outcomes)[-1] == "taken"
    assert "already streaming" in sorted(outcomes)[0]


def test_a_second_connection_to_a_streaming_run_is_refused(client, plan, samples):
    with live(client, plan["id"]) as ws:
        a = stream(ws, samples[:10], batch=10)[0]
        exc = closed_with(live(client, plan["id"], run_id=a["run_id"]))
        assert exc.code == 4409
        assert "already streaming" in exc.reason
        b = stream(ws, samples[10:20], batch=10)[0]  # the first connection goes on
    assert b["n_samples"] == 20
    assert b["run_id"] == a["run_id"]


# --- stops -----------------------------------------------------------------------------------


def test_stop_arrives_at_the_planned_layer_and_stays(reference, plan):
    answers = reference["answers"]
    first = next(k for k, a in enumerate(answers) if a["stop"])
    assert answers[first]["state"] == plan["recognition"]["stop_at"] == 4
    assert answers[first - 1]["state"] == 3
    assert answers[first]["reason"] == "reached cortical 2 (stop_at=4)"
    assert all(a["stop"] and a["reason"] == answers[first]["reason"] for a in answers[first:])
    assert answers[-1]["state"] == 5  # recognition goes on after the STOP
    predicted = plan["simulation_summary"]["predicted_switch_mm"]
    assert abs(answers[first]["switch_positions"]["P_s4"] - predicted["P_s4"]) < PAPER_MM


def test_stop_at_cancellous(client, phantom_scan, samples):
    plan3 = make_plan(client, phantom_scan, stop_at=3)
    with live(client, plan3["id"]) as ws:
        answers = stream(ws, samples[:9000], batch=10)
    first = next(k for k, a in enumerate(answers) if a["stop"])
    assert answers[first]["state"] == 3
    assert "stop_at=3" in answers[first]["reason"]
    assert all(a["stop"] for a in answers[first:])


@pytest.mark.timing  # the real clock: the watchdog must fire within 5 s of a 0.5 s silence
def test_the_stall_watchdog_stops_a_silent_drilling_run(client, stall_plan, samples, into_cortex):
    with live(client, stall_plan["id"]) as ws:
        answers = stream(ws, samples[:into_cortex], batch=100)
        assert answers[-1]["state"] == 2
        assert not answers[-1]["stop"]
        time.sleep(STALL_S + 0.2)  # the real clock: watchdog period 0.01 s
        stop = receive(ws, timeout_s=5.0)
        assert stop["stop"] is True
        assert stop.get("watchdog") is True
        assert "stalled" in stop["reason"]
        assert stop["state"] == 2
        later = stream(ws, samples[into_cortex : into_cortex + 10], batch=10)[0]
    assert later["stop"] is True
    assert later["reason"] == stop["reason"]
    run = get_run(client, stop["run_id"], samples=False)
    assert run["stop"] is True
    assert [t["reason"] for t in run["transitions"] if t["kind"] == "stop"] == [stop["reason"]]


@pytest.mark.timing  # silent 0.75 s on the real clock: no STOP, since the tip is in air
def test_no_stall_stop_in_air(client, stall_plan, samples):
    with live(client, stall_plan["id"]) as ws:
        stream(ws, samples[:500], batch=100)
        time.sleep(STALL_S + 0.25)  # silent longer than the timeout, but not drilling
        a = stream(ws, samples[500:510], batch=10)[0]  # the next message is its answer
    assert a["state"] == 1
    assert a["stop"] is False
    assert "watchdog" not in a


# --- watchers --------------------------------------------------------------------------------


@pytest.mark.timing  # the watch rate over 1 s of real time, within a factor 0.5-1.3
def test_watchers_get_a_hello_then_the_state_at_the_watch_rate(client, phantom_scan, samples):
    watched = make_plan(client, phantom_scan)
    watch_hz = client.app.state.settings.watch_hz
    per_tick, period_s, ticks = 60, 0.01, 100  # 6 kHz of samples for 1 s of real time
    with client.websocket_connect(f"/api/plans/{watched['id']}/watch?token={TOKEN}") as pw:
        hello = receive(pw)
        assert hello == {"type": "hello", "run": None, "history": []}
        with live(client, watched["id"]) as ws:
            first = stream(ws, samples[:per_tick], batch=per_tick)[0]
            run_id = first["run_id"]
            rw = client.websocket_connect(f"/api/runs/{run_id}/watch?token={TOKEN}")
            with rw as run_watch:
                run_hello = receive(run_watch)
                t0 = time.monotonic()
                for k in range(1, ticks):
                    stream(ws, samples[k * per_tick : (k + 1) * per_tick], batch=per_tick)
                    time.sleep(max(0.0, t0 + k * period_s - time.monotonic()))
                elapsed = time.monotonic() - t0
                last = None
                while last is None or last["n_samples"] < ticks * per_tick:
                    last = receive(run_watch)
        n_sent = ticks * per_tick
        plan_msgs: list[dict[str, Any]] = []
        while not plan_msgs or plan_msgs[-1]["connected"]:  # the release is broadcast too
            plan_msgs.append(receive(pw))
    assert run_hello["type"] == "hello"
    assert run_hello["run"]["run_id"] == run_id
    assert run_hello["run"]["trace"] == []
    during = [m for m in plan_msgs if m["connected"]]
    rate = len(during) / elapsed
    assert 0.5 * watch_hz <= rate <= 1.3 * watch_hz, (rate, watch_hz)
    for m in plan_msgs:
        assert m["type"] == "state"
        assert m["run_id"] == run_id
        assert m["plan_id"] == watched["id"]
        assert len(m["trace"]) <= 41
        assert {"state", "state_name", "switch_positions", "stop", "reason"} <= m.keys()
    trace = [p for m in plan_msgs for p in m["trace"]]
    depths = [d for d, _ in trace]
    assert depths == sorted(depths)  # in stream order
    assert len(trace) < n_sent / 3  # decimated: ~170 samples per message, at most 41 points
    assert depths[-1] == pytest.approx(samples[n_sent - 1].depth_mm)
    assert plan_msgs[-1]["n_samples"] == n_sent
    assert plan_msgs[-1]["state"] == 2  # 6 s of drilling reach cortex 1
    with client.websocket_connect(f"/api/plans/{watched['id']}/watch?token={TOKEN}") as pw:
        again = receive(pw)
    assert again["run"]["run_id"] == run_id
    assert again["run"]["connected"] is False
    assert 0 < len(again["history"]) <= 6000


def test_a_watchers_hello_leaves_the_trace_to_the_broadcast(client, reference):
    manager = client.app.state.manager
    lr = manager.runs[reference["run_id"]]
    time.sleep(0.1)  # the broadcast has sent what the run had (the run is idle, not dirty)
    assert not lr.dirty
    lr.pending_trace = [(1.0, 2.0), (1.1, 2.5)]
    hello = manager.hello(run_id=lr.id)
    assert hello["run"]["trace"] == []
    assert lr.pending_trace == [(1.0, 2.0), (1.1, 2.5)]  # still for every watcher's next message
    lr.pending_trace = []


# --- the stored run --------------------------------------------------------------------------


def test_the_stored_run_has_every_sample_transitions_and_accuracy(client, plan, samples, reference):
    run = get_run(client, reference["run_id"], wrench=True)
    last = reference["answers"][-1]
    assert run["n_samples"] == len(samples)
    stored = run["samples"]
    assert stored["t_s"] == [s.t_s for s in samples]
    assert stored["depth_mm"] == [s.depth_mm for s in samples]
    assert stored["wrench"] == [list(s.wrench) for s in samples]
    assert stored["state"][-1] == 5
    assert stored["thrust_N"][-1] == last["thrust_N"]
    assert run["switch_positions"] == last["switch_positions"]
    assert run["stop"] is True
    assert run["reason"] == last["reason"]
    kinds = [(t["kind"], t["state"]) for t in run["transitions"]]
    assert kinds == [("state", 2), ("state", 3), ("state", 4), ("stop", 4), ("state", 5)]
    for t in run["transitions"]:
        if t["kind"] == "state":  # a state change is stored at its switch position
            assert t["depth_mm"] == last["switch_positions"][f"P_s{t['state']}"]
    stop = run["transitions"][3]
    # the STOP comes one debounce (0.1 s at 0.5 mm/s) after the switch position
    assert stop["depth_mm"] - last["switch_positions"]["P_s4"] == pytest.approx(0.05, abs=1e-6)
    acc = run["accuracy"]
    assert acc["max_abs_switch_error_mm"] < PAPER_MM
    assert acc["max_abs_thickness_error_mm"] < SURGEONS_MM
    for name in SWITCH_NAMES:
        assert acc["switch"][name]["recognized"] == last["switch_positions"][name]
    runs = client.get(f"/api/plans/{plan['id']}/runs").json()
    assert reference["run_id"] in [r["id"] for r in runs]


def test_a_demo_run_faster_than_real_time_reaches_stop(client, plan):
    r = client.post(f"/api/plans/{plan['id']}/demo-run", json={"seed": 3, "speed": 100})
    assert r.status_code == 202, r.text
    run_id = r.json()["run_id"]
    deadline = time.monotonic() + 30
    run = get_run(client, run_id, samples=False)
    while not run["stop"] and time.monotonic() < deadline:
        time.sleep(0.05)
        run = get_run(client, run_id, samples=False)
    assert run["stop"] is True, run
    assert run["source"] == "demo"
    assert run["state"] >= 4
    assert "stop_at=4" in run["reason"]
    assert run["accuracy"]["max_abs_switch_error_mm"] < SURGEONS_MM
    deadline = time.monotonic() + 10
    while run["active"] and time.monotonic() < deadline:  # the feed ends once stopped
        time.sleep(0.05)
        run = get_run(client, run_id, samples=False)
    assert run["active"] is False
    stored = get_run(client, run_id)
    assert len(stored["samples"]["t_s"]) == stored["n_samples"] == run["n_samples"]


def test_the_sqlite_and_the_core_writers_store_the_same_rows(
    client, plan, samples, data_dir, monkeypatch
):
    """SQLite goes through the writer's own DBAPI connection, other databases through Core."""
    import sqlite3

    from app.live import writer as writer_module

    part = samples[:1500]
    with live(client, plan["id"]) as ws:
        fast = stream(ws, part, batch=100)[-1]["run_id"]
    monkeypatch.setattr(writer_module._SqliteSink, "fits", staticmethod(lambda engine: False))
    with TestClient(create_app(make_settings(data_dir))) as core_client:
        core_client.headers.update(AUTH)
        writer = core_client.app.state.manager.writer  # type: ignore[attr-defined]
        assert type(writer.sink).__name__ == "_CoreSink"
        with live(core_client, plan["id"]) as ws:
            core = stream(ws, part, batch=100)[-1]["run_id"]
    db = sqlite3.connect(data_dir / "bonedrill.sqlite3")
    try:
        rows = {
            r: db.execute(
                "SELECT * FROM run_samples WHERE run_id = ? ORDER BY seq", (r,)
            ).fetchall()
            for r in (fast, core)
        }
        runs = {
            r: db.execute(
                "SELECT n_samples, state, stop, reason, updated_at FROM runs WHERE id = ?", (r,)
            ).fetchone()
            for r in (fast, core)
        }
    finally:
        db.close()
    assert len(rows[fast]) == len(part)
    assert [row[1:] for row in rows[fast]] == [row[1:] for row in rows[core]]
    assert runs[fast][:4] == runs[core][:4] == (len(part), 1, 0, None)
    # the same text form of the time, as SQLAlchemy writes it
    assert len(runs[fast][4]) == len(runs[core][4]) == len("2024-01-01 00:00:00.000000")


# --- memory (moved from tests/app/test_live_memory.py) ---------------------------------------


def _air_sample(t):
    return {"t": t, "depth_mm": -1.0, "wrench": [0.0, 0.0, 0.05, 0.0, 0.0, 0.0]}


def test_released_runs_are_forgotten_and_resume_by_replay(client, phantom_scan):
    """A long-lived server keeps a bounded number of finished runs in memory (on a plan of its
    own: the module's ``plan`` keeps its runs)."""
    plan = make_plan(client, phantom_scan)
    url = f"/api/plans/{plan['id']}/live?token={TOKEN}"
    run_ids = []
    for _ in range(MAX_IDLE_RUNS + 6):
        with client.websocket_connect(url) as ws:
            ws.send_json({"samples": [_air_sample(0.0), _air_sample(0.001)]})
            run_ids.append(ws.receive_json()["run_id"])
    manager = client.app.state.manager
    assert len([r for r in manager.runs.values() if r.plan_id == plan["id"]]) <= MAX_IDLE_RUNS + 1
    first = run_ids[0]
    assert first not in manager.runs
    # the forgotten run resumes from the database, where it was left
    with client.websocket_connect(url + f"&run_id={first}") as ws:
        ws.send_json(_air_sample(0.002))
        answer = ws.receive_json()
    assert answer["run_id"] == first
    assert answer["n_samples"] == 3
    assert client.get(f"/api/runs/{first}").json()["n_samples"] == 3


# --- group commit ------------------------------------------------------------------------------


class _RecordingSink:
    """The writer's sink, noting per transaction the highest sample number committed."""

    def __init__(self, inner: Any) -> None:
        self.inner = inner
        self.committed = -1
        self.n_writes = 0

    def write(self, samples: Any, transitions: Any, updates: Any) -> None:
        self.inner.write(samples, transitions, updates)
        self.n_writes += 1
        if samples:
            self.committed = max(self.committed, max(r[1] for r in samples))

    def close(self) -> None:
        self.inner.close()


def test_messages_are_committed_in_groups_and_stored_through_never_runs_ahead(
    client, plan, samples
):
    """Single-sample messages, pipelined: far fewer transactions than messages; every answer's
    ``stored_through`` is at most what was committed when it arrived, never goes back, and
    reaches the last sample once storage caught up; the stored run is exactly the stream."""
    writer = client.app.state.manager.writer
    sink = _RecordingSink(writer.sink)
    writer.sink = sink
    part = samples[:3000]
    try:
        with live(client, plan["id"]) as ws:
            answers = []
            for i in range(0, len(part), 250):  # 250 messages in flight, then their answers
                for s in part[i : i + 250]:
                    ws.send_text(batch_text([s]))
                for _ in part[i : i + 250]:
                    a = receive(ws)
                    assert a["stored_through"] <= sink.committed, a
                    answers.append(a)
        run_id = answers[-1]["run_id"]
        stored = get_run(client, run_id)
        final = client.app.state.manager.runs[run_id].stored_through
    finally:
        writer.sink = sink.inner
    through = [a["stored_through"] for a in answers]
    assert through == sorted(through)
    assert sink.n_writes < len(part) / 5, f"{sink.n_writes} transactions for {len(part)} messages"
    assert final == len(part) - 1
    assert stored["stored_through"] == len(part) - 1
    assert stored["samples"]["t_s"] == [s.t_s for s in part]
