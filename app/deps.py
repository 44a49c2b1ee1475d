"""Dependencies shared by the routers: the store, the run manager, the access token.

All ``async``: they do no I/O, and FastAPI runs a plain ``def`` dependency in its thread
pool, a hop of ~0.1 ms per dependency per request (more on a loaded machine)."""

from __future__ import annotations

import hmac
from typing import Annotated

from fastapi import Depends, HTTPException, Request, WebSocket, status
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer

from app.live import RunManager
from app.plans import Plans, SimulationCache
from app.store import Store

_bearer = HTTPBearer(auto_error=False, description="The token printed at start or BONEDRILL_TOKEN.")


def token_matches(expected: str, given: str | None) -> bool:
    """Constant-time comparison (no early exit that would leak the token's prefix)."""
    return given is not None and hmac.compare_digest(expected.encode(), given.encode())


async def require_token(
    request: Request,
    credentials: Annotated[HTTPAuthorizationCredentials | None, Depends(_bearer)],
) -> None:
    if credentials is None:
        raise HTTPException(
            status.HTTP_401_UNAUTHORIZED,
            "missing bearer token: send 'Authorization: Bearer <token>'",
            headers={"WWW-Authenticate": "Bearer"},
        )
    if credentials.scheme.lower() != "bearer" or not token_matches(
        request.app.state.token, credentials.credentials
    ):
        raise HTTPException(status.HTTP_403_FORBIDDEN, "the bearer token is not valid")


async def get_store(request: Request) -> Store:
    return request.app.state.store


async def get_manager(request: Request) -> RunManager:
    return request.app.state.manager


async def get_sims(request: Request) -> SimulationCache:
    return request.app.state.sims


async def get_plans(request: Request) -> Plans:
    return request.app.state.plans


async def websocket_authorised(ws: WebSocket) -> bool:
    """Check ``?token=``; refuse the handshake (HTTP 403) when it is missing or wrong."""
    if token_matches(ws.app.state.token, ws.query_params.get("token")):
        return True
    await ws.close(code=status.WS_1008_POLICY_VIOLATION, reason="missing or invalid ?token=")
    return False


StoreDep = Annotated[Store, Depends(get_store)]
ManagerDep = Annotated[RunManager, Depends(get_manager)]
SimsDep = Annotated[SimulationCache, Depends(get_sims)]
PlansDep = Annotated[Plans, Depends(get_plans)]
