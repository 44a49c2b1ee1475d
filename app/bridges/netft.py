"""ATI Net F/T sensor -> a plan's live websocket (console entry ``bonedrill-netft``).

The Net F/T box streams its raw data transfer (RDT) over UDP, port 49152: a request of 8
bytes ``!HHI`` = (0x1234, command, sample_count) (command 2 starts streaming, 0 stops; count 0
streams without end) is answered by 36-byte records ``!IIIiiiiii`` = (rdt_sequence,
ft_sequence, status, Fx, Fy, Fz, Tx, Ty, Tz) in counts; dividing by the calibration's counts
per force / torque (default 1e6 per N and N m, as the NetFT library assumes) gives N and N m.

:func:`run_bridge` reads that stream and forwards the wrenches to
``/api/plans/{plan_id}/live?token=...`` in batches (every 10 ms by default, split into messages
of at most :data:`MAX_BATCH` samples, the app's limit), with the robot's
tip depth when a depth source is given (UDP datagrams with the depth in mm, as text ``"3.21"``
or JSON ``{"depth_mm": 3.21}``; the latest value goes with every sample), else without depth
so the recognizer integrates the plan's feed. It prints every state change and the STOP.

Choices fixed here:

- **Time.** With ``rate_hz`` (the box's configured RDT rate) a sample's time is
  ``(rdt_sequence - first) / rate_hz``: exact and immune to network jitter, if it is the
  box's true rate (one set above it makes the times run slow, and the live endpoint stops a
  run whose samples arrive ever later, "the samples arrive late"). Without it, the
  time is the bridge's monotonic clock at receipt (nudged by 1 us when two packets arrive
  within the clock's resolution, since times must increase).
- **Order.** A record whose ``rdt_sequence`` is not after the previous one (a duplicate or a
  late UDP packet) is dropped; a gap counts as lost packets (``BridgeReport.n_lost``).
- **Reconnect.** websockets' reconnecting ``connect``: a dropped connection (server restart,
  network) is reopened with ``?run_id=`` and the app resumes the run; unanswered messages are
  resent first, in order, then what the sensor sent meanwhile. A refusal (bad token, unknown
  plan, run taken) is not retried: its close code and reason end the bridge, non-zero exit.
- **End.** The bridge stops on Ctrl-C, after ``duration_s``, when the sensor has been silent
  for ``idle_timeout_s``, or (with ``exit_on_stop``) on the first STOP; it then sends the RDT
  stop command, forwards what it holds and waits for the answers.

:class:`RdtEmulator` speaks the same protocol from a stream of samples (the wrench simulator's,
for tests and demos); the NetFT library (``NetFT.Sensor``) reads it as it reads a real box.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import json
import math
import os
import signal
import socket
import struct
import sys
import threading
import time
from collections import deque
from collections.abc import Callable, Iterable, Iterator, Sequence
from dataclasses import dataclass, field
from typing import Any
from urllib.parse import parse_qsl, quote, urlencode, urlsplit, urlunsplit

from services.recognizer import Sample

__all__ = [
    "MAX_BATCH",
    "RDT_PORT",
    "RETRY_CLOSE_CODES",
    "BridgeConfig",
    "BridgeReport",
    "RdtEmulator",
    "RdtRecord",
    "live_url",
    "main",
    "pack_record",
    "pack_request",
    "parse_record",
    "run_bridge",
]

RDT_PORT = 49152
RDT_HEADER = 0x1234
CMD_STOP = 0
CMD_START = 2
REQUEST = struct.Struct("!HHI")
RECORD = struct.Struct("!IIIiiiiii")
_INT32 = (-(2**31), 2**31 - 1)
RCVBUF_BYTES = 1 << 22
"""Receive buffer asked for the RDT socket: seconds of records while the bridge is busy."""


@dataclass(frozen=True, slots=True)
class RdtRecord:
    """One RDT record: sequence numbers, status word and the six raw counts."""

    rdt_sequence: int
    ft_sequence: int
    status: int
    counts: tuple[int, int, int, int, int, int]

    def wrench(
        self, *, counts_per_force: float, counts_per_torque: float
    ) -> tuple[float, float, float, float, float, float]:
        """``(fx, fy, fz, tx, ty, tz)`` in N and N m."""
        c = self.counts
        return (
            c[0] / counts_per_force,
            c[1] / counts_per_force,
            c[2] / counts_per_force,
            c[3] / counts_per_torque,
            c[4] / counts_per_torque,
            c[5] / counts_per_torque,
        )


def pack_request(command: int, count: int = 0) -> bytes:
    """The 8-byte RDT request ``(0x1234, command, count)``."""
    return REQUEST.pack(RDT_HEADER, command, count)


def parse_record(data: bytes) -> RdtRecord | None:
    """A 36-byte RDT record, or None for a datagram of another size."""
    if len(data) != RECORD.size:
        return None
    v = RECORD.unpack(data)
    return RdtRecord(v[0], v[1], v[2], (v[3], v[4], v[5], v[6], v[7], v[8]))


def _count(value: float, per_unit: float) -> int:
    return int(min(max(round(value * per_unit), _INT32[0]), _INT32[1]))


def pack_record(
    rdt_sequence: int,
    ft_sequence: int,
    wrench: Sequence[float],
    *,
    status: int = 0,
    counts_per_force: float = 1e6,
    counts_per_torque: float = 1e6,
) -> bytes:
    """The 36-byte RDT record of a wrench (N, N m), rounded to counts and clipped to int32."""
    return RECORD.pack(
        rdt_sequence & 0xFFFFFFFF,
        ft_sequence & 0xFFFFFFFF,
        status,
        *(_count(w, counts_per_force) for w in wrench[:3]),
        *(_count(w, counts_per_torque) for w in wrench[3:6]),
    )


# --- emulator ------------------------------------------------------------------------------


class RdtEmulator:
    """A Net F/T box on a UDP port, streaming the wrenches of ``samples`` at ``rate_hz``.

    It answers the RDT requests of one client at a time (the last to ask): command 2 with
    count N sends the next N samples (0: until stopped or the samples run out), command 0
    stops. ``speed`` > 1 sends faster than real time (the sequence numbers, hence the times
    a bridge with ``rate_hz`` derives, are unchanged). Once the samples run out the emulator
    stays silent, as an unplugged sensor would.

    Use as a context manager; ``port=0`` binds a free port (see :attr:`port`).
    """

    def __init__(
        self,
        samples: Iterable[Sample],
        *,
        host: str = "127.0.0.1",
        port: int = RDT_PORT,
        rate_hz: float = 1000.0,
        speed: float = 1.0,
        counts_per_force: float = 1e6,
        counts_per_torque: float = 1e6,
    ) -> None:
        self._samples: Iterator[Sample] = iter(samples)
        self._sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            self._sock.bind((host, port))
        except OSError:
            self._sock.close()
            raise
        self._sock.settimeout(0.002)
        self.host, self.port = self._sock.getsockname()[:2]
        self.rate_hz = float(rate_hz)
        self.speed = float(speed)
        self.cpf = counts_per_force
        self.cpt = counts_per_torque
        self.n_sent = 0
        self.exhausted = False
        self.requests: list[tuple[int, int]] = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._loop, name="rdt-emulator", daemon=True)

    def start(self) -> RdtEmulator:
        self._thread.start()
        return self

    def close(self) -> None:
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(timeout=5)
        self._sock.close()

    def __enter__(self) -> RdtEmulator:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.close()

    def _send_one(self, client: tuple[str, int]) -> bool:
        try:
            s = next(self._samples)
        except StopIteration:
            self.exhausted = True
            return False
        data = pack_record(
            self.n_sent + 1,
            self.n_sent,
            s.wrench,
            counts_per_force=self.cpf,
            counts_per_torque=self.cpt,
        )
        with contextlib.suppress(OSError):  # a client that went away
            self._sock.sendto(data, client)
        self.n_sent += 1
        return True

    def _loop(self) -> None:
        client: tuple[str, int] | None = None
        remaining: int | None = None  # None: without end
        started = 0.0
        sent_in_burst = 0
        while not self._stop.is_set():
            try:
                data, addr = self._sock.recvfrom(64)
            except TimeoutError:
                data = b""
            except OSError:
                return
            if len(data) == REQUEST.size:
                header, command, count = REQUEST.unpack(data)
                if header == RDT_HEADER:
                    self.requests.append((command, count))
                    if command == CMD_START:
                        client, remaining = addr, (count or None)
                        started, sent_in_burst = time.monotonic(), 0
                    elif command == CMD_STOP:
                        client = None
            if client is None or self.exhausted:
                continue
            due = int((time.monotonic() - started) * self.rate_hz * self.speed) + 1
            while sent_in_burst < due and (remaining is None or remaining > 0):
                if not self._send_one(client):
                    break
                sent_in_burst += 1
                if remaining is not None:
                    remaining -= 1
            if remaining == 0:
                client = None


# --- bridge --------------------------------------------------------------------------------


def live_url(server: str, plan_id: str, token: str, *, run_id: str | None = None) -> str:
    """``ws(s)://host:port/api/plans/{plan_id}/live?token=...`` from ``http(s)://host:port``."""
    parts = urlsplit(server if "://" in server else f"http://{server}")
    scheme = {"http": "ws", "https": "wss", "ws": "ws", "wss": "wss"}.get(parts.scheme)
    if scheme is None:
        raise ValueError(f"server must be an http(s):// or ws(s):// URL, got {server!r}")
    query = {"token": token} | ({"run_id": run_id} if run_id else {})
    path = parts.path.rstrip("/") + f"/api/plans/{quote(plan_id, safe='')}/live"
    return urlunsplit((scheme, parts.netloc, path, urlencode(query), ""))


