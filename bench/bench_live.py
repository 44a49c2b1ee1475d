"""The live websocket on a real uvicorn over loopback: throughput, latency, concurrent sessions.

The server is a separate process (``tests/app/uvicorn_server.py``: ``create_app`` on a
temporary data directory, SQLite, the answers' ``server_ms`` timing switched on); the client
is this process (``websockets``, messages encoded before the clock starts). The stream is the
wrench simulator over a phantom plan (spec section 9), cycled with time shifted when a run
needs more than its 25 s.

- (a) samples/s one way, one session: the client sends as fast as the server takes them (at
  most ``--window`` messages unanswered), in batches of 100 and 10 and as pipelined
  single-sample messages; the time is until the last answer, so every sample counted is
  committed. Goal: 7 kHz sustained with room to spare.
- (b) round trip at 1 kHz, single-sample messages: client send -> answer (p50, p99, max),
  and the server's own time per message (``server_ms``: arrival to committed answer).
  Goal: p99 server time <= 2 ms.
- (c) ``--sessions`` concurrent 1 kHz sessions of single-sample messages for ``--duration-s``
  (default 60 s), each on a plan of its own (one connected run per plan): every sample
  counted in the database at the end, errors counted.
- (e) the reference: a bare uvicorn JSON echo (a websocket endpoint that json-loads each
  message and json-dumps it back, on the same uvicorn settings as the server), fed the same
  1 kHz single-sample stream as (b): its server CPU per message is the floor that (b)'s is
  held against (issue 18.5: live CPU per message <= 2x the echo).
- (d) a hostile hospital, ``--hostile-runs`` times: a 1 kHz robot (single-sample messages)
  drills its plan to the STOP while, from another process, ``--sims`` concurrent simulate
  requests, ``--watchers`` watchers of the robot's plan, a client pipelining 2000-sample
  messages on another plan, and a 5 s SQLite write lock (taken 2.5 s before the expected
  STOP) go on together; the server has its default rate limit (14 kHz a session). Figures:
  the STOP's delay after the triggering sample was sent, the round trip p99, false stall
  STOPs, the storage lag. Goal (issue 14): STOP <= 20 ms, p99 <= 10 ms, no false stall STOP.

Usage: ``.venv/bin/python bench/bench_live.py [--duration-s 60] [--latency-s 20] [--quick]
[--only d] [--only e]``.
The machine's other load shares the cores; the table says how many there are.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import json
import multiprocessing
import os
import sqlite3
import sys
import tempfile
import threading
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import httpx  # noqa: E402
from fastapi import FastAPI, WebSocket, WebSocketDisconnect  # noqa: E402
from websockets.asyncio.client import ClientConnection, connect  # noqa: E402

from services.recognizer import Sample  # noqa: E402
from tests.app.uvicorn_server import (  # noqa: E402
    AUTH,
    LiveServer,
    batch_text,
    plan_simulation,
    plan_stream,
)

PHANTOM = {"seed": 1, "lateral_mm": 6.0}


@dataclass
class Result:
    name: str
    figures: dict[str, str] = field(default_factory=dict)
    ok: bool = True
    note: str = ""


def _cpu_s(pid: int) -> float:
    """CPU time (user + system, all threads) of process ``pid`` so far (s); NaN off Linux."""
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    except OSError:
        return float("nan")
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


class _Cpu:
    """CPU used by the server process and by this client during a ``with`` block."""

    def __init__(self, server: LiveServer | EchoServer) -> None:
        if server.proc is None:
            raise RuntimeError("the server is not running")
        self.pid = server.proc.pid

    def __enter__(self) -> _Cpu:
        self.server0, self.client0, self.wall0 = (
            _cpu_s(self.pid),
            time.process_time(),
            time.perf_counter(),
        )
        return self

    def __exit__(self, *exc: object) -> None:
        self.server_s = _cpu_s(self.pid) - self.server0
        self.client_s = time.process_time() - self.client0
        self.wall_s = time.perf_counter() - self.wall0

    def figures(self, n_messages: int, n_samples: int) -> dict[str, str]:
        return {
            "server CPU us/message": f"{self.server_s / n_messages * 1e6:.0f}",
            "server CPU us/sample": f"{self.server_s / n_samples * 1e6:.1f}",
            "server / client cores": (
                f"{self.server_s / self.wall_s:.2f} / {self.client_s / self.wall_s:.2f}"
            ),
        }


def _pcts(values: Sequence[float]) -> str:
    """``p50/p99/max`` in ms, or n/a (a server without the timing)."""
    if not values:
        return "n/a"
    return f"{_q(values, 0.5):.2f}/{_q(values, 0.99):.2f}/{max(values):.2f}"


def _q(values: Sequence[float], p: float) -> float:
    v = sorted(values)
    return v[min(len(v) - 1, int(round(p * (len(v) - 1))))] if v else float("nan")


def _cycled(samples: Sequence[Sample], n: int, *, t_shift_s: float = 0.0) -> list[Sample]:
    """``n`` samples: the stream repeated with its time shifted so that t keeps increasing."""
    period = samples[-1].t_s - samples[0].t_s + (samples[1].t_s - samples[0].t_s)
    out = []
    for i in range(n):
        k, j = divmod(i, len(samples))
        s = samples[j]
        out.append(Sample(s.t_s + k * period + t_shift_s, s.depth_mm, s.wrench))
    return out


async def _send_paced(ws: Any, texts: Sequence[str], rate_hz: float, sent_at: Any) -> float:
    """Send ``texts`` on the robot's own clock at ``rate_hz``, noting each send time in
    ``sent_at``; the seconds the whole stream took."""
    t0 = time.perf_counter()
    for i, text in enumerate(texts):
        delay = t0 + i / rate_hz - time.perf_counter()
        if delay > 0.0005:
            await asyncio.sleep(delay)
        sent_at[i] = time.perf_counter()
        await ws.send(text)
    return time.perf_counter() - t0


async def _open(server: LiveServer, plan_id: str) -> ClientConnection:
    return await connect(
        server.ws_url(f"/api/plans/{plan_id}/live"), compression=None, max_queue=None
    )


# --- (a) throughput --------------------------------------------------------------------------


async def throughput(
    server: LiveServer, plan_id: str, samples: Sequence[Sample], *, batch: int, window: int
) -> dict[str, Any]:
    texts = [batch_text(samples[i : i + batch]) for i in range(0, len(samples), batch)]
    ws = await _open(server, plan_id)
    errors = 0
    last: dict[str, Any] = {}
    credit = asyncio.Semaphore(window)

    async def reader() -> None:
        nonlocal errors, last
        for _ in texts:
            a = json.loads(await ws.recv())
            credit.release()
            if "error" in a:
                errors += 1
            last = a

    t0 = time.perf_counter()
    task = asyncio.create_task(reader())
    for text in texts:
        await credit.acquire()
        await ws.send(text)
    await task
    dt = time.perf_counter() - t0
    await ws.close()
    return {
        "samples_s": len(samples) / dt,
        "messages_s": len(texts) / dt,
        "errors": errors,
        "n_samples": last.get("n_samples"),
        "run_id": last.get("run_id"),
    }


# --- (b), (c) paced sessions -----------------------------------------------------------------


async def paced(
    server: LiveServer,
    plan_id: str,
    samples: Sequence[Sample],
    *,
    rate_hz: float,
    start_at: float,
) -> dict[str, Any]:
    """Single-sample messages at ``rate_hz`` from ``start_at`` (perf_counter), timed."""
    texts = [batch_text(samples[i : i + 1]) for i in range(len(samples))]
    ws = await _open(server, plan_id)
    sent_at: list[float] = [0.0] * len(texts)
    rtt_ms: list[float] = []
    server_ms: list[float] = []
    errors: list[str] = []
    watchdog: list[str] = []
    behind: list[str] = []  # STOPs because the samples reached the recognizer ever later
    last: dict[str, Any] = {}

    async def reader() -> None:
        nonlocal last
        k = 0
        while k < len(texts):
            a = json.loads(await ws.recv())
            if _unsolicited(a, watchdog, behind):
                continue
            rtt_ms.append((time.perf_counter() - sent_at[k]) * 1e3)
            if "server_ms" in a:
                server_ms.append(a["server_ms"])
            if "error" in a:
                errors.append(a["error"])
            last = a
            k += 1

    task = asyncio.create_task(reader())
    await asyncio.sleep(max(0.0, start_at - time.perf_counter()))
    send_s = await _send_paced(ws, texts, rate_hz, sent_at)
    await task
    await ws.close()
    return {
        "rtt_ms": rtt_ms,
        "server_ms": server_ms,
        "errors": errors,
        "watchdog": watchdog,
        "behind": behind,
        "send_rate_hz": len(texts) / send_s,
        "n_samples": last.get("n_samples"),
        "run_id": last.get("run_id"),
        "stop": last.get("stop"),
        "reason": last.get("reason"),
    }


async def sessions(
    server: LiveServer,
    plan_ids: Sequence[str],
    samples: Sequence[Sample],
    *,
    n: int,
    rate_hz: float,
    duration_s: float,
) -> list[dict[str, Any]]:
    count = int(duration_s * rate_hz)
    start_at = time.perf_counter() + 1.0  # every session connected before the first sample
    return await asyncio.gather(
        *(
            paced(
                server,
                plan_ids[k],
                _cycled(samples, count, t_shift_s=0.0),
                rate_hz=rate_hz,
                start_at=start_at + k / (n * rate_hz),  # interleaved, not all at once
            )
            for k in range(n)
        )
    )


# --- (e) the reference: a bare JSON echo on the same uvicorn ---------------------------------


def _echo_app() -> Any:
    """A FastAPI app whose websocket json-loads each message and json-dumps it back."""
    app = FastAPI()

    @app.get("/api/health")
    def health() -> dict[str, str]:
        return {"status": "ok"}

    @app.websocket("/echo")
    async def echo(ws: WebSocket) -> None:
        await ws.accept()
        with contextlib.suppress(WebSocketDisconnect):
            while True:
                await ws.send_text(json.dumps(json.loads(await ws.receive_text())))

    return app


def _serve_echo(fd: int) -> None:
    """The echo's process: uvicorn with the settings of ``tests.app.uvicorn_server``."""
    import socket

    import uvicorn

    config = uvicorn.Config(
        _echo_app(), log_level="warning", lifespan="on", timeout_graceful_shutdown=10
    )
    with contextlib.suppress(KeyboardInterrupt):  # uvicorn re-raises the SIGINT it handled
        uvicorn.Server(config).run(sockets=[socket.socket(fileno=fd)])


