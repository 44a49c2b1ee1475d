"""Websockets: the live wrench stream into the recognizer, and watchers of a run.

Close codes (after accept, so that the client sees code and reason): 4404 unknown plan or
run, 4409 conflict (another connected run of the plan, a run already streaming, taken
over), 4429 a limit of the real-time path (sessions, watchers).
"""

from __future__ import annotations

import asyncio
import contextlib
import functools
import logging
import time
from collections.abc import Callable
from typing import Any

from anyio import CapacityLimiter, to_thread
from fastapi import APIRouter, WebSocket, WebSocketDisconnect
from fastapi.concurrency import run_in_threadpool

from app.deps import websocket_authorised
from app.live import Busy, LiveRun, RateLimit, RunManager, parse_samples
from app.live.events import RunEvent, SamplesRecognized
from app.live.messages import MAX_BATCH, dumps, loads
from app.store import Conflict, NotFound
from services.errors import DomainError

router = APIRouter(tags=["live"])
log = logging.getLogger("bonedrill.live")


def _close_code(exc: Exception) -> int:
    if isinstance(exc, NotFound):
        return 4404
    if isinstance(exc, Busy):
        return 4429
    return 4409


@router.websocket("/api/plans/{plan_id}/live")
async def live(
    ws: WebSocket, plan_id: str, run_id: str | None = None, takeover: bool = False
) -> None:
    """Stream samples (spec section 10); one answer per message, as soon as it is recognized."""
    if not await websocket_authorised(ws):
        return
    manager: RunManager = ws.app.state.manager
    try:
        # its own few threads: a robot connects even while simulations fill the worker pool
        lr = await to_thread.run_sync(
            functools.partial(manager.open_run, plan_id, run_id=run_id, takeover=takeover),
            limiter=_open_limiter(),
        )
    except (NotFound, Conflict, Busy, DomainError) as exc:
        # Accepted, then closed: a close before the handshake reaches the client as a bare
        # HTTP 403 (uvicorn), indistinguishable from a bad token; this way code and reason do.
        await _refuse(ws, _close_code(exc), str(exc))
        return
    try:
        await ws.accept()
    except Exception:  # the client left during the handshake: the run must not stay taken
        manager.release(lr)
        raise
    send_lock = asyncio.Lock()

    async def send(msg: dict[str, Any]) -> None:
        async with send_lock:
            await ws.send_text(dumps(msg))

    lr.notify = send
    timing = bool(getattr(ws.app.state, "live_timing", False))
    limit = RateLimit(manager.limits.rate_hz, burst=max(MAX_BATCH, manager.limits.rate_hz / 2))
    try:
        while True:
            message = await ws.receive()
            if message["type"] == "websocket.disconnect":
                break
            if lr.evicted is not None:  # another run of the plan took over
                await ws.close(code=4409, reason=lr.evicted[:120])
                break
            arrived = time.perf_counter()
            data = message.get("text")
            if data is None:
                data = message.get("bytes") or b""
            answer = await _handle(manager, lr, data, limit)
            if timing:  # arrival of the message to its answer (a benchmark's setting)
                answer["server_ms"] = (time.perf_counter() - arrived) * 1e3
            # Answered in the same step as the read (no queue, no task hop): nothing, not
            # the watchers' fan-out, gets in front. The send awaits only when the client's
            # socket is full (it stopped reading); then this session alone stops reading.
            try:
                await send(answer)
            except (OSError, RuntimeError):  # gone mid-answer (its next receive says how)
                break
            manager.fan_out_due()  # the watchers' tick, once the robot has its answer
    except WebSocketDisconnect:
        pass
    except Exception:
        log.exception("live connection of run %s failed", lr.id)
    finally:
        # Free the run first, so that the client may resume it at once.
        manager.release(lr)


async def _refuse(ws: WebSocket, code: int, reason: str) -> None:
    await ws.accept()
    # A close reason is at most 123 bytes of UTF-8.
    await ws.close(code=code, reason=reason.encode()[:120].decode(errors="ignore"))


_OPEN_LIMITER: list[CapacityLimiter] = []


