"""Two surgeons plan different paths on the same scan in the 3D viewer at the same time.

Two browser contexts (two browsers, as far as cookies and storage go) reach the viewer through
the app's /viewer/ (behind the token): one by the page's "Open in 3D viewer" link of the demo
plan, one by the address with ?token=. Each clicks its own entry and target on the same scan,
their steps interleaved, and each simulates: each gets its own stored plan with its own
points, and neither sees the other's picks. The app and the SwiftShader browser are those of
tests/e2e/test_viewer_e2e.py (tests/e2e/conftest.py's, shared).
"""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import Any

import httpx
import numpy as np
import pytest

from app.viewer.planner import Session
from tests.app.conftest import AUTH, TOKEN, wait_until
from tests.e2e.conftest import ARTIFACTS
from tests.e2e.conftest import VIEWER_VIEWPORT as VIEWPORT

pytestmark = pytest.mark.slow

OFFSETS_PX = [(0, 0), (-30, 10), (30, -10), (-15, -25), (20, 30), (-45, 0), (45, 0)]
"""Canvas pixels (from the centre) to try until a click lands on the bone."""


def _new_session(viewer: Any, before: set[int]) -> Session:
    new = wait_until(lambda: set(viewer.planner.sessions) - before, 60, "a viewer session opens")
    (client_id,) = new
    session: Session = viewer.planner.session(client_id)
    return session


def _click_bone(page: Any, is_set: Callable[[], bool], skip: int = 0) -> None:
    """Click the canvas near its centre until the session took the point."""
    box = page.locator("canvas").first.bounding_box()
    assert box is not None
    cx, cy = box["x"] + box["width"] / 2, box["y"] + box["height"] / 2
    for dx, dy in OFFSETS_PX[skip:]:
        page.mouse.click(cx + dx, cy + dy)
        deadline = time.monotonic() + 8
        while time.monotonic() < deadline:
            if is_set():
                return
            time.sleep(0.05)
    raise AssertionError("no click on the canvas picked a point of the bone")


def _close_notices(page: Any) -> None:
    close = page.locator(".mantine-Notification-closeButton")  # "software WebGL" notice
    for i in range(close.count()):
        close.nth(i).click()


