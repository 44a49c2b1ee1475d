"""The five-state recognizer (spec section 8): tables of sample sequences in, states and switch
depths out; stops, validation, serialisation, the filter; predicted switch positions (section 6).

The reference curve is piecewise linear in depth (knots below): air to 0 mm, cortex 1 rising to
10 N at 0.5 mm and falling to the cancellous 3 N at 1.5 mm, cortex 2 rising from 5.0 mm to
12 N at 5.5 mm and back to 0 N at 6.5 mm. With the thresholds (2, 6, 4, 2) N the force crosses

    f_th1 = 2 N rising at 0.1 mm        (P_s2)
    f_th2 = 6 N falling at 0.5 + 4/7    (P_s3)
    f_th3 = 4 N rising at 5 + 1/18      (P_s4)
    f_th4 = 2 N falling at 5.5 + 10/12  (P_s5)

and the 20 ms causal moving average at 0.5 mm/s adds half its window of lag, 9.5 samples of
0.5 um at 1 kHz: 0.00475 mm (plus up to one sample of quantisation).
"""

from __future__ import annotations

import json
import math
import random
import re
from collections.abc import Callable, Iterable, Iterator

import numpy as np
import pytest

from services.errors import InvalidParameters, InvalidSample
from services.force import KeyParameters, Material, SimulationResult, Thresholds
from services.geometry import Drill, ScrewPath
from services.path import Boundaries
from services.prediction import accuracy_report, predict_switch_positions, with_predictions
from services.recognizer import (
    SWITCH_NAMES,
    THRUST_QUANTUM_N,
    DrillState,
    Recognizer,
    RecognizerEvent,
    RecognizerSettings,
    Sample,
    in_tare,
    quantize_thrust,
    tare_bias_n,
    tip_schedule,
)

TH = Thresholds(f_th1=2.0, f_th2=6.0, f_th3=4.0, f_th4=2.0)
F_PEAK2 = 10.0
PLAN_END = 12.0
RATE = 1000.0
FEED = 0.5
LAG_MM = 9.5 / RATE * FEED
STEP_MM = FEED / RATE

KNOTS_D = [-1.0, 0.0, 0.5, 1.5, 5.0, 5.5, 6.5, 30.0]
KNOTS_F = [0.0, 0.0, 10.0, 3.0, 3.0, 12.0, 0.0, 0.0]
NO_CORTEX2_F = [0.0, 0.0, 10.0, 3.0, 3.0, 3.0, 3.0, 3.0]
CROSSING = {"P_s2": 0.1, "P_s3": 0.5 + 4 / 7, "P_s4": 5.0 + 1 / 18, "P_s5": 5.5 + 10 / 12}
EXPECTED = {k: v + LAG_MM for k, v in CROSSING.items()}


def make(stop_at: int | None = None, **kw: object) -> Recognizer:
    return Recognizer(
        TH,
        f_peak2_n=F_PEAK2,
        plan_end_mm=PLAN_END,
        settings=RecognizerSettings(stop_at=stop_at, **kw),  # type: ignore[arg-type]
    )


def curve_samples(
    knots_f: list[float] = KNOTS_F,
    *,
    end_mm: float = 8.0,
    with_depth: bool = True,
    axis: tuple[float, float, float] = (0.0, 0.0, 1.0),
    bias_n: float = 0.0,
    noise_n: float = 0.0,
    seed: int = 0,
    edit: Callable[[int, float], float] | None = None,
) -> Iterator[Sample]:
    """The tip advancing at FEED from -1 mm, force from the knots along ``axis`` (unit)."""
    rng = random.Random(seed)
    n = tip_schedule(-1.0, end_mm, feed_mm_s=FEED, rate_hz=RATE)
    t = np.arange(n) / RATE
    depth = -1.0 + FEED * t
    force = np.interp(depth, KNOTS_D, knots_f)
    ax, ay, az = axis
    for i, (ti, di, fi) in enumerate(zip(t.tolist(), depth.tolist(), force.tolist(), strict=True)):
        f = fi + bias_n + (rng.gauss(0.0, noise_n) if noise_n else 0.0)
        if edit is not None:
            f = edit(i, f)
        yield Sample(ti, di if with_depth else None, (f * ax, f * ay, f * az, 0.01, -0.02, 0.0))


def run(r: Recognizer, samples: Iterable[Sample]) -> list[RecognizerEvent]:
    return [r.update(s) for s in samples]


def positions(event: RecognizerEvent) -> dict[str, float]:
    """The switch positions of an event that has seen them all."""
    out = {k: v for k, v in event.switch_positions.items() if v is not None}
    assert set(out) == set(SWITCH_NAMES), event.switch_positions
    return out


def first(
    events: list[RecognizerEvent], pred: Callable[[RecognizerEvent], bool]
) -> RecognizerEvent:
    return next(e for e in events if pred(e))


