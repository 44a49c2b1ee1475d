"""Every api.md route through TestClient(create_app(...)), with its error cases."""

from __future__ import annotations

import io
import json
import zipfile
from pathlib import Path

import numpy as np
import pytest
from fastapi.testclient import TestClient

from app.main import create_app
from tests.app.conftest import AUTH, TOKEN, make_settings
from tests.conftest import TEST_DATA


def test_health_needs_no_token(client):
    r = client.get("/api/health", headers={"Authorization": ""})
    assert r.status_code == 200
    assert r.json()["status"] == "ok"


@pytest.mark.parametrize(
    ("method", "path"),
    [
        ("get", "/api/scans"),
        ("post", "/api/scans/phantom"),
        ("get", "/api/plans"),
        ("post", "/api/registration"),
        ("get", "/api/runs/x"),
    ],
)
def test_token_missing_401_wrong_403(client, method, path):
    r = getattr(client, method)(path, headers={"Authorization": ""})
    assert r.status_code == 401
    assert "bearer" in r.json()["detail"].lower()
    r = getattr(client, method)(path, headers={"Authorization": "Bearer wrong"})
    assert r.status_code == 403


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


def test_plan_simulate_and_key_parameters(client, plan):
    assert plan["drill"]["diameter_mm"] == 3.0
    assert plan["recognition"]["stop_at"] == 4
    summ = plan["simulation_summary"]
    np.testing.assert_allclose(
        [summ["boundaries_mm"][b] for b in ("B1", "B2", "B3", "B4")],
        [1.0, 2.5, 6.5, 8.0],
        atol=0.15,
    )
    r = client.post(f"/api/plans/{plan['id']}/simulate")
    assert r.status_code == 200
    sim = r.json()
    assert len(sim["depth_mm"]) == len(sim["force_N"]) == len(sim["density"])
    assert sim["key_parameters"]["f_peak1"] > sim["key_parameters"]["f_s"] > 0
    assert all(sim["predicted_switch_mm"][k] is not None for k in ("P_s2", "P_s3", "P_s4", "P_s5"))
    assert sim["thresholds"]["f_th1"] == pytest.approx(sim["key_parameters"]["f_s"])
    assert sim["K_area_N_mm2"]["K_p1"] == pytest.approx(0.0049 * 0.05 / 0.05**3)
    # overrides apply to the call only
    r = client.post(f"/api/plans/{plan['id']}/simulate", json={"drill": {"diameter_mm": 2.0}})
    assert r.json()["key_parameters"]["f_peak1"] < sim["key_parameters"]["f_peak1"]
    assert client.get(f"/api/plans/{plan['id']}").json()["drill"]["diameter_mm"] == 3.0


def test_force_plot_png_and_svg(client, plan):
    r = client.get(f"/api/plans/{plan['id']}/force.png")
    assert r.status_code == 200
    assert r.headers["content-type"] == "image/png"
    assert r.content[:8] == b"\x89PNG\r\n\x1a\n"
    r = client.get(f"/api/plans/{plan['id']}/force.svg")
    assert r.headers["content-type"].startswith("image/svg+xml")
    assert b"thrust force (N)" in r.content


def test_unknown_ids_are_404(client):
    for path in (
        "/api/scans/nope",
        "/api/plans/nope",
        "/api/runs/nope",
        "/api/plans/nope/force.png",
    ):
        r = client.get(path)
        assert r.status_code == 404, path
        assert "nope" in r.json()["detail"]
    r = client.post(
        "/api/plans", json={"scan_id": "nope", "entry_mm": [0, 0, 0], "target_mm": [0, 0, 1]}
    )
    assert r.status_code == 404


@pytest.mark.parametrize(
    ("body", "word"),
    [
        ({"entry_mm": [0, 0], "target_mm": [0, 0, 1]}, "entry_mm"),
        (
            {"entry_mm": [0, 0, 0], "target_mm": [0, 0, 1], "drill": {"diameter_mm": -1}},
            "diameter_mm",
        ),
        ({"entry_mm": [0, 0, 0], "target_mm": [0, 0, 1], "recognition": {"stop_at": 2}}, "stop_at"),
        ({"entry_mm": [0, 0, 0], "target_mm": [0, 0, 1], "bogus": 1}, "bogus"),
        ({"entry_mm": [1, 1, 1], "target_mm": [1, 1, 1]}, "coincide"),
    ],
)
def test_bad_plan_bodies_are_422(client, phantom_scan, body, word):
    r = client.post("/api/plans", json={"scan_id": phantom_scan["id"], **body})
    assert r.status_code == 422, r.text
    assert word in r.json()["detail"]


def test_nan_in_json_is_refused(client, phantom_scan):
    sid = phantom_scan["id"]
    text = f'{{"scan_id": "{sid}", "entry_mm": [NaN, 0, 0], "target_mm": [0, 0, 1]}}'
    r = client.post("/api/plans", content=text, headers={"content-type": "application/json"})
    assert r.status_code == 422


