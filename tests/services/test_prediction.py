"""The array-form prediction against the per-sample recognizer (spec section 6).

The reference is the recognizer fed sample by sample exactly as a live run without noise
would feed it (the prediction before it was written with numpy); the array form must give
the same switch positions, to the bit, on random curves, thresholds and settings and on
simulated phantom paths.
"""

from __future__ import annotations

import dataclasses
import math
import tracemalloc

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from services import force
from services.errors import InvalidParameters
from services.force import KeyParameters, Thresholds, thresholds_from_key
from services.geometry import ScrewPath
from services.path import CloudIndex
from services.phantom import Phantom
from services.prediction import (
    predict_switch_positions,
    switch_positions_of_curve,
    with_predictions,
)
from services.recognizer import (
    SWITCH_NAMES,
    DrillState,
    Recognizer,
    RecognizerSettings,
    Sample,
    tip_schedule,
)


def loop_switch_positions(
    depth_mm: np.ndarray,
    force_n: np.ndarray,
    *,
    thresholds: Thresholds,
    feed_mm_s: float,
    settings: RecognizerSettings,
    rate_hz: float = 1000.0,
) -> dict[str, float | None]:
    """The reference: a Recognizer fed the noise-free samples one by one."""
    settings = dataclasses.replace(settings, stop_at=None, depth_margin_mm=1e9)
    r = Recognizer(thresholds, f_peak2_n=1.0, plan_end_mm=float(depth_mm[-1]), settings=settings)
    d0 = float(depth_mm[0])
    n = tip_schedule(d0, float(depth_mm[-1]), feed_mm_s=feed_mm_s, rate_hz=rate_hz)
    t = np.arange(n) / rate_hz
    depth = d0 + feed_mm_s * t
    f = np.interp(depth, depth_mm, force_n)
    ux, uy, uz = settings.axis_unit
    for ti, di, fi in zip(t.tolist(), depth.tolist(), f.tolist(), strict=True):
        r.update(Sample(ti, di, (fi * ux, fi * uy, fi * uz, 0.0, 0.0, 0.0)))
        if r.state == DrillState.PENETRATED:
            break
    return r.switch_positions


def layered_curve(
    levels: list[float], widths_mm: list[float], step_mm: float, ripple: list[float]
) -> tuple[np.ndarray, np.ndarray]:
    """A piecewise-constant force (air, layers, air) with a ramp at each edge and a ripple."""
    edges = np.cumsum([0.0, *widths_mm])
    depth = np.arange(-1.0, edges[-1] + 1.0 + step_mm / 2, step_mm)
    f = np.zeros_like(depth)
    for lo, hi, level in zip(edges[:-1], edges[1:], levels, strict=True):
        f[(depth >= lo) & (depth < hi)] = level
    f = np.convolve(f, np.ones(5) / 5, mode="same")
    f += np.resize(np.asarray(ripple), f.size) * (f > 0)
    return depth, f


axis_st = st.tuples(
    st.floats(-1, 1, allow_nan=False), st.floats(-1, 1, allow_nan=False), st.floats(0.2, 1)
)
settings_st = st.builds(
    RecognizerSettings,
    debounce_s=st.sampled_from([0.0, 0.001, 0.02, 0.1]) | st.floats(0.0, 0.3),
    tare_s=st.sampled_from([0.0, 0.2]) | st.floats(0.0, 0.5),
    filter_window_s=st.sampled_from([0.0, 0.02]) | st.floats(0.0, 0.08),
    axis_sensor=axis_st,
    stop_at=st.sampled_from([3, 4, 5, None]),
    max_rate_hz=st.sampled_from([20000.0, 1000.0, 300.0]),
)


