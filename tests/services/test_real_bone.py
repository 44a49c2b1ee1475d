"""Acceptance on every shared real scan (issue 11): layers, thicknesses, forces and the verdict.

Each test states what an anatomist expects along the path and asserts the model's answer
against it, with the default drill (3 mm, 118 deg), the default material and every simulation
option left to the scan (step and window from the voxel spacing, spec section 11). Where the
scan cannot show what the anatomy has (a thin cortex blurred by 3 mm CT slices), the expected
answer is a refusal in words, not a guess.

Table of scans x paths (load average 5-7 on 2 cores while measured):

========================  ==========================  ==================================
scan, path                anatomist expects           model (defaults)
========================  ==========================  ==================================
qim3d crop, +x at y=4     cortical shell ~2.5 mm,     cortex 2.6 mm (BV/TV 0.90), then
                          then trabecular bone        cancellous (0.25); peak 9.0 N,
                                                      f_s 2.05 N; no B3/B4; stop refused
ciclope cube, z and x     trabecular bone only        one cancellous layer (BV/TV 0.2),
                                                      no B1..B4; mean 1.09-1.15 N, max
                                                      2.2 N; refused
Bonelab test25a (0.85 mm  trabecular bone, a sample   no layer (traces only); refused
cube)                     smaller than the drill
clinical CT, left tibia   cortex 2-6 mm, medullary    cortex 2.6-4.0 / canal 12.7-14.5 /
mid-shaft, 2 ML + 1 AP    canal 10-16 mm, cortex      cortex 3.0-4.5 mm; peaks 7.4-8.3 N,
                          2-6 mm                      f_s 0.51-0.69 N; stop at 4 feasible,
                                                      2.0-3.9 mm before the far surface
clinical CT, right tibia  as left                     4.3 / 13.1 / 2.9 mm, peaks 8.6 N,
                                                      f_s 1.05 N; feasible, margin 2.3 mm
clinical CT, fibulae      thin cortex (~1-2 mm) round no cortex seen (BV/TV <= 0.32 at
                          a small canal               0.84 x 0.84 x 3 mm): refused, says
                                                      the scan is too coarse
clinical CT, between legs air                         no bone; refused
========================  ==========================  ==================================
"""

from __future__ import annotations

import numpy as np
import pytest

from services.errors import InvalidScan
from services.force import SimulationResult, simulate
from services.geometry import Drill, ScrewPath
from services.path import CloudIndex
from services.prediction import predict_switch_positions
from services.safety import SafetyVerdict, safety_verdict
from services.scan import Volume, load_scan, volume_from_array, volume_to_cloud
from tests.conftest import shared_data

CT_SLICE_Z_MM = -1381.9  # an axial slice through both legs' mid-shafts (slice 23 of 46)


def _run(
    index: CloudIndex, path: ScrewPath, **kw: object
) -> tuple[SimulationResult, SafetyVerdict]:
    r = simulate(index, path, **kw)  # type: ignore[arg-type]
    verdict = safety_verdict(r, predict_switch_positions(r), stop_at=4)
    print(
        [
            (ly.kind, round(ly.start_mm, 2), round(ly.end_mm, 2), round(ly.bvtv, 2))
            for ly in r.layers
        ],
        r.key,
        verdict,
        r.warnings,
    )
    return r, verdict


def _kinds(r: SimulationResult) -> list[str]:
    return [ly.kind for ly in r.layers]


# --- the calibration: grey values -> bone volume fraction (spec section 11) -----------------


def test_two_phase_micro_ct_levels_are_otsus_class_means_and_phi_is_linear():
    """Truth: marrow at 40, bone at 200, one column of partial-volume voxels at 80/120/160."""
    data = np.full((4, 10, 10), 40, dtype=np.uint8)
    data[:, :, 6:] = 200
    data[:, :, 5] = [80, 120, 160, 120, 80, 120, 160, 120, 80, 120]
    cloud = volume_to_cloud(volume_from_array(data, spacing_mm=0.05))
    cal = cloud.calibration
    assert cal is not None
    assert cal.units == "raw"
    assert "Otsu" in cal.source
    low = data[data < 120].mean()  # Otsu splits between 80 and 120 here (checked below)
    high = data[data >= 120].mean()
    assert (cal.low, cal.high) == pytest.approx((low, high))
    phi = np.clip((data.astype(float) - low) / (high - low), 0, 1)
    kept = phi >= cal.min_fraction
    assert cloud.n_points == int(kept.sum())
    np.testing.assert_allclose(np.sort(cloud.weights), np.sort(phi[kept]), rtol=1e-6)
    # before clipping, the mean bone fraction is the share of Otsu's bone class (the
    # mixture's mean w0 m0 + w1 m1); clipping the pure bone above the class mean lowers it
    linear = (data.astype(float) - low) / (high - low)
    assert linear.mean() == pytest.approx((data >= 120).mean(), rel=1e-9)
    assert (data >= 120).mean() - 0.05 < phi.mean() < (data >= 120).mean()