class EchoServer:
    """The echo in a uvicorn subprocess on a free loopback port (a context manager)."""

    def __init__(self) -> None:
        self.port = 0
        self.proc: Any = None

    def url(self, path: str) -> str:
        return f"http://127.0.0.1:{self.port}{path}"

    def ws_url(self, path: str) -> str:
        return f"ws://127.0.0.1:{self.port}{path}"

    def __enter__(self) -> EchoServer:
        import socket
        import subprocess

        sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        sock.bind(("127.0.0.1", 0))
        sock.listen(64)
        self.port = sock.getsockname()[1]
        try:
            self.proc = subprocess.Popen(
                [sys.executable, __file__, "--serve-echo", str(sock.fileno())],
                pass_fds=(sock.fileno(),),
            )
        finally:
            sock.close()
        deadline = time.monotonic() + 60
        while True:
            try:
                if httpx.get(self.url("/api/health"), timeout=2).status_code == 200:
                    return self
            except httpx.HTTPError:
                pass
            if self.proc.poll() is not None or time.monotonic() > deadline:
                self.__exit__()
                raise RuntimeError("the echo server did not come up")
            time.sleep(0.05)

    def __exit__(self, *exc: object) -> None:
        import signal

        if self.proc is not None and self.proc.poll() is None:
            self.proc.send_signal(signal.SIGINT)
            self.proc.wait(20)