@settings(max_examples=120, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    levels=st.lists(st.floats(0.0, 30.0), min_size=1, max_size=5),
    widths=st.lists(st.floats(0.05, 3.0), min_size=5, max_size=5),
    ripple=st.lists(st.floats(-2.0, 2.0), min_size=1, max_size=7),
    step_mm=st.sampled_from([0.05, 0.1, 0.013]),
    k1=st.floats(0.01, 0.999),
    k2=st.floats(0.01, 0.999),
    feed=st.sampled_from([0.5, 1.0, 2.5]) | st.floats(0.3, 4.0),
    rate=st.sampled_from([1000.0, 500.0, 2000.0]),
    rec_settings=settings_st,
)
def test_array_form_equals_the_recognizer_on_random_curves(
    levels: list[float],
    widths: list[float],
    ripple: list[float],
    step_mm: float,
    k1: float,
    k2: float,
    feed: float,
    rate: float,
    rec_settings: RecognizerSettings,
) -> None:
    depth, f = layered_curve(levels, widths[: len(levels)], step_mm, ripple)
    peak1 = float(f.max())
    positive = f[f > 0]
    f_s = float(np.median(positive)) if positive.size else 0.0
    key = KeyParameters(peak1, max(levels[-1], 0.1), f_s, None, None, None)
    th = thresholds_from_key(key, k1=k1, k2=k2)
    kw = {"thresholds": th, "feed_mm_s": feed, "settings": rec_settings, "rate_hz": rate}
    assert switch_positions_of_curve(depth, f, **kw) == loop_switch_positions(depth, f, **kw)


@settings(max_examples=80, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    values=st.lists(
        st.sampled_from([0.0, 1.0, 2.0, 0.1, 0.3, 5.0]) | st.floats(-5.0, 40.0),
        min_size=2,
        max_size=40,
    ),
    th=st.lists(
        st.sampled_from([0.1, 1.0, 2.0, 0.3, 5.0]) | st.floats(-1.0, 30.0), min_size=4, max_size=4
    ),  # fmt: skip
    feed=st.floats(0.5, 6.0),
    rec_settings=settings_st,
)
def test_array_form_equals_the_recognizer_on_arbitrary_curves(
    values: list[float], th: list[float], feed: float, rec_settings: RecognizerSettings
) -> None:
    # Round values and thresholds that tie exactly: the filtered thrust must be the same float.
    depth = np.linspace(-0.5, 0.25 * len(values), len(values))
    f = np.asarray(values)
    kw = {"thresholds": Thresholds(*th), "feed_mm_s": feed, "settings": rec_settings}
    assert switch_positions_of_curve(depth, f, **kw) == loop_switch_positions(depth, f, **kw)


def test_a_long_streak_across_chunks_and_a_rising_edge_are_found() -> None:
    # 331 mm at 2 mm/s: 165 k samples; the streaks of the cancellous layer (60-150 mm) and of
    # the air past the bone (from 230 mm) cross the chunk borders at 130 and 261 mm.
    depth = np.array([-1.0, -0.05, 0.0, 60.0, 60.1, 150.0, 150.1, 230.0, 230.1, 330.0])
    f = np.array([0.0, 0.0, 10.0, 10.0, 3.0, 3.0, 8.0, 8.0, 0.0, 0.0])
    th = Thresholds(f_th1=2.0, f_th2=6.0, f_th3=4.0, f_th4=2.0)
    kw = {"thresholds": th, "feed_mm_s": 2.0, "settings": RecognizerSettings(debounce_s=20.0)}
    got = switch_positions_of_curve(depth, f, **kw)
    assert got == loop_switch_positions(depth, f, **kw)
    # streak starts: f >= 2 from 0 mm, f < 6 from 60 mm, f >= 4 from 150 mm, f < 2 from 230 mm
    expected = (0.0, 60.0, 150.0, 230.0)
    for name, depth_mm in zip(SWITCH_NAMES, expected, strict=True):
        assert got[name] == pytest.approx(depth_mm, abs=0.15)


def test_memory_is_bounded_on_a_long_slow_path() -> None:
    # 700 mm at 0.05 mm/s is 14 M samples; the old loop kept a Python list per array (GBs).
    # k1 = 0.999 puts f_th2 just under the peak: the curve never re-arms, so all is scanned.
    depth = np.array([-1.0, 0.0, 699.0])
    f = np.array([0.0, 10.0, 10.0])
    th = Thresholds(f_th1=2.0, f_th2=9.99, f_th3=4.0, f_th4=2.0)
    tracemalloc.start()
    try:
        got = switch_positions_of_curve(depth, f, thresholds=th, feed_mm_s=0.05)
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert got["P_s2"] is not None
    assert got["P_s3"] is None
    assert peak < 50e6


# -- on simulated phantom paths -------------------------------------------------------------


