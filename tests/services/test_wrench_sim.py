"""The wrench simulator (spec section 9): determinism, the schedule, noise, the spindle line,
the bias, the sensor axis, and a simulated stream through the recognizer."""

from __future__ import annotations

import itertools
import math
from collections.abc import Iterator

import numpy as np
import pytest

from services.errors import InvalidParameters
from services.force import KeyParameters, Material, SimulationResult, Thresholds
from services.geometry import Drill, ScrewPath
from services.path import Boundaries
from services.prediction import predict_switch_positions
from services.recognizer import (
    SWITCH_NAMES,
    Recognizer,
    RecognizerSettings,
    Sample,
    tip_schedule,
)
from services.wrench_sim import orthonormal_frame, simulate_wrench

KNOTS_D = [-1.0, 0.0, 0.5, 1.5, 5.0, 5.5, 6.5, 30.0]
KNOTS_F = [0.0, 0.0, 10.0, 3.0, 3.0, 12.0, 0.0, 0.0]
TILTED = (math.sin(math.radians(12)), 0.0, math.cos(math.radians(12)))


def fake_result(
    knots_f: list[float] = KNOTS_F, *, end_mm: float = 8.0, rpm: float = 8000.0
) -> SimulationResult:
    depth = -1.0 + 0.05 * np.arange(int(round((end_mm + 1.0) / 0.05)) + 1)
    z = np.zeros(depth.size)
    return SimulationResult(
        depth_mm=depth,
        force_n=np.interp(depth, KNOTS_D, knots_f),
        cutting_n=z,
        elastic_n=z,
        bvtv=z,
        bvtv_smoothed=z,
        n_removed=np.zeros((depth.size, 3)),
        area_removed_mm2=np.zeros((depth.size, 3)),
        layers=(),
        indentation_mm=z,
        tip_layer=np.zeros(depth.size, dtype=np.int8),
        boundaries=Boundaries(0.0, 1.5, 5.0, 6.5),
        key=KeyParameters(f_peak1=10.0, f_peak2=10.0, f_s=3.0, h_p1=1.5, h_s=3.5, h_p2=1.5),
        thresholds=Thresholds(2.0, 6.0, 4.0, 2.0),
        path=ScrewPath((0.0, 0.0, 0.0), (0.0, 0.0, 12.0)),
        drill=Drill(spindle_rpm=rpm),
        material=Material(),
        step_mm=0.05,
        a=0.5,
        k1=0.5,
        k2=0.3,
        layer_rule="point",
        w_seg_mm=0.3,
        point_volume_mm3=1.0,
    )


