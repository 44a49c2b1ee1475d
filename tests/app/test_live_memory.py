"""A long-lived server keeps a bounded number of finished runs in memory."""

from app.live import MAX_IDLE_RUNS
from tests.app.conftest import TOKEN


def _sample(t):
    return {"t": t, "depth_mm": -1.0, "wrench": [0.0, 0.0, 0.05, 0.0, 0.0, 0.0]}


def test_released_runs_are_forgotten_and_resume_by_replay(client, plan):
    url = f"/api/plans/{plan['id']}/live?token={TOKEN}"
    run_ids = []
    for _ in range(MAX_IDLE_RUNS + 6):
        with client.websocket_connect(url) as ws:
            ws.send_json({"samples": [_sample(0.0), _sample(0.001)]})
            run_ids.append(ws.receive_json()["run_id"])
    manager = client.app.state.manager
    assert len([r for r in manager.runs.values() if r.plan_id == plan["id"]]) <= MAX_IDLE_RUNS + 1
    first = run_ids[0]
    assert first not in manager.runs
    # the forgotten run resumes from the database, where it was left
    with client.websocket_connect(url + f"&run_id={first}") as ws:
        ws.send_json(_sample(0.002))
        answer = ws.receive_json()
    assert answer["run_id"] == first
    assert answer["n_samples"] == 3
    assert client.get(f"/api/runs/{first}").json()["n_samples"] == 3
