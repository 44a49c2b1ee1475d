"""Bridges: the Net F/T RDT emulator, NetFT's client on it, the bridge into a real uvicorn app,
and the OpenIGTLink publisher read by pyigtl's own client."""

from __future__ import annotations

import asyncio
import contextlib
import json
import socket
import struct
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import pytest
import uvicorn

from app import schemas
from app.bridges import netft
from app.main import create_app
from services import wrench_sim
from services.force import SimulationResult
from services.recognizer import Sample
from tests.app.conftest import AUTH, TOKEN, make_settings

FEED_MM_S = 2.5  # a quick plan: 12.5 mm of path in 5 s
RATE_HZ = 1000.0


class ThreadServer:
    """A real uvicorn serving the app on a free 127.0.0.1 port, in a thread of this process."""

    def __init__(self, data_dir: Path) -> None:
        self.app = create_app(make_settings(data_dir))
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        self.sock.bind(("127.0.0.1", 0))
        self.port = self.sock.getsockname()[1]
        config = uvicorn.Config(
            self.app, log_level="warning", ws="websockets-sansio", lifespan="on"
        )
        self.server = uvicorn.Server(config)
        self.thread = threading.Thread(
            target=self.server.run, kwargs={"sockets": [self.sock]}, daemon=True
        )

    @property
    def base(self) -> str:
        return f"http://127.0.0.1:{self.port}"

    def url(self, path: str) -> str:
        return f"{self.base}{path}"

    def __enter__(self) -> ThreadServer:
        self.thread.start()
        deadline = time.monotonic() + 30
        while not self.server.started:
            if time.monotonic() > deadline or not self.thread.is_alive():
                raise RuntimeError("uvicorn did not start")
            time.sleep(0.02)
        return self

    def __exit__(self, *exc: object) -> None:
        self.server.should_exit = True
        self.thread.join(timeout=15)
        self.sock.close()


@pytest.fixture(scope="module")
def server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[ThreadServer]:
    with ThreadServer(tmp_path_factory.mktemp("bridge-data")) as s:
        yield s


# http, make_live_plan: tests/app/conftest.py (on this module's in-process server)


@pytest.fixture(scope="module")
def fast_plan(make_live_plan: Callable[..., dict[str, Any]]) -> dict[str, Any]:
    return make_live_plan(
        {"seed": 2, "lateral_mm": 6.0},
        # a stall stop needs 100 ms without samples; a loaded CI machine must not fake one
        stall_timeout_s=2.0,
        recognition={"stop_at": 4},
        drill={"feed_mm_s": FEED_MM_S},
    )


def _truth(server: ThreadServer, plan: dict[str, Any]) -> SimulationResult:
    state: Any = server.app.state
    params = schemas.PlanParams.model_validate(
        {k: plan[k] for k in schemas.PlanParams.model_fields}
    )
    return state.sims.get(state.store.index(plan["scan_id"]), plan["scan_id"], params)


def _samples(truth: SimulationResult, **kw: Any) -> list[Any]:
    opts: dict[str, Any] = {"rate_hz": RATE_HZ, "seed": 5, "include_depth": False} | kw
    return list(wrench_sim.simulate_wrench(truth, **opts))


# --- RDT ------------------------------------------------------------------------------------


def test_rdt_records_round_trip_in_counts() -> None:
    w = (1.25, -2.5, 30.000_000_4, 0.012_345_6, -0.001, 0.0)
    data = netft.pack_record(7, 6, w, counts_per_force=1e6, counts_per_torque=1e6)
    assert len(data) == 36
    rec = netft.parse_record(data)
    assert rec is not None
    assert (rec.rdt_sequence, rec.ft_sequence, rec.status) == (7, 6, 0)
    assert rec.counts == (1_250_000, -2_500_000, 30_000_000, 12_346, -1_000, 0)
    got = rec.wrench(counts_per_force=1e6, counts_per_torque=1e6)
    np.testing.assert_allclose(got, w, atol=0.5e-6)
    # the sensor's int32 range clips instead of wrapping around
    big = netft.parse_record(netft.pack_record(1, 1, (5e3, -5e3, 0, 0, 0, 0)))
    assert big is not None
    assert big.counts[:2] == (2**31 - 1, -(2**31))
    assert netft.parse_record(b"\x00" * 35) is None
    assert netft.pack_request(2, 0) == struct.pack("!HHI", 0x1234, 2, 0)