# -- states and switch positions --------------------------------------------------------------


def test_clean_curve_walks_through_the_five_states_at_the_expected_depths() -> None:
    events = run(make(), curve_samples())
    last = events[-1]
    assert last.state is DrillState.PENETRATED
    switch = positions(last)
    for name in SWITCH_NAMES:
        # the first sample at or past the crossing: lag + at most one sample step
        assert EXPECTED[name] - 1e-9 <= switch[name] <= EXPECTED[name] + STEP_MM
    # each state is entered one debounce delay (0.1 s = 0.05 mm) after its condition first held
    for state, name in zip((2, 3, 4, 5), SWITCH_NAMES, strict=True):
        entry = next(e for e in events if e.state == state)
        assert entry.depth_mm == pytest.approx(switch[name] + 0.05, abs=STEP_MM)
    states = [int(e.state) for e in events]
    assert states == sorted(states), "states only move forward"
    assert not last.stop


@pytest.mark.parametrize(
    ("high_ms", "low_ms", "cycles"),
    [(50, 50, 4), (90, 30, 3), (99, 30, 3), (30, 30, 6)],
)
def test_force_wobbling_around_f_th1_for_less_than_the_debounce_never_switches(
    high_ms: int, low_ms: int, cycles: int
) -> None:
    # Air for 0.3 s, then `cycles` periods above/below f_th1 (2.5 / 1.5 N), 50 ms low, then a
    # steady 2.5 N from t_hold. Each dip is longer than the 20 ms window, so the filtered
    # force is under f_th1 in every dip and each excursion above lasts less than t_d = 0.1 s.
    period = high_ms + low_ms
    t_hold_ms = 300 + cycles * period + 50

    def raw(i: int) -> float:
        if i < 300:
            return 0.0
        if i < 300 + cycles * period:
            return 2.5 if (i - 300) % period < high_ms else 1.5
        return 1.5 if i < t_hold_ms else 2.5

    r = make()
    events = [
        r.update(Sample(i / RATE, FEED * i / RATE, (0, 0, raw(i), 0, 0, 0))) for i in range(1200)
    ]
    # The longest run of filtered force >= f_th1 during the wobble
    longest = run_len = 0
    for e in events[:t_hold_ms]:
        run_len = run_len + 1 if e.thrust_n >= TH.f_th1 else 0
        longest = max(longest, run_len)
    assert (longest - 1) / RATE < 0.1, "the table row must wobble faster than the debounce"
    assert all(e.state is DrillState.NON_CONTACT for e in events[: t_hold_ms + 100])
    # the steady contact switches, recorded where the filtered force first reached f_th1
    t_cross = first(events[t_hold_ms:], lambda e: e.thrust_n >= TH.f_th1).t_s
    assert t_cross == pytest.approx(t_hold_ms / RATE + 0.0095, abs=0.0011)
    assert events[-1].state is DrillState.CORTICAL_1
    assert events[-1].switch_positions["P_s2"] == pytest.approx(FEED * t_cross, abs=1e-12)


def test_force_above_f_th1_for_longer_than_the_debounce_switches_at_its_start() -> None:
    r = make()
    raw = [0.0] * 300 + [2.5] * 120 + [1.5] * 200
    events = [
        r.update(Sample(i / RATE, FEED * i / RATE, (0, 0, f, 0, 0, 0))) for i, f in enumerate(raw)
    ]
    assert events[-1].state is DrillState.CORTICAL_1
    # from 0 N the 20-sample average of 2.5 N reaches 2 N with the 16th sample: t = 0.315 s
    assert events[-1].switch_positions["P_s2"] == pytest.approx(FEED * 0.315, abs=1e-9)


def test_path_without_second_cortex_stays_cancellous_and_the_depth_stop_fires() -> None:
    events = run(make(stop_at=4), curve_samples(NO_CORTEX2_F, end_mm=13.0))
    last = events[-1]
    assert last.state is DrillState.CANCELLOUS
    assert last.switch_positions["P_s4"] is None
    assert last.switch_positions["P_s5"] is None
    stop = first(events, lambda e: e.stop)
    assert stop.depth_mm == pytest.approx(PLAN_END + 0.5 + STEP_MM, abs=STEP_MM)
    assert stop.reason == "depth 12.50 mm past the planned end 12.00 mm + 0.50 mm margin"
    assert all(e.stop and e.reason == stop.reason for e in events[events.index(stop) :])


STOP_TABLE = [
    # stop_at, name of the switch whose state stops, reason
    (3, "P_s3", "reached cancellous (stop_at=3)"),
    (4, "P_s4", "reached cortical 2 (stop_at=4)"),
    (5, "P_s5", "reached penetrated (stop_at=5)"),
]


