"""The 3D viewer behind the token (the app's /viewer/ proxy) and one planner per browser.

A real uvicorn serves the app with its viser server on a free loopback port. "Browsers" here
are websocket clients that speak viser's protocol as far as a session needs (the camera
message that makes viser call ``on_client_connect``, then reading whatever it sends); the
real browser is in tests/e2e/test_viewer_sessions.py.
"""

from __future__ import annotations

import socket
import threading
import time
from collections.abc import Iterator
from typing import Any

import httpx
import msgspec
import numpy as np
import pytest
import viser
from viser import _messages as viser_messages
from websockets.exceptions import ConnectionClosed, InvalidStatus
from websockets.sync.client import ClientConnection, connect

from app.main import VIEWER_CSP
from app.serving import uvicorn_options
from app.viewer import ViewerHandle
from app.viewer.planner import CUT_AXES, NEW_PLAN, Session
from app.viewer.proxy import COOKIE, SESSION_S, cookie_valid, session_cookie
from tests.app.conftest import AUTH, TOKEN, app_in_thread, wait_until

PROTOCOL = f"viser-v{viser.__version__}"


class FakeBrowser:
    """A websocket client of viser: sends one camera message, then reads everything."""

    def __init__(self, url: str, *, cookie: str | None = None, origin: str | None = None):
        headers = {"Cookie": f"{COOKIE}={cookie}"} if cookie else {}
        self.ws: ClientConnection = connect(
            url,
            subprotocols=[PROTOCOL],  # type: ignore[list-item]
            additional_headers=headers,
            origin=origin,  # type: ignore[arg-type]
            max_size=None,
            open_timeout=10,
        )
        self.n_bytes = 0
        self.closed = threading.Event()
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()
        camera = viser_messages.ViewerCameraMessage(
            wxyz=(1.0, 0.0, 0.0, 0.0),
            position=(0.0, 0.0, 50.0),
            fov=1.0,
            near=0.01,
            far=1000.0,
            image_height=600,
            image_width=800,
            look_at=(0.0, 0.0, 0.0),
            up_direction=(0.0, 0.0, 1.0),
        )
        self.ws.send(msgspec.msgpack.encode(camera.as_serializable_dict()))

    def _read(self) -> None:
        try:
            for msg in self.ws:
                self.n_bytes += len(msg)
        except ConnectionClosed:
            pass
        finally:
            self.closed.set()

    def close(self) -> None:
        self.ws.close()
        self._reader.join(timeout=10)


@pytest.fixture(scope="module")
def served(tmp_path_factory: pytest.TempPathFactory) -> Iterator[tuple[str, Any]]:
    """The app (viser on) on a real uvicorn; a small phantom and one plan through it."""
    with app_in_thread(  # as `bonedrill serve` runs it
        tmp_path_factory.mktemp("viewer-proxy"),
        demo=False,
        viewer_max_points=20_000,
        **uvicorn_options(),
    ) as served:
        yield served


@pytest.fixture(scope="module")
def base(served: tuple[str, Any]) -> str:
    return served[0]


@pytest.fixture(scope="module")
def viewer(served: tuple[str, Any]) -> ViewerHandle:
    handle: ViewerHandle = served[1].state.viewer
    return handle


@pytest.fixture(scope="module")
def api(base: str) -> Iterator[httpx.Client]:
    with httpx.Client(base_url=base, headers=AUTH, timeout=60) as c:
        yield c


@pytest.fixture(scope="module")
def scans(api: httpx.Client) -> list[dict[str, Any]]:
    out = []
    for seed in (1, 2):
        r = api.post("/api/scans/phantom", json={"seed": seed, "lateral_mm": 6.0})
        assert r.status_code == 201, r.text
        out.append(r.json())
    return out


@pytest.fixture(scope="module")
def plan(api: httpx.Client, scans: list[dict[str, Any]]) -> dict[str, Any]:
    path = scans[0]["ground_truth"]["default_path"]
    body = {"scan_id": scans[0]["id"], "name": "proxy plan", **path}
    r = api.post("/api/plans", json=body)
    assert r.status_code == 201, r.text
    return r.json()


@pytest.fixture(scope="module")
def cookie(api: httpx.Client) -> str:
    r = api.post("/api/viewer/session")
    assert r.status_code == 200, r.text
    return r.cookies[COOKIE]


def _ws_url(base: str, path: str) -> str:
    return base.replace("http://", "ws://") + path


def _browser(
    base: str, path: str, cookie: str, viewer: ViewerHandle
) -> tuple[FakeBrowser, Session]:
    """A browser through the proxy at ``path``, and the session the viewer opened for it."""
    before = set(viewer.planner.sessions)
    b = FakeBrowser(_ws_url(base, path), cookie=cookie, origin=base)
    new = wait_until(
        lambda: set(viewer.planner.sessions) - before, what="a session for the browser"
    )
    (client_id,) = new
    return b, viewer.planner.session(client_id)


