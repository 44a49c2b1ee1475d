"""Control of live runs: one connected run per plan and takeover, the manual STOP, a failed
commit that stops the run and the resume after it, the rate limit and the caps, the events
(registration -> OpenIGTLink frame) and the quarantine of orphaned scan folders."""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from fastapi.testclient import TestClient
from starlette.testclient import WebSocketTestSession

from app import schemas
from app.live import SamplesRecognized
from app.main import create_app
from app.store import Store
from services.recognizer import Sample
from tests.app.api.test_live import closed_with, live, receive, stream
from tests.app.conftest import AUTH, TOKEN, make_settings
from tests.app.uvicorn_server import batch_text, plan_stream


def _app(data_dir: Path, **settings: Any) -> TestClient:
    c = TestClient(create_app(make_settings(data_dir, **settings)))
    c.headers.update(AUTH)
    return c


def _plan(c: TestClient, **recognition: Any) -> dict[str, Any]:
    scan = c.post("/api/scans/phantom", json={"seed": 1, "lateral_mm": 6.0}).json()
    path = scan["ground_truth"]["default_path"]
    body = {"scan_id": scan["id"], "entry_mm": path["entry_mm"], "target_mm": path["target_mm"]}
    r = c.post("/api/plans", json=body | {"recognition": {"stall_timeout_s": 5.0} | recognition})
    assert r.status_code == 201, r.text
    return r.json()


def _samples(c: TestClient, plan: dict[str, Any]) -> list[Sample]:
    state = c.app.state  # type: ignore[attr-defined]
    row = state.store.plan(plan["id"])
    params = schemas.PlanParams.model_validate(row.params)
    return plan_stream(state.sims.get(state.store.index(row.scan_id), row.scan_id, params), plan)


@pytest.fixture(scope="module")
def app_client(tmp_path_factory: pytest.TempPathFactory) -> Iterator[TestClient]:
    with _app(tmp_path_factory.mktemp("control")) as c:
        yield c


@pytest.fixture(scope="module")
def plan(app_client: TestClient) -> dict[str, Any]:
    return _plan(app_client)


@pytest.fixture(scope="module")
def samples(app_client: TestClient, plan: dict[str, Any]) -> list[Sample]:
    return _samples(app_client, plan)


def _until(ws: WebSocketTestSession, key: str) -> dict[str, Any]:
    """Messages until one carries ``key`` (a notice outside the answers); that one."""
    for _ in range(50):
        m = receive(ws)
        if m.get(key):
            return m
    raise AssertionError(f"no message with {key!r}")


# --- one connected run per plan ----------------------------------------------------------------


def test_a_second_run_on_a_streaming_plan_is_refused_and_takeover_stops_the_first(
    app_client, plan, samples
):
    c = app_client
    with live(c, plan["id"]) as a:
        first = stream(a, samples[:100], batch=100)[-1]
        exc = closed_with(live(c, plan["id"]))
        assert exc.code == 4409
        assert first["run_id"] in exc.reason
        assert "takeover=true" in exc.reason
        r = c.post(f"/api/plans/{plan['id']}/demo-run", json={"speed": 1})
        assert r.status_code == 409, r.text
        assert "one connected run per plan" in r.json()["detail"]
        with live(c, plan["id"], takeover="true") as b:
            notice = _until(a, "takeover")
            second = stream(b, samples[:100], batch=100)[-1]
            assert second["run_id"] != first["run_id"]
            assert notice["stop"] is True
            assert notice["reason"] == f"taken over by run {second['run_id']}"
            # the old connection is closed at its next message, with the reason
            a.send_text(batch_text(samples[100:110]))
            exc = closed_with_message(a)
            assert exc.code == 4409
            assert "taken over" in exc.reason
            # watchers of the plan follow the connected run
            with c.websocket_connect(f"/api/plans/{plan['id']}/watch?token={TOKEN}") as w:
                hello = receive(w)
                assert hello["run"]["run_id"] == second["run_id"]
                stream(b, samples[100:200], batch=100)
                msg = receive(w)
                assert msg["run_id"] == second["run_id"]
            assert stream(b, samples[200:210], batch=10)[-1]["stop"] is False
    old = c.get(f"/api/runs/{first['run_id']}", params={"samples": False}).json()
    assert old["stop"] is True
    assert old["reason"].startswith("taken over by run")
    assert [t["kind"] for t in old["transitions"]] == ["stop"]


def closed_with_message(ws: WebSocketTestSession) -> Any:
    from starlette.websockets import WebSocketDisconnect

    def drain() -> None:
        for _ in range(20):
            receive(ws)

    with pytest.raises(WebSocketDisconnect) as info:
        drain()
    return info.value


