import math

import numpy as np
import pytest

from services.errors import InvalidParameters
from services.force import (
    LAYER_CANCELLOUS,
    LAYER_CORTICAL1,
    LAYER_CORTICAL2,
    Material,
    _removed_per_step,
    simulate,
    thresholds_from_key,
)
from services.geometry import Drill, ScrewPath
from services.path import Boundaries, CloudIndex, NearPoints
from services.phantom import PhantomSpec, make_phantom
from services.scan import PointCloud
from tests.conftest import phantom_index


def test_force_has_the_shape_of_fig5(default_phantom, default_index):
    path = default_phantom.default_path()
    r = simulate(default_index, path)
    b, k, x, f = r.boundaries, r.key, r.depth_mm, r.force_n
    assert r.boundaries.found == ("B1", "B2", "B3", "B4")
    assert [ly.kind for ly in r.layers] == ["cortical", "cancellous", "cortical"]
    cortex1, canc, cortex2 = r.layers
    assert cortex1.bvtv > 0.9  # 4 % porosity
    assert cortex2.bvtv > 0.9
    assert 0.2 <= canc.bvtv <= 0.32  # the phantom's BV/TV 0.25 plus partial volume
    assert (cortex1.end_mm, canc.end_mm) == (b.B2, b.B3)
    assert r.warnings == ()
    assert r.step_mm == pytest.approx(0.05)  # from the 0.05 mm voxels
    assert r.w_seg_mm == pytest.approx(0.3)
    h = Drill().tip_height_mm
    assert np.all(f[x < b.B1 - 0.05] == 0), "no force before contact"
    assert np.all(f[x > b.B4 + h + 0.1] == 0), "no force once the shoulder has left the bone"
    assert 5.0 <= k.f_peak1 <= 40.0  # issue 11: cortical peaks 5-40 N
    assert 5.0 <= k.f_peak2 <= 40.0
    assert 0.5 <= k.f_s <= 5.0  # cancellous mean 0.5-5 N
    assert k.f_peak1 > 2 * k.f_s, "cancellous plateau well below the first peak"
    assert k.f_peak2 > 2 * k.f_s, "cancellous plateau well below the second peak"
    # the cancellous plateau lies between the two peaks
    i1, i2 = (
        int(np.argmax(np.where(r.tip_layer == LAYER_CORTICAL1, f, -1))),
        int(np.argmax(np.where(r.tip_layer == LAYER_CORTICAL2, f, -1))),
    )
    mid = (x > b.B2 + h) & (x < b.B3)
    assert x[i1] < x[mid].min()
    assert x[mid].max() < x[i2]
    assert np.all(f[mid] < k.f_peak1)
    assert np.all(f[mid] < k.f_peak2)
    print(f"f_peak1 {k.f_peak1:.2f} N, f_s {k.f_s:.2f} N, f_peak2 {k.f_peak2:.2f} N")
    # thresholds of eq. 6 are ordered as the recognizer needs
    th = r.thresholds
    assert th is not None
    assert th.f_th1 == th.f_th4 == pytest.approx(k.f_s)
    assert k.f_s < th.f_th3 < k.f_peak2
    assert k.f_s < th.f_th2 < k.f_peak1
    np.testing.assert_allclose([k.h_p1, k.h_s, k.h_p2], [1.5, 4.0, 1.5], atol=0.15)


