"""Faults on the live stream, on a real uvicorn (a subprocess on 127.0.0.1) with ``websockets``.

Malformed samples (NaN, inf, missing fields, time going backwards, duplicates, not JSON...),
bursts of 10 000 samples in one message, messages of 10 MB and beyond the 16 MiB frame limit,
a client that stops reading, an abrupt disconnect mid-run and a reconnect, and a stalled
stream. Each gets an error answer naming the problem, or a STOP with its reason (spec sections
8 and 10), and the run goes on or resumes with every accepted sample stored exactly once.

The stream is the wrench simulator over a phantom plan (spec section 9). Two plans: a
*tolerant* one (stall timeout 5 s, so a loaded test machine never stalls a run whose answers
are compared sample by sample) and the *strict* default (100 ms) for the stall tests.
"""

from __future__ import annotations

import asyncio
import json
import math
import time
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import pytest
from websockets.asyncio.client import ClientConnection, connect
from websockets.exceptions import ConnectionClosed

from app.live import MAX_BATCH
from app.live.messages import MAX_MESSAGE_BYTES
from services.recognizer import Sample
from tests.app.timing import LatenessProbe
from tests.app.uvicorn_server import (
    LiveServer,
    batch_text,
    plan_simulation,
    plan_stream,
    sample_json,
    send_windowed,
)

PHANTOM = {"seed": 3, "lateral_mm": 5.0}
BATCH = 10
WINDOW = 8
STALL_S = 0.1
"""The strict plan's stall timeout (the spec's default)."""
STALL_SLACK_S = 0.1
"""The STOP must arrive at most this long after the stall deadline."""
CLIENT_PAUSE_S = 0.08
"""A pause of this client's own sends at least this long explains a stall STOP (timeout 0.1 s)."""


# --- client helpers ----------------------------------------------------------------------------


def _ws(url: str) -> Any:
    return connect(url, compression=None, max_queue=None, max_size=None)


async def _recv(ws: ClientConnection, timeout_s: float = 20.0) -> dict[str, Any]:
    return json.loads(await asyncio.wait_for(ws.recv(), timeout_s))


async def _send_all(
    ws: ClientConnection, samples: Sequence[Sample], *, batch: int = BATCH
) -> list[dict[str, Any]]:
    """``samples`` in messages of ``batch``, ``WINDOW`` in flight; the answers, in order."""
    return await send_windowed(ws, samples, batch=batch, window=WINDOW, timeout_s=60)


def _states(answers: Sequence[dict[str, Any]]) -> list[int]:
    seen: list[int] = []
    for a in answers:
        if "state" in a and (not seen or seen[-1] != a["state"]):
            seen.append(a["state"])
    return seen


