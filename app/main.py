"""The ASGI application: ``create_app(settings)`` builds one; ``app`` is the default."""

from __future__ import annotations

import functools
import json
import logging
import re
import secrets
from collections.abc import AsyncIterator
from contextlib import asynccontextmanager
from pathlib import Path
from typing import Any
from urllib.parse import unquote_plus

from fastapi import APIRouter, Depends, FastAPI
from fastapi.concurrency import run_in_threadpool
from fastapi.staticfiles import StaticFiles
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from app import __version__, compute, errors, schemas
from app.api import interop, live, plans, registration, runs, scans, slices
from app.api import sweep as sweep_api
from app.compute import ComputePool
from app.config import Settings
from app.deps import require_token
from app.live import LiveLimits, RunManager, RunWriter
from app.openapi import add_body_schemas
from app.plans import Plans, SimulationCache
from app.store import Store
from app.sweeps import SweepRunner
from services import force, labels
from services.phantom import PhantomSpec

log = logging.getLogger("bonedrill")
FRONTEND = Path(__file__).resolve().parents[1] / "frontend"


def _is_token_key(raw_key: str) -> bool:
    # As the server reads a query (starlette: parse_qsl, percent-decoding and '+' as a space),
    # in any letter case: '?%74oken=', '?to%6Ben=' and '?TOKEN=' are all masked.
    return unquote_plus(raw_key).strip().lower() == "token"


def redact_tokens(text: str) -> str:
    """``text`` with the value of every query parameter that decodes to ``token`` as ``***``."""

    def mask(m: re.Match[str]) -> str:
        return f"{m[1]}{m[2]}=***" if _is_token_key(m[2]) else m[0]

    return _QUERY_PAIR.sub(mask, text)


_QUERY_PAIR = re.compile(r"([?&;])([^=&;?#\s\"']*)=([^&;#\s\"']*)")


class RedactTokens(logging.Filter):
    """Mask the token in log records: uvicorn logs websocket paths with their query."""

    def _clean(self, v: object) -> object:
        return redact_tokens(v) if isinstance(v, str) else v

    def filter(self, record: logging.LogRecord) -> bool:
        record.msg = self._clean(record.msg)
        if isinstance(record.args, tuple):
            record.args = tuple(self._clean(a) for a in record.args)
        elif isinstance(record.args, dict):
            record.args = {k: self._clean(v) for k, v in record.args.items()}
        return True


def _redact_server_logs() -> None:
    for name in ("uvicorn.error", "uvicorn.access", "bonedrill", "bonedrill.live"):
        logger = logging.getLogger(name)
        if not any(isinstance(f, RedactTokens) for f in logger.filters):
            logger.addFilter(RedactTokens())


class _TooLarge(Exception):
    pass


class UploadLimit:
    """Answer 413 to a request body larger than the limit, declared or streamed."""

    def __init__(self, app: ASGIApp, max_bytes: int) -> None:
        self.app = app
        self.max_bytes = max_bytes

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        headers = dict(scope.get("headers") or [])
        declared = headers.get(b"content-length")
        if declared is not None and declared.isdigit() and int(declared) > self.max_bytes:
            await self._refuse(send)
            return
        seen = 0
        started = False
        too_large = False

        async def counting_receive() -> Message:
            nonlocal seen, too_large
            msg = await receive()
            if msg["type"] == "http.request":
                seen += len(msg.get("body", b""))
                if seen > self.max_bytes:
                    too_large = True
                    raise _TooLarge
            return msg

        async def tracking_send(msg: Message) -> None:
            nonlocal started
            if too_large:
                # The app caught _TooLarge (FastAPI's form parser turns any error into "400
                # There was an error parsing the body"): answer 413 instead of its answer.
                if not started:
                    started = True
                    await self._refuse(send)
                return
            if msg["type"] == "http.response.start":
                started = True
            await send(msg)

        try:
            await self.app(scope, counting_receive, tracking_send)
        except _TooLarge:
            if not started:
                await self._refuse(send)

    async def _refuse(self, send: Send) -> None:
        limit_mb = self.max_bytes // (1024 * 1024)
        body = json.dumps(
            {"detail": f"request body larger than the limit of {limit_mb} MB"}
        ).encode()
        await send(
            {
                "type": "http.response.start",
                "status": 413,
                "headers": [
                    (b"content-type", b"application/json"),
                    (b"content-length", str(len(body)).encode()),
                ],
            }
        )
        await send({"type": "http.response.body", "body": body})