# --- the session cookie ----------------------------------------------------------------------


def test_session_cookie_is_signed_with_the_token_and_expires():
    now = 1_700_000_000.0
    value = session_cookie(TOKEN, now=now)
    assert cookie_valid(TOKEN, value, now=now + SESSION_S - 1)
    assert not cookie_valid(TOKEN, value, now=now + SESSION_S + 1)  # expired
    assert not cookie_valid("another-token-0123456789", value, now=now)
    expires, sig = value.split(".")
    assert not cookie_valid(TOKEN, f"{int(expires) + 3600}.{sig}", now=now)  # extended by hand
    for bad in ("", "x", ".", "abc.def", f"{expires}.", None):
        assert not cookie_valid(TOKEN, bad, now=now)


def test_the_page_gets_the_cookie_from_an_authenticated_call(base: str, viewer: ViewerHandle):
    with httpx.Client(base_url=base) as c:
        assert c.post("/api/viewer/session").status_code == 401
        r = c.post("/api/viewer/session", headers=AUTH)
    assert r.status_code == 200, r.text
    assert r.json() == {"url": "/viewer/", "running": True, "expires_in_s": SESSION_S}
    set_cookie = r.headers["set-cookie"]
    assert set_cookie.startswith(f"{COOKIE}=")
    attrs = {a.strip().split("=")[0].lower(): a for a in set_cookie.split(";")[1:]}
    assert {"httponly", "samesite", "path", "max-age"} <= set(attrs)
    assert attrs["samesite"].strip().lower() == "samesite=strict"
    assert attrs["path"].strip() == "Path=/viewer"
    assert "secure" not in attrs  # plain http here; https answers add Secure
    assert cookie_valid(TOKEN, r.cookies[COOKIE])


# --- HTTP ------------------------------------------------------------------------------------


def test_viewer_page_is_refused_without_the_token(base: str, viewer: ViewerHandle):
    forged = f"{int(time.time()) + 3600}.{'0' * 64}"
    with httpx.Client(base_url=base) as c:
        for path in ("/viewer/", "/viewer/plan/abc/", "/viewer/index.html"):
            r = c.get(path)
            assert r.status_code == 401, path
            assert "access token" in r.text
            assert "<html" not in r.text.lower()
    with httpx.Client(base_url=base, cookies={COOKIE: forged}) as c:
        r = c.get("/viewer/")
        assert r.status_code == 401
    with httpx.Client(base_url=base) as c:
        r = c.get("/viewer/", headers={"Authorization": "Bearer wrong-token"})
        assert r.status_code == 401
        r = c.get("/viewer/", params={"token": "wrong-token"})
        assert r.status_code == 403
        assert COOKIE not in r.cookies


def test_token_in_the_address_sets_the_cookie_and_is_dropped(base: str, plan: dict[str, Any]):
    with httpx.Client(base_url=base) as c:
        r = c.get("/viewer/", params={"token": TOKEN, "plan": plan["id"]})
        assert r.status_code == 303
        assert r.headers["location"] == f"/viewer/plan/{plan['id']}/"
        assert TOKEN not in r.headers["location"]
        assert cookie_valid(TOKEN, r.cookies[COOKIE])
        page = c.get(r.headers["location"])  # the client keeps the cookie
    assert page.status_code == 200
    assert "<title>Viser</title>" in page.text
    assert page.headers["content-security-policy"] == VIEWER_CSP
    assert page.headers["x-frame-options"] == "DENY"
    assert page.headers["cache-control"] == "no-store"


def test_viewer_page_through_the_proxy_is_vipers_page(base: str, viewer: ViewerHandle, cookie: str):
    direct = httpx.get(viewer.url + "/", timeout=30)
    with httpx.Client(base_url=base, cookies={COOKIE: cookie}) as c:
        r = c.get("/viewer/")
        gz = c.get("/viewer/", headers={"Accept-Encoding": "gzip"})
        bare = c.get("/viewer", params={"plan": "abc"})
        to_path = c.get("/viewer/", params={"plan": "abc", "darkMode": ""})
        bad = c.get("/viewer/", params={"plan": "../x"})
        with_bearer = httpx.get(f"{base}/viewer/", headers=AUTH)
    assert r.status_code == 200
    assert r.content == direct.content
    assert gz.headers["content-encoding"] == "gzip"
    assert gz.content == direct.content  # httpx decodes: the same page
    assert bare.status_code == 307
    assert bare.headers["location"] == "/viewer/?plan=abc"
    assert to_path.status_code == 307
    assert to_path.headers["location"] == "/viewer/plan/abc/?darkMode="
    assert bad.status_code == 422
    assert with_bearer.status_code == 200