MAX_BATCH = 2_000
"""Most samples in one message, as the app accepts (``app.live.MAX_BATCH``)."""
RETRY_CLOSE_CODES = frozenset({1001, 1006, 1011, 1012, 1013, 1014})
"""Close codes after which the bridge reconnects and resumes the run (going away, abnormal
closure, server error or restart, try again later, bad gateway), as 4409 on a resume (the app
has not yet seen the old connection go); any other code (1000, a refusal such as 1008, 4404 or
4409 on a new run) ends it."""


@dataclass(frozen=True)
class BridgeConfig:
    """Where the sensor and the app are, and how to forward.

    Attributes
    ----------
    sensor_host : str
        The Net F/T box's address.
    url : str
        The plan's live websocket with its token (:func:`live_url`).
    sensor_port : int
        RDT port (49152 on a real box).
    counts_per_force, counts_per_torque : float
        From the box's calibration page (counts per N, per N m).
    rate_hz : float or None
        The box's RDT output rate, as set on the box; gives sample times from the sequence
        numbers.
    batch_s : float
        Forwarding period (s): the samples gathered in it go in messages of at most
        ``max_batch`` samples.
    max_batch : int
        Most samples per message (the app refuses more than :data:`MAX_BATCH`).
    depth_host, depth_port : str, int or None
        A UDP address to listen on for the robot's tip depth (mm); None: no depth.
    idle_timeout_s : float
        End when the sensor has sent nothing for this long after its first record; 0 never.
    duration_s : float or None
        End after this long (s).
    exit_on_stop : bool
        End on the first STOP answer.
    connect_timeout_s : float
        How long the first RDT record may take before the bridge gives up.
    reconnect_timeout_s : float
        How long the bridge tries to reach the app (at start, or after the connection
        dropped) before it gives up; meanwhile the sensor's samples are kept and sent, in
        order, once the run is resumed.
    """

    sensor_host: str
    url: str
    sensor_port: int = RDT_PORT
    counts_per_force: float = 1e6
    counts_per_torque: float = 1e6
    rate_hz: float | None = None
    batch_s: float = 0.01
    max_batch: int = MAX_BATCH
    depth_host: str = "127.0.0.1"
    depth_port: int | None = None
    idle_timeout_s: float = 1.0
    duration_s: float | None = None
    exit_on_stop: bool = False
    connect_timeout_s: float = 5.0
    reconnect_timeout_s: float = 30.0

    def __post_init__(self) -> None:
        if not 1 <= self.max_batch <= MAX_BATCH:
            raise ValueError(f"max_batch must be in 1..{MAX_BATCH}, got {self.max_batch}")
        if not self.batch_s > 0:
            raise ValueError(f"batch_s must be > 0, got {self.batch_s}")


