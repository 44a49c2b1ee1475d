"""Time and peak memory of ``volume_to_cloud`` on a 512^3 uint16 volume (~15 % bone).

Run from the repository root: ``python bench/bench_scan.py [--n 512] [--repeat 3]``.
The volume is a phantom-like pattern (smooth "trabeculae" plus noise, soft tissue around
1000, bone around 3000), built slice by slice so that building it stays lean too. Prints the
wall time (best of ``--repeat``) with the default Otsu threshold and with a given threshold,
and the peak memory traced by ``tracemalloc`` during one call, as a multiple of the volume.
"""

from __future__ import annotations

import argparse
import resource
import sys
import time
import tracemalloc
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from services.scan import Volume, volume_from_array, volume_to_cloud  # noqa: E402


def make_volume(n: int, *, bone_fraction: float = 0.15, seed: int = 0) -> Volume:
    """(n, n, n) uint16: bone (~3000) where a smooth 3-D pattern is high, tissue (~1000)."""
    rng = np.random.default_rng(seed)
    axis = np.arange(n, dtype=np.float32)
    fx, fy, fz = (np.sin(axis / p + ph) for p, ph in ((7.0, 0.3), (9.0, 1.1), (11.0, 2.0)))
    sample = fz[:: max(1, n // 32), None, None] + fy[None, ::4, None] + fx[None, None, ::4]
    level = float(np.quantile(sample, 1.0 - bone_fraction))
    data = np.empty((n, n, n), dtype=np.uint16)
    plane = fy[:, None] + fx[None, :]
    for k in range(n):
        bone = plane + fz[k] > level
        noise = rng.integers(-150, 150, size=(n, n), dtype=np.int16)
        data[k] = np.where(bone, 3000, 1000).astype(np.int16) + noise
    return volume_from_array(data, spacing_mm=0.02)


def best_time(volume: Volume, threshold: float | None, repeat: int) -> tuple[float, int, float]:
    best = float("inf")
    n_points, used = 0, 0.0
    for _ in range(repeat):
        t0 = time.perf_counter()
        cloud = volume_to_cloud(volume, threshold=threshold)
        best = min(best, time.perf_counter() - t0)
        n_points, used = cloud.n_points, float(cloud.threshold or 0.0)
        del cloud
    return best, n_points, used


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--n", type=int, default=512, help="edge of the cubic volume, voxels")
    parser.add_argument("--repeat", type=int, default=3)
    args = parser.parse_args()

    t0 = time.perf_counter()
    volume = make_volume(args.n)
    build_s = time.perf_counter() - t0
    vol_mb = volume.data.nbytes / 1e6
    print(f"volume {volume.shape} uint16, {vol_mb:.0f} MB, built in {build_s:.1f} s")

    for label, threshold in (("Otsu threshold", None), ("given threshold", 2000.0)):
        seconds, n_points, used = best_time(volume, threshold, args.repeat)
        fraction = n_points / volume.data.size
        print(
            f"{label:>16}: {seconds:.2f} s (best of {args.repeat}), threshold {used:g}, "
            f"{n_points} points ({100 * fraction:.1f} % of voxels)"
        )

    rss_before_mb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1e3
    tracemalloc.start()
    cloud = volume_to_cloud(volume)
    _, peak = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    out_mb = cloud.points_mm.nbytes / 1e6
    peak_mb = peak / 1e6
    rss_after_mb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1e3
    print(
        f"peak traced during one call (Otsu): {peak_mb:.0f} MB = {peak_mb / vol_mb:.2f} x the "
        f"volume (output {out_mb:.0f} MB = {out_mb / vol_mb:.2f} x; temporaries "
        f"{peak_mb - out_mb:.0f} MB)"
    )
    print(
        f"process peak RSS {rss_after_mb:.0f} MB (volume + cloud held; was {rss_before_mb:.0f} "
        "MB before this call)"
    )


if __name__ == "__main__":
    main()
