import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from services.errors import InvalidParameters, InvalidPath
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


def _bbox_reference(index, path, radius, s0, s1):
    """The query as it was before the row enumeration: every cell of the bounding box."""
    e, u = path.entry, path.axis
    a, b = e + s0 * u, e + s1 * u
    cell = index.cell_mm
    reach = radius + cell * np.sqrt(3) / 2
    lo_c = np.maximum(np.floor((np.minimum(a, b) - reach - index.lo_mm) / cell), 0)
    hi_c = np.minimum(np.floor((np.maximum(a, b) + reach - index.lo_mm) / cell), index.dims - 1)
    g = [np.arange(lo_c[i], hi_c[i] + 1).astype(np.int64) for i in range(3)]
    cz, cy, cx = np.meshgrid(g[2], g[1], g[0], indexing="ij")
    centres = (np.stack([cx, cy, cz], axis=-1).reshape(-1, 3) + 0.5) * cell + index.lo_mm
    t = np.clip((centres - a) @ u, 0.0, s1 - s0)
    keep = np.linalg.norm(centres - (a + t[:, None] * u), axis=1) <= reach
    keys = ((cz.ravel() * index.dims[1] + cy.ravel()) * index.dims[0] + cx.ravel())[keep]
    pos = np.minimum(np.searchsorted(index.cell_keys, keys), index.cell_keys.size - 1)
    pos = pos[index.cell_keys[pos] == keys]
    rows = np.concatenate(
        [np.arange(index.cell_starts[p], index.cell_starts[p + 1]) for p in pos] or [[]]
    ).astype(np.int64)
    d = index.points_mm[rows].astype(np.float64) - e
    s = d @ u
    r = np.linalg.norm(d - s[:, None] * u, axis=1)
    inside = (r <= radius) & (s >= s0) & (s <= s1)
    return rows[inside], s[inside], r[inside]


@pytest.mark.parametrize(
    "direction",
    [(0, 0, 1), (0, 0, -1), (1, 0, 0), (0, -1, 0), (1, 1, 0), (1, -1, 1), (1e-13, 1, 0), None],
)
def test_row_enumeration_reads_the_same_points_as_the_bounding_box(direction):
    # truth: the points the bounding-box query found (a superset of cells, then filtered);
    # axis-aligned and diagonal directions, weights, a cloud with empty cells
    rng = np.random.default_rng(3)
    pts = rng.uniform(0, 12, size=(40_000, 3)).astype(np.float32)
    pts = pts[np.sin(pts[:, 0]) + np.cos(1.3 * pts[:, 1]) > -0.5]  # holes
    w = rng.uniform(0, 1, pts.shape[0]).astype(np.float32)
    index = CloudIndex(PointCloud(pts, weights=w), cell_mm=0.4)
    for _ in range(15):
        e = rng.uniform(1, 11, 3)
        d = rng.normal(size=3) if direction is None else np.asarray(direction, dtype=float)
        path = ScrewPath(tuple(e), tuple(e + rng.uniform(1, 15) * d / np.linalg.norm(d)))
        radius = rng.uniform(0.3, 2.5)
        s0, s1 = -1.0, path.length_mm + 0.5
        near = index.points_in_cylinder(path, radius_mm=radius, s_range_mm=(s0, s1))
        rows, s, r = _bbox_reference(index, path, radius, s0, s1)
        # float32 may classify a point on the surface either way
        clear = (np.abs(r - radius) > 1e-4) & (np.abs(s - s0) > 1e-4) & (np.abs(s - s1) > 1e-4)
        ref_w = index.weights[rows]
        assert abs(near.s_mm.size - rows.size) <= np.count_nonzero(~clear)
        if clear.all():
            np.testing.assert_array_equal(near.weights, ref_w)  # same points, same order
            np.testing.assert_allclose(near.r_mm, r, atol=2e-5)
            np.testing.assert_allclose(near.s_mm, s, atol=2e-5)