def test_ct_in_hu_uses_the_documented_linear_map_and_thick_slices_are_split():
    data = np.array([-1000, 0, 100, 900, 1700, 2500], dtype=np.int16).reshape(1, 1, 6)
    vol = volume_from_array(data, spacing_mm=(0.8, 0.8, 3.0), units="HU")
    cloud = volume_to_cloud(vol)
    cal = cloud.calibration
    assert cal is not None
    assert (cal.low, cal.high, cal.units) == (100.0, 1700.0, "HU")
    # 3 mm slices: each voxel becomes 3 points 1 mm apart along z, a third of its volume each
    assert cloud.point_volume_mm3 == pytest.approx(0.8 * 0.8 * 3.0 / 3)
    np.testing.assert_allclose(cloud.weights, np.repeat([0.5, 1.0, 1.0], 3))
    np.testing.assert_allclose(np.unique(cloud.points_mm[:, 2]), [-1.0, 0.0, 1.0], atol=1e-6)
    bone_mm3 = float(cloud.weights.sum()) * cloud.point_volume_mm3
    assert bone_mm3 == pytest.approx(2.5 * 0.8 * 0.8 * 3.0)  # 0.5 + 1 + 1 voxels of bone
    assert cloud.spacing_mm == (0.8, 0.8, 3.0)


def test_given_levels_and_a_split_threshold_override_the_defaults():
    data = np.array([0, 50, 100, 150, 200], dtype=np.float32).reshape(1, 1, 5)
    vol = volume_from_array(data, spacing_mm=0.1)
    given = volume_to_cloud(vol, levels=(50.0, 150.0))
    assert given.calibration is not None
    assert given.calibration.source == "given levels"
    np.testing.assert_allclose(given.weights, [0.5, 1.0, 1.0])
    split = volume_to_cloud(vol, threshold=120.0)
    assert split.calibration is not None
    assert (split.calibration.low, split.calibration.high) == pytest.approx((50.0, 175.0))
    with pytest.raises(InvalidScan, match="high > low"):
        volume_to_cloud(vol, levels=(150.0, 50.0))
    with pytest.raises(InvalidScan, match="levels apply"):
        volume_to_cloud(vol, levels=(50.0, 150.0), weighting="unit")


# --- qim3d: a bone crop with a cortical shell and trabeculae ----------------------------------


@pytest.fixture(scope="module")
def qim3d_index() -> CloudIndex:
    volume = load_scan(shared_data("qim3d_bone", "bone_128x128x128.tif"), spacing_mm=0.05)
    return CloudIndex(volume_to_cloud(volume))


def test_qim3d_one_cortex_then_trabecular_bone(qim3d_index):
    """Anatomist: a cortical shell about 2.5 mm thick, then trabecular bone to the crop's end."""
    r, verdict = _run(qim3d_index, ScrewPath((0.0, 4.0, 3.2), (6.3, 4.0, 3.2)), overrun_mm=0.0)
    cortices = [ly for ly in r.layers if ly.kind == "cortical"]
    assert len(cortices) == 1
    assert cortices[0].thickness_mm == pytest.approx(2.5, abs=0.4)
    assert cortices[0].bvtv > 0.8
    after = [ly for ly in r.layers if ly.start_mm >= cortices[0].end_mm - 1e-9]
    assert [ly.kind for ly in after] == ["cancellous"]
    assert 0.1 < after[0].bvtv < 0.45
    assert r.boundaries.found == ("B1", "B2")
    assert 5.0 <= r.key.f_peak1 <= 40.0
    assert 0.5 <= r.key.f_s <= 5.0
    assert r.key.f_peak2 is None
    assert r.thresholds is None
    assert not verdict.stop_feasible
    assert any("second cortex" in s for s in verdict.reasons)
    assert any("Only one cortex" in w for w in r.warnings)


# --- ciclope: human trabecular bone, no cortex ------------------------------------------------


