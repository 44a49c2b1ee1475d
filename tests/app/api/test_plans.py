"""The application layer of plans (app/plans.py): field-by-field overrides, stored rows of the
first format migrated on read, the safety verdict and the refusals it drives (GET /api/meta:
test_meta.py)."""

from __future__ import annotations

import io
import json
import zipfile
from datetime import datetime
from typing import Any

import numpy as np
import pytest
from fastapi.testclient import TestClient
from starlette.websockets import WebSocketDisconnect

from app import plans, schemas
from app.db import PlanRow, utcnow
from app.main import create_app
from app.store import new_id
from tests.app.conftest import AUTH, TOKEN, make_settings
from tests.conftest import TEST_DATA

PHANTOM_VOXEL_MM = 0.05  # PhantomSpec's default voxel: the point volume is its cube


def _create(client: TestClient, scan: dict[str, Any], **fields: Any) -> dict[str, Any]:
    path = scan["ground_truth"]["default_path"]
    body = {"scan_id": scan["id"], "entry_mm": path["entry_mm"], "target_mm": path["target_mm"]}
    r = client.post("/api/plans", json=body | fields)
    assert r.status_code == 201, r.text
    return r.json()


def _sim(client: TestClient, plan_id: str, body: dict[str, Any] | None = None) -> dict[str, Any]:
    r = client.post(f"/api/plans/{plan_id}/simulate", json=body or {})
    assert r.status_code == 200, r.text
    return r.json()


# --- overrides -----------------------------------------------------------------------------


def test_merge_changes_only_the_named_fields():
    p = schemas.PlanParams(
        entry_mm=[0, 0, 0],
        target_mm=[0, 0, 5],
        simulation=schemas.SimulationIn(step_mm=0.1, layer_rule="tip", w_seg_mm=0.4),
        recognition=schemas.RecognitionIn(k1=0.6, stop_at=5),
    )
    o = schemas.SimulateIn.model_validate({"simulation": {"a": 0.4}, "recognition": {"k2": 0.2}})
    m = plans.merge(p, o)
    assert m.simulation.a == 0.4
    assert (m.simulation.step_mm, m.simulation.layer_rule, m.simulation.w_seg_mm) == (
        0.1,
        "tip",
        0.4,
    )
    assert (m.recognition.k1, m.recognition.k2, m.recognition.stop_at) == (0.6, 0.2, 5)
    assert m.drill == p.drill
    assert m.material == p.material
    # null sent on purpose means "from the scan"
    n = plans.merge(p, schemas.SimulateIn.model_validate({"simulation": {"step_mm": None}}))
    assert n.simulation.step_mm is None
    assert n.simulation.layer_rule == "tip"
    assert plans.merge(p, None) is p


def test_a_partial_simulation_override_keeps_the_plans_step_and_rule(client, phantom_scan):
    """Issue 15: {"simulation": {"a": 0.4}} used to reset step 0.1 and the tip rule."""
    plan = _create(client, phantom_scan, simulation={"step_mm": 0.1, "layer_rule": "tip"})
    partial = _sim(client, plan["id"], {"simulation": {"a": 0.4}})
    assert partial["step_mm"] == pytest.approx(0.1)
    assert partial["layer_rule"] == "tip"
    assert partial["a"] == pytest.approx(0.4)
    full = _sim(client, plan["id"], {"simulation": {"a": 0.4, "step_mm": 0.1, "layer_rule": "tip"}})
    np.testing.assert_allclose(partial["force_N"], full["force_N"], rtol=1e-12)
    # and a different answer from the plan's own a = 0.5 (the override did something)
    own = _sim(client, plan["id"])
    assert own["a"] == pytest.approx(0.5)
    assert max(own["force_N"]) != pytest.approx(max(partial["force_N"]), rel=1e-3)


# --- the stored format and its migration ---------------------------------------------------


def test_new_rows_are_stored_in_the_current_format(client, plan):
    row = client.app.state.store.plan(plan["id"])  # type: ignore[attr-defined]
    assert row.params["params_version"] == plans.PARAMS_VERSION
    assert row.params["material"]["K_p1"] == pytest.approx(schemas.MaterialIn().K_p1)


