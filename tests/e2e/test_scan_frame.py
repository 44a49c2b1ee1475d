"""Issue 13 on the page: each scan shows its frame (frame_source and patient_T_image) on the scan
list and on its slices view, and a scan whose frame is only assumed carries the plain warning
that left/right and the patient axes are not known from the file. Real files: the shared
NIfTI (test25a.nii, RAS sform) and the clinical CT's DICOM slices; the phantom is assumed."""

from __future__ import annotations

import io
import json
import zipfile
from pathlib import Path
from typing import Any

import httpx
import numpy as np

from tests.conftest import TEST_DATA

LPS_FROM_RAS = np.diag([-1.0, -1.0, 1.0, 1.0])


def _upload(api: httpx.Client, name: str, data: bytes) -> dict[str, Any]:
    r = api.post("/api/scans", files={"file": (name, data)})
    assert r.status_code == 201, r.text
    return r.json()


def _dicom_zip() -> bytes:
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w") as zf:
        for f in sorted((TEST_DATA / "clinicalct_3slices").iterdir()):
            if f.suffix.lower() == ".dcm":
                zf.write(f, f.name)
    return buf.getvalue()


def _row(page: Any, scan_id: str) -> Any:
    return page.locator(f"#scans-list tr[data-scan-id='{scan_id}']")


def test_scan_list_and_slices_show_the_frame_and_warn_when_it_is_assumed(
    page: Any, api: httpx.Client, phantom: dict[str, Any], artifacts: Path
) -> None:
    import nibabel as nib

    nifti = _upload(api, "test25a.nii", (TEST_DATA / "test25a.nii").read_bytes())
    dicom = _upload(api, "ct.zip", _dicom_zip())
    assert (nifti["frame_source"], dicom["frame_source"]) == ("nifti", "dicom")
    assert phantom["frame_source"] == "assumed"

    # the NIfTI's frame, by nibabel's own affine: image mm (origin + voxel * spacing) -> LPS
    img: Any = nib.load(TEST_DATA / "test25a.nii")
    affine = np.asarray(img.affine)
    voxels = np.array([[0, 0, 0], [12, 12, 0], [24, 3, 17]], dtype=float)
    image_mm = np.asarray(nifti["origin_mm"]) + voxels * np.asarray(nifti["spacing_mm"])
    lps_expected = (LPS_FROM_RAS @ affine @ np.c_[voxels, np.ones(3)].T).T[:, :3]

    page.goto("/#/scans")
    page.wait_for_selector(f"#scans-list tr[data-scan-id='{nifti['id']}']")
    for scan in (nifti, dicom, phantom):
        cell = _row(page, scan["id"]).locator(".scan-frame")
        assert cell.get_attribute("data-frame-source") == scan["frame_source"]
        shown = np.asarray(
            json.loads(cell.locator("table.frame-matrix").get_attribute("data-matrix"))
        )
        np.testing.assert_allclose(shown, scan["patient_T_image"], atol=1e-12)
        if scan is nifti:
            lps_page = (shown @ np.c_[image_mm, np.ones(3)].T).T[:, :3]
            np.testing.assert_allclose(lps_page, lps_expected, atol=1e-3)
    # only the assumed frame carries the warning, in plain words
    assert _row(page, nifti["id"]).locator(".frame-warning").count() == 0
    assert _row(page, dicom["id"]).locator(".frame-warning").count() == 0
    phantom_row = _row(page, phantom["id"])
    assert "assumed" in phantom_row.locator(".scan-frame .tag").inner_text()
    assert phantom_row.locator(".frame-warning").is_visible()
    warning = phantom_row.locator(".frame-warning").inner_text().lower()
    for words in ("left and right", "not known", "3d slicer", "openigtlink", "identity"):
        assert words in warning, words
    page.screenshot(path=artifacts / "scan-frames-list.png", full_page=True)

    # the slices view of each scan: the frame card, and the warning above the slices if assumed
    page.goto(f"/#/scans/{phantom['id']}/slices")
    page.wait_for_selector("#slices-frame")
    assert page.get_attribute("#slices-frame", "data-frame-source") == "assumed"
    assert "left and right" in page.inner_text("#slices-frame-warning")
    assert "assumed" in page.inner_text("#slices-frame-tag")
    page.goto(f"/#/scans/{nifti['id']}/slices")
    page.wait_for_selector("#slices-frame[data-frame-source='nifti']")
    assert page.locator("#slices-frame-warning").count() == 0
    assert page.inner_text("#slices-frame-tag") == "frame: nifti"
    shown = json.loads(page.get_attribute("#slices-frame table.frame-matrix", "data-matrix"))
    np.testing.assert_allclose(shown, nifti["patient_T_image"], atol=1e-12)
    assert "NIfTI" in page.inner_text("#slices-frame")
    page.screenshot(path=artifacts / "scan-frame-slices-nifti.png", full_page=True)
