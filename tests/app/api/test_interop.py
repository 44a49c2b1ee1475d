"""Slicer export/import and ROS recordings (bags written with rosbags itself, rostopic CSV)."""

from __future__ import annotations

import io
import json
import zipfile
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from fastapi.testclient import TestClient

from app import schemas
from app.bridges import ros
from app.plans import Plans
from services import wrench_sim
from services.force import SimulationResult
from tests.conftest import TEST_DATA

RATE_HZ = 500.0
SCALE = 1.2  # the "true" material of the recordings: 1.2 x the plan's
SIM_OPTS: dict[str, Any] = {
    "rate_hz": RATE_HZ,
    "seed": 3,
    "noise_n": 0.05,
    "vibration_n": 0.2,
    "bias_n": (0.1, -0.2, 1.3),
}


def _truth(client: TestClient, plan: dict[str, Any], scale: float = SCALE) -> SimulationResult:
    service: Plans = client.app.state.plans  # type: ignore[attr-defined]
    stored = service.get(plan["id"])
    true_material = {k: v * scale for k, v in stored.params.material.model_dump().items()}
    return service.simulate(stored, schemas.SimulateIn.model_validate({"material": true_material}))


@pytest.fixture(scope="module")
def stream(client: TestClient, plan: dict[str, Any]) -> dict[str, np.ndarray]:
    """The wrench a sensor sees while the plan is drilled with the true material (t from 0)."""
    samples = list(wrench_sim.simulate_wrench(_truth(client, plan), **SIM_OPTS))
    return {
        "t_s": np.array([s.t_s for s in samples]),
        "depth_mm": np.array([s.depth_mm for s in samples], dtype=float),
        "wrench": np.array([s.wrench for s in samples]),
    }


T0_NS = 1_700_000_000_000_000_000  # an epoch time, so stamps are realistic