@dataclass
class BridgeReport:
    """What a bridge session did.

    ``failure`` is None when the bridge ended as asked (sensor silent, duration, STOP,
    Ctrl-C); else it says why it could not go on (the app's close code and reason, no record
    from the sensor, the app unreachable), and :func:`main` exits non-zero.
    """

    run_id: str | None = None
    n_records: int = 0
    n_sent: int = 0
    n_messages: int = 0
    n_answers: int = 0
    n_lost: int = 0
    n_dropped: int = 0
    n_errors: int = 0
    n_reconnects: int = 0
    n_resent: int = 0
    n_already_stored: int = 0
    n_unanswered: int = 0
    last_answer: dict[str, Any] | None = None
    states: list[tuple[int, str]] = field(default_factory=list)
    stop: bool = False
    reason: str | None = None
    ended_by: str = ""
    close_code: int | None = None
    close_reason: str | None = None
    failure: str | None = None


class _RdtProtocol(asyncio.DatagramProtocol):
    def __init__(self, bridge: _Bridge) -> None:
        self.bridge = bridge

    def datagram_received(self, data: bytes, addr: tuple[str | Any, int]) -> None:
        self.bridge.on_record(data)


class _DepthProtocol(asyncio.DatagramProtocol):
    def __init__(self, bridge: _Bridge) -> None:
        self.bridge = bridge

    def datagram_received(self, data: bytes, addr: tuple[str | Any, int]) -> None:
        try:
            text = data.decode().strip()
            value = json.loads(text)
            depth = float(value["depth_mm"] if isinstance(value, dict) else value)
        except (UnicodeDecodeError, ValueError, KeyError, TypeError):
            return
        if math.isfinite(depth):
            self.bridge.depth_mm = depth


