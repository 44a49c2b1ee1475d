"""Plans that travel (issue 15 item 4): import by the scan's checksum on any installation,
copies and repeats, rename and delete of scans and plans, and the scans' DICOM study data."""

from __future__ import annotations

import io
import json
import zipfile
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from fastapi.testclient import TestClient

import app.store as store_module
from app.db import RunRow
from app.main import create_app
from app.store import NotFound, new_id
from tests.app.conftest import AUTH, TOKEN, make_settings
from tests.conftest import TEST_DATA

PHANTOM = {"seed": 1, "lateral_mm": 6.0}


def _client(data_dir: Path, *, raise_server_exceptions: bool = True, **kw: Any) -> TestClient:
    c = TestClient(
        create_app(make_settings(data_dir, **kw)), raise_server_exceptions=raise_server_exceptions
    )
    c.headers.update(AUTH)
    return c


@pytest.fixture(scope="module")
def home(tmp_path_factory: pytest.TempPathFactory) -> Iterator[TestClient]:
    with _client(tmp_path_factory.mktemp("home")) as c:
        yield c


@pytest.fixture(scope="module")
def away(tmp_path_factory: pytest.TempPathFactory) -> Iterator[TestClient]:
    """A second installation: the same phantom is uploaded after another scan."""
    with _client(tmp_path_factory.mktemp("away")) as c:
        yield c


def _phantom(c: TestClient, **spec: Any) -> dict[str, Any]:
    r = c.post("/api/scans/phantom", json=PHANTOM | spec)
    assert r.status_code == 201, r.text
    return r.json()


def _plan(c: TestClient, scan: dict[str, Any], **extra: Any) -> dict[str, Any]:
    path = scan["ground_truth"]["default_path"]
    body = {
        "scan_id": scan["id"],
        "name": "left pedicle",
        "entry_mm": path["entry_mm"],
        "target_mm": path["target_mm"],
    } | extra
    r = c.post("/api/plans", json=body)
    assert r.status_code == 201, r.text
    return r.json()


def _export(c: TestClient, plan_id: str) -> dict[str, Any]:
    r = c.get(f"/api/plans/{plan_id}/export")
    assert r.status_code == 200, r.text
    return r.json()


def _without_ids_and_times(doc: dict[str, Any]) -> dict[str, Any]:
    out = json.loads(json.dumps(doc))
    for key in ("id", "scan_id", "created_at"):
        out["plan"].pop(key)
    out["scan"].pop("id")
    return out


@pytest.fixture(scope="module")
def exported(home: TestClient) -> dict[str, Any]:
    scan = _phantom(home)
    plan = _plan(home, scan, simulation={"a": 0.4, "step_mm": 0.1, "layer_rule": "tip"})
    return _export(home, plan["id"])


def test_import_on_another_installation_exports_identically(away, exported):
    other = _phantom(away, seed=2)  # another scan first: ids and order differ from home
    same = _phantom(away)
    assert same["sha256"] == exported["scan"]["sha256"]
    assert same["id"] != exported["scan"]["id"]
    r = away.post("/api/plans/import", json=exported)
    assert r.status_code == 201, r.text
    imported = r.json()
    assert imported["scan_id"] == same["id"]  # matched by checksum, not by id
    assert imported["scan_id"] != other["id"]
    again = _export(away, imported["id"])
    assert again["scan"]["id"] == same["id"]
    assert _without_ids_and_times(again) == _without_ids_and_times(exported)
    # the overrides travel with the plan, and its copy of the scan gives the same layers
    assert again["plan"]["simulation"]["step_mm"] == pytest.approx(0.1)
    assert again["plan"]["simulation"]["layer_rule"] == "tip"
    b = again["plan"]["simulation_summary"]["boundaries_mm"]
    assert all(isinstance(b[n], float) for n in ("B1", "B2", "B3", "B4"))
    assert b == exported["plan"]["simulation_summary"]["boundaries_mm"]


def test_importing_the_same_plan_again_answers_200_and_stores_nothing(away, exported):
    if not any(x["sha256"] == exported["scan"]["sha256"] for x in away.get("/api/scans").json()):
        _phantom(away)
    n_before = len(away.get("/api/plans").json())
    first = away.post("/api/plans/import", json=exported)  # 200 when the test above ran
    assert first.status_code in (200, 201), first.text
    r = away.post("/api/plans/import", json=exported)
    assert r.status_code == 200, r.text
    assert r.json()["id"] == exported["plan"]["id"]
    assert r.json() == first.json()
    stored = 1 if first.status_code == 201 else 0
    assert len(away.get("/api/plans").json()) == n_before + stored
    ids = [p["id"] for p in away.get("/api/plans").json()]
    assert ids.count(exported["plan"]["id"]) == 1