def _write_ros2_bag(folder: Path, stream: dict[str, np.ndarray], *, depth: bool) -> Path:
    from rosbags.rosbag2 import Writer
    from rosbags.typesys import Stores, get_typestore

    ts = get_typestore(Stores.ROS2_HUMBLE)
    T = ts.types
    with Writer(folder, version=9) as w:
        c = w.add_connection("/netft/wrench", "geometry_msgs/msg/WrenchStamped", typestore=ts)
        cd = (
            w.add_connection("/robot/depth_m", "std_msgs/msg/Float64", typestore=ts)
            if depth
            else None
        )
        for t, d, wr in zip(stream["t_s"], stream["depth_mm"], stream["wrench"], strict=True):
            ns = T0_NS + round(t * 1e9)
            msg = T["geometry_msgs/msg/WrenchStamped"](
                header=T["std_msgs/msg/Header"](
                    stamp=T["builtin_interfaces/msg/Time"](sec=ns // 10**9, nanosec=ns % 10**9),
                    frame_id="ft_sensor_link",
                ),
                wrench=T["geometry_msgs/msg/Wrench"](
                    force=T["geometry_msgs/msg/Vector3"](x=wr[0], y=wr[1], z=wr[2]),
                    torque=T["geometry_msgs/msg/Vector3"](x=wr[3], y=wr[4], z=wr[5]),
                ),
            )
            w.write(c, ns + 150_000, ts.serialize_cdr(msg, c.msgtype))
            if cd is not None:
                m = T["std_msgs/msg/Float64"](data=float(d) / 1000.0)  # metres
                w.write(cd, ns + 150_000, ts.serialize_cdr(m, cd.msgtype))
    return folder


def _write_ros1_bag(path: Path, stream: dict[str, np.ndarray]) -> Path:
    from rosbags.rosbag1 import Writer
    from rosbags.typesys import Stores, get_typestore

    ts = get_typestore(Stores.ROS1_NOETIC)
    T = ts.types
    with Writer(path) as w:
        c = w.add_connection("/ft_sensor/wrench", "geometry_msgs/msg/WrenchStamped", typestore=ts)
        cd = w.add_connection("/tip_depth", "std_msgs/msg/Float32", typestore=ts)
        for k, (t, d, wr) in enumerate(
            zip(stream["t_s"], stream["depth_mm"], stream["wrench"], strict=True)
        ):
            ns = T0_NS + round(t * 1e9)
            msg = T["geometry_msgs/msg/WrenchStamped"](
                header=T["std_msgs/msg/Header"](
                    seq=k,
                    stamp=T["builtin_interfaces/msg/Time"](sec=ns // 10**9, nanosec=ns % 10**9),
                    frame_id="ft_sensor_link",
                ),
                wrench=T["geometry_msgs/msg/Wrench"](
                    force=T["geometry_msgs/msg/Vector3"](x=wr[0], y=wr[1], z=wr[2]),
                    torque=T["geometry_msgs/msg/Vector3"](x=wr[3], y=wr[4], z=wr[5]),
                ),
            )
            w.write(c, ns, ts.serialize_ros1(msg, c.msgtype))
            w.write(cd, ns, ts.serialize_ros1(T["std_msgs/msg/Float32"](data=float(d)), cd.msgtype))
    return path


def _rostopic_csv(stream: dict[str, np.ndarray]) -> str:
    lines = [",".join(ros.ROSTOPIC_HEADER)]
    for k, (t, wr) in enumerate(zip(stream["t_s"], stream["wrench"], strict=True)):
        ns = T0_NS + round(t * 1e9)
        cells = [str(ns + 200_000), str(k), str(ns), "ft_sensor_link"]
        lines.append(",".join(cells + [repr(float(v)) for v in wr]))
    return "\n".join(lines) + "\n"


def _zip_folder(folder: Path) -> bytes:
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w") as zf:
        for p in sorted(folder.iterdir()):
            zf.write(p, f"{folder.name}/{p.name}")
    return buf.getvalue()


# --- readers -------------------------------------------------------------------------------


def test_ros2_bag_reads_back_the_stream_with_frame_and_depth(
    tmp_path: Path, stream: dict[str, np.ndarray]
) -> None:
    bag = _write_ros2_bag(tmp_path / "run2", stream, depth=True)
    rec = ros.read_wrench_bag(bag, depth_topic="/robot/depth_m", depth_scale=1000.0)
    assert rec.n == stream["t_s"].size
    assert rec.topic == "/netft/wrench"
    assert rec.frame_id == "ft_sensor_link"
    assert rec.t0_s == pytest.approx(T0_NS * 1e-9)
    np.testing.assert_allclose(rec.t_s, stream["t_s"], atol=2e-7)  # float64 at 1.7e9 s
    np.testing.assert_allclose(rec.wrench, stream["wrench"], rtol=0, atol=0)
    assert rec.depth_mm is not None
    np.testing.assert_allclose(rec.depth_mm, stream["depth_mm"], atol=1e-3)


def test_ros1_bag_and_rostopic_csv_read_the_same(
    tmp_path: Path, stream: dict[str, np.ndarray]
) -> None:
    rec1 = ros.read_wrench_bag(_write_ros1_bag(tmp_path / "run.bag", stream))
    assert rec1.topic == "/ft_sensor/wrench"
    assert rec1.depth_mm is None
    csv_path = tmp_path / "wrench.csv"
    csv_path.write_text(_rostopic_csv(stream))
    rec_csv = ros.read_recording(csv_path)
    assert rec_csv.frame_id == "ft_sensor_link"
    for rec in (rec1, rec_csv):
        np.testing.assert_allclose(rec.t_s, stream["t_s"], atol=2e-7)
        np.testing.assert_allclose(rec.wrench, stream["wrench"], rtol=0, atol=0)


def test_bag_topic_errors_name_the_topics(tmp_path: Path, stream: dict[str, np.ndarray]) -> None:
    short = {k: v[:20] for k, v in stream.items()}
    bag = _write_ros2_bag(tmp_path / "short", short, depth=True)
    with pytest.raises(ros.InvalidRecording, match="no topic '/nope'"):
        ros.read_wrench_bag(bag, topic="/nope")
    with pytest.raises(ros.InvalidRecording, match="carries std_msgs/msg/Float64"):
        ros.read_wrench_bag(bag, topic="/robot/depth_m")
    (tmp_path / "junk.bag").write_bytes(b"not a bag at all")
    with pytest.raises(ros.InvalidRecording, match="not a readable ROS bag"):
        ros.read_wrench_bag(tmp_path / "junk.bag")
    with pytest.raises(ros.InvalidRecording, match="unknown CSV header"):
        ros.read_wrench_csv("a,b,c\n1,2,3\n")
    evil = tmp_path / "evil.zip"
    with zipfile.ZipFile(evil, "w") as zf:
        zf.writestr("../metadata.yaml", "x")
    with pytest.raises(ros.InvalidRecording, match=r"unsafe path '\.\./metadata\.yaml'"):
        ros.read_wrench_bag(evil, workdir=tmp_path / "x")


def test_duplicate_and_unordered_stamps_are_sorted_and_deduplicated() -> None:
    text = "\n".join(
        [",".join(ros.ROSTOPIC_HEADER)]
        + [f"0,{k},{ns},f,0,0,{k},0,0,0" for k, ns in enumerate([3000, 1000, 2000, 2000])]
    )
    rec = ros.read_wrench_csv(text)
    np.testing.assert_allclose(rec.t_s, [0.0, 1e-6, 2e-6])
    np.testing.assert_allclose(rec.wrench[:, 2], [1.0, 2.0, 0.0])


# --- material fit from recordings ----------------------------------------------------------


def _expected_material(plan: dict[str, Any]) -> dict[str, float]:
    return {k: v * SCALE for k, v in plan["material"].items()}


def _check_fit(body: dict[str, Any], plan: dict[str, Any], n: int) -> None:
    assert body["converged"], body["message"]
    assert body["recording"]["n_samples"] == n
    want = _expected_material(plan)
    for k in ("K_p1", "K_s", "K_p2"):
        assert body["material"][k] == pytest.approx(want[k], rel=0.02), k
    for layer in ("cortical1", "cancellous", "cortical2"):
        assert body["layers"][layer]["r2"] > 0.9, layer


def test_identify_from_a_zipped_ros2_bag(
    client: TestClient, plan: dict[str, Any], tmp_path: Path, stream: dict[str, np.ndarray]
) -> None:
    data = _zip_folder(_write_ros2_bag(tmp_path / "drill_run", stream, depth=False))
    r = client.post(
        f"/api/plans/{plan['id']}/identify-recording",
        files={"file": ("drill_run.zip", data, "application/zip")},
        data={"tare_s": "0.2"},
    )
    assert r.status_code == 200, r.text
    _check_fit(r.json(), plan, stream["t_s"].size)
    assert r.json()["recording"]["frame_id"] == "ft_sensor_link"


def test_identify_from_rostopic_csv_and_from_a_depth_topic(
    client: TestClient, plan: dict[str, Any], tmp_path: Path, stream: dict[str, np.ndarray]
) -> None:
    r = client.post(
        f"/api/plans/{plan['id']}/identify-recording",
        files={"file": ("wrench.csv", _rostopic_csv(stream).encode(), "text/csv")},
    )
    assert r.status_code == 200, r.text
    _check_fit(r.json(), plan, stream["t_s"].size)
    # the depth from a topic wins over the feed: a wrong start time then changes nothing
    bag = _write_ros2_bag(tmp_path / "with_depth", stream, depth=True)
    db3 = next(bag.glob("*.db3"))
    r = client.post(
        f"/api/plans/{plan['id']}/identify-recording",
        files={"file": ("with_depth.db3", db3.read_bytes(), "application/octet-stream")},
        data={"depth_topic": "/robot/depth_m", "depth_scale": "1000", "start_time_s": "7.5"},
    )
    assert r.status_code == 200, r.text
    _check_fit(r.json(), plan, stream["t_s"].size)
    assert r.json()["recording"]["has_depth"] is True


def test_a_wrong_start_time_shifts_the_feed_depth_and_spoils_the_fit(
    client: TestClient, plan: dict[str, Any], stream: dict[str, np.ndarray]
) -> None:
    r = client.post(
        f"/api/plans/{plan['id']}/identify-recording",
        files={"file": ("wrench.csv", _rostopic_csv(stream).encode(), "text/csv")},
        data={"start_time_s": "2.0"},  # 1 mm of depth at 0.5 mm/s
    )
    assert r.status_code == 200, r.text
    assert r.json()["rmse_N"] > 0.5


def test_recording_upload_errors(client: TestClient, plan: dict[str, Any]) -> None:
    url = f"/api/plans/{plan['id']}/identify-recording"
    r = client.post(url, files={"file": ("x.pdf", b"%PDF", "application/pdf")})
    assert r.status_code == 415
    assert ".bag" in r.json()["detail"]
    r = client.post(url, files={"file": ("x.csv", b"", "text/csv")})
    assert r.status_code == 400
    assert "empty" in r.json()["detail"]
    r = client.post(url, files={"file": ("x.csv", b"q,w\n1,2\n", "text/csv")})
    assert r.status_code == 422
    assert "unknown CSV header" in r.json()["detail"]
    r = client.post(url, files={"file": ("x.bag", b"garbage", "application/octet-stream")})
    assert r.status_code == 422
    assert "not a readable ROS bag" in r.json()["detail"]
    huge = ",".join(ros.WRENCH_LOG_HEADER) + "\n0,0,0,0,1e300,0,0,0\n0.1,0,0,0,1e300,0,0,0\n"
    r = client.post(url, files={"file": ("x.csv", huge.encode(), "text/csv")})
    assert r.status_code == 422
    assert "beyond +-1e+06 N" in r.json()["detail"]
    r = client.post(url, files={"file": ("x.db3", b"garbage" * 9, "application/octet-stream")})
    assert r.status_code == 422
    assert "/" not in r.json()["detail"]  # the server's folders stay out of the message
    r = client.post("/api/plans/nope/identify-recording", files={"file": ("x.csv", b"1", "t")})
    assert r.status_code == 404


# --- replay --------------------------------------------------------------------------------


def _check_replay(body: dict[str, Any], plan: dict[str, Any], n: int) -> dict[str, Any]:
    run = body["run"]
    assert run["source"] == "replay"
    assert run["n_samples"] == n
    assert run["active"] is False
    predicted = plan["simulation_summary"]["predicted_switch_mm"]
    sw = run["switch_positions"]
    # the recording's material is 1.2x the plan's: the switches still land near the model's
    for name in ("P_s2", "P_s3", "P_s4"):
        assert sw[name] is not None, name
        assert abs(sw[name] - predicted[name]) < 0.3, (name, sw[name], predicted[name])
    assert run["stop"] is True
    assert run["state"] >= 4
    return run


def test_replay_a_ros1_bag_with_its_depth_topic_into_a_stored_run(
    client: TestClient, plan: dict[str, Any], tmp_path: Path, stream: dict[str, np.ndarray]
) -> None:
    bag = _write_ros1_bag(tmp_path / "replay.bag", stream)
    r = client.post(
        f"/api/plans/{plan['id']}/replay",
        files={"file": ("replay.bag", bag.read_bytes(), "application/octet-stream")},
        data={"topic": "/ft_sensor/wrench", "depth_topic": "/tip_depth"},
    )
    assert r.status_code == 201, r.text
    run = _check_replay(r.json(), plan, stream["t_s"].size)
    stored = client.get(f"/api/runs/{run['id']}", params={"wrench": True}).json()
    assert stored["n_samples"] == stream["t_s"].size
    np.testing.assert_allclose(stored["samples"]["wrench"], stream["wrench"], rtol=0, atol=1e-6)
    np.testing.assert_allclose(stored["samples"]["depth_mm"], stream["depth_mm"], atol=1e-5)
    assert stored["switch_positions"] == run["switch_positions"]


def test_replay_csv_without_depth_integrates_the_feed(
    client: TestClient, plan: dict[str, Any], stream: dict[str, np.ndarray]
) -> None:
    r = client.post(
        f"/api/plans/{plan['id']}/replay",
        files={"file": ("wrench.csv", _rostopic_csv(stream).encode(), "text/csv")},
    )
    assert r.status_code == 201, r.text
    run = _check_replay(r.json(), plan, stream["t_s"].size)
    stored = client.get(f"/api/runs/{run['id']}").json()
    # the recognizer's integrated depth is the simulator's schedule
    np.testing.assert_allclose(stored["samples"]["depth_mm"], stream["depth_mm"], atol=1e-6)


# --- 3D Slicer -----------------------------------------------------------------------------


def test_slicer_export_holds_the_path_and_the_boundaries(
    client: TestClient, plan: dict[str, Any]
) -> None:
    r = client.get(f"/api/plans/{plan['id']}/slicer.mrk.json")
    assert r.status_code == 200, r.text
    assert r.headers["content-type"].startswith("application/json")
    assert ".mrk.json" in r.headers["content-disposition"]
    doc = r.json()
    assert doc["@schema"].endswith("markups-schema-v1.0.3.json#")
    line, points = doc["markups"]
    assert line["type"] == "Line"
    assert line["coordinateSystem"] == "LPS"
    np.testing.assert_allclose(line["controlPoints"][0]["position"], plan["entry_mm"])
    np.testing.assert_allclose(line["controlPoints"][1]["position"], plan["target_mm"])
    assert points["type"] == "Fiducial"
    b = plan["simulation_summary"]["boundaries_mm"]
    e, t = np.asarray(plan["entry_mm"]), np.asarray(plan["target_mm"])
    u = (t - e) / np.linalg.norm(t - e)
    assert [p["label"] for p in points["controlPoints"]] == ["B1", "B2", "B3", "B4"]
    for p in points["controlPoints"]:
        np.testing.assert_allclose(p["position"], e + b[p["label"]] * u, atol=1e-9)
    ras = client.get(f"/api/plans/{plan['id']}/slicer.mrk.json?coordinate_system=RAS").json()
    np.testing.assert_allclose(
        ras["markups"][0]["controlPoints"][0]["position"], e * np.array([-1, -1, 1])
    )


def test_slicer_round_trip_makes_the_same_plan(
    client: TestClient, plan: dict[str, Any], phantom_scan: dict[str, Any]
) -> None:
    doc = client.get(f"/api/plans/{plan['id']}/slicer.mrk.json?coordinate_system=RAS").json()
    r = client.post(
        "/api/plans/import-slicer", json={"scan_id": phantom_scan["id"], "document": doc}
    )
    assert r.status_code == 201, r.text
    new = r.json()
    assert new["id"] != plan["id"]
    np.testing.assert_allclose(new["entry_mm"], plan["entry_mm"], atol=1e-12)
    np.testing.assert_allclose(new["target_mm"], plan["target_mm"], atol=1e-12)
    assert new["name"] == doc["markups"][0]["name"]
    assert new["simulation_summary"]["boundaries_mm"] == pytest.approx(
        plan["simulation_summary"]["boundaries_mm"]
    )
    sim = client.post(f"/api/plans/{new['id']}/simulate").json()
    assert sim["boundaries_mm"]["B4"] == pytest.approx(
        plan["simulation_summary"]["boundaries_mm"]["B4"]
    )


def test_slicer_import_of_a_line_drawn_in_slicer(
    client: TestClient, phantom_scan: dict[str, Any]
) -> None:
    path = phantom_scan["ground_truth"]["default_path"]
    doc = {
        "@schema": "https://raw.githubusercontent.com/slicer/slicer/main/Modules/Loadable/"
        "Markups/Resources/Schema/markups-schema-v1.0.3.json#",
        "markups": [
            {
                "type": "Line",
                "name": "L",
                "coordinateSystem": "LPS",
                "coordinateUnits": "mm",
                "controlPoints": [
                    {"id": "1", "label": "L-1", "position": path["entry_mm"]},
                    {"id": "2", "label": "L-2", "position": path["target_mm"]},
                ],
            }
        ],
    }
    r = client.post(
        "/api/plans/import-slicer",
        json={
            "scan_id": phantom_scan["id"],
            "document": doc,
            "name": "from Slicer",
            "drill": {"diameter_mm": 2.5},
        },
    )
    assert r.status_code == 201, r.text
    body = r.json()
    assert body["name"] == "from Slicer"
    assert body["drill"]["diameter_mm"] == 2.5
    assert body["entry_mm"] == pytest.approx(path["entry_mm"])
    bad = json.loads(json.dumps(doc))
    bad["markups"][0]["controlPoints"].pop()
    r = client.post(
        "/api/plans/import-slicer", json={"scan_id": phantom_scan["id"], "document": bad}
    )
    assert r.status_code == 422
    assert "two defined control points" in r.json()["detail"]
    r = client.post("/api/plans/import-slicer", json={"scan_id": "nope", "document": doc})
    assert r.status_code == 404
    r = client.get("/api/plans/nope/slicer.mrk.json")
    assert r.status_code == 404


# --- patient frames (issue 13) -------------------------------------------------------------

_LPS_RAS = np.array([-1.0, -1.0, 1.0])


def test_scan_answers_carry_their_frame(client: TestClient, phantom_scan: dict[str, Any]) -> None:
    assert phantom_scan["frame_source"] == "assumed"
    np.testing.assert_array_equal(phantom_scan["patient_T_image"], np.eye(4))
    data = (TEST_DATA / "test25a.nii").read_bytes()
    r = client.post("/api/scans", files={"file": ("test25a.nii", data)})
    assert r.status_code == 201, r.text
    body = r.json()
    assert body["frame_source"] == "nifti"
    assert (
        client.get(f"/api/scans/{body['id']}").json()["patient_T_image"]
        == (body["patient_T_image"])
    )


def test_slicer_export_and_import_are_in_the_patient_frame(client: TestClient) -> None:
    """The issue's case: test25a.nii's voxel (12, 12, 0) is at RAS (7.055, 7.633, 1.717) by
    nibabel's affine; a plan there must be exported at that place, not mirrored."""
    import nibabel as nib

    path = TEST_DATA / "test25a.nii"
    img: Any = nib.load(path)
    affine = np.asarray(img.affine)
    scan = client.post("/api/scans", files={"file": ("test25a.nii", path.read_bytes())}).json()
    origin, spacing = np.asarray(scan["origin_mm"]), np.asarray(scan["spacing_mm"])
    vox_entry, vox_target = np.array([12.0, 12.0, 0.0]), np.array([12.0, 12.0, 24.0])
    entry, target = origin + vox_entry * spacing, origin + vox_target * spacing
    r = client.post(
        "/api/plans",
        json={"scan_id": scan["id"], "entry_mm": entry.tolist(), "target_mm": target.tolist()},
    )
    assert r.status_code == 201, r.text
    plan = r.json()
    exported = client.get(f"/api/plans/{plan['id']}/export").json()
    assert exported["scan"]["patient_T_image"] == scan["patient_T_image"]
    assert exported["scan"]["frame_source"] == "nifti"
    want_ras = np.array([affine @ [*vox_entry, 1.0], affine @ [*vox_target, 1.0]])[:, :3]
    assert want_ras[0] == pytest.approx([7.055, 7.633, 1.717], abs=1e-3)
    for system, flip in (("LPS", _LPS_RAS), ("RAS", np.ones(3))):
        doc = client.get(
            f"/api/plans/{plan['id']}/slicer.mrk.json", params={"coordinate_system": system}
        ).json()
        pts = np.array([cp["position"] for cp in doc["markups"][0]["controlPoints"]])
        np.testing.assert_allclose(pts, want_ras * flip, atol=0.01, err_msg=system)
        back = client.post(
            "/api/plans/import-slicer", json={"scan_id": scan["id"], "document": doc}
        )
        assert back.status_code == 201, back.text
        np.testing.assert_allclose(back.json()["entry_mm"], entry, atol=1e-6)
        np.testing.assert_allclose(back.json()["target_mm"], target, atol=1e-6)


def test_old_databases_get_identity_assumed_frames(tmp_path: Path) -> None:
    """A database made before scans had frames: the columns appear, old rows identity/assumed."""
    import sqlalchemy as sa

    from app.db import ScanRow, make_engine

    url = f"sqlite:///{tmp_path / 'old.db'}"
    old = sa.create_engine(url)
    with old.begin() as conn:
        conn.execute(
            sa.text(
                "CREATE TABLE scans (id VARCHAR(32) PRIMARY KEY, name VARCHAR(255), "
                "kind VARCHAR(16), created_at DATETIME, original_filename VARCHAR(255), "
                "sha256 VARCHAR(64), n_points INTEGER, meta JSON)"
            )
        )
        conn.execute(
            sa.text(
                "INSERT INTO scans VALUES ('a', 'old', 'volume', '2026-01-01 00:00:00', "
                "'x.npy', 'ff', 3, '{}')"
            )
        )
    old.dispose()
    engine = make_engine(url)
    try:
        with sa.orm.Session(engine) as s:
            row = s.get(ScanRow, "a")
            assert row is not None
            assert row.frame_source == "assumed"
            np.testing.assert_array_equal(row.patient_T_image, np.eye(4))
    finally:
        engine.dispose()
    make_engine(url).dispose()  # a second start finds the columns and changes nothing
