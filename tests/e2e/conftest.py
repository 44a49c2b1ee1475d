"""Browser-test fixtures: a real uvicorn on a free port and Debian's chromium through playwright."""

from __future__ import annotations

import shutil
import socket
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import pytest
import uvicorn

from app.main import create_app
from tests.app.conftest import AUTH, TOKEN, app_in_thread, make_settings

sync_api = pytest.importorskip("playwright.sync_api")

REPO = Path(__file__).resolve().parents[2]
ARTIFACTS = REPO / "test-artifacts"
CHROMIUM_ARGS = [
    "--headless",
    "--no-sandbox",
    "--disable-gpu",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--no-first-run",
]
VIEWPORT = {"width": 1280, "height": 800}
SWIFTSHADER_ARGS = [*CHROMIUM_ARGS, "--enable-unsafe-swiftshader"]  # WebGL on the CPU
"""The 3D viewer's browser (test_viewer_e2e.py, test_viewer_sessions.py)."""
VIEWER_VIEWPORT = {"width": 800, "height": 560}
"""SwiftShader draws every pixel on the CPU, two pages at once in test_viewer_sessions.py: at
800 x 560 (0.45 MP, the canvas left of viser's 390 px panel) instead of 1000 x 700 the module
took 59 s instead of 115 s on the same machine."""


@pytest.fixture(scope="session")
def server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[str]:
    """The app on a real uvicorn in a thread; yields its base URL."""
    app = create_app(make_settings(tmp_path_factory.mktemp("e2e-data")))
    sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    sock.bind(("127.0.0.1", 0))
    port = sock.getsockname()[1]
    config = uvicorn.Config(
        app, host="127.0.0.1", port=port, log_level="warning", ws="websockets-sansio"
    )
    srv = uvicorn.Server(config)
    thread = threading.Thread(target=srv.run, kwargs={"sockets": [sock]}, daemon=True)
    thread.start()
    deadline = time.monotonic() + 30
    while not srv.started:
        if not thread.is_alive() or time.monotonic() > deadline:
            pytest.fail("uvicorn did not start")
        time.sleep(0.02)
    yield f"http://127.0.0.1:{port}"
    srv.should_exit = True
    thread.join(timeout=15)
    sock.close()


@pytest.fixture(scope="session")
def api(server: str) -> Iterator[httpx.Client]:
    with httpx.Client(base_url=server, headers=AUTH, timeout=60) as client:
        yield client


@pytest.fixture(scope="session")
def phantom(api: httpx.Client) -> dict[str, Any]:
    r = api.post("/api/scans/phantom", json={"seed": 1, "lateral_mm": 6.0})
    assert r.status_code == 201, r.text
    return r.json()


@pytest.fixture(scope="session")
def plan(api: httpx.Client, phantom: dict[str, Any]) -> dict[str, Any]:
    path = phantom["ground_truth"]["default_path"]
    r = api.post(
        "/api/plans",
        json={
            "scan_id": phantom["id"],
            "name": "e2e straight path",
            "entry_mm": path["entry_mm"],
            "target_mm": path["target_mm"],
        },
    )
    assert r.status_code == 201, r.text
    return r.json()


@pytest.fixture(scope="session")
def playwright_driver() -> Iterator[Any]:
    """The one Playwright of the session: its sync API allows only one at a time."""
    with sync_api.sync_playwright() as pw:
        yield pw


@pytest.fixture(scope="session")
def chromium_exe() -> str:
    exe = shutil.which("chromium") or "/usr/bin/chromium"
    if not Path(exe).exists():
        pytest.skip("Debian chromium is not installed (apt-get install chromium)")
    return exe


def _launched(playwright_driver: Any, chromium_exe: str, args: list[str]) -> Iterator[Any]:
    b = playwright_driver.chromium.launch(executable_path=chromium_exe, args=args)
    yield b
    b.close()


@pytest.fixture(scope="session")
def browser(playwright_driver: Any, chromium_exe: str) -> Iterator[Any]:
    yield from _launched(playwright_driver, chromium_exe, CHROMIUM_ARGS)


@pytest.fixture(scope="session")
def artifacts() -> Path:
    ARTIFACTS.mkdir(exist_ok=True)
    return ARTIFACTS


@pytest.fixture
def page(browser: Any, server: str) -> Iterator[Any]:
    """A 1280x800 page that already holds the token; uncaught script errors fail the test."""
    # bypass_csp: playwright's wait_for_function evaluates its predicate with new Function,
    # which the page's CSP forbids; tests/e2e/test_csp.py runs the page with the CSP enforced.
    context = browser.new_context(
        viewport=VIEWPORT, accept_downloads=True, base_url=server, locale="en-US", bypass_csp=True
    )
    context.add_init_script(f"sessionStorage.setItem('bonedrill.token', {TOKEN!r});")
    pg = context.new_page()
    pg.set_default_timeout(15_000)
    errors: list[str] = []
    pg.on("pageerror", lambda exc: errors.append(str(exc)))
    yield pg
    context.close()
    assert not errors, f"uncaught errors in the page: {errors}"


# --- the 3D viewer (test_viewer_e2e.py, test_viewer_sessions.py) -----------------------------


@pytest.fixture(scope="package")
def planner_app(tmp_path_factory: pytest.TempPathFactory) -> Iterator[tuple[str, Any]]:
    """The app (demo phantom and plan seeded) on a real uvicorn, viser on its own free port:
    ``(base_url, app)``. One for both viewer modules (a start seeds the demo and opens viser)."""
    with app_in_thread(
        tmp_path_factory.mktemp("viewer-e2e"), demo=True, viewer_max_points=60_000
    ) as served:
        yield served


@pytest.fixture(scope="package")
def swiftshader_browser(playwright_driver: Any, chromium_exe: str) -> Iterator[Any]:
    """A chromium rendering WebGL on the CPU (SwiftShader), for the viewer modules."""
    yield from _launched(playwright_driver, chromium_exe, SWIFTSHADER_ARGS)