def test_import_on_its_own_installation_200_then_a_changed_copy_201(home, exported):
    r = home.post("/api/plans/import", json=exported)
    assert r.status_code == 200, r.text
    assert r.json()["id"] == exported["plan"]["id"]
    assert r.json()["scan_id"] == exported["scan"]["id"]

    changed = json.loads(json.dumps(exported))
    changed["plan"]["name"] = "left pedicle, revised"
    changed["plan"]["entry_mm"][0] += 0.5
    changed["plan"]["target_mm"][0] += 0.5
    r = home.post("/api/plans/import", json=changed)
    assert r.status_code == 201, r.text
    copy = r.json()
    assert copy["id"] != exported["plan"]["id"]
    assert copy["name"] == "left pedicle, revised"
    assert copy["entry_mm"][0] == pytest.approx(exported["plan"]["entry_mm"][0] + 0.5)
    original = home.get(f"/api/plans/{exported['plan']['id']}").json()
    assert original["name"] == "left pedicle"
    assert original["entry_mm"] == exported["plan"]["entry_mm"]


def test_import_without_the_scan_409_names_it(tmp_path, exported):
    with _client(tmp_path) as c:
        _phantom(c, seed=3)
        r = c.post("/api/plans/import", json=exported)
        assert r.status_code == 409
        detail = r.json()["detail"]
        assert exported["scan"]["name"] in detail
        assert exported["scan"]["sha256"][:12] in detail
        assert "upload" in detail
        assert c.get("/api/plans").json() == []

        no_sha = json.loads(json.dumps(exported))
        no_sha["scan"].pop("sha256")
        r = c.post("/api/plans/import", json=no_sha)
        assert r.status_code == 409
        assert "sha256" in r.json()["detail"]


# --- rename ---------------------------------------------------------------------------------


def test_rename_scan_and_plan(home):
    scan = _phantom(home)
    plan = _plan(home, scan)
    r = home.patch(f"/api/scans/{scan['id']}", json={"name": "  L4 vertebra  "})
    assert r.status_code == 200, r.text
    assert r.json()["name"] == "L4 vertebra"
    assert home.get(f"/api/scans/{scan['id']}").json()["name"] == "L4 vertebra"
    assert home.get(f"/api/scans/{scan['id']}").json()["sha256"] == scan["sha256"]

    r = home.patch(f"/api/plans/{plan['id']}", json={"name": "right pedicle"})
    assert r.status_code == 200, r.text
    got = home.get(f"/api/plans/{plan['id']}").json()
    assert got["name"] == "right pedicle"
    assert got["entry_mm"] == plan["entry_mm"]
    assert got["simulation_summary"] == plan["simulation_summary"]


@pytest.mark.parametrize(
    ("body", "word"),
    [
        ({"name": ""}, "name"),
        ({"name": "   "}, "empty"),
        ({}, "name"),
        ({"name": "x", "y": 1}, "y"),
    ],
)
def test_rename_refuses_bad_names(home, body, word):
    scans = home.get("/api/scans").json()
    scan = scans[0] if scans else _phantom(home)
    r = home.patch(f"/api/scans/{scan['id']}", json=body)
    assert r.status_code == 422
    assert word in r.json()["detail"]
    assert home.get(f"/api/scans/{scan['id']}").json()["name"] == scan["name"]


def test_rename_and_delete_unknown_ids_404(home):
    assert home.patch("/api/scans/nope", json={"name": "a"}).status_code == 404
    assert home.patch("/api/plans/nope", json={"name": "a"}).status_code == 404
    assert home.delete("/api/scans/nope").status_code == 404
    assert home.delete("/api/plans/nope").status_code == 404


# --- delete ---------------------------------------------------------------------------------


def _scan_folder(c: TestClient, scan_id: str) -> Path:
    return Path(c.app.state.store.scans_dir) / scan_id  # type: ignore[attr-defined]


