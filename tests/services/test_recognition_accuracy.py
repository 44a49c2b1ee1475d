"""Recognition accuracy on phantom paths (spec sections 6, 8, 9): the plan's prediction against
live runs of a "true" bone that differs from the plan.

Twenty paths through the default phantom, tilted 0..15 degrees from the plate normal, each drilled
in a bone whose five material parameters are each off by a factor drawn uniformly from
[0.85, 1.15] (model error); the sensor adds 0.05 N noise, 0.2 N at the spindle's 133 Hz, 0.3 N
lateral runout, a (0.4, -0.3, 1.3) N bias, and its axis is tilted 5..20 degrees from the drill's.
The errors split into

- the recognizer's own (noise, vibration, tare, axis, filter): the live run against the
  noise-free run over the *true* curve with the plan's thresholds: <= 0.0075 mm;
- the model error: the noise-free true curve against the plan's curve, both through the
  recognizer: up to ~0.1 mm, largest where the force crosses a threshold slowly (the fall
  through ``f_th2`` at the end of cortex 1);
- for thicknesses, the gap between force switches and density boundaries (spec section 6): the
  noise-free plan's ``P_s5 - P_s4`` is 0.09..0.17 mm longer than ``h_p2`` (``P_s5`` fires when
  the force falls to ``f_s`` while the cone leaves the far cortex).

Measured over eight draws of the 20 runs (seeds 2016, 1..7): worst switch error 0.063..0.117 mm
(over 0.1 mm for 2 of 8: the 0.1 mm target holds for the seed used here, not for every draw),
worst thickness error 0.12..0.18 mm for ``h_p1``/``h_s`` and 0.21..0.27 mm for ``h_p2``,
STOP with ``stop_at=4`` 0.70..0.74 mm past the true B3. Run with ``-s`` to see the figures.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import numpy as np
import pytest

from services import force
from services.geometry import ScrewPath
from services.path import CloudIndex
from services.phantom import Phantom
from services.prediction import accuracy_report, predict_switch_positions
from services.recognizer import (
    SWITCH_NAMES,
    Recognizer,
    RecognizerEvent,
    RecognizerSettings,
)
from services.wrench_sim import orthonormal_frame, simulate_wrench

N_PATHS = 20
BIAS_N = (0.4, -0.3, 1.3)
THICKNESS = (("h_p1", "P_s2", "P_s3"), ("h_s", "P_s3", "P_s4"), ("h_p2", "P_s4", "P_s5"))


@dataclass(frozen=True)
class LiveRun:
    tilt_deg: float
    factors: tuple[float, ...]
    predicted: dict[str, float | None]
    predicted_true: dict[str, float | None]
    recognized: dict[str, float | None]
    report: dict[str, object]
    first_stop: RecognizerEvent
    true_b3_mm: float


def _tilted(n: np.ndarray, tilt_deg: float, rng: np.random.Generator) -> np.ndarray:
    """A unit vector ``tilt_deg`` away from the unit vector ``n``, at a random azimuth."""
    e1, e2, _ = orthonormal_frame(tuple(n.tolist()))
    az = rng.uniform(0.0, 2.0 * math.pi)
    tilt = math.radians(tilt_deg)
    return math.cos(tilt) * n + math.sin(tilt) * (math.cos(az) * e1 + math.sin(az) * e2)


def _path(ph: Phantom, rng: np.random.Generator, tilt_deg: float) -> ScrewPath:
    n = np.asarray(ph.truth.normal)
    e1, e2, _ = orthonormal_frame(tuple(n.tolist()))
    d = _tilted(n, tilt_deg, rng)
    tilt = math.radians(tilt_deg)
    total = ph.spec.total_mm
    mid = np.asarray(ph.truth.centre_mm) + 0.5 * total * n + rng.uniform(-1.0, 1.0, 2) @ [e1, e2]
    half = 0.5 * total / math.cos(tilt) + 1.0
    return ScrewPath(tuple(mid - half * d), tuple(mid + half * d))


def _run_path(ph: Phantom, index: CloudIndex, k: int, rng: np.random.Generator) -> LiveRun:
    tilt_deg = 15.0 * k / (N_PATHS - 1)
    path = _path(ph, rng, tilt_deg)
    plan = force.simulate(index, path)
    factors = tuple(rng.uniform(0.85, 1.15, 5).tolist())
    nominal = np.array(plan.material.as_tuple())
    true = force.simulate(index, path, material=force.Material(*(nominal * factors)))
    axis_t = tuple(_tilted(np.array([0.0, 0.0, 1.0]), rng.uniform(5.0, 20.0), rng).tolist())
    settings = RecognizerSettings(axis_sensor=axis_t, stop_at=4)
    assert plan.thresholds is not None
    assert plan.key.f_peak2 is not None
    predicted = predict_switch_positions(plan, settings=settings)
    predicted_true = predict_switch_positions(
        dataclasses.replace(true, thresholds=plan.thresholds, key=plan.key), settings=settings
    )
    r = Recognizer(
        plan.thresholds, f_peak2_n=plan.key.f_peak2, plan_end_mm=path.length_mm, settings=settings
    )
    first_stop = None
    for sample in simulate_wrench(
        true, seed=k, noise_n=0.05, vibration_n=0.2, bias_n=BIAS_N, axis_sensor=axis_t
    ):
        event = r.update(sample)
        if event.stop and first_stop is None:
            first_stop = event
    assert first_stop is not None
    b3 = ph.truth.boundary_depths(path)["B3"]
    assert b3 is not None
    recognized = r.switch_positions
    return LiveRun(
        tilt_deg=tilt_deg,
        factors=factors,
        predicted=predicted,
        predicted_true=predicted_true,
        recognized=recognized,
        report=accuracy_report(recognized, predicted, plan.key),
        first_stop=first_stop,
        true_b3_mm=b3,
    )


@pytest.fixture(scope="module")
def runs(default_phantom: Phantom, default_index: CloudIndex) -> list[LiveRun]:
    rng = np.random.default_rng(2016)
    out = [_run_path(default_phantom, default_index, k, rng) for k in range(N_PATHS)]
    for run in out:
        for name in SWITCH_NAMES:
            assert run.recognized[name] is not None, (run.tilt_deg, name)
    return out


def _switch_errors(runs: list[LiveRun], ref: str) -> np.ndarray:
    """(paths, 4) recognized minus ``ref`` ("predicted" or "predicted_true") in mm."""
    return np.array([[r.recognized[n] - getattr(r, ref)[n] for n in SWITCH_NAMES] for r in runs])


def _thickness_errors(runs: list[LiveRun], key: str) -> np.ndarray:
    return np.array([[r.report["thickness"][h][key] for h, _, _ in THICKNESS] for r in runs])  # type: ignore[index]


def test_print_the_worst_errors(runs: list[LiveRun]) -> None:
    own = np.abs(_switch_errors(runs, "predicted_true")).max(axis=0)
    total = np.abs(_switch_errors(runs, "predicted")).max(axis=0)
    model = np.abs(
        np.array(
            [[r.predicted_true[n] - r.predicted[n] for n in SWITCH_NAMES] for r in runs]  # type: ignore[operator]
        )
    ).max(axis=0)
    thick = np.abs(_thickness_errors(runs, "error_mm")).max(axis=0)
    plan_thick = np.array(
        [
            [r.report["thickness"][h]["predicted"] - r.report["thickness"][h]["model"]]  # type: ignore[index]
            for r in runs
            for h, _, _ in THICKNESS
        ]
    ).reshape(len(runs), 3)
    into = max(r.first_stop.depth_mm - r.true_b3_mm for r in runs)
    fmt = np.array2string
    print(f"\nworst |recognized - predicted| per P_s2..P_s5 (mm): {fmt(total, precision=3)}")
    print(f"  recognizer's own error (vs noise-free true curve): {fmt(own, precision=4)}")
    print(f"  model error (true vs plan curve, noise-free):     {fmt(model, precision=3)}")
    print(f"worst |recognized thickness - h_p1, h_s, h_p2| (mm): {fmt(thick, precision=3)}")
    print(
        "  noise-free plan thickness - h, min/max (mm):      "
        f"{fmt(plan_thick.min(axis=0), precision=3)} / {fmt(plan_thick.max(axis=0), precision=3)}"
    )
    print(f"worst stop depth past the true B3 with stop_at=4: {into:.3f} mm")
    assert own.max() < total.max() + 1e-12


def test_the_recognizer_itself_adds_micrometres(runs: list[LiveRun]) -> None:
    # Noise, vibration, bias/tare, sensor axis and filter lag: the live run against the
    # noise-free run over the same (true) curve with the same thresholds.
    own = np.abs(_switch_errors(runs, "predicted_true"))
    assert own.max() < 0.02, own.max(axis=0)


def test_every_switch_within_0p1_mm_of_the_prediction(runs: list[LiveRun]) -> None:
    err = np.abs(_switch_errors(runs, "predicted"))
    assert err.max() <= 0.1, err.max(axis=0)


def test_recognized_thicknesses_within_the_papers_0p3_mm_of_the_model(runs: list[LiveRun]) -> None:
    err = np.abs(_thickness_errors(runs, "error_mm"))
    assert err.max() <= 0.3, err.max(axis=0)


def test_recognized_cortex_1_and_cancellous_thicknesses_within_0p2_mm(runs: list[LiveRun]) -> None:
    err = np.abs(_thickness_errors(runs, "error_mm"))[:, :2]
    assert err.max() <= 0.2, err.max(axis=0)


@pytest.mark.xfail(
    strict=True,
    reason=(
        "target 0.2 mm not met for h_p2 (0.21..0.27 mm over 8 draws): the noise-free plan's "
        "P_s5 - P_s4 is already 0.09..0.17 mm longer than h_p2 (force switches lag density "
        "boundaries unequally, spec section 6) and the +-15 % material error adds the rest; "
        "the recognizer's own share is < 0.01 mm"
    ),
)
def test_recognized_cortex_2_thickness_within_0p2_mm(runs: list[LiveRun]) -> None:
    err = np.abs(_thickness_errors(runs, "error_mm"))[:, 2]
    assert err.max() <= 0.2, err.max()


def test_stop_at_4_stops_before_the_tip_is_0p8_mm_into_cortex_2(runs: list[LiveRun]) -> None:
    for r in runs:
        assert r.first_stop.reason == "reached cortical 2 (stop_at=4)"
        assert r.first_stop.depth_mm - r.true_b3_mm < 0.8, (r.tilt_deg, r.first_stop.depth_mm)