async def echo_paced(
    server: EchoServer, samples: Sequence[Sample], *, rate_hz: float
) -> dict[str, Any]:
    """(b)'s client against the echo: single-sample messages at ``rate_hz``, timed."""
    texts = [batch_text(samples[i : i + 1]) for i in range(len(samples))]
    ws = await connect(server.ws_url("/echo"), compression=None, max_queue=None)
    sent_at = [0.0] * len(texts)
    rtt_ms: list[float] = []

    async def reader() -> None:
        for k in range(len(texts)):
            await ws.recv()
            rtt_ms.append((time.perf_counter() - sent_at[k]) * 1e3)

    task = asyncio.create_task(reader())
    await asyncio.sleep(0.5)
    send_s = await _send_paced(ws, texts, rate_hz, sent_at)
    await task
    await ws.close()
    return {"rtt_ms": rtt_ms, "send_rate_hz": len(texts) / send_s}


# --- the run ---------------------------------------------------------------------------------


def _new_plan(http: httpx.Client, server: LiveServer, scan: dict[str, Any], **rec: Any) -> Any:
    path = scan["ground_truth"]["default_path"]
    body = {
        "scan_id": scan["id"],
        "entry_mm": path["entry_mm"],
        "target_mm": path["target_mm"],
        "recognition": rec,
    }
    r = http.post(server.url("/api/plans"), json=body)
    r.raise_for_status()
    return r.json()


