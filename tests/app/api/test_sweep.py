"""POST /api/plans/{id}/sweep (issue 18.4): candidates around a plan, on a pool or on Dask."""

from __future__ import annotations

import logging
import sys
import threading
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
from fastapi.testclient import TestClient

from app.main import create_app
from app.schemas import MAX_SWEEP_CANDIDATES
from tests.app.conftest import AUTH, make_settings

SWEEP = {"radius_mm": 1.0, "cone_deg": 8.0, "n_candidates": 12}


@pytest.fixture(scope="module")
def client(data_dir: Path) -> Iterator[TestClient]:
    with TestClient(create_app(make_settings(data_dir, compute_workers=2))) as c:
        c.headers.update(AUTH)
        yield c


@pytest.fixture(scope="module")
def swept(client: TestClient, plan: dict[str, Any]) -> dict[str, Any]:
    r = client.post(f"/api/plans/{plan['id']}/sweep", json=SWEEP)
    assert r.status_code == 200, r.text
    return r.json()


def test_sweep_answers_every_candidate_with_the_plan_first(swept, plan, client, data_dir):
    assert swept["plan_id"] == plan["id"]
    assert swept["executor"] == "process-pool"
    cands = swept["candidates"]
    assert [c["number"] for c in cands] == list(range(12))
    assert cands[0]["entry_mm"] == pytest.approx(plan["entry_mm"])
    assert cands[0]["target_mm"] == pytest.approx(plan["target_mm"])
    assert cands[0]["tilt_deg"] == 0.0
    assert max(c["tilt_deg"] for c in cands) <= 8.0 + 1e-9
    # candidate 0 is judged as the plan's own simulation judges it
    safety = client.post(f"/api/plans/{plan['id']}/simulate").json()["safety"]
    assert cands[0]["stop_feasible"] == safety["stop_feasible"]
    assert cands[0]["stop_depth_mm"] == pytest.approx(safety["stop_depth_mm"], abs=1e-9)
    assert cands[0]["margin_to_far_surface_mm"] == pytest.approx(
        safety["margin_to_far_surface_mm"], abs=1e-9
    )
    # the workers read the index from files written beside the scan
    assert (data_dir / "scans" / plan["scan_id"] / "sweep-index" / "points_mm.npy").is_file()


def test_ranking_best_and_ranks_agree(swept):
    cands = swept["candidates"]
    feasible = [c["number"] for c in cands if c["stop_feasible"]]
    assert sorted(swept["ranking"]) == feasible
    assert swept["n_feasible"] == len(feasible) >= 1
    for i, n in enumerate(swept["ranking"]):
        assert cands[n]["rank"] == i + 1
    assert all(c["rank"] is None for c in cands if not c["stop_feasible"])
    assert all(c["reasons"] for c in cands if not c["stop_feasible"])
    assert swept["best"] == cands[swept["ranking"][0]]
    purchases = [cands[n]["cortical_purchase_mm"] for n in swept["ranking"]]
    assert purchases[0] == pytest.approx(max(purchases), abs=0.1)  # 0.1 mm bins


def test_the_best_candidate_becomes_a_plan_that_simulates_the_same(swept, plan, client):
    """What the page's button does: the plan's body with the best path, POST /api/plans."""
    best = swept["best"]
    body = {k: plan[k] for k in ("scan_id", "drill", "simulation", "material", "recognition")}
    body |= {"name": "from sweep", "entry_mm": best["entry_mm"], "target_mm": best["target_mm"]}
    r = client.post("/api/plans", json=body)
    assert r.status_code == 201, r.text
    sim = client.post(f"/api/plans/{r.json()['id']}/simulate").json()
    assert sim["safety"]["stop_feasible"]
    assert sim["safety"]["stop_depth_mm"] == pytest.approx(best["stop_depth_mm"], abs=1e-9)
    kp = sim["key_parameters"]
    assert kp["h_p1"] + kp["h_p2"] == pytest.approx(best["cortical_purchase_mm"], abs=1e-9)


@pytest.mark.parametrize(
    ("body", "word"),
    [
        ({"n_candidates": MAX_SWEEP_CANDIDATES + 1}, "n_candidates"),
        ({"n_candidates": 0}, "n_candidates"),
        ({"radius_mm": 25.0}, "radius_mm"),
        ({"cone_deg": -1.0}, "cone_deg"),
        ({"cone_deg": 46.0}, "cone_deg"),
        ({"candidates": 10}, "candidates"),
    ],
)
def test_out_of_bounds_sweeps_are_refused_with_a_422_naming_the_field(client, plan, body, word):
    r = client.post(f"/api/plans/{plan['id']}/sweep", json=body)
    assert r.status_code == 422, r.text
    assert word in r.json()["detail"]


def test_unknown_plan_is_a_404(client):
    assert client.post("/api/plans/nope/sweep", json=SWEEP).status_code == 404