def test_live_url() -> None:
    assert (
        netft.live_url("http://127.0.0.1:8000/", "p1", "t k")
        == "ws://127.0.0.1:8000/api/plans/p1/live?token=t+k"
    )
    assert netft.live_url("https://h/base", "p", "t", run_id="r").startswith(
        "wss://h/base/api/plans/p/live?token=t&run_id=r"
    )
    with pytest.raises(ValueError, match="http"):
        netft.live_url("ftp://h", "p", "t")


def test_netft_library_reads_the_emulator_on_port_49152(
    server: ThreadServer, fast_plan: dict[str, Any]
) -> None:
    NetFT = pytest.importorskip("NetFT")
    samples = _samples(_truth(server, fast_plan))[:200]
    try:
        emulator = netft.RdtEmulator(samples, port=netft.RDT_PORT, rate_hz=RATE_HZ, speed=5.0)
    except OSError as exc:
        pytest.skip(f"127.0.0.1:{netft.RDT_PORT} (NetFT's fixed port) is busy: {exc}")
    expected = [[round(v * 1e6) for v in s.wrench] for s in samples]
    with emulator:
        sensor = NetFT.Sensor("127.0.0.1")
        sensor.sock.settimeout(5)
        try:
            assert sensor.getMeasurement() == expected[0]  # one record on request
            assert sensor.getForce() == expected[1][:3]
            assert sensor.getTorque() == expected[2][3:]
            mean = sensor.tare(n=10)  # ten records, averaged
            np.testing.assert_allclose(mean, np.mean(expected[3:13], axis=0))
            sensor.zero()
            sensor.startStreaming(handler=False)
            got = [sensor.receive() for _ in range(50)]
            sensor.stopStreaming()
        finally:
            sensor.sock.close()
    assert got == expected[13:63]
    # as counts per unit: the sensor's newtons are the simulator's to 1e-6 N
    np.testing.assert_allclose(np.array(got) / 1e6, [s.wrench for s in samples[13:63]], atol=1e-6)
    assert emulator.requests[:4] == [(2, 1), (2, 1), (2, 1), (2, 10)]
    assert emulator.requests[-2:] == [(2, 0), (0, 0)]


def test_bridge_forwards_the_emulated_sensor_into_a_live_run(
    server: ThreadServer, http: httpx.Client, fast_plan: dict[str, Any]
) -> None:
    samples = _samples(_truth(server, fast_plan))
    answers: list[dict[str, Any]] = []
    lines: list[str] = []
    with netft.RdtEmulator(samples, port=0, rate_hz=RATE_HZ, speed=2.5) as emulator:
        cfg = netft.BridgeConfig(
            sensor_host="127.0.0.1",
            sensor_port=emulator.port,
            url=netft.live_url(server.base, fast_plan["id"], TOKEN),
            rate_hz=RATE_HZ,
            idle_timeout_s=0.5,
        )
        report = asyncio.run(netft.run_bridge(cfg, on_answer=answers.append, say=lines.append))
    assert report.ended_by == "sensor silent"
    assert emulator.exhausted
    # losses at the very end show no gap, so they are not counted
    assert report.n_records + report.n_lost <= len(samples)
    assert report.n_records > 0.95 * len(samples)
    assert report.n_sent == report.n_records
    assert report.n_errors == 0
    assert report.n_answers == report.n_messages
    # batched, not one by one, and within the app's limit (how many batches depends on the
    # machine's load: a loaded forwarder wakes less often and sends longer batches)
    assert report.n_records / netft.MAX_BATCH <= report.n_messages < report.n_records / 5
    # STOP at state 4 goes to the robot; the sensor streams on and recognition goes on
    assert [s for s, _ in report.states] == [1, 2, 3, 4, 5]
    assert report.stop
    assert report.reason is not None
    assert report.reason == "reached cortical 2 (stop_at=4)"
    assert any(line.startswith("STOP") for line in lines)
    run = http.get(f"/api/runs/{report.run_id}", params={"wrench": True}).json()
    assert run["n_samples"] == report.n_records
    predicted = fast_plan["simulation_summary"]["predicted_switch_mm"]
    for name in ("P_s2", "P_s3", "P_s4", "P_s5"):
        err = abs(run["switch_positions"][name] - predicted[name])
        assert err < 0.3, (name, err)  # the paper's bar
    if report.n_records == len(samples):  # nothing lost: the wrenches are the simulator's
        np.testing.assert_allclose(
            run["samples"]["wrench"], [s.wrench for s in samples], atol=0.51e-6
        )
        np.testing.assert_allclose(
            run["samples"]["t_s"], np.arange(len(samples)) / RATE_HZ, atol=1e-9
        )


