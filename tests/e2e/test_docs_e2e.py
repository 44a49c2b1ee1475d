"""/docs and /redoc render in a real browser with every request outside this server blocked."""

from __future__ import annotations

from pathlib import Path
from typing import Any
from urllib.parse import urlparse


def _offline(page: Any, server: str) -> list[str]:
    """Abort every request to another host; return the list of those that were tried."""
    tried: list[str] = []
    own = urlparse(server).netloc

    def route(r: Any) -> None:
        if urlparse(r.request.url).netloc == own:
            r.continue_()
        else:
            tried.append(r.request.url)
            r.abort()

    page.route("**/*", route)
    return tried


def test_swagger_ui_renders_offline(page: Any, server: str, artifacts: Path) -> None:
    tried = _offline(page, server)
    page.set_default_timeout(20_000)
    page.goto("/docs")
    page.wait_for_selector(".swagger-ui .info .title")
    assert "bonedrill" in page.inner_text(".swagger-ui .info .title")
    page.get_by_text("/api/plans/{plan_id}/simulate", exact=True).first.wait_for()
    page.screenshot(path=artifacts / "docs-offline.png")
    assert tried == []


def test_redoc_renders_offline(page: Any, server: str, artifacts: Path) -> None:
    tried = _offline(page, server)
    page.set_default_timeout(20_000)
    page.goto("/redoc")
    page.wait_for_selector("h1 >> text=bonedrill")
    page.get_by_text("/api/plans/{plan_id}/simulate").first.wait_for(state="attached")
    page.screenshot(path=artifacts / "redoc-offline.png")
    # ReDoc's bundle has its maker's logo in the footer as a remote image; blocked, it leaves
    # an empty corner and nothing else
    assert [u for u in tried if not u.endswith("logo-mini.svg")] == []
