"""The compute pool (app/compute.py): simulations in niced worker processes, bounded, restarted.

One application (and so one pool of 2 workers) for the whole module. Jobs are held back with
a gate (a job that waits for a file) so that what is queued when is decided by the test, not
by the machine's speed: no wall-clock bound anywhere.
"""

from __future__ import annotations

import asyncio
import contextlib
import dataclasses
import os
import signal
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import anyio.to_thread
import numpy as np
import pytest
from fastapi.testclient import TestClient
from sqlalchemy import event

from app import scan_jobs, schemas
from app.compute import ComputeFailed, ComputePool, worker_info
from app.main import create_app
from app.plans import SimulationCache, merge, run_simulation
from app.store import Conflict
from tests.app.conftest import AUTH, make_settings, wait_until

MAX_PENDING = 4


def _gate(directory: str) -> int:
    """A job that says which worker runs it, then waits until ``directory/open`` exists."""
    d = Path(directory)
    (d / f"running-{os.getpid()}").touch()
    deadline = time.monotonic() + 120
    while not (d / "open").exists() and time.monotonic() < deadline:
        time.sleep(0.005)
    return os.getpid()


def _wait_until(cond: Any, what: str) -> None:
    wait_until(cond, 120.0, what, poll_s=0.01)


class Gates:
    """``n`` gate jobs occupying the pool's workers until :meth:`open`."""

    def __init__(self, pool: ComputePool, directory: Path, n: int) -> None:
        self.dir = directory
        self.dir.mkdir()
        self.futures = [pool.submit(_gate, str(directory), bounded=False) for _ in range(n)]

    def running_pids(self) -> list[int]:
        return [int(p.name.split("-")[1]) for p in self.dir.glob("running-*")]

    def open(self) -> None:
        (self.dir / "open").touch()


def _quiet(pool: ComputePool) -> None:
    """Wait until the jobs of earlier tests are done and every worker is up."""
    _wait_until(lambda: pool.pending == 0 and len(pool.pids()) == pool.workers, "the pool idle")


def _kill_the_worker_under(call: Callable[[], None], pool: Any, tmp_path: Path, what: str) -> None:
    """Run ``call`` in a thread with its job on a worker that dies under it: one worker is
    gated, the other stopped (SIGSTOP) so that the job is written to it and waits there;
    then that worker is killed (SIGKILL, as the OOM killer would) and ``call`` returns."""
    _quiet(pool)
    gates = Gates(pool, tmp_path / "gates", pool.workers - 1)
    try:
        _wait_until(lambda: len(gates.running_pids()) == pool.workers - 1, "a worker gated")
        (idle,) = set(pool.pids()) - set(gates.running_pids())
        os.kill(idle, signal.SIGSTOP)
        t = threading.Thread(target=call)
        t.start()
        try:
            _wait_until(lambda: pool.pending == pool.workers, what)
        finally:
            os.kill(idle, signal.SIGKILL)
        t.join(timeout=120)
    finally:
        gates.open()


@pytest.fixture(scope="module")
def client(data_dir: Path) -> Iterator[TestClient]:
    settings = make_settings(data_dir, compute_workers=2, compute_max_pending=MAX_PENDING)
    with TestClient(create_app(settings)) as c:
        c.headers.update(AUTH)
        yield c


@pytest.fixture(scope="module")
def pool(client: TestClient) -> ComputePool:
    p = client.app.state.compute  # type: ignore[attr-defined]
    assert isinstance(p, ComputePool)
    return p


@pytest.fixture(scope="module")
def sims(client: TestClient) -> SimulationCache:
    s = client.app.state.sims  # type: ignore[attr-defined]
    assert s.pool is not None
    return s


def _material(plan: dict[str, Any], k: float) -> dict[str, Any]:
    """A material no request has simulated yet (a cache miss)."""
    return {"material": {n: v * (1 + 1e-6 * k) for n, v in plan["material"].items()}}


