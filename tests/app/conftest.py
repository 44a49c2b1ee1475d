"""API fixtures: an app on a temporary data directory with a known token."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
from fastapi.testclient import TestClient

from app.config import Settings
from app.main import create_app

TOKEN = "test-token-0123456789"
AUTH = {"Authorization": f"Bearer {TOKEN}"}


def make_settings(data_dir: Path, **kw: Any) -> Settings:
    """Test settings; live sessions unthrottled: tests replay streams at CPU speed, not a
    robot's rate (the rate limit's own tests set ``live_rate_hz``)."""
    base: dict[str, Any] = {
        "token": TOKEN,
        "demo": False,
        "viser_port": 0,
        "max_upload_mb": 20,
        "live_rate_hz": 1e6,
    }
    return Settings(data_dir=data_dir, **(base | kw))


@pytest.fixture(scope="module")
def data_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return tmp_path_factory.mktemp("data")


@pytest.fixture(scope="module")
def client(data_dir: Path) -> Iterator[TestClient]:
    with TestClient(create_app(make_settings(data_dir))) as c:
        c.headers.update(AUTH)
        yield c


@pytest.fixture(scope="module")
def phantom_scan(client: TestClient) -> dict[str, Any]:
    r = client.post("/api/scans/phantom", json={"seed": 1, "lateral_mm": 6.0})
    assert r.status_code == 201, r.text
    return r.json()


@pytest.fixture(scope="module")
def plan(client: TestClient, phantom_scan: dict[str, Any]) -> dict[str, Any]:
    path = phantom_scan["ground_truth"]["default_path"]
    r = client.post(
        "/api/plans",
        json={
            "scan_id": phantom_scan["id"],
            "entry_mm": path["entry_mm"],
            "target_mm": path["target_mm"],
        },
    )
    assert r.status_code == 201, r.text
    return r.json()