def test_bridge_sends_the_robots_depth_from_udp(
    server: ThreadServer, http: httpx.Client, fast_plan: dict[str, Any]
) -> None:
    samples = _samples(_truth(server, fast_plan))[:300]
    with contextlib.closing(socket.socket(socket.AF_INET, socket.SOCK_DGRAM)) as probe:
        probe.bind(("127.0.0.1", 0))
        depth_port = probe.getsockname()[1]
    ready = asyncio.Event()

    async def feed_depth() -> None:
        await ready.wait()
        with contextlib.closing(socket.socket(socket.AF_INET, socket.SOCK_DGRAM)) as out:
            out.sendto(b'{"depth_mm": -0.75}', ("127.0.0.1", depth_port))

    async def session(port: int) -> netft.BridgeReport:
        cfg = netft.BridgeConfig(
            sensor_host="127.0.0.1",
            sensor_port=port,
            url=netft.live_url(server.base, fast_plan["id"], TOKEN),
            rate_hz=RATE_HZ,
            depth_port=depth_port,
            idle_timeout_s=0.3,
        )
        feeder = asyncio.create_task(feed_depth())
        report = await netft.run_bridge(cfg, say=lambda _: None, ready=ready)
        await feeder
        return report

    # The emulator starts streaming only when the bridge's start request comes; the depth is
    # sent at that moment, so the first records may still go without it.
    with netft.RdtEmulator(samples, port=0, rate_hz=RATE_HZ, speed=1.0) as emulator:
        report = asyncio.run(session(emulator.port))
    run = http.get(f"/api/runs/{report.run_id}").json()
    depths = np.array(run["samples"]["depth_mm"])
    assert run["n_samples"] == report.n_records
    assert np.count_nonzero(depths == -0.75) > 0.8 * depths.size


# --- OpenIGTLink ----------------------------------------------------------------------------