def _params(client: TestClient, plan: dict[str, Any], k: float) -> schemas.PlanParams:
    plans = client.app.state.plans  # type: ignore[attr-defined]
    return merge(
        plans.get(plan["id"]).params, schemas.SimulateIn.model_validate(_material(plan, k))
    )


def test_workers_are_other_processes_with_lower_priority_and_one_blas_thread(pool):
    infos = [f.result() for f in [pool.submit(worker_info, bounded=False) for _ in range(8)]]
    pids = {i["pid"] for i in infos}
    assert os.getpid() not in pids
    assert 1 <= len(pids) <= pool.workers == 2
    expected = min(19, os.nice(0) + 10)
    assert {i["nice"] for i in infos} == {expected}
    assert all(set(i["threads"].values()) == {"1"} for i in infos)


def test_simulate_through_the_pool_is_exactly_the_in_process_simulation(client, plan, sims):
    store = client.app.state.store
    p = _params(client, plan, 1)
    runs = sims.counts["runs"]
    pooled = sims.get(
        lambda: pytest.fail("the pool path must not load the index here"), plan["scan_id"], p
    )
    assert sims.counts["runs"] == runs + 1
    here = run_simulation(
        store.index(plan["scan_id"]), p, spacing_mm=sims.spacing_mm(plan["scan_id"])
    )
    for name in ("depth_mm", "force_n", "cutting_n", "elastic_n", "area_removed_mm2", "bvtv"):
        np.testing.assert_array_equal(getattr(pooled, name), getattr(here, name), err_msg=name)
    np.testing.assert_array_equal(pooled.tip_layer, here.tip_layer)
    assert pooled.predicted_switch_mm == here.predicted_switch_mm
    assert pooled.key == here.key
    assert pooled.thresholds == here.thresholds
    assert pooled.boundaries == here.boundaries
    assert float(pooled.force_n.max()) > 1.0  # a real curve through bone, not an empty one
    # and the HTTP answer is that simulation
    r = client.post(f"/api/plans/{plan['id']}/simulate", json=_material(plan, 1))
    assert r.status_code == 200, r.text
    np.testing.assert_allclose(r.json()["force_N"], here.force_n, rtol=1e-12, atol=0)
    assert sims.counts["runs"] == runs + 1  # the request was a hit


def test_concurrent_identical_misses_run_one_simulation(client, plan, sims, pool, tmp_path):
    p = _params(client, plan, 2)
    gates = Gates(pool, tmp_path / "gates", pool.workers)  # the simulation stays queued
    before = dict(sims.counts)

    async def both() -> list[Any]:
        first = asyncio.ensure_future(sims.get_async(None, plan["scan_id"], p))
        second = asyncio.ensure_future(sims.get_async(None, plan["scan_id"], p))
        await asyncio.sleep(0.05)
        assert not first.done()  # behind the gates
        assert not second.done()
        gates.open()
        return list(await asyncio.gather(first, second))

    try:
        a, b = asyncio.run(both())
    finally:
        gates.open()
    assert a is b
    assert sims.counts["runs"] - before["runs"] == 1
    assert sims.counts["misses"] - before["misses"] == 1
    assert sims.counts["shared"] - before["shared"] == 1
    assert sims.get(None, plan["scan_id"], p) is a  # and cached


def test_a_full_pool_answers_429_with_the_limit(client, plan, pool, tmp_path):
    gates = Gates(pool, tmp_path / "gates", MAX_PENDING)
    try:
        _wait_until(lambda: pool.pending >= MAX_PENDING, "the gates admitted")
        r = client.post(f"/api/plans/{plan['id']}/simulate", json=_material(plan, 3))
        assert r.status_code == 429, r.text
        assert f"the limit is {MAX_PENDING}" in r.json()["detail"]
        assert r.headers["retry-after"] == "2"
        png = client.get(f"/api/plans/{plan['id']}/force.png")  # a plot needs the pool too
        # the plan's own simulation is cached; its plot is a job and is refused
        assert png.status_code == 429, png.text
    finally:
        gates.open()
    for f in gates.futures:
        f.result(timeout=120)
    _wait_until(lambda: pool.pending == 0, "the gates finished")
    r = client.post(f"/api/plans/{plan['id']}/simulate", json=_material(plan, 3))
    assert r.status_code == 200, r.text


