"""The scans router (app/api/scans.py): the phantom, uploads of every format and their refusals,
the stored scan after a restart. Moved from tests/app/test_api.py."""

from __future__ import annotations

import io
import zipfile
from pathlib import Path

import numpy as np
import pytest
from fastapi.testclient import TestClient

from app.main import create_app
from tests.app.conftest import AUTH, make_settings
from tests.conftest import TEST_DATA


def test_phantom_scan_metadata_and_points(client, phantom_scan):
    s = phantom_scan
    assert s["kind"] == "phantom"
    assert s["n_points"] > 500_000
    assert s["spacing_mm"] == [0.05, 0.05, 0.05]
    np.testing.assert_allclose(s["ground_truth"]["offsets_mm"], [0, 1.5, 5.5, 7.0])
    assert client.get(f"/api/scans/{s['id']}").json()["n_points"] == s["n_points"]
    assert [x["id"] for x in client.get("/api/scans").json()] == [s["id"]]
    pts = client.get(f"/api/scans/{s['id']}/points", params={"max_points": 5000}).json()
    assert pts["n_total"] == s["n_points"]
    assert len(pts["points_mm"]) == len(pts["density"]) == 5000
    lo, hi = np.array(s["bounds_mm"])
    p = np.array(pts["points_mm"])
    assert np.all(p >= lo - 1e-3)
    assert np.all(p <= hi + 1e-3)


def _upload(client, name, data, **form):
    return client.post("/api/scans", files={"file": (name, data)}, data=form)


def test_upload_tiff_nifti_npy_and_ply(client, tmp_path):
    tif = (TEST_DATA / "bone_128x128x128.tif").read_bytes()
    r = _upload(client, "bone.tif", tif, spacing_mm="0.05")
    assert r.status_code == 201, r.text
    assert r.json()["spacing_mm"] == [0.05, 0.05, 0.05]
    # bone fractions (spec 11): voxels are kept from phi 0.1 up, so the lowest grey value kept
    # lies between the background and Otsu's split of this crop (121)
    assert 10.0 < r.json()["threshold"] < 121.0
    r = _upload(client, "cube.nii", (TEST_DATA / "test25a.nii").read_bytes())
    assert r.status_code == 201, r.text
    np.testing.assert_allclose(r.json()["spacing_mm"], [0.034] * 3, rtol=1e-3)
    vol = np.zeros((10, 12, 14), dtype=np.uint16)
    vol[3:7] = 1000
    buf = io.BytesIO()
    np.save(buf, vol)
    r = _upload(client, "v.npy", buf.getvalue(), spacing_mm="0.1,0.2,0.3", threshold="500")
    assert r.status_code == 201, r.text
    assert r.json()["n_points"] == 4 * 12 * 14
    np.testing.assert_allclose(r.json()["bounds_mm"], [[0.0, 0.0, 0.9], [1.3, 2.2, 1.8]], atol=1e-6)
    ply = (
        "ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nproperty float y\n"
        "property float z\nend_header\n0 0 0\n1 0 0\n0 1 0\n"
    )
    r = _upload(client, "c.ply", ply.encode(), point_volume_mm3="0.001")
    assert r.status_code == 201, r.text
    assert r.json()["kind"] == "cloud"
    assert r.json()["n_points"] == 3


def test_upload_dicom_zip(client):
    folder = TEST_DATA / "clinicalct_3slices"
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w") as zf:
        for f in sorted(folder.iterdir()):
            if f.suffix.lower() == ".dcm":
                zf.write(f, f.name)
    r = _upload(client, "ct.zip", buf.getvalue())
    assert r.status_code == 201, r.text
    out = r.json()
    np.testing.assert_allclose(out["spacing_mm"], [0.84, 0.84, 3.0], atol=0.01)
    assert out["threshold"] > 100


def _files_in(data_dir: Path) -> set[str]:
    return {str(p.relative_to(data_dir)) for p in (data_dir / "scans").rglob("*")}


@pytest.mark.parametrize(
    ("name", "data", "form", "code", "word"),
    [
        ("empty.tif", b"", {}, 400, "empty"),
        ("bad.tif", b"II*\x00garbage", {"spacing_mm": "0.05"}, 400, "tif"),
        ("v.npy", b"\x93NUMPY\x01\x00", {"spacing_mm": "0.05"}, 400, "npy"),
        ("v.exe", b"MZ....", {}, 415, "extension"),
        ("v.npy", b"x", {"spacing_mm": "a,b"}, 422, "spacing_mm"),
        ("v.npy", b"x", {"spacing_mm": "0,0.1,0.1"}, 400, "spacing"),
    ],
)
def test_bad_uploads_are_refused_and_leave_nothing(client, data_dir, name, data, form, code, word):
    before = _files_in(data_dir)
    n_before = len(client.get("/api/scans").json())
    r = _upload(client, name, data, **form)
    assert r.status_code == code, r.text
    assert word in r.json()["detail"].lower()
    assert _files_in(data_dir) == before
    assert len(list((data_dir / "tmp").iterdir())) == 0
    assert len(client.get("/api/scans").json()) == n_before


def test_pickled_npy_is_never_unpickled(client):
    buf = io.BytesIO()
    np.save(buf, np.array([{"evil": 1}], dtype=object), allow_pickle=True)
    r = _upload(client, "evil.npy", buf.getvalue(), spacing_mm="0.1")
    assert r.status_code == 400
    assert "pickle" in r.json()["detail"].lower() or "object" in r.json()["detail"].lower()


def test_oversize_upload_is_413(tmp_path):
    with TestClient(create_app(make_settings(tmp_path, max_upload_mb=1))) as c:
        c.headers.update(AUTH)
        r = _upload(c, "big.npy", b"\0" * (2 * 1024 * 1024), spacing_mm="0.1")
        assert r.status_code == 413
        assert "limit" in r.json()["detail"]


def test_restart_keeps_scans_and_uses_the_cached_index(data_dir, phantom_scan, plan, client):
    """A second app on the same data directory serves the stored scan without rebuilding."""
    with TestClient(create_app(make_settings(data_dir))) as c2:
        c2.headers.update(AUTH)
        r = c2.post(f"/api/plans/{plan['id']}/simulate")
        assert r.status_code == 200
        assert r.json()["boundaries_mm"] == plan["simulation_summary"]["boundaries_mm"]