@pytest.mark.parametrize(("stop_at", "switch", "reason"), STOP_TABLE)
def test_stop_at_emits_stop_on_entering_the_state_and_on_every_later_sample(
    stop_at: int, switch: str, reason: str
) -> None:
    events = run(make(stop_at=stop_at), curve_samples())
    i = next(k for k, e in enumerate(events) if e.stop)
    assert int(events[i].state) == stop_at
    assert int(events[i - 1].state) == stop_at - 1
    assert events[i].depth_mm == pytest.approx(EXPECTED[switch] + 0.05, abs=2 * STEP_MM)
    assert {e.reason for e in events[i:]} == {reason}
    assert all(e.stop for e in events[i:])
    assert not any(e.stop for e in events[:i])
    # recognition goes on after the stop: every switch is still recorded
    assert events[-1].switch_positions == pytest.approx(EXPECTED, abs=STEP_MM)


def test_stop_at_none_drills_to_the_end_without_stop() -> None:
    events = run(make(stop_at=None), curve_samples(end_mm=PLAN_END + 0.5))
    assert not any(e.stop for e in events)
    assert events[-1].state is DrillState.PENETRATED


SPIKE_TABLE = [
    # raw spike (N) on one sample in cancellous (3 N): filtered over 20 or 21 samples
    (1000.0, True),
    (400.0, False),  # 3 + 397/20 = 22.9 N: under the 30 N ceiling once filtered
]


@pytest.mark.parametrize(("spike_n", "stops"), SPIKE_TABLE)
def test_a_thrust_spike_above_the_ceiling_stops_with_its_reason(
    spike_n: float, stops: bool
) -> None:
    spike_i = 8000  # depth 3.0 mm: cancellous
    samples = curve_samples(edit=lambda i, f: spike_n if i == spike_i else f, end_mm=13.0)
    events = run(make(stop_at=None), samples)
    if not stops:
        assert events[-1].reason.startswith("depth")  # type: ignore[union-attr]
        return
    stop = events[spike_i]
    assert stop.stop
    assert not events[spike_i - 1].stop
    m = re.fullmatch(
        r"thrust (\d+\.\d\d) N above the ceiling 30\.00 N \(3 x f_peak2 10\.00 N\)",
        stop.reason or "",
    )
    assert m is not None, stop.reason
    assert float(m.group(1)) == pytest.approx(3.0 + (spike_n - 3.0) / 20.5, abs=1.3)
    # STOP is never cleared: the force is back to normal, the depth stop later does not
    # replace the first reason, the states still advance (the spike was not held for t_d)
    assert all(e.stop and e.reason == stop.reason for e in events[spike_i:])
    assert events[spike_i + 100].state is DrillState.CANCELLOUS
    assert events[-1].switch_positions == pytest.approx(EXPECTED, abs=STEP_MM)


STALL_TABLE = [
    # stop after the last sample at depth (mm), state then, whether a stall stops
    (-0.5, DrillState.NON_CONTACT, False),  # air: not drilling
    (0.3, DrillState.CORTICAL_1, True),
    (3.0, DrillState.CANCELLOUS, True),
    (5.4, DrillState.CORTICAL_2, True),
    (7.5, DrillState.PENETRATED, False),  # through the bone
]


@pytest.mark.parametrize(("end_mm", "state", "stalls"), STALL_TABLE)
def test_a_gap_in_the_stream_stops_via_check_stall_while_drilling(
    end_mm: float, state: DrillState, stalls: bool
) -> None:
    r = make(stop_at=None)
    assert r.check_stall(100.0) is None  # no sample yet
    events = run(r, curve_samples(end_mm=end_mm))
    t_last = events[-1].t_s
    assert events[-1].state is state
    assert r.check_stall(t_last + 0.05) is None
    ev = r.check_stall(t_last + 0.1 + 1e-9)
    if not stalls:
        assert ev is None
        assert not r.stopped
        return
    assert ev is not None
    assert ev.stop
    assert ev.state is state
    assert ev.t_s == pytest.approx(t_last + 0.1)
    assert ev.depth_mm == events[-1].depth_mm
    assert ev.reason == f"stream stalled: no sample for 0.100 s (timeout 0.100 s) in {state.label}"
    assert r.check_stall(t_last + 1.0) is None  # announced once
    # the stream resumes: STOP stays, with the stall as its reason
    later = r.update(Sample(t_last + 0.2, events[-1].depth_mm, (0, 0, 3.0, 0, 0, 0)))
    assert later.stop
    assert later.reason == ev.reason


def test_integrated_depth_when_samples_carry_none() -> None:
    given = run(make(), curve_samples())
    integrated = run(make(), curve_samples(with_depth=False))
    np.testing.assert_allclose(
        [e.depth_mm for e in integrated], [e.depth_mm for e in given], rtol=0, atol=1e-9
    )
    assert integrated[-1].switch_positions == pytest.approx(given[-1].switch_positions, abs=1e-9)


Z6 = (0.0, 0.0, 0.0, 0.0, 0.0, 0.0)