def test_a_killed_worker_gives_503_then_the_next_request_works(client, plan, pool, tmp_path):
    restarts = pool.restarts
    out: dict[str, Any] = {}

    def request() -> None:
        out["r"] = client.post(f"/api/plans/{plan['id']}/simulate", json=_material(plan, 4))

    _kill_the_worker_under(request, pool, tmp_path, "the simulation sent to the stopped worker")
    assert out["r"].status_code == 503, out["r"].text
    assert "worker stopped unexpectedly" in out["r"].json()["detail"]
    r = client.post(f"/api/plans/{plan['id']}/simulate", json=_material(plan, 4))
    assert r.status_code == 200, r.text
    assert pool.restarts == restarts + 1
    _wait_until(lambda: pool.pending == 0, "the gate finished")
    _wait_until(lambda: len(pool.pids()) == pool.workers, "the replacement ready")


def test_jobs_queued_behind_a_killed_worker_run_on_its_replacement(client, plan, pool, tmp_path):
    """Only the job a worker was running fails with it; what waited for a worker runs."""
    _quiet(pool)
    restarts = pool.restarts
    gates = Gates(pool, tmp_path / "gates", pool.workers)
    _wait_until(lambda: len(gates.running_pids()) == pool.workers, "both workers gated")
    out: dict[str, Any] = {}

    def request() -> None:
        out["r"] = client.post(f"/api/plans/{plan['id']}/simulate", json=_material(plan, 8))

    t = threading.Thread(target=request)
    t.start()
    try:
        _wait_until(lambda: pool.pending == pool.workers + 1, "the simulation queued")
        killed = gates.running_pids()[0]
        os.kill(killed, signal.SIGKILL)
        t.join(timeout=120)
    finally:
        gates.open()
    assert out["r"].status_code == 200, out["r"].text
    assert float(max(out["r"].json()["force_N"])) > 1.0
    failed = [f for f in gates.futures if f.exception(timeout=120) is not None]
    assert len(failed) == 1
    assert "worker stopped unexpectedly" in str(failed[0].exception())
    assert pool.restarts == restarts + 1
    assert killed not in pool.pids()


def test_the_live_path_is_admitted_past_the_bound(client, plan, pool, tmp_path):
    """A run's recognizer is armed even while the pool is full (it waits, it is not refused)."""
    plans = client.app.state.plans
    gates = Gates(pool, tmp_path / "gates", MAX_PENDING)
    try:
        _wait_until(lambda: pool.pending >= MAX_PENDING, "the gates admitted")
        got: dict[str, Any] = {}
        row = client.app.state.store.plan(plan["id"])
        fresh = dataclasses.replace(plans.of_row(row), params=_params(client, plan, 5))
        t = threading.Thread(target=lambda: got.setdefault("r", plans.recognizer_for(fresh)))
        t.start()
        _wait_until(lambda: pool.pending == MAX_PENDING + 1, "the live simulation queued")
        assert "r" not in got
        gates.open()
        t.join(timeout=120)
    finally:
        gates.open()
    assert got["r"].thresholds.f_th1 > 0


def test_a_worker_dying_under_a_live_run_s_simulation_refuses_the_run_with_the_reason(
    client, plan, pool, tmp_path
):
    plans = client.app.state.plans  # type: ignore[attr-defined]
    row = client.app.state.store.plan(plan["id"])  # type: ignore[attr-defined]
    fresh = dataclasses.replace(plans.of_row(row), params=_params(client, plan, 6))
    got: dict[str, Any] = {}

    def arm() -> None:
        try:
            plans.recognizer_for(fresh)
        except Conflict as exc:
            got["refused"] = str(exc)

    _kill_the_worker_under(arm, pool, tmp_path, "the live simulation sent to the stopped worker")
    assert "the plan's simulation failed" in got["refused"]
    assert "worker stopped unexpectedly" in got["refused"]
    assert plans.recognizer_for(fresh).thresholds.f_th1 > 0  # and then it works


