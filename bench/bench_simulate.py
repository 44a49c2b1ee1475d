"""A whole ``POST /api/plans/{id}/simulate`` on a cache miss, predictions included (issue 18).

Target: p50 <= 5 ms, p99 <= 15 ms, memory per request <= 50 MB, on 1-30 M points, vertical
and diagonal paths of 5-120 mm. Every request goes over HTTP to a real uvicorn in its own
process (``tests/app/uvicorn_server.py``, the default settings: 2 compute workers at nice
+10), each with a distinct ``overrun_mm`` (2 mm + i nm) so the simulation cache never
answers: routing, validation, the application layer, the compute worker's simulation, the
predicted switches, the safety verdict and the JSON answer with the curves, and the client's
own HTTP (httpx).

Clouds (stored in the data directory before the server starts, past the upload):

- ``phantom``: the default phantom (0.05 mm voxels, Micro-CT density) tiled side by side to
  1, 10 and 30 M points; a 9.5 mm path through the plate, vertical and tilted 45 deg (13 mm).
- ``rod``: a bone rod 130 mm long along x and z, 4 mm across, at 0.25 mm voxels (16 points
  per mm^3, a clinical-CT density; the rest of the cloud is the same rod repeated), so paths
  of 5, 30, 60 and 120 mm run inside bone the whole way; vertical (along z) and diagonal
  (along x+z).

Memory: the peak of Python allocations of one simulation in this process (tracemalloc,
numpy's included; the core's part of a request, what a worker allocates).

``--http``: the phantom scan of one 6 mm tile (1.45 M points), the default 9.5 mm vertical path
and a 13 mm path at 45 deg, sequential, p50/p99; then a live 1 kHz session (single-sample
messages, the phantom plan's wrench stream) while another client (another process) sends
simulate requests back to back, each with a new material (no cache hits): the session's round
trip p50/p99/max, the watchdog (stall) STOPs it was sent, and the simulate requests' own
latency; beside it the same session with no other client (the baseline).

Run: ``PYTHONPATH=. python bench/bench_simulate.py [--n 40] [--sizes 1,10,30]``;
``PYTHONPATH=. python bench/bench_simulate.py --http [--n 100] [--live-s 20] [--sim-clients 1]``.
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
import tracemalloc
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from app import schemas  # noqa: E402
from app.plans import merge, run_simulation  # noqa: E402
from app.schemas import SimulateIn  # noqa: E402
from app.store import Store, build_scan  # noqa: E402
from services.phantom import PhantomSpec, make_phantom  # noqa: E402
from services.scan import PointCloud, volume_to_cloud  # noqa: E402


def tiled_phantom(m_points: float) -> tuple[PointCloud, list[tuple[str, list[float], list[float]]]]:
    ph = make_phantom(PhantomSpec(lateral_mm=6.0))
    base = volume_to_cloud(ph.volume)
    k = max(1, round(np.sqrt(m_points * 1e6 / base.n_points)))
    offs = np.array([[i * 6.0, j * 6.0, 0.0] for i in range(k) for j in range(k)], np.float32)
    pts = (base.points_mm[None, :, :] + offs[:, None, :]).reshape(-1, 3)
    w = None if base.weights is None else np.tile(base.weights, len(offs))
    cloud = PointCloud(
        pts, weights=w, point_volume_mm3=base.point_volume_mm3, spacing_mm=base.spacing_mm
    )
    p = ph.default_path()
    c = (p.entry + p.target) / 2 + np.array([6.0 * (k // 2), 6.0 * (k // 2), 0.0])
    half = p.length_mm / 2
    d45 = np.array([1.0, 0.0, 1.0]) / np.sqrt(2)
    paths = [
        ("vertical", c - half * p.axis, c + half * p.axis),
        ("45 deg", c - 1.4 * half * d45, c + 1.4 * half * d45),
    ]
    return cloud, [(n, list(map(float, e)), list(map(float, t))) for n, e, t in paths]


def rods(m_points: float) -> tuple[PointCloud, list[tuple[str, list[float], list[float]]]]:
    """An L of two bone rods (along z and along x+z) at 0.25 mm voxels, repeated to size."""
    vox = 0.25
    r = np.arange(-2.0, 2.0 + 1e-9, vox)
    s = np.arange(0.0, 130.0 + 1e-9, vox)
    a, b, t = np.meshgrid(r, r, s, indexing="ij")
    a, b, t = a.ravel(), b.ravel(), t.ravel()
    keep = a * a + b * b <= 4.0
    a, b, t = a[keep], b[keep], t[keep]
    vertical = np.column_stack([a, b, t])
    u = np.array([1.0, 0.0, 1.0]) / np.sqrt(2)
    e1 = np.array([1.0, 0.0, -1.0]) / np.sqrt(2)
    e2 = np.array([0.0, 1.0, 0.0])
    diagonal = np.outer(t, u) + np.outer(a, e1) + np.outer(b, e2) + np.array([20.0, 0.0, 0.0])
    one = np.concatenate([vertical, diagonal]).astype(np.float32)
    copies = max(1, round(m_points * 1e6 / one.shape[0]))
    offs = np.array([[0.0, 10.0 * (i + 1), 0.0] for i in range(copies - 1)], np.float32)
    pts = np.concatenate([one] + [one + o for o in offs]) if copies > 1 else one
    rng = np.random.default_rng(0)
    w = rng.uniform(0.3, 1.0, pts.shape[0]).astype(np.float32)
    cloud = PointCloud(pts, weights=w, point_volume_mm3=vox**3, spacing_mm=(vox, vox, vox))
    paths = []
    for length in (5.0, 30.0, 60.0, 120.0):
        paths.append(("vertical", [0.0, 0.0, 2.0], [0.0, 0.0, 2.0 + length]))
        e = np.array([20.0, 0.0, 0.0]) + 2.0 * u
        paths.append(("diagonal", list(map(float, e)), list(map(float, e + length * u))))
    return cloud, paths


def add_scan(store: Store, cloud: PointCloud, name: str) -> str:
    staging = store.staging_dir()  # a bench shortcut past the upload
    built = build_scan(
        staging, cloud, None, name=name, kind="cloud", original_filename=None, sha256=name, extra={}
    )
    return str(store._commit_scan(staging, built).id)


def pct(v: list[float], q: float) -> float:
    return float(np.percentile(np.asarray(v), q))


# --- over HTTP on a real uvicorn ------------------------------------------------------------

PHANTOM = {"seed": 1, "lateral_mm": 6.0}


def _phantom_paths(scan: dict) -> list[tuple[str, list[float], list[float]]]:  # type: ignore[type-arg]
    path = scan["ground_truth"]["default_path"]
    e, t = np.asarray(path["entry_mm"]), np.asarray(path["target_mm"])
    c, half = (e + t) / 2, float(np.linalg.norm(t - e)) / 2
    d45 = np.array([1.0, 0.0, 1.0]) / np.sqrt(2)
    return [
        ("vertical", e.tolist(), t.tolist()),
        ("45 deg", (c - 1.4 * half * d45).tolist(), (c + 1.4 * half * d45).tolist()),
    ]


def _simulate_back_to_back(
    base: str,
    plan: dict,  # type: ignore[type-arg]
    stop: object,
    out: object,
    what: str,
    concurrent: int = 1,
) -> None:
    """The other client (another process): simulate requests one after another, each with a
    new material, until ``stop`` is set; their latencies (ms) and status codes to ``out``.
    ``what="get"``: plain reads of the plan instead (the HTTP load without a simulation).
    ``concurrent``: that many requests in flight at once (asyncio), each loop back to back."""
    import asyncio

    import httpx

    from tests.app.uvicorn_server import AUTH

    times: list[float] = []
    codes: list[int] = []
    k = 0

    async def loop(http: httpx.AsyncClient) -> None:
        nonlocal k
        while not stop.is_set():  # type: ignore[attr-defined]
            k += 1
            mat = {n: v * (1 + 1e-7 * k) for n, v in plan["material"].items()}
            t0 = time.perf_counter()
            if what == "get":
                r = await http.get(f"{base}/api/plans/{plan['id']}")
            else:
                r = await http.post(
                    f"{base}/api/plans/{plan['id']}/simulate", json={"material": mat}
                )
            times.append(1e3 * (time.perf_counter() - t0))
            codes.append(r.status_code)

    async def main() -> None:
        limits = httpx.Limits(max_connections=concurrent + 4)
        async with httpx.AsyncClient(headers=AUTH, timeout=120, limits=limits) as http:
            await asyncio.gather(*(loop(http) for _ in range(concurrent)))

    asyncio.run(main())
    out.put((times, codes))  # type: ignore[attr-defined]


def _miss_times(http: Any, url: str, n: int, *, first: int = 0) -> list[float]:
    """``n`` simulate requests on a cache miss (each its own ``overrun_mm``, from ``first``),
    ms each; one more first, not counted: it maps the worker's index."""
    times = []
    for i in range(first, first + n + 1):
        body = {"simulation": {"overrun_mm": 2.0 + 1e-6 * i}}
        t0 = time.perf_counter()
        http.post(url, json=body).raise_for_status()
        if i > first:
            times.append(1e3 * (time.perf_counter() - t0))
    return times