@pytest.mark.parametrize("tilt_deg", [0.0, 10.0, 25.0])
@pytest.mark.parametrize(("k1", "k2"), [(0.5, 0.3), (0.9, 0.999), (0.2, 0.1)])
def test_array_form_equals_the_recognizer_on_phantom_paths(
    default_phantom: Phantom, default_index: CloudIndex, tilt_deg: float, k1: float, k2: float
) -> None:
    ph, index = default_phantom, default_index
    n = np.asarray(ph.truth.normal)
    tilt = math.radians(tilt_deg)
    side = np.cross(n, [1.0, 0.0, 0.0] if abs(n[0]) < 0.9 else [0.0, 1.0, 0.0])
    d = math.cos(tilt) * n + math.sin(tilt) * side / np.linalg.norm(side)
    mid = np.asarray(ph.truth.centre_mm) + 0.5 * ph.spec.total_mm * n
    half = 0.5 * ph.spec.total_mm / math.cos(tilt) + 1.0
    path = ScrewPath(tuple(mid - half * d), tuple(mid + half * d))
    result = force.simulate(index, path, k1=k1, k2=k2)
    assert result.thresholds is not None
    for rec_settings in (RecognizerSettings(), RecognizerSettings(debounce_s=0.02, tare_s=0.0)):
        predicted = predict_switch_positions(result, settings=rec_settings)
        reference = loop_switch_positions(
            result.depth_mm,
            result.force_n,
            thresholds=result.thresholds,
            feed_mm_s=result.drill.feed_mm_s,
            settings=rec_settings,
        )
        assert predicted == reference
    assert with_predictions(result).predicted_switch_mm == predict_switch_positions(result)


def test_bad_curves_are_refused() -> None:
    th = Thresholds(1.0, 2.0, 1.5, 1.0)
    with pytest.raises(InvalidParameters, match="one shape"):
        switch_positions_of_curve(np.zeros(3), np.zeros(4), thresholds=th, feed_mm_s=1.0)
    with pytest.raises(InvalidParameters, match="finite"):
        switch_positions_of_curve(
            np.array([0.0, 1.0]), np.array([0.0, np.nan]), thresholds=th, feed_mm_s=1.0
        )


# -- on the shared clinical CT (skipped without the shared data folder) ---------------------


@pytest.fixture(scope="module")
def ct_index() -> CloudIndex:
    from services.scan import load_scan, volume_to_cloud
    from tests.conftest import shared_data

    return CloudIndex(volume_to_cloud(load_scan(shared_data("bonelab_clinicalCT_lowerleg"))))


@pytest.mark.parametrize(
    ("entry", "direction"),
    [((-150.0, 74.0, -1381.9), (1.0, 0.0, 0.0)), ((-150.0, 62.0, -1381.9), (1.0, 0.3, 0.05))],
)
def test_array_form_equals_the_recognizer_on_the_clinical_ct(
    ct_index: CloudIndex, entry: tuple[float, float, float], direction: tuple[float, float, float]
) -> None:
    # across the left tibia: medio-lateral in the slice, and oblique across slices
    from services.geometry import Drill

    u = np.asarray(direction) / np.linalg.norm(direction)
    length = 50.0 if direction == (1.0, 0.0, 0.0) else 55.0
    path = ScrewPath(entry, tuple(np.asarray(entry) + length * u))
    result = force.simulate(ct_index, path, drill=Drill(diameter_mm=3.0), step_mm=1.0, w_seg_mm=2.0)
    assert result.thresholds is not None
    predicted = predict_switch_positions(result)
    reference = loop_switch_positions(
        result.depth_mm,
        result.force_n,
        thresholds=result.thresholds,
        feed_mm_s=result.drill.feed_mm_s,
        settings=RecognizerSettings(),
    )
    assert predicted == reference
    assert all(v is not None for v in predicted.values()), "both cortices are recognized"
    b = result.boundaries
    # the predicted switches lie near the model's boundaries (0.84 mm pixels, 1 mm steps);
    # P_s5 trails B4 the most (2.2-2.6 mm here): the thrust falls below f_th4 = f_s (about
    # 0.6 N, the canal's) only once the tip cone (h = 0.90 mm) has also left the far surface's
    # partial-volume voxels beyond the half-bone surface B4, on a curve of 1 mm steps
    for name, boundary in zip(SWITCH_NAMES, (b.B1, b.B2, b.B3, b.B4), strict=True):
        assert boundary is not None
        late = 3.0 if name == "P_s5" else 2.0
        assert -0.5 <= predicted[name] - boundary <= late, name