def _setup(server: LiveServer) -> tuple[str, list[Sample], httpx.Client, dict[str, Any]]:
    http = httpx.Client(headers=AUTH, timeout=120)
    scan = http.post(server.url("/api/scans/phantom"), json=PHANTOM).json()
    # recognize the whole way; stops change nothing here
    plan = _new_plan(http, server, scan, stop_at=None)
    return plan["id"], plan_stream(plan_simulation(PHANTOM, plan), plan), http, scan


# --- (d) the hostile hospital ----------------------------------------------------------------


def _hold_lock(db_path: str, hold_s: float, at: float) -> None:
    """From ``at`` (perf_counter), hold SQLite's write lock for ``hold_s`` (another process's
    backup or a stuck writer, say)."""
    time.sleep(max(0.0, at - time.perf_counter()))
    db = sqlite3.connect(db_path, timeout=30, isolation_level=None)
    try:
        db.execute("BEGIN IMMEDIATE")
        time.sleep(hold_s)
        db.execute("ROLLBACK")
    finally:
        db.close()


def _adversaries(
    base: str,
    ws_base: str,
    plan: dict[str, Any],
    flood_plan: str,
    n_sims: int,
    n_watchers: int,
    flood: list[str],
    stop: Any,
) -> None:
    """The other process: simulations, watchers and a flooding client until ``stop`` is set.

    At the lowest priority (nice 19): on a real network these clients are other machines; on
    a 2-core box their CPU must not starve the server or the robot (which keep theirs)."""
    os.nice(19)

    async def simulations() -> None:
        async with httpx.AsyncClient(headers=AUTH, timeout=120) as http:
            k = 0

            async def one() -> None:
                nonlocal k
                while not stop.is_set():
                    k += 1
                    mat = {n: v * (1 + 1e-6 * k) for n, v in plan["material"].items()}
                    await http.post(
                        f"{base}/api/plans/{plan['id']}/simulate", json={"material": mat}
                    )

            await asyncio.gather(*(one() for _ in range(n_sims)))

    async def watcher() -> None:
        async with connect(f"{ws_base}/api/plans/{plan['id']}/watch", compression=None) as ws:
            while not stop.is_set():
                try:
                    await asyncio.wait_for(ws.recv(), 0.5)
                except TimeoutError:
                    pass

    async def flooder() -> None:
        async with connect(
            f"{ws_base}/api/plans/{flood_plan}/live", compression=None, max_queue=None
        ) as ws:

            async def drain() -> None:
                while True:
                    await ws.recv()

            reading = asyncio.create_task(drain())
            i = 0
            while not stop.is_set():
                await ws.send(flood[i % len(flood)])
                i += 1
                await asyncio.sleep(0)
            reading.cancel()

    async def main() -> None:
        tasks = [asyncio.create_task(simulations())]
        if flood:
            tasks.append(asyncio.create_task(flooder()))
        tasks += [asyncio.create_task(watcher()) for _ in range(n_watchers)]
        while not stop.is_set():
            await asyncio.sleep(0.1)
        for t in tasks:
            t.cancel()
        await asyncio.gather(*tasks, return_exceptions=True)

    asyncio.run(main())


