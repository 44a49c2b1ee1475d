"""The page under its Content-Security-Policy, enforced (the other browser tests bypass it).

Playwright's ``wait_for_function`` cannot run under this CSP (it builds its predicate with
``new Function``), so these tests wait with selectors and read the page with ``evaluate``
(which the CSP does not govern). Every CSP violation the page reports, as a
``securitypolicyviolation`` event or a console message, fails the test.
"""

from __future__ import annotations

from collections.abc import Iterator
from typing import Any

import httpx
import pytest

from tests.app.conftest import TOKEN
from tests.e2e.conftest import VIEWPORT

RECORD_VIOLATIONS = """
window.__csp = [];
document.addEventListener('securitypolicyviolation',
    e => window.__csp.push(e.violatedDirective + ' ' + e.blockedURI));
"""


@pytest.fixture
def strict_page(browser: Any, server: str) -> Iterator[tuple[Any, list[str]]]:
    context = browser.new_context(viewport=VIEWPORT, base_url=server, locale="en-US")
    context.add_init_script(f"sessionStorage.setItem('bonedrill.token', {TOKEN!r});")
    context.add_init_script(RECORD_VIOLATIONS)
    pg = context.new_page()
    pg.set_default_timeout(20_000)
    problems: list[str] = []
    pg.on("pageerror", lambda exc: problems.append(f"pageerror: {exc}"))
    pg.on(
        "console",
        lambda m: (
            problems.append(f"console: {m.text}") if "Content Security Policy" in m.text else None
        ),
    )
    yield pg, problems
    context.close()


def _violations(page: Any) -> list[str]:
    return list(page.evaluate("() => window.__csp || []"))


def test_the_page_is_served_with_the_csp(server: str) -> None:
    r = httpx.get(f"{server}/")
    assert "script-src 'self';" in r.headers["content-security-policy"]
    assert r.headers["x-frame-options"] == "DENY"


def test_the_plan_page_draws_its_plot_under_the_csp(
    strict_page: tuple[Any, list[str]], plan: dict[str, Any]
) -> None:
    page, problems = strict_page
    page.goto(f"/#/plans/{plan['id']}")
    page.wait_for_selector("#force-plot .main-svg")
    n = page.evaluate("() => document.getElementById('force-plot').data[0].x.length")
    assert n > 100
    assert not page.query_selector("#force-plot-img"), "fell back to the server's image"
    assert _violations(page) == []
    assert problems == []
    # control: an injected inline script is blocked, and reported (the watch above can fail)
    page.evaluate(
        """() => { const s = document.createElement('script');
                   s.textContent = 'window.__injected = 1'; document.head.appendChild(s); }"""
    )
    page.wait_for_timeout(200)
    assert page.evaluate("() => window.__injected") is None
    assert any(v.startswith("script-src") for v in _violations(page)), _violations(page)


def test_the_live_monitor_runs_a_demo_under_the_csp(
    strict_page: tuple[Any, list[str]], api: httpx.Client, phantom: dict[str, Any]
) -> None:
    page, problems = strict_page
    r = api.post(
        "/api/plans",
        json={
            "scan_id": phantom["id"],
            "name": "e2e csp demo",
            **phantom["ground_truth"]["default_path"],
            "recognition": {"stop_at": 4, "stall_timeout_s": 2.0},
        },
    )
    assert r.status_code == 201, r.text
    page.goto(f"/#/plans/{r.json()['id']}/live")
    page.wait_for_selector("#conn.on")  # the websocket connected (connect-src 'self')
    page.fill("#demo-speed", "10")
    page.click("#demo-run")
    page.wait_for_selector("#indicator-state:text('STOP')", timeout=40_000)
    assert page.evaluate("() => document.getElementById('live-plot').data.length") >= 1
    assert _violations(page) == []
    assert problems == []
