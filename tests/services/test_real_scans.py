"""The core on real bone scans (see tests/data/README.md and ../shared/data/README.md)."""

import pytest

from services.force import simulate
from services.geometry import Drill, ScrewPath
from services.path import CloudIndex
from services.scan import load_scan, volume_to_cloud
from tests.conftest import TEST_DATA, shared_data


def test_clinical_ct_path_across_the_tibia_finds_both_cortices():
    """A medio-lateral path across the left tibia's shaft (slice z = -1381.9 mm)."""
    volume = load_scan(shared_data("bonelab_clinicalCT_lowerleg"))
    cloud = volume_to_cloud(volume)
    index = CloudIndex(cloud)
    path = ScrewPath((-150.0, 75.0, -1381.9), (-100.0, 75.0, -1381.9))
    # 0.84 mm pixels: the step and the segmentation window follow the scan's resolution
    r = simulate(index, path, drill=Drill(diameter_mm=3.0), step_mm=0.5, w_seg_mm=1.0)
    print(r.boundaries, r.key)
    assert r.boundaries.found == ("B1", "B2", "B3", "B4")
    assert 1.0 <= r.key.h_p1 <= 10.0
    assert 1.0 <= r.key.h_p2 <= 10.0
    assert 5.0 <= r.key.h_s <= 25.0, "the medullary canal lies between the cortices"
    assert r.key.f_peak1 > r.key.f_s


def test_qim3d_bone_path_meets_one_cortex_and_reports_no_second():
    volume = load_scan(TEST_DATA / "bone_128x128x128.tif", spacing_mm=0.05)
    index = CloudIndex(volume_to_cloud(volume))
    path = ScrewPath((0.0, 4.0, 3.2), (6.3, 4.0, 3.2))
    r = simulate(index, path, drill=Drill(diameter_mm=1.5), overrun_mm=0.0)
    print(r.boundaries, r.key)
    assert r.boundaries.found == ("B1", "B2")
    assert r.key.h_p1 == pytest.approx(2.4, abs=0.5)
    assert r.key.f_peak2 is None
    assert r.thresholds is None
    assert any("B3, B4" in w for w in r.warnings)