def _rot_z(deg: float) -> np.ndarray:
    c, s = np.cos(np.radians(deg)), np.sin(np.radians(deg))
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def test_igtl_publishes_state_and_tip_of_a_live_run(tmp_path: Path) -> None:
    pyigtl = pytest.importorskip("pyigtl")
    from fastapi.testclient import TestClient

    from app.bridges import igtl

    with TestClient(create_app(make_settings(tmp_path))) as c:
        c.headers.update(AUTH)
        scan = c.post("/api/scans/phantom", json={"seed": 4, "lateral_mm": 6.0}).json()
        path = scan["ground_truth"]["default_path"]
        plan = c.post(
            "/api/plans",
            json={
                "scan_id": scan["id"],
                "entry_mm": path["entry_mm"],
                "target_mm": path["target_mm"],
                # the demo runs 10x faster than real time, the stall watchdog on wall time:
                # a loaded machine must not fake a stall
                "recognition": {"stall_timeout_s": 10.0},
            },
        ).json()
        rot, shift = _rot_z(30.0), np.array([10.0, -5.0, 2.0])
        image_pts = np.array([[0, 0, 0], [20, 0, 0], [0, 20, 0], [0, 0, 20]], dtype=float)
        r = c.post(
            "/api/registration",
            json={
                "image_points": image_pts.tolist(),
                "bone_points": (image_pts @ rot.T + shift).tolist(),
                "plan_id": plan["id"],
            },
        )
        assert r.status_code == 200, r.text
        manager = c.app.state.manager  # type: ignore[attr-defined]
        pub = c.portal.call(lambda: igtl.start_publisher(manager, port=0, rate_hz=50.0))  # type: ignore[union-attr]
        client = pyigtl.OpenIGTLinkClient("127.0.0.1", pub.port)
        try:
            deadline = time.monotonic() + 10
            while pub.n_clients < 1 and time.monotonic() < deadline:
                time.sleep(0.01)
            assert pub.n_clients == 1
            run_id = c.post(f"/api/plans/{plan['id']}/demo-run", json={"speed": 10.0}).json()[
                "run_id"
            ]
            states_seen: set[int] = set()
            final: dict[str, Any] = {}
            deadline = time.monotonic() + 60
            ended, next_check = False, 0.0
            # pyigtl keeps the newest message per device: poll faster than a state lasts
            # (cortex 1 is ~0.3 s at 10x), ask the app whether the run ended less often
            while time.monotonic() < deadline:
                for m in client.get_latest_messages():
                    final[m.device_name] = m
                    if m.device_name == igtl.STATE_DEVICE:
                        states_seen.add(json.loads(m.string)["state"])
                if ended:
                    break
                if time.monotonic() > next_check:
                    run = c.get(f"/api/runs/{run_id}", params={"samples": False}).json()
                    next_check = time.monotonic() + 0.25
                    if not run["active"]:
                        ended = True
                        time.sleep(0.2)  # the last ticks after the run ended
                time.sleep(0.005)
        finally:
            client.stop()
            c.portal.call(pub.stop)  # type: ignore[union-attr]
        assert {1, 2, 3, 4} <= states_seen
        state = json.loads(final[igtl.STATE_DEVICE].string)
        assert state["run_id"] == run_id
        assert state["frame"] == "bone"
        assert state["stop"] is True
        run = c.get(f"/api/runs/{run_id}", params={"samples": False}).json()
        assert state["n_samples"] == run["n_samples"]
        assert state["switch_positions"] == pytest.approx(run["switch_positions"])
        # the tip: on the path at the recognized depth, in the bone frame, z along the drill
        e, t = np.asarray(plan["entry_mm"]), np.asarray(plan["target_mm"])
        u = (t - e) / np.linalg.norm(t - e)
        m = np.asarray(final[igtl.TIP_DEVICE].matrix, dtype=float)
        want_p = rot @ (e + state["depth_mm"] * u) + shift
        np.testing.assert_allclose(m[:3, 3], want_p, atol=1e-4)  # float32 on the wire
        np.testing.assert_allclose(m[:3, 2], rot @ u, atol=1e-6)
        np.testing.assert_allclose(m[:3, :3].T @ m[:3, :3], np.eye(3), atol=1e-6)
        assert np.linalg.det(m[:3, :3]) == pytest.approx(1.0, abs=1e-6)
    assert pub.n_clients == 0


def test_igtl_tip_without_registration_is_in_ras() -> None:
    from app.bridges import igtl

    # An assumed frame (identity): LPS -> RAS negates x and y, and the name says assumed.
    geom = igtl.PlanGeometry(np.array([1.0, 2.0, 3.0]), np.array([0.0, 0.6, 0.8]), None)
    assert geom.frame == "RAS-assumed"
    m = igtl.tip_matrix(geom, 5.0)
    np.testing.assert_allclose(m[:3, 3], [-1.0, -(2.0 + 3.0), 3.0 + 4.0])
    np.testing.assert_allclose(m[:3, 2], [0.0, -0.6, 0.8])
    assert np.linalg.det(m[:3, :3]) == pytest.approx(1.0)


