"""Websockets: the live wrench stream into the recognizer, and watchers of a run."""

from __future__ import annotations

import asyncio
import contextlib
import json
import logging
import time
from typing import Any

from fastapi import APIRouter, WebSocket, WebSocketDisconnect
from fastapi.concurrency import run_in_threadpool

from app.deps import websocket_authorised
from app.live import LiveRun, RunManager, parse_samples
from app.plans import Plans
from app.store import Conflict, NotFound
from services.errors import DomainError, InvalidSample

router = APIRouter(tags=["live"])
log = logging.getLogger("bonedrill.live")

_Pending = tuple[float, "asyncio.Future[None] | None", dict[str, Any]]
"""A message's arrival (perf_counter, s), its commit (None for a refused message), its answer."""
_encoder = json.JSONEncoder(allow_nan=False, default=float)
MAX_MESSAGE_BYTES = 1024 * 1024
"""Largest message read: twice a batch of MAX_BATCH samples at full float precision (about
0.5 MB); a larger one is refused before it is parsed, which would hold up every session."""


def _dumps(msg: dict[str, Any]) -> str:
    return _encoder.encode(msg)


@router.websocket("/api/plans/{plan_id}/live")
async def live(ws: WebSocket, plan_id: str, run_id: str | None = None) -> None:
    """Stream samples (spec section 10); one answer per message, after it is stored."""
    if not await websocket_authorised(ws):
        return
    manager: RunManager = ws.app.state.manager
    try:
        service: Plans = ws.app.state.plans  # an armed stop that cannot work: refused (409)
        await run_in_threadpool(lambda: service.require_stop_feasible(service.get(plan_id)))
        lr = await run_in_threadpool(manager.open_run, plan_id, run_id=run_id)
    except (NotFound, Conflict, DomainError) as exc:
        # Accepted, then closed: a close before the handshake reaches the client as a bare
        # HTTP 403 (uvicorn), indistinguishable from a bad token; this way code and reason do.
        await _refuse(ws, 4404 if isinstance(exc, NotFound) else 4409, str(exc))
        return
    try:
        await ws.accept()
    except Exception:  # the client left during the handshake: the run must not stay taken
        manager.release(lr)
        raise
    send_lock = asyncio.Lock()

    async def send(msg: dict[str, Any]) -> None:
        async with send_lock:
            await ws.send_text(_dumps(msg))

    lr.notify = send
    # Each message is recognized as it is read; its answer goes out, in order, once its
    # samples are committed. Reading goes on meanwhile (up to 1024 answers pending).
    answers: asyncio.Queue[_Pending | None] = asyncio.Queue(maxsize=1024)
    timing = bool(getattr(ws.app.state, "live_timing", False))
    sender = asyncio.create_task(_send_answers(answers, send, lr.id, timing=timing))
    try:
        while True:
            message = await ws.receive()
            if message["type"] == "websocket.disconnect":
                break
            arrived = time.perf_counter()
            data = message.get("text")
            if data is None:
                data = message.get("bytes") or b""
            done, answer = _handle(manager, lr, data)
            await answers.put((arrived, done, answer))
    except WebSocketDisconnect:
        pass
    except Exception:
        log.exception("live connection of run %s failed", lr.id)
    finally:
        # Free the run first, so that the client may resume it at once; the answers still
        # pending are sent (or, the socket being closed, dropped) below, their samples stored.
        manager.release(lr)
        with contextlib.suppress(Exception):
            await asyncio.wait_for(answers.put(None), timeout=5)
            await asyncio.wait_for(sender, timeout=5)
        sender.cancel()


async def _refuse(ws: WebSocket, code: int, reason: str) -> None:
    await ws.accept()
    # A close reason is at most 123 bytes of UTF-8.
    await ws.close(code=code, reason=reason.encode()[:120].decode(errors="ignore"))


def _loads(data: str | bytes) -> Any:
    """The message's JSON (a text frame, or a binary frame of UTF-8 JSON)."""
    try:
        return json.loads(data if isinstance(data, str) else data.decode())
    except UnicodeDecodeError:
        raise InvalidSample("a binary message must be UTF-8 encoded JSON") from None
    except json.JSONDecodeError as exc:
        raise InvalidSample(f"message is not JSON: {exc.msg} at position {exc.pos}") from None
    except (ValueError, RecursionError) as exc:  # too many digits, too deeply nested
        raise InvalidSample(f"message is not usable JSON: {exc}") from None


def _handle(
    manager: RunManager, lr: LiveRun, data: str | bytes
) -> tuple[asyncio.Future[None] | None, dict[str, Any]]:
    """Recognize one message now; its commit to wait for (None if refused) and its answer."""
    try:
        if len(data) > MAX_MESSAGE_BYTES:
            raise InvalidSample(
                f"a message of {len(data) / 2**20:.1f} MB is larger than the "
                f"{MAX_MESSAGE_BYTES / 2**20:.0f} MB accepted; send smaller batches"
            )
        return manager.submit_samples(lr, parse_samples(_loads(data)))
    except DomainError as exc:
        return None, {
            "error": str(exc),
            "run_id": lr.id,
            "stop": lr.rec.stopped,
            "state": int(lr.rec.state),
            "n_samples": lr.n_samples,  # where the run is: a reconnected robot goes on from here
        }


async def _send_answers(
    answers: asyncio.Queue[_Pending | None], send: Any, run_id: str, *, timing: bool
) -> None:
    while True:
        item = await answers.get()
        if item is None:
            return
        arrived, done, msg = item
        if done is not None:
            try:
                await done
            except Exception as exc:  # storage failed: say so, never pretend it was stored
                msg = {
                    "error": f"recognized but not stored ({type(exc).__name__}): "
                    "the stored run lacks these samples",
                    "run_id": run_id,
                }
        if timing:  # arrival of the message to its answer, committed (a benchmark's setting)
            msg["server_ms"] = (time.perf_counter() - arrived) * 1e3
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
        await _refuse(ws, 4404, str(exc))
        return
    await ws.accept()
    q = manager.subscribe(plan_id=plan_id, run_id=run_id)
    receiver = asyncio.create_task(ws.receive())  # notices the watcher leaving
    getter: asyncio.Task[dict[str, Any]] | None = None
    try:
        await ws.send_text(_dumps(manager.hello(plan_id=plan_id, run_id=run_id)))
        while True:
            getter = asyncio.create_task(q.get())
            done, _ = await asyncio.wait({getter, receiver}, return_when=asyncio.FIRST_COMPLETED)
            if getter in done:
                await ws.send_text(_dumps(getter.result()))
            else:
                getter.cancel()
            if receiver in done:  # whatever a watcher sends is ignored; it may only leave
                if receiver.exception() is not None:
                    break
                if receiver.result()["type"] == "websocket.disconnect":
                    break
                receiver = asyncio.create_task(ws.receive())
    except (WebSocketDisconnect, RuntimeError):
        pass
    finally:
        manager.unsubscribe(q)
        for task in (receiver, getter):
            if task is not None:
                task.cancel()


@router.websocket("/api/plans/{plan_id}/watch")
async def watch_plan(ws: WebSocket, plan_id: str) -> None:
    """The plan's current run: state, switch positions, stop, decimated thrust (~30 msg/s)."""
    await _watch(ws, plan_id=plan_id)


@router.websocket("/api/runs/{run_id}/watch")
async def watch_run(ws: WebSocket, run_id: str) -> None:
    """One run's state, switch positions, stop and decimated thrust (~30 msg/s)."""
    await _watch(ws, run_id=run_id)