def test_viser_binds_to_the_loopback_only(viewer: ViewerHandle):
    assert viewer.server.get_host() == "127.0.0.1"
    assert viewer.url.startswith("http://127.0.0.1:")
    port = viewer.server.get_port()
    other = [
        a[4][0]
        for a in socket.getaddrinfo(socket.gethostname(), None, socket.AF_INET)
        if not a[4][0].startswith("127.")
    ]
    for addr in other:  # this machine's other addresses, if any
        with (
            pytest.raises(ConnectionRefusedError),
            socket.create_connection((addr, port), timeout=1),
        ):
            pass


# --- websocket -------------------------------------------------------------------------------


def test_viewer_websocket_is_refused_without_the_cookie(
    base: str, viewer: ViewerHandle, cookie: str
):
    n = len(viewer.planner.sessions)
    for path, kw in (
        ("/viewer", {}),
        ("/viewer/plan/abc", {}),
        ("/viewer", {"cookie": f"{int(time.time()) + 60}.{'0' * 64}"}),
        ("/viewer", {"cookie": cookie, "origin": "http://evil.example"}),
    ):
        with pytest.raises(InvalidStatus) as exc:
            FakeBrowser(_ws_url(base, path), **kw)
        assert exc.value.response.status_code == 403, (path, kw)
    time.sleep(0.3)
    assert len(viewer.planner.sessions) == n


def test_the_viewer_websocket_is_not_compressed(base: str, viewer: ViewerHandle, cookie: str):
    """permessage-deflate would compress the cloud (15 MB for 1 M points) on the app's event
    loop, stalling live runs; the client offers it (as browsers do), the server declines."""
    b, _s = _browser(base, "/viewer", cookie, viewer)
    try:
        assert b.ws.response is not None
        assert b.ws.response.headers.get("Sec-WebSocket-Extensions") is None
        assert b.ws.request is not None
        assert "permessage-deflate" in b.ws.request.headers["Sec-WebSocket-Extensions"]
    finally:
        b.close()


def test_a_client_around_the_proxy_gets_no_session(
    viewer: ViewerHandle, scans: list[dict[str, Any]]
):
    n = len(viewer.planner.sessions)
    refused_before = set(viewer.planner.refused)
    b = FakeBrowser(f"ws://127.0.0.1:{viewer.server.get_port()}/")
    try:
        new = wait_until(lambda: viewer.planner.refused - refused_before, what="the client refused")
        (client_id,) = new
        path = viewer.planner.client_path(viewer.server.get_clients()[client_id])
        assert path == "/"  # viser's connection is read: a viser upgrade that hides it fails here
        assert client_id not in viewer.planner.sessions
        assert len(viewer.planner.sessions) <= n
        time.sleep(0.5)
        assert b.n_bytes < 50_000  # a notice, not a cloud of 20 000 points (240 kB of float32)
    finally:
        b.close()
    wait_until(lambda: client_id not in viewer.planner.refused, what="the refused client forgotten")


# --- one session per browser -----------------------------------------------------------------


def test_each_browser_has_its_own_session(
    base: str, viewer: ViewerHandle, cookie: str, scans: list[dict[str, Any]], api: httpx.Client
):
    scan = scans[-1]  # the newest scan: what a session without a plan shows
    b1, s1 = _browser(base, "/viewer", cookie, viewer)
    b2, s2 = _browser(base, "/viewer", cookie, viewer)
    try:
        assert s1 is not s2
        assert s1.ui is not s2.ui
        assert s1.ui.client_id != s2.ui.client_id
        assert s1.scan_id == s2.scan_id == scan["id"]
        assert b1.n_bytes > 240_000  # each got its own cloud (20 000 float32 points)
        (x0, y0, z0), (x1, y1, z1) = scan["bounds_mm"]
        cx, cy = (x0 + x1) / 2, (y0 + y1) / 2
        assert s1.pick((cx - 1.0, cy, z0 - 40.0), (0.0, 0.0, 1.0)) is not None
        assert s2.entry is None  # the other browser's pick is not this one's
        assert s2.pick((cx + 1.0, cy + 0.5, z0 - 40.0), (0.0, 0.0, 1.0)) is not None
        assert s1.pick((cx - 1.0, cy, z1 + 40.0), (0.0, 0.0, -1.0)) is not None
        assert s2.pick((cx + 1.0, cy + 0.5, z1 + 40.0), (0.0, 0.0, -1.0)) is not None
        assert s1.entry is not None
        assert s2.entry is not None
        # the picks are cloud points within the pick radius of each one's ray
        assert s1.entry[0] == pytest.approx(cx - 1.0, abs=s1.pick_radius_mm)
        assert s2.entry[0] == pytest.approx(cx + 1.0, abs=s2.pick_radius_mm)
        assert s1.pick_radius_mm < 0.5  # so the two entries are at least 1 mm apart
        s1.g_name.value = "surgeon one"
        s2.g_name.value = "surgeon two"
        id1, id2 = s1.simulate(), s2.simulate()
        assert id1 != id2
        for sid, s in ((id1, s1), (id2, s2)):
            stored = api.get(f"/api/plans/{sid}").json()
            assert stored["name"] == ("surgeon one" if s is s1 else "surgeon two")
            np.testing.assert_allclose(stored["entry_mm"], s.entry, atol=1e-9)
            np.testing.assert_allclose(stored["target_mm"], s.target, atol=1e-9)
        # each scene holds its own path, on its own client
        p1 = s1.scene.nodes["/planner/entry"].position
        p2 = s2.scene.nodes["/planner/entry"].position
        assert not np.allclose(p1, p2)
        cut2 = (s2.g_cut_axis.value, s2.g_cut.value)
        assert cut2[0] != CUT_AXES[0]  # the side view after simulating cut it
        s1.set_cut(None)
        assert s1.g_cut_axis.value == CUT_AXES[0]
        assert (s2.g_cut_axis.value, s2.g_cut.value) == cut2  # one browser's cut is its own
    finally:
        b1.close()
        b2.close()
    wait_until(lambda: s1 not in viewer.planner.sessions.values(), what="session 1 closed")
    wait_until(lambda: s2 not in viewer.planner.sessions.values(), what="session 2 closed")


