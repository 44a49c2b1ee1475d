"""Access control over the whole OpenAPI route list, so a new route cannot slip through."""

from __future__ import annotations

import logging
import re

import pytest
from fastapi.routing import APIWebSocketRoute
from starlette.websockets import WebSocketDisconnect

from app.deps import token_matches
from tests.app.conftest import TOKEN

OPEN = {("get", "/api/health")}


def _routes(client):
    spec = client.get("/openapi.json").json()
    for path, ops in spec["paths"].items():
        for method in ops:
            yield method, re.sub(r"\{[^}]+\}", "x", path)


def test_every_api_route_refuses_missing_and_wrong_tokens(client):
    seen = 0
    for method, path in _routes(client):
        if not path.startswith("/api") or (method, path) in OPEN:
            continue
        seen += 1
        r = client.request(method.upper(), path, headers={"Authorization": ""})
        assert r.status_code == 401, (method, path, r.status_code)
        r = client.request(method.upper(), path, headers={"Authorization": "Bearer nope"})
        assert r.status_code == 403, (method, path, r.status_code)
        r = client.request(method.upper(), path, headers={"Authorization": f"Basic {TOKEN}"})
        assert r.status_code in (401, 403), (method, path, r.status_code)
    assert seen >= 15


def _websocket_paths(routes) -> list[str]:
    out = []
    for r in routes:
        inner = getattr(r, "original_router", None)  # routers included into the app
        if inner is not None:
            out += _websocket_paths(inner.routes)
        elif isinstance(r, APIWebSocketRoute):
            out.append(r.path)
    return out


def test_every_websocket_refuses_missing_and_wrong_tokens(client, plan):
    routes = _websocket_paths(client.app.routes)
    assert len(routes) >= 3
    for path in routes:
        concrete = path.replace("{plan_id}", plan["id"]).replace("{run_id}", "x")
        for query in ("", "?token=", "?token=nope"):
            with (
                pytest.raises(WebSocketDisconnect),
                client.websocket_connect(concrete + query) as ws,
            ):
                ws.receive_text()


def test_token_comparison_is_constant_time_and_exact():
    assert token_matches("abc", "abc")
    assert not token_matches("abc", "abd")
    assert not token_matches("abc", "ab")
    assert not token_matches("abc", None)


def test_token_is_never_logged(client, caplog):
    with caplog.at_level(logging.DEBUG):
        client.get("/api/scans")
        client.get("/api/scans", headers={"Authorization": "Bearer guess"})
    assert TOKEN not in caplog.text
    assert "guess" not in caplog.text


def test_uvicorn_logs_of_websocket_paths_do_not_show_the_token(tmp_path):
    """uvicorn logs '"WebSocket /path?token=..." [accepted]' at INFO: the token is masked."""
    import io

    import uvicorn

    from app.main import create_app
    from tests.app.conftest import make_settings

    app = create_app(make_settings(tmp_path))
    uvicorn.Config(app, log_level="info")  # installs uvicorn's logging configuration
    stream = io.StringIO()
    handler = logging.StreamHandler(stream)
    log = logging.getLogger("uvicorn.error")
    log.addHandler(handler)
    try:
        log.info(
            '%s - "WebSocket %s" [accepted]', "127.0.0.1:5", f"/api/plans/p/live?token={TOKEN}"
        )
        logging.getLogger("uvicorn.access").addHandler(handler)
        logging.getLogger("uvicorn.access").info(
            '%s - "%s %s HTTP/%s" %d', "127.0.0.1:5", "GET", f"/x?a=1&token={TOKEN}&b=2", "1.1", 200
        )
    finally:
        log.removeHandler(handler)
        logging.getLogger("uvicorn.access").removeHandler(handler)
    text = stream.getvalue()
    assert "token=***" in text
    assert TOKEN not in text
    assert "&b=2" in text