def test_a_resume_is_refused_while_another_run_of_the_plan_streams(app_client, plan, samples):
    c = app_client
    with live(c, plan["id"]) as a:
        old = stream(a, samples[:10], batch=10)[-1]["run_id"]
    with live(c, plan["id"]) as b:
        stream(b, samples[:10], batch=10)
        exc = closed_with(live(c, plan["id"], run_id=old))
        assert exc.code == 4409
        assert "one connected run per plan" in exc.reason


def test_a_demo_run_takes_over_when_asked(app_client, plan, samples):
    c = app_client
    with live(c, plan["id"]) as a:
        stream(a, samples[:10], batch=10)
        r = c.post(f"/api/plans/{plan['id']}/demo-run?takeover=true", json={"speed": 1})
        assert r.status_code == 202, r.text
        notice = _until(a, "takeover")
        assert notice["reason"] == f"taken over by run {r.json()['run_id']}"
    stop = c.post(f"/api/runs/{r.json()['run_id']}/stop", json={"reason": "test over"})
    assert stop.status_code == 200, stop.text
    deadline = time.monotonic() + 10  # the feeder ends at the stop: the plan is free again
    while c.get(f"/api/runs/{r.json()['run_id']}", params={"samples": False}).json()["active"]:
        assert time.monotonic() < deadline
        time.sleep(0.02)


# --- manual STOP -------------------------------------------------------------------------------


def test_manual_stop_reaches_the_robot_and_is_stored_with_its_reason(app_client, plan, samples):
    c = app_client
    with live(c, plan["id"]) as ws:
        a = stream(ws, samples[:300], batch=100)[-1]
        assert a["stop"] is False
        r = c.post(f"/api/runs/{a['run_id']}/stop", json={"reason": "surgeon pressed STOP"})
        assert r.status_code == 200, r.text
        assert r.json() == {
            "run_id": a["run_id"],
            "stop": True,
            "reason": "manual stop: surgeon pressed STOP",
            "stored": True,
        }
        notice = _until(ws, "manual")
        assert notice["stop"] is True
        assert notice["n_samples"] == 300
        after = stream(ws, samples[300:310], batch=10)[-1]
        assert after["stop"] is True
        assert after["reason"] == "manual stop: surgeon pressed STOP"
    run = c.get(f"/api/runs/{a['run_id']}", params={"samples": False}).json()
    assert run["stop"] is True
    assert run["reason"] == "manual stop: surgeon pressed STOP"
    stops = [t for t in run["transitions"] if t["kind"] == "stop"]
    assert [(t["seq"], t["reason"]) for t in stops] == [(300, "manual stop: surgeon pressed STOP")]
    # nothing to stop once the run is no longer streaming; an unknown run is 404
    again = c.post(f"/api/runs/{a['run_id']}/stop", json={"reason": "late"})
    assert again.status_code == 409
    assert "not streaming" in again.json()["detail"]
    assert c.post("/api/runs/no-such-run/stop", json={"reason": "x"}).status_code == 404
    assert c.post(f"/api/runs/{a['run_id']}/stop", json={"reason": ""}).status_code == 422


# --- a failed commit ---------------------------------------------------------------------------


class FlakySink:
    """Delegates to the real sink; raises (as a full disk does) while ``failing`` is set."""

    def __init__(self, inner: Any) -> None:
        self.inner = inner
        self.failing = threading.Event()

    def write(self, samples: Any, transitions: Any, updates: Any) -> None:
        if self.failing.is_set():
            raise OSError(28, "No space left on device")
        self.inner.write(samples, transitions, updates)

    def close(self) -> None:
        self.inner.close()


