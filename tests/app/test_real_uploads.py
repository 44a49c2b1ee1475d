"""Upload -> plan -> simulate on the real scans of ../shared/data (skipped when absent)."""

from __future__ import annotations

import io
import zipfile
from pathlib import Path

import pytest
from fastapi.testclient import TestClient

from app.main import create_app
from tests.app.conftest import AUTH, make_settings
from tests.conftest import shared_data


@pytest.fixture(scope="module")
def big_client(tmp_path_factory: pytest.TempPathFactory):
    with TestClient(
        create_app(make_settings(tmp_path_factory.mktemp("real"), max_upload_mb=200))
    ) as c:
        c.headers.update(AUTH)
        yield c


def _zip(folder: Path, pattern: str) -> bytes:
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", zipfile.ZIP_DEFLATED) as zf:
        for f in sorted(folder.glob(pattern)):
            zf.write(f, f.name)
    return buf.getvalue()


def _plan_and_simulate(client, scan_id, entry, target, **simulation):
    body = {"scan_id": scan_id, "entry_mm": entry, "target_mm": target}
    if simulation:
        body["simulation"] = simulation
    r = client.post("/api/plans", json=body)
    assert r.status_code == 201, r.text
    r = client.post(f"/api/plans/{r.json()['id']}/simulate")
    assert r.status_code == 200, r.text
    return r.json()


def test_clinical_ct_zip_upload_plan_simulate(big_client):
    data = _zip(shared_data("bonelab_clinicalCT_lowerleg"), "*.DCM")
    r = big_client.post("/api/scans", files={"file": ("lowerleg.zip", data)})
    assert r.status_code == 201, r.text
    scan = r.json()
    assert scan["units"] == "HU"
    assert scan["spacing_mm"] == pytest.approx([0.84, 0.84, 3.0], abs=0.01)
    sim = _plan_and_simulate(
        big_client,
        scan["id"],
        [-150.0, 75.0, -1381.9],
        [-100.0, 75.0, -1381.9],
        step_mm=1.0,
        w_seg_mm=2.0,
    )
    b = sim["boundaries_mm"]
    assert all(b[k] is not None for k in ("B1", "B2", "B3", "B4")), b
    assert 1.0 <= sim["key_parameters"]["h_p1"] <= 10.0


def test_ciclope_tiff_slices_zip_upload_plan_simulate(big_client):
    data = _zip(shared_data("ciclope_LHDL_3155_D_4_bc", "cropped"), "*.tif")
    r = big_client.post(
        "/api/scans", files={"file": ("ciclope.zip", data)}, data={"spacing_mm": "0.0195"}
    )
    assert r.status_code == 201, r.text
    scan = r.json()
    assert scan["spacing_mm"] == pytest.approx([0.0195] * 3)
    lo, hi = scan["bounds_mm"]
    mid = [(a + b) / 2 for a, b in zip(lo, hi, strict=True)]
    # trabecular bone only (no cortex): a path through the cube finds no cortical layer, no
    # boundary, no cortical peak, and its automatic stop cannot be armed (issue 11)
    sim = _plan_and_simulate(
        big_client,
        scan["id"],
        [mid[0], mid[1], lo[2] - 0.5],
        [mid[0], mid[1], hi[2] + 0.5],
        step_mm=0.05,
    )
    assert len(sim["force_N"]) == len(sim["depth_mm"])
    assert [layer["kind"] for layer in sim["layers"]] == ["cancellous"]
    assert 0.1 <= sim["layers"][0]["bvtv"] <= 0.3
    assert all(v is None for v in sim["boundaries_mm"].values()), sim["boundaries_mm"]
    assert sim["key_parameters"]["f_peak1"] is None
    assert sim["key_parameters"]["f_peak2"] is None
    assert 0.5 <= sim["key_parameters"]["f_s"] <= 5.0
    assert max(sim["force_N"]) < 5.0
    assert sim["safety"]["stop_feasible"] is False
    assert sim["safety"]["reasons"]
    assert any("No cortical bone" in w for w in sim["warnings"])