def test_integration_continues_from_the_last_given_depth() -> None:
    r = make(feed_mm_s=2.0, start_depth_mm=5.0)
    assert r.update(Sample(0.0, None, Z6)).depth_mm == 5.0
    assert r.update(Sample(0.5, None, Z6)).depth_mm == 6.0
    assert r.update(Sample(1.0, 1.25, Z6)).depth_mm == 1.25
    assert r.update(Sample(1.25, None, Z6)).depth_mm == pytest.approx(1.75)


def test_thrust_is_the_wrench_along_the_sensor_axis_minus_the_tare() -> None:
    axis = (1.0, 1.0, 0.0)  # unnormalised on purpose
    unit = (1 / math.sqrt(2), 1 / math.sqrt(2), 0.0)
    ref = run(make(), curve_samples())
    tilted = run(make(axis_sensor=axis), curve_samples(axis=unit, bias_n=1.3))
    assert tilted[-1].switch_positions == pytest.approx(ref[-1].switch_positions, abs=1e-9)
    # before contact the tared thrust is 0 to rounding, even with the 1.3 N bias
    assert max(abs(e.thrust_n) for e in tilted[250:1800]) < 1e-12


def test_the_tare_averages_the_first_tare_s_and_no_transition_before_it_completes() -> None:
    # In contact from the start: 5 N for 0.1 s, then 10 N. The tare (mean of t < 0.2 s) is
    # 7.5 N, so the tared force is 2.5 N >= f_th1 from t = 0.1 s; the condition only starts to
    # count at t = 0.2 s, when the tare is complete: P_s2 is the depth there (-1 + 0.5 * 0.2).
    r = make()
    raw = [5.0] * 100 + [10.0] * 400
    events = [r.update(Sample(i / RATE, None, (0, 0, f, 0, 0, 0))) for i, f in enumerate(raw)]
    assert [e.tared for e in events[:200]] == [False] * 200
    assert all(e.tared for e in events[200:])
    assert r.bias_n == pytest.approx(7.5, abs=1e-12)
    assert all(e.state is DrillState.NON_CONTACT for e in events[:300])
    assert events[300].state is DrillState.CORTICAL_1
    assert events[-1].switch_positions["P_s2"] == pytest.approx(-0.9, abs=1e-9)
    assert events[-1].thrust_n == pytest.approx(2.5, abs=1e-12)


# One tare rule for the recognizer, the CSV reader and the ROS bridge: a 10 N step in air at
# t_step, sampled at 1 kHz from t0, tare 0.2 s. Columns: t0 (s), step offset (s), tare
# samples, bias (N). The sample at t0 + 0.2 s ends the tare, also when t0 + 0.2 - t0 rounds
# below 0.2 (t0 = 0.1: 0.3 - 0.1 = 0.19999999999999998).
TARE_TABLE = [
    (0.0, 0.200, 200, 0.0),
    (0.1, 0.200, 200, 0.0),
    (0.7, 0.200, 200, 0.0),
    (0.0, 0.199, 200, 10.0 / 200),
    (0.1, 0.150, 200, 10.0 * 50 / 200),
    (0.0, 0.000, 200, 10.0),
]


@pytest.mark.parametrize(("t0", "step_s", "n_tare", "bias_n"), TARE_TABLE)
def test_one_tare_rule_for_recognizer_csv_reader_and_ros_bridge(
    t0: float, step_s: float, n_tare: int, bias_n: float
) -> None:
    from app.bridges.ros import WrenchRecording, thrust_curve
    from services.identify import read_force_csv

    i = np.arange(400)
    t = t0 + i / RATE
    f = np.where(i >= round(step_s * RATE), 10.0, 0.0)
    assert np.count_nonzero(in_tare(t, t[0], 0.2)) == n_tare
    assert tare_bias_n(t, f, 0.2) == pytest.approx(bias_n, abs=1e-12)
    # the recognizer: its bias once the tare is complete
    r = make(tare_s=0.2)
    events = run(
        r, [Sample(float(ti), 0.0, (0, 0, float(fi), 0, 0, 0)) for ti, fi in zip(t, f, strict=True)]
    )
    assert [e.tared for e in events].index(True) == n_tare
    assert r.bias_n == pytest.approx(bias_n, abs=THRUST_QUANTUM_N)
    # the CSV reader and the ROS bridge remove the same bias
    wrench = np.zeros((t.size, 6))
    wrench[:, 2] = f
    text = "t_s,depth_mm,fx,fy,fz,tx,ty,tz\n" + "\n".join(
        ",".join(repr(float(v)) for v in (ti, 0.0, *w)) for ti, w in zip(t, wrench, strict=True)
    )
    _, thrust_csv = read_force_csv(text, tare_s=0.2)
    np.testing.assert_allclose(thrust_csv, f - bias_n, atol=1e-12)
    rec = WrenchRecording(t - t0, wrench, None, t0, None, "")
    _, thrust_ros = thrust_curve(
        rec, axis_sensor=(0, 0, 1), feed_mm_s=FEED, start_depth_mm=0.0, tare_s=0.2
    )
    np.testing.assert_allclose(thrust_ros, f - bias_n, atol=1e-12)


