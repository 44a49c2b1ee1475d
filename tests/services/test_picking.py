import numpy as np
import pytest

from services.errors import InvalidParameters
from services.path import CloudIndex
from services.picking import pick_in_index, pick_point, ray_box_interval
from services.scan import PointCloud


def _plate(z_mm: float, *, spacing_mm: float = 0.05, half_mm: float = 2.0) -> np.ndarray:
    g = np.arange(-half_mm, half_mm + 1e-9, spacing_mm)
    x, y = np.meshgrid(g, g, indexing="ij")
    return np.column_stack([x.ravel(), y.ravel(), np.full(x.size, z_mm)]).astype(np.float32)


@pytest.fixture(scope="module")
def two_plates() -> np.ndarray:
    """Two parallel surfaces 5 mm apart (z = 1 and z = 6), 0.05 mm point spacing."""
    return np.concatenate([_plate(1.0), _plate(6.0)])


@pytest.fixture(scope="module")
def two_plates_index(two_plates: np.ndarray) -> CloudIndex:
    return CloudIndex(PointCloud(two_plates))


def test_ray_that_hits_picks_the_point_under_it(two_plates):
    pick = pick_point(two_plates, (0.3, -0.2, -10.0), (0, 0, 1), max_distance_mm=0.04)
    assert pick is not None
    np.testing.assert_allclose(pick.point_mm, (0.3, -0.2, 1.0), atol=0.03)
    assert pick.t_mm == pytest.approx(11.0, abs=1e-6)
    assert pick.off_ray_mm <= 0.04
    np.testing.assert_array_equal(two_plates[pick.index], np.float32(pick.point_mm))


def test_near_surface_wins_from_either_side(two_plates, two_plates_index):
    for pick_fn, pts in ((pick_point, two_plates), (pick_in_index, two_plates_index)):
        below = pick_fn(pts, (0.5, 0.5, -20.0), (0.05, 0.0, 1.0), max_distance_mm=0.05)
        above = pick_fn(pts, (0.5, 0.5, 30.0), (0.05, 0.0, -1.0), max_distance_mm=0.05)
        assert below is not None
        assert above is not None
        assert below.point_mm[2] == pytest.approx(1.0)  # not the plate at z = 6 behind it
        assert above.point_mm[2] == pytest.approx(6.0)
        # the hit lies where the (tilted) ray crosses the plate, within the pick radius
        np.testing.assert_allclose(below.point_mm[0], 0.5 + 0.05 * 21.0, atol=0.06)


def test_rays_that_miss(two_plates, two_plates_index):
    cases = [
        ((10.0, 0.0, -10.0), (0, 0, 1)),  # beside the plates
        ((0.0, 0.0, -10.0), (0, 0, -1)),  # pointing away: the plates are behind the camera
        ((0.0, 0.0, 3.5), (1, 0, 0)),  # between the plates, parallel to them
    ]
    for origin, direction in cases:
        assert pick_point(two_plates, origin, direction, max_distance_mm=0.1) is None
        assert pick_in_index(two_plates_index, origin, direction, max_distance_mm=0.1) is None


def test_ray_from_between_the_plates_picks_the_one_it_faces(two_plates_index):
    pick = pick_in_index(two_plates_index, (0.0, 0.0, 3.5), (0, 0, 1), max_distance_mm=0.05)
    assert pick is not None
    assert pick.point_mm[2] == pytest.approx(6.0)
    assert pick.t_mm == pytest.approx(2.5, abs=1e-6)


def test_grazing_ray_picks_only_points_within_the_radius():
    pts = np.array([[0.0, 0.3, 2.0], [0.0, 0.05, 4.0]], dtype=np.float32)
    pick = pick_point(pts, (0, 0, 0), (0, 0, 2), max_distance_mm=0.1)  # direction not unit
    assert pick is not None
    assert pick.index == 1
    assert pick.off_ray_mm == pytest.approx(0.05, abs=1e-6)
    wide = pick_point(pts, (0, 0, 0), (0, 0, 1), max_distance_mm=0.5)
    assert wide is not None
    assert wide.index == 0