def test_igtl_tip_goes_through_patient_T_image() -> None:
    """A prone series (IOP -1,0,0,0,-1,0) and a mirrored NIfTI: the tip lands where the
    patient is, computed here by hand, and the pose stays a proper rotation."""
    from app.bridges import igtl

    entry, axis, depth = np.array([10.0, 20.0, 30.0]), np.array([0.0, 0.6, 0.8]), 5.0
    tip_image = entry + depth * axis
    prone = np.diag([-1.0, -1.0, 1.0, 1.0])
    prone[:3, 3] = [100.0, 50.0, -20.0]
    geom = igtl.PlanGeometry(entry, axis, None, prone, "dicom")
    assert geom.frame == "RAS"
    m = igtl.tip_matrix(geom, depth)
    lps = np.array([-tip_image[0] + 100.0, -tip_image[1] + 50.0, tip_image[2] - 20.0])
    np.testing.assert_allclose(m[:3, 3], [-lps[0], -lps[1], lps[2]], atol=1e-12)
    np.testing.assert_allclose(m[:3, 2], [0.0, 0.6, 0.8], atol=1e-12)  # two flips cancel
    mirror = np.diag([1.0, -1.0, 1.0, 1.0])  # det -1: x_ras = -x, y_ras = -y * -1 = y
    m = igtl.tip_matrix(igtl.PlanGeometry(entry, axis, None, mirror, "nifti"), depth)
    np.testing.assert_allclose(m[:3, 3], [-tip_image[0], tip_image[1], tip_image[2]])
    np.testing.assert_allclose(m[:3, 2], [0.0, 0.6, 0.8], atol=1e-12)
    assert np.linalg.det(m[:3, :3]) == pytest.approx(1.0)


# --- Net F/T bridge: batch limit, reconnect with resume, failures -------------------------------


class CuttableProxy:
    """A TCP relay on a free 127.0.0.1 port to ``port``; :meth:`cut` drops every connection
    at once without a close frame, as a pulled cable or a crashed switch would."""

    def __init__(self, port: int) -> None:
        self.upstream = port
        self.links: list[tuple[asyncio.StreamWriter, asyncio.StreamWriter]] = []
        self.server: asyncio.Server | None = None
        self.n_connections = 0

    async def start(self) -> int:
        self.server = await asyncio.start_server(self._serve, "127.0.0.1", 0)
        return int(self.server.sockets[0].getsockname()[1])

    async def _serve(self, r: asyncio.StreamReader, w: asyncio.StreamWriter) -> None:
        self.n_connections += 1
        ur, uw = await asyncio.open_connection("127.0.0.1", self.upstream)
        self.links.append((w, uw))

        async def pipe(src: asyncio.StreamReader, dst: asyncio.StreamWriter) -> None:
            with contextlib.suppress(OSError, asyncio.IncompleteReadError):
                while data := await src.read(65536):
                    dst.write(data)
                    await dst.drain()
            dst.close()

        await asyncio.gather(pipe(r, uw), pipe(ur, w), return_exceptions=True)

    def cut(self) -> None:
        for a, b in self.links:
            for w in (a, b):
                transport = w.transport
                if isinstance(transport, asyncio.Transport):
                    transport.abort()
        self.links.clear()

    async def close(self) -> None:
        self.cut()
        if self.server is not None:
            self.server.close()


def test_bridge_splits_a_long_batch_to_the_apps_limit(
    server: ThreadServer, http: httpx.Client, fast_plan: dict[str, Any]
) -> None:
    # 0.5 s of a 7 kHz sensor is 3,500 samples: the app refuses more than 2,000 per message
    rate = 7000.0
    samples = _samples(_truth(server, fast_plan), rate_hz=rate)[:7000]
    answers: list[dict[str, Any]] = []
    with netft.RdtEmulator(samples, port=0, rate_hz=rate, speed=1.0) as emulator:
        cfg = netft.BridgeConfig(
            sensor_host="127.0.0.1",
            sensor_port=emulator.port,
            url=netft.live_url(server.base, fast_plan["id"], TOKEN),
            rate_hz=rate,
            batch_s=0.5,
            idle_timeout_s=0.5,
        )
        report = asyncio.run(netft.run_bridge(cfg, on_answer=answers.append, say=lambda _: None))
    assert report.failure is None, report
    assert report.n_errors == 0, [a for a in answers if "error" in a][:2]
    sizes = [a["n_accepted"] for a in answers]
    assert max(sizes) <= netft.MAX_BATCH
    assert max(sizes) > 1000, sizes  # the batches were long, and split
    assert sum(sizes) == report.n_sent == report.n_records
    run = http.get(f"/api/runs/{report.run_id}").json()
    assert run["n_samples"] == report.n_records


def test_max_batch_is_the_apps_limit() -> None:
    from app import live

    assert netft.MAX_BATCH == live.MAX_BATCH
    with pytest.raises(ValueError, match="max_batch"):
        netft.BridgeConfig(sensor_host="h", url="ws://h", max_batch=live.MAX_BATCH + 1)


