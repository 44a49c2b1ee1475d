"""Access control over the whole OpenAPI route list, so a new route cannot slip through."""

from __future__ import annotations

import hmac
import io
import json
import logging
import math
import re
import uuid

import numpy as np
import pytest
from fastapi.routing import APIWebSocketRoute
from fastapi.testclient import TestClient
from starlette.websockets import WebSocketDisconnect

from app.deps import token_matches
from app.main import create_app
from tests.app.conftest import AUTH, TOKEN, make_settings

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


def test_token_comparison_is_exact():
    assert token_matches("abc", "abc")
    assert not token_matches("abc", "abd")
    assert not token_matches("abc", "ab")
    assert not token_matches("abc", None)


def test_every_token_check_is_decided_by_hmac_compare_digest(client, plan, monkeypatch):
    """Constant time: the HTTP and websocket checks go through ``hmac.compare_digest`` (whose
    time does not depend on where the strings differ) and through nothing else: forcing its
    answer forces theirs, whatever the token."""
    calls: list[tuple[bytes, bytes]] = []
    verdict = {"value": True}

    def spy(a: bytes, b: bytes) -> bool:
        calls.append((a, b))
        return verdict["value"]

    monkeypatch.setattr(hmac, "compare_digest", spy)
    live = f"/api/plans/{plan['id']}/live"
    # compare_digest says "equal": a wrong token of another length is let in
    assert client.get("/api/scans", headers={"Authorization": "Bearer nope"}).status_code == 200
    assert calls == [(TOKEN.encode(), b"nope")]
    with client.websocket_connect(live + "?token=nope") as ws:
        ws.send_json({"t": 0.0, "depth_mm": -1.0, "wrench": [0.0, 0.0, 0.05, 0.0, 0.0, 0.0]})
        assert "run_id" in ws.receive_json()
    assert calls[-1] == (TOKEN.encode(), b"nope")
    # compare_digest says "different": the right token is refused
    verdict["value"] = False
    calls.clear()
    assert client.get("/api/scans").status_code == 403
    assert calls == [(TOKEN.encode(), TOKEN.encode())]
    with (
        pytest.raises(WebSocketDisconnect),
        client.websocket_connect(live + f"?token={TOKEN}") as ws,
    ):
        ws.receive_text()
    assert calls[-1] == (TOKEN.encode(), TOKEN.encode())


def test_token_is_never_logged(client, caplog):
    with caplog.at_level(logging.DEBUG):
        client.get("/api/scans")
        client.get("/api/scans", headers={"Authorization": "Bearer guess"})
    assert TOKEN not in caplog.text
    assert "guess" not in caplog.text


def test_uvicorn_logs_of_websocket_paths_do_not_show_the_token(tmp_path):
    """uvicorn logs '"WebSocket /path?token=..." [accepted]' at INFO: the token is masked."""

    import uvicorn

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


# --- the token in every spelling of its query parameter -------------------------------------

SPELLINGS = ["token", "%74oken", "to%6Ben", "%74%6F%6B%65%6E", "TOKEN", "tok%65n"]


@pytest.mark.parametrize("key", SPELLINGS)
def test_token_is_masked_in_every_spelling_of_its_parameter(key):
    from starlette.datastructures import QueryParams

    from app.main import RedactTokens

    query = f"run_id=7&{key}={TOKEN}&b=2"
    # what the server reads (the live websockets read ?token= through starlette's parser)
    accepted = QueryParams(query).get("token") == TOKEN
    assert accepted == (key != "TOKEN"), key
    record = logging.LogRecord(
        "uvicorn.error",
        logging.INFO,
        __file__,
        1,
        '%s - "WebSocket %s" [accepted]',
        ("127.0.0.1:5", f"/api/plans/p/live?{query}"),
        None,
    )
    RedactTokens().filter(record)
    text = record.getMessage()
    assert TOKEN not in text, text
    assert f"{key}=***" in text
    assert "run_id=7" in text
    assert "&b=2" in text


def test_a_percent_encoded_token_key_opens_the_websocket_and_is_not_logged(client, plan, caplog):
    with (
        caplog.at_level(logging.DEBUG),
        client.websocket_connect(f"/api/plans/{plan['id']}/watch?%74oken={TOKEN}") as ws,
    ):
        logging.getLogger("uvicorn.error").info(
            '%s - "WebSocket %s" [accepted]', "1.2.3.4:5", f"/x?%74oken={TOKEN}"
        )
        assert ws  # the handshake was accepted: the server reads %74oken as token
    assert TOKEN not in caplog.text