@pytest.fixture(scope="module")
def ciclope_volume() -> Volume:
    return load_scan(shared_data("ciclope_LHDL_3155_D_4_bc", "cropped"), spacing_mm=0.0195)


def _through_cube(volume: Volume, axis: int) -> ScrewPath:
    o, e = np.array(volume.origin_mm), np.array(volume.extent_mm())
    c = o + e / 2
    entry, target = c.copy(), c.copy()
    entry[axis], target[axis] = o[axis] - 1.0, o[axis] + e[axis] + 1.0
    return ScrewPath(tuple(entry), tuple(target))


@pytest.mark.parametrize("axis", [2, 0])
def test_ciclope_trabecular_cube_has_no_cortex_and_no_stop(ciclope_volume, axis):
    """Anatomist: trabecular bone only (BV/TV about 0.1-0.3), no cortex on any side."""
    index = CloudIndex(volume_to_cloud(ciclope_volume))
    r, verdict = _run(index, _through_cube(ciclope_volume, axis))
    assert _kinds(r) == ["cancellous"]
    assert 0.1 <= r.layers[0].bvtv <= 0.3
    assert r.layers[0].thickness_mm == pytest.approx(3.9, abs=0.15)  # the 3.9 mm cube
    assert r.boundaries.found == ()
    assert r.key.f_peak1 is None
    assert r.key.f_peak2 is None
    assert r.thresholds is None
    assert 0.5 <= r.key.f_s <= 5.0
    assert r.force_n.max() < 5.0, "no cortical peak in trabecular bone"
    assert not verdict.stop_feasible
    assert any("No cortex" in s for s in verdict.reasons)
    assert any("No cortical bone" in w for w in r.warnings)


def test_ciclope_at_two_voxel_sizes_gives_the_same_forces(ciclope_volume):
    """Item 4: 19.5 um and mean-pooled 2x (39 um): peak and mean thrust within 10 %."""
    data = np.asarray(ciclope_volume.data, dtype=np.float32)
    n = data.shape[0] // 2
    pooled = data[: 2 * n, : 2 * n, : 2 * n].reshape(n, 2, n, 2, n, 2).mean(axis=(1, 3, 5))
    half = 0.0195 / 2
    coarse = volume_from_array(
        pooled, spacing_mm=0.039, origin_mm=tuple(o + half for o in ciclope_volume.origin_mm)
    )
    for axis in (2, 0):
        out = []
        for vol in (ciclope_volume, coarse):
            r = simulate(CloudIndex(volume_to_cloud(vol)), _through_cube(ciclope_volume, axis))
            bone = r.tip_layer > 0
            out.append((float(r.force_n.max()), float(r.force_n[bone].mean())))
        print(axis, out)
        (p1, m1), (p2, m2) = out
        assert p2 == pytest.approx(p1, rel=0.10)
        assert m2 == pytest.approx(m1, rel=0.10)


# --- Bonelab test25a: a 0.85 mm cube of cancellous bone, smaller than the drill -------------


def test_bonelab_cube_smaller_than_the_drill_is_not_a_layer():
    """Anatomist: trabecular bone; but the sample (0.85 mm) is far narrower than a 3 mm drill."""
    volume = load_scan(shared_data("bonelab_test25a", "test25a.nii"))
    cloud = volume_to_cloud(volume)
    assert cloud.calibration is not None
    # binary {0, 127}: Otsu's classes are exactly the two phases, phi is 0 or 1
    assert (cloud.calibration.low, cloud.calibration.high) == (0.0, 127.0)
    assert np.all(cloud.weights == 1.0)
    o, e = np.array(volume.origin_mm), np.array(volume.extent_mm())
    c = o + e / 2
    path = ScrewPath(tuple(c - [0, 0, e[2] / 2 + 0.3]), tuple(c + [0, 0, e[2] / 2 + 0.3]))
    r, verdict = _run(CloudIndex(cloud), path)
    assert r.layers == ()
    assert r.boundaries.found == ()
    assert r.force_n.max() < 1.0
    assert any("traces of bone" in w for w in r.warnings)
    assert not verdict.stop_feasible
    # a drill narrower than the sample sees single trabeculae: the model says so
    r_small = simulate(CloudIndex(cloud), path, drill=Drill(diameter_mm=0.5))
    assert any("single trabecula" in w for w in r_small.warnings)


# --- clinical CT of both lower legs (0.84 x 0.84 x 3 mm, HU) ----------------------------------


