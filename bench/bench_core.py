"""Index build, one path (vertical and diagonal, 5-120 mm) and the prediction.

Two kinds of cloud:
- the default-resolution phantom (0.05 mm voxels, 1.16 M points per 6 x 6 mm tile) tiled
  side by side, so the point density around a path is that of a Micro-CT and only the cloud's
  size changes; paths through the plate, vertical or tilted 45 degrees;
- a uniform random cloud filling a 130 mm cube, for paths of 5-120 mm in any direction (the
  cost of enumerating the cells along a long oblique path).

For each: the cylinder query (wall p50, its CPU time p50 and both against the bandwidth floor),
the whole ``simulate`` and ``with_predictions`` (p50 / p99 in ms), the whole one's CPU time p50
(this thread: what a loaded machine does not inflate by waiting for a core) and the peak
memory of one request (tracemalloc). The compiled kernels are warmed first
(``services.force.warm_up``, timed: from numba's on-disk cache, or compiled when it is
cold). ``--alternatives`` also times scipy's cKDTree and open3d's batched fixed-radius
search for the same points (balls along the axis).
``--worker`` times what a compute worker does per simulate request: ``evaluate_path`` (the
simulation and its prediction, the app's options) in a fresh process on the index's
memory-mapped files (``services.sweep.load_index_files``), CPU per call (``thread_time``):
the first call, calls one at a time (1 ms idle before each, as requests come) and calls in a
tight loop, on the default phantom's vertical and 45 degree paths and 120 mm paths on
``bench_simulate.py``'s clinical-density rods.
Run: ``python bench/bench_core.py [--quick] [--alternatives] [--worker]``; print the load
average beside.
"""

from __future__ import annotations

import argparse
import math
import os
import sys
import time
import tracemalloc
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))  # bench_simulate's rods

import services.force as force  # noqa: E402
from services.force import simulate  # noqa: E402
from services.geometry import ScrewPath  # noqa: E402
from services.path import CloudIndex  # noqa: E402
from services.phantom import PhantomSpec, make_phantom  # noqa: E402
from services.prediction import with_predictions  # noqa: E402
from services.scan import PointCloud, volume_to_cloud  # noqa: E402

RADIUS_MM = 1.5  # the default drill's cylinder


def tiled(cloud: PointCloud, k: int, tile_mm: float) -> PointCloud:
    pts = cloud.points_mm
    offsets = [
        np.array([i * tile_mm, j * tile_mm, 0], np.float32) for i in range(k) for j in range(k)
    ]
    tiles = [pts + off for off in offsets]
    w = None if cloud.weights is None else np.tile(cloud.weights, len(offsets))
    return PointCloud(
        np.concatenate(tiles),
        weights=w,
        point_volume_mm3=cloud.point_volume_mm3,
        spacing_mm=cloud.spacing_mm,
    )


def pct(values: list[float], q: float) -> float:
    return float(np.percentile(np.asarray(values), q))


CPU_MS: list[float] = []  # CPU time of the calls timed last (this thread, ms)


def timed(fn: object, n: int) -> list[float]:
    out = []
    CPU_MS.clear()
    for _ in range(n):
        t, c = time.perf_counter(), time.thread_time()
        fn()  # type: ignore[operator]
        CPU_MS.append((time.thread_time() - c) * 1e3)
        out.append((time.perf_counter() - t) * 1e3)
    return out


def peak_mb(fn: object) -> float:
    tracemalloc.start()
    try:
        fn()  # type: ignore[operator]
        return tracemalloc.get_traced_memory()[1] / 1e6
    finally:
        tracemalloc.stop()


def row(label: str, index: CloudIndex, path: ScrewPath, n: int) -> None:
    q = timed(lambda: index.points_in_cylinder(path, radius_mm=RADIUS_MM), n)
    q_cpu = pct(CPU_MS, 50)
    near = index.points_in_cylinder(path, radius_mm=RADIUS_MM)
    begin, end = index._row_slices(path.entry, path.axis, 0.0, path.length_mm, RADIUS_MM)
    read = int((end - begin).sum())
    sim = timed(lambda: simulate(index, path), n)
    sim_cpu = list(CPU_MS)
    result = simulate(index, path)
    pred = timed(lambda: with_predictions(result), n)
    whole = [a + b for a, b in zip(sim, pred, strict=True)]
    whole_cpu = [a + b for a, b in zip(sim_cpu, CPU_MS, strict=True)]
    mem = peak_mb(lambda: with_predictions(simulate(index, path)))
    # bandwidth floor: the points read, 12 B each, at ~16 GB/s
    floor_ms = read * 12 / 16e9 * 1e3
    print(
        f"{label:<34} {path.length_mm:6.1f} {near.s_mm.size:9d} {read:9d} "
        f"{pct(q, 50):7.2f} {q_ratio(pct(q, 50), floor_ms):6.1f} {q_cpu:7.2f} "
        f"{q_ratio(q_cpu, floor_ms):6.1f} {pct(sim, 50):7.2f} "
        f"{pct(pred, 50):7.2f} {pct(whole, 50):7.2f} {pct(whole, 99):7.2f} "
        f"{pct(whole_cpu, 50):7.2f} {mem:7.1f}"
    )