async def hostile_run(
    server: LiveServer,
    plan: dict[str, Any],
    samples: Sequence[Sample],
    *,
    stop_index: int,
    lock_s: float,
) -> dict[str, Any]:
    """The robot: single samples at 1 kHz until the STOP (plus 0.5 s); its delays."""
    db_path = str(server.data_dir / "bonedrill.sqlite3")
    ws = await _open(server, plan["id"])
    texts = [batch_text(samples[i : i + 1]) for i in range(len(samples))]
    sent_at = [0.0] * len(texts)
    rtt_ms: list[float] = []
    server_ms: list[float] = []  # the server's own time per answer (arrival to answer sent)
    watchdog: list[str] = []
    behind: list[str] = []  # STOPs because the samples reached the recognizer ever later
    errors: list[str] = []
    stop_ms: float | None = None
    stop_server_ms: float | None = None
    lag: list[int] = []
    late_ms = 0.0  # the robot's own lateness (this process starved): a stall it really made
    gap_ms = 0.0  # the robot's longest pause between two sends: what the watchdog sees
    done = asyncio.Event()
    k = 0  # answers read

    async def reader() -> None:
        nonlocal stop_ms, stop_server_ms, k
        while k < len(texts):
            a = json.loads(await ws.recv())
            if _unsolicited(a, watchdog, behind):
                continue
            if "error" in a:
                errors.append(a["error"])
            rtt_ms.append((time.perf_counter() - sent_at[k]) * 1e3)
            if "server_ms" in a:
                server_ms.append(a["server_ms"])
            lag.append(a.get("n_samples", 0) - a.get("stored_through", -1) - 1)
            if a.get("stop") and stop_ms is None:
                stop_ms = rtt_ms[-1]  # the answer to the triggering sample carries the STOP
                stop_server_ms = a.get("server_ms")
                done.set()
            k += 1

    task = asyncio.create_task(reader())
    t0 = time.perf_counter() + 0.2
    lock_at = t0 + max(0.0, stop_index / 1000 - 2.5)
    locker = threading.Thread(target=_hold_lock, args=(db_path, lock_s, lock_at), daemon=True)
    if lock_s > 0:
        locker.start()
    end = len(texts)
    for i, text in enumerate(texts):
        due = t0 + i / 1000
        delay = due - time.perf_counter()
        if delay > 0.0005:
            await asyncio.sleep(delay)
        if done.is_set() and end == len(texts):
            end = i + 500  # half a second past the STOP
        if i >= end:
            break
        sent_at[i] = time.perf_counter()
        late_ms = max(late_ms, (sent_at[i] - due) * 1e3)
        if i:
            gap_ms = max(gap_ms, (sent_at[i] - sent_at[i - 1]) * 1e3)
        await ws.send(text)
    n_sent = min(end, len(texts))
    give_up = time.perf_counter() + 10
    while k < n_sent and time.perf_counter() < give_up and not task.done():
        await asyncio.sleep(0.01)
    task.cancel()
    await ws.close()
    if lock_s > 0:
        await asyncio.to_thread(locker.join, 30)
    return {
        "stop_ms": stop_ms,
        "stop_server_ms": stop_server_ms,
        "rtt_ms": rtt_ms,
        "server_ms": server_ms,
        "watchdog": watchdog,
        "behind": behind,
        "errors": errors,
        "max_lag": max(lag) if lag else 0,
        "late_ms": late_ms,
        "gap_ms": gap_ms,
        "load": os.getloadavg()[0],
    }