@pytest.fixture(scope="module")
def ct_index() -> CloudIndex:
    volume = load_scan(shared_data("bonelab_clinicalCT_lowerleg"))
    cloud = volume_to_cloud(volume)
    assert cloud.calibration is not None
    assert cloud.calibration.units == "HU"
    return CloudIndex(cloud)


TIBIA_PATHS = {
    # Left tibia mid-shaft (x -137..-113 mm, y 56..82 mm on this slice): medio-lateral at
    # three heights through the canal, and one antero-posterior.
    "left ML y=70": ((-150.0, 70.0), (-100.0, 70.0)),
    "left ML y=74": ((-150.0, 74.0), (-100.0, 74.0)),
    "left AP x=-125": ((-125.0, 45.0), (-125.0, 95.0)),
    # Right tibia (x 81..103 mm).
    "right ML y=72": ((70.0, 72.0), (115.0, 72.0)),
}


@pytest.mark.parametrize("name", list(TIBIA_PATHS))
def test_clinical_ct_tibia_cortex_canal_cortex_with_defaults(ct_index, name):
    """Anatomist: tibial shaft = cortex 2-6 mm, medullary canal (marrow, BV/TV ~0) 10-16 mm
    wide, cortex 2-6 mm. The stop in the second cortex must be feasible with a margin."""
    (x0, y0), (x1, y1) = TIBIA_PATHS[name]
    path = ScrewPath((x0, y0, CT_SLICE_Z_MM), (x1, y1, CT_SLICE_Z_MM))
    r, verdict = _run(ct_index, path)
    assert r.step_mm == pytest.approx(0.84)  # one pixel along the path, from the scan
    assert r.w_seg_mm == pytest.approx(1.68)
    assert not any("aliases" in w for w in r.warnings)
    kinds = _kinds(r)
    assert kinds[0] == "cortical", kinds
    assert kinds[2] == "cortical", kinds
    assert kinds[1] in ("marrow", "cancellous")
    assert r.layers[1].bvtv < 0.15, "the canal holds almost no bone"
    assert r.boundaries.found == ("B1", "B2", "B3", "B4")
    assert 2.0 <= r.key.h_p1 <= 6.0
    assert 10.0 <= r.key.h_s <= 16.0
    assert 2.0 <= r.key.h_p2 <= 6.0
    assert 5.0 <= r.key.f_peak1 <= 40.0
    assert 5.0 <= r.key.f_peak2 <= 40.0
    assert 0.3 <= r.key.f_s <= 5.0, "f_s from the canal (the shoulder still cuts cortex 1)"
    assert verdict.stop_feasible, verdict.reasons
    assert r.boundaries.B3 < verdict.stop_depth_mm < r.boundaries.B4
    assert verdict.margin_to_far_surface_mm >= 1.0


@pytest.mark.parametrize("ends", [((-162.0, 92.0), (-140.0, 92.0)), ((103.0, 95.0), (125.0, 95.0))])
def test_clinical_ct_fibula_cortex_too_thin_for_the_scan_is_refused(ct_index, ends):
    """Anatomist: the fibula has a thin cortex (~1-2 mm) round a small canal. At 0.84 mm
    pixels and 3 mm slices it blurs below the cortical level: the model must say it cannot
    see a cortex, and refuse the stop, rather than invent layers."""
    (x0, y0), (x1, y1) = ends
    r, verdict = _run(ct_index, ScrewPath((x0, y0, CT_SLICE_Z_MM), (x1, y1, CT_SLICE_Z_MM)))
    assert r.layers, "the fibula is bone"
    assert "cortical" not in _kinds(r)
    assert r.boundaries.found == ()
    assert not verdict.stop_feasible
    assert any("coarse" in w for w in r.warnings)


def test_clinical_ct_path_between_the_legs_meets_no_bone(ct_index):
    path = ScrewPath((-40.0, 70.0, CT_SLICE_Z_MM), (40.0, 70.0, CT_SLICE_Z_MM))
    r, verdict = _run(ct_index, path)
    assert r.layers == ()
    assert np.all(r.force_n == 0)
    assert not verdict.stop_feasible
    assert any("does not meet bone" in s for s in verdict.reasons)


def test_clinical_ct_path_ending_in_the_canal_has_one_cortex(ct_index):
    path = ScrewPath((-150.0, 74.0, CT_SLICE_Z_MM), (-125.0, 74.0, CT_SLICE_Z_MM))
    r, verdict = _run(ct_index, path, overrun_mm=0.0)
    assert _kinds(r) == ["cortical"]
    assert r.boundaries.found == ("B1", "B2")
    assert not verdict.stop_feasible
