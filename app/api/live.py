"""Websockets: the live wrench stream into the recognizer, and watchers of a run."""

from __future__ import annotations

import asyncio
import contextlib
import json
import logging
from typing import Any

from fastapi import APIRouter, WebSocket, WebSocketDisconnect
from fastapi.concurrency import run_in_threadpool

from app.deps import websocket_authorised
from app.live import LiveRun, RunManager, parse_samples
from app.store import Conflict, NotFound
from services.errors import DomainError

router = APIRouter(tags=["live"])
log = logging.getLogger("bonedrill.live")


def _dumps(msg: dict[str, Any]) -> str:
    return json.dumps(msg, allow_nan=False, default=float)


@router.websocket("/api/plans/{plan_id}/live")
async def live(ws: WebSocket, plan_id: str, run_id: str | None = None) -> None:
    """Stream samples (spec section 10); one answer per message, after it is stored."""
    if not await websocket_authorised(ws):
        return
    manager: RunManager = ws.app.state.manager
    try:
        lr = await run_in_threadpool(manager.open_run, plan_id, run_id=run_id)
    except (NotFound, Conflict, DomainError) as exc:
        code = 4404 if isinstance(exc, NotFound) else 4409
        await ws.close(code=code, reason=str(exc)[:120])
        return
    await ws.accept()
    send_lock = asyncio.Lock()

    async def send(msg: dict[str, Any]) -> None:
        async with send_lock:
            await ws.send_text(_dumps(msg))

    lr.notify = send
    # Answers go out in order, each once its samples are committed; reading goes on meanwhile.
    answers: asyncio.Queue[asyncio.Future[dict[str, Any]] | None] = asyncio.Queue(maxsize=1024)
    sender = asyncio.create_task(_send_answers(answers, send))
    try:
        while True:
            text = await ws.receive_text()
            await answers.put(asyncio.ensure_future(_handle(manager, lr, text)))
    except WebSocketDisconnect:
        pass
    except Exception:
        log.exception("live connection of run %s failed", lr.id)
    finally:
        with contextlib.suppress(asyncio.QueueFull):
            answers.put_nowait(None)
        with contextlib.suppress(Exception):
            await asyncio.wait_for(sender, timeout=5)
        sender.cancel()
        manager.release(lr)


async def _handle(manager: RunManager, lr: LiveRun, text: str) -> dict[str, Any]:
    try:
        message = json.loads(text)
    except json.JSONDecodeError as exc:
        return {"error": f"message is not JSON: {exc.msg} at position {exc.pos}", "run_id": lr.id}
    try:
        samples = parse_samples(message)
        return await manager.ingest(lr, samples)
    except DomainError as exc:
        return {
            "error": str(exc),
            "run_id": lr.id,
            "stop": lr.rec.stopped,
            "state": int(lr.rec.state),
        }


async def _send_answers(
    answers: asyncio.Queue[asyncio.Future[dict[str, Any]] | None], send: Any
) -> None:
    while True:
        fut = await answers.get()
        if fut is None:
            return
        try:
            msg = await fut
        except Exception as exc:  # storage failed: say so, never pretend it was stored
            msg = {"error": f"the samples could not be stored ({type(exc).__name__}); resend them"}
        with contextlib.suppress(Exception):
            await send(msg)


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
        await ws.close(code=4404, reason=str(exc)[:120])
        return
    await ws.accept()
    q = manager.subscribe(plan_id=plan_id, run_id=run_id)
    try:
        await ws.send_text(_dumps(manager.hello(plan_id=plan_id, run_id=run_id)))
        receiver = asyncio.create_task(ws.receive_text())  # notices the watcher leaving
        while True:
            getter = asyncio.create_task(q.get())
            done, _ = await asyncio.wait({getter, receiver}, return_when=asyncio.FIRST_COMPLETED)
            if receiver in done:
                getter.cancel()
                if receiver.exception() is not None:
                    break
                receiver = asyncio.create_task(ws.receive_text())
                continue
            await ws.send_text(_dumps(getter.result()))
    except (WebSocketDisconnect, RuntimeError):
        pass
    finally:
        manager.unsubscribe(q)


@router.websocket("/api/plans/{plan_id}/watch")
async def watch_plan(ws: WebSocket, plan_id: str) -> None:
    """The plan's current run: state, switch positions, stop, decimated thrust (~30 msg/s)."""
    await _watch(ws, plan_id=plan_id)


@router.websocket("/api/runs/{run_id}/watch")
async def watch_run(ws: WebSocket, run_id: str) -> None:
    """One run's state, switch positions, stop and decimated thrust (~30 msg/s)."""
    await _watch(ws, run_id=run_id)