def test_a_first_format_row_is_migrated_to_k_area_and_simulates_the_same(
    client, phantom_scan, plan
):
    """Per-point K 0.0049 N at a 0.05 mm voxel and 0.05 mm step is K_area 1.96 N/mm^2."""
    store = client.app.state.store  # type: ignore[attr-defined]
    path = phantom_scan["ground_truth"]["default_path"]
    old_material = {"K_p1": 0.0049, "K_s": 0.0035, "K_p2": 0.0043, "E_p1": 0.1185, "E_p2": 0.3424}
    old_params = {  # what the first format stored: every field explicit, K per point and step
        "entry_mm": path["entry_mm"],
        "target_mm": path["target_mm"],
        "drill": schemas.DrillIn().model_dump(),
        "simulation": {
            "step_mm": 0.05,
            "a": 0.5,
            "layer_rule": "point",
            "x_start_mm": -1.0,
            "overrun_mm": 2.0,
            "w_seg_mm": 0.3,
        },
        "material": old_material,
        "recognition": schemas.RecognitionIn().model_dump(),
    }
    pid = new_id()
    store.add_plan(
        PlanRow(
            id=pid,
            scan_id=phantom_scan["id"],
            name="first format",
            created_at=utcnow(),
            params=old_params,
            simulation=None,
        )
    )
    got = client.get(f"/api/plans/{pid}").json()
    factor = 0.05 / PHANTOM_VOXEL_MM**3
    for n in ("K_p1", "K_s", "K_p2"):
        assert got["material"][n] == pytest.approx(old_material[n] * factor, rel=1e-12), n
    assert got["material"]["E_p1"] == old_material["E_p1"]
    assert got["simulation"]["step_mm"] == 0.05
    assert got["material"]["K_p1"] == pytest.approx(1.96, rel=1e-9)
    # the same forces as a plan made today with the K_area preset and the same step
    now = _sim(client, plan["id"], {"simulation": {"step_mm": 0.05, "w_seg_mm": 0.3}})
    np.testing.assert_allclose(_sim(client, pid)["force_N"], now["force_N"], rtol=1e-9)


def test_a_version_1_export_is_migrated_on_import(client, phantom_scan, plan):
    doc = client.get(f"/api/plans/{plan['id']}/export").json()
    doc["version"] = 1
    doc["plan"]["id"] = new_id()
    doc["plan"]["simulation"] |= {"step_mm": 0.05, "w_seg_mm": 0.3}
    doc["plan"]["material"] |= {"K_p1": 0.0049, "K_s": 0.0035, "K_p2": 0.0043}
    r = client.post("/api/plans/import", json=doc)
    assert r.status_code == 201, r.text
    k = r.json()["material"]
    np.testing.assert_allclose([k["K_p1"], k["K_s"], k["K_p2"]], [1.96, 1.40, 1.72], rtol=1e-9)
    again = client.get(f"/api/plans/{doc['plan']['id']}/export").json()
    assert again["version"] == 2


def test_a_cloud_without_voxel_volume_gets_the_preset():
    m = plans.migrate_material(
        {"K_p1": 0.0049, "K_s": 0.0035, "K_p2": 0.0043, "E_p1": 0.2, "E_p2": 0.3},
        step_mm=0.05,
        point_volume_mm3=None,
    )
    preset = schemas.MaterialIn()
    assert (m["K_p1"], m["K_s"], m["K_p2"]) == (preset.K_p1, preset.K_s, preset.K_p2)
    assert (m["E_p1"], m["E_p2"]) == (0.2, 0.3)


# --- the safety verdict --------------------------------------------------------------------


def test_the_default_plan_has_a_feasible_stop_with_its_depth_and_margin(client, plan):
    sim = _sim(client, plan["id"])
    v = sim["safety"]
    assert v["stop_feasible"] is True, v
    assert v["reasons"] == []
    # stop_at 4: STOP one debounce of feed after cortical 2 is entered, before the far surface
    rec, drill = plan["recognition"], plan["drill"]
    assert v["stop_depth_mm"] == pytest.approx(
        sim["predicted_switch_mm"]["P_s4"] + rec["debounce_s"] * drill["feed_mm_s"]
    )
    assert v["margin_to_far_surface_mm"] == pytest.approx(
        sim["boundaries_mm"]["B4"] - v["stop_depth_mm"]
    )
    assert 0.5 < v["margin_to_far_surface_mm"] < 2.0  # the phantom's 1.5 mm second cortex
    assert (
        b"AUTOMATIC STOP NOT FEASIBLE"
        not in client.get(f"/api/plans/{plan['id']}/force.svg").content
    )
    assert [la["kind"] for la in sim["layers"]] == ["cortical", "cancellous", "cortical"]
    assert sim["layers"][0]["start_mm"] == pytest.approx(sim["boundaries_mm"]["B1"])
    assert sim["layers"][-1]["end_mm"] == pytest.approx(sim["boundaries_mm"]["B4"])
    assert sim["step_mm"] == pytest.approx(0.05)  # from the 0.05 mm voxels
    assert sim["w_seg_mm"] >= 0.3  # spec 11: max(0.3 mm, 2 voxel extents)
    assert len(sim["bvtv"]) == len(sim["depth_mm"])
    assert all(0 <= x <= 1 for x in sim["bvtv"])