def _with_run_id(url: str, run_id: str) -> str:
    parts = urlsplit(url)
    query = [(k, v) for k, v in parse_qsl(parts.query, keep_blank_values=True) if k != "run_id"]
    return urlunsplit(parts._replace(query=urlencode([*query, ("run_id", run_id)])))


def _close_text(code: int | None, reason: str | None) -> str:
    return f"code {code}" + (f": {reason}" if reason else "") if code is not None else "no close"


class _Bridge:
    def __init__(self, cfg: BridgeConfig, report: BridgeReport, say: Callable[[str], None]) -> None:
        self.cfg = cfg
        self.report = report
        self.say = say
        self.pending: list[dict[str, Any]] = []
        # Sent, not yet answered, oldest first; resent in order after a reconnect. Answers
        # come one per message, in order, so the oldest is the one an answer is about.
        self.unacked: deque[list[dict[str, Any]]] = deque()
        self.n_acked = 0  # samples of ours the app answered for
        self.base: int | None = None  # the run's sample count before our first sample
        self.send_lock = asyncio.Lock()
        self.depth_mm: float | None = None
        self.first_seq: int | None = None
        self.last_seq: int | None = None  # unwrapped
        self.last_t: float | None = None
        self.t0 = time.monotonic()
        self.last_arrival: float | None = None
        self.first_record = asyncio.Event()
        self.connected = asyncio.Event()
        self.done = asyncio.Event()
        self.ended_by = ""
        self.ws: Any = None
        self.disconnected_at: float | None = time.monotonic()
        self.close_retries = 0

    def on_record(self, data: bytes) -> None:
        rec = parse_record(data)
        if rec is None:
            self.report.n_dropped += 1
            return
        seq = rec.rdt_sequence
        if self.last_seq is not None:
            step = (seq - self.last_seq) % 2**32
            if step == 0 or step >= 2**31:  # duplicate or late
                self.report.n_dropped += 1
                return
            self.report.n_lost += step - 1
            seq = self.last_seq + step
        else:
            self.first_seq = seq
        self.last_seq = seq
        now = time.monotonic()
        if self.cfg.rate_hz:
            t = (seq - (self.first_seq or 0)) / self.cfg.rate_hz
        else:
            t = now - self.t0
            if self.last_t is not None and t <= self.last_t:
                t = self.last_t + 1e-6
        self.last_t = t
        self.last_arrival = now
        self.report.n_records += 1
        w = rec.wrench(
            counts_per_force=self.cfg.counts_per_force,
            counts_per_torque=self.cfg.counts_per_torque,
        )
        self.pending.append({"t": t, "depth_mm": self.depth_mm, "wrench": list(w)})
        self.first_record.set()

    def end(self, why: str, *, failure: bool = False) -> None:
        if not self.done.is_set():
            self.ended_by = why
            if failure and self.report.failure is None:
                self.report.failure = why
            self.done.set()

    def _already_stored(self, msg: dict[str, Any], batch: list[dict[str, Any]]) -> bool:
        """A resent message the app had stored before the drop (it refuses it as a repeat)."""
        n = msg.get("n_samples")
        return (
            self.base is not None
            and isinstance(n, int)
            and n >= self.base + self.n_acked + len(batch)
        )

    def on_answer(self, msg: dict[str, Any]) -> None:
        r = self.report
        r.n_answers += 1
        batch = self.unacked.popleft() if self.unacked else []
        r.run_id = msg.get("run_id", r.run_id)
        if "error" in msg:
            if batch and self._already_stored(msg, batch):
                self.n_acked += len(batch)
                r.n_already_stored += len(batch)
                return
            r.n_errors += 1
            self.say(f"error from the app: {msg['error']}")
            return
        self.n_acked += len(batch)
        self.close_retries = 0
        if isinstance(msg.get("n_samples"), int):
            self.base = msg["n_samples"] - self.n_acked
        r.last_answer = msg
        state = msg.get("state")
        if isinstance(state, int) and (not r.states or r.states[-1][0] != state):
            r.states.append((state, str(msg.get("state_name"))))
            sw = msg.get("switch_positions") or {}
            where = sw.get(f"P_s{state}")
            at = f" at {where:.3f} mm" if isinstance(where, int | float) else ""
            self.say(f"t={msg.get('t')}: state {state} {msg.get('state_name')}{at}")
        if msg.get("stop") and not r.stop:
            r.stop, r.reason = True, msg.get("reason")
            self.say(f"STOP: {r.reason}")
            if self.cfg.exit_on_stop:
                self.end("stop")

    async def _send(self, ws: Any, batch: list[dict[str, Any]]) -> None:
        await ws.send(json.dumps({"samples": batch}))
        self.report.n_messages += 1

    async def attach(self, ws: Any) -> None:
        """A new connection: resend what the old one left unanswered, in order."""
        from websockets.exceptions import ConnectionClosed

        async with self.send_lock:
            resend = list(self.unacked)
            self.unacked.clear()
            self.ws = ws
            for i, batch in enumerate(resend):
                self.unacked.append(batch)
                try:
                    await self._send(ws, batch)
                except ConnectionClosed:
                    self.unacked.extend(resend[i + 1 :])
                    return
                self.report.n_resent += len(batch)

    async def send_pending(self) -> None:
        """Send the samples gathered so far in messages of at most ``max_batch`` samples."""
        from websockets.exceptions import ConnectionClosed

        async with self.send_lock:
            ws = self.ws
            if not self.pending or ws is None:
                return  # while disconnected the samples wait (and keep their order)
            batch, self.pending = self.pending, []
            size = self.cfg.max_batch
            chunks = [batch[k : k + size] for k in range(0, len(batch), size)]
            for i, chunk in enumerate(chunks):
                self.unacked.append(chunk)
                try:
                    await self._send(ws, chunk)
                except ConnectionClosed:  # resent after the reconnect, with the rest
                    for rest in chunks[i + 1 :]:
                        self.unacked.append(rest)
                    return
                self.report.n_sent += len(chunk)

    async def receive(self, ws: Any, on_answer: Callable[[dict[str, Any]], None] | None) -> None:
        from websockets.exceptions import ConnectionClosed

        with contextlib.suppress(ConnectionClosed):
            async for raw in ws:
                msg = json.loads(raw)
                self.on_answer(msg)
                if on_answer is not None:
                    on_answer(msg)

    async def forward(self) -> None:
        cfg = self.cfg
        while True:
            await asyncio.sleep(cfg.batch_s)
            await self.send_pending()
            now = time.monotonic()
            if cfg.duration_s is not None and now - self.t0 >= cfg.duration_s:
                self.end("duration")
            last = self.last_arrival
            if cfg.idle_timeout_s and last is not None and now - last > cfg.idle_timeout_s:
                self.end("sensor silent")
            gone = self.disconnected_at
            if gone is not None and now - gone > cfg.reconnect_timeout_s:
                self.end(
                    f"the app could not be reached for {cfg.reconnect_timeout_s:g} s",
                    failure=True,
                )

    def retry(self, exc: Exception) -> Exception | None:
        """websockets' ``process_exception``: retry its retryable errors, for a while."""
        from websockets.asyncio.client import process_exception

        gone = self.disconnected_at
        if gone is not None and time.monotonic() - gone > self.cfg.reconnect_timeout_s:
            return exc
        verdict = process_exception(exc)
        if verdict is None:
            self.say(f"the app is not reachable ({type(exc).__name__}: {exc}); retrying")
        return verdict

    async def sessions(
        self,
        connector: Any,
        on_answer: Callable[[dict[str, Any]], None] | None,
        start_sensor: Callable[[], Any],
    ) -> None:
        """Connect, and reconnect with ``?run_id=`` while the app's closes allow it."""
        first = True
        async for ws in connector:
            self.disconnected_at = None
            if not first:
                self.report.n_reconnects += 1
                self.say(f"reconnected: resuming run {self.report.run_id}")
            await self.attach(ws)
            self.connected.set()
            if first:
                await start_sensor()
                first = False
            await self.receive(ws, on_answer)
            async with self.send_lock:
                self.ws = None
            code, reason = ws.close_code, ws.close_reason
            r = self.report
            r.close_code, r.close_reason = code, reason
            if self.done.is_set():
                return
            if code not in RETRY_CLOSE_CODES:
                self.say(f"the app closed the connection ({_close_text(code, reason)})")
                self.end(
                    f"the app closed the connection ({_close_text(code, reason)})", failure=True
                )
                return
            self.disconnected_at = time.monotonic()
            if r.run_id is None:
                self.end(
                    f"the connection dropped ({_close_text(code, reason)}) before the app named "
                    "the run: nothing to resume",
                    failure=True,
                )
                return
            connector.uri = _with_run_id(self.cfg.url, r.run_id)
            self.say(f"connection lost ({_close_text(code, reason)}); reconnecting to resume")
            # a close after the handshake skips websockets' backoff: wait a little ourselves
            self.close_retries += 1
            await asyncio.sleep(min(0.05 * 2**self.close_retries, 2.0))

    async def drain(self) -> None:
        """Forward what is left and wait (10 s at most) for every answer."""
        await self.send_pending()
        deadline = time.monotonic() + 10.0
        while self.unacked and self.ws is not None and time.monotonic() < deadline:
            await asyncio.sleep(0.005)

    async def wait_end(self, sessions: asyncio.Task[None], waiters: set[Any]) -> None:
        """Until an end condition; the first record must come soon after the connection."""
        cfg = self.cfg
        first = asyncio.create_task(self.first_record.wait())
        connected = asyncio.create_task(self.connected.wait())
        await asyncio.wait({connected, *waiters}, return_when=asyncio.FIRST_COMPLETED)
        if connected.done():
            await asyncio.wait(
                {first, *waiters},
                timeout=cfg.connect_timeout_s,
                return_when=asyncio.FIRST_COMPLETED,
            )
            if not first.done() and not self.done.is_set():
                self.end(f"no record from {cfg.sensor_host}:{cfg.sensor_port}", failure=True)
        for t in (first, connected):
            t.cancel()
        await asyncio.wait(waiters, return_when=asyncio.FIRST_COMPLETED)
        if sessions.done():
            sessions.result()  # a refused handshake raises here
        self.end("stopped")

    async def shut(
        self,
        sessions: asyncio.Task[None],
        forwarder: asyncio.Task[None],
        transports: list[asyncio.DatagramTransport],
        waiters: set[Any],
    ) -> None:
        """Stop the sensor, forward what is left, wait for its answers, close the connection."""
        forwarder.cancel()
        if transports:  # the RDT stop request, then both sockets closed
            with contextlib.suppress(OSError):
                transports[0].sendto(pack_request(CMD_STOP, 0))
        for transport in transports:
            transport.close()
        with contextlib.suppress(asyncio.CancelledError):
            await forwarder
        if not sessions.done():
            with contextlib.suppress(Exception):
                await self.drain()
            ws = self.ws
            if ws is not None:
                with contextlib.suppress(Exception):
                    await ws.close()
            sessions.cancel()
        with contextlib.suppress(asyncio.CancelledError, Exception):
            await sessions
        for w in waiters:
            if w is not sessions:
                w.cancel()