# --- security headers ------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("path", "auth"),
    [
        ("/", False),
        ("/index.html", False),
        ("/app.js", False),
        ("/vendor/plotly.min.js", False),
        ("/api/health", False),
        ("/api/scans", True),
        ("/api/scans", False),  # 401
        ("/api/plans/0123456789abcdef0123456789abcdef", True),  # 404
    ],
)
def test_security_headers_on_the_page_and_the_api(client, path, auth):
    headers = None if auth else {"Authorization": ""}
    r = client.get(path, headers=headers)
    assert r.status_code in (200, 401, 404), (path, r.status_code)
    csp = r.headers["content-security-policy"]
    assert "frame-ancestors 'none'" in csp
    assert "script-src 'self';" in csp, "no inline or foreign script may run on the page"
    assert "object-src 'none'" in csp
    assert r.headers["x-frame-options"] == "DENY"
    assert r.headers["x-content-type-options"] == "nosniff"
    assert r.headers["referrer-policy"] == "no-referrer"


def test_the_api_docs_keep_a_policy_that_lets_them_load(client):
    r = client.get("/docs")
    assert r.status_code == 200
    csp = r.headers["content-security-policy"]
    assert "'unsafe-inline'" in csp
    assert "frame-ancestors 'none'" in csp
    assert r.headers["x-frame-options"] == "DENY"


def test_a_413_refusal_carries_the_headers_too(tmp_path):

    with TestClient(create_app(make_settings(tmp_path, max_upload_mb=1))) as c:
        r = c.post("/api/scans", content=b"\0" * (2 * 1024 * 1024), headers=AUTH)
        assert r.status_code == 413
        assert r.headers["x-frame-options"] == "DENY"
        assert "frame-ancestors 'none'" in r.headers["content-security-policy"]


# --- Content-Disposition ----------------------------------------------------------------------


@pytest.mark.parametrize(
    "name",
    [
        "plan-0123456789abcdef0123456789abcdef.json",
        'plan-a"; filename="evil.exe.json',
        "plan-a\r\nSet-Cookie: x=1.json",
        "plan-\x00nul.json",
        "plan-\u00e9t\u00e9-\u8f74.json",
        "plan-" + "x" * 5000 + ".json",
    ],
)
def test_content_disposition_cannot_be_broken_by_the_name(name):
    from urllib.parse import unquote

    from app.http import content_disposition

    value = content_disposition(name)
    assert value.isascii()
    assert not any(c in value for c in "\r\n\x00")
    assert value.count("filename=") == 1
    assert value.count("filename*=") == 1
    fallback = re.fullmatch(r'attachment; filename="([A-Za-z0-9._-]+)"; filename\*=(.*)', value)
    assert fallback is not None, value
    assert len(fallback[1]) <= 200
    assert fallback[2].startswith("UTF-8''")
    assert unquote(fallback[2][len("UTF-8''") :], encoding="utf-8") == name


def test_export_names_the_download_after_the_plan(client, plan):
    r = client.get(f"/api/plans/{plan['id']}/export")
    assert r.status_code == 200
    want = f"plan-{plan['id']}.json"
    assert r.headers["content-disposition"] == (
        f"attachment; filename=\"{want}\"; filename*=UTF-8''{want}"
    )


# --- plan import trusts nothing ---------------------------------------------------------------


def _exported(client, plan) -> dict:
    d = client.get(f"/api/plans/{plan['id']}/export").json()
    d["plan"]["id"] = uuid.uuid4().hex  # a new plan on the same scan
    return d


@pytest.mark.parametrize(
    "bad_id",
    [
        "a" * 31 + "\r\n",
        "a" * 31 + "\x00",
        "\u00e9" * 32,
        'a"b' + "c" * 29,
        "a" * 5000,
        "A" * 32,
        "",
        "0123456789abcdef" * 2 + "0",
    ],
)
def test_import_refuses_an_id_that_is_not_32_hex_digits(client, plan, bad_id):
    d = _exported(client, plan)
    d["plan"]["id"] = bad_id
    r = client.post("/api/plans/import", json=d)
    assert r.status_code == 422, r.text
    assert "plan.id must be 32 lowercase hex digits" in r.json()["detail"]
    assert len(r.json()["detail"]) < 500
    before = {p["id"] for p in client.get("/api/plans").json()}
    assert bad_id not in before


def test_import_refuses_a_bad_scan_id(client, plan):
    d = _exported(client, plan)
    d["plan"]["scan_id"] = "../" + plan["scan_id"]
    r = client.post("/api/plans/import", json=d)
    assert r.status_code == 422
    assert "plan.scan_id must be 32 lowercase hex digits" in r.json()["detail"]


def _rigid(angle_deg: float, t: tuple[float, float, float]) -> list[list[float]]:
    a = np.radians(angle_deg)
    m = np.eye(4)
    m[:3, :3] = [[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]]
    m[:3, 3] = t
    return m.tolist()