class LeanClient:
    """A keep-alive ``http.client`` connection with httpx's ``post(url, json=...)``: what a
    robot's or a planning station's own client costs, without httpx's ~0.4-0.6 ms a request
    (its URL parsing, models and cookie handling, measured in this bench)."""

    def __init__(self, base: str, headers: dict[str, str]) -> None:
        import http.client
        from urllib.parse import urlsplit

        u = urlsplit(base)
        self._conn = http.client.HTTPConnection(u.hostname or "127.0.0.1", u.port, timeout=120)
        self._base = f"{u.scheme}://{u.netloc}"
        self._headers = {**headers, "content-type": "application/json"}

    def post(self, url: str, *, json: Any) -> LeanClient:
        import json as json_module

        path = url.removeprefix(self._base)
        self._conn.request("POST", path, body=json_module.dumps(json), headers=self._headers)
        r = self._conn.getresponse()
        self._body, self._status = r.read(), r.status
        return self

    def raise_for_status(self) -> None:
        if self._status >= 400:
            raise RuntimeError(f"HTTP {self._status}: {self._body[:200]!r}")


def http_bench(args: argparse.Namespace) -> None:
    import multiprocessing

    import httpx

    sys.path.insert(0, str(Path(__file__).resolve().parent))
    from bench_live import _q, _run, paced, robot_plan

    from tests.app.uvicorn_server import AUTH, LiveServer, plan_simulation, plan_stream

    print(f"cores {os.cpu_count()}; load average {os.getloadavg()}")
    settings = {} if args.compute_nice is None else {"compute_nice": args.compute_nice}
    if args.compute_workers is not None:
        settings["compute_workers"] = args.compute_workers
    with (
        tempfile.TemporaryDirectory() as tmp,
        LiveServer(Path(tmp), settings=settings, timing=True) as server,
    ):
        http = httpx.Client(headers=AUTH, timeout=120)
        scan = http.post(server.url("/api/scans/phantom"), json=PHANTOM).json()
        print(f"phantom scan: {scan['n_points'] / 1e6:.2f} M points")
        for name, e, t in _phantom_paths(scan):
            plan = http.post(
                server.url("/api/plans"),
                json={"scan_id": scan["id"], "entry_mm": e, "target_mm": t},
            ).json()
            times = _miss_times(http, server.url(f"/api/plans/{plan['id']}/simulate"), args.n)
            print(
                f"simulate on a cache miss over HTTP, phantom {name}: p50 {pct(times, 50):.1f} "
                f"ms, p99 {pct(times, 99):.1f} ms, max {max(times):.1f} ms ({args.n} requests)",
                flush=True,
            )
        robot = robot_plan(http, server, scan)
        samples = plan_stream(plan_simulation(PHANTOM, robot), robot)
        sys.path.insert(0, str(Path(__file__).resolve().parent))
        from bench_live import _cycled

        stream = _cycled(samples, int(args.live_s * 1000))
        ctx = multiprocessing.get_context("spawn")
        cases = [("baseline", 0, "")]
        n_at_once = f", {args.concurrent} at once" if args.concurrent > 1 else ""
        cases += [
            (f"{w} back to back{n_at_once}", args.sim_clients, w) for w in args.other.split(",")
        ]
        for label, n_clients, what in cases:
            stop, out = ctx.Event(), ctx.Queue()
            others = [
                ctx.Process(
                    target=_simulate_back_to_back,
                    args=(server.url(""), robot, stop, out, what, args.concurrent),
                    daemon=True,
                )
                for _ in range(n_clients)
            ]
            for p in others:
                p.start()
            if others:
                time.sleep(3.0)  # the other client at work
            load = os.getloadavg()
            res = _run(paced(server, robot["id"], stream, rate_hz=1000.0, start_at=0.0))
            stop.set()
            sims: list[float] = []
            codes: list[int] = []
            for _ in others:
                t, c = out.get(timeout=120)
                sims += t
                codes += c
            for p in others:
                p.join(30)
            rtt = res["rtt_ms"]
            line = (
                f"live 1 kHz, {label}: rtt p50 {_q(rtt, 0.5):.2f} p99 {_q(rtt, 0.99):.2f} "
                f"max {max(rtt):.1f} ms over {len(rtt)} messages; watchdog STOPs "
                f"{len(res['watchdog'])}; errors {len(res['errors'])}; load {load[0]:.2f}"
            )
            if sims:
                line += (
                    f"; {len(sims)} requests (status {sorted(set(codes))}) p50 "
                    f"{pct(sims, 50):.1f} p99 {pct(sims, 99):.1f} ms"
                )
            print(line, flush=True)
    print(f"load average after {os.getloadavg()}")