def test_a_failed_commit_stops_the_run_and_a_resume_continues_from_the_stored_prefix(tmp_path):
    with _app(tmp_path) as c:
        plan = _plan(c)
        samples = _samples(c, plan)
        writer = c.app.state.manager.writer  # type: ignore[attr-defined]
        sink = FlakySink(writer.sink)
        writer.sink = sink
        with live(c, plan["id"]) as ws:
            acked = stream(ws, samples[:1000], batch=100)
            run_id = acked[-1]["run_id"]
            # what was acknowledged as stored, once storage caught up
            c.get(f"/api/runs/{run_id}", params={"samples": False})
            sink.failing.set()
            ws.send_text(batch_text(samples[1000:1100]))
            notice = _until(ws, "storage")
            assert notice["stop"] is True
            assert notice["reason"].startswith("storage failed (OSError)")
            assert notice["stored_through"] == 999
            later = stream(ws, samples[1100:1200], batch=100)[-1]
            assert later["stop"] is True
            assert later["stored_through"] == 999
        sink.failing.clear()
        run = c.get(f"/api/runs/{run_id}").json()
        assert run["stored_through"] == 999  # exactly the acknowledged ones, no row half written
        assert run["n_samples"] == 1200  # recognized, ...
        assert run["gaps"] == [[1000, 1199]]  # ... of which these are not stored
        assert run["samples"]["t_s"] == [s.t_s for s in samples[:1000]]
        # the robot resumes from stored_through + 1: the highest stored sample number + 1
        with live(c, plan["id"], run_id=run_id) as ws:
            rest = stream(ws, samples[1000:1500], batch=100)
        assert rest[0]["n_samples"] == 1100
        assert rest[-1]["n_samples"] == 1500
        assert rest[-1]["stop"] is True
        assert rest[-1]["reason"].startswith("storage failed")
        run = c.get(f"/api/runs/{run_id}").json()
        assert run["samples"]["t_s"] == [s.t_s for s in samples[:1500]]
        assert run["n_samples"] == 1500
        assert run["stop"] is True
        assert run["reason"].startswith("storage failed")
        stops = [t for t in run["transitions"] if t["kind"] == "stop"]
        assert len(stops) == 1
        assert stops[0]["reason"].startswith("storage failed")


def test_a_resume_after_a_restart_counts_from_the_highest_stored_sample(tmp_path):
    """Sample numbers with a hole (an older database's run): the next is the highest + 1."""
    import sqlite3

    with _app(tmp_path) as c:
        plan = _plan(c)
        samples = _samples(c, plan)
        with live(c, plan["id"]) as ws:
            run_id = stream(ws, samples[:300], batch=100)[-1]["run_id"]
    db = sqlite3.connect(tmp_path / "bonedrill.sqlite3")
    with db:
        db.execute(
            "DELETE FROM run_samples WHERE run_id = ? AND seq BETWEEN 100 AND 149", (run_id,)
        )
    db.close()
    with _app(tmp_path) as c, live(c, plan["id"], run_id=run_id) as ws:
        a = stream(ws, samples[300:310], batch=10)[-1]
    assert "error" not in a, a
    assert a["n_samples"] == 310


# --- limits -----------------------------------------------------------------------------------


def test_the_rate_limit_refuses_a_flood_and_demo_runs_obey_it(tmp_path):
    with _app(tmp_path, live_rate_hz=1000.0) as c:
        plan = _plan(c)
        samples = _samples(c, plan)
        with live(c, plan["id"]) as ws:
            ok = stream(ws, samples[:2000], batch=2000)[-1]  # one burst of 2000 passes
            assert ok["n_samples"] == 2000
            flood = stream(ws, samples[2000:4000], batch=2000)[-1]
        assert flood["code"] == "rate_limited"
        assert "1000 samples/s" in flood["error"]
        assert flood["n_samples"] == 2000  # nothing of it recognized
        r = c.post(f"/api/plans/{plan['id']}/demo-run", json={"rate_hz": 1000, "speed": 2})
        assert r.status_code == 429
        assert "per-session limit" in r.json()["detail"]


def test_caps_on_sessions_watchers_and_demo_runs(tmp_path):
    with _app(tmp_path, max_live_sessions=1, max_watchers=1, max_demo_runs=0) as c:
        plan, other = _plan(c), _plan(c)
        samples = _samples(c, plan)
        with live(c, plan["id"]) as ws:
            stream(ws, samples[:10], batch=10)
            exc = closed_with(live(c, other["id"]))
            assert exc.code == 4429
            assert "max_live_sessions" in exc.reason
        with c.websocket_connect(f"/api/plans/{plan['id']}/watch?token={TOKEN}") as w:
            receive(w)
            exc = closed_with(c.websocket_connect(f"/api/runs/x/watch?token={TOKEN}"))
            assert exc.code == 4404  # an unknown run is named before the cap is counted
            exc = closed_with(c.websocket_connect(f"/api/plans/{plan['id']}/watch?token={TOKEN}"))
            assert exc.code == 4429
            assert "max_watchers" in exc.reason
        r = c.post(f"/api/plans/{other['id']}/demo-run", json={"speed": 1})
        assert r.status_code == 429
        assert "max_demo_runs" in r.json()["detail"]


# --- events ------------------------------------------------------------------------------------


def _rot_z(deg: float) -> np.ndarray:
    a = np.radians(deg)
    return np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1.0]])


