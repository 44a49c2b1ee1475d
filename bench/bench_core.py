"""Index build and per-path simulation time on 1 M, 5 M and 25 M point clouds.

The clouds are the default-resolution phantom (0.05 mm voxels) tiled side by side, so the
point density around a path is that of a real Micro-CT and only the cloud's size changes.
Run: ``python bench/bench_core.py [--quick]``.
"""

from __future__ import annotations

import argparse
import os
import statistics
import time

import numpy as np

from services.force import simulate
from services.geometry import ScrewPath
from services.path import CloudIndex
from services.phantom import PhantomSpec, make_phantom
from services.recognizer import with_predictions
from services.scan import PointCloud, volume_to_cloud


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


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--quick", action="store_true", help="1 M and 5 M only")
    args = ap.parse_args()
    spec = PhantomSpec(lateral_mm=6.0)
    ph = make_phantom(spec)
    base = volume_to_cloud(ph.volume)
    path0 = ph.default_path()
    rng = np.random.default_rng(0)
    print(f"cores: {os.cpu_count()}; base tile {base.n_points / 1e6:.2f} M points")
    print(f"{'cloud':>10} {'build s':>8} {'path ms p50':>12} {'p90':>6} {'+predict ms':>12}")
    for k in (1, 2, 5)[: 2 if args.quick else 3]:
        cloud = tiled(base, k, 6.0)
        t = time.perf_counter()
        index = CloudIndex(cloud)
        build = time.perf_counter() - t
        times, pred = [], []
        for _ in range(30):
            off = np.array([rng.uniform(-0.5, 0.5), rng.uniform(-0.5, 0.5), 0.0])
            path = ScrewPath(tuple(path0.entry + off), tuple(path0.target + off))  # type: ignore[arg-type]
            t = time.perf_counter()
            r = simulate(index, path)
            times.append((time.perf_counter() - t) * 1e3)
            t = time.perf_counter()
            with_predictions(r)
            pred.append((time.perf_counter() - t) * 1e3)
        times.sort()
        print(
            f"{cloud.n_points / 1e6:9.1f}M {build:8.2f} {statistics.median(times):12.2f} "
            f"{times[int(0.9 * len(times))]:6.2f} {statistics.median(pred):12.1f}"
        )
        del index, cloud


if __name__ == "__main__":
    main()
