"""The persistence layer on PostgreSQL: the core API flow end to end, and a restart.

The database comes from ``BONEDRILL_TEST_DATABASE_URL`` (any ``postgresql+psycopg://`` URL);
without it, ``scripts/postgres.sh`` starts a throwaway cluster on 127.0.0.1 when Debian's
PostgreSQL binaries are installed, else the module is skipped with the reason.
"""

from __future__ import annotations

import json
import os
import subprocess
import uuid
from collections.abc import Iterator
from datetime import datetime
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from fastapi.testclient import TestClient

from app import schemas
from app.main import create_app
from services import wrench_sim
from tests.app.conftest import AUTH, TOKEN, make_settings

REPO_ROOT = Path(__file__).resolve().parents[2]
SCRIPT = REPO_ROOT / "scripts" / "postgres.sh"

pytest.importorskip("psycopg", reason="the postgres extra (psycopg) is not installed")


@pytest.fixture(scope="module")
def database_url(tmp_path_factory: pytest.TempPathFactory) -> Iterator[str]:
    url = os.environ.get("BONEDRILL_TEST_DATABASE_URL")
    if url:
        yield url
        return
    if subprocess.run(["bash", str(SCRIPT), "available"], check=False).returncode != 0:
        pytest.skip(
            "no PostgreSQL: set BONEDRILL_TEST_DATABASE_URL or install Debian's postgresql "
            "(scripts/postgres.sh install)"
        )
    pg_dir = tmp_path_factory.mktemp("pg") / "cluster"
    r = subprocess.run(
        ["bash", str(SCRIPT), "start", str(pg_dir)],
        capture_output=True,
        text=True,
        timeout=120,
        check=False,
    )
    if r.returncode != 0:
        pytest.fail(f"scripts/postgres.sh start failed:\n{r.stderr[-2000:]}")
    try:
        yield r.stdout.strip().splitlines()[-1]
    finally:
        subprocess.run(["bash", str(SCRIPT), "stop", str(pg_dir)], check=False, timeout=60)