def test_events_reach_subscribers_and_a_registration_reframes_igtl_at_once(tmp_path):
    from app.bridges.igtl import IgtlPublisher, tip_matrix

    with _app(tmp_path) as c:
        plan = _plan(c)
        samples = _samples(c, plan)
        manager = c.app.state.manager  # type: ignore[attr-defined]
        seen: list[Any] = []
        unsubscribe = manager.events.subscribe(seen.append)
        pub = IgtlPublisher(manager)
        manager.events.subscribe(pub.on_event)
        pts = np.array([[0, 0, 0], [20, 0, 0], [0, 20, 0], [0, 0, 20]], dtype=float)

        def register(deg: float, shift: list[float]) -> np.ndarray:
            moved = pts @ _rot_z(deg).T + np.asarray(shift)
            body = {"image_points": pts.tolist(), "bone_points": moved.tolist()}
            r = c.post("/api/registration", json=body | {"plan_id": plan["id"]})
            assert r.status_code == 200, r.text
            return np.asarray(r.json()["bone_T_image"])

        first = register(30.0, [10.0, -5.0, 2.0])
        with live(c, plan["id"]) as ws:
            stream(ws, samples[:7000], batch=100)
            c.portal.call(_tick, manager)
            assert pub.geometry(plan["id"]).bone_T_image == pytest.approx(first)
            second = register(-45.0, [1.0, 2.0, 3.0])
            c.portal.call(_tick, manager)
            # the new frame at once: no restart, no re-read of the plan
            geom = pub.geometry(plan["id"])
            assert geom.bone_T_image == pytest.approx(second)
            run_ids = [e.run_id for e in seen if isinstance(e, SamplesRecognized)]
            assert pub._changed == set(run_ids[-1:])  # its run is sent again, in the new frame
            tip = tip_matrix(geom, 1.0)
            e, u = np.asarray(plan["entry_mm"]), np.asarray(geom.axis)
            np.testing.assert_allclose(tip[:3, 3], second[:3, :3] @ (e + u) + second[:3, 3])
        c.portal.call(_tick, manager)
        unsubscribe()
    kinds = [type(e).__name__ for e in seen]
    assert "RegistrationChanged" in kinds
    assert "RunEnded" in kinds
    changes = [e.state for e in seen if type(e).__name__ == "StateChanged"]
    assert changes[:1] == [2]
    recognized = [e for e in seen if isinstance(e, SamplesRecognized)]
    assert max(e.n_samples for e in recognized) == 7000


async def _tick(manager: Any) -> None:
    manager.fan_out()


# --- start-up quarantine -----------------------------------------------------------------------


def test_start_up_quarantines_scan_folders_without_a_row(tmp_path, caplog):
    orphan = tmp_path / "scans" / "0123456789abcdef0123456789abcdef"
    orphan.mkdir(parents=True)
    (orphan / "cloud.npz").write_bytes(b"x" * 1000)
    with caplog.at_level(logging.WARNING, logger="bonedrill"):
        store = Store(make_settings(tmp_path))
    store.close()
    assert not orphan.exists()
    moved = list((tmp_path / "quarantine").iterdir())
    assert len(moved) == 1
    assert moved[0].name.startswith(orphan.name)
    assert (moved[0] / "cloud.npz").read_bytes() == b"x" * 1000  # never deleted
    assert any(
        "moved to" in r.getMessage() and orphan.name in r.getMessage() for r in caplog.records
    )


def test_a_large_message_is_recognized_in_chunks_and_answered_as_one(app_client, plan, samples):
    """2000 samples are recognized 250 at a time (the loop free between): one answer, the
    same state as in small messages, every sample stored in order."""
    from app.live.runs import RECOGNIZE_CHUNK

    assert RECOGNIZE_CHUNK < 2000
    c = app_client
    part = samples[:6000]
    with live(c, plan["id"]) as ws:
        big = stream(ws, part, batch=2000)
    with live(c, plan["id"]) as ws:
        small = stream(ws, part, batch=100)

    def same(a: dict[str, Any]) -> dict[str, Any]:
        return {k: v for k, v in a.items() if k not in ("run_id", "stored_through", "n_accepted")}

    assert [a["n_accepted"] for a in big] == [2000] * 3
    assert [same(a) for a in big] == [same(small[k]) for k in (19, 39, 59)]
    assert big[-1]["state"] == 2  # the run went into cortex 1 within the chunks
    run = c.get(f"/api/runs/{big[0]['run_id']}").json()
    assert run["samples"]["t_s"] == [s.t_s for s in part]