def q_ratio(query_ms: float, floor_ms: float) -> float:
    return query_ms / floor_ms if floor_ms > 0 else math.nan


def alternatives(cloud: PointCloud, index: CloudIndex, path: ScrewPath, n: int) -> None:
    """cKDTree and open3d, each finding the same cylinder through balls along the axis."""
    from scipy.spatial import cKDTree

    pts = cloud.points_mm
    step = RADIUS_MM / 2
    centres = path.entry + np.arange(0.0, path.length_mm + step, step)[:, None] * path.axis
    ball = math.hypot(RADIUS_MM, step / 2)
    t = time.perf_counter()
    tree = cKDTree(pts)
    build_tree = time.perf_counter() - t

    def kd() -> None:
        hits = tree.query_ball_point(centres, ball, workers=1)
        np.unique(np.concatenate([np.asarray(h, dtype=np.int64) for h in hits]))

    kd_ms = timed(kd, n)
    grid_ms = timed(lambda: index.points_in_cylinder(path, radius_mm=RADIUS_MM), n)
    print(f"  grid index query p50 {pct(grid_ms, 50):.2f} ms")
    print(f"  cKDTree build {build_tree:.2f} s, query_ball_point p50 {pct(kd_ms, 50):.2f} ms")
    try:
        import open3d.core as o3c
    except ImportError:
        print("  open3d: not installed")
        return
    t = time.perf_counter()
    nns = o3c.nns.NearestNeighborSearch(o3c.Tensor(pts))  # type: ignore[call-overload]
    nns.fixed_radius_index(ball)
    build_o3 = time.perf_counter() - t
    q = o3c.Tensor(centres.astype(np.float32))  # type: ignore[call-overload]

    def o3() -> None:
        idx, _, _ = nns.fixed_radius_search(q, ball)
        np.unique(idx.numpy())

    o3_ms = timed(o3, n)
    print(f"  open3d build {build_o3:.2f} s, fixed_radius_search p50 {pct(o3_ms, 50):.2f} ms")


def worker_job(
    directory: str,
    paths: dict[str, tuple[tuple[float, ...], tuple[float, ...]]],
    spacing_mm: tuple[float, float, float] | None,
    n: int,
) -> dict[str, dict[str, float]]:
    """In a fresh worker process: CPU (ms) of evaluate_path on the memory-mapped index."""
    from services.sweep import IndexFiles, SimulationOptions, evaluate_path, load_index_files

    force.warm_up()
    index = load_index_files(IndexFiles(directory))
    options = SimulationOptions(spacing_mm=spacing_mm)
    out = {}
    for name, (entry, target) in paths.items():
        path = ScrewPath(entry, target)  # type: ignore[arg-type]
        c = time.thread_time()
        evaluate_path(index, path, options)
        first = (time.thread_time() - c) * 1e3
        one, loop = [], []
        for _ in range(n):
            time.sleep(0.001)
            c = time.thread_time()
            evaluate_path(index, path, options)
            one.append((time.thread_time() - c) * 1e3)
        for _ in range(n):
            c = time.thread_time()
            evaluate_path(index, path, options)
            loop.append((time.thread_time() - c) * 1e3)
        out[name] = {
            "first": first,
            "one p50": pct(one, 50),
            "one p99": pct(one, 99),
            "loop p50": pct(loop, 50),
        }
    return out