def test_a_closed_pool_refuses_late_jobs_until_started_again():
    """After the lifespan closed it, a job (a request still in flight) is refused, not given
    freshly started workers; the next lifespan's start opens it again."""
    small = ComputePool(workers=1, nice=0)
    try:
        assert small.run(worker_info)["pid"] > 0  # started on first use
        small.close()
        with pytest.raises(ComputeFailed, match="closed"):
            small.submit(worker_info)
        assert small.pids() == []
        small.start()
        assert small.run(worker_info)["pid"] in small.pids()
    finally:
        small.close()


def test_ctrl_c_in_the_terminal_leaves_the_workers_to_the_server():
    """SIGINT reaches the whole process group; the server closes its pool, the workers wait."""
    small = ComputePool(workers=1, nice=0)
    small.start()
    try:
        (pid,) = small.pids()
        os.kill(pid, signal.SIGINT)
        assert small.run(worker_info)["pid"] == pid  # the same worker, alive, answers
        assert small.restarts == 0
    finally:
        small.close()


def test_a_job_past_the_time_limit_is_stopped_with_its_worker_and_the_pool_goes_on(tmp_path):
    small = ComputePool(workers=1, nice=0, timeout_s=1.0)
    small.start()
    try:
        (before,) = small.pids()
        hung = small.submit(_gate, str(tmp_path))  # never opened: it would wait 120 s
        with pytest.raises(ComputeFailed, match=r"longer than 1 s .*BONEDRILL_COMPUTE_TIMEOUT_S"):
            hung.result(timeout=60)
        assert small.run(worker_info)["pid"] != before  # a fresh worker answers
        assert small.restarts == 1
        assert small.pending == 0
    finally:
        small.close()


def test_without_a_pool_the_same_routes_compute_in_process_with_the_same_answer(
    client, plan, phantom_scan, tmp_path
):
    """compute_workers=0 (the CLI, tests of the core): one code path, the same numbers."""
    body = _material(plan, 7)
    pooled = client.post(f"/api/plans/{plan['id']}/simulate", json=body)
    assert pooled.status_code == 200, pooled.text
    with TestClient(create_app(make_settings(tmp_path, compute_workers=0))) as local:
        local.headers.update(AUTH)
        assert local.app.state.compute is None  # type: ignore[attr-defined]
        scan = local.post("/api/scans/phantom", json={"seed": 1, "lateral_mm": 6.0}).json()
        assert scan["sha256"] == phantom_scan["sha256"]  # the same phantom
        mine = local.post(
            "/api/plans",
            json={
                "scan_id": scan["id"],
                "entry_mm": plan["entry_mm"],
                "target_mm": plan["target_mm"],
            },
        ).json()
        here = local.post(f"/api/plans/{mine['id']}/simulate", json=body)
        assert here.status_code == 200, here.text
        runs = local.app.state.sims.counts["runs"]  # type: ignore[attr-defined]
        png = local.get(f"/api/plans/{mine['id']}/force.png")
        assert png.status_code == 200
        assert png.content[:4] == b"\x89PNG"
        assert local.app.state.sims.counts["runs"] == runs  # type: ignore[attr-defined]
        points_here = local.get(f"/api/scans/{scan['id']}/points", params={"max_points": 999})
    some = {"max_points": 999}
    points_pooled = client.get(f"/api/scans/{phantom_scan['id']}/points", params=some)
    # the answer the worker built is, field for field, the one the server builds itself
    assert here.json() == pooled.json()
    assert points_here.status_code == 200, points_here.text
    assert points_here.content == points_pooled.content
    assert float(max(here.json()["force_N"])) > 1.0


@contextlib.contextmanager
def _statements(client: TestClient) -> Iterator[list[str]]:
    """The SQL statements the app's database runs inside the block."""
    engine = client.app.state.store.engine  # type: ignore[attr-defined]
    seen: list[str] = []

    def note(*args: Any) -> None:
        seen.append(args[2])

    event.listen(engine, "before_cursor_execute", note)
    try:
        yield seen
    finally:
        event.remove(engine, "before_cursor_execute", note)


