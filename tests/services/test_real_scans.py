"""The core on real bone scans (see tests/data/README.md and ../shared/data/README.md)."""

import pytest

from services.force import simulate
from services.geometry import Drill, ScrewPath
from services.path import CloudIndex
from services.scan import load_scan, volume_to_cloud
from tests.conftest import TEST_DATA, shared_data


@pytest.fixture(scope="module")
def ct_index() -> CloudIndex:
    return CloudIndex(volume_to_cloud(load_scan(shared_data("bonelab_clinicalCT_lowerleg"))))


@pytest.mark.parametrize("y_mm", [72.0, 74.0, 75.0, 76.0])
def test_clinical_ct_path_across_the_tibia_finds_both_cortices(ct_index, y_mm):
    """Medio-lateral paths across the left tibia's shaft (slice z = -1381.9 mm)."""
    index = ct_index
    path = ScrewPath((-150.0, y_mm, -1381.9), (-100.0, y_mm, -1381.9))
    # 0.84 mm pixels: a step no finer than a pixel and a window of about two (a finer step
    # aliases the pixel rows, see simulate's warning)
    r = simulate(index, path, drill=Drill(diameter_mm=3.0), step_mm=1.0, w_seg_mm=2.0)
    print(y_mm, r.boundaries, r.key)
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
