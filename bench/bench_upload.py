"""Uploads beside the live path, and the server's memory after them (issue 18).

A real uvicorn (``tests/app/uvicorn_server.py``, default settings: 2 compute workers) gets:

1. ``memory``: a ready-made point cloud as a binary PLY with a weight per point (``--ply-m``
   M points, 23 by default: ~370 MB), uploaded once; the server process's resident memory
   (``VmRSS``) before, its peak (``VmHWM``) and after, and the same after a restart with a
   simulation on the new scan. The compute workers' memory is not the server's and is not
   counted here.
2. ``live``: a live 1 kHz session (single-sample messages, the phantom plan's stream) while
   another process uploads the shared clinical CT (46 DICOM slices, zipped, 3.4 MB) back to
   back, then while it asks for 2 M-point display subsamples of the phantom
   (``GET /api/scans/{id}/points``) back to back; and the same session with nothing else
   running (the baseline). Its round trip
   p50/p99/max, the watchdog (stall) STOPs, and the other requests' own latency.

Run: ``PYTHONPATH=. python bench/bench_upload.py [--ply-m 23] [--live-s 20] [--skip-memory]``.
Needs ``../shared/data`` beside the repository for the live case.
"""

from __future__ import annotations

import argparse
import io
import multiprocessing
import os
import sys
import tempfile
import time
import zipfile
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "bench"))

from bench_live import _cycled, _q, _run, paced, robot_plan  # noqa: E402

from tests.app.uvicorn_server import AUTH, LiveServer, plan_simulation, plan_stream  # noqa: E402

CLINICAL_CT = ROOT.parent / "shared" / "data" / "bonelab_clinicalCT_lowerleg"
PHANTOM = {"seed": 0}


def _mem_mb(pid: int) -> dict[str, float]:
    """``VmRSS`` and ``VmHWM`` (the peak) of a process, in MB."""
    out = {}
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        key, _, value = line.partition(":")
        if key in ("VmRSS", "VmHWM"):
            out[key] = int(value.split()[0]) / 1024
    return out


def _descendants(pid: int) -> list[int]:
    """The processes below ``pid`` (its compute workers, under their forkserver)."""
    parents: dict[int, list[int]] = {}
    for d in Path("/proc").iterdir():
        if d.name.isdigit():
            try:
                ppid = int(
                    next(
                        ln.split()[1]
                        for ln in (d / "status").read_text().splitlines()
                        if ln.startswith("PPid:")
                    )
                )
            except (OSError, StopIteration):
                continue
            parents.setdefault(ppid, []).append(int(d.name))
    out, todo = [], [pid]
    while todo:
        kids = parents.get(todo.pop(), [])
        out += kids
        todo += kids
    return out


def _workers_mb(pid: int) -> str:
    """RSS / peak of the server's descendant processes, MB each."""
    parts = []
    for child in _descendants(pid):
        try:
            m = _mem_mb(child)
        except OSError:
            continue
        parts.append(f"{m['VmRSS']:.0f}/{m['VmHWM']:.0f}")
    return ", ".join(parts)


def _reset_peak(pid: int) -> None:
    """Reset ``VmHWM`` to the current RSS (Linux: write 5 to clear_refs)."""
    try:
        Path(f"/proc/{pid}/clear_refs").write_text("5")
    except OSError:
        pass


def write_ply(path: Path, n: int, seed: int = 0) -> None:
    """A binary PLY of ``n`` points in a 60 mm box, each with a bone volume fraction."""
    rng = np.random.default_rng(seed)
    data = np.empty(n, dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("bvtv", "<f4")])
    for name in ("x", "y", "z"):
        data[name] = rng.uniform(0, 60, n).astype(np.float32)
    data["bvtv"] = rng.uniform(0.1, 1.0, n).astype(np.float32)
    header = (
        "ply\nformat binary_little_endian 1.0\n"
        f"element vertex {n}\n"
        "property float x\nproperty float y\nproperty float z\nproperty float bvtv\n"
        "end_header\n"
    )
    with path.open("wb") as fh:
        fh.write(header.encode())
        data.tofile(fh)