def _open_limiter() -> CapacityLimiter:
    if not _OPEN_LIMITER:
        _OPEN_LIMITER.append(CapacityLimiter(4))
    return _OPEN_LIMITER[0]


def _rate_limited(lr: LiveRun, limit: RateLimit, n: int | None) -> dict[str, Any]:
    what = "this message was" if n is None else f"these {n} samples were"
    return lr.error_answer(
        f"rate limit: more than {limit.rate_hz:g} samples/s on this session (bursts up to "
        f"{limit.burst:g}); {what} not recognized",
        code="rate_limited",
    )


async def _handle(
    manager: RunManager, lr: LiveRun, data: str | bytes, limit: RateLimit
) -> dict[str, Any]:
    """Recognize one message now (its samples queued for storage); the answer to send."""
    if limit.empty():  # the bucket is empty: refused before the costly parse
        return _rate_limited(lr, limit, None)
    try:
        samples = parse_samples(loads(data))
        if not limit.take(len(samples)):
            return _rate_limited(lr, limit, len(samples))
        return await manager.submit_message(lr, samples)
    except DomainError as exc:
        return lr.error_answer(str(exc))


def _watcher(
    q: asyncio.Queue[str], *, plan_id: str | None, run_id: str | None
) -> Callable[[RunEvent], None]:
    """A subscriber putting the watched run's state messages in ``q`` (newest kept)."""

    def on_event(ev: RunEvent) -> None:
        if not isinstance(ev, SamplesRecognized):
            return  # state changes and stops arrive in the run's next state message
        if run_id is not None:
            if ev.run_id != run_id:
                return
        elif ev.plan_id != plan_id or not ev.current:  # a plan's watchers follow its run
            return
        if q.full():  # a slow watcher loses old messages, never slows the run
            with contextlib.suppress(asyncio.QueueEmpty):
                q.get_nowait()
        q.put_nowait(ev.text or dumps(ev.message))

    return on_event


async def _watch(ws: WebSocket, *, plan_id: str | None = None, run_id: str | None = None) -> None:
    if not await websocket_authorised(ws):
        return
    manager: RunManager = ws.app.state.manager
    try:
        if run_id is not None:
            await run_in_threadpool(manager.store.run, run_id)
        elif plan_id is not None:
            await run_in_threadpool(manager.store.plan, plan_id)
    except NotFound as exc:
        await _refuse(ws, 4404, str(exc))
        return
    cap = manager.limits.max_watchers
    if manager.n_watchers >= cap:
        await _refuse(
            ws, 4429, f"{manager.n_watchers} watchers connected, the most allowed (max_watchers)"
        )
        return
    manager.n_watchers += 1
    try:
        await ws.accept()
    except Exception:
        manager.n_watchers -= 1
        raise
    q: asyncio.Queue[str] = asyncio.Queue(maxsize=256)
    unsubscribe = manager.events.subscribe(_watcher(q, plan_id=plan_id, run_id=run_id))

    async def pump() -> None:  # one task per watcher, no task per message
        with contextlib.suppress(Exception):
            await ws.send_text(dumps(manager.hello(plan_id=plan_id, run_id=run_id)))
            while True:
                await ws.send_text(await q.get())

    pumper = asyncio.create_task(pump())
    try:
        while True:  # whatever a watcher sends is ignored; it may only leave
            message = await ws.receive()
            if message["type"] == "websocket.disconnect" or pumper.done():
                break
    except (WebSocketDisconnect, RuntimeError):
        pass
    finally:
        unsubscribe()
        manager.n_watchers -= 1
        pumper.cancel()
        with contextlib.suppress(asyncio.CancelledError, Exception):
            await pumper


@router.websocket("/api/plans/{plan_id}/watch")
async def watch_plan(ws: WebSocket, plan_id: str) -> None:
    """The plan's connected run: state, switch positions, stop, decimated thrust (~30 msg/s)."""
    await _watch(ws, plan_id=plan_id)


@router.websocket("/api/runs/{run_id}/watch")
async def watch_run(ws: WebSocket, run_id: str) -> None:
    """One run's state, switch positions, stop and decimated thrust (~30 msg/s)."""
    await _watch(ws, run_id=run_id)