@contextlib.contextmanager
def _thread_hops(monkeypatch: pytest.MonkeyPatch) -> Iterator[list[str]]:
    """What the app hands to a worker thread (``anyio.to_thread.run_sync``: FastAPI's and
    Starlette's thread pool, sync dependencies and routes included) inside the block."""
    seen: list[str] = []
    real = anyio.to_thread.run_sync

    async def counting(func: Callable[..., Any], *args: Any, **kwargs: Any) -> Any:
        seen.append(getattr(func, "__qualname__", repr(func)))
        return await real(func, *args, **kwargs)

    with monkeypatch.context() as m:
        m.setattr(anyio.to_thread, "run_sync", counting)
        yield seen


def test_a_known_plan_simulates_without_reading_the_database_until_it_is_deleted(
    client, phantom_scan, monkeypatch
):
    path = phantom_scan["ground_truth"]["default_path"]
    body = {
        "scan_id": phantom_scan["id"],
        "entry_mm": path["entry_mm"],
        "target_mm": path["target_mm"],
    }
    mine = client.post("/api/plans", json=body | {"name": "to delete"}).json()
    first = client.post(f"/api/plans/{mine['id']}/simulate", json=_material(mine, 11))
    assert first.status_code == 200, first.text
    with _statements(client) as seen, _thread_hops(monkeypatch) as hops:
        again = client.post(f"/api/plans/{mine['id']}/simulate", json=_material(mine, 12))  # miss
        hit = client.post(f"/api/plans/{mine['id']}/simulate", json=_material(mine, 11))
    assert again.status_code == hit.status_code == 200
    assert seen == []  # neither the plan nor its scan was read again
    # nor a thread used: the token check and the dependencies run on the event loop (a sync
    # dependency would take a hop through the thread pool each), the simulation in a worker
    assert hops == []
    assert hit.content == first.content  # the cached answer, byte for byte
    assert again.json()["force_N"] != first.json()["force_N"]  # another material, other forces
    # a rename changes what is kept of a plan elsewhere, never its parameters
    assert client.patch(f"/api/plans/{mine['id']}", json={"name": "renamed"}).status_code == 200
    assert client.post(f"/api/plans/{mine['id']}/simulate", json=_material(mine, 11)).content == (
        first.content
    )
    assert client.delete(f"/api/plans/{mine['id']}").status_code == 204
    gone = client.post(f"/api/plans/{mine['id']}/simulate", json=_material(mine, 11))
    assert gone.status_code == 404, gone.text
    assert mine["id"] in gone.json()["detail"]


def test_a_plan_deleted_with_its_scan_is_not_simulated_from_memory(client):
    scan = client.post("/api/scans/phantom", json={"seed": 4, "lateral_mm": 4.0}).json()
    path = scan["ground_truth"]["default_path"]
    mine = client.post(
        "/api/plans",
        json={"scan_id": scan["id"], "entry_mm": path["entry_mm"], "target_mm": path["target_mm"]},
    ).json()
    assert client.post(f"/api/plans/{mine['id']}/simulate", json={}).status_code == 200
    assert client.delete(f"/api/scans/{scan['id']}?cascade=true").status_code == 204
    gone = client.post(f"/api/plans/{mine['id']}/simulate", json={})
    assert gone.status_code == 404, gone.text


def _children(pid: int) -> set[int]:
    """Pids whose parent is ``pid`` (Linux /proc)."""
    out = set()
    for d in Path("/proc").iterdir():
        if d.name.isdigit():
            try:
                ppid = int((d / "stat").read_text().rsplit(")", 1)[1].split()[1])
            except (OSError, IndexError, ValueError):
                continue
            if ppid == pid:
                out.add(int(d.name))
    return out


def _alive(pid: int) -> bool:
    try:
        state = (Path("/proc") / str(pid) / "stat").read_text().rsplit(")", 1)[1].split()[0]
    except OSError:
        return False
    return state != "Z"