async def run_bridge(
    cfg: BridgeConfig,
    *,
    on_answer: Callable[[dict[str, Any]], None] | None = None,
    say: Callable[[str], None] | None = None,
    ready: asyncio.Event | None = None,
    stop: asyncio.Event | None = None,
) -> BridgeReport:
    """Forward the sensor's RDT stream to the live websocket until an end condition.

    The connection is websockets' reconnecting ``connect``: when it drops with a retryable
    close (:data:`RETRY_CLOSE_CODES`, or no close at all), the bridge reconnects with
    ``?run_id=`` and the app resumes the run; the messages left unanswered are resent first,
    in order (one the app had already stored is refused as a repeat and counted in
    ``n_already_stored``), then the samples gathered meanwhile. A refusal (bad token, unknown
    plan, run taken) ends the bridge with the app's close code and reason in the report.

    Parameters
    ----------
    cfg : BridgeConfig
    on_answer : callable, optional
        Called with every answer of the app (state messages and errors).
    say : callable, optional
        Where progress lines go (default: print to stdout).
    ready : asyncio.Event, optional
        Set once the websocket is open and the RDT start request was sent.
    stop : asyncio.Event, optional
        Setting it ends the bridge (as Ctrl-C does for :func:`main`).

    Returns
    -------
    BridgeReport
        Counts, the run id, the states seen, the STOP, why the bridge ended and any failure.

    Raises
    ------
    websockets.exceptions.InvalidStatus, InvalidURI, InvalidHandshake
        The app refused the handshake (for example 403: a wrong token).
    """
    from websockets.asyncio.client import connect

    report = BridgeReport()
    bridge = _Bridge(cfg, report, say or (lambda s: print(s, flush=True)))
    loop = asyncio.get_running_loop()
    transports: list[asyncio.DatagramTransport] = []

    async def start_sensor() -> None:
        transport, _ = await loop.create_datagram_endpoint(
            lambda: _RdtProtocol(bridge), remote_addr=(cfg.sensor_host, cfg.sensor_port)
        )
        transports.append(transport)
        sock = transport.get_extra_info("socket")
        with contextlib.suppress(OSError, AttributeError):  # capped by net.core.rmem_max
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, RCVBUF_BYTES)
        if cfg.depth_port is not None:
            depth, _ = await loop.create_datagram_endpoint(
                lambda: _DepthProtocol(bridge), local_addr=(cfg.depth_host, cfg.depth_port)
            )
            transports.append(depth)
        transport.sendto(pack_request(CMD_START, 0))
        if ready is not None:
            ready.set()

    connector = connect(
        cfg.url,
        max_size=16 * 1024 * 1024,
        compression=None,
        open_timeout=cfg.connect_timeout_s,
        process_exception=bridge.retry,
    )
    sessions = asyncio.create_task(bridge.sessions(connector, on_answer, start_sensor))
    forwarder = asyncio.create_task(bridge.forward())
    waiters: set[asyncio.Future[Any]] = {sessions, asyncio.create_task(bridge.done.wait())}
    if stop is not None:
        waiters.add(asyncio.create_task(stop.wait()))
    try:
        await bridge.wait_end(sessions, waiters)
    finally:
        await bridge.shut(sessions, forwarder, transports, waiters)
    report.ended_by = bridge.ended_by
    report.n_unanswered = sum(len(b) for b in bridge.unacked) + len(bridge.pending)
    if report.n_unanswered:
        report.failure = report.failure or (
            f"{report.n_unanswered} samples were not answered by the app"
        )
    return report