def _oracle(points, weights, path, radius, s0, s1):
    """Every point of the cloud, ``s`` and ``r`` by the formula in float64 (no index)."""
    d = points.astype(np.float64) - path.entry
    s = d @ path.axis
    r = np.sqrt(np.maximum(np.einsum("ij,ij->i", d, d) - s * s, 0.0))
    w = np.ones(points.shape[0]) if weights is None else weights.astype(np.float64)
    return s, r, w


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    seed=st.integers(0, 2**31 - 1),
    cell_mm=st.sampled_from([0.25, 0.4, 1.1]),
    weighted=st.booleans(),
    radius=st.floats(0.2, 3.0),
    length=st.floats(0.5, 20.0),
    s_lo=st.floats(-3.0, 2.0),
    s_span=st.floats(0.1, 25.0),
    axis_aligned=st.booleans(),
)
def test_the_compiled_query_and_its_profile_match_a_brute_force_oracle(
    seed, cell_mm, weighted, radius, length, s_lo, s_span, axis_aligned
):
    # truth: every point of the cloud tested by the formula in float64; the kernel reads
    # only the rows of cells and computes in float32, so a point within 1e-4 mm of the
    # cylinder's surface or of an end of the s range may go either way
    rng = np.random.default_rng(seed)
    pts = rng.uniform(0, 12, size=(6_000, 3)).astype(np.float32)
    w = rng.uniform(0, 1, pts.shape[0]).astype(np.float32) if weighted else None
    index = CloudIndex(PointCloud(pts, weights=w), cell_mm=cell_mm)
    e = rng.uniform(1, 11, 3)
    d = np.eye(3)[rng.integers(3)] * rng.choice([-1, 1]) if axis_aligned else rng.normal(size=3)
    path = ScrewPath(tuple(e), tuple(e + length * d / np.linalg.norm(d)))
    s0, s1 = s_lo, s_lo + s_span
    # the oracle runs over the index's own copy of the cloud: the kernel keeps the points
    # in that order, so kept points can be compared one by one
    s, r, ow = _oracle(index.points_mm, index.weights, path, radius, s0, s1)
    sure_in = (r <= radius - 1e-4) & (s >= s0 + 1e-4) & (s <= s1 - 1e-4)
    maybe = (r <= radius + 1e-4) & (s >= s0 - 1e-4) & (s <= s1 + 1e-4)
    near = index.points_in_cylinder(path, radius_mm=radius, s_range_mm=(s0, s1))
    assert np.count_nonzero(sure_in) <= near.s_mm.size <= np.count_nonzero(maybe)
    if np.array_equal(sure_in, maybe):  # no point on a surface: the very same points
        np.testing.assert_allclose(near.s_mm, s[sure_in], atol=2e-5)
        np.testing.assert_allclose(near.r_mm, r[sure_in], atol=2e-5)
        if w is not None:
            np.testing.assert_array_equal(near.weights, index.weights[sure_in])
    assert np.all(near.r_mm <= radius + 1e-5)
    assert np.all((near.s_mm >= s0 - 1e-5) & (near.s_mm <= s1 + 1e-5))
    assert (near.weights is None) == (w is None)
    total = near.s_mm.size if w is None else float(near.weights.sum(dtype=np.float64))
    assert ow[sure_in].sum() - 1e-6 <= total <= ow[maybe].sum() + 1e-6
    # the profile computed in the query's pass is the one density_profile gives for its points
    step = 0.1
    depth = s0 + step * np.arange(int(s_span / step) + 1)
    near2, rho = index.cylinder_profile(
        path, radius_mm=radius, s_range_mm=(s0, s1), depth_mm=depth, step_mm=step
    )
    assert rho is not None
    np.testing.assert_array_equal(near2.s_mm, near.s_mm)
    np.testing.assert_array_equal(near2.r_mm, near.r_mm)
    np.testing.assert_array_equal(rho, density_profile(near, depth, radius_mm=radius, step_mm=step))
    # ... and holds the weight of the points inside (those binned beyond the last centre
    # are dropped, those before the first one too)
    inside_bins = sure_in & (s >= depth[0] + step) & (s <= depth[-1] - step)
    bin_weight = rho.sum() * np.pi * radius**2 * step
    assert bin_weight >= ow[inside_bins].sum() - 1e-6
    assert bin_weight <= ow[maybe].sum() + 1e-6


def test_a_long_oblique_query_reads_cells_along_the_axis_only():
    # A sparse cloud spanning 200 mm: the bounding box of a corner-to-corner path has
    # ~1.2e8 cells; the rows the cylinder crosses hold a small multiple of its volume.
    rng = np.random.default_rng(4)
    pts = rng.uniform(0, 200, size=(2_000_000, 3)).astype(np.float32)
    index = CloudIndex(PointCloud(pts), cell_mm=0.4)
    path = ScrewPath((5.0, 5.0, 5.0), (195.0, 195.0, 195.0))
    radius = 1.0
    begin, end = index._row_slices(path.entry, path.axis, 0.0, path.length_mm, radius)
    n_read = int((end - begin).sum())
    near = index.points_in_cylinder(path, radius_mm=radius)
    want = _brute(pts, path, radius, 0.0, path.length_mm)
    np.testing.assert_allclose(np.sort(near.s_mm), want, atol=1e-4)
    assert want.size > 200
    # rows are capped at radius + at most half a cell diagonal: (1 + 0.35)^2 / 1 ~ 1.8x the
    # area, plus the x extent of whole cells: well under 4x the points inside
    assert n_read < 4 * near.s_mm.size
    assert begin.size < 2 * path.length_mm / 0.4 * (2 * 1.35 / 0.4 + 3)