def hostile(server: LiveServer, http: httpx.Client, scan: dict[str, Any], args: Any) -> Result:
    robot = _new_plan(http, server, scan, stall_timeout_s=0.1)
    flood_plan = _new_plan(http, server, scan)["id"]
    samples = plan_stream(plan_simulation(PHANTOM, robot), robot)
    p_s4 = robot["simulation_summary"]["predicted_switch_mm"]["P_s4"]
    stop_index = next(i for i, s in enumerate(samples) if (s.depth_mm or 0) > p_s4) + 100
    flood = [
        batch_text(
            [
                Sample(1e4 + k * 2 + j * 1e-4, s.depth_mm, s.wrench)
                for j, s in enumerate(samples[:2000])
            ]
        )
        for k in range(0 if args.no_flood else 200)
    ]
    ctx = multiprocessing.get_context("spawn")
    stop = ctx.Event()
    other = ctx.Process(
        target=_adversaries,
        args=(
            server.url(""),
            server.ws_url("").split("?")[0].rstrip("/"),
            robot,
            flood_plan,
            args.sims,
            args.watchers,
            flood,
            stop,
        ),
        daemon=True,
    )
    other.start()
    time.sleep(3.0)  # the adversaries connected and at work
    runs = []
    try:
        for _ in range(args.hostile_runs):
            runs.append(
                _run(hostile_run(server, robot, samples, stop_index=stop_index, lock_s=args.lock_s))
            )
            time.sleep(0.5)
    finally:
        stop.set()
        other.join(30)
    stops = [r["stop_ms"] for r in runs]
    rtt = [v for r in runs for v in r["rtt_ms"]]
    stalls = sum(len(r["watchdog"]) for r in runs)
    # a stall STOP in a run where the robot itself paused past the timeout is a true one (the
    # server saw no sample for that long); the others are the server's fault
    explained = sum(len(r["watchdog"]) for r in runs if r["gap_ms"] >= 100)
    errors = sum(len(r["errors"]) for r in runs)
    known = [v for v in stops if v is not None]
    res = Result(
        f"(d) hostile: {args.sims} simulations, {args.watchers} watchers, "
        f"{'no flood' if args.no_flood else 'a flood'}, {args.lock_s:g} s DB lock; "
        f"{len(runs)} runs",
        {
            "STOP after trigger ms": ", ".join("none" if v is None else f"{v:.1f}" for v in stops),
            "rtt p50/p99/max ms": _pcts(rtt),
            "STOP's server time ms": ", ".join(
                "n/a" if r["stop_server_ms"] is None else f"{r['stop_server_ms']:.1f}" for r in runs
            ),
            "server time p50/p99/max ms": _pcts([v for r in runs for v in r["server_ms"]]),
            "stall stops": f"{stalls} ({explained} in runs where the robot itself paused "
            f">= 100 ms; not explained so: {stalls - explained})",
            "fell-behind stops": str(sum(len(r["behind"]) for r in runs)),
            "errors": str(errors),
            "storage lag max": f"{max(r['max_lag'] for r in runs)} samples",
            "robot's own send late max ms": ", ".join(f"{r['late_ms']:.0f}" for r in runs),
            "robot's longest send gap ms": ", ".join(f"{r['gap_ms']:.0f}" for r in runs),
            "load average (1 min) at each run's end": ", ".join(f"{r['load']:.1f}" for r in runs),
        },
    )
    res.ok = len(known) == len(stops) and max(known) <= 20 and _q(rtt, 0.99) <= 10
    res.ok = res.ok and stalls == explained
    return res


def _unsolicited(a: dict[str, Any], watchdog: list[str], behind: list[str]) -> bool:
    """File an unsolicited STOP by its origin (a stall, or the server falling behind the
    stream) and say so; False for an answer to a message."""
    for key, into in (("watchdog", watchdog), ("lag", behind)):
        if a.get(key):
            into.append(str(a.get("reason")))
            return True
    return False


def _echo_stream(n: int) -> list[Sample]:
    """``n`` samples shaped like a robot's (the echo does not look at them)."""
    return [
        Sample(i * 1e-3, i * 5e-4, (0.1, -0.2, 12.0 + i % 7, 0.01, 0.0, -0.01)) for i in range(n)
    ]


def robot_plan(http: httpx.Client, server: LiveServer, scan: dict[str, Any]) -> dict[str, Any]:
    """A plan along the phantom scan's default path with no stop armed, for a robot that
    streams the whole path (the benches' live sessions)."""
    path = scan["ground_truth"]["default_path"]
    r = http.post(
        server.url("/api/plans"),
        json={
            "scan_id": scan["id"],
            "entry_mm": path["entry_mm"],
            "target_mm": path["target_mm"],
            "recognition": {"stop_at": None},
        },
    )
    r.raise_for_status()
    out: dict[str, Any] = r.json()
    return out