def test_tare_of_zero_length_means_no_bias() -> None:
    r = make(tare_s=0.0)
    e = r.update(Sample(0.0, None, (0, 0, 1.3, 0, 0, 0)))
    assert e.tared
    assert e.thrust_n == pytest.approx(1.3, abs=THRUST_QUANTUM_N)  # sums in quanta of 1e-9 N
    assert r.bias_n == 0.0


# -- sample validation ------------------------------------------------------------------------

nan, inf = math.nan, math.inf
BAD_SAMPLES = [
    (Sample(1.0, 0.0, (nan, 0, 0, 0, 0, 0)), "fx"),
    (Sample(1.0, 0.0, (0, 0, 0, 0, 0, inf)), "tz"),
    (Sample(nan, 0.0, (0, 0, 1, 0, 0, 0)), "t_s"),
    (Sample(1.0, -inf, (0, 0, 1, 0, 0, 0)), "depth_mm"),
    (Sample(1.0, 0.0, (0, 0, 1, 0, 0)), "six numbers"),  # type: ignore[arg-type]
    (Sample(1.0, 0.0, (0, 0, 1, 0, 0, 0, 0)), "six numbers"),  # type: ignore[arg-type]
    (Sample(1.0, 0.0, (0, 0, "1", 0, 0, 0)), "numbers"),  # type: ignore[arg-type]
    (Sample(1.0, 0.0, (0, 0, None, 0, 0, 0)), "numbers"),  # type: ignore[arg-type]
    (Sample(0.5, 0.0, (0, 0, 1, 0, 0, 0)), "not after"),  # = previous
    (Sample(0.25, 0.0, (0, 0, 1, 0, 0, 0)), "not after"),  # backwards
]


@pytest.mark.parametrize(("bad", "names"), BAD_SAMPLES)
def test_bad_samples_are_refused_without_changing_the_state(bad: Sample, names: str) -> None:
    good = list(curve_samples(end_mm=1.2))  # well into cortex 1, t up to 4.4 s
    ref = run(make(), good)
    r = make()
    events = run(r, good[:501])  # last t = 0.5 s
    before = r.to_state()
    with pytest.raises(InvalidSample, match=names):
        r.update(bad)
    assert r.to_state() == before
    events += run(r, good[501:])
    assert events == ref


def test_sample_from_dict_parses_the_live_message_and_names_bad_fields() -> None:
    s = Sample.from_dict({"t": 1, "depth_mm": 2.5, "wrench": [0, 0, 3, 0, 0, 0]})
    assert s == Sample(1.0, 2.5, (0.0, 0.0, 3.0, 0.0, 0.0, 0.0))
    assert Sample.from_dict({"t": 1.0, "wrench": [0] * 6}).depth_mm is None
    table: list[tuple[dict[str, object], str]] = [
        ({"wrench": [0] * 6}, "'t'"),
        ({"t": 1.0}, "'wrench'"),
        ({"t": "x", "wrench": [0] * 6}, "t must be a number"),
        ({"t": 1.0, "wrench": [0] * 5}, "six numbers"),
        ({"t": 1.0, "wrench": [0, 0, math.nan, 0, 0, 0]}, r"wrench\[2\] must be finite"),
        ({"t": 1.0, "depth_mm": True, "wrench": [0] * 6}, "depth_mm must be a number"),
    ]
    for msg, match in table:
        with pytest.raises(InvalidSample, match=match):
            Sample.from_dict(msg)
    # the all-float message (the common case) takes a fast path with the same outcome
    floats: dict[str, object] = {
        "t": 1.0,
        "depth_mm": None,
        "wrench": [0.0, 0.0, 3.0, 0.0, 0.0, 0.0],
    }
    assert Sample.from_dict(floats) == Sample(1.0, None, (0.0, 0.0, 3.0, 0.0, 0.0, 0.0))
    with pytest.raises(InvalidSample, match=r"wrench\[5\] must be finite"):
        Sample.from_dict({"t": 1.0, "wrench": [0.0, 0.0, 3.0, 0.0, 0.0, math.inf]})
    with pytest.raises(InvalidSample, match="t must be finite"):
        Sample.from_dict({"t": math.nan, "wrench": [0.0] * 6})


# -- serialisation ----------------------------------------------------------------------------