def test_the_plan_in_the_address_is_opened(
    base: str, viewer: ViewerHandle, cookie: str, plan: dict[str, Any], scans: list[dict[str, Any]]
):
    b, s = _browser(base, f"/viewer/plan/{plan['id']}", cookie, viewer)
    missing, s_missing = _browser(base, "/viewer/plan/no-such-plan", cookie, viewer)
    try:
        assert s.plan_id == plan["id"]
        assert s.scan_id == plan["scan_id"] == scans[0]["id"]  # not the newest scan
        np.testing.assert_allclose(s.entry, plan["entry_mm"])
        np.testing.assert_allclose(s.target, plan["target_mm"])
        assert s.g_name.value == "proxy plan"
        assert s.result is not None
        assert s_missing.plan_id is None
        assert "no plan no-such-plan" in s_missing.g_status.content
        assert s_missing.scan_id == scans[-1]["id"]
    finally:
        b.close()
        missing.close()


def test_switching_scans_clears_the_previous_scans_state(
    base: str, viewer: ViewerHandle, cookie: str, plan: dict[str, Any], scans: list[dict[str, Any]]
):
    b, s = _browser(base, f"/viewer/plan/{plan['id']}", cookie, viewer)
    try:
        assert s.plan_id == plan["id"]
        assert s.g_cut_axis.value != CUT_AXES[0]  # the plan opens in its side view (cut)
        s.select_scan(scans[1]["id"])
        assert s.scan_id == scans[1]["id"]
        assert s.entry is None
        assert s.target is None
        assert s.plan_id is None
        assert s.result is None
        assert s.g_cut_axis.value == CUT_AXES[0]
        assert s.g_plan.value == NEW_PLAN
        assert s.g_links.content == ""
        assert s.g_result.content == "Not simulated yet."
        assert not any(n.startswith(("/planner/path/", "/planner/markers/")) for n in s.scene.nodes)
        assert "/planner/entry" not in s.scene.nodes
        assert "/planner/tip" not in s.scene.nodes
    finally:
        b.close()


def test_a_live_run_moves_the_tip_in_every_session_watching_its_plan(
    base: str, viewer: ViewerHandle, cookie: str, plan: dict[str, Any], api: httpx.Client
):
    b1, s1 = _browser(base, f"/viewer/plan/{plan['id']}", cookie, viewer)
    b2, s2 = _browser(base, f"/viewer/plan/{plan['id']}", cookie, viewer)
    b3, s3 = _browser(base, "/viewer", cookie, viewer)  # the other scan: not watching
    try:
        r = api.post(f"/api/plans/{plan['id']}/demo-run", json={"speed": 12.0})
        assert r.status_code == 202, r.text
        run_id = r.json()["run_id"]

        def stopped_in(s: Session) -> bool:
            key = s._live_key
            return key is not None and key[0] == run_id and bool(key[2])

        wait_until(lambda: stopped_in(s1) and stopped_in(s2), what="both sessions show the stop")
        for s in (s1, s2):
            assert "STOP" in s.scene.nodes["/planner/tip/label"].text
            assert run_id[:8] in s.g_live.content
        assert "/planner/tip" not in s3.scene.nodes
        assert s3.g_live.content == "No live run."
    finally:
        for b in (b1, b2, b3):
            b.close()