def test_delete_plan_refused_while_live_then_removes_it_with_its_runs(tmp_path):
    with _client(tmp_path) as c:
        scan = _phantom(c)
        plan = _plan(c, scan)
        with c.websocket_connect(f"/api/plans/{plan['id']}/live?token={TOKEN}") as ws:
            ws.send_text(json.dumps({"t": 0.0, "depth_mm": 0.0, "wrench": [0, 0, 0.1, 0, 0, 0]}))
            ws.receive_json()
            r = c.delete(f"/api/plans/{plan['id']}")
            assert r.status_code == 409
            assert "live run" in r.json()["detail"]
            r = c.delete(f"/api/scans/{scan['id']}", params={"cascade": "true"})
            assert r.status_code == 409
            assert "live run" in r.json()["detail"]
        runs = c.get(f"/api/plans/{plan['id']}/runs").json()
        assert len(runs) == 1
        r = c.delete(f"/api/plans/{plan['id']}")
        assert r.status_code == 204
        assert r.content == b""
        assert c.get(f"/api/plans/{plan['id']}").status_code == 404
        assert c.get(f"/api/runs/{runs[0]['id']}").status_code == 404
        assert c.get(f"/api/scans/{scan['id']}").status_code == 200  # the scan stays
        manager = c.app.state.manager  # type: ignore[attr-defined]
        assert runs[0]["id"] not in manager.runs  # nothing left to resume in memory
        assert plan["id"] not in manager.plan_current


def test_a_run_opened_on_a_plan_deleted_meanwhile_is_refused_not_orphaned(tmp_path):
    with _client(tmp_path) as c:
        scan = _phantom(c)
        plan = _plan(c, scan)
        store = c.app.state.store  # type: ignore[attr-defined]
        assert c.delete(f"/api/plans/{plan['id']}").status_code == 204
        # what RunManager.open_run stores once its checks passed, had the delete come between
        row = RunRow(id=new_id(), plan_id=plan["id"], recognizer={})
        with pytest.raises(NotFound, match=plan["id"]):
            store.add_run(row)
        with pytest.raises(NotFound):
            store.run(row.id)


def test_delete_scan_with_plans_needs_cascade(tmp_path):
    with _client(tmp_path) as c:
        keep = _phantom(c, seed=2)
        keep_plan = _plan(c, keep)
        scan = _phantom(c)
        plans = [_plan(c, scan), _plan(c, scan, name="second")]
        folder = _scan_folder(c, scan["id"])
        assert (folder / "index.npz").exists()

        r = c.delete(f"/api/scans/{scan['id']}")
        assert r.status_code == 409
        assert "2 plan(s)" in r.json()["detail"]
        assert "cascade=true" in r.json()["detail"]
        assert folder.exists()
        assert c.get(f"/api/scans/{scan['id']}").status_code == 200

        r = c.delete(f"/api/scans/{scan['id']}", params={"cascade": "true"})
        assert r.status_code == 204
        assert not folder.exists()
        assert c.get(f"/api/scans/{scan['id']}").status_code == 404
        for p in plans:
            assert c.get(f"/api/plans/{p['id']}").status_code == 404
        assert [s["id"] for s in c.get("/api/scans").json()] == [keep["id"]]
        assert [p["id"] for p in c.get("/api/plans").json()] == [keep_plan["id"]]
        leftovers = [p.name for p in Path(c.app.state.store.tmp_dir).iterdir()]  # type: ignore[attr-defined]
        assert leftovers == []

        # a scan without plans goes without cascade
        bare = _phantom(c, seed=3)
        assert c.delete(f"/api/scans/{bare['id']}").status_code == 204
        assert not _scan_folder(c, bare["id"]).exists()


def test_delete_scan_that_fails_in_the_database_keeps_everything(tmp_path, monkeypatch):
    with _client(tmp_path, raise_server_exceptions=False) as c:
        scan = _phantom(c)
        plan = _plan(c, scan)

        def broken(*_: Any) -> None:
            raise RuntimeError("disk full")

        monkeypatch.setattr(store_module, "_delete_plans", broken)
        r = c.delete(f"/api/scans/{scan['id']}", params={"cascade": "true"})
        assert r.status_code == 500
        assert "Traceback" not in r.text
        monkeypatch.undo()
        assert c.get(f"/api/scans/{scan['id']}").status_code == 200
        assert c.get(f"/api/plans/{plan['id']}").status_code == 200
        assert (_scan_folder(c, scan["id"]) / "index.npz").exists()
        r = c.post(f"/api/plans/{plan['id']}/simulate")
        assert r.status_code == 200, r.text