def memory_bench(args: argparse.Namespace) -> None:
    import httpx

    n = int(args.ply_m * 1e6)
    with tempfile.TemporaryDirectory() as tmp:
        ply = Path(tmp) / "cloud.ply"
        write_ply(ply, n)
        print(f"PLY {n / 1e6:.1f} M points, {ply.stat().st_size / 1e6:.0f} MB", flush=True)
        data_dir = Path(tmp) / "data"
        settings = {"max_upload_mb": 4096, "demo": True}
        with LiveServer(data_dir, settings=settings) as server:
            assert server.proc is not None
            pid = server.proc.pid
            http = httpx.Client(headers=AUTH, timeout=600)
            start = _mem_mb(pid)
            _reset_peak(pid)
            t0 = time.perf_counter()
            with ply.open("rb") as fh:
                r = http.post(server.url("/api/scans"), files={"file": ("cloud.ply", fh)})
            r.raise_for_status()
            took = time.perf_counter() - t0
            during = _mem_mb(pid)
            scan = r.json()
            time.sleep(1.0)
            after = _mem_mb(pid)
            print(
                f"server RSS: {start['VmRSS']:.0f} MB at start, peak {during['VmHWM']:.0f} MB "
                f"during the upload ({took:.1f} s), {after['VmRSS']:.0f} MB after it; its "
                f"descendants (forkserver, workers) RSS/peak MB after: {_workers_mb(pid)}",
                flush=True,
            )
        with LiveServer(data_dir, settings=settings) as server:
            assert server.proc is not None
            http = httpx.Client(headers=AUTH, timeout=600)
            plan = http.post(
                server.url("/api/plans"),
                json={"scan_id": scan["id"], "entry_mm": [30, 30, 5], "target_mm": [30, 30, 40]},
            )
            plan.raise_for_status()
            for i in range(5):
                body = {"simulation": {"overrun_mm": 2.0 + 1e-6 * i}}
                http.post(server.url(f"/api/plans/{plan.json()['id']}/simulate"), json=body)
            print(
                f"after a restart and 5 simulations: {_mem_mb(server.proc.pid)['VmRSS']:.0f} MB",
                flush=True,
            )


def _zip_of(folder: Path) -> bytes:
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", zipfile.ZIP_DEFLATED) as z:
        for f in sorted(folder.iterdir()):
            z.write(f, f.name)
    return buf.getvalue()


def _other_back_to_back(base: str, what: str, arg: Any, stop: Any, out: Any) -> None:
    """The other client (another process), one request after another: ``upload`` the zip
    ``arg`` (each scan deleted again), or ``points`` of scan ``arg`` (2 M points each)."""
    import httpx

    times, codes = [], []
    with httpx.Client(headers=AUTH, timeout=600) as http:
        while not stop.is_set():
            t0 = time.perf_counter()
            if what == "upload":
                r = http.post(f"{base}/api/scans", files={"file": ("ct.zip", arg)})
            else:
                r = http.get(f"{base}/api/scans/{arg}/points", params={"max_points": 2_000_000})
            times.append(1e3 * (time.perf_counter() - t0))
            codes.append(r.status_code)
            if what == "upload" and r.status_code == 201:  # keep the disk from filling
                http.delete(f"{base}/api/scans/{r.json()['id']}")
    out.put((times, codes))


def live_bench(args: argparse.Namespace) -> None:
    import httpx

    if not CLINICAL_CT.is_dir():
        print(f"live case skipped: {CLINICAL_CT.name} not found in ../shared/data")
        return
    data = _zip_of(CLINICAL_CT)
    settings = {"max_upload_mb": 200}
    with (
        tempfile.TemporaryDirectory() as tmp,
        LiveServer(Path(tmp), settings=settings, timing=True) as server,
    ):
        http = httpx.Client(headers=AUTH, timeout=120)
        scan = http.post(server.url("/api/scans/phantom"), json=PHANTOM).json()
        robot = robot_plan(http, server, scan)
        samples = plan_stream(plan_simulation(PHANTOM, robot), robot)
        stream = _cycled(samples, int(args.live_s * 1e3))
        ctx = multiprocessing.get_context("spawn")
        cases = [
            ("baseline", "", None),
            ("clinical CT uploads back to back", "upload", data),
            ("2 M-point display subsamples back to back", "points", scan["id"]),
        ]
        for label, what, arg in cases:
            stop, out = ctx.Event(), ctx.Queue()
            other = ctx.Process(
                target=_other_back_to_back,
                args=(server.url(""), what, arg, stop, out),
                daemon=True,
            )
            if what:
                other.start()
                time.sleep(3.0)
            load = os.getloadavg()
            res = _run(paced(server, robot["id"], stream, rate_hz=1000.0, start_at=0.0))
            stop.set()
            line = ""
            if what:
                times, codes = out.get(timeout=600)
                other.join(60)
                line = (
                    f"; {len(times)} {what} requests (status {sorted(set(codes))}) p50 "
                    f"{np.median(times):.0f} ms"
                )
            rtt = res["rtt_ms"]
            print(
                f"live 1 kHz, {label}: rtt p50 {_q(rtt, 0.5):.2f} p99 {_q(rtt, 0.99):.2f} max "
                f"{max(rtt):.1f} ms over {len(rtt)} messages; watchdog STOPs "
                f"{len(res['watchdog'])}; errors {len(res['errors'])}; load {load[0]:.2f}{line}",
                flush=True,
            )


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--ply-m", type=float, default=23.0, help="M points of the PLY upload")
    ap.add_argument("--live-s", type=float, default=20.0, help="live session length, s")
    ap.add_argument("--skip-memory", action="store_true")
    ap.add_argument("--skip-live", action="store_true")
    args = ap.parse_args()
    print(f"cores {os.cpu_count()}; load average {os.getloadavg()}", flush=True)
    if not args.skip_memory:
        memory_bench(args)
    if not args.skip_live:
        live_bench(args)
    print(f"load average after {os.getloadavg()}")


if __name__ == "__main__":
    main()
