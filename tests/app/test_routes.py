"""Across the routers: the OpenAPI document lists every api.md route, unknown ids are 404
naming the id. Moved from tests/app/test_api.py."""

from __future__ import annotations


def test_openapi_documents_every_route(client):
    spec = client.get("/openapi.json").json()
    paths = spec["paths"]
    for p in (
        "/api/health",
        "/api/scans",
        "/api/scans/phantom",
        "/api/scans/{scan_id}",
        "/api/scans/{scan_id}/points",
        "/api/plans",
        "/api/plans/{plan_id}",
        "/api/plans/{plan_id}/simulate",
        "/api/plans/{plan_id}/force.png",
        "/api/plans/{plan_id}/identify",
        "/api/plans/{plan_id}/export",
        "/api/plans/import",
        "/api/registration",
        "/api/plans/{plan_id}/demo-run",
        "/api/plans/{plan_id}/runs",
        "/api/runs/{run_id}",
    ):
        assert p in paths, p
    assert "HTTPBearer" in spec["components"]["securitySchemes"]


def test_unknown_ids_are_404(client):
    for path in (
        "/api/scans/nope",
        "/api/plans/nope",
        "/api/runs/nope",
        "/api/plans/nope/force.png",
    ):
        r = client.get(path)
        assert r.status_code == 404, path
        assert "nope" in r.json()["detail"]
    r = client.post(
        "/api/plans", json={"scan_id": "nope", "entry_mm": [0, 0, 0], "target_mm": [0, 0, 1]}
    )
    assert r.status_code == 404
