"""The viser 3D planner, started from the application's lifespan.

``start_viewer(app, settings)`` runs one viser server on ``127.0.0.1:settings.viser_port``
over the application's store, simulation cache and run manager (``app.state``), and returns a
handle whose ``stop()`` shuts it down. ``app.state.viewer`` holds the same handle. Browsers
reach it through the app under ``/viewer/`` (``app.viewer.proxy``), behind the API's token;
viser itself has no authentication, so its port is never bound beyond the loopback.
"""

from __future__ import annotations

import asyncio
import logging
import secrets
from dataclasses import dataclass
from typing import Any

import viser

from app.config import Settings
from app.viewer.planner import Planner, Session

__all__ = ["Planner", "Session", "ViewerHandle", "start_viewer"]

log = logging.getLogger("bonedrill.viewer")
VISER_HOST = "127.0.0.1"
"""viser has no authentication: its port is reachable from this machine only."""


@dataclass
class ViewerHandle:
    """The running viewer: its viser server, its planner, and where browsers reach it."""

    server: viser.ViserServer
    planner: Planner
    url: str
    """viser's own address (loopback only); browsers use the app's ``/viewer/``."""
    gate: str
    """Secret first path segment of the proxy's websocket to viser (see ``app.viewer.proxy``)."""

    def stop(self) -> None:
        self.planner.stop()
        self.server.stop()


def _app_loop() -> asyncio.AbstractEventLoop | None:
    """The application's event loop, when called from one of its worker threads."""
    try:
        import anyio.from_thread

        return anyio.from_thread.run_sync(asyncio.get_running_loop)
    except Exception:  # not inside the app (a test, a script): no demo runs
        return None


def start_viewer(
    app: Any, settings: Settings, *, max_points: int = 1_000_000, poll_hz: float = 15.0
) -> ViewerHandle:
    """Start the planner's viser server (call from a worker thread of the app's lifespan)."""
    server = viser.ViserServer(
        host=VISER_HOST, port=settings.viser_port, label="bonedrill", verbose=False
    )
    gate = secrets.token_urlsafe(18)
    try:
        planner = Planner(
            server,
            store=app.state.store,
            sims=app.state.sims,
            manager=app.state.manager,
            settings=settings,
            loop=_app_loop(),
            max_points=getattr(app.state, "viewer_max_points", settings.viewer_max_points),
            poll_hz=poll_hz,
            gate=gate,
        )
    except Exception:
        server.stop()
        raise
    port = server.get_port()
    url = f"http://{VISER_HOST}:{port}"
    if port != settings.viser_port:
        log.warning("viser port %d was busy; the 3D planner is on %s", settings.viser_port, url)
    log.info("3D planner on %s", url)
    handle = ViewerHandle(server=server, planner=planner, url=url, gate=gate)
    app.state.viewer = handle
    return handle