def test_a_run_split_at_50_points_and_resumed_from_json_gives_the_same_events() -> None:
    samples = list(curve_samples(noise_n=0.3, bias_n=1.3, seed=4, end_mm=PLAN_END + 1.0))
    ref = run(make(stop_at=4), samples)
    assert ref[-1].state is DrillState.PENETRATED
    assert ref[-1].stop
    rng = np.random.default_rng(1)
    p_s2_index = next(i for i, e in enumerate(ref) if e.state == 2) - 40  # inside a debounce
    splits = sorted(
        {1, 2, 100, 199, 200, 201, p_s2_index, len(samples) - 1}
        | set(rng.integers(1, len(samples), 42).tolist())
    )
    assert len(splits) == 50
    r = make(stop_at=4)
    events: list[RecognizerEvent] = []
    start = 0
    for k in [*splits, len(samples)]:
        events += run(r, samples[start:k])
        text = json.dumps(r.to_state(), allow_nan=False)
        r = Recognizer.from_state(json.loads(text))
        start = k
    assert events == ref
    assert r.to_state() == make_finished_state(samples)


def make_finished_state(samples: list[Sample]) -> dict[str, object]:
    r = make(stop_at=4)
    run(r, samples)
    return r.to_state()


def test_from_state_restores_settings_and_thresholds_and_refuses_garbage() -> None:
    r = Recognizer(
        Thresholds(1.5, 5.0, 3.5, 1.25),
        f_peak2_n=7.0,
        plan_end_mm=9.0,
        settings=RecognizerSettings(debounce_s=0.05, axis_sensor=(0.1, 0.2, 0.9), stop_at=None),
    )
    back = Recognizer.from_state(json.loads(json.dumps(r.to_state())))
    assert back.settings == r.settings
    assert back.thresholds == r.thresholds
    assert back.to_state() == r.to_state()
    bad = r.to_state()
    del bad["armed"]
    with pytest.raises(InvalidParameters, match="malformed"):
        Recognizer.from_state(bad)
    with pytest.raises(InvalidParameters, match="version"):
        Recognizer.from_state({**r.to_state(), "version": 99})
    with pytest.raises(InvalidParameters, match="state 7"):
        Recognizer.from_state({**r.to_state(), "state": 7})


# A state written by the version-1 recognizer (float sums), 2600 samples into
# curve_samples(noise_n=0.05, bias_n=1.3, seed=3), in state 2; that recognizer went on to
# P_s2..P_s5 = 0.105, 1.0795, 5.061, 6.338 mm.
STATE_V1 = json.loads(
    '{"version":1,"settings":{"debounce_s":0.1,"tare_s":0.2,"filter_window_s":0.02,"axis_sensor":'
    '[0.0,0.0,1.0],"stop_at":4,"depth_margin_mm":0.5,"ceiling_factor":3.0,"stall_timeout_s":0.1,"'
    'feed_mm_s":0.5,"start_depth_mm":-1.0,"max_rate_hz":20000.0},"thresholds":{"f_th1":2.0,"f_th2'
    '":6.0,"f_th3":4.0,"f_th4":2.0},"f_peak2_n":10.0,"plan_end_mm":12.0,"state":2,"t_first":0.0,"'
    't_last":2.599,"depth_last":0.2995000000000001,"tare_sum":258.5771606856944,"tare_n":200,"tar'
    'e_done":true,"bias":1.292885803428472,"filter_t":[2.58,2.581,2.582,2.583,2.584,2.585,2.586,2'
    '.587,2.588,2.589,2.59,2.591,2.592,2.593,2.594,2.595,2.596,2.597,2.598,2.599],"filter_raw":[7'
    ".19329043974787,7.056147076901669,7.114849148477188,7.188795221024906,7.1615342694942905,7.1"
    "47126494581399,7.188582010655803,7.183609347864031,7.174849370141194,7.145962378777768,7.175"
    "33254965401,7.119600308715865,7.225115834323309,7.216682761504839,7.2062657626606175,7.16714"
    '5297321538,7.230758854316523,7.174494792997683,7.308451485453382,7.227176337679415],"filter_'
    'sum":143.6057697422932,"resum_countdown":1496,"armed":false,"cand_t":null,"cand_depth":0.104'
    '99999999999998,"switch_positions":{"P_s2":0.10499999999999998,"P_s3":null,"P_s4":null,"P_s5"'
    ':null},"stop":false,"reason":null,"f_last":5.887402683686188,"raw_last":5.934290534250943}'
)


def test_a_version_1_state_is_resumed_where_it_stopped() -> None:
    samples = list(curve_samples(noise_n=0.05, bias_n=1.3, seed=3))
    r = Recognizer.from_state(STATE_V1)
    assert r.state == DrillState.CORTICAL_1
    assert r.bias_n == STATE_V1["bias"]
    events = run(r, samples[2600:])
    expected = {"P_s2": 0.10499999999999998, "P_s3": 1.0795, "P_s4": 5.061, "P_s5": 6.338}
    assert r.switch_positions == pytest.approx(expected, abs=1e-12)
    # the filtered thrust continues from the old float window within the quantum
    fresh = make(stop_at=4)
    ref = run(fresh, samples)[2600:]
    assert max(abs(a.thrust_n - b.thrust_n) for a, b in zip(events, ref, strict=True)) < 1e-8
    assert r.to_state()["version"] == 2