def arrays(stream: Iterator[Sample]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    samples = list(stream)
    t = np.array([s.t_s for s in samples])
    d = np.array([np.nan if s.depth_mm is None else s.depth_mm for s in samples])
    w = np.array([s.wrench for s in samples])
    return t, d, w


AIR = [0.0] * len(KNOTS_F)  # a result with no force at all, to look at the sensor's own signal


def test_the_stream_is_deterministic_for_a_seed() -> None:
    res = fake_result(end_mm=2.0)
    a = list(simulate_wrench(res, seed=3))
    b = list(simulate_wrench(res, seed=3))
    c = list(simulate_wrench(res, seed=4))
    assert a == b
    diff = np.abs(np.array([s.wrench for s in a]) - np.array([s.wrench for s in c]))
    assert diff[:, :3].max() > 0.1


def test_the_tip_advances_at_the_feed_speed_across_chunks() -> None:
    res = fake_result(end_mm=4.0)  # 10 000 samples: three chunks of 4096
    stream = simulate_wrench(res, rate_hz=1000.0)
    assert next(stream).t_s == 0.0
    t, d, _ = arrays(simulate_wrench(res, rate_hz=1000.0))
    assert t.size == tip_schedule(-1.0, 4.0, feed_mm_s=0.5, rate_hz=1000.0) == 10001
    np.testing.assert_allclose(np.diff(t), 1e-3, rtol=0, atol=1e-12)
    np.testing.assert_allclose(d, -1.0 + 0.5 * t, rtol=0, atol=1e-12)
    assert d[-1] == pytest.approx(4.0, abs=1e-9)
    t2, d2, _ = arrays(simulate_wrench(res, include_depth=False, start_depth_mm=0.0, t0_s=10.0))
    assert np.isnan(d2).all()
    assert t2[0] == 10.0
    assert t2.size == 8001  # from 0 mm to 4 mm


def test_noise_std_after_removing_the_model() -> None:
    res = fake_result(end_mm=6.0)
    bias = np.array([0.2, -0.1, 1.3])
    t, d, w = arrays(
        simulate_wrench(res, seed=1, vibration_n=0.0, lateral_n=0.0, bias_n=tuple(bias))
    )
    model = np.interp(d, res.depth_mm, res.force_n)
    e1, e2, n = orthonormal_frame((0.0, 0.0, 1.0))
    residual = w[:, :3] - bias - model[:, None] * n
    # 14 001 samples: the std of a std estimate is 0.05 / sqrt(2 N) = 0.0003 N
    for axis in (e1, e2, n):
        r = residual @ axis
        assert r.std() == pytest.approx(0.05, abs=0.0015)
        assert abs(r.mean()) < 0.0015


def test_the_spindle_line_has_the_vibration_amplitude_at_133_hz() -> None:
    res = fake_result(AIR, end_mm=17.0)
    t, _, w = arrays(simulate_wrench(res, seed=2, lateral_n=0.0, bias_n=0.0))
    thrust = w[:9000, 2]  # 9 s: 1200 whole periods of 133.33 Hz, no leakage
    spectrum = np.abs(np.fft.rfft(thrust)) * 2 / thrust.size
    freqs = np.fft.rfftfreq(thrust.size, d=1e-3)
    peak = int(np.argmax(spectrum[1:])) + 1
    assert freqs[peak] == pytest.approx(8000 / 60, abs=0.12)
    assert spectrum[peak] == pytest.approx(0.2, abs=0.005)
    # noise floor: 0.05 N white noise spread over 4500 bins
    assert float(np.median(spectrum[1:])) < 0.002
    # the spindle speed is configurable: 6000 rpm -> 100 Hz
    _, _, w2 = arrays(simulate_wrench(res, seed=2, lateral_n=0.0, bias_n=0.0, spindle_rpm=6000.0))
    spectrum2 = np.abs(np.fft.rfft(w2[:9000, 2])) * 2 / 9000
    assert freqs[int(np.argmax(spectrum2[1:])) + 1] == pytest.approx(100.0, abs=0.12)


def test_the_bias_is_the_mean_in_air_as_vector_or_scalar_along_the_axis() -> None:
    res = fake_result(AIR, end_mm=4.0)
    _, _, w = arrays(simulate_wrench(res, seed=5, bias_n=(0.4, -0.3, 1.3)))
    # the vibration averages out over whole periods, the noise to 0.05 / sqrt(10 001)
    np.testing.assert_allclose(w[:, :3].mean(axis=0), [0.4, -0.3, 1.3], atol=0.004)
    _, _, w2 = arrays(simulate_wrench(res, seed=5, bias_n=1.3, axis_sensor=TILTED))
    np.testing.assert_allclose(w2[:, :3].mean(axis=0), 1.3 * np.array(TILTED), atol=0.004)


def test_the_thrust_lies_along_the_configured_sensor_axis() -> None:
    res = fake_result()

    def quiet(
        axis: tuple[float, float, float], *, lateral_n: float, torque_nm: float
    ) -> Iterator[Sample]:
        return simulate_wrench(
            res,
            noise_n=0.0,
            vibration_n=0.0,
            bias_n=0.0,
            axis_sensor=axis,
            lateral_n=lateral_n,
            torque_nm=torque_nm,
        )

    _, d, w = arrays(quiet((2.0, 0.0, 2.0), lateral_n=0.0, torque_nm=0.0))
    model = np.interp(d, res.depth_mm, res.force_n)
    n = np.array([1.0, 0.0, 1.0]) / math.sqrt(2.0)
    np.testing.assert_allclose(w[:, :3], model[:, None] * n, rtol=0, atol=1e-12)
    np.testing.assert_allclose(w[:, 3:], 0.0, atol=0.0)
    # lateral forces are orthogonal to the axis; the torque about the axis follows the thrust
    _, d, w = arrays(quiet(TILTED, lateral_n=0.3, torque_nm=0.02))
    model = np.interp(d, res.depth_mm, res.force_n)
    np.testing.assert_allclose(w[:, :3] @ np.array(TILTED), model, rtol=0, atol=1e-12)
    lateral = w[:, :3] - model[:, None] * np.array(TILTED)
    np.testing.assert_allclose(np.linalg.norm(lateral, axis=1), 0.3, atol=1e-12)
    axial_torque = w[:, 3:] @ np.array(TILTED)
    np.testing.assert_allclose(axial_torque, 0.02 * model / 12.0, atol=5 * 0.002)
    assert float(np.abs(w[:, 3:]).max()) < 0.03


def test_orthonormal_frame() -> None:
    for axis in [(0.0, 0.0, 1.0), (1.0, 0.0, 0.0), TILTED, (0.3, -2.0, 0.5)]:
        e1, e2, n = orthonormal_frame(axis)
        m = np.stack([e1, e2, n])
        np.testing.assert_allclose(m @ m.T, np.eye(3), atol=1e-12)
        assert float(np.linalg.det(m)) == pytest.approx(1.0)
        np.testing.assert_allclose(n, np.array(axis) / np.linalg.norm(axis), atol=1e-15)


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"rate_hz": 0.0}, "rate_hz"),
        ({"noise_n": -0.1}, "noise_n"),
        ({"vibration_n": math.nan}, "vibration_n"),
        ({"bias_n": (1.0, 2.0)}, "bias_n"),
        ({"bias_n": math.inf}, "bias_n"),
        ({"axis_sensor": (0.0, 0.0, 0.0)}, "zero vector"),
        ({"start_depth_mm": 20.0}, "before the start depth"),
    ],
)
def test_bad_options_are_refused(kwargs: dict[str, object], match: str) -> None:
    with pytest.raises(InvalidParameters, match=match):
        list(itertools.islice(simulate_wrench(fake_result(), **kwargs), 3))  # type: ignore[arg-type]


def test_a_simulated_stream_is_recognized_at_the_predicted_positions() -> None:
    # Defaults: 0.05 N noise, 0.2 N at 133 Hz, 0.3 N lateral runout, bias (0, 0, 1.3) N; the
    # sensor tilted 12 degrees. The recognizer's own error is a few micrometres here.
    res = fake_result(end_mm=8.0)
    settings = RecognizerSettings(axis_sensor=TILTED, stop_at=None)
    predicted = predict_switch_positions(res, settings=settings)
    assert res.thresholds is not None
    r = Recognizer(res.thresholds, f_peak2_n=10.0, plan_end_mm=12.0, settings=settings)
    for sample in simulate_wrench(res, axis_sensor=TILTED, seed=7):
        r.update(sample)
    recognized = r.switch_positions
    for name in SWITCH_NAMES:
        assert recognized[name] == pytest.approx(predicted[name], abs=0.01)