def test_bridge_reconnects_and_resumes_the_run_after_a_dropped_connection(
    server: ThreadServer, http: httpx.Client, fast_plan: dict[str, Any]
) -> None:
    samples = _samples(_truth(server, fast_plan))[:3000]  # 3 s at 1 kHz
    lines: list[str] = []

    async def session(sensor_port: int) -> tuple[netft.BridgeReport, CuttableProxy]:
        proxy = CuttableProxy(server.port)
        port = await proxy.start()
        cfg = netft.BridgeConfig(
            sensor_host="127.0.0.1",
            sensor_port=sensor_port,
            url=netft.live_url(f"http://127.0.0.1:{port}", fast_plan["id"], TOKEN),
            rate_hz=RATE_HZ,
            idle_timeout_s=0.5,
            reconnect_timeout_s=20.0,
        )
        ready = asyncio.Event()

        async def cutter() -> None:
            await ready.wait()
            await asyncio.sleep(1.0)  # a third of the way in
            proxy.cut()

        cut = asyncio.create_task(cutter())
        report = await netft.run_bridge(cfg, say=lines.append, ready=ready)
        await cut
        await proxy.close()
        return report, proxy

    with netft.RdtEmulator(samples, port=0, rate_hz=RATE_HZ, speed=1.0) as emulator:
        report, proxy = asyncio.run(session(emulator.port))
    print(report, *lines, sep="\n")
    assert report.failure is None, (report, lines)
    assert report.ended_by == "sensor silent"
    assert report.n_reconnects >= 1, lines
    assert proxy.n_connections >= 2
    assert any("reconnected: resuming run" in line for line in lines), lines
    assert report.n_errors == 0, lines
    assert report.n_unanswered == 0
    # one run holds every record exactly once, in order: none lost at the drop, none doubled
    run = http.get(f"/api/runs/{report.run_id}", params={"wrench": True}).json()
    assert run["n_samples"] == report.n_records
    t = np.asarray(run["samples"]["t_s"])
    assert np.all(np.diff(t) > 0)
    if report.n_lost == 0 and report.n_records == len(samples):
        np.testing.assert_allclose(t, np.arange(len(samples)) / RATE_HZ, atol=1e-9)
        np.testing.assert_allclose(
            run["samples"]["wrench"], [s.wrench for s in samples], atol=0.51e-6
        )


def test_a_refusal_ends_the_bridge_with_the_apps_reason_and_a_non_zero_exit(
    server: ThreadServer, capsys: pytest.CaptureFixture[str]
) -> None:
    samples = [
        Sample(t_s=k / RATE_HZ, depth_mm=None, wrench=(0, 0, 1, 0, 0, 0)) for k in range(5000)
    ]
    with netft.RdtEmulator(samples, port=0, rate_hz=RATE_HZ) as emulator:
        missing = "0123456789abcdef" * 2
        code = netft.main(
            [
                "--sensor", "127.0.0.1", "--sensor-port", str(emulator.port),
                "--server", server.base, "--plan", missing, "--token", TOKEN,
                "--rate-hz", "1000", "--reconnect-timeout", "5",
            ]
        )  # fmt: skip
    err = capsys.readouterr().err
    print(err)
    assert code == 1
    assert "4404" in err
    assert missing in err  # the app's reason: which plan was not found
    # a wrong token: the handshake is refused (HTTP 403), not retried
    with netft.RdtEmulator(samples, port=0, rate_hz=RATE_HZ) as emulator:
        code = netft.main(
            [
                "--sensor", "127.0.0.1", "--sensor-port", str(emulator.port),
                "--server", server.base, "--plan", missing, "--token", "wrong",
                "--reconnect-timeout", "5",
            ]
        )  # fmt: skip
    assert code == 1
    assert "403" in capsys.readouterr().err


