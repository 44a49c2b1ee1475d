"""API fixtures: an app on a temporary data directory with a known token, in process
(``client``, a TestClient) or as a real uvicorn (``live_server_factory``, ``server``, ``http``,
``make_live_plan``: the fixtures every real-server test module shares)."""

from __future__ import annotations

import contextlib
import socket
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import TYPE_CHECKING, Any, Protocol

import pytest
from fastapi.testclient import TestClient

from app.config import Settings
from app.main import create_app

if TYPE_CHECKING:
    import httpx

    from tests.app.uvicorn_server import LiveServer

TOKEN = "test-token-0123456789"
AUTH = {"Authorization": f"Bearer {TOKEN}"}


def free_socket() -> socket.socket:
    """A TCP socket bound to a free 127.0.0.1 port (for a server started by the test)."""
    s = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    s.bind(("127.0.0.1", 0))
    return s


def wait_until(
    cond: Callable[[], Any], timeout_s: float = 30.0, what: str = "condition", poll_s: float = 0.02
) -> Any:
    """``cond()``'s first true value, polled every ``poll_s``; AssertionError naming ``what``
    after ``timeout_s``."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        v = cond()
        if v:
            return v
        time.sleep(poll_s)
    raise AssertionError(f"{what}: not met within {timeout_s} s")


@contextlib.contextmanager
def app_in_thread(
    data_dir: Path, *, demo: bool, viewer_max_points: int, **config: Any
) -> Iterator[tuple[str, Any]]:
    """The app (viser on its own free port) on a real uvicorn in a thread of this process:
    ``(base_url, app)``. ``config``: more ``uvicorn.Config`` keywords."""
    import threading

    import uvicorn

    api_sock, viser_sock = free_socket(), free_socket()
    viser_port = viser_sock.getsockname()[1]
    viser_sock.close()  # viser binds it itself
    settings = Settings(
        data_dir=data_dir,
        token=TOKEN,
        demo=demo,
        viser_port=viser_port,
        port=api_sock.getsockname()[1],
    )
    app = create_app(settings)
    app.state.viewer_max_points = viewer_max_points
    srv = uvicorn.Server(
        uvicorn.Config(app, host="127.0.0.1", log_level="warning", ws="websockets-sansio", **config)
    )
    thread = threading.Thread(target=srv.run, kwargs={"sockets": [api_sock]}, daemon=True)
    thread.start()
    wait_until(lambda: srv.started or not thread.is_alive(), 60, "uvicorn start")
    if not srv.started:
        pytest.fail("uvicorn did not start")
    try:
        yield f"http://127.0.0.1:{settings.port}", app
    finally:
        srv.should_exit = True
        thread.join(timeout=15)
        api_sock.close()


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


# --- a real uvicorn (tests.app.uvicorn_server.LiveServer) -------------------------------------


class _Served(Protocol):
    """What ``http`` needs of a server: :class:`LiveServer` or a module's own (test_bridges)."""

    def url(self, path: str) -> str: ...


@pytest.fixture(scope="module")
def live_server_factory(
    tmp_path_factory: pytest.TempPathFactory,
) -> Iterator[Callable[..., LiveServer]]:
    """``start(data_dir=None, *, settings=None, timing=False)``: a started :class:`LiveServer`
    (a fresh data directory unless given; ``settings`` are ``make_settings`` keywords,
    ``timing`` adds ``server_ms`` to live answers). Every server started is closed at the
    module's end."""
    from tests.app.uvicorn_server import LiveServer

    started: list[LiveServer] = []

    def start(
        data_dir: Path | None = None,
        *,
        settings: dict[str, Any] | None = None,
        timing: bool = False,
    ) -> LiveServer:
        server = LiveServer(
            data_dir if data_dir is not None else tmp_path_factory.mktemp("live"),
            settings=settings,
            timing=timing,
        )
        started.append(server)
        return server.start()

    yield start
    for server in reversed(started):
        server.close()


@pytest.fixture(scope="module")
def server(live_server_factory: Callable[..., LiveServer]) -> LiveServer:
    """The module's real uvicorn with the test settings. A module needing other settings
    overrides this fixture with its own ``live_server_factory(...)`` call."""
    return live_server_factory()


@pytest.fixture(scope="module")
def http(server: _Served) -> Iterator[httpx.Client]:
    """An authorised client of ``server`` (relative paths or ``server.url(...)`` alike)."""
    import httpx

    with httpx.Client(base_url=server.url(""), headers=AUTH, timeout=60) as c:
        yield c


@pytest.fixture(scope="module")
def make_live_plan(http: httpx.Client) -> Callable[..., dict[str, Any]]:
    """``make(phantom, *, stall_timeout_s=None, recognition=None, **body)``: a plan stored on
    ``server`` along the default path of the phantom scan made from ``phantom`` (the
    ``POST /api/scans/phantom`` body; one scan per body and module, so plans made from the same
    body share their scan and path). ``stall_timeout_s`` (None: the plan's default) and
    ``recognition`` go into the plan's recognition settings, ``body`` into the plan's body
    (``drill``, ...). Returns the plan as the server answered it."""
    import json

    scans: dict[str, dict[str, Any]] = {}

    def make(
        phantom: dict[str, Any],
        *,
        stall_timeout_s: float | None = None,
        recognition: dict[str, Any] | None = None,
        **body: Any,
    ) -> dict[str, Any]:
        key = json.dumps(phantom, sort_keys=True)
        if key not in scans:
            r = http.post("/api/scans/phantom", json=phantom)
            assert r.status_code == 201, r.text
            scans[key] = r.json()
        scan = scans[key]
        path = scan["ground_truth"]["default_path"]
        rec = dict(recognition or {})
        if stall_timeout_s is not None:
            rec["stall_timeout_s"] = stall_timeout_s
        payload = {
            "scan_id": scan["id"],
            "entry_mm": path["entry_mm"],
            "target_mm": path["target_mm"],
            **body,
        }
        if rec:
            payload["recognition"] = rec
        r = http.post("/api/plans", json=payload)
        assert r.status_code == 201, r.text
        return r.json()

    return make
