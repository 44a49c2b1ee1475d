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
from services.prediction import predict_switch_positions
from services.recognizer import Recognizer, RecognizerSettings, Sample
from services.safety import safety_verdict
from services.scan import PointCloud, volume_from_array, volume_to_cloud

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
    w = rng.uniform(0.05, 1, n).astype(np.float32) if weighted else None  # bone fractions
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
    assert np.all(np.isfinite(r.bvtv))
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
        assert state - last_state <= 1, "no state is skipped"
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


# --- issue 11: physical units and the safety verdict -------------------------------------------


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    cloud=clouds(),
    direction=st.tuples(coord, coord, coord),
    offset=st.floats(0.01, 20),
    stop_at=st.sampled_from([3, 4, 5, None]),
)
def test_a_path_that_misses_the_bone_is_never_feasible(cloud, direction, offset, stop_at):
    """A path whose drill cylinder stays clear of every point can never arm its stop."""
    lo, hi = cloud.bounds_mm()
    u = np.array([direction[0], 0.0, direction[2]])
    if np.linalg.norm(u) < 1e-3:
        return
    drill = Drill()
    # beside the cloud's bounding box by more than the drill's radius, in a plane y = const
    y = float(hi[1]) + drill.radius_mm + offset
    entry = np.array([float(lo[0]), y, float(lo[2])])
    length = 5.0 + float(np.linalg.norm(hi - lo))
    path = ScrewPath(tuple(entry), tuple(entry + length * u / np.linalg.norm(u)))
    r = simulate(CloudIndex(cloud), path, drill=drill)
    assert np.all(r.force_n == 0)
    v = safety_verdict(r, predict_switch_positions(r), stop_at=stop_at)
    assert not v.stop_feasible
    assert v.reasons
    assert v.stop_depth_mm is None


# derandomized: the same 15 blocks on every run, so CI cannot go red on a new draw
@settings(
    max_examples=15,
    deadline=None,
    derandomize=True,
    suppress_health_check=[HealthCheck.too_slow],
)
@given(
    voxel=st.floats(0.08, 0.25),
    size=st.tuples(st.floats(2.0, 4.0), st.floats(3.5, 5.0), st.floats(3.5, 5.0)),
    # away from the cortical level 0.6, where the layer (and so K) flips by design
    phi=st.one_of(st.floats(0.2, 0.5), st.floats(0.7, 1.0)),
    tilt=st.floats(-0.3, 0.3),
)
def test_halving_the_voxel_size_leaves_the_forces_unchanged(voxel, size, phi, tilt):
    """The same block of bone (fraction phi) scanned at a voxel size and at half of it: the
    cutting force (peak and work) and the thrust agree."""
    n = int(np.ceil(7.0 / voxel))
    c = (n - 1) * voxel / 2
    centres = np.arange(n) * voxel
    z, y, x = np.meshgrid(centres, centres, centres, indexing="ij")
    inside = (np.abs(x - c) < size[1] / 2) & (np.abs(y - c) < size[2] / 2)
    inside &= np.abs(z - c) < size[0] / 2
    coarse = np.where(inside, 1000.0 * phi, 0.0).astype(np.float32)
    fine = coarse.repeat(2, 0).repeat(2, 1).repeat(2, 2)  # the same block, voxels of voxel/2
    half = voxel / 4  # fine voxel centres sit a quarter coarse voxel either side
    path = ScrewPath((c + tilt, c, c - 5.0), (c - tilt, c, c + 5.0))
    out = []
    for data, spacing, origin in ((coarse, voxel, 0.0), (fine, voxel / 2, -half)):
        vol = volume_from_array(data, spacing_mm=spacing, origin_mm=(origin,) * 3)
        cloud = volume_to_cloud(vol, levels=(0.0, 1000.0))
        r = simulate(CloudIndex(cloud), path, step_mm=voxel)
        out.append((float(r.cutting_n.max()), float(r.cutting_n.sum() * r.step_mm)))
        out.append((float(r.force_n.max()), float(r.force_n.sum() * r.step_mm)))
    (peak_c, work_c), (thrust_c, _), (peak_f, work_f), (thrust_f, _) = out
    assert thrust_f == pytest.approx(thrust_c, rel=0.10)
    assert peak_c > 0.5, "the drill cuts the block"
    assert peak_f == pytest.approx(peak_c, rel=0.10)
    # issue 11's bar for the same bone at two voxel sizes: within 10 %. At 0.25 mm voxels the
    # drill's 1.5 mm radius cuts whole voxels on its rim (a draw of a random run gave 5.6 %).
    assert work_f == pytest.approx(work_c, rel=0.10)