def _rss_mb(server: LiveServer) -> float:
    assert server.proc is not None
    for line in Path(f"/proc/{server.proc.pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    raise AssertionError("no VmRSS")


# --- fixtures ----------------------------------------------------------------------------------


# server, http, make_live_plan: tests/app/conftest.py (plans made from PHANTOM share its scan)


@pytest.fixture(scope="module")
def tolerant(make_live_plan: Callable[..., dict[str, Any]]) -> dict[str, Any]:
    return make_live_plan(PHANTOM, stall_timeout_s=5.0)


@pytest.fixture(scope="module")
def strict(make_live_plan: Callable[..., dict[str, Any]]) -> dict[str, Any]:
    plan = make_live_plan(PHANTOM)
    assert plan["recognition"]["stall_timeout_s"] == STALL_S
    return plan


@pytest.fixture(scope="module")
def samples(tolerant: dict[str, Any]) -> list[Sample]:
    """The plan's stream (both plans share the path, so the stream fits both)."""
    return plan_stream(plan_simulation(PHANTOM, tolerant), tolerant)


@pytest.fixture(scope="module")
def reference(server: LiveServer, tolerant: dict[str, Any], samples: list[Sample]) -> list[dict]:
    """The clean run of the whole stream on one connection."""

    async def run() -> list[dict[str, Any]]:
        async with _ws(server.ws_url(f"/api/plans/{tolerant['id']}/live")) as ws:
            return await _send_all(ws, samples)

    answers = asyncio.run(run())
    assert _states(answers) == [1, 2, 3, 4, 5]
    return answers


def _stored(server: LiveServer, http: httpx.Client, run_id: str) -> dict[str, Any]:
    r = http.get(server.url(f"/api/runs/{run_id}"), params={"wrench": "true"})
    assert r.status_code == 200, r.text
    return r.json()


def _assert_stored_exactly(run: dict[str, Any], samples: Sequence[Sample]) -> None:
    assert run["n_samples"] == len(samples)
    assert run["samples"]["t_s"] == [s.t_s for s in samples]
    assert run["samples"]["wrench"] == [list(s.wrench) for s in samples]


def _without_run(answers: Sequence[dict[str, Any]]) -> list[dict[str, Any]]:
    """Answers without what differs between runs and timings (run id, storage progress)."""
    return [{k: v for k, v in a.items() if k not in ("run_id", "stored_through")} for a in answers]


# --- malformed messages ------------------------------------------------------------------------


def _faults(good: Sample, prev: Sample) -> list[tuple[str, str | bytes, str]]:
    """(what, message, a word of the error) for messages that must change nothing."""
    s = sample_json(good)
    w = s["wrench"]
    nan_t = json.dumps({**s, "t": math.nan})  # Python writes NaN, which json.loads reads
    return [
        ("NaN time", nan_t, "t"),
        ("NaN force", json.dumps({**s, "wrench": [math.nan, *w[1:]]}), "wrench"),
        ("inf force", json.dumps({**s, "wrench": [*w[:2], math.inf, *w[3:]]}), "wrench"),
        ("-inf depth", json.dumps({**s, "depth_mm": -math.inf}), "depth_mm"),
        ("missing wrench", json.dumps({"t": s["t"], "depth_mm": s["depth_mm"]}), "wrench"),
        ("missing t", json.dumps({"depth_mm": s["depth_mm"], "wrench": w}), "'t'"),
        ("five-component wrench", json.dumps({**s, "wrench": w[:5]}), "six"),
        ("text in the wrench", json.dumps({**s, "wrench": ["1", *w[1:]]}), "wrench"),
        ("boolean time", json.dumps({**s, "t": True}), "t"),
        ("huge integer", json.dumps({**s, "t": 10**400}), "t"),
        ("time going backwards", json.dumps({**s, "t": prev.t_s - 1.0}), "time must increase"),
        ("duplicate sample", json.dumps(sample_json(prev)), "time must increase"),
        (
            "backwards inside a batch",
            json.dumps({"samples": [s, {**s, "t": s["t"] - 1e-4}]}),
            "time must increase",
        ),
        ("bad sample inside a batch", json.dumps({"samples": [s, {"t": 1}]}), "sample 1"),
        ("empty batch", json.dumps({"samples": []}), "non-empty"),
        ("not JSON", "{t: 1,", "not JSON"),
        ("a JSON array", json.dumps([s]), "JSON object"),
        ("a JSON string", json.dumps("hello"), "JSON object"),
        ("binary not UTF-8", b"\xff\xfe\x00", "UTF-8"),
        ("deeply nested", "[" * 100_000 + "]" * 100_000, "JSON"),
        (
            "too many samples",
            json.dumps({"samples": [s] * (MAX_BATCH + 1)}),
            f"at most {MAX_BATCH}",
        ),
    ]


def test_malformed_messages_get_an_error_naming_them_and_change_nothing(
    server: LiveServer,
    http: httpx.Client,
    tolerant: dict[str, Any],
    samples: list[Sample],
    reference: list[dict[str, Any]],
) -> None:
    """Bad messages between the good ones: each answered with its error, the run untouched."""
    cut = 3000
    first, rest = samples[:cut], samples[cut:]
    faults = _faults(rest[0], first[-1])

    async def run() -> tuple[list[dict[str, Any]], list[tuple[str, dict[str, Any], float]]]:
        async with _ws(server.ws_url(f"/api/plans/{tolerant['id']}/live")) as ws:
            answers = await _send_all(ws, first)
            errors = []
            for what, msg, _ in faults:
                t0 = time.perf_counter()
                await ws.send(msg)
                errors.append((what, await _recv(ws), time.perf_counter() - t0))
            answers += await _send_all(ws, rest)
            return answers, errors

    answers, errors = asyncio.run(run())
    for (what, a, dt), (_, _, word) in zip(errors, faults, strict=True):
        print(f"{what:28s} {dt * 1e3:7.1f} ms  {a.get('error')}")
        assert "error" in a, (what, a)
        assert word.lower() in a["error"].lower(), (what, a["error"])
        assert a["run_id"] == answers[0]["run_id"]
    assert _without_run(answers) == _without_run(reference)
    _assert_stored_exactly(_stored(server, http, answers[0]["run_id"]), samples)


def test_a_burst_of_10k_samples_is_refused_and_the_largest_batches_are_one_answer(
    server: LiveServer,
    http: httpx.Client,
    tolerant: dict[str, Any],
    samples: list[Sample],
    reference: list[dict[str, Any]],
) -> None:
    async def run() -> tuple[dict[str, Any], list[dict[str, Any]], float]:
        async with _ws(server.ws_url(f"/api/plans/{tolerant['id']}/live")) as ws:
            t0 = time.perf_counter()
            await ws.send(batch_text(samples[:10_000]))
            refused = await _recv(ws)
            dt = time.perf_counter() - t0
            answers = []
            for i in range(0, len(samples), MAX_BATCH):
                await ws.send(batch_text(samples[i : i + MAX_BATCH]))
                answers.append(await _recv(ws))
            return refused, answers, dt

    refused, answers, dt = asyncio.run(run())
    print(f"10000 samples in one message: {dt * 1e3:.0f} ms to {refused}")
    assert refused["n_samples"] == 0
    assert "error" in refused
    assert [a["n_accepted"] for a in answers] == [
        min(MAX_BATCH, len(samples) - i) for i in range(0, len(samples), MAX_BATCH)
    ]
    assert answers[-1]["n_samples"] == len(samples)
    assert answers[-1]["switch_positions"] == reference[-1]["switch_positions"]
    assert answers[-1]["stop"]
    _assert_stored_exactly(_stored(server, http, answers[0]["run_id"]), samples)


def test_the_largest_batches_on_one_session_stall_no_other(
    server: LiveServer, strict: dict[str, Any], tolerant: dict[str, Any], samples: list[Sample]
) -> None:
    """A sends batches of MAX_BATCH back to back, 8 in flight, while B drills at 1 kHz under
    the strict 100 ms stall timeout: B gets every answer and no false stall STOP; B's answers
    wait for commits behind A's (the writer is first come, first served), so its latency is
    only bounded loosely."""
    drilling = next(i for i, s in enumerate(samples) if (s.depth_mm or 0) > 2.0)
    n_a = len(samples) // MAX_BATCH * MAX_BATCH
    texts = []  # encoded beforehand: encoding 2000 samples would hold up B's client, not B's server
    for lap in range(4):
        shifted = [Sample(s.t_s + lap * 100.0, s.depth_mm, s.wrench) for s in samples[:n_a]]
        texts += [batch_text(shifted[i : i + MAX_BATCH]) for i in range(0, n_a, MAX_BATCH)]

    async def run() -> tuple[list[float], int, list[dict[str, Any]]]:
        async with (
            _ws(server.ws_url(f"/api/plans/{tolerant['id']}/live")) as a,
            _ws(server.ws_url(f"/api/plans/{strict['id']}/live")) as b,
        ):
            await _send_all(b, samples[:drilling])
            n_sent = 0

            async def flood() -> None:
                nonlocal n_sent
                credit = asyncio.Semaphore(WINDOW)

                async def drain() -> None:
                    while True:
                        assert "error" not in await _recv(a)
                        credit.release()

                draining = asyncio.create_task(drain())
                for text in texts:
                    await credit.acquire()
                    await a.send(text)
                    n_sent += 1
                draining.cancel()

            flooding = asyncio.create_task(flood())
            # B sends on its own clock, as a robot does, whatever the answers do
            sent_at: list[float] = []
            answers: list[dict[str, Any]] = []
            lat: list[float] = []

            async def reader() -> None:
                while len(answers) < 300:
                    answers.append(await _recv(b))
                    lat.append(time.perf_counter() - sent_at[len(answers) - 1])

            reading = asyncio.create_task(reader())
            t_start = time.perf_counter()
            for i in range(drilling, drilling + 3000, BATCH):
                due = t_start + (i - drilling) / 1000
                await asyncio.sleep(max(0.0, due - time.perf_counter()))
                sent_at.append(time.perf_counter())
                await b.send(batch_text(samples[i : i + BATCH]))
            await asyncio.wait_for(reading, 30)
            flooding.cancel()
            return lat, n_sent, answers

    lat, n_sent, answers = asyncio.run(run())
    p50, p99 = np.percentile(np.asarray(lat) * 1e3, [50, 99])
    print(
        f"B at 1 kHz beside {n_sent} batches of {MAX_BATCH} samples in 3 s: p50 {p50:.1f} ms, "
        f"p99 {p99:.1f} ms, max {max(lat) * 1e3:.1f} ms"
    )
    assert n_sent >= 10
    assert not any(a["stop"] for a in answers), next(a for a in answers if a["stop"])
    assert len(answers) == 300
    assert p99 < 1000


# --- huge messages -----------------------------------------------------------------------------


def test_a_10_mb_message_is_refused_with_a_clear_error_and_the_run_goes_on(
    server: LiveServer, tolerant: dict[str, Any], samples: list[Sample]
) -> None:
    s = sample_json(samples[0])
    assert MAX_MESSAGE_BYTES < 10 * 1024 * 1024
    padding = " " * (10 * 1024 * 1024)
    huge = json.dumps(s)[:-1] + ', "note": "' + padding + '"}'

    async def run() -> tuple[dict[str, Any], dict[str, Any], float]:
        async with _ws(server.ws_url(f"/api/plans/{tolerant['id']}/live")) as ws:
            t0 = time.perf_counter()
            await ws.send(huge)
            refused = await _recv(ws)
            dt = time.perf_counter() - t0
            await ws.send(batch_text(samples[:10]))
            return refused, await _recv(ws), dt

    refused, after, dt = asyncio.run(run())
    print(f"10 MB message: {refused} in {dt * 1e3:.0f} ms")
    assert "error" in refused
    assert "MB" in refused["error"]
    assert after["n_accepted"] == 10
    assert after["n_samples"] == 10


def test_a_message_beyond_the_frame_limit_closes_with_1009_and_the_run_resumes(
    server: LiveServer, tolerant: dict[str, Any], samples: list[Sample]
) -> None:
    async def run() -> tuple[int | None, dict[str, Any]]:
        url = server.ws_url(f"/api/plans/{tolerant['id']}/live")
        async with _ws(url) as ws:
            first = await _send_all(ws, samples[:100])
            closed: ConnectionClosed | None = None
            try:  # the close comes during the send or at the next receive
                await ws.send("x" * (17 * 1024 * 1024))
                await _recv(ws)
            except ConnectionClosed as exc:
                closed = exc
        assert closed is not None, "a 17 MB frame was taken"
        code = None if closed.rcvd is None else closed.rcvd.code
        run_id = first[0]["run_id"]
        async with _ws(server.ws_url(f"/api/plans/{tolerant['id']}/live", run_id=run_id)) as ws:
            rest = await _send_all(ws, samples[100:200])
        return code, rest[-1]

    code, last = asyncio.run(run())
    assert code == 1009  # message too big
    assert last["n_samples"] == 200


# --- a client that stops reading ---------------------------------------------------------------


def _drilling_forever(samples: Sequence[Sample], drilling: int) -> Iterator[str]:
    """Messages into cortex 1, then the same cortical sample on and on, 1 ms apart."""
    for i in range(0, drilling, BATCH):
        yield batch_text(samples[i : min(i + BATCH, drilling)])
    last = samples[drilling - 1]
    k = 0
    while True:
        yield batch_text(
            [
                Sample(last.t_s + (k + j + 1) * 1e-3, last.depth_mm, last.wrench)
                for j in range(BATCH)
            ]
        )
        k += BATCH


@pytest.mark.slow
@pytest.mark.timing
def test_a_client_that_stops_reading_blocks_no_other_session(
    server: LiveServer,
    http: httpx.Client,
    make_live_plan: Callable[..., dict[str, Any]],
    strict: dict[str, Any],
    samples: list[Sample],
) -> None:
    """A drills and streams on without ever reading its answers, until the server stops taking
    its messages (its answers back up to the socket); then A's stream has stalled, and the
    watchdog must stop A's run although it cannot tell A. Meanwhile B drills at 1 kHz and then
    stalls: B's answers stay quick, B's stall STOP comes on time, memory stays bounded.

    Timing on a loaded machine: B's median answer within 100 ms (a blocked session is slow on
    every answer); its p99 and its stall STOP within their bounds widened by this client's own
    lateness over the same window (scheduling noise, tests/app/timing.py)."""
    drilling = next(i for i, s in enumerate(samples) if (s.depth_mm or 0) > 2.0)
    other = make_live_plan(PHANTOM)  # B drills another plan: one connected run per plan

    async def run() -> tuple[
        int, list[float], float, float, dict[str, Any], float, str, float, float
    ]:
        rss0 = _rss_mb(server)
        runs_before = {
            r["id"] for r in http.get(server.url(f"/api/plans/{strict['id']}/runs")).json()
        }
        # max_queue=4: the client stops reading its socket once 4 answers wait unread
        hog = await connect(
            server.ws_url(f"/api/plans/{strict['id']}/live"), compression=None, max_queue=4
        )
        sent = 0

        async def flood() -> None:
            nonlocal sent
            for text in _drilling_forever(samples, drilling):
                await hog.send(text)
                sent += 1

        async def drill_b() -> tuple[list[float], dict[str, Any], float, float, float] | None:
            """B's run: 2 s at 1 kHz, then silence. None when B's own sends paused long
            enough to explain a stall STOP (this process starved: the watchdog did its job)."""
            async with _ws(server.ws_url(f"/api/plans/{other['id']}/live")) as ws:
                await _send_all(ws, samples[:drilling])
                lat = []
                async with LatenessProbe() as drilling_noise:
                    t_start = t_prev = time.perf_counter()
                    for i in range(drilling, drilling + 2000, BATCH):
                        due = t_start + (i - drilling) / 1000
                        await asyncio.sleep(max(0.0, due - time.perf_counter()))
                        t0 = time.perf_counter()
                        gap_s, t_prev = t0 - t_prev, t0
                        await ws.send(batch_text(samples[i : i + BATCH]))
                        a = await _recv(ws)
                        lat.append(time.perf_counter() - t0)
                        assert "error" not in a, a
                        if a["stop"] and a.get("watchdog") and gap_s >= CLIENT_PAUSE_S:
                            print(f"B paused {gap_s * 1e3:.0f} ms itself: stalled, run again")
                            return None
                        assert not a["stop"], (i - drilling, a["reason"], gap_s)
                async with LatenessProbe() as stop_noise:
                    t_last = time.perf_counter()
                    try:
                        stop = await _recv(ws, timeout_s=3)
                    except TimeoutError:
                        stop = {"stop": False, "reason": "no STOP within 3 s"}
                    t_stop = time.perf_counter() - t_last
            return lat, stop, t_stop, drilling_noise.max_late_s, stop_noise.max_late_s

        flooding = asyncio.create_task(flood())
        try:
            before = -1
            while sent != before:  # until its sends block
                before = sent
                await asyncio.sleep(1.0)
            runs = http.get(server.url(f"/api/plans/{strict['id']}/runs")).json()
            hog_run = next(r for r in runs if r["id"] not in runs_before)
            for _ in range(3):
                b = await drill_b()
                if b is not None:
                    break
            else:
                raise AssertionError("B itself paused >= 80 ms in each of 3 runs: too loaded")
            rss1 = _rss_mb(server)
        finally:
            flooding.cancel()
            hog.transport.abort()
        lat, stop, t_stop, drill_late_s, stop_late_s = b
        return (sent, lat, rss0, rss1, stop, t_stop, hog_run["id"], drill_late_s, stop_late_s)

    sent, lat, rss0, rss1, stop, t_stop, hog_id, drill_late_s, stop_late_s = asyncio.run(run())
    p50, p99 = np.percentile(np.asarray(lat) * 1e3, [50, 99])
    print(
        f"A's sends blocked after {sent} messages; B p50 {p50:.1f} ms, p99 {p99:.1f} ms, max "
        f"{max(lat) * 1e3:.1f} ms; B's stall STOP {t_stop * 1e3:.0f} ms after its last answer; "
        f"this client's own lateness {drill_late_s * 1e3:.0f} ms drilling, "
        f"{stop_late_s * 1e3:.0f} ms awaiting the STOP; server RSS {rss0:.0f} -> {rss1:.0f} MB"
    )
    assert stop["stop"], stop
    assert stop.get("watchdog")
    assert "stalled" in stop["reason"]
    assert t_stop < STALL_S + STALL_SLACK_S + stop_late_s
    assert p50 < 100
    assert p99 < 100 + drill_late_s * 1e3
    assert rss1 - rss0 < 150
    hog = _stored(server, http, hog_id)
    assert hog["stop"]
    assert "stalled" in hog["reason"]


# --- disconnects -------------------------------------------------------------------------------


def test_an_abrupt_disconnect_mid_run_and_a_reconnect_lose_nothing(
    server: LiveServer,
    http: httpx.Client,
    tolerant: dict[str, Any],
    samples: list[Sample],
    reference: list[dict[str, Any]],
) -> None:
    """The link dies (no close frame) with messages in flight; the robot reconnects with the
    run id, learns from the first answer how many samples are stored and goes on from there."""
    cut = len(samples) // 2 // BATCH * BATCH
    in_flight = 5

    async def run() -> tuple[str, int, float, list[dict[str, Any]]]:
        url = server.ws_url(f"/api/plans/{tolerant['id']}/live")
        ws = await _ws(url)
        answers = await _send_all(ws, samples[:cut])
        run_id = answers[0]["run_id"]
        for k in range(in_flight):
            await ws.send(batch_text(samples[cut + k * BATCH : cut + (k + 1) * BATCH]))
        ws.transport.abort()  # a pulled cable: no close frame, unanswered messages
        t0 = time.perf_counter()
        resume = server.ws_url(f"/api/plans/{tolerant['id']}/live", run_id=run_id)
        refusals: list[int | None] = []
        while True:
            ws2 = await _ws(resume)
            try:
                await ws2.send(batch_text(samples[cut : cut + BATCH]))  # the first unanswered
                again = await _recv(ws2)
                break
            except ConnectionClosed as exc:  # 4409: the server has not seen the loss yet
                refusals.append(None if exc.rcvd is None else exc.rcvd.code)
                if time.perf_counter() - t0 > 5:
                    raise AssertionError(f"the run stayed taken: {refusals}") from exc
                await asyncio.sleep(0.05)
        reconnect_s = time.perf_counter() - t0
        assert set(refusals) <= {4409}, refusals
        # Stored before the link died: refused as a repeat, saying where the run is; else
        # taken now. Either way the answer's n_samples is where to go on from.
        assert "error" not in again or "time must increase" in again["error"], again
        stored_n = again["n_samples"]
        rest = await _send_all(ws2, samples[stored_n:])
        await ws2.close()
        return run_id, stored_n, reconnect_s, rest

    run_id, stored_n, reconnect_s, rest = asyncio.run(run())
    print(f"reconnected after {reconnect_s * 1e3:.0f} ms; {stored_n - cut} in-flight samples kept")
    assert cut <= stored_n <= cut + in_flight * BATCH
    assert (stored_n - cut) % BATCH == 0  # whole messages, never half of one
    assert rest[-1]["n_samples"] == len(samples)
    assert rest[-1]["switch_positions"] == reference[-1]["switch_positions"]
    assert rest[-1]["stop"]
    _assert_stored_exactly(_stored(server, http, run_id), samples)


# --- a stalled stream --------------------------------------------------------------------------


@pytest.mark.slow
@pytest.mark.timing
def test_a_stalled_stream_stops_within_100_ms_of_the_deadline(
    server: LiveServer, http: httpx.Client, strict: dict[str, Any], samples: list[Sample]
) -> None:
    """Drill into cortex 1, go silent: STOP (reason: stalled) <= timeout + 100 ms after the last
    sample; it is stored, sticky, and the run answers on (with STOP) when samples come again.

    Timing on a loaded machine: the median of 5 trials must meet the 100 ms bound (a watchdog
    that fires late fires late every time); each trial must meet it widened by the lateness of
    this client's own event loop over the same wait (scheduling noise, tests/app/timing.py)."""
    drilling = next(i for i, s in enumerate(samples) if (s.depth_mm or 0) > 2.0)
    trials = 5

    async def trial() -> tuple[float, float, dict[str, Any], dict[str, Any], float] | None:
        async with _ws(server.ws_url(f"/api/plans/{strict['id']}/live")) as ws:
            async with LatenessProbe() as drilling_noise:
                answers = await _send_all(ws, samples[:drilling])
            stalled = any(a.get("watchdog") for a in answers)
            if stalled and drilling_noise.max_late_s >= CLIENT_PAUSE_S:
                print(f"this client paused {drilling_noise.max_late_s * 1e3:.0f} ms: run again")
                return None  # its own pause stalled the stream before the test's silence
            assert answers[-1]["state"] == 2
            assert not answers[-1]["stop"]
            async with LatenessProbe() as probe:
                t_sent = time.perf_counter()
                await ws.send(batch_text(samples[drilling : drilling + 1]))
                last = await _recv(ws)
                t_answered = time.perf_counter()
                stop = await _recv(ws, timeout_s=5)
                t_stop = time.perf_counter()
            await ws.send(batch_text(samples[drilling + 1 : drilling + 11]))
            after = await _recv(ws)
        assert not last["stop"]
        return t_stop - t_sent, t_stop - t_answered, stop, after, probe.max_late_s

    def one_trial() -> tuple[float, float, dict[str, Any], dict[str, Any], float]:
        for _ in range(3):
            result = asyncio.run(trial())
            if result is not None:
                return result
        raise AssertionError("this client paused >= 80 ms in each of 3 runs: too loaded")

    results = [one_trial() for _ in range(trials)]
    since_sent = np.array([r[0] for r in results]) * 1e3
    since_answer = np.array([r[1] for r in results]) * 1e3
    client_late = np.array([r[4] for r in results]) * 1e3
    print(
        f"stall STOP after the last sample was sent: {np.round(since_sent, 1).tolist()} ms "
        f"(deadline {STALL_S * 1e3:.0f} ms; late by at most {since_sent.max() - STALL_S * 1e3:.1f}"
        f" ms); after its answer: max {since_answer.max():.1f} ms; this client's own lateness "
        f"{np.round(client_late, 1).tolist()} ms"
    )
    for _, _, stop, after, _ in results:
        assert stop["stop"]
        assert stop["watchdog"]
        assert stop["reason"].startswith("stream stalled")
        assert after["stop"]
        assert after["reason"] == stop["reason"]
        assert after["n_accepted"] == 10
    assert np.median(since_sent) <= (STALL_S + STALL_SLACK_S) * 1e3
    assert np.all(since_sent <= (STALL_S + STALL_SLACK_S) * 1e3 + client_late), (
        "a STOP later than the deadline + 100 ms + this client's own lateness"
    )
    run = _stored(server, http, results[-1][2]["run_id"])
    stops = [t for t in run["transitions"] if t["kind"] == "stop"]
    assert len(stops) == 1
    assert stops[0]["reason"].startswith("stream stalled")
    assert run["stop"]