def test_two_browsers_plan_different_paths_on_the_same_scan_at_once(
    request: pytest.FixtureRequest,
) -> None:
    base, app = request.getfixturevalue("planner_app")
    browser = request.getfixturevalue("swiftshader_browser")
    viewer = app.state.viewer
    with httpx.Client(base_url=base, headers=AUTH, timeout=60) as api:
        (demo,) = [p for p in api.get("/api/plans").json() if p["name"].startswith("demo")]
        n_plans = len(api.get("/api/plans").json())
    errors: list[str] = []
    ctx_a = browser.new_context(viewport=VIEWPORT, base_url=base)
    ctx_b = browser.new_context(viewport=VIEWPORT, base_url=base)
    try:
        # A: the web page, then its link to the demo plan in the viewer
        ctx_a.add_init_script(  # the page's token; not in the viewer's frames (opaque ones)
            f"if (location.pathname === '/') sessionStorage.setItem('bonedrill.token', {TOKEN!r});"
        )
        page = ctx_a.new_page()
        page.set_default_timeout(30_000)
        page.goto(f"/#/plans/{demo['id']}")
        page.locator("#open-viewer").wait_for()
        wait_until(  # the page's session call set the viewer's cookie
            lambda: any(c["name"] == "bonedrill_viewer" for c in ctx_a.cookies()),
            what="the viewer cookie",
        )
        assert page.get_attribute("#open-viewer", "href") == f"/viewer/?plan={demo['id']}"
        before = set(viewer.planner.sessions)
        with ctx_a.expect_page() as popup:
            page.click("#open-viewer")
        va = popup.value
        va.set_default_timeout(30_000)
        va.on("pageerror", lambda exc: errors.append(f"A: {exc}"))
        sa = _new_session(viewer, before)
        assert va.url == f"{base}/viewer/plan/{demo['id']}/"
        assert sa.plan_id == demo["id"]  # the link opened the named plan
        np.testing.assert_allclose(sa.entry, demo["entry_mm"])

        # B: another browser, the viewer's address with the token (no plan: the newest scan)
        vb = ctx_b.new_page()
        vb.set_default_timeout(30_000)
        vb.on("pageerror", lambda exc: errors.append(f"B: {exc}"))
        before = set(viewer.planner.sessions)
        vb.goto(f"{base}/viewer/?token={TOKEN}")
        sb = _new_session(viewer, before)
        assert sb.scan_id == sa.scan_id == demo["scan_id"]  # the same scan
        assert sb.plan_id is None
        assert sb.entry is None

        for v in (va, vb):
            v.locator("canvas").first.wait_for()
            _close_notices(v)
        va.get_by_role("button", name="Reset picks").click()
        wait_until(lambda: sa.entry is None, what="A's picks are reset")
        assert sa.plan_id is None
        time.sleep(1.0)  # a frame of both scenes

        # interleaved: A entry, B entry, B flips, A target, B target, both simulate
        _click_bone(va, lambda: sa.entry is not None)
        va.get_by_text("Entry picked at").first.wait_for()
        _click_bone(vb, lambda: sb.entry is not None, skip=2)
        vb.get_by_text("Entry picked at").first.wait_for()
        assert sb.target is None
        assert sa.target is None
        vb.get_by_role("button", name="Flip view").click()
        time.sleep(1.5)  # B's frame from the other side
        _click_bone(va, lambda: sa.target is not None, skip=3)
        _click_bone(vb, lambda: sb.target is not None, skip=1)
        va.get_by_text("Target picked at").first.wait_for()
        vb.get_by_text("Target picked at").first.wait_for()

        va.get_by_role("button", name="Simulate").click()
        vb.get_by_role("button", name="Simulate").click()
        va.get_by_text("Simulated and stored as plan").first.wait_for(timeout=60_000)
        vb.get_by_text("Simulated and stored as plan").first.wait_for(timeout=60_000)

        assert sa.entry is not None
        assert sb.entry is not None
        assert sa.target is not None
        assert sb.target is not None
        assert not np.allclose(sa.entry, sb.entry, atol=1e-3)  # two different paths
        assert sa.plan_id is not None
        assert sb.plan_id is not None
        assert sa.plan_id != sb.plan_id
        with httpx.Client(base_url=base, headers=AUTH, timeout=60) as api:
            plans = {p["id"]: p for p in api.get("/api/plans").json()}
        assert len(plans) == n_plans + 2
        for s, v in ((sa, va), (sb, vb)):
            stored = plans[s.plan_id]
            assert stored["scan_id"] == demo["scan_id"]
            np.testing.assert_allclose(stored["entry_mm"], s.entry, atol=1e-9)
            np.testing.assert_allclose(stored["target_mm"], s.target, atol=1e-9)
            assert stored["simulation_summary"] is not None
            shown = v.get_by_text("Simulated and stored as plan").first.inner_text()
            assert s.plan_id[:8] in shown
        other = sb.plan_id[:8]
        assert other not in va.get_by_text("Simulated and stored as plan").first.inner_text()
        assert demo["id"] in plans  # the plan A opened is untouched
        np.testing.assert_allclose(plans[demo["id"]]["entry_mm"], demo["entry_mm"])
        ARTIFACTS.mkdir(exist_ok=True)
        va.screenshot(path=str(ARTIFACTS / "viewer_sessions_a.png"))
        vb.screenshot(path=str(ARTIFACTS / "viewer_sessions_b.png"))
    finally:
        ctx_a.close()
        ctx_b.close()
    assert not errors, f"uncaught errors in the viewer pages: {errors}"