def test_delete_scan_whose_folder_cannot_move_leaves_no_row_and_next_start_clears_it(
    tmp_path, monkeypatch
):
    with _client(tmp_path) as c:
        scan = _phantom(c)
        folder = _scan_folder(c, scan["id"])
        real_rename = Path.rename

        def rename(self: Path, target: Any) -> Any:
            if self == folder:
                raise OSError("device busy")
            return real_rename(self, target)

        monkeypatch.setattr(Path, "rename", rename)
        assert c.delete(f"/api/scans/{scan['id']}").status_code == 204
        monkeypatch.undo()
        assert c.get(f"/api/scans/{scan['id']}").status_code == 404
        assert folder.exists()  # a folder without a row: the start-up sweep moves it out
    with _client(tmp_path) as c:
        assert not folder.exists()
        assert c.get("/api/scans").json() == []


# --- DICOM study information ------------------------------------------------------------------


def _dicom_zip() -> bytes:
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w") as zf:
        for f in sorted((TEST_DATA / "clinicalct_3slices").iterdir()):
            zf.write(f, f.name)
    return buf.getvalue()


@pytest.mark.parametrize("show", [False, True])
def test_dicom_study_information_on_the_scan(tmp_path, show):
    with _client(tmp_path, show_patient_name=show) as c:
        r = c.post("/api/scans", files={"file": ("ct.zip", _dicom_zip())})
        assert r.status_code == 201, r.text
        study = r.json()["study"]
        assert study["modality"] == "CT"
        assert study["study_date"] == "2001-05-28"
        assert study["laterality"] is None  # the files do not say
        assert study["series_description"] is None
        listed = c.get("/api/scans").json()[0]["study"]
        assert listed == study
        if show:
            assert study["patient_name"] == "SUBJECT005B"
        else:
            assert study["patient_name"] is None
            assert "SUBJECT005B" not in c.get("/api/scans").text


def test_study_laterality_and_series_as_the_files_say(tmp_path):
    import pydicom

    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w") as zf:
        for f in sorted((TEST_DATA / "clinicalct_3slices").iterdir()):
            ds = pydicom.dcmread(f, force=True)
            ds.Laterality = "R"
            ds.SeriesDescription = "TIBIA 3MM"
            ds.PatientName = "Doe^Jane"
            one = io.BytesIO()
            ds.save_as(one)
            zf.writestr(f.name, one.getvalue())
    with _client(tmp_path, show_patient_name=True) as c:
        r = c.post("/api/scans", files={"file": ("ct.zip", buf.getvalue())})
        assert r.status_code == 201, r.text
        study = r.json()["study"]
        assert study["laterality"] == "R"
        assert study["series_description"] == "TIBIA 3MM"
        assert study["patient_name"] == "Doe Jane"  # DICOM's ^ between name parts as a space


def test_non_dicom_scans_have_no_study(home):
    scan = _phantom(home)
    assert scan["kind"] == "phantom"
    assert scan["study"] is None
    data = np.zeros((4, 4, 4), dtype=np.uint8)
    data[1:3, 1:3, 1:3] = 200
    buf = io.BytesIO()
    np.save(buf, data)
    r = home.post(
        "/api/scans", files={"file": ("v.npy", buf.getvalue())}, data={"spacing_mm": "0.1"}
    )
    assert r.status_code == 201, r.text
    assert r.json()["study"] is None


# --- a path that misses the bone --------------------------------------------------------------


def test_require_bone_refuses_a_path_beside_the_bone_before_storing(home):
    scan = _phantom(home)
    hi = scan["bounds_mm"][1]
    beside = {"entry_mm": [hi[0] + 10, hi[1] + 10, 0.0], "target_mm": [hi[0] + 10, hi[1] + 10, 9.0]}
    n_before = len(home.get("/api/plans").json())
    r = home.post(
        "/api/plans", params={"require_bone": "true"}, json={"scan_id": scan["id"], **beside}
    )
    assert r.status_code == 422, r.text
    detail = r.json()["detail"]
    assert "meets no bone" in detail
    assert scan["name"] in detail
    assert "nothing was stored" in detail
    assert len(home.get("/api/plans").json()) == n_before
    # a path through the bone passes the same check; without it a miss is stored with warnings
    path = scan["ground_truth"]["default_path"]
    ok = home.post(
        "/api/plans", params={"require_bone": "true"}, json={"scan_id": scan["id"], **path}
    )
    assert ok.status_code == 201, ok.text
    assert ok.json()["simulation_summary"]["layers"]
    stored = home.post("/api/plans", json={"scan_id": scan["id"], **beside})
    assert stored.status_code == 201
    assert stored.json()["simulation_summary"]["layers"] == []
    assert stored.json()["simulation_summary"]["warnings"]
