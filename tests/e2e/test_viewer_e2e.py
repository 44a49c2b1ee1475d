"""The 3D planner in a real browser: two clicks on the WebGL cloud, Simulate, a plan in the API.

Headless Debian chromium renders WebGL through SwiftShader (``--enable-unsafe-swiftshader``),
slowly: the viewer shows 60 k points here (``app.state.viewer_max_points``) to keep frames
under a second. The fixtures (``tests/e2e/conftest.py``'s ``planner_app``, the app with viser
on, and ``swiftshader_browser``, a chromium with SwiftShader) are the viewer modules' own, so
they do not clash with the frontend tests' session fixtures; this module and
``test_viewer_sessions.py`` share one of each (this one runs first and sees a fresh app).
"""

from __future__ import annotations

import time

import httpx
import numpy as np
import pytest

from tests.app.conftest import AUTH, TOKEN, wait_until
from tests.e2e.conftest import ARTIFACTS, VIEWER_VIEWPORT

sync_api = pytest.importorskip("playwright.sync_api")

VIEWPORT = VIEWER_VIEWPORT

pytestmark = pytest.mark.slow


def test_two_clicks_and_simulate_store_the_picked_path(planner_app, swiftshader_browser):
    base, app = planner_app
    viewer = app.state.viewer
    page = swiftshader_browser.new_page(viewport=VIEWPORT)  # the viewer's own CSP enforced
    page.set_default_timeout(30_000)
    errors: list[str] = []
    page.on("pageerror", lambda exc: errors.append(str(exc)))
    before = set(viewer.planner.sessions)  # none on a fresh app (the app is shared)
    try:
        page.goto(f"{base}/viewer/?token={TOKEN}")  # through the app: sets the cookie
        assert page.url == f"{base}/viewer/"  # the token left the address
        canvas = page.locator("canvas").first
        canvas.wait_for()
        new = wait_until(
            lambda: set(viewer.planner.sessions) - before, what="the browser connects to viser"
        )
        (client_id,) = new
        planner = viewer.planner.session(client_id)
        page.get_by_text("Click the bone").first.wait_for()
        box = canvas.bounding_box()
        assert box is not None
        cx, cy = box["x"] + box["width"] / 2, box["y"] + box["height"] / 2
        assert planner.entry is None

        # the camera was aimed at the cloud on connect: its centre pixel is bone
        page.mouse.click(cx, cy)
        wait_until(lambda: planner.entry is not None, what="the first click sets the entry")
        page.get_by_text("Entry picked at").first.wait_for()

        client = viewer.server.get_clients()[client_id]
        before = np.array(client.camera.position)
        page.get_by_role("button", name="Flip view").click()
        wait_until(
            lambda: np.linalg.norm(np.array(client.camera.position) - before) > 1.0,
            what="the camera moves to the other side",
        )
        # the camera glides there: wait until it has stood still for a while (a click during
        # the move casts its ray from wherever the camera is, on a loaded machine half-way)
        still_since, last = time.monotonic(), np.array(client.camera.position)
        deadline = still_since + 30.0
        while time.monotonic() - still_since < 1.0 and time.monotonic() < deadline:
            time.sleep(0.1)
            now = np.array(client.camera.position)
            if np.linalg.norm(now - last) > 1e-3:
                still_since, last = time.monotonic(), now
        page.mouse.click(cx + 40, cy + 25)
        wait_until(lambda: planner.target is not None, what="the second click sets the target")
        page.get_by_text("Target picked at").first.wait_for()

        page.get_by_role("button", name="Simulate").click()
        page.get_by_text("Simulated and stored as plan").first.wait_for()

        entry, target = planner.entry, planner.target
        (_, _, z0), (_, _, z1) = planner.lo_mm, planner.hi_mm
        assert entry[2] == pytest.approx(z0, abs=0.1)  # the near cortex, seen from below
        assert target[2] == pytest.approx(z1, abs=0.1)  # the far one, after the flip
        with httpx.Client(base_url=base, headers=AUTH, timeout=30) as api:
            plans = api.get("/api/plans").json()
        ours = [
            p
            for p in plans
            if np.allclose(p["entry_mm"], entry, atol=1e-6)
            and np.allclose(p["target_mm"], target, atol=1e-6)
        ]
        assert len(ours) == 1, [p["name"] for p in plans]
        summary = ours[0]["simulation_summary"]
        assert all(v is not None for v in summary["boundaries_mm"].values())
        assert (
            ours[0]["id"][:8] in page.get_by_text("Simulated and stored as plan").first.inner_text()
        )

        close = page.locator(".mantine-Notification-closeButton")  # "software WebGL" notice
        for i in range(close.count()):
            close.nth(i).click()
        time.sleep(3.0)  # the side view's frame
        ARTIFACTS.mkdir(exist_ok=True)
        page.screenshot(path=str(ARTIFACTS / "viewer_e2e.png"))
        link = page.get_by_role("link", name="page in the web app")
        assert link.get_attribute("href") == f"/#/plans/{ours[0]['id']}"  # same origin
        link.scroll_into_view_if_needed()
        time.sleep(1.0)
        page.screenshot(path=str(ARTIFACTS / "viewer_e2e_panel.png"))
    finally:
        page.close()
    assert not errors, f"uncaught errors in the page: {errors}"