def worker_rows(n: int) -> None:
    """evaluate_path's CPU per call in a fresh process on memory-mapped index files."""
    import multiprocessing
    import tempfile
    from concurrent.futures import ProcessPoolExecutor

    from bench_simulate import rods

    from services.sweep import write_index_files

    ph = make_phantom(PhantomSpec())
    cloud = volume_to_cloud(ph.volume)
    p0 = ph.default_path()
    mid = 0.5 * (p0.entry + p0.target)
    d = np.array([math.sin(math.pi / 4), 0.0, math.cos(math.pi / 4)])
    half = 0.5 * p0.length_mm / d[2]
    rod_cloud, rod_paths = rods(0.0)
    jobs = [
        (
            cloud,
            {
                "phantom, vertical": (tuple(p0.entry), tuple(p0.target)),
                "phantom, 45 deg": (tuple(mid - half * d), tuple(mid + half * d)),
            },
        ),
        (
            rod_cloud,
            {f"rod, 120 mm {k}": (tuple(e), tuple(t)) for k, e, t in rod_paths if t[2] - e[2] > 80},
        ),
    ]
    context = multiprocessing.get_context("spawn")
    print(f"\nworker: evaluate_path CPU ms, fresh process, memory-mapped index, n={n}")
    print(f"{'path':<26} {'first':>7} {'one p50':>8} {'one p99':>8} {'loop p50':>9}")
    with tempfile.TemporaryDirectory() as tmp:
        for k, (c, paths) in enumerate(jobs):
            files = write_index_files(CloudIndex(c), Path(tmp) / str(k))
            with ProcessPoolExecutor(1, mp_context=context) as pool:
                got = pool.submit(worker_job, files.directory, paths, c.spacing_mm, n).result()
            for name, v in got.items():
                print(
                    f"{name:<26} {v['first']:7.2f} {v['one p50']:8.2f} {v['one p99']:8.2f} "
                    f"{v['loop p50']:9.2f}"
                )
    print(f"load average {os.getloadavg()}")


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--quick", action="store_true", help="fewer repeats, no 29 M cloud")
    ap.add_argument("--alternatives", action="store_true", help="time cKDTree and open3d")
    ap.add_argument("--worker", action="store_true", help="only the fresh worker's CPU per call")
    ap.add_argument("--repeat", type=int, default=30)
    args = ap.parse_args()
    n = 10 if args.quick else args.repeat
    print(f"cores: {os.cpu_count()}; load average {os.getloadavg()}")
    if args.worker:
        worker_rows(max(n, 60))
        return
    if hasattr(force, "warm_up"):  # the compiled kernels (absent before issue 18's numba round)
        t = time.perf_counter()
        force.warm_up()
        print(f"warm_up {time.perf_counter() - t:.2f} s")
    ph = make_phantom(PhantomSpec(lateral_mm=6.0))
    base = volume_to_cloud(ph.volume)
    p0 = ph.default_path()
    head = (
        f"{'path':<34} {'L mm':>6} {'inside':>9} {'read':>9} {'query':>7} {'x bw':>6} "
        f"{'q CPU':>7} {'x bw':>6} "
        f"{'simul':>7} {'pred':>7} {'whole':>7} {'p99':>7} {'CPU':>7} {'MB':>7}"
    )
    for k in (1, 2) if args.quick else (1, 2, 5):
        cloud = tiled(base, k, 6.0)
        t = time.perf_counter()
        index = CloudIndex(cloud)
        print(f"\n{cloud.n_points / 1e6:.1f} M points, index build {time.perf_counter() - t:.2f} s")
        print(head)
        mid = 0.5 * (p0.entry + p0.target) + np.array([3.0 * (k - 1), 3.0 * (k - 1), 0.0])
        for tilt in (0.0, 45.0):
            d = np.array([math.sin(math.radians(tilt)), 0.0, math.cos(math.radians(tilt))])
            half = 0.5 * p0.length_mm / d[2]
            path = ScrewPath(tuple(mid - half * d), tuple(mid + half * d))
            row(f"phantom, tilt {tilt:.0f} deg", index, path, n)
        if args.alternatives:
            alternatives(cloud, index, p0, n)
        del index, cloud
    rng = np.random.default_rng(0)
    cube = PointCloud(rng.uniform(0, 130, (8_000_000, 3)).astype(np.float32))
    index = CloudIndex(cube)
    print(f"\nuniform cube 130 mm, {cube.n_points / 1e6:.0f} M points ({8e6 / 130**3:.1f} / mm^3)")
    print(head)
    for length in (5.0, 30.0, 60.0, 120.0):
        for name, direction in (("vertical", (0, 0, 1)), ("diagonal", (1, 1, 1))):
            u = np.asarray(direction, dtype=float) / np.linalg.norm(direction)
            c = np.full(3, 65.0)
            path = ScrewPath(tuple(c - 0.5 * length * u), tuple(c + 0.5 * length * u))
            row(f"cube, {name}", index, path, n)
    print(f"load average {os.getloadavg()}")


if __name__ == "__main__":
    main()
