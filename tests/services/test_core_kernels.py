"""The compiled kernels of issue 18's fifth and seventh rounds against the numpy forms they
replaced.

Each kernel must give the very bits of the numpy code it stands for (the prediction's
filtered thrust, ``numpy.interp``, the removal histogram from ``r^2``), on random inputs;
the numpy forms are kept here as the oracles.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from services import force, prediction
from services.force import _removed_counts, _removed_per_step
from services.geometry import ScrewPath
from services.path import Boundaries, CloudIndex, NearPoints
from services.prediction import _filtered_kernel, _interp
from services.recognizer import _TIME_EPS_S, THRUST_LIMIT_N, THRUST_QUANTUM_N
from services.scan import PointCloud


def _filtered_numpy(
    a: int,
    b: int,
    *,
    lookback: int,
    rate: float,
    depth_grid: np.ndarray,
    force_grid: np.ndarray,
    feed: float,
    axis: tuple[float, float, float],
    window_s: float,
    bias: float,
) -> np.ndarray:
    """services.prediction's ``_Machine._filtered`` as it was in numpy (main b65ac53)."""
    e = max(0, a - lookback)
    t_ext = np.arange(e, b) / rate
    depth_ext = depth_grid[0] + feed * t_ext
    f_ext = np.interp(depth_ext, depth_grid, force_grid)
    raw: np.ndarray | None = None
    for c in axis:
        if c != 0.0:
            term = f_ext * c
            term *= c
            raw = term if raw is None else raw + term
    if raw is None:
        raw = np.zeros_like(f_ext)
    q = np.rint(np.clip(raw, -THRUST_LIMIT_N, THRUST_LIMIT_N) * 1073741824.0).astype(np.int64)
    csum = np.concatenate(([0], np.cumsum(q)))
    t = t_ext[a - e :]
    cut = t - window_s + _TIME_EPS_S
    idx = np.arange(a - e, b - e)
    floor_lo = np.maximum(idx - lookback, 0)
    lo = np.clip(idx - (round(window_s * rate) - 1), floor_lo, idx)
    while True:
        back = lo > floor_lo
        back &= t_ext[np.maximum(lo - 1, 0)] > cut
        if not back.any():
            break
        lo -= back
    while True:
        step = (t_ext[lo] <= cut) & (lo < idx)
        if not step.any():
            break
        lo += step
    total = csum[idx + 1] - csum[lo]
    count = (idx - lo + 1).astype(np.float64)
    out = total.astype(np.float64) * THRUST_QUANTUM_N / count
    out -= bias
    return out