PAGE_CSP = (
    "default-src 'self'; script-src 'self'; "
    # plotly sets inline styles on the plot's elements
    "style-src 'self' 'unsafe-inline'; img-src 'self' data: blob:; connect-src 'self'; "
    "object-src 'none'; base-uri 'none'; form-action 'self'; frame-ancestors 'none'"
)
"""The page's Content-Security-Policy: its own scripts only (plotly is served from here)."""
DOCS_CSP = (
    "default-src 'self'; script-src 'self' 'unsafe-inline'; style-src 'self' 'unsafe-inline'; "
    "img-src 'self' data:; worker-src 'self' blob:; "
    "object-src 'none'; base-uri 'none'; frame-ancestors 'none'"
)
"""For /docs and /redoc (Swagger UI and ReDoc, served from this server's own assets): their
pages start with an inline script, and ReDoc runs its search in a blob: worker."""
_DOCS_PATHS = ("/docs", "/redoc")
VIEWER_CSP = (
    "default-src 'self'; "
    # viser's page is one HTML file: an inline loader unpacks its bundle with a WASM decoder,
    # and its bundle evaluates strings (a page error under a CSP without 'unsafe-eval')
    "script-src 'self' 'unsafe-inline' 'unsafe-eval' 'wasm-unsafe-eval' blob:; "
    "worker-src 'self' blob:; "
    "style-src 'self' 'unsafe-inline'; img-src 'self' data: blob:; font-src 'self' data:; "
    "connect-src 'self' data: blob:; "
    "object-src 'none'; base-uri 'none'; form-action 'none'; frame-ancestors 'none'"
)
"""For the 3D viewer under /viewer/ (viser's client, see app/viewer/proxy.py)."""


class SecurityHeaders:
    """CSP, X-Frame-Options, nosniff and Referrer-Policy on every HTTP answer (page and API)."""

    def __init__(self, app: ASGIApp) -> None:
        self.app = app

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        path = scope.get("path", "")
        csp = DOCS_CSP if path.startswith(_DOCS_PATHS) else PAGE_CSP
        if path == "/viewer" or path.startswith("/viewer/"):
            csp = VIEWER_CSP
        extra = [
            (b"content-security-policy", csp.encode()),
            (b"x-frame-options", b"DENY"),
            (b"x-content-type-options", b"nosniff"),
            (b"referrer-policy", b"no-referrer"),
        ]

        async def with_headers(msg: Message) -> None:
            if msg["type"] == "http.response.start":
                have = {k.lower() for k, _ in msg.get("headers", [])}
                msg["headers"] = [*msg.get("headers", []), *(h for h in extra if h[0] not in have)]
            await send(msg)

        await self.app(scope, receive, with_headers)


def seed_demo(service: Plans) -> None:
    """The demo phantom and a plan straight through it, when the database has no scan yet."""
    store = service.store
    if store.scans():
        return
    row = store.add_phantom(PhantomSpec())
    path = row.meta["ground_truth"]["default_path"]
    body = schemas.PlanIn(
        scan_id=row.id,
        name="demo: straight through the phantom",
        entry_mm=path["entry_mm"],
        target_mm=path["target_mm"],
    )
    service.create(body)


meta_router = APIRouter(tags=["meta"], responses=schemas.ERROR_RESPONSES)


def _labels_out(table: dict[Any, labels.Label]) -> list[schemas.LabelOut]:
    return [
        schemas.LabelOut(code=la.code, key=la.key, name=la.name, colour=la.colour)
        for la in table.values()
    ]


@meta_router.get("/api/meta")
def get_meta() -> schemas.MetaOut:
    """Names, units and colours of the drilling states and layers (for the page's tables)."""
    return schemas.MetaOut(
        states=_labels_out(labels.STATES),
        layers=_labels_out(labels.LAYERS),
        layer_kinds=_labels_out(labels.LAYER_KINDS),
        stop_colour=labels.STOP_COLOUR,
        units=dict(labels.UNITS),
    )


