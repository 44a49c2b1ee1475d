"""Slice rendering: one 512 x 512 slice of a 512^3 int16 volume (issue 16, target <= 50 ms).

Saves the volume as the store does (``services.slices.save_image``: level0.npy, a 256^3
level, image.json) with the time and the peak memory traced during the save as a multiple of
the volume, then reads it back memory-mapped (as the route does) and times, per plane kind,
sampling (``sample_plane``), window/level (``apply_window``) and PNG encoding. Figures are
medians of repeated calls with the page cache warm (the first call of a plane reads its
voxels from disk).

Run: ``python bench/bench_slices.py`` (about 1 GB of temporary disk, 0.6 GB of memory).
"""

from __future__ import annotations

import io
import os
import statistics
import sys
import tempfile
import time
import tracemalloc
from pathlib import Path

import numpy as np
from PIL import Image

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from services import slices  # noqa: E402

N = 512
REPEAT = 15


def make_volume(n: int = N) -> np.ndarray:
    """A CT-like int16 volume: a tube of cortex (1500 HU) around marrow (40 HU) in fat, noisy."""
    rng = np.random.default_rng(0)
    y, x = np.mgrid[0:n, 0:n]
    r = np.hypot(x - n / 2, y - n / 2)
    section = np.where(r < n * 0.25, 40, -100).astype(np.int16)
    section[(r >= n * 0.18) & (r < n * 0.25)] = 1500
    data = np.empty((n, n, n), dtype=np.int16)
    for k in range(n):
        data[k] = section + rng.integers(-30, 30, (n, n), dtype=np.int16)
    return data


CPU_MS: list[float] = []


def timed(fn, repeat: int = REPEAT) -> tuple[float, object]:
    """Median wall time in ms (and, in CPU_MS, the median CPU time: the machine is shared)."""
    out = fn()  # warm: page cache, allocator
    times, cpu = [], []
    for _ in range(repeat):
        t0, c0 = time.perf_counter(), time.process_time()
        out = fn()
        times.append(time.perf_counter() - t0)
        cpu.append(time.process_time() - c0)
    CPU_MS.append(statistics.median(cpu) * 1e3)
    return statistics.median(times) * 1e3, out


def main() -> None:
    print(f"load average before: {os.getloadavg()}")
    data = make_volume()
    grid = slices.ImageGrid(data.shape, (0.3, 0.3, 0.3), (-76.65, -76.65, -76.65))
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp) / "image"
        tracemalloc.start()
        t0 = time.perf_counter()
        slices.save_image(folder, data, grid, units="HU", threshold=300.0)
        save_s = time.perf_counter() - t0
        _, peak = tracemalloc.get_traced_memory()
        tracemalloc.stop()
        print(
            f"save_image: {save_s:.2f} s, peak traced {peak / 1e6:.1f} MB = "
            f"{peak / data.nbytes:.3f} x the volume ({data.nbytes / 1e6:.0f} MB)"
        )
        del data
        image = slices.load_image(folder)
        print(f"levels: {[g.shape for _, g in image.levels]}")
        window = slices.window_preset("bone", units="HU", stats=image.stats)
        entry = np.array([-60.0, -5.0, -40.0])
        target = np.array([50.0, 10.0, 30.0])
        planes = {
            "axial": slices.orthogonal_plane(image.grid, "axial", position_mm=3.0),
            "coronal": slices.orthogonal_plane(image.grid, "coronal", position_mm=3.0),
            "sagittal": slices.orthogonal_plane(image.grid, "sagittal", position_mm=3.0),
            "inline": slices.inline_plane(
                image.grid, entry, target, width_px=512, height_px=512, pixel_mm=0.3
            ),
            "probe": slices.probe_plane(
                image.grid, entry, target, depth_mm=60, width_px=512, height_px=512, pixel_mm=0.3
            ),
        }
        print("| plane | sample | + window | + PNG | total wall | total CPU | PNG bytes |")
        print("|---|---|---|---|---|---|---|")
        for name, plane in planes.items():
            vol, g = image.level_for(plane.pixel_mm)

            def sample(plane=plane, vol=vol, g=g):
                return slices.sample_plane(vol, g, plane)

            t_sample, values = timed(sample)
            t_window, gray = timed(lambda values=values: slices.apply_window(values, window))

            def png(gray=gray):
                buf = io.BytesIO()
                Image.fromarray(gray).save(buf, format="PNG", compress_level=1)
                return buf.getvalue()

            t_png, blob = timed(png)
            total, _ = timed(
                lambda plane=plane, vol=vol, g=g: Image.fromarray(
                    slices.apply_window(slices.sample_plane(vol, g, plane), window)
                ).save(io.BytesIO(), format="PNG", compress_level=1)
            )
            print(
                f"| {name} | {t_sample:.1f} ms | {t_window:.1f} ms | {t_png:.1f} ms | "
                f"{total:.1f} ms | {CPU_MS[-1]:.1f} ms | {len(blob) / 1e3:.0f} kB |"
            )
        del image
    print(f"load average after: {os.getloadavg()}")


if __name__ == "__main__":
    main()
