import numpy as np
import pytest

from services.errors import InvalidPath
from services.geometry import Drill, ScrewPath
from services.path import CloudIndex, density_profile, segment_layers
from services.phantom import PhantomSpec, make_phantom
from services.scan import PointCloud
from tests.conftest import phantom_index


def _brute(points, path, radius, s0, s1):
    d = points.astype(np.float64) - path.entry
    s = d @ path.axis
    r = np.linalg.norm(d - s[:, None] * path.axis, axis=1)
    keep = (r <= radius) & (s >= s0) & (s <= s1)
    return np.sort(s[keep])


@pytest.mark.parametrize("cell_mm", [0.3, 0.5, 1.7])
def test_cylinder_query_equals_brute_force(cell_mm):
    rng = np.random.default_rng(0)
    pts = rng.uniform(-5, 15, size=(60_000, 3)).astype(np.float32)
    index = CloudIndex(PointCloud(pts), cell_mm=cell_mm)
    for _ in range(20):
        e, t = rng.uniform(-3, 13, size=(2, 3))
        path = ScrewPath(tuple(e), tuple(t))
        radius = rng.uniform(0.5, 3.0)
        near = index.points_in_cylinder(
            path, radius_mm=radius, s_range_mm=(-2.0, path.length_mm + 1)
        )
        want = _brute(pts, path, radius, -2.0, path.length_mm + 1)
        assert near.s_mm.size == want.size
        np.testing.assert_allclose(np.sort(near.s_mm), want, atol=1e-4)
        assert np.all(near.r_mm <= radius + 1e-5)


def test_path_outside_the_cloud_finds_nothing():
    pts = np.random.default_rng(1).uniform(0, 1, size=(1000, 3)).astype(np.float32)
    index = CloudIndex(PointCloud(pts))
    near = index.points_in_cylinder(ScrewPath((50, 50, 50), (60, 50, 50)), radius_mm=1.5)
    assert near.s_mm.size == 0


def test_index_round_trips_through_arrays(default_index):
    again = CloudIndex.from_arrays(default_index.to_arrays())
    path = ScrewPath((4.0, 4.0, 0.0), (4.2, 3.9, 10.0))
    a = default_index.points_in_cylinder(path, radius_mm=1.5)
    b = again.points_in_cylinder(path, radius_mm=1.5)
    np.testing.assert_array_equal(a.s_mm, b.s_mm)
    assert again.cloud.point_volume_mm3 == default_index.cloud.point_volume_mm3


def test_bad_paths_are_refused():
    with pytest.raises(InvalidPath, match="coincide"):
        ScrewPath((1, 2, 3), (1, 2, 3))
    with pytest.raises(InvalidPath, match="finite"):
        ScrewPath((1, 2, float("nan")), (1, 2, 3))
    with pytest.raises(InvalidPath, match="diameter_mm"):
        Drill(diameter_mm=0)
    with pytest.raises(InvalidPath, match="vertex_angle_deg"):
        Drill(vertex_angle_deg=180)


def test_drill_tip_height():
    assert Drill().tip_height_mm == pytest.approx(0.901, abs=1e-3)


def test_density_profile_is_points_per_mm3():
    # a cube lattice of 0.1 mm: 1000 points per mm^3 wherever the cylinder is inside it
    g = np.arange(0, 4, 0.1)
    pts = np.stack(np.meshgrid(g, g, g, indexing="ij"), axis=-1).reshape(-1, 3).astype(np.float32)
    index = CloudIndex(PointCloud(pts))
    path = ScrewPath((1.95, 1.95, -1.0), (1.95, 1.95, 5.0))
    depth = np.arange(0.0, 6.0, 0.2)
    near = index.points_in_cylinder(path, radius_mm=1.0, s_range_mm=(-0.5, 6.5))
    rho = density_profile(near, depth, radius_mm=1.0, step_mm=0.2)
    inner = rho[(depth > 1.5) & (depth < 4.5)]
    np.testing.assert_allclose(inner.mean(), 1000.0, rtol=0.05)
    assert rho[depth > 5.5].max() == 0


def _phantom_cases():
    rng = np.random.default_rng(2016)
    for seed in range(10):
        yield PhantomSpec(
            seed=seed,
            cortical1_mm=float(rng.uniform(1.0, 2.5)),
            cancellous_mm=float(rng.uniform(2.0, 6.0)),
            cortical2_mm=float(rng.uniform(1.0, 2.5)),
            tilt_deg=float(rng.uniform(0.0, 15.0)),
            tilt_azimuth_deg=float(rng.uniform(0, 360)),
            curvature_per_mm=float(rng.uniform(-0.01, 0.01)),
            lateral_mm=6.0,
        )


@pytest.mark.slow
def test_boundaries_within_0_15_mm_of_truth_on_ten_phantoms():
    """Spec section 4 on 10 phantoms: every B1..B4 within 0.15 mm of the phantom's truth."""
    worst = 0.0
    rows = []
    for spec in _phantom_cases():
        ph = make_phantom(spec)
        index = phantom_index(ph)
        # a vertical path through the centre: it meets the plates at the tilt angle
        c = np.asarray(ph.truth.centre_mm)
        path = ScrewPath(
            tuple(c - [0, 0, 1.2]),
            tuple(c + [0, 0, spec.total_mm / np.cos(np.radians(spec.tilt_deg)) + 1.5]),
        )
        from services.force import simulate

        result = simulate(index, path)
        truth = ph.truth.boundary_depths(path)
        got = result.boundaries.as_dict()
        assert result.boundaries.found == ("B1", "B2", "B3", "B4"), (spec, got)
        errs = {k: abs(got[k] - truth[k]) for k in truth}
        rows.append((spec.seed, round(spec.tilt_deg, 1), {k: round(v, 3) for k, v in errs.items()}))
        worst = max(worst, *errs.values())
    for row in rows:
        print(row)
    print(f"worst boundary error {worst:.3f} mm")
    assert worst <= 0.15


def test_profile_without_bone_finds_nothing():
    depth = np.arange(0, 5, 0.05)
    b, _, _ = segment_layers(depth, np.zeros_like(depth))
    assert b.found == ()


def test_one_cortex_then_cancellous_reports_no_second_cortex():
    depth = np.arange(0, 8, 0.05)
    rho = np.where(depth < 1.0, 0.0, np.where(depth < 2.5, 0.95, 0.25))
    b, _, _ = segment_layers(depth, rho)
    assert b.found == ("B1", "B2")
    assert b.B1 == pytest.approx(1.0, abs=0.05)
    assert b.B2 == pytest.approx(2.5, abs=0.05)


def test_path_ending_inside_cortex_has_no_far_surface():
    depth = np.arange(0, 5, 0.05)
    rho = np.where(depth < 1.0, 0.0, 0.95)
    b, _, _ = segment_layers(depth, rho)
    assert b.found == ("B1",)