def test_the_stop_depth_follows_the_plans_own_debounce(client, phantom_scan):
    """A longer debounce stops later: the verdict must use the plan's, not the default's
    (with 0.1 s it overstated the far-surface margin of a 0.5 s plan by 0.2 mm)."""
    slow = _create(client, phantom_scan, recognition={"debounce_s": 0.5})
    sim = _sim(client, slow["id"])
    v, feed = sim["safety"], slow["drill"]["feed_mm_s"]
    assert v["stop_depth_mm"] == pytest.approx(sim["predicted_switch_mm"]["P_s4"] + 0.5 * feed)
    quick = _sim(client, slow["id"], {"recognition": {"debounce_s": 0.1}})
    assert v["stop_depth_mm"] - quick["safety"]["stop_depth_mm"] == pytest.approx(
        (0.5 - 0.1) * feed
        + (sim["predicted_switch_mm"]["P_s4"] - quick["predicted_switch_mm"]["P_s4"])
    )
    stored = client.get(f"/api/plans/{slow['id']}").json()["simulation_summary"]["safety"]
    assert stored["stop_depth_mm"] == pytest.approx(v["stop_depth_mm"])


def test_a_path_that_misses_the_bone_is_not_feasible_and_cannot_be_armed(client, phantom_scan):
    hi = phantom_scan["bounds_mm"][1]
    beside = [hi[0] + 10.0, hi[1] + 10.0]
    plan = _create(
        client,
        phantom_scan,
        entry_mm=[*beside, 0.0],
        target_mm=[*beside, 9.0],
    )
    sim = _sim(client, plan["id"])
    v = sim["safety"]
    assert v["stop_feasible"] is False
    assert v["reasons"], v
    assert v["stop_depth_mm"] is None
    assert sim["layers"] == []
    r = client.post(f"/api/plans/{plan['id']}/demo-run", json={"speed": 50})
    assert r.status_code == 409
    assert "automatic stop not feasible" in r.json()["detail"]
    assert v["reasons"][0] in r.json()["detail"]
    with (
        pytest.raises(WebSocketDisconnect) as info,
        client.websocket_connect(f"/api/plans/{plan['id']}/live?token={TOKEN}") as ws,
    ):
        ws.receive_json()
    assert info.value.code == 4409
    assert "automatic stop not feasible" in info.value.reason
    assert client.get(f"/api/plans/{plan['id']}/runs").json() == []  # nothing was opened
    svg = client.get(f"/api/plans/{plan['id']}/force.svg").content
    assert b"AUTOMATIC STOP NOT FEASIBLE" in svg  # the static plot says it too


def test_thresholds_that_do_not_separate_refuse_the_stop_but_not_an_unarmed_run(
    client, phantom_scan
):
    faint = {"K_p1": 0.02, "K_s": 0.02, "K_p2": 0.02, "E_p1": 0.001, "E_p2": 0.001}
    armed = _create(client, phantom_scan, material=faint)
    sim = _sim(client, armed["id"])
    assert sim["thresholds"]["f_th2"] is not None
    assert sim["thresholds"]["f_th2"] - sim["thresholds"]["f_th1"] < 0.5
    assert sim["safety"]["stop_feasible"] is False
    r = client.post(f"/api/plans/{armed['id']}/demo-run", json={"speed": 50})
    assert r.status_code == 409, r.text
    unarmed = _create(client, phantom_scan, material=faint, recognition={"stop_at": None})
    verdict = _sim(client, unarmed["id"])["safety"]
    assert verdict["stop_feasible"] is False  # no stop at all: said so, yet not refused
    assert any("stop_at is none" in r for r in verdict["reasons"]), verdict
    r = client.post(f"/api/plans/{unarmed['id']}/demo-run", json={"speed": 50})
    assert r.status_code == 202, r.text


# --- real scans (tests/data): the verdict as a surgeon needs it -----------------------------