@pytest.mark.skipif(not Path("/proc/self/stat").exists(), reason="needs Linux /proc")
def test_no_worker_outlives_a_killed_server(live_server_factory):
    server = live_server_factory()
    assert server.proc is not None
    forkserver = _children(server.proc.pid)  # the forkserver and the resource tracker
    workers = {w for f in forkserver for w in _children(f)}
    assert len(workers) == 2, (forkserver, workers)  # started by the lifespan
    server.stop(kill=True)
    _wait_until(lambda: not any(_alive(p) for p in workers | forkserver), "the workers' exit")


def test_a_scan_is_built_in_a_worker_and_one_dying_under_it_leaves_nothing(client, pool, tmp_path):
    """A scan is parsed and indexed in a compute worker, so the server process never holds
    its index (nor its GIL and memory peak beside the live path); a worker killed under the
    build answers 503 and leaves no row, no scan directory and no staging directory."""
    store = client.app.state.store  # type: ignore[attr-defined]
    scans_before = {s["id"] for s in client.get("/api/scans").json()}
    dirs_before = {p.name for p in store.scans_dir.iterdir()}
    staging_before = {p.name for p in store.tmp_dir.iterdir()}
    spec = {"seed": 7, "lateral_mm": 4.0}
    out: dict[str, Any] = {}

    def request() -> None:
        out["r"] = client.post("/api/scans/phantom", json=spec)

    _kill_the_worker_under(request, pool, tmp_path, "the build sent to the stopped worker")
    assert out["r"].status_code == 503, out["r"].text
    assert "worker stopped unexpectedly" in out["r"].json()["detail"]
    assert {s["id"] for s in client.get("/api/scans").json()} == scans_before
    assert {p.name for p in store.scans_dir.iterdir()} == dirs_before
    assert {p.name for p in store.tmp_dir.iterdir()} == staging_before
    _wait_until(lambda: pool.pending == 0 and len(pool.pids()) == pool.workers, "the pool idle")

    made = client.post("/api/scans/phantom", json=spec)
    assert made.status_code == 201, made.text
    scan = made.json()
    assert scan["id"] not in store._indexes  # built in a worker, not here
    assert scan["n_points"] > 100_000
    path = scan["ground_truth"]["default_path"]
    plan = client.post(
        "/api/plans",
        json={"scan_id": scan["id"], "entry_mm": path["entry_mm"], "target_mm": path["target_mm"]},
    ).json()
    sim = client.post(f"/api/plans/{plan['id']}/simulate", json={}).json()
    # the phantom's two cortices and the cancellous bone between them, on the worker's index
    assert [la["kind"] for la in sim["layers"]] == ["cortical", "cancellous", "cortical"]
    assert sim["safety"]["stop_feasible"] is True


def test_the_display_subsample_is_made_in_a_worker_without_loading_the_index_here(client):
    """``GET /api/scans/{id}/points`` answers from a worker on the index's files: the server
    never loads the cloud (a subsample of millions of points and its JSON would hold its GIL
    beside the live path for seconds); the answer is the in-process one, point for point."""
    store = client.app.state.store  # type: ignore[attr-defined]
    scan = client.post("/api/scans/phantom", json={"seed": 8, "lateral_mm": 4.0}).json()
    r = client.get(f"/api/scans/{scan['id']}/points", params={"max_points": 20_000})
    assert r.status_code == 200, r.text
    assert scan["id"] not in store._indexes
    pts = r.json()
    assert pts["n_total"] == scan["n_points"]
    assert len(pts["points_mm"]) == len(pts["density"]) == 20_000
    # the same seeded subsample as the server would make itself, from the index it holds
    assert r.content == scan_jobs.points_json(store.index(scan["id"]), 20_000)
    lo, hi = (np.asarray(b) for b in scan["bounds_mm"])
    p = np.asarray(pts["points_mm"])
    assert np.all(p >= lo - 1e-3)
    assert np.all(p <= hi + 1e-3)
    assert 0.0 < min(pts["density"]) <= max(pts["density"]) == 1.0
    missing = client.get("/api/scans/nope/points")
    assert missing.status_code == 404, missing.text