def create_app(settings: Settings | None = None) -> FastAPI:
    """Build the application; its lifespan opens the store and starts the background work."""
    settings = settings or Settings()
    token = settings.token or secrets.token_urlsafe(24)
    _redact_server_logs()

    @asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        store = await run_in_threadpool(Store, settings)
        # The core's compiled kernels (numba) before anything is served: compiling holds the
        # GIL (about 5 s on a new machine, 0.2-0.7 s from the on-disk cache afterwards), so no
        # request in this process, and no live answer behind it, may be the first to call one.
        await run_in_threadpool(force.warm_up)
        pool: ComputePool | None = app.state.compute
        if pool is not None:  # the forkserver imports the core once (~1 s): not on the loop
            await run_in_threadpool(pool.start)
            # uploads and phantoms are parsed and indexed in a worker: no GIL held beside the
            # live path, and the memory peak of a large scan is not left in the server
            store.build = functools.partial(pool.run, compute.trimmed, bounded=False)
        sims = SimulationCache(
            spacing_of=lambda sid: store.scan(sid).meta.get("spacing_mm"),
            pool=pool,
            scan_dir_of=lambda sid: store.scans_dir / sid,
        )
        writer = RunWriter(store)
        manager = RunManager(
            store,
            writer,
            sims,
            watch_hz=settings.watch_hz,
            stall_check_s=settings.stall_check_s,
            limits=LiveLimits(
                rate_hz=settings.live_rate_hz,
                max_live_sessions=settings.max_live_sessions,
                max_demo_runs=settings.max_demo_runs,
                max_watchers=settings.max_watchers,
                max_lag_s=settings.live_max_lag_s,
                worker_threads=settings.worker_threads,
                switch_interval_s=settings.gil_switch_interval_s,
            ),
        )
        app.state.store, app.state.sims, app.state.manager = store, sims, manager
        app.state.plans = manager.plans
        # a run of a plan whose armed stop cannot work never opens (live and demo: 409)
        manager.refusals.append(manager.plans.stop_refusal)
        if settings.demo:
            await run_in_threadpool(seed_demo, app.state.plans)
        manager.start()
        viewer: Any = None
        if settings.viser_port:
            from app.viewer import start_viewer

            try:
                viewer = await run_in_threadpool(start_viewer, app, settings)
            except Exception:  # the API stays up without its 3D viewer
                where = f"127.0.0.1:{settings.viser_port}"
                log.exception("the 3D viewer could not start on %s", where)
        igtl: Any = None
        if settings.igtl_port:
            from app.bridges.igtl import start_publisher

            igtl = await start_publisher(manager, host=settings.igtl_host, port=settings.igtl_port)
        try:
            yield
        finally:
            if igtl is not None:
                await igtl.stop()
            if viewer is not None:
                await run_in_threadpool(viewer.stop)
            await manager.stop()
            app.state.sweeps.close()
            if pool is not None:
                pool.close()
            writer.close()
            store.close()

    app = FastAPI(
        title="bonedrill",
        version=__version__,
        description="Plan a screw path on a Micro-CT bone model, simulate the drilling thrust "
        "force, and recognise the drilling state live (Jin et al.).",
        lifespan=lifespan,
        # /docs and /redoc are served with local assets (app/api/frontend_assets.py)
        docs_url=None,
        redoc_url=None,
    )
    app.state.settings = settings
    app.state.compute = (
        ComputePool(
            workers=settings.compute_workers,
            nice=settings.compute_nice,
            max_pending=settings.compute_max_pending,
            timeout_s=settings.compute_timeout_s,
        )
        if settings.compute_workers > 0
        else None
    )
    app.state.sweeps = SweepRunner(
        # without a compute pool (compute_workers 0) sweeps still run in processes: their own
        pool=app.state.compute
        or ComputePool(workers=1, nice=settings.compute_nice, timeout_s=settings.compute_timeout_s),
        owns_pool=app.state.compute is None,
        dask_scheduler=settings.dask_scheduler,
    )
    app.state.token = token
    app.state.token_generated = settings.token is None
    app.state.live_timing = settings.live_timing
    errors.install(app)
    compute.install_handlers(app)

    health = APIRouter(tags=["health"])

    @health.get("/api/health")
    def get_health() -> schemas.Health:
        """Liveness; needs no token."""
        return schemas.Health(version=__version__)

    app.include_router(health)
    secured = [Depends(require_token)]
    app.include_router(meta_router, dependencies=secured)
    for r in (scans.router, plans.router, registration.router, runs.router, interop.router):
        app.include_router(r, dependencies=secured)
    app.include_router(slices.router, dependencies=secured)  # issue 16: slice views
    app.include_router(sweep_api.router, dependencies=secured)  # issue 18.4: trajectory sweep
    app.include_router(live.router)  # websockets check ?token= themselves
    from app.api import frontend_assets  # plot library and API docs assets, from wheels

    app.include_router(frontend_assets.router)
    from app.viewer import proxy  # the 3D viewer under /viewer/, behind the token

    app.include_router(proxy.session_router)
    app.include_router(proxy.router)
    add_body_schemas(app, [schemas.IdentifyIn])  # read by hand: JSON, CSV or multipart
    if FRONTEND.is_dir():
        app.mount("/", StaticFiles(directory=FRONTEND, html=True), name="frontend")
    app.add_middleware(UploadLimit, max_bytes=settings.max_upload_bytes)
    app.add_middleware(SecurityHeaders)  # outermost: the 413 refusals carry them too
    return app


app = create_app()
