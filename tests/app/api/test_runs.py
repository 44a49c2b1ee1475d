"""The runs router (app/api/runs.py): demo runs and their bounds. Moved from
tests/app/test_api.py (the stored runs of live streams: test_live.py)."""

from __future__ import annotations


def test_demo_run_rate_is_bounded(client, plan):
    r = client.post(f"/api/plans/{plan['id']}/demo-run", json={"rate_hz": 20000, "speed": 100})
    assert r.status_code == 422
    assert "rate_hz x speed" in r.json()["detail"]