def _random_curve(rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    m = int(rng.integers(2, 400))
    step = float(rng.choice([0.05, 0.1, 0.0375, 0.3]))
    depth = float(rng.uniform(-2, 1)) + step * np.arange(m)
    kind = rng.integers(3)
    if kind == 0:  # layered, plateaus with exact repeats
        force_n = np.repeat(rng.uniform(0, 12, m // 10 + 1), 10)[:m]
    elif kind == 1:  # spiky
        force_n = rng.gamma(1.5, 3.0, m)
    else:  # smooth with zeros
        force_n = np.maximum(0.0, 8 * np.sin(depth * rng.uniform(0.5, 3)))
    return depth, force_n


def test_the_interpolation_kernel_gives_numpy_interps_bits() -> None:
    rng = np.random.default_rng(18)
    for _ in range(200):
        xp, fp = _random_curve(rng)
        x = np.concatenate(
            [
                rng.uniform(xp[0] - 1, xp[-1] + 1, 300),
                xp,  # on the grid
                xp[:-1] + 0.5 * np.diff(xp),
                [xp[0], xp[-1], np.nextafter(xp[-1], -np.inf), np.nextafter(xp[0], np.inf)],
            ]
        )
        got = np.array([_interp(float(v), xp, fp) for v in x])
        want = np.interp(x, xp, fp)
        np.testing.assert_array_equal(got, want)
        assert got.tobytes() == want.tobytes()  # the bits (signed zeros too)


@pytest.mark.parametrize("seed", range(6))
def test_the_filtered_thrust_kernel_gives_the_numpy_forms_bits(seed: int) -> None:
    rng = np.random.default_rng(100 + seed)
    for _ in range(40):
        depth, force_n = _random_curve(rng)
        rate = float(rng.choice([1000.0, 500.0, 1234.5, 250.0]))
        feed = float(rng.choice([0.5, 0.05, 2.0, 1.3]))
        window_s = float(rng.choice([0.0, 0.001, 0.005, 0.02, 0.0137]))
        cap = int(rng.choice([64, 256, 4096]))
        lookback = min(cap - 1, int(math.ceil(window_s * rate)) + 2)
        axis_pick = rng.integers(3)
        axis = (
            (0.0, 0.0, 1.0)
            if axis_pick == 0
            else (0.0, -1.0, 0.0)
            if axis_pick == 1
            else tuple(float(v) for v in rng.normal(size=3) / np.linalg.norm(rng.normal(size=3)))
        )
        n = int((depth[-1] - depth[0]) / feed * rate)
        if n < 2:
            continue
        a = int(rng.integers(0, n - 1))
        b = int(rng.integers(a + 1, min(n, a + 3000) + 1))
        bias = float(rng.choice([0.0, rng.normal()]))
        want = _filtered_numpy(
            a,
            b,
            lookback=lookback,
            rate=rate,
            depth_grid=depth,
            force_grid=force_n,
            feed=feed,
            axis=axis,  # type: ignore[arg-type]
            window_s=window_s,
            bias=bias,
        )
        got = _filtered_kernel(
            a,
            b,
            lookback,
            rate,
            float(depth[0]),
            feed,
            depth,
            force_n,
            float(axis[0]),
            float(axis[1]),
            float(axis[2]),
            window_s,
            round(window_s * rate),
            bias,
        )
        assert got.tobytes() == want.tobytes()


def test_the_removal_from_squared_radii_gives_the_rooted_ones_bits() -> None:
    rng = np.random.default_rng(7)
    for trial in range(30):
        n = int(rng.integers(0, 5000))
        s = rng.uniform(-2, 12, n).astype(np.float32)
        r2 = rng.uniform(0, 2.25, n).astype(np.float32)
        w = None if trial % 3 == 0 else rng.uniform(0, 1, n).astype(np.float32)
        b = (
            Boundaries(None, None, None, None)
            if trial % 5 == 0
            else Boundaries(1.0, float(rng.uniform(1, 5)), float(rng.uniform(5, 9)), 10.0)
        )
        kw = {"x_start_mm": -1.0, "step_mm": 0.05, "m": 261, "half_angle_rad": math.radians(59)}
        want = _removed_per_step(NearPoints(s, np.sqrt(r2), w), b, **kw)  # type: ignore[arg-type]
        got = _removed_counts(s, r2, w, b, squared=True, **kw)  # type: ignore[arg-type]
        assert got.tobytes() == want.tobytes()


def test_a_simulation_reads_the_points_once_and_matches_the_two_step_form() -> None:
    # simulate's fused pass (cylinder_pass with r^2, roots in the removal pass) against the
    # query's NearPoints and _removed_per_step, on a weighted random cloud
    rng = np.random.default_rng(3)
    pts = rng.uniform(0, 10, (60_000, 3)).astype(np.float32)
    w = np.asarray(rng.uniform(0.1, 1.0, pts.shape[0]), dtype=np.float32)
    index = CloudIndex(PointCloud(pts, weights=w, point_volume_mm3=10**3 / 60_000))
    path = ScrewPath((5.0, 4.0, -0.5), (5.5, 5.0, 10.5))
    result = force.simulate(index, path)
    h = result.drill.tip_height_mm
    near = index.points_in_cylinder(
        path,
        radius_mm=result.drill.radius_mm,
        s_range_mm=(-1.0 - h - result.step_mm, float(result.depth_mm[-1])),
    )
    want = _removed_per_step(
        near,
        result.boundaries,
        x_start_mm=-1.0,
        step_mm=result.step_mm,
        m=result.depth_mm.size,
        half_angle_rad=result.drill.half_angle_rad,
    )
    np.testing.assert_array_equal(result.n_removed, want)
    assert result.n_removed.sum() > 100  # the path crosses bone


def test_warm_up_compiles_the_prediction_kernel() -> None:
    force.warm_up()
    assert prediction._filtered_kernel.signatures


def test_warm_up_compiles_every_signature_a_memory_mapped_index_needs(tmp_path: Path) -> None:
    # A worker's index is memory-mapped read-only (services.sweep.load_index_files): after
    # warm_up, its first simulation and prediction must not compile anything (a compile is
    # ~1 s of CPU in the first request).
    from services import path as path_core
    from services.sweep import SimulationOptions, evaluate_path, load_index_files, write_index_files

    # a plate on a 0.1 mm grid: cortices 1 mm thick (full), cancellous bone (BV/TV ~0.3)
    g = np.arange(0.05, 6.0, 0.1)
    x, y, z = (a.ravel() for a in np.meshgrid(g, g, g, indexing="ij"))
    rng = np.random.default_rng(5)
    cortex = (z < 1.0) | (z > 5.0)
    keep = cortex | (rng.uniform(size=z.size) < 0.3)
    pts = np.column_stack([x, y, z])[keep].astype(np.float32)
    w = np.where(cortex[keep], 1.0, 0.9).astype(np.float32)
    cloud = PointCloud(pts, weights=w, point_volume_mm3=0.001, spacing_mm=(0.1,) * 3)
    files = write_index_files(CloudIndex(cloud), tmp_path / "index")
    force.warm_up()
    kernels: list[Any] = [
        path_core._rows_kernel,
        path_core._cylinder_kernel,
        path_core._segment_kernel,
        force._removed_kernel,
        prediction._filtered_kernel,
        prediction._walk_kernel,
    ]
    before = [len(k.signatures) for k in kernels]
    index = load_index_files(files)
    assert not index.points_mm.flags.writeable
    result, predicted = evaluate_path(
        index, ScrewPath((3.0, 3.0, -0.5), (3.2, 3.1, 6.5)), SimulationOptions()
    )
    assert result.boundaries.B3 is not None  # two cortices: the prediction runs
    assert predicted["P_s5"] is not None
    assert [len(k.signatures) for k in kernels] == before


def test_the_coarse_density_kernel_gives_the_two_bincounts_bits() -> None:
    from services.path import _coarse_density

    rng = np.random.default_rng(11)
    for _ in range(50):
        m = int(rng.integers(1, 3000))
        hist = rng.uniform(0, 5, 8 * m + 2) * (rng.uniform(size=8 * m + 2) < 0.7)
        radius, step = float(rng.uniform(0.3, 3)), float(rng.choice([0.05, 0.0375, 0.25]))
        # the numpy form (main b65ac53)
        inner = hist[1:-1]
        pos = np.arange(m * 8) / 8
        lo = np.floor(pos).astype(np.int64)
        frac = pos - lo
        counts = np.bincount(lo, weights=inner * (1 - frac), minlength=m + 1)
        counts += np.bincount(lo + 1, weights=inner * frac, minlength=m + 1)
        want = counts[:m] / (math.pi * radius**2 * step)
        got = _coarse_density(hist, m, radius_mm=radius, step_mm=step)
        assert got.tobytes() == want.tobytes()


# --- the segmentation (seventh round): services.path._segment_kernel -----------------------


def test_the_pairwise_sum_kernel_gives_numpy_sums_bits() -> None:
    from services.path import _pairwise_sum

    rng = np.random.default_rng(21)
    for n in [*range(1, 300), 511, 1000, 4097, 70_001]:
        a = rng.standard_normal(n) * 10 ** rng.uniform(-3, 3, n)
        assert _pairwise_sum(a, 0, n) == np.sum(a), n
        if n > 5:
            assert _pairwise_sum(a, 5, n - 5) == np.sum(a[5:]), n
    # a plain left-to-right sum differs from numpy's on such data: the test can tell
    a = rng.standard_normal(4097) * 10 ** rng.uniform(-3, 3, 4097)
    assert float(sum(a.tolist())) != float(np.sum(a))


def test_the_otsu_percentile_and_median_kernels_give_the_numpy_forms_bits() -> None:
    from scipy import ndimage

    from services.path import _median_nearest, _otsu256, _percentile99
    from services.scan import otsu_threshold

    rng = np.random.default_rng(22)
    for t in range(400):
        v = rng.uniform(0, 1, int(rng.integers(2, 2000))) ** rng.uniform(0.2, 5)
        if t % 3 == 0:
            v = np.round(v, 2)  # ties, empty bins and plateaus of equal scores
        if v.min() < v.max():
            assert _otsu256(v) == otsu_threshold(v)
        assert _percentile99(v) == float(np.percentile(v, 99))
        for size in (1, 3, 7, 15):
            assert np.array_equal(
                _median_nearest(v, size), ndimage.median_filter(v, size=size, mode="nearest")
            )


def test_segment_layers_gives_the_numpy_forms_boundaries_levels_and_profile() -> None:
    from services.path import SegmentationLevels, _segment_layers_numpy, segment_layers

    rng = np.random.default_rng(23)
    found: set[tuple[str, ...]] = set()
    for t in range(600):
        m = int(rng.integers(2, 800))
        step = float(rng.choice([0.05, 0.0375, 0.25, 1.0, 0.03]))
        x = -1.0 + step * np.arange(m)
        # air, a cortex, cancellous bone, a second cortex, air, with noise
        c = np.sort(rng.uniform(0, m, 4)).astype(int)
        y = np.zeros(m)
        y[c[0] : c[1]] = rng.uniform(0.5, 1.0)
        y[c[1] : c[2]] = rng.uniform(0.0, 0.4)
        y[c[2] : c[3]] = rng.uniform(0.3, 1.0)
        y = np.clip(y + rng.normal(0, rng.uniform(0, 0.2), m), 0, None)
        if t % 7 == 0:
            y = np.round(y, 1)
        levels = None
        if t % 5 == 0:
            pick = rng.uniform(size=4) < 0.5
            levels = SegmentationLevels(
                rho_max=float(rng.uniform(0.3, 1)) if pick[0] else None,
                surface=float(rng.uniform(0.1, 0.5)) if pick[1] else None,
                rho_cort=float(rng.uniform(0.2, 0.7)) if pick[2] else None,
                cortical=float(rng.uniform(0.3, 0.9)) if pick[3] else None,
            )
        w = float(rng.uniform(0.02, 2.0))
        b0, smooth0, used0 = _segment_layers_numpy(x, y, w_seg_mm=w, levels=levels)
        b1, smooth1, used1 = segment_layers(x, y, w_seg_mm=w, levels=levels)
        assert b1 == b0, t
        assert used1 == used0, t
        assert smooth1.dtype == smooth0.dtype, t
        assert np.array_equal(smooth1, smooth0), t
        found.add(b0.found)
    # every outcome of the rules was met
    assert found >= {(), ("B1",), ("B1", "B4"), ("B1", "B2"), ("B1", "B2", "B3", "B4")}
    # a profile with NaN goes to the numpy form (and is answered as it was)
    x = np.arange(0.0, 5.0, 0.05)
    y = np.where((x > 1) & (x < 2), 0.9, 0.1)
    y[3] = np.nan
    b_nan = segment_layers(x, y, w_seg_mm=0.3)[0]
    assert b_nan == _segment_layers_numpy(x, y, w_seg_mm=0.3)[0]


def test_the_query_frame_is_orthonormal_frames_bits() -> None:
    from services.geometry import orthonormal_frame
    from services.path import _path_frame

    rng = np.random.default_rng(24)
    for i in range(3000):
        u = rng.standard_normal(3) * 10 ** rng.uniform(-3, 3)
        if i % 10 == 0:
            u[rng.integers(3)] = 0.0  # signed zeros in the products
        if i % 17 == 0:
            u = np.array([0.0, 0.0, -1.0]) * rng.uniform(0.1, 10)
        assert np.array_equal(_path_frame(u), np.stack(orthonormal_frame(u)[::-1])), u


@pytest.mark.parametrize("seed", range(6))
def test_the_compiled_state_machine_gives_the_block_forms_switch_positions(seed: int) -> None:
    # _Machine.run (bounds and states compiled, the whole schedule per state) against
    # run_blocks (numpy bounds, Python windows doubling), on curves that cross, tie and hover.
    from services.force import Thresholds
    from services.recognizer import RecognizerSettings, tip_schedule

    rng = np.random.default_rng(100 + seed)
    found = 0
    for _ in range(40):
        depth, force_n = _random_curve(rng)
        if rng.random() < 0.3:  # long paths: windows that double, blocks by the thousand
            depth = depth[0] + (depth - depth[0]) * 20.0
        th = Thresholds(*(float(v) for v in rng.choice([0.5, 2.0, 4.0, 6.0, 8.0], 4)))
        feed = float(rng.choice([0.5, 1.0, 2.5]))
        rec = RecognizerSettings(
            debounce_s=float(rng.choice([0.0, 0.005, 0.02, 0.3])),
            filter_window_s=float(rng.choice([0.001, 0.01, 0.05])),
            axis_sensor=((0.0, 0.0, 1.0), (0.3, -0.2, 0.9))[int(rng.integers(2))],
        )
        n = tip_schedule(float(depth[0]), float(depth[-1]), feed_mm_s=feed, rate_hz=1000.0)
        args = (depth, force_n, (th.f_th1, th.f_th2, th.f_th3, th.f_th4), feed, rec, 1000.0, n)
        got = prediction._Machine(*args).run()
        assert got == prediction._Machine(*args).run_blocks()
        found += sum(v is not None for v in got.values())
    assert found > 40  # the curves do reach later states


def test_layers_alongs_kernels_give_the_numpy_forms_edges_and_means() -> None:
    from services.path import BONE_BVTV, _level_edges, _mean_between, _selected_sum

    rng = np.random.default_rng(33)
    for _ in range(200):
        m = int(rng.integers(1, 3000))
        x = -1.0 + 0.05 * np.arange(m)
        y = np.repeat(rng.uniform(0, 0.6, m // 7 + 1), 7)[:m] * rng.uniform(0.5, 1.5, m)
        y[rng.random(m) < 0.02] = BONE_BVTV  # ties at the level
        edges = np.flatnonzero(np.diff(np.r_[0, (y >= BONE_BVTV).astype(np.int8), 0]))
        assert np.array_equal(_level_edges(y, BONE_BVTV), edges)
        lo, hi = sorted(rng.uniform(-1.5, x[-1] + 0.5, 2))
        sel = (x >= lo) & (x < hi)
        total, count = _selected_sum(x, y, lo, hi)
        assert count == int(sel.sum())
        if count:
            assert total == np.sum(y[sel])
            assert _mean_between(x, y, lo, hi) == float(y[sel].mean())
            # float32 profiles keep the numpy form: the same value as before
            y32 = y.astype(np.float32)
            assert _mean_between(x, y32, lo, hi) == float(y32[sel].mean())


def test_the_force_kernel_gives_the_numpy_forms_bits() -> None:
    from services.force import Material, _force_kernel, _force_numpy

    rng = np.random.default_rng(44)
    elastic_cases = 0
    for _ in range(100):
        m = int(rng.integers(1, 2000))
        depth = -1.0 + float(rng.choice([0.05, 0.0375, 0.3])) * np.arange(m)
        tip_layer = np.sort(rng.integers(0, 4, m)).astype(np.int8)
        cutting = rng.gamma(1.5, 3.0, m) * (rng.random(m) < 0.9)
        b1 = None if rng.random() < 0.2 else float(rng.uniform(-1, 2))
        b3 = None if rng.random() < 0.3 else float(rng.uniform(2, 6))
        b = Boundaries(B1=b1, B2=None, B3=b3, B4=None)
        mat = Material(E_p1=float(rng.uniform(50, 400)), E_p2=float(rng.uniform(50, 400)))
        h, half, a = float(rng.uniform(0.2, 1.0)), float(rng.uniform(0.5, 1.2)), 0.37
        want = _force_numpy(depth, tip_layer, cutting, b, mat, h, half, a)
        got = _force_kernel(
            depth,
            tip_layer,
            cutting,
            b1 is not None,
            0.0 if b1 is None else b1,
            b3 is not None,
            0.0 if b3 is None else b3,
            mat.E_p1,
            mat.E_p2,
            h,
            math.tan(half),
            a,
        )
        for w, g in zip(want, got, strict=True):
            assert w.dtype == g.dtype
            assert np.array_equal(w, g)
        elastic_cases += bool(want[1].any())
    assert elastic_cases > 50  # most cases have an indentation force to compare


def test_the_key_parameters_kernel_gives_the_numpy_forms_values() -> None:
    from services.force import _key_parameters_numpy, key_parameters

    rng = np.random.default_rng(55)
    seen_none = seen_all = 0
    for _ in range(300):
        m = int(rng.integers(1, 3000))
        tip_layer = np.sort(rng.integers(0, 4, m)).astype(np.int8)
        if rng.random() < 0.3:
            tip_layer[tip_layer == rng.integers(1, 4)] = 0  # a layer the tip never enters
        force_n = rng.gamma(1.5, 3.0, m) * (rng.random(m) < 0.8)
        b = Boundaries(B1=0.5, B2=2.0 if rng.random() < 0.8 else None, B3=5.0, B4=6.5)
        got = key_parameters(np.zeros(m), force_n, tip_layer, b)
        assert got == _key_parameters_numpy(force_n, tip_layer, b)
        seen_none += got.f_s is None or got.f_peak1 is None or got.f_peak2 is None
        seen_all += None not in (got.f_s, got.f_peak1, got.f_peak2)
    assert seen_none > 20
    assert seen_all > 100


def test_the_rows_galloping_search_gives_searchsorteds_index() -> None:
    """``_search_from`` (the rows' first occupied cell, searched forward from the previous
    row's end) is ``numpy.searchsorted``'s left index whenever every key before ``after`` is
    below the key: on sparse and dense sorted keys, keys absent and present, at both ends."""
    from services.path import _search_from

    rng = np.random.default_rng(31)
    for trial in range(400):
        n = int(rng.integers(0, 3000))
        gap = int(rng.choice([1, 2, 50, 10_000]))
        keys = np.unique(rng.integers(0, max(1, n * gap), n)).astype(np.int64)
        for _ in range(20):
            key = int(rng.integers(-5, int(keys[-1]) + 10 if keys.size else 10))
            expected = int(np.searchsorted(keys, key))
            after = int(rng.integers(0, expected + 1))  # any start with keys[:after] < key
            assert _search_from(keys, key, after) == expected, (trial, key, after)