def _ct_zip() -> bytes:
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w") as zf:
        for f in sorted((TEST_DATA / "clinicalct_3slices").glob("*.DCM")):
            zf.write(f, f.name)
    return buf.getvalue()


def test_clinical_ct_tibia_with_defaults_is_feasible_and_stops_in_the_far_cortex(client):
    """Three slices of the shared lower-leg CT; the path crosses the tibia's canal along x."""
    r = client.post("/api/scans", files={"file": ("ct.zip", _ct_zip())})
    assert r.status_code == 201, r.text
    scan = r.json()
    body = {"scan_id": scan["id"], "entry_mm": [-150.0, 75.0, -1381.9]}
    plan = client.post("/api/plans", json=body | {"target_mm": [-100.0, 75.0, -1381.9]})
    assert plan.status_code == 201, plan.text
    sim = _sim(client, plan.json()["id"])
    assert sim["warnings"] == []  # no aliasing with the step chosen from 0.84 mm pixels
    assert sim["step_mm"] >= 0.84
    # along x the voxel is 0.84 mm (not the 1.28 mm cube root of its volume): spec 11
    assert sim["step_mm"] == pytest.approx(scan["spacing_mm"][0], rel=1e-6)
    kinds = [la["kind"] for la in sim["layers"]]
    assert kinds[0] == kinds[-1] == "cortical"
    assert set(kinds[1:-1]) <= {"marrow", "cancellous"}  # the canal, however the core names it
    kp = sim["key_parameters"]
    tol = sim["step_mm"]  # a boundary is placed to one step
    assert 2.0 <= kp["h_p1"] <= 6.0 + tol  # tibial cortex (issue 11: cortices 2-6 mm)
    assert 2.0 <= kp["h_p2"] <= 6.0 + tol
    assert 5.0 <= kp["f_peak1"] <= 40.0
    assert 5.0 <= kp["f_peak2"] <= 40.0
    assert 0.5 <= kp["f_s"] <= 5.0
    v = sim["safety"]
    assert v["stop_feasible"] is True, v
    b = sim["boundaries_mm"]
    assert b["B3"] <= v["stop_depth_mm"] < b["B4"]  # STOP inside the second cortex
    assert v["margin_to_far_surface_mm"] > 0.5


def test_qim3d_crop_with_one_cortex_cannot_arm_a_stop_at_the_second(client):
    data = (TEST_DATA / "bone_128x128x128.tif").read_bytes()
    r = client.post("/api/scans", files={"file": ("bone.tif", data)}, data={"spacing_mm": "0.05"})
    assert r.status_code == 201, r.text
    scan = r.json()
    lo, hi = scan["bounds_mm"]
    mid = [(a + b) / 2 for a, b in zip(lo, hi, strict=True)]
    body = {
        "scan_id": scan["id"],
        "entry_mm": [mid[0], mid[1], lo[2] - 0.5],
        "target_mm": [mid[0], mid[1], hi[2] + 0.5],
    }
    plan = client.post("/api/plans", json=body)
    assert plan.status_code == 201, plan.text
    sim = _sim(client, plan.json()["id"])
    assert [la["kind"] for la in sim["layers"]].count("cortical") == 1
    assert sim["boundaries_mm"]["B3"] is None
    assert sim["boundaries_mm"]["B4"] is None
    assert sim["warnings"], "a missing second cortex must be said"
    v = sim["safety"]
    assert v["stop_feasible"] is False
    assert any("second cortex" in r for r in v["reasons"]), v
    r = client.post(f"/api/plans/{plan.json()['id']}/demo-run", json={"speed": 50})
    assert r.status_code == 409
    assert "second cortex" in r.json()["detail"]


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


def test_plans_made_within_one_second_list_in_the_order_they_were_made(client, phantom_scan):
    """``GET /api/plans`` is oldest first: plans stored a few milliseconds apart keep their
    order (their ``created_at`` has microseconds; with whole seconds the random id decided
    the order of plans made in the same second, and "the newest" was a guess)."""
    made = [_create(client, phantom_scan, name=f"order {i}")["id"] for i in range(6)]
    listed = [p["id"] for p in client.get(f"/api/plans?scan_id={phantom_scan['id']}").json()]
    assert [i for i in listed if i in made] == made
    stamps = [
        datetime.fromisoformat(client.get(f"/api/plans/{i}").json()["created_at"]) for i in made
    ]
    assert all(a < b for a, b in zip(stamps, stamps[1:], strict=False))