def _hostport(text: str) -> tuple[str, int]:
    host, _, port = text.rpartition(":")
    return (host or "127.0.0.1", int(port))


def main(argv: list[str] | None = None) -> int:
    """``bonedrill-netft``: forward an ATI Net F/T sensor to a plan's live recognizer.

    Exits 0 when the bridge ended as asked (sensor silent, --duration, --exit-on-stop, Ctrl-C)
    with every sample answered, 1 when it could not go on (the app's close code and reason are
    printed), 2 on bad arguments.
    """
    d = BridgeConfig(sensor_host="", url="")
    p = argparse.ArgumentParser(
        prog="bonedrill-netft",
        description=main.__doc__,
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    p.add_argument("--sensor", required=True, help="the Net F/T box's IP address")
    p.add_argument("--sensor-port", type=int, default=d.sensor_port, help="RDT UDP port")
    p.add_argument("--server", default="http://127.0.0.1:8000", help="the bonedrill app")
    p.add_argument("--plan", required=True, help="plan id")
    p.add_argument("--run-id", default=None, help="resume this run instead of a new one")
    p.add_argument(
        "--token",
        default=argparse.SUPPRESS,
        help="the app's token (default: the BONEDRILL_TOKEN environment variable)",
    )
    p.add_argument("--cpf", type=float, default=d.counts_per_force, help="counts per N")
    p.add_argument("--cpt", type=float, default=d.counts_per_torque, help="counts per N m")
    p.add_argument("--rate-hz", type=float, default=None, help="the box's RDT rate (exact times)")
    p.add_argument("--batch-ms", type=float, default=d.batch_s * 1000.0, help="forwarding period")
    p.add_argument(
        "--max-batch", type=int, default=d.max_batch, help="most samples per message (app limit)"
    )
    p.add_argument("--depth-udp", default=None, help="HOST:PORT to receive the tip depth (mm)")
    p.add_argument(
        "--idle-timeout", type=float, default=d.idle_timeout_s, help="s of sensor silence; 0 never"
    )
    p.add_argument("--duration", type=float, default=None, help="s, then stop")
    p.add_argument("--exit-on-stop", action="store_true", help="end on the first STOP")
    p.add_argument(
        "--connect-timeout", type=float, default=d.connect_timeout_s, help="s for the first record"
    )
    p.add_argument(
        "--reconnect-timeout",
        type=float,
        default=d.reconnect_timeout_s,
        help="s to keep trying to reach the app before giving up",
    )
    a = p.parse_args(argv)
    token = getattr(a, "token", None) or os.environ.get("BONEDRILL_TOKEN")
    if not token:
        p.error("--token or BONEDRILL_TOKEN is needed")
    depth_host, depth_port = _hostport(a.depth_udp) if a.depth_udp else ("127.0.0.1", None)
    try:
        cfg = BridgeConfig(
            sensor_host=a.sensor,
            url=live_url(a.server, a.plan, token, run_id=a.run_id),
            sensor_port=a.sensor_port,
            counts_per_force=a.cpf,
            counts_per_torque=a.cpt,
            rate_hz=a.rate_hz,
            batch_s=a.batch_ms / 1000.0,
            max_batch=a.max_batch,
            depth_host=depth_host,
            depth_port=depth_port,
            idle_timeout_s=a.idle_timeout,
            duration_s=a.duration,
            exit_on_stop=a.exit_on_stop,
            connect_timeout_s=a.connect_timeout,
            reconnect_timeout_s=a.reconnect_timeout,
        )
    except ValueError as exc:
        p.error(str(exc))

    async def session() -> BridgeReport:
        stop = asyncio.Event()
        loop = asyncio.get_running_loop()
        for sig in (signal.SIGINT, signal.SIGTERM):
            with contextlib.suppress(NotImplementedError, RuntimeError):
                loop.add_signal_handler(sig, stop.set)
        return await run_bridge(cfg, stop=stop)

    from websockets.exceptions import WebSocketException

    try:
        report = asyncio.run(session())
    except (OSError, WebSocketException) as exc:
        print(
            f"bonedrill-netft: cannot connect to the app: {type(exc).__name__}: {exc}",
            file=sys.stderr,
        )
        return 1
    print(
        f"run {report.run_id}: {report.n_sent} samples forwarded in {report.n_messages} "
        f"messages ({report.n_reconnects} reconnects, {report.n_resent} resent), "
        f"{report.n_lost} lost, ended: {report.ended_by}; stop={report.stop} "
        f"reason={report.reason}",
        flush=True,
    )
    if report.failure is not None:
        print(f"bonedrill-netft: failed: {report.failure}", file=sys.stderr)
        return 1
    if report.n_errors:
        print(f"bonedrill-netft: the app refused {report.n_errors} messages", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