@pytest.fixture(scope="module")
def pg_settings(database_url: str, tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    # a schema of its own per module run, so a shared database never mixes runs
    schema = f"t_{uuid.uuid4().hex[:12]}"
    sep = "&" if "?" in database_url else "?"
    url = f"{database_url}{sep}options=-csearch_path%3D{schema}"
    from sqlalchemy import create_engine, text

    engine = create_engine(database_url)
    with engine.begin() as conn:
        conn.execute(text(f'CREATE SCHEMA "{schema}"'))
    engine.dispose()
    return {"data_dir": tmp_path_factory.mktemp("pg-data"), "database_url": url}


def _client(pg: dict[str, Any]) -> TestClient:
    return TestClient(create_app(make_settings(pg["data_dir"], database_url=pg["database_url"])))


def test_the_store_really_is_on_postgresql(pg_settings: dict[str, Any]) -> None:
    with _client(pg_settings) as c:
        engine = c.app.state.store.engine  # type: ignore[attr-defined]
        assert engine.dialect.name == "postgresql"
        assert engine.dialect.driver == "psycopg"


def _aware(stamp: str) -> datetime:
    dt = datetime.fromisoformat(stamp)
    assert dt.tzinfo is not None, stamp
    return dt


def test_core_flow_phantom_plan_simulate_live_run(pg_settings: dict[str, Any]) -> None:
    with _client(pg_settings) as c:
        c.headers.update(AUTH)
        scan = c.post("/api/scans/phantom", json={"seed": 1, "lateral_mm": 6.0})
        assert scan.status_code == 201, scan.text
        scan_body = scan.json()
        assert scan_body["ground_truth"]["layers"][0].startswith("B1")  # JSON column
        path = scan_body["ground_truth"]["default_path"]
        r = c.post(
            "/api/plans",
            json={
                "scan_id": scan_body["id"],
                "entry_mm": path["entry_mm"],
                "target_mm": path["target_mm"],
                "drill": {"feed_mm_s": 2.5},
                "recognition": {"stall_timeout_s": 10.0},  # no fake stall on a loaded machine
            },
        )
        assert r.status_code == 201, r.text
        plan = r.json()
        _aware(plan["created_at"])
        assert c.get(f"/api/plans/{plan['id']}").json() == plan
        sim = c.post(f"/api/plans/{plan['id']}/simulate").json()
        assert all(sim["boundaries_mm"][b] is not None for b in ("B1", "B2", "B3", "B4"))
        assert sim["boundaries_mm"] == pytest.approx(plan["simulation_summary"]["boundaries_mm"])

        # a live run: the wrench simulator's samples over the websocket, in batches
        app: Any = c.app
        result = app.state.sims.get(
            app.state.store.index(scan_body["id"]),
            scan_body["id"],
            schemas.PlanParams.model_validate(
                {k: plan[k] for k in schemas.PlanParams.model_fields}
            ),
        )
        samples = list(wrench_sim.simulate_wrench(result, rate_hz=1000.0, seed=2))
        answers = []
        with c.websocket_connect(f"/api/plans/{plan['id']}/live?token={TOKEN}") as ws:
            for i in range(0, len(samples), 250):
                batch = [
                    {"t": s.t_s, "depth_mm": s.depth_mm, "wrench": list(s.wrench)}
                    for s in samples[i : i + 250]
                ]
                ws.send_text(json.dumps({"samples": batch}))
                answers.append(json.loads(ws.receive_text()))
            ws.send_text(json.dumps({"t": 0.0, "wrench": [0, 0, 0, 0, 0, 0]}))  # time backwards
            bad = json.loads(ws.receive_text())
        assert "error" in bad
        assert all("error" not in a for a in answers)
        run_id = answers[-1]["run_id"]
        assert answers[-1]["n_samples"] == len(samples)
        assert answers[-1]["stop"] is True

        run = c.get(f"/api/runs/{run_id}", params={"wrench": True}).json()
        assert run["n_samples"] == len(samples)
        assert run["stop"] is True  # boolean column
        assert isinstance(run["stop"], bool)
        assert run["reason"]
        _aware(run["created_at"])
        assert _aware(run["updated_at"]) >= _aware(run["created_at"])
        assert [t["state"] for t in run["transitions"] if t["kind"] == "state"] == [2, 3, 4, 5]
        assert [t["kind"] for t in run["transitions"]].count("stop") == 1
        np.testing.assert_allclose(run["samples"]["t_s"], [s.t_s for s in samples], atol=0)
        np.testing.assert_allclose(run["samples"]["wrench"], [s.wrench for s in samples], atol=0)
        predicted = plan["simulation_summary"]["predicted_switch_mm"]
        for name in ("P_s2", "P_s3", "P_s4", "P_s5"):
            assert abs(run["switch_positions"][name] - predicted[name]) < 0.3, name
        assert run["accuracy"] is not None
        runs = c.get(f"/api/plans/{plan['id']}/runs").json()
        assert [r["id"] for r in runs] == [run_id]

        # export -> import of the plan keeps it identical (datetime with tz, JSON columns)
        doc = c.get(f"/api/plans/{plan['id']}/export").json()
        doc["plan"]["id"] = uuid.uuid4().hex
        imported = c.post("/api/plans/import", json=doc)
        assert imported.status_code == 201, imported.text
        again = c.get(f"/api/plans/{doc['plan']['id']}/export").json()
        assert again == doc
        pg_settings["run"] = run
        pg_settings["plan"] = plan


def test_runs_survive_a_restart_and_resume(pg_settings: dict[str, Any]) -> None:
    if "run" not in pg_settings:
        pytest.skip("needs the core flow's run")
    before, plan = pg_settings["run"], pg_settings["plan"]
    with _client(pg_settings) as c:
        c.headers.update(AUTH)
        after = c.get(f"/api/runs/{before['id']}", params={"wrench": True}).json()
        assert after["n_samples"] == before["n_samples"]
        assert after["switch_positions"] == before["switch_positions"]
        assert after["transitions"] == before["transitions"]
        assert after["samples"] == before["samples"]
        # resuming replays the stored samples into the recognizer: same state, same stop
        url = f"/api/plans/{plan['id']}/live?token={TOKEN}&run_id={before['id']}"
        t_next = before["samples"]["t_s"][-1] + 0.001
        with c.websocket_connect(url) as ws:
            ws.send_text(json.dumps({"t": t_next, "wrench": [0.0, 0.0, 0.0, 0.0, 0.0, 0.0]}))
            ans = json.loads(ws.receive_text())
        assert ans["run_id"] == before["id"]
        assert ans["n_samples"] == before["n_samples"] + 1
        assert ans["stop"] is True
        assert ans["switch_positions"] == pytest.approx(before["switch_positions"])
        # the registration's JSON matrix on the same database
        image = [[0, 0, 0], [10, 0, 0], [0, 10, 0], [0, 0, 10]]
        bone = [[p[0] + 1.0, p[1] - 2.0, p[2] + 3.0] for p in image]
        r = c.post(
            "/api/registration",
            json={"image_points": image, "bone_points": bone, "plan_id": plan["id"]},
        )
        assert r.status_code == 200, r.text
        got = c.get(f"/api/plans/{plan['id']}").json()
        np.testing.assert_allclose(
            np.asarray(got["bone_T_image"])[:3, 3], [1.0, -2.0, 3.0], atol=1e-9
        )