def test_eq1_to_eq3_by_hand():
    """Eqs. 1-3 (spec 11, K_area units) computed here from the geometry alone, not from the
    simulation's own intermediate arrays: a point at axial s and radius r is removed when the
    tip reaches x* = s + r / tan(beta/2), in the step (x_i - dx, x_i] holding x*."""
    # a slab of 0.1 mm voxels (centres z = 1.0 .. 3.0, faces 0.95 .. 3.05), drilled along z
    g = np.arange(-2.0, 2.0 + 1e-9, 0.1)
    z = np.arange(1.0, 3.0 + 1e-9, 0.1)
    pts = np.stack(np.meshgrid(g, g, z, indexing="ij"), axis=-1).reshape(-1, 3).astype(np.float32)
    v_point, dx, k_area, e_mod, a = 1e-3, 0.1, 2.0, 0.2, 0.4
    index = CloudIndex(PointCloud(pts, point_volume_mm3=v_point))
    path = ScrewPath((0.0, 0.0, 0.0), (0.0, 0.0, 4.0))
    drill = Drill(diameter_mm=2.95)  # no lattice point exactly on the cylinder's wall
    mat = Material(K_p1=k_area, K_s=k_area, K_p2=k_area, E_p1=e_mod, E_p2=e_mod)
    r = simulate(index, path, drill=drill, material=mat, step_mm=dx, a=a)

    # by hand: depths -1 .. length 4 + overrun 2, the slab's faces, the drill's cone
    half = math.radians(118.0 / 2)
    tip_h = (2.95 / 2) / math.tan(half)
    x = -1.0 + dx * np.arange(71)
    np.testing.assert_allclose(r.depth_mm, x, atol=1e-12)
    assert (r.boundaries.B1, r.boundaries.B4) == pytest.approx((0.95, 3.05), abs=1e-9)
    assert r.boundaries.found == ("B1", "B4")  # single layer: no cancellous
    d = pts.astype(np.float64)
    radius = np.hypot(d[:, 0], d[:, 1])
    assert np.abs(radius - 2.95 / 2).min() > 1e-3  # no point on the wall: float32 cannot tip one
    inside = radius <= 2.95 / 2
    x_star = d[inside, 2] + radius[inside] / math.tan(half)
    eps = 1e-6  # a point exactly on a step boundary belongs to that step
    n_hand = np.array(
        [np.count_nonzero((x_star > xi - dx + eps) & (x_star <= xi + eps)) for xi in x]
    )
    assert n_hand.sum() == inside.sum()  # every point of the cylinder, once
    np.testing.assert_array_equal(r.n_removed.sum(axis=1), n_hand)
    # eq. 2 in K_area units: A_removed = v_point n / dx, F_c = 0.5 D sin(beta/2) K_area A
    area_hand = v_point * n_hand / dx
    cut_hand = 0.5 * 2.95 * math.sin(half) * k_area * area_hand
    # eqs. 3, 5: F_e = pi/2 E d^2 tan(beta/2), d = min(x - B1, tip height) inside the cortex
    in_cortex = (x >= 0.95) & (x < 3.05)
    d_ind = np.where(in_cortex, np.minimum(x - 0.95, tip_h), 0.0)
    elastic_hand = math.pi / 2 * e_mod * d_ind**2 * math.tan(half)
    np.testing.assert_allclose(r.area_removed_mm2.sum(axis=1), area_hand, rtol=1e-9)
    np.testing.assert_allclose(r.cutting_n, cut_hand, rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(r.elastic_n, elastic_hand, rtol=1e-9, atol=1e-12)
    # eq. 1
    np.testing.assert_allclose(r.force_n, a * cut_hand + (1 - a) * elastic_hand, rtol=1e-9)
    # once the whole cone is in the slab, the removed area is the drill's cross-section
    full = (x > 0.95 + tip_h + dx) & (x < 3.05)
    assert full.sum() >= 10
    # (to 2 %: a 0.1 mm lattice's columns inside a 2.95 mm circle)
    section = math.pi * 2.95**2 / 4
    np.testing.assert_allclose(area_hand[full], section, rtol=0.02)
    plateau = 0.5 * 2.95 * math.sin(half) * k_area * section  # 17.3 N
    np.testing.assert_allclose(r.cutting_n[full], plateau, rtol=0.02)
    assert r.thresholds is None  # no cancellous layer, so no key forces for thresholds


def test_tip_rule_uses_the_tips_layer(default_phantom, default_index):
    path = default_phantom.default_path()
    mat = Material(K_p1=1.6, K_s=3.2, K_p2=0.8)
    point = simulate(default_index, path, material=mat)
    tip = simulate(default_index, path, material=mat, layer_rule="tip")
    canc = tip.tip_layer == LAYER_CANCELLOUS
    np.testing.assert_allclose(
        tip.cutting_n[canc],
        0.5 * 3.0 * math.sin(math.radians(59)) * 3.2 * tip.area_removed_mm2[canc].sum(1),
    )
    # after the tip leaves the far surface the paper's rule drops the cutting force to 0,
    # while the point rule keeps cutting until the shoulder is through
    after = point.depth_mm > point.boundaries.B4 + 0.1
    assert tip.cutting_n[after].max() == 0
    assert point.cutting_n[after].max() > 0


def test_old_per_point_k_converts_to_k_area_and_back():
    """Spec 11: K_area = K dx / v_point; the paper's K at 0.05 mm voxels and step is 1.96."""
    old = Material.from_per_point(
        0.0049, 0.0035, 0.0043, 0.1185, 0.3424, point_volume_mm3=0.05**3, step_mm=0.05
    )
    np.testing.assert_allclose(old.as_tuple(), Material().as_tuple(), rtol=1e-12)
    back = old.per_point(point_volume_mm3=0.05**3, step_mm=0.05)
    np.testing.assert_allclose(back, (0.0049, 0.0035, 0.0043), rtol=1e-12)
    coarse = Material.from_per_point(0.0049, 0.0035, 0.0043, point_volume_mm3=0.1**3, step_mm=0.1)
    assert coarse.K_p1 == pytest.approx(0.49)
    with pytest.raises(InvalidParameters, match="point_volume_mm3"):
        Material.from_per_point(0.0049, 0.0035, 0.0043, point_volume_mm3=0.0, step_mm=0.05)


def _phantom_forces(voxel_mm: float) -> tuple[float, float, float, dict[str, float | None]]:
    ph = make_phantom(PhantomSpec(seed=7, voxel_mm=voxel_mm, lateral_mm=5.0))
    r = simulate(phantom_index(ph), ph.default_path())
    bone = (r.depth_mm >= r.boundaries.B1) & (r.depth_mm <= r.boundaries.B4)
    assert r.boundaries.found == ("B1", "B2", "B3", "B4")
    assert not r.warnings
    return r.key.f_peak1, r.key.f_peak2, float(r.force_n[bone].mean()), r.boundaries.as_dict()


def test_phantom_at_two_voxel_sizes_gives_the_same_forces():
    """Item 4: the same bone at 0.05 and 0.1 mm voxels, default material, step and window
    from the scan: peaks and mean thrust within 10 %, boundaries within 0.1 mm."""
    fine, coarse = _phantom_forces(0.05), _phantom_forces(0.1)
    print(fine, coarse)
    np.testing.assert_allclose(coarse[:3], fine[:3], rtol=0.10)
    for name in ("B1", "B2", "B3", "B4"):
        assert abs(coarse[3][name] - fine[3][name]) <= 0.1


@pytest.mark.slow
def test_phantom_at_quarter_voxel_gives_the_same_forces():
    """Item 4 at 0.025 mm (8x the points of 0.05 mm)."""
    finest, fine = _phantom_forces(0.025), _phantom_forces(0.05)
    print(finest, fine)
    np.testing.assert_allclose(finest[:3], fine[:3], rtol=0.10)


def test_fine_step_warns_about_aliasing(default_phantom, default_index):
    r = simulate(default_index, default_phantom.default_path(), step_mm=0.02)
    assert any("aliases" in w for w in r.warnings)
    r = simulate(default_index, default_phantom.default_path(), step_mm=0.05)
    assert not any("aliases" in w for w in r.warnings)


def test_path_that_misses_the_bone_is_a_result(default_index):
    r = simulate(default_index, ScrewPath((50.0, 50.0, 0.0), (50.0, 50.0, 10.0)))
    assert r.boundaries.found == ()
    assert r.key.f_peak1 is None
    assert r.thresholds is None
    assert np.all(r.force_n == 0)
    assert r.layers == ()
    assert any("does not meet bone" in w for w in r.warnings)


def test_path_ending_in_cancellous_bone(default_phantom, default_index):
    p = default_phantom.default_path()
    short = ScrewPath(p.entry_mm, tuple(p.point_at(4.0)))
    r = simulate(default_index, short, overrun_mm=0.5)
    assert r.boundaries.found == ("B1", "B2")
    assert r.key.f_peak1 is not None
    assert r.key.f_peak2 is None
    assert r.thresholds is None
    assert np.any(r.tip_layer == LAYER_CANCELLOUS)
    assert not np.any(r.tip_layer == LAYER_CORTICAL2)


@pytest.mark.parametrize(
    ("kwargs", "word"),
    [
        ({"step_mm": 0.0}, "step_mm"),
        ({"a": 1.0}, "a must"),
        ({"layer_rule": "both"}, "layer_rule"),
        ({"overrun_mm": -1.0}, "overrun_mm"),
    ],
)
def test_bad_simulation_parameters(default_phantom, default_index, kwargs, word):
    with pytest.raises(InvalidParameters, match=word):
        simulate(default_index, default_phantom.default_path(), **kwargs)


def test_bad_material_and_ratios():
    with pytest.raises(InvalidParameters, match="K_s"):
        Material(K_s=-1.0)
    with pytest.raises(InvalidParameters, match="k1"):
        thresholds_from_key(None, k1=1.5)  # type: ignore[arg-type]


def test_cloud_without_point_volume_is_scaled_from_its_densest_stretch_and_says_so():
    """A ready-made cloud that does not state v_point: its densest stretch is taken as solid."""
    g = np.arange(-2.0, 2.0 + 1e-9, 0.1)
    z = np.arange(1.0, 3.0 + 1e-9, 0.1)
    pts = np.stack(np.meshgrid(g, g, z, indexing="ij"), axis=-1).reshape(-1, 3).astype(np.float32)
    path = ScrewPath((0.0, 0.0, 0.0), (0.0, 0.0, 4.0))
    known = simulate(CloudIndex(PointCloud(pts, point_volume_mm3=1e-3)), path, step_mm=0.1)
    guessed = simulate(CloudIndex(PointCloud(pts)), path, step_mm=0.1)
    assert guessed.point_volume_mm3 == pytest.approx(1e-3, rel=0.05)
    assert guessed.key.f_peak1 == pytest.approx(known.key.f_peak1, rel=0.05)
    assert any("does not say what volume one point stands for" in w for w in guessed.warnings)
    assert not any("does not say" in w for w in known.warnings)


@pytest.mark.parametrize(
    "bounds",
    [(0.5, 2.0, 6.0, 8.0), (0.5, 2.0, None, None), (0.5, None, None, 3.0), (None,) * 4],
)
@pytest.mark.parametrize("weighted", [True, False])
def test_removal_histogram_matches_a_float64_oracle(bounds, weighted):
    # truth: each point's step ceil((s + r / tan(beta/2) - x0) / dx - 1e-4) and its layer
    # (how many of B2, B3 lie at or before s; cancellous without a cortex) computed in
    # float64 and summed with np.add.at. The kernel computes in float32, so points within
    # 1e-3 step of a step boundary or 1e-4 mm of B2/B3 are left out of the comparison.
    rng = np.random.default_rng(11)
    n, step, x0, half = 40_000, 0.05, -1.0, math.radians(59.0)
    s = rng.uniform(-3.0, 12.0, n).astype(np.float32)
    r = rng.uniform(0.0, 1.5, n).astype(np.float32)
    w = rng.uniform(0.0, 1.0, n) if weighted else None
    m = int(11.0 / step) + 1
    b = Boundaries(*bounds)
    k_f = (s.astype(np.float64) + r / math.tan(half) - x0) / step - 1e-4
    near_edge = np.abs(k_f - np.round(k_f)) < 1e-3
    for edge in (b.B2, b.B3):
        if edge is not None:
            near_edge |= np.abs(s - edge) < 1e-4
    keep = ~near_edge
    s, r, k_f = s[keep], r[keep], k_f[keep]
    w = None if w is None else w[keep]
    slot = np.clip(np.ceil(k_f), -1, m).astype(np.int64) + 1
    if b.B1 is None:
        layer = np.ones(s.size, dtype=np.int64)
    else:
        layer = sum((s >= e).astype(np.int64) for e in (b.B2, b.B3) if e is not None)
    want = np.zeros((m + 2, 3))
    np.add.at(want, (slot, layer), 1.0 if w is None else w)
    got = _removed_per_step(
        NearPoints(s, r, w), b, x_start_mm=x0, step_mm=step, m=m, half_angle_rad=half
    )
    assert got.shape == (m, 3)
    np.testing.assert_allclose(got, want[1:-1], rtol=1e-12, atol=1e-12)
    assert want[1:-1].sum() > 0.5 * (w.sum() if w is not None else s.size)
    if b.B1 is None:
        assert got[:, 0].sum() == got[:, 2].sum() == 0
