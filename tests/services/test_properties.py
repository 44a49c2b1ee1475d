"""Core properties: finite forces on any input, a monotone recognizer whose STOP is sticky."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from services.errors import DomainError
from services.force import Material, Thresholds, simulate
from services.geometry import Drill, ScrewPath
from services.path import CloudIndex
from services.recognizer import Recognizer, RecognizerSettings, Sample
from services.scan import PointCloud

coord = st.floats(-20, 20, allow_nan=False, allow_infinity=False)


@st.composite
def clouds(draw):
    n = draw(st.integers(1, 3000))
    seed = draw(st.integers(0, 2**31))
    rng = np.random.default_rng(seed)
    centre = np.array([draw(coord), draw(coord), draw(coord)])
    spread = draw(st.floats(0.01, 10))
    pts = (centre + rng.normal(0, spread, (n, 3))).astype(np.float32)
    weighted = draw(st.booleans())
    w = rng.uniform(0.1, 3, n).astype(np.float32) if weighted else None
    return PointCloud(pts, weights=w, point_volume_mm3=draw(st.floats(1e-5, 1.0)))


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    cloud=clouds(),
    e=st.tuples(coord, coord, coord),
    t=st.tuples(coord, coord, coord),
    diameter=st.floats(0.5, 8),
    angle=st.floats(60, 150),
    step=st.floats(0.02, 1.0),
    rule=st.sampled_from(["point", "tip"]),
)
def test_any_path_and_cloud_give_finite_non_negative_forces(
    cloud, e, t, diameter, angle, step, rule
):
    try:
        path = ScrewPath(e, t)
    except DomainError:
        return  # coincident entry and target are refused, never simulated
    if path.length_mm > 60:
        return
    r = simulate(
        CloudIndex(cloud),
        path,
        drill=Drill(diameter_mm=diameter, vertex_angle_deg=angle),
        material=Material(),
        step_mm=step,
        layer_rule=rule,
    )
    assert np.all(np.isfinite(r.force_n))
    assert np.all(r.force_n >= 0)
    assert np.all(np.isfinite(r.density_per_mm3))
    found = [getattr(r.boundaries, b) for b in r.boundaries.found]
    assert found == sorted(found), "boundaries in depth order"
    total = r.n_removed.sum()
    assert total <= (cloud.weights.sum() if cloud.weights is not None else cloud.n_points) + 1e-3


finite = st.floats(-1e4, 1e4, allow_nan=False)
anything = st.one_of(finite, st.just(math.nan), st.just(math.inf), st.just(-math.inf))


@settings(max_examples=150, deadline=None)
@given(
    steps=st.lists(
        st.tuples(
            st.floats(-0.01, 0.2),  # dt: may go backwards or stand still
            st.one_of(st.none(), st.floats(-5, 20, allow_nan=False)),
            st.lists(anything, min_size=6, max_size=6),
            st.floats(0, 1),  # now and then a stall check
        ),
        max_size=300,
    ),
    stop_at=st.sampled_from([3, 4, 5, None]),
)
def test_recognizer_states_only_advance_and_stop_is_sticky(steps, stop_at):
    rec = Recognizer(
        Thresholds(f_th1=2.0, f_th2=6.0, f_th3=4.0, f_th4=2.0),
        f_peak2_n=8.0,
        plan_end_mm=10.0,
        settings=RecognizerSettings(stop_at=stop_at, debounce_s=0.01, tare_s=0.02),
    )
    t = 0.0
    last_state, stopped = 1, False
    for dt, depth, wrench, stall in steps:
        t += dt
        if stall > 0.9:
            ev = rec.check_stall(t + 0.5)
        else:
            before = rec.to_state()
            try:
                ev = rec.update(Sample(t, depth, tuple(wrench)))  # type: ignore[arg-type]
            except DomainError:
                ev = None
                assert rec.to_state() == before, "a refused sample leaves the state unchanged"
        state = int(rec.state)
        assert last_state <= state <= 5
        assert state - last_state <= 1 or state == last_state, "no state is skipped"
        if stopped:
            assert rec.stopped, "a STOP is never cleared"
        if ev is not None and ev.stop:
            assert ev.reason
        stopped = rec.stopped
        last_state = state


@pytest.mark.parametrize("bad", [math.nan, math.inf])
def test_a_refused_sample_leaves_the_state_untouched(bad):
    rec = Recognizer(
        Thresholds(2.0, 6.0, 4.0, 2.0),
        f_peak2_n=8.0,
        plan_end_mm=10.0,
        settings=RecognizerSettings(),
    )
    for i in range(100):
        rec.update(Sample(i * 0.001, -1.0 + i * 0.0005, (0, 0, 0.1, 0, 0, 0)))
    before = rec.to_state()
    with pytest.raises(DomainError):
        rec.update(Sample(0.2, 0.0, (0, 0, bad, 0, 0, 0)))
    assert rec.to_state() == before
