"""The plan page's trajectory sweep in a real browser: the map, and the best as a new plan."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import httpx


def test_sweep_draws_the_candidates_and_creates_a_plan_from_the_best(
    page: Any, api: httpx.Client, plan: dict[str, Any], artifacts: Path
) -> None:
    page.goto(f"/#/plans/{plan['id']}")
    page.wait_for_selector("#sweep-form")
    page.fill("#sweep-radius_mm", "1")
    page.fill("#sweep-cone_deg", "8")
    page.fill("#sweep-n_candidates", "12")
    page.click("#sweep-run")
    page.wait_for_selector("#sweep-map", timeout=120_000)
    n_dots = page.locator("#sweep-map g.cand").count()
    n_feasible = page.locator("#sweep-map g.cand.feasible").count()
    assert n_dots == 12
    assert n_feasible >= 1
    assert page.locator("#sweep-best-mark").count() == 1
    message = page.locator("#sweep-msg").inner_text()
    assert f"{n_feasible} of 12 candidates" in message
    page.screenshot(path=str(artifacts / "sweep.png"), full_page=True)
    page.click("#sweep-adopt")
    page.wait_for_function(
        f"location.hash.startsWith('#/plans/') && !location.hash.includes({plan['id']!r})"
    )
    new_id = page.evaluate("location.hash").split("/")[2]
    created = api.get(f"/api/plans/{new_id}").json()
    assert created["scan_id"] == plan["scan_id"]
    assert "(sweep #" in created["name"]
    assert created["recognition"] == plan["recognition"]
    assert created["simulation_summary"]["safety"]["stop_feasible"] is True