def test_an_unreachable_app_is_a_failure_after_the_reconnect_timeout(
    capsys: pytest.CaptureFixture[str],
) -> None:
    with contextlib.closing(socket.socket()) as probe:
        probe.bind(("127.0.0.1", 0))
        dead = probe.getsockname()[1]  # nobody listens there once closed
    code = netft.main(
        [
            "--sensor", "127.0.0.1", "--server", f"http://127.0.0.1:{dead}",
            "--plan", "p", "--token", "t", "--reconnect-timeout", "0.5",
        ]
    )  # fmt: skip
    assert code == 1
    err = capsys.readouterr().err
    assert "could not be reached" in err or "cannot connect" in err, err


def test_netft_help_shows_the_defaults(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as exc:
        netft.main(["--help"])
    assert exc.value.code == 0
    out = " ".join(capsys.readouterr().out.split())
    for default in (
        f"(default: {netft.RDT_PORT})",
        "(default: http://127.0.0.1:8000)",
        "(default: 10.0)",
        f"(default: {netft.MAX_BATCH})",
        "(default: 1.0)",
        "(default: 30.0)",
        "BONEDRILL_TOKEN",
    ):
        assert default in out, default


class FakeConnection:
    """Records what the bridge sends; ``fail_after`` sends succeed, then the link is gone."""

    def __init__(self, fail_after: int | None = None) -> None:
        self.sent: list[list[dict[str, Any]]] = []
        self.fail_after = fail_after

    async def send(self, text: str) -> None:
        from websockets.exceptions import ConnectionClosedError

        if self.fail_after is not None and len(self.sent) >= self.fail_after:
            raise ConnectionClosedError(None, None)
        self.sent.append(json.loads(text)["samples"])


def _answer(n_samples: int, n_accepted: int) -> dict[str, Any]:
    return {"run_id": "r", "state": 1, "state_name": "non-contact", "stop": False,
            "n_samples": n_samples, "n_accepted": n_accepted}  # fmt: skip


def test_resend_after_a_drop_keeps_order_and_recognises_what_the_app_had_stored() -> None:
    async def scenario() -> tuple[netft.BridgeReport, FakeConnection, FakeConnection]:
        cfg = netft.BridgeConfig(sensor_host="h", url="ws://h/x?token=t", max_batch=4)
        report = netft.BridgeReport()
        bridge = netft._Bridge(cfg, report, say=lambda _: None)
        bridge.pending = [{"t": k / 1000, "depth_mm": None, "wrench": [0] * 6} for k in range(10)]
        first = FakeConnection(fail_after=2)  # the third message is not sent: the link drops
        await bridge.attach(first)
        await bridge.send_pending()
        assert [len(b) for b in first.sent] == [4, 4]  # split to max_batch
        bridge.on_answer(_answer(n_samples=4, n_accepted=4))  # the first message answered
        # the app stored the second message but its answer was lost; the third never left
        second = FakeConnection()
        await bridge.attach(second)
        bridge.pending = [{"t": 0.010, "depth_mm": None, "wrench": [0] * 6}]
        await bridge.send_pending()
        err = {"error": "sample 0: t ... (time must increase)", "run_id": "r", "n_samples": 8}
        bridge.on_answer(err)  # the resent 2nd: already there
        bridge.on_answer(_answer(n_samples=10, n_accepted=2))  # the 3rd
        bridge.on_answer(_answer(n_samples=11, n_accepted=1))  # the new one
        return report, first, second

    report, first, second = asyncio.run(scenario())
    ts = [[s["t"] for s in b] for b in second.sent]
    assert ts == [[0.004, 0.005, 0.006, 0.007], [0.008, 0.009], [0.010]]  # in order, once each
    assert report.n_resent == 6
    assert report.n_already_stored == 4
    assert report.n_errors == 0

    # a refusal that is not a repeat is still an error
    async def refused() -> netft.BridgeReport:
        cfg = netft.BridgeConfig(sensor_host="h", url="ws://h/x?token=t")
        report = netft.BridgeReport()
        bridge = netft._Bridge(cfg, report, say=lambda _: None)
        await bridge.attach(FakeConnection())
        bridge.pending = [{"t": 0.0, "depth_mm": None, "wrench": [0] * 6}]
        await bridge.send_pending()
        bridge.on_answer({"error": "wrench: NaN", "run_id": "r", "n_samples": 0})
        return report

    assert asyncio.run(refused()).n_errors == 1