def test_a_query_reads_only_the_cells_that_can_hold_a_kept_point():
    # truth: a vertical path's cells, 0.4 mm, can hold a point within the radius only if
    # their centre lies within radius + 0.2 sqrt(2) mm of the axis (not radius + half a
    # cell diagonal, 0.2 sqrt(3)); the points read are those cells' points (up to the
    # margin of a few um), and the points kept are the brute force's
    rng = np.random.default_rng(8)
    pts = rng.uniform(0, 12, size=(300_000, 3)).astype(np.float32)
    index = CloudIndex(PointCloud(pts), cell_mm=0.4)
    radius = 1.5
    path = ScrewPath((6.13, 5.87, 1.0), (6.13, 5.87, 11.0))
    begin, end = index._row_slices(path.entry, path.axis, 0.0, path.length_mm, radius)
    n_read = int((end - begin).sum())
    cells = np.floor((pts.astype(np.float64) - index.lo_mm) / 0.4)
    centre = (cells + 0.5) * 0.4 + index.lo_mm
    d = np.hypot(centre[:, 0] - 6.13, centre[:, 1] - 5.87)
    z_ok = (centre[:, 2] >= 1.0 - 0.2 - 1e-3) & (centre[:, 2] <= 11.0 + 0.2 + 1e-3)
    tight = np.count_nonzero((d <= radius + 0.2 * np.sqrt(2) + 1e-3) & z_ok)
    loose = np.count_nonzero((d <= radius + 0.2 * np.sqrt(3)) & z_ok)
    assert n_read <= tight < 0.97 * loose
    near = index.points_in_cylinder(path, radius_mm=radius)
    want = _brute(pts, path, radius, 0.0, path.length_mm)
    np.testing.assert_allclose(np.sort(near.s_mm), want, atol=1e-4)


def test_path_outside_the_cloud_finds_nothing():
    pts = np.random.default_rng(1).uniform(0, 1, size=(1000, 3)).astype(np.float32)
    index = CloudIndex(PointCloud(pts))
    near = index.points_in_cylinder(ScrewPath((50, 50, 50), (60, 50, 50)), radius_mm=1.5)
    assert near.s_mm.size == 0
    # far beyond the grid (the largest coordinates a path may have), along and across x
    for e, t in (((9e5, 0, 0), (9e5, 0, 10)), ((-9e5, 3, 3), (9e5, 3, 3))):
        assert index.points_in_cylinder(ScrewPath(e, t), radius_mm=1.5).s_mm.size == 0


def test_index_round_trips_through_arrays(default_index):
    again = CloudIndex.from_arrays(default_index.to_arrays())
    path = ScrewPath((4.0, 4.0, 0.0), (4.2, 3.9, 10.0))
    a = default_index.points_in_cylinder(path, radius_mm=1.5)
    b = again.points_in_cylinder(path, radius_mm=1.5)
    np.testing.assert_array_equal(a.s_mm, b.s_mm)
    assert again.cloud.point_volume_mm3 == default_index.cloud.point_volume_mm3
    # what the default step and the scan's answer are made from survives the cache
    assert default_index.cloud.spacing_mm is not None
    assert again.cloud.spacing_mm == default_index.cloud.spacing_mm
    assert default_index.cloud.calibration is not None
    assert again.cloud.calibration == default_index.cloud.calibration


def test_the_index_holds_one_copy_of_the_cloud():
    # issue 18: the index kept the original cloud beside its sorted copy. The sorted points
    # and weights are the index's only arrays of N rows; its cloud is a view of them, and
    # nothing refers to the caller's arrays (the caller may drop them).
    rng = np.random.default_rng(6)
    pts = rng.uniform(0, 10, size=(20_000, 3)).astype(np.float32)
    w = rng.uniform(0, 1, pts.shape[0]).astype(np.float32)
    index = CloudIndex(PointCloud(pts, weights=w))
    assert index.cloud.points_mm is index.points_mm
    assert index.cloud.weights is index.weights
    big = [v for v in vars(index).values() if isinstance(v, np.ndarray) and v.size >= pts.shape[0]]
    assert sorted(a.nbytes for a in big) == [w.nbytes, pts.nbytes]
    assert not any(np.shares_memory(a, pts) or np.shares_memory(a, w) for a in big)
    again = CloudIndex.from_arrays(index.to_arrays())  # a cache read back: no copy either
    assert np.shares_memory(again.points_mm, index.points_mm)
    assert again.cloud.points_mm is again.points_mm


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


def test_a_profile_needs_both_its_depths_and_its_step(default_index):
    path = ScrewPath((4.0, 4.0, 0.0), (4.2, 3.9, 10.0))
    with pytest.raises(InvalidParameters, match="depth_mm and step_mm"):
        default_index.cylinder_profile(path, radius_mm=1.5, depth_mm=np.arange(0.0, 10.0, 0.1))


def test_warm_up_compiles_the_kernels_for_memory_mapped_indexes():
    # truth: a sweep worker's index is memory-mapped read-only (services.sweep), and numba
    # compiles a separate specialisation for read-only arrays; warm_up must have made it,
    # for weighted and unweighted clouds, so that no request pays a compilation
    from services import force
    from services.path import _cylinder_kernel, _rows_kernel

    force.warm_up()
    read_only_points = [sig for sig in _cylinder_kernel.signatures if not sig[0].mutable]
    assert read_only_points, _cylinder_kernel.signatures
    assert {sig[1].mutable for sig in read_only_points} == {True, False}  # weights or none
    assert any(not sig[10].mutable for sig in _rows_kernel.signatures)  # the cell keys
    assert force._removed_kernel.signatures