def test_a_second_sweep_while_one_runs_is_a_429(client, plan):
    runner = client.app.state.sweeps  # type: ignore[attr-defined]
    assert runner._slots.acquire(blocking=False)  # stands for a sweep in progress
    try:
        r = client.post(f"/api/plans/{plan['id']}/sweep", json=SWEEP)
    finally:
        runner._slots.release()
    assert r.status_code == 429
    assert "another trajectory sweep is running" in r.json()["detail"]
    assert r.headers["retry-after"] == "5"


@pytest.mark.slow
def test_the_server_answers_while_a_sweep_runs(client, plan):
    """The sweep runs in other processes: requests are answered before it finishes."""
    done = threading.Event()
    out: dict[str, Any] = {}

    def run() -> None:
        out["r"] = client.post(
            f"/api/plans/{plan['id']}/sweep",
            json={"radius_mm": 2.0, "cone_deg": 10.0, "n_candidates": 400},
        )
        done.set()

    t = threading.Thread(target=run)
    t.start()
    answered = [client.get("/api/health").status_code for _ in range(5)]
    answered.append(client.get(f"/api/plans/{plan['id']}").status_code)
    finished_first = done.is_set()
    t.join(timeout=300)
    assert answered == [200] * 6
    assert not finished_first, "the sweep ended before the other requests: the check is void"
    assert out["r"].status_code == 200
    assert len(out["r"].json()["candidates"]) == 400


@pytest.mark.slow
def test_dask_scheduler_setting_runs_the_same_sweep_on_a_cluster(
    swept, plan, data_dir, monkeypatch, caplog
):
    distributed = pytest.importorskip("distributed")
    with distributed.LocalCluster(
        n_workers=2, threads_per_worker=1, processes=True, dashboard_address=":0"
    ) as cluster:
        monkeypatch.setenv("BONEDRILL_DASK_SCHEDULER", cluster.scheduler_address)
        with (
            caplog.at_level(logging.WARNING, logger="bonedrill"),
            TestClient(create_app(make_settings(data_dir))) as c,
        ):
            c.headers.update(AUTH)
            r = c.post(f"/api/plans/{plan['id']}/sweep", json=SWEEP)
    assert r.status_code == 200, r.text
    # a LocalCluster keeps Dask's MALLOC_TRIM_THRESHOLD_=65536: the operator is told, per worker
    slow = [m for m in caplog.messages if "MALLOC_TRIM_THRESHOLD_=65536" in m]
    assert len(slow) == 1
    assert slow[0].startswith("2 Dask worker(s)")
    on_dask = r.json()
    assert on_dask["executor"] == "dask"
    assert on_dask["candidates"] == swept["candidates"]
    assert on_dask["ranking"] == swept["ranking"]


def test_a_dask_scheduler_without_dask_installed_is_a_503_saying_so(plan, data_dir, monkeypatch):
    monkeypatch.setitem(sys.modules, "distributed", None)  # import distributed -> ImportError
    with TestClient(
        create_app(make_settings(data_dir, dask_scheduler="tcp://127.0.0.1:8786"))
    ) as c:
        c.headers.update(AUTH)
        r = c.post(f"/api/plans/{plan['id']}/sweep", json=SWEEP)
    assert r.status_code == 503
    assert "dask[distributed] is not installed" in r.json()["detail"]


class _FakeClient:
    """``Client.run(os.getenv, name)`` over workers with the given environments."""

    def __init__(self, environ: dict[str, dict[str, str]]) -> None:
        self.environ = environ

    def run(self, fn: Any, *args: Any) -> dict[str, str | None]:
        return {w: env.get(*args) for w, env in self.environ.items()}


def test_dask_workers_with_a_large_trim_threshold_raise_no_warning(caplog):
    from app.sweeps import DASK_WORKER_ENVIRON, _check_dask_workers

    tuned = dict(DASK_WORKER_ENVIRON)
    with caplog.at_level(logging.WARNING, logger="bonedrill"):
        _check_dask_workers(_FakeClient({"tcp://a:1": tuned, "tcp://b:1": tuned}))
        assert caplog.messages == []
        _check_dask_workers(
            _FakeClient({"tcp://a:1": tuned, "tcp://b:1": {"MALLOC_TRIM_THRESHOLD_": "65536"}})
        )
    assert len(caplog.messages) == 1
    assert "1 Dask worker(s)" in caplog.messages[0]
    assert "tcp://b:1" in caplog.messages[0]
    assert "tcp://a:1" not in caplog.messages[0]


def test_pool_workers_keep_freed_buffers_in_their_heap():
    """The compute pool's workers start with WORKER_MALLOC (not glibc's adaptive default)."""
    import os

    from app.compute import WORKER_MALLOC, ComputePool

    pool = ComputePool(workers=1, nice=0)
    pool.start()
    try:
        seen = {k: pool.run(os.getenv, k) for k in WORKER_MALLOC}
    finally:
        pool.close()
    assert seen == WORKER_MALLOC
    assert int(seen["MALLOC_TRIM_THRESHOLD_"]) >= 1 << 27
