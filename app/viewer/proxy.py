"""The 3D viewer behind the API's token: the app proxies viser's page and websocket.

viser has no authentication, so its server binds to 127.0.0.1 and browsers reach it only
through the app, under ``/viewer/``:

- ``POST /api/viewer/session`` (bearer token) sets the viewer's session cookie (HttpOnly,
  SameSite=Strict, path ``/viewer``) and answers where the viewer is. The page calls it.
- ``GET /viewer/...`` answers viser's page when the request carries that cookie, the bearer
  token, or ``?token=`` (which sets the cookie and redirects to the same address without it);
  otherwise 401. ``/viewer/?plan=<id>`` redirects to ``/viewer/plan/<id>/``: the viser client
  connects its websocket to its page's address without the query, so the plan must be in the
  path for the viewer to open it.
- The websocket ``/viewer`` or ``/viewer/plan/<id>`` needs the cookie (or the bearer token)
  and a same-origin ``Origin``; it is refused (HTTP 403) otherwise, then piped to viser as
  ``/<gate>`` or ``/<gate>/plan/<id>``. ``gate`` is a secret of the running viewer: the
  planner builds nothing for a client that came to the port directly, not through here.

The cookie holds an expiry and an HMAC of it keyed by the token: no state on the server, and
a new token (a restart without ``BONEDRILL_TOKEN``) voids every cookie.
"""

from __future__ import annotations

import asyncio
import contextlib
import hashlib
import hmac
import logging
import re
import time
from typing import Any
from urllib.parse import urlencode, urlsplit

import httpx
from fastapi import APIRouter, Depends, HTTPException, Request, Response, WebSocket, status
from fastapi.responses import PlainTextResponse, RedirectResponse
from pydantic import BaseModel, Field
from starlette.websockets import WebSocketDisconnect
from websockets.asyncio.client import connect as ws_connect
from websockets.exceptions import ConnectionClosed, InvalidHandshake
from websockets.typing import Subprotocol

from app import schemas
from app.deps import require_token, token_matches

log = logging.getLogger("bonedrill.viewer")

PREFIX = "/viewer"
COOKIE = "bonedrill_viewer"
SESSION_S = 12 * 3600
"""Life of a viewer session cookie (a working day)."""
_PLAN_ID = re.compile(r"^[A-Za-z0-9_-]{1,64}$")
_UPSTREAM_TIMEOUT_S = 10.0

router = APIRouter(include_in_schema=False)
session_router = APIRouter(tags=["viewer"], responses=schemas.ERROR_RESPONSES)


class ViewerSessionOut(BaseModel):
    """Where the 3D viewer is, after ``POST /api/viewer/session`` set its cookie."""

    url: str = Field(description="The viewer's address on this server; add ?plan=<id>.")
    running: bool = Field(description="False when the viewer is off or could not start.")
    expires_in_s: int = Field(description="Life of the session cookie.")


def viewer_path(plan_id: str | None = None) -> str:
    """The viewer's address on this server (of one plan when ``plan_id`` is given)."""
    return f"{PREFIX}/" if plan_id is None else f"{PREFIX}/plan/{plan_id}/"


def _sign(token: str, expires: int) -> str:
    msg = f"viewer-session:{expires}".encode()
    return hmac.new(token.encode(), msg, hashlib.sha256).hexdigest()


def session_cookie(token: str, now: float | None = None) -> str:
    """A cookie value valid for ``SESSION_S``: ``<expiry>.<HMAC(token, expiry)>``."""
    expires = int((time.time() if now is None else now) + SESSION_S)
    return f"{expires}.{_sign(token, expires)}"


def cookie_valid(token: str, value: str | None, now: float | None = None) -> bool:
    """Whether a cookie value was made with this token and has not expired."""
    if not value or "." not in value:
        return False
    raw_exp, sig = value.split(".", 1)
    if not raw_exp.isdigit():
        return False
    expires = int(raw_exp)
    if expires < (time.time() if now is None else now):
        return False
    return hmac.compare_digest(_sign(token, expires), sig)