# -- the filter -------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("rate_hz", "max_rate_hz", "n_window"),
    [(1024.0, 20000.0, 16), (2048.0, 20000.0, 32), (1024.0, 512.0, 9)],
)
def test_moving_average_spans_the_time_window_or_the_ring_buffer(
    rate_hz: float, max_rate_hz: float, n_window: int
) -> None:
    # Times are exact binary fractions, so (t - 1/64 s, t] holds exactly 16 samples at 1024 Hz
    # and 32 at 2048 Hz; a ring buffer sized for 512 Hz holds ceil(512/64) + 1 = 9.
    r = make(filter_window_s=1 / 64, max_rate_hz=max_rate_hz, tare_s=0.0)
    step_i = 1000
    events = [
        r.update(Sample(i / rate_hz, 0.0, (0, 0, 0.0 if i < step_i else 10.0, 0, 0, 0)))
        for i in range(step_i + 2 * n_window)
    ]
    response = [e.thrust_n for e in events[step_i : step_i + n_window + 2]]
    expected = [10.0 * min(k + 1, n_window) / n_window for k in range(n_window + 2)]
    np.testing.assert_allclose(response, expected, rtol=0, atol=1e-12)
    assert events[step_i].raw_thrust_n == 10.0


def test_moving_average_does_not_drift_over_a_long_run() -> None:
    # 5000 huge random values then 5000 x 0.3: a plain float running sum keeps ~1e-7 N of
    # rounding from the huge values; the integer sums give the quantized 0.3 exactly.
    rng = np.random.default_rng(2)
    r = make(tare_s=0.0)
    raw = [*(rng.uniform(0, 1e9, 5000).tolist()), *([0.3] * 5000)]
    for i, f in enumerate(raw):
        e = r.update(Sample(i / RATE, 0.0, (0, 0, f, 0, 0, 0)))
    assert e.thrust_n == quantize_thrust(0.3) * THRUST_QUANTUM_N
    assert abs(e.thrust_n - 0.3) <= THRUST_QUANTUM_N / 2


def test_no_filter_when_the_window_is_zero() -> None:
    r = make(filter_window_s=0.0, tare_s=0.0)
    for i, f in enumerate([0.0, 4.0, 1.0, 7.0]):
        assert r.update(Sample(float(i), 0.0, (0, 0, f, 0, 0, 0))).thrust_n == f


# -- settings, messages -----------------------------------------------------------------------


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"debounce_s": -0.1}, "debounce_s"),
        ({"tare_s": math.nan}, "tare_s"),
        ({"filter_window_s": math.inf}, "filter_window_s"),
        ({"axis_sensor": (0.0, 0.0, 0.0)}, "zero vector"),
        ({"axis_sensor": (0.0, math.nan, 1.0)}, r"axis_sensor\[1\]"),
        ({"axis_sensor": (0.0, 1.0)}, "three numbers"),
        ({"stop_at": 2}, "stop_at"),
        ({"stop_at": True}, "stop_at"),
        ({"depth_margin_mm": -1.0}, "depth_margin_mm"),
        ({"ceiling_factor": 0.0}, "ceiling_factor"),
        ({"stall_timeout_s": 0.0}, "stall_timeout_s"),
        ({"feed_mm_s": -0.5}, "feed_mm_s"),
        ({"start_depth_mm": math.nan}, "start_depth_mm"),
        ({"max_rate_hz": 0.0}, "max_rate_hz"),
        ({"max_rate_hz": 1e9}, "filter slots"),
    ],
)
def test_settings_are_validated(kwargs: dict[str, object], match: str) -> None:
    with pytest.raises(InvalidParameters, match=match):
        RecognizerSettings(**kwargs)  # type: ignore[arg-type]


def test_recognizer_arguments_are_validated() -> None:
    with pytest.raises(InvalidParameters, match="f_th3"):
        Recognizer(Thresholds(1, 2, math.nan, 1), f_peak2_n=5.0, plan_end_mm=10.0)
    with pytest.raises(InvalidParameters, match="f_peak2_n"):
        Recognizer(TH, f_peak2_n=0.0, plan_end_mm=10.0)
    with pytest.raises(InvalidParameters, match="plan_end_mm"):
        Recognizer(TH, f_peak2_n=5.0, plan_end_mm=math.inf)
    with pytest.raises(InvalidParameters, match="t_now_s"):
        make().check_stall(math.nan)