def _run(coro: Any) -> Any:
    """Run the client on uvloop when it is there (it is with uvicorn[standard])."""
    try:
        import uvloop
    except ImportError:
        return asyncio.run(coro)
    with asyncio.Runner(loop_factory=uvloop.new_event_loop) as runner:
        return runner.run(coro)


def _stored(http: httpx.Client, server: LiveServer, run_id: str) -> int:
    r = http.get(server.url(f"/api/runs/{run_id}"), params={"samples": "true"})
    r.raise_for_status()
    body = r.json()
    return len(body["samples"]["t_s"])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--duration-s", type=float, default=60.0, help="(c) length of the sessions")
    ap.add_argument("--latency-s", type=float, default=20.0, help="(b) length of the 1 kHz run")
    ap.add_argument("--sessions", type=int, default=8, help="(c) concurrent sessions")
    ap.add_argument("--rate-hz", type=float, default=1000.0)
    ap.add_argument("--window", type=int, default=256, help="(a) messages in flight")
    ap.add_argument("--quick", action="store_true", help="short runs: (b) 5 s, (c) 10 s")
    ap.add_argument(
        "--only", choices=["a", "b", "c", "d", "e"], action="append", help="run only these"
    )
    ap.add_argument("--hostile-runs", type=int, default=10, help="(d) robot runs to the STOP")
    ap.add_argument("--sims", type=int, default=40, help="(d) concurrent simulate requests")
    ap.add_argument("--watchers", type=int, default=100, help="(d) watchers of the robot's plan")
    ap.add_argument("--no-flood", action="store_true", help="(d) without the flooding client")
    ap.add_argument("--lock-s", type=float, default=5.0, help="(d) the DB lock held (s); 0: none")
    ap.add_argument(
        "--worker-threads", type=int, default=None, help="(d) the server's worker threads"
    )
    ap.add_argument("--serve-echo", type=int, default=None, help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.serve_echo is not None:  # (e)'s server process
        _serve_echo(args.serve_echo)
        return
    if args.quick:
        args.duration_s = min(args.duration_s, 10.0)
        args.latency_s = min(args.latency_s, 5.0)
    parts = set(args.only or ["a", "b", "c", "d", "e"])
    results: list[Result] = []
    echo_us: float | None = None
    if "e" in parts:
        n = int(args.latency_s * args.rate_hz)
        with EchoServer() as echo, _Cpu(echo) as cpu:
            r = _run(echo_paced(echo, _echo_stream(n), rate_hz=args.rate_hz))
        echo_us = cpu.server_s / n * 1e6
        results.append(
            Result(
                f"(e) bare uvicorn JSON echo, {args.rate_hz:.0f} Hz single samples, "
                f"{args.latency_s:g} s",
                {"sent Hz": f"{r['send_rate_hz']:.0f}", "rtt p50/p99/max ms": _pcts(r["rtt_ms"])}
                | cpu.figures(n, n),
            )
        )
    if parts & {"a", "b", "c"}:
        with (
            tempfile.TemporaryDirectory(prefix="bench-live-") as tmp,
            LiveServer(Path(tmp), timing=True) as server,
        ):
            plan_id, samples, http, scan = _setup(server)
            if "a" in parts:
                for batch, n in ((100, 100_000), (10, 50_000), (1, 20_000)):
                    stream = _cycled(samples, n)
                    with _Cpu(server) as cpu:
                        r = _run(
                            throughput(server, plan_id, stream, batch=batch, window=args.window)
                        )
                    stored = _stored(http, server, r["run_id"])
                    res = Result(
                        f"(a) one session, batches of {batch}"
                        + (" (pipelined)" if batch == 1 else ""),
                        {
                            "samples/s": f"{r['samples_s']:,.0f}",
                            "messages/s": f"{r['messages_s']:,.0f}",
                            "stored": f"{stored}/{n}",
                            "errors": str(r["errors"]),
                        }
                        | cpu.figures(-(-n // batch), n),
                    )
                    res.ok = stored == n and r["errors"] == 0
                    if batch == 10:
                        res.ok = res.ok and r["samples_s"] >= 7000
                    results.append(res)
            if "b" in parts:
                n = int(args.latency_s * args.rate_hz)
                stream = _cycled(samples, n)
                with _Cpu(server) as cpu:
                    r = _run(
                        paced(
                            server,
                            plan_id,
                            stream,
                            rate_hz=args.rate_hz,
                            start_at=time.perf_counter() + 0.5,
                        )
                    )
                rtt, srv = r["rtt_ms"], r["server_ms"]
                res = Result(
                    f"(b) 1 session, {args.rate_hz:.0f} Hz single samples, {args.latency_s:g} s",
                    {
                        "sent Hz": f"{r['send_rate_hz']:.0f}",
                        "rtt p50/p99/max ms": _pcts(rtt),
                        "server p50/p99/max ms": _pcts(srv),
                        "errors": str(len(r["errors"])),
                    }
                    | cpu.figures(n, n),
                )
                res.ok = bool(srv) and _q(srv, 0.99) <= 2.0 and not r["errors"]
                if echo_us is not None:
                    ratio = cpu.server_s / n * 1e6 / echo_us
                    res.figures["CPU / the echo's"] = f"{ratio:.2f} (goal <= 2)"
                    res.ok = res.ok and ratio <= 2.0
                results.append(res)
            if "c" in parts:
                with _Cpu(server) as cpu:
                    runs = _run(
                        sessions(
                            server,
                            [
                                _new_plan(http, server, scan, stop_at=None)["id"]
                                for _ in range(args.sessions)
                            ],
                            samples,
                            n=args.sessions,
                            rate_hz=args.rate_hz,
                            duration_s=args.duration_s,
                        )
                    )
                count = int(args.duration_s * args.rate_hz)
                stored_c = [_stored(http, server, r["run_id"]) for r in runs]
                rtt = [v for r in runs for v in r["rtt_ms"]]
                srv = [v for r in runs for v in r["server_ms"]]
                errors = sum(len(r["errors"]) for r in runs)
                stalls = sum(len(r["watchdog"]) for r in runs)
                res = Result(
                    f"(c) {args.sessions} sessions x {args.rate_hz:.0f} Hz, {args.duration_s:g} s",
                    {
                        "sent Hz (min)": f"{min(r['send_rate_hz'] for r in runs):.0f}",
                        "stored": f"{sum(stored_c)}/{count * len(runs)}",
                        "rtt p50/p99/max ms": _pcts(rtt),
                        "server p50/p99/max ms": _pcts(srv),
                        "errors": str(errors),
                        "stall stops": str(stalls),
                        "fell-behind stops": str(sum(len(r["behind"]) for r in runs)),
                    }
                    | cpu.figures(count * len(runs), count * len(runs)),
                )
                res.ok = all(s == count for s in stored_c) and errors == 0
                results.append(res)
            http.close()
    if "d" in parts:  # its own server: the default limits (rate limit 14 kHz, caps)
        with (
            tempfile.TemporaryDirectory(prefix="bench-live-d-") as tmp,
            LiveServer(
                Path(tmp),
                timing=True,  # answers carry server_ms: the server's share of each round trip
                settings={"live_rate_hz": 14_000.0}
                | ({} if args.worker_threads is None else {"worker_threads": args.worker_threads}),
            ) as server,
        ):
            http = httpx.Client(headers=AUTH, timeout=120)
            scan = http.post(server.url("/api/scans/phantom"), json=PHANTOM).json()
            results.append(hostile(server, http, scan, args))
            http.close()
    print(
        f"\nbench_live: uvicorn on 127.0.0.1, {os.cpu_count()} cores, load {os.getloadavg()[0]:.1f}"
    )
    for res in results:
        print(f"{'PASS' if res.ok else 'MISS'}  {res.name}")
        for k, v in res.figures.items():
            print(f"      {k:<24} {v}")


if __name__ == "__main__":
    main()