@pytest.mark.parametrize("cell_mm", [0.25, 0.5, 2.0])
def test_index_pick_equals_brute_force(cell_mm):
    rng = np.random.default_rng(0)
    pts = rng.uniform(0, 10, size=(40_000, 3)).astype(np.float32)
    index = CloudIndex(PointCloud(pts), cell_mm=cell_mm)
    hits = 0
    for _ in range(60):
        origin = rng.uniform(-15, 25, size=3)
        towards = rng.uniform(0, 10, size=3) if rng.random() < 0.8 else rng.uniform(-30, 40, 3)
        direction = towards - origin
        radius = float(rng.uniform(0.05, 0.6))
        want = pick_point(pts, origin, direction, max_distance_mm=radius)
        got = pick_in_index(index, origin, direction, max_distance_mm=radius)
        assert (want is None) == (got is None)
        if want is not None and got is not None:
            hits += 1
            assert got.t_mm == pytest.approx(want.t_mm, abs=1e-6)
            np.testing.assert_allclose(got.point_mm, want.point_mm, atol=1e-6)
            np.testing.assert_array_equal(index.points_mm[got.index], np.float32(got.point_mm))
    assert hits >= 30


def test_index_pick_on_the_phantom_matches_brute_force(default_index):
    """The default phantom (2 M points): the pick matches brute force on the whole cloud."""
    c = default_index.lo_mm + default_index.dims * default_index.cell_mm / 2
    origin = c + np.array([3.0, -2.0, -30.0])
    direction = c - origin
    got = pick_in_index(default_index, origin, direction, max_distance_mm=0.1)
    want = pick_point(default_index.points_mm, origin, direction, max_distance_mm=0.1)
    assert got is not None
    assert want is not None
    assert got.t_mm == pytest.approx(want.t_mm, abs=1e-6)
    assert got.point_mm[2] == pytest.approx(1.5, abs=0.06)  # the near cortex's surface


def test_ray_box_interval():
    lo, hi = np.zeros(3), np.ones(3)
    assert ray_box_interval(np.array([-1.0, 0.5, 0.5]), np.array([1.0, 0, 0]), lo, hi) == (
        pytest.approx(1.0),
        pytest.approx(2.0),
    )
    inside = ray_box_interval(np.array([0.5, 0.5, 0.5]), np.array([0, 0, 1.0]), lo, hi)
    assert inside == (0.0, pytest.approx(0.5))
    assert ray_box_interval(np.array([-1.0, 2.0, 0.5]), np.array([1.0, 0, 0]), lo, hi) is None
    assert ray_box_interval(np.array([2.0, 0.5, 0.5]), np.array([1.0, 0, 0]), lo, hi) is None


@pytest.mark.parametrize(
    ("origin", "direction", "radius", "message"),
    [
        ((0, 0), (0, 0, 1), 0.1, "three numbers"),
        ((0, 0, 0), (0, 0, 0), 0.1, "zero length"),
        ((0, 0, np.nan), (0, 0, 1), 0.1, "finite"),
        ((0, 0, 0), (0, 0, 1), 0.0, "max_distance_mm"),
    ],
)
def test_bad_rays_are_refused(two_plates, origin, direction, radius, message):
    with pytest.raises(InvalidParameters, match=message):
        pick_point(two_plates, origin, direction, max_distance_mm=radius)


def test_bad_points_are_refused():
    with pytest.raises(InvalidParameters, match=r"shape \(N, 3\)"):
        pick_point(np.zeros((4, 2)), (0, 0, 0), (0, 0, 1), max_distance_mm=0.1)


def test_points_cut_away_cannot_be_picked(two_plates, two_plates_index):
    """With the upper plate hidden (only z <= 3 kept), a ray from above reaches the lower one."""
    keep = ((-np.inf, -np.inf, -np.inf), (np.inf, np.inf, 3.0))
    for pick_fn, pts in ((pick_point, two_plates), (pick_in_index, two_plates_index)):
        pick = pick_fn(pts, (0.2, 0.2, 30.0), (0, 0, -1), max_distance_mm=0.05, within_mm=keep)
        assert pick is not None
        assert pick.point_mm[2] == pytest.approx(1.0)
        gone = ((5.0, 5.0, 5.0), (6.0, 6.0, 6.0))  # a box beside the ray
        assert (
            pick_fn(pts, (0.2, 0.2, 30.0), (0, 0, -1), max_distance_mm=0.05, within_mm=gone) is None
        )