def test_import_accepts_a_rigid_registration_and_keeps_it(client, plan):
    d = _exported(client, plan)
    d["plan"]["bone_T_image"] = _rigid(30.0, (10.0, -5.0, 2.0))
    d["plan"]["registration"] = {"fre_mm": 0.12, "residuals_mm": [0.1] * 1000, "n_fiducials": 1000}
    r = client.post("/api/plans/import", json=d)
    assert r.status_code == 201, r.text
    np.testing.assert_allclose(r.json()["bone_T_image"], d["plan"]["bone_T_image"], atol=1e-12)
    assert r.json()["registration"] == d["plan"]["registration"]


@pytest.mark.parametrize(
    ("transform", "words"),
    [
        (lambda m: m @ np.diag([2.0, 2.0, 2.0, 1.0]), "not rigid"),  # scaling
        (
            lambda m: m @ np.array([[1, 0.1, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1.0]]),
            "not rigid",
        ),
        (lambda m: m @ np.diag([1.0, 1.0, -1.0, 1.0]), "reflection"),
        (lambda m: m + np.array([[0] * 4] * 3 + [[0, 0, 0.5, 0]]), "last row must be 0 0 0 1"),
    ],
    ids=["scaled", "sheared", "reflected", "projective"],
)
def test_import_refuses_a_transform_that_is_not_rigid(client, plan, transform, words):
    d = _exported(client, plan)
    d["plan"]["bone_T_image"] = transform(np.asarray(_rigid(30.0, (1.0, 2.0, 3.0)))).tolist()
    r = client.post("/api/plans/import", json=d)
    assert r.status_code == 422, r.text
    assert words in r.json()["detail"]


def test_import_refuses_a_huge_or_non_finite_registration_field(client, plan):
    d = _exported(client, plan)
    d["plan"]["registration"] = {"junk": "x" * 2_000_000}
    r = client.post("/api/plans/import", json=d)
    assert r.status_code == 422, r.text
    assert "at most 65536" in r.json()["detail"]
    d["plan"]["registration"] = {"fre_mm": 0.1}
    text = json.dumps(d).replace('"fre_mm": 0.1', '"fre_mm": NaN')
    r = client.post("/api/plans/import", content=text, headers={"content-type": "application/json"})
    assert r.status_code == 422, r.text
    assert "plan.registration.fre_mm holds a non-finite number" in r.json()["detail"]


# --- bounded work: the path length ------------------------------------------------------------


def test_a_path_longer_than_300_mm_is_refused_with_its_length(client, plan):
    body = {"scan_id": plan["scan_id"], "entry_mm": [0, 0, 0], "target_mm": [0, 300.5, 0]}
    r = client.post("/api/plans", json=body)
    assert r.status_code == 422, r.text
    assert "300.5 mm long; at most 300 mm" in r.json()["detail"]
    d = _exported(client, plan)
    d["plan"]["target_mm"] = [0.0, 0.0, 400.0]
    d["plan"]["entry_mm"] = [0.0, 0.0, 0.0]
    assert client.post("/api/plans/import", json=d).status_code == 422


def test_the_path_cap_is_exactly_300_mm():
    from app import schemas

    ok = schemas.PlanParams(entry_mm=[1, 2, 3], target_mm=[1, 2, 303])
    assert math.dist(ok.entry_mm, ok.target_mm) == pytest.approx(300.0)
    with pytest.raises(ValueError, match="300.0 mm long"):
        schemas.PlanParams(entry_mm=[1, 2, 3], target_mm=[1, 2, 303.01])


@pytest.mark.parametrize(
    ("method", "path"),
    [
        ("get", "/api/scans"),
        ("post", "/api/scans/phantom"),
        ("get", "/api/plans"),
        ("post", "/api/registration"),
        ("get", "/api/runs/x"),
    ],
)
def test_token_missing_401_wrong_403(client, method, path):
    r = getattr(client, method)(path, headers={"Authorization": ""})
    assert r.status_code == 401
    assert "bearer" in r.json()["detail"].lower()
    r = getattr(client, method)(path, headers={"Authorization": "Bearer wrong"})
    assert r.status_code == 403


def test_websocket_token_checked(client, plan):
    from starlette.websockets import WebSocketDisconnect

    with (
        pytest.raises(WebSocketDisconnect),
        client.websocket_connect(f"/api/plans/{plan['id']}/live"),
    ):
        pass
    with (
        pytest.raises(WebSocketDisconnect),
        client.websocket_connect(f"/api/plans/{plan['id']}/live?token=wrong"),
    ):
        pass
    with client.websocket_connect(f"/api/plans/{plan['id']}/live?token={TOKEN}") as ws:
        ws.send_json({"t": 0.0, "depth_mm": -1.0, "wrench": [0, 0, 0, 0, 0, 0]})
        assert ws.receive_json()["state"] == 1