def _set_cookie(response: Response, token: str, *, secure: bool) -> None:
    response.set_cookie(
        COOKIE,
        session_cookie(token),
        max_age=SESSION_S,
        path=PREFIX,
        httponly=True,
        samesite="strict",
        secure=secure,
    )


def _bearer(headers: Any) -> str | None:
    auth = headers.get("authorization") or ""
    scheme, _, cred = auth.partition(" ")
    return cred.strip() if scheme.lower() == "bearer" else None


def _authorised(token: str, cookies: dict[str, str], headers: Any) -> bool:
    return cookie_valid(token, cookies.get(COOKIE)) or token_matches(token, _bearer(headers))


def _upstream_port(app: Any) -> tuple[int, str] | None:
    """(port, gate) of the running viser server, None when the viewer is off."""
    handle = getattr(app.state, "viewer", None)
    if handle is None:
        return None
    return handle.server.get_port(), handle.gate


def _plan_part(rest: str) -> tuple[str | None, bool]:
    """(plan id, is a page address) of a path below /viewer/: '', 'plan/<id>' or 'plan/<id>/'."""
    parts = [p for p in rest.split("/") if p]
    if not parts:
        return None, True
    if len(parts) == 2 and parts[0] == "plan" and _PLAN_ID.match(parts[1]):
        return parts[1], True
    return None, False


@session_router.post(
    "/api/viewer/session", dependencies=[Depends(require_token)], response_model=ViewerSessionOut
)
def open_session(request: Request, response: Response) -> ViewerSessionOut:
    """Set the 3D viewer's session cookie (HttpOnly, SameSite=Strict, path /viewer)."""
    _set_cookie(response, request.app.state.token, secure=request.url.scheme == "https")
    return ViewerSessionOut(
        url=viewer_path(), running=_upstream_port(request.app) is not None, expires_in_s=SESSION_S
    )


def _refused() -> PlainTextResponse:
    return PlainTextResponse(
        "The 3D viewer needs the access token: open it from the web page (its 'Open in 3D "
        "viewer' link signs this browser in), or add ?token=<token> to the address once.",
        status_code=status.HTTP_401_UNAUTHORIZED,
        headers={"WWW-Authenticate": "Bearer"},
    )


@router.get(PREFIX)
def viewer_bare(request: Request) -> RedirectResponse:
    query = f"?{request.url.query}" if request.url.query else ""
    return RedirectResponse(f"{PREFIX}/{query}", status.HTTP_307_TEMPORARY_REDIRECT)


@router.get(PREFIX + "/{rest:path}")
async def viewer_page(request: Request, rest: str) -> Response:
    """viser's page (its one HTML file) for an authorised browser."""
    token: str = request.app.state.token
    query = dict(request.query_params)
    given = query.pop("token", None)
    plan_id, is_page = _plan_part(rest)
    if is_page and plan_id is None and "plan" in query:
        wanted = query.pop("plan")
        if not _PLAN_ID.match(wanted):
            raise HTTPException(status.HTTP_422_UNPROCESSABLE_CONTENT, "?plan= is not a plan id")
        plan_id = wanted
    if given is not None:
        if not token_matches(token, given):
            raise HTTPException(status.HTTP_403_FORBIDDEN, "the token is not valid")
        # the cookie from here on; the address loses the token (history, logs)
        where = viewer_path(plan_id) + (f"?{urlencode(query)}" if query else "")
        redirect = RedirectResponse(where, status.HTTP_303_SEE_OTHER)
        _set_cookie(redirect, token, secure=request.url.scheme == "https")
        return redirect
    if not _authorised(token, request.cookies, request.headers):
        return _refused()
    if plan_id is not None and rest.strip("/") != f"plan/{plan_id}":
        where = viewer_path(plan_id) + (f"?{urlencode(query)}" if query else "")
        return RedirectResponse(where, status.HTTP_307_TEMPORARY_REDIRECT)
    upstream = _upstream_port(request.app)
    if upstream is None:
        return PlainTextResponse(
            "The 3D viewer is not running on this server (BONEDRILL_VISER_PORT=0, or it could "
            "not start: the server log says why).",
            status_code=status.HTTP_503_SERVICE_UNAVAILABLE,
        )
    port, _gate = upstream
    target = "/" if is_page else "/" + rest
    headers = {"accept-encoding": request.headers.get("accept-encoding", "identity")}
    try:
        async with (
            httpx.AsyncClient(timeout=_UPSTREAM_TIMEOUT_S) as client,
            client.stream("GET", f"http://127.0.0.1:{port}{target}", headers=headers) as r,
        ):
            body = b"".join([chunk async for chunk in r.aiter_raw()])  # gzip stays gzip
    except httpx.HTTPError as exc:
        log.warning("the 3D viewer did not answer: %s", exc)
        return PlainTextResponse(
            "The 3D viewer did not answer.", status_code=status.HTTP_502_BAD_GATEWAY
        )
    out = {
        k: v
        for k, v in r.headers.items()
        if k.lower() in ("content-type", "content-encoding") and v
    }
    out["cache-control"] = "no-store"
    out["vary"] = "Accept-Encoding"
    return Response(body, r.status_code, out)