def sizes_bench(args: argparse.Namespace) -> None:
    """The whole request over HTTP on a real uvicorn, on clouds of 1-30 M points."""
    import httpx

    from app.store import Store
    from services import force
    from tests.app.conftest import make_settings
    from tests.app.uvicorn_server import AUTH, LiveServer

    sizes = [float(x) for x in args.sizes.split(",")]
    print(f"cores {os.cpu_count()}; load average {os.getloadavg()}")
    force.warm_up()  # the kernels loaded (or compiled) before tracemalloc counts a request
    with tempfile.TemporaryDirectory() as tmp:
        data_dir = Path(tmp)
        store = Store(make_settings(data_dir))
        cases: list[tuple[str, str, list[float], list[float], float]] = []
        for size in sizes:
            for kind, make in (("phantom", tiled_phantom), ("rod", rods)):
                cloud, paths = make(size)
                label = f"{kind} {cloud.n_points / 1e6:.1f} M"
                scan_id = add_scan(store, cloud, label)
                index = store.index(scan_id)
                for pname, e, t in paths:
                    params = schemas.PlanParams.model_validate({"entry_mm": e, "target_mm": t})
                    peaks = []
                    for i in range(3):  # the core's allocations for one request (tracemalloc)
                        p = merge(
                            params,
                            SimulateIn.model_validate(
                                {"simulation": {"overrun_mm": 2.0 + 1e-6 * i}}
                            ),
                        )
                        tracemalloc.start()
                        run_simulation(index, p, spacing_mm=cloud.spacing_mm)
                        peaks.append(tracemalloc.get_traced_memory()[1] / 1e6)
                        tracemalloc.stop()
                    cases.append((label, f"{scan_id}:{pname}", e, t, max(peaks)))
                del cloud, index
                store._indexes.clear()
        store.close()
        print(f"clouds stored; load average {os.getloadavg()}", flush=True)
        print(
            f"{'cloud':<16} {'path':<9} {'L mm':>5} {'p50 ms':>7} {'p99 ms':>7} {'max':>7} "
            f"{'MB':>6} | lean client: {'p50 ms':>7} {'p99 ms':>7} {'max':>7}"
        )
        with LiveServer(data_dir) as server:
            http = httpx.Client(headers=AUTH, timeout=120)
            lean = LeanClient(server.url(""), AUTH)
            for label, key, e, t, mb in cases:
                scan_id, pname = key.split(":")
                plan = http.post(
                    server.url("/api/plans"),
                    json={"scan_id": scan_id, "entry_mm": e, "target_mm": t},
                )
                plan.raise_for_status()
                pid = plan.json()["id"]
                length = float(np.linalg.norm(np.subtract(t, e)))
                url = server.url(f"/api/plans/{pid}/simulate")
                times = _miss_times(http, url, args.n)
                # the same requests from a lean client, cache misses too (other overruns)
                lean_times = _miss_times(lean, url, args.n, first=args.n + 1)
                print(
                    f"{label:<16} {pname:<9} {length:5.0f} {pct(times, 50):7.2f} "
                    f"{pct(times, 99):7.2f} {max(times):7.2f} {mb:6.1f} | "
                    f"{'':13}{pct(lean_times, 50):7.2f} {pct(lean_times, 99):7.2f} "
                    f"{max(lean_times):7.2f}",
                    flush=True,
                )
    print(f"load average after {os.getloadavg()}")


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--n", type=int, default=40, help="requests per case")
    ap.add_argument("--sizes", default="1,10,30", help="cloud sizes in M points")
    ap.add_argument("--http", action="store_true", help="the phantom and the live session")
    ap.add_argument("--live-s", type=float, default=20.0, help="(--http) live session length")
    ap.add_argument("--sim-clients", type=int, default=1, help="(--http) simulating clients")
    ap.add_argument(
        "--concurrent", type=int, default=1, help="(--http) requests in flight per client"
    )
    ap.add_argument(
        "--compute-nice", type=int, default=None, help="(--http) BONEDRILL_COMPUTE_NICE"
    )
    ap.add_argument(
        "--compute-workers", type=int, default=None, help="(--http) BONEDRILL_COMPUTE_WORKERS"
    )
    ap.add_argument(
        "--other",
        default="simulate",
        help="(--http) what the other client sends: simulate, get (plan reads), or both",
    )
    args = ap.parse_args()
    if args.http:
        http_bench(args)
    else:
        sizes_bench(args)


if __name__ == "__main__":
    main()