def test_export_import_round_trip(client, plan, data_dir):
    doc = client.get(f"/api/plans/{plan['id']}/export")
    assert doc.status_code == 200
    assert "attachment" in doc.headers["content-disposition"]
    d = doc.json()
    assert d["format"] == "bonedrill-plan"
    assert d["version"] == 2  # material in K_area
    assert d["scan"]["sha256"] == client.get(f"/api/scans/{plan['scan_id']}").json()["sha256"]
    # importing where the same plan exists answers it, storing nothing
    n_plans = len(client.get("/api/plans").json())
    r = client.post("/api/plans/import", json=d)
    assert r.status_code == 200, r.text
    assert r.json()["id"] == plan["id"]
    assert len(client.get("/api/plans").json()) == n_plans
    # into a fresh server holding the same scan: identical once exported again
    other = data_dir.parent / (data_dir.name + "-import")
    with TestClient(create_app(make_settings(other))) as c2:
        c2.headers.update(AUTH)
        s2 = c2.post("/api/scans/phantom", json={"seed": 1, "lateral_mm": 6.0}).json()
        d2 = json.loads(json.dumps(d))
        d2["plan"]["scan_id"] = s2["id"]
        d2["scan"]["id"] = s2["id"]
        r = c2.post("/api/plans/import", json=d2)
        assert r.status_code == 201, r.text
        again = c2.get(f"/api/plans/{d['plan']['id']}/export").json()
        assert again == d2
        # a scan whose checksum no scan here has is refused, naming it
        c2.post("/api/scans/phantom", json={"seed": 2, "lateral_mm": 4.0})
        d3 = json.loads(json.dumps(d2))
        d3["scan"]["sha256"] = "ab" * 32
        d3["plan"]["id"] = "0123456789abcdef" * 2  # a valid new id (import checks its form)
        r = c2.post("/api/plans/import", json=d3)
        assert r.status_code == 409
        assert "abababababab" in r.json()["detail"]
        assert d3["scan"]["name"] in r.json()["detail"]


def test_identify_json_and_csv(client, plan):
    sim = client.post(f"/api/plans/{plan['id']}/simulate").json()
    # a "measured" curve from a known material, simulated on the same path
    true = {"K_p1": 0.0045, "K_s": 0.004, "K_p2": 0.005, "E_p1": 0.1, "E_p2": 0.4}
    truth = client.post(f"/api/plans/{plan['id']}/simulate", json={"material": true}).json()
    r = client.post(
        f"/api/plans/{plan['id']}/identify",
        json={"depth_mm": truth["depth_mm"], "force_N": truth["force_N"]},
    )
    assert r.status_code == 200, r.text
    fit = r.json()
    assert fit["converged"]
    for k, v in true.items():
        assert fit["material"][k] == pytest.approx(v, rel=0.01), k
    assert fit["layers"]["cancellous"]["n"] > 20
    csv = "depth_mm,force_n\n" + "\n".join(
        f"{d},{f}" for d, f in zip(truth["depth_mm"], truth["force_N"], strict=True)
    )
    r = client.post(
        f"/api/plans/{plan['id']}/identify",
        files={"file": ("curve.csv", csv.encode(), "text/csv")},
    )
    assert r.status_code == 200, r.text
    assert r.json()["material"]["K_s"] == pytest.approx(true["K_s"], rel=0.01)
    bad = client.post(
        f"/api/plans/{plan['id']}/identify", files={"file": ("c.csv", b"a,b\n1,2\n", "text/csv")}
    )
    assert bad.status_code == 422
    mismatch = client.post(
        f"/api/plans/{plan['id']}/identify", json={"depth_mm": [0, 1, 2], "force_N": [0, 1]}
    )
    assert mismatch.status_code == 422
    assert "force_N" in mismatch.json()["detail"]
    assert len(sim["depth_mm"]) > 100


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


def test_openapi_documents_every_route(client):
    spec = client.get("/openapi.json").json()
    paths = spec["paths"]
    for p in (
        "/api/health",
        "/api/scans",
        "/api/scans/phantom",
        "/api/scans/{scan_id}",
        "/api/scans/{scan_id}/points",
        "/api/plans",
        "/api/plans/{plan_id}",
        "/api/plans/{plan_id}/simulate",
        "/api/plans/{plan_id}/force.png",
        "/api/plans/{plan_id}/identify",
        "/api/plans/{plan_id}/export",
        "/api/plans/import",
        "/api/registration",
        "/api/plans/{plan_id}/demo-run",
        "/api/plans/{plan_id}/runs",
        "/api/runs/{run_id}",
    ):
        assert p in paths, p
    assert "HTTPBearer" in spec["components"]["securitySchemes"]


def test_restart_keeps_scans_and_uses_the_cached_index(data_dir, phantom_scan, plan, client):
    """A second app on the same data directory serves the stored scan without rebuilding."""
    with TestClient(create_app(make_settings(data_dir))) as c2:
        c2.headers.update(AUTH)
        r = c2.post(f"/api/plans/{plan['id']}/simulate")
        assert r.status_code == 200
        assert r.json()["boundaries_mm"] == plan["simulation_summary"]["boundaries_mm"]


def test_websocket_token_checked(client, plan):
    from starlette.websockets import WebSocketDisconnect

    with (
        pytest.raises(WebSocketDisconnect),
        client.websocket_connect(f"/api/plans/{plan['id']}/live"),
    ):
        pass
    with (
        pytest.raises(WebSocketDisconnect),
        client.websocket_connect(f"/api/plans/{plan['id']}/live?token=wrong"),
    ):
        pass
    with client.websocket_connect(f"/api/plans/{plan['id']}/live?token={TOKEN}") as ws:
        ws.send_json({"t": 0.0, "depth_mm": -1.0, "wrench": [0, 0, 0, 0, 0, 0]})
        assert ws.receive_json()["state"] == 1


def test_demo_run_rate_is_bounded(client, plan):
    r = client.post(f"/api/plans/{plan['id']}/demo-run", json={"rate_hz": 20000, "speed": 100})
    assert r.status_code == 422
    assert "rate_hz x speed" in r.json()["detail"]