def _same_origin(headers: Any) -> bool:
    """A browser's websocket from a page of this server (or no Origin: not a browser)."""
    origin = headers.get("origin")
    if origin is None:
        return True
    host = headers.get("host")
    return host is not None and urlsplit(origin).netloc.lower() == host.lower()


async def _pipe(ws: WebSocket, upstream_path: str) -> None:
    token: str = ws.app.state.token
    if not _authorised(token, ws.cookies, ws.headers) or not _same_origin(ws.headers):
        await ws.close(code=status.WS_1008_POLICY_VIOLATION)  # before accept: HTTP 403
        return
    upstream = _upstream_port(ws.app)
    if upstream is None:
        await ws.close(code=status.WS_1013_TRY_AGAIN_LATER)
        return
    port, gate = upstream
    offered = [Subprotocol(p) for p in ws.scope.get("subprotocols", [])]
    url = f"ws://127.0.0.1:{port}/{gate}{upstream_path}"
    try:
        up = await ws_connect(
            url,
            subprotocols=offered or None,
            max_size=None,  # the cloud of a large scan is one message of tens of MB
            compression=None,
            open_timeout=_UPSTREAM_TIMEOUT_S,
            ping_interval=None,  # the same host: no dead link to detect
        )
    except (OSError, InvalidHandshake, TimeoutError) as exc:
        log.warning("the 3D viewer refused the proxy's websocket: %s", exc)
        await ws.close(code=status.WS_1011_INTERNAL_ERROR)
        return
    await ws.accept(subprotocol=up.subprotocol)

    async def downstream() -> None:
        async for msg in up:
            if isinstance(msg, bytes):
                await ws.send_bytes(msg)
            else:
                await ws.send_text(msg)

    async def upstream_() -> None:
        while True:
            msg = await ws.receive()
            if msg["type"] == "websocket.disconnect":
                return
            if msg.get("bytes") is not None:
                await up.send(msg["bytes"])
            elif msg.get("text") is not None:
                await up.send(msg["text"])

    tasks = [asyncio.create_task(downstream()), asyncio.create_task(upstream_())]
    try:
        await asyncio.wait(tasks, return_when=asyncio.FIRST_COMPLETED)
    finally:
        for t in tasks:
            t.cancel()
        for t in tasks:
            with contextlib.suppress(
                asyncio.CancelledError, ConnectionClosed, WebSocketDisconnect, RuntimeError
            ):
                await t
        await up.close()
        with contextlib.suppress(RuntimeError, WebSocketDisconnect):
            await ws.close(code=up.close_code or 1000, reason=up.close_reason or "")


@router.websocket(PREFIX)
async def viewer_socket_root(ws: WebSocket) -> None:
    await _pipe(ws, "")


@router.websocket(PREFIX + "/{rest:path}")
async def viewer_socket(ws: WebSocket, rest: str) -> None:
    plan_id, is_page = _plan_part(rest)
    if not is_page:
        await ws.close(code=status.WS_1008_POLICY_VIOLATION)
        return
    await _pipe(ws, "" if plan_id is None else f"/plan/{plan_id}")