def test_event_to_dict_is_the_server_message() -> None:
    events = run(make(), curve_samples(end_mm=2.0))
    msg = events[-1].to_dict()
    assert set(msg) == {
        "t",
        "state",
        "state_name",
        "thrust_N",
        "switch_positions",
        "stop",
        "reason",
        "depth_mm",
    }
    assert msg["state"] == 3
    assert msg["state_name"] == "cancellous"
    assert msg["thrust_N"] == pytest.approx(3.0, abs=1e-9)
    assert msg["switch_positions"]["P_s4"] is None
    assert msg["switch_positions"]["P_s2"] == pytest.approx(EXPECTED["P_s2"], abs=STEP_MM)
    assert json.loads(json.dumps(msg)) == msg
    assert [s.label for s in DrillState] == [
        "non-contact",
        "cortical 1",
        "cancellous",
        "cortical 2",
        "penetrated",
    ]


# -- predicted switch positions, accuracy report ----------------------------------------------


def fake_result(
    knots_f: list[float] = KNOTS_F, *, thresholds: Thresholds | None = TH, end_mm: float = 8.0
) -> SimulationResult:
    step = 0.05
    depth = -1.0 + step * np.arange(int(round((end_mm + 1.0) / step)) + 1)
    force = np.interp(depth, KNOTS_D, knots_f)
    z = np.zeros(depth.size)
    return SimulationResult(
        depth_mm=depth,
        force_n=force,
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
        key=KeyParameters(f_peak1=10.0, f_peak2=F_PEAK2, f_s=3.0, h_p1=1.5, h_s=3.5, h_p2=1.5),
        thresholds=thresholds,
        path=ScrewPath((0.0, 0.0, 0.0), (0.0, 0.0, PLAN_END)),
        drill=Drill(feed_mm_s=FEED),
        material=Material(),
        step_mm=step,
        a=0.5,
        k1=0.5,
        k2=0.3,
        layer_rule="point",
        w_seg_mm=0.3,
        point_volume_mm3=1.0,
    )


def test_predicted_switch_positions_of_the_clean_curve() -> None:
    predicted = predict_switch_positions(fake_result(), settings=RecognizerSettings(stop_at=3))
    assert set(predicted) == set(SWITCH_NAMES)
    for name in SWITCH_NAMES:
        assert EXPECTED[name] - 1e-9 <= predicted[name] <= EXPECTED[name] + STEP_MM  # type: ignore[operator]
    # twice the rate: 40 samples in the window, lag 19.5 samples of 0.25 um, half the quantisation
    fine = predict_switch_positions(fake_result(), rate_hz=2000.0)
    lag_2k = 19.5 / 2000.0 * FEED
    for name in SWITCH_NAMES:
        assert 0 <= fine[name] - (CROSSING[name] + lag_2k) <= STEP_MM / 2 + 1e-9  # type: ignore[operator]


def test_prediction_of_a_path_without_cortex_2_and_without_thresholds() -> None:
    predicted = predict_switch_positions(fake_result(NO_CORTEX2_F, end_mm=14.0))
    assert predicted["P_s3"] == pytest.approx(EXPECTED["P_s3"], abs=STEP_MM)
    assert predicted["P_s4"] is None
    assert predicted["P_s5"] is None
    assert predict_switch_positions(fake_result(thresholds=None)) == dict.fromkeys(SWITCH_NAMES)
    filled = with_predictions(fake_result())
    assert filled.predicted_switch_mm == predict_switch_positions(fake_result())


def test_accuracy_report_numbers_and_missing_values() -> None:
    key = KeyParameters(f_peak1=10.0, f_peak2=10.0, f_s=3.0, h_p1=1.5, h_s=3.5, h_p2=1.5)
    recognized = {"P_s2": 0.12, "P_s3": 1.70, "P_s4": 5.10, "P_s5": None}
    predicted = {"P_s2": 0.10, "P_s3": 1.75, "P_s4": 5.00, "P_s5": 6.50}
    rep = accuracy_report(recognized, predicted, key)
    assert rep["switch"]["P_s2"]["error_mm"] == pytest.approx(0.02)
    assert rep["switch"]["P_s3"]["error_mm"] == pytest.approx(-0.05)
    assert rep["switch"]["P_s5"] == {"recognized": None, "predicted": 6.5, "error_mm": None}
    assert rep["thickness"]["h_p1"]["recognized"] == pytest.approx(1.58)
    assert rep["thickness"]["h_p1"]["error_mm"] == pytest.approx(0.08)
    assert rep["thickness"]["h_s"]["error_mm"] == pytest.approx(-0.1)
    assert rep["thickness"]["h_s"]["error_vs_predicted_mm"] == pytest.approx(0.15)
    assert rep["thickness"]["h_p2"]["error_mm"] is None
    assert rep["max_abs_switch_error_mm"] == pytest.approx(0.1)
    assert rep["max_abs_thickness_error_mm"] == pytest.approx(0.1)
    empty = accuracy_report(dict.fromkeys(SWITCH_NAMES), None, KeyParameters(*[None] * 6))
    assert empty["max_abs_switch_error_mm"] is None
    assert empty["max_abs_thickness_error_mm"] is None
