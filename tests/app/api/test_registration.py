"""POST /api/registration: checks with reasons, TRE at the plan, refusals, surface refinement,
and the validation of imported transforms (issue 17)."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from app.config import Settings


def _rigid(rot_deg, t_mm) -> np.ndarray:
    m = np.eye(4)
    m[:3, :3] = Rotation.from_euler("xyz", rot_deg, degrees=True).as_matrix()
    m[:3, 3] = t_mm
    return m


def _apply(m: np.ndarray, p) -> np.ndarray:
    return np.asarray(p, dtype=float) @ m[:3, :3].T + m[:3, 3]


BONE_T_IMAGE = _rigid((10.0, -20.0, 30.0), (50.0, -20.0, 120.0))


def _fiducials(plan, rng, n=6) -> np.ndarray:
    """Screws within 15 mm of the middle of the plan's path (image frame, mm)."""
    mid = 0.5 * (np.asarray(plan["entry_mm"]) + np.asarray(plan["target_mm"]))
    return mid + rng.uniform(-15.0, 15.0, (n, 3))


def _post(client, img, bone, **extra):
    body = {"image_points": np.asarray(img).tolist(), "bone_points": np.asarray(bone).tolist()}
    return client.post("/api/registration", json=body | extra)


def test_registration_and_storing_on_plan(client, plan):
    """Moved here from tests/app/test_api.py, with the issue-17 fields."""
    rng = np.random.default_rng(0)
    img = rng.uniform(0, 50, (5, 3))
    ang = np.radians(30)
    rot = np.array([[np.cos(ang), -np.sin(ang), 0], [np.sin(ang), np.cos(ang), 0], [0, 0, 1]])
    bone = img @ rot.T + [10, -5, 2]
    r = _post(client, img, bone, plan_id=plan["id"])
    assert r.status_code == 200, r.text
    out = r.json()
    assert out["fre_mm"] < 1e-9
    assert out["stored"] is True
    assert out["accepted_high_fre"] is False
    np.testing.assert_allclose(np.array(out["bone_T_image"])[:3, :3], rot, atol=1e-9)
    p = client.get(f"/api/plans/{plan['id']}").json()
    np.testing.assert_allclose(p["entry_bone_mm"], rot @ np.array(p["entry_mm"]) + [10, -5, 2])
    stored = p["registration"]
    assert stored["method"] == "paired-point"
    np.testing.assert_allclose(stored["image_points"], img)
    assert stored["tre_mm"] == out["tre_mm"]
    exported = client.get(f"/api/plans/{plan['id']}/export").json()
    assert exported["path_bone"]["frame"] == "bone"


@pytest.mark.parametrize(
    ("image", "bone", "word"),
    [
        ([[0, 0, 0], [1, 0, 0]], [[0, 0, 0], [1, 0, 0]], "3"),
        ([[0, 0, 0], [1, 0, 0], [2, 0, 0]], [[0, 0, 0], [1, 0, 0], [2, 0, 0]], "collinear"),
        ([[0, 0, 0], [1, 0, 0], [0, 1, 0]], [[0, 0, 0], [1, 0, 0]], "pair"),
    ],
)
def test_degenerate_fiducials_refused(client, image, bone, word):
    """Moved here from tests/app/test_api.py."""
    r = client.post("/api/registration", json={"image_points": image, "bone_points": bone})
    assert r.status_code == 422, r.text
    assert word in r.json()["detail"]


def test_tre_at_the_plan_beside_fre(client, plan):
    """0.25 mm noise on each side: the answer's TRE at entry and target is Fitzpatrick's, and
    it is what a second, independent set of draws observes at the target (within 25 %)."""
    rng = np.random.default_rng(1)
    fid = _fiducials(plan, rng)
    sigma = 0.25 / math.sqrt(3)
    observed, estimated = [], []
    for _ in range(40):
        img = fid + rng.normal(0, sigma, fid.shape)
        bone = _apply(BONE_T_IMAGE, fid) + rng.normal(0, sigma, fid.shape)
        r = _post(
            client,
            img,
            bone,
            target_image_points=[plan["target_mm"]],
            target_bone_points=[_apply(BONE_T_IMAGE, plan["target_mm"]).tolist()],
        )
        assert r.status_code == 200, r.text
        out = r.json()
        assert out["tre_mm"] is None  # no plan named: no plan points to estimate at
        assert out["target_errors_mm"][0] == pytest.approx(out["observed_tre_mm"])
        observed.append(out["observed_tre_mm"])
    r = _post(client, img, bone, plan_id=plan["id"])
    assert r.status_code == 200, r.text
    out = r.json()
    assert set(out["tre_mm"]) == {"entry", "target"}
    assert out["tre_p95_mm"]["target"] > out["tre_mm"]["target"]
    assert "at the target" in out["tre_sentence"]
    assert out["fle_mm"] == pytest.approx(out["fre_mm"] * math.sqrt(6 / 4))
    for _ in range(40):
        img = fid + rng.normal(0, sigma, fid.shape)
        bone = _apply(BONE_T_IMAGE, fid) + rng.normal(0, sigma, fid.shape)
        estimated.append(_post(client, img, bone, plan_id=plan["id"]).json()["tre_mm"]["target"])
    rms_observed = math.sqrt(np.mean(np.square(observed)))
    print(
        f"TRE at the target: observed RMS {rms_observed:.3f} mm, estimated {np.mean(estimated):.3f}"
    )
    assert np.mean(estimated) == pytest.approx(rms_observed, rel=0.25)


def test_a_swapped_pair_is_refused_on_a_plan_unless_accepted_then_marked(client, plan):
    rng = np.random.default_rng(2)
    fid = _fiducials(plan, rng)
    img, bone = fid, _apply(BONE_T_IMAGE, fid) + rng.normal(0, 0.05, fid.shape)
    bone[[0, 3]] = bone[[3, 0]]
    before = client.get(f"/api/plans/{plan['id']}").json()
    r = _post(client, img, bone, plan_id=plan["id"])
    assert r.status_code == 409, r.text
    detail = r.json()["detail"]
    assert "Not stored" in detail
    assert "accept_high_fre" in detail
    assert client.get(f"/api/plans/{plan['id']}").json()["bone_T_image"] == before["bone_T_image"]
    # judged against the plan without storing, the same answer names the pair
    r = _post(client, img, bone, plan_id=plan["id"], store=False)
    assert r.status_code == 200, r.text
    out = r.json()
    assert out["stored"] is False
    assert out["tre_mm"]["target"] > 2.0
    assert client.get(f"/api/plans/{plan['id']}").json()["bone_T_image"] == before["bone_T_image"]
    assert out["flagged_fiducials"] == [0, 3]
    assert any("Fiducials 1 and 4 look swapped" in w for w in out["warnings"])
    # stored on explicit acceptance, with the red mark on the plan
    r = _post(client, img, bone, plan_id=plan["id"], accept_high_fre=True)
    assert r.status_code == 200, r.text
    assert r.json()["accepted_high_fre"] is True
    stored = client.get(f"/api/plans/{plan['id']}").json()["registration"]
    assert stored["accepted_high_fre"] is True
    assert stored["fre_mm"] > 2.0


def test_one_fiducial_moved_5mm_is_named(client, plan):
    rng = np.random.default_rng(3)
    fid = _fiducials(plan, rng)
    bone = _apply(BONE_T_IMAGE, fid) + rng.normal(0, 0.05, fid.shape)
    bone[4] += [5.0, 0.0, 0.0]
    out = _post(client, fid, bone).json()
    assert out["flagged_fiducials"] == [4]
    assert out["leave_one_out_error_mm"][4] == pytest.approx(5.0, abs=0.3)
    assert any(w.startswith("Fiducial 5 stands out") for w in out["warnings"])


def test_metres_against_millimetres_is_refused_even_when_accepting_high_fre(client, plan):
    rng = np.random.default_rng(4)
    fid = _fiducials(plan, rng)
    r = _post(client, fid / 1000.0, _apply(BONE_T_IMAGE, fid), plan_id=plan["id"])
    assert r.status_code == 409
    assert "image points look like metres" in r.json()["detail"]
    r = _post(
        client, fid / 1000.0, _apply(BONE_T_IMAGE, fid), plan_id=plan["id"], accept_high_fre=True
    )
    assert r.status_code == 409
    assert "accept_high_fre" not in r.json()["detail"]
    out = _post(client, fid / 1000.0, _apply(BONE_T_IMAGE, fid)).json()
    assert out["scale"] == pytest.approx(1000.0, rel=1e-6)


def test_nearly_collinear_fiducials_are_named(client):
    rng = np.random.default_rng(5)
    line = np.outer(np.linspace(-15, 15, 6), [1.0, 0.3, 0.1]) + rng.normal(0, 0.2, (6, 3))
    out = _post(client, line, _apply(BONE_T_IMAGE, line)).json()
    assert any("nearly collinear" in w for w in out["warnings"])


def test_max_fre_is_a_setting(client, plan, monkeypatch):
    monkeypatch.setenv("BONEDRILL_MAX_FRE_MM", "4.5")
    assert Settings().max_fre_mm == 4.5
    rng = np.random.default_rng(6)
    fid = _fiducials(plan, rng)
    bone = _apply(BONE_T_IMAGE, fid) + rng.normal(0, 3.0 / math.sqrt(3), fid.shape)
    fre = _post(client, fid, bone).json()["fre_mm"]
    assert 2.0 < fre < 4.5, fre
    assert _post(client, fid, bone, plan_id=plan["id"]).status_code == 409
    monkeypatch.setattr(client.app.state.settings, "max_fre_mm", 4.5)
    r = _post(client, fid, bone, plan_id=plan["id"])
    assert r.status_code == 200, r.text
    assert r.json()["accepted_high_fre"] is False


def _surface_truth(scan, rng, n):
    """Points on the phantom's top face and two cut faces (their cortical bands), image mm."""
    truth = scan["ground_truth"]
    half = 0.5 * scan["spacing_mm"][0]
    top_z = truth["centre_mm"][2]
    _, t1, t12, total = truth["offsets_mm"]
    lat = min(scan["bounds_mm"][1][:2])  # the cut faces: x and y from 0 to lat (voxel centres)
    k = n // 3
    top = np.c_[rng.uniform(0.3, lat - 0.3, (k, 2)), np.full(k, top_z)]

    def band(m):
        near = rng.uniform(top_z + 0.1, top_z + t1 - 0.1, m)
        far = rng.uniform(top_z + t12 + 0.1, top_z + total - 0.1, m)
        return np.where(rng.random(m) < 0.5, near, far)

    side_x = np.c_[np.full(k, -half), rng.uniform(0.3, lat - 0.3, k), band(k)]
    side_y = np.c_[rng.uniform(0.3, lat - 0.3, k), np.full(k, -half), band(k)]
    return np.vstack([top, side_x, side_y])


def test_surface_refinement_on_the_plan_scan(client, plan, phantom_scan):
    """Paired-point result 2 mm / 2 degrees off; 300 surface points with 0.1 mm noise bring the
    target within 0.5 mm, and the plan records the refinement."""
    scan = client.get(f"/api/scans/{phantom_scan['id']}").json()
    rng = np.random.default_rng(7)
    target = np.asarray(plan["target_mm"])
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    rot = Rotation.from_rotvec(math.radians(2.0) * axis).as_matrix()
    centre = _apply(BONE_T_IMAGE, scan["ground_truth"]["centre_mm"])
    off = np.eye(4)
    off[:3, :3] = rot
    off[:3, 3] = centre - rot @ centre + [2.0, 0.0, 0.0]
    start = off @ BONE_T_IMAGE  # what the fiducials say
    fid = _fiducials(plan, rng)
    surface = _apply(BONE_T_IMAGE, _surface_truth(scan, rng, 300)) + rng.normal(0, 0.1, (300, 3))
    r = _post(client, fid, _apply(start, fid), plan_id=plan["id"], surface_points=surface.tolist())
    assert r.status_code == 200, r.text
    out = r.json()
    ref = out["refinement"]
    assert ref["accepted"], ref["reason"]
    before = np.linalg.norm(_apply(start, target) - _apply(BONE_T_IMAGE, target))
    after = np.linalg.norm(
        _apply(np.array(out["bone_T_image"]), target) - _apply(BONE_T_IMAGE, target)
    )
    print(f"target error {before:.2f} mm -> {after:.3f} mm, fitness {ref['fitness']:.2f}")
    assert before > 1.5
    assert after <= 0.5
    assert ref["shift_mm"]["target"] == pytest.approx(before, abs=0.5)
    assert 0 < ref["uncertainty_mm"] < 0.1
    assert "refined on the bone surface" in out["tre_sentence"]
    np.testing.assert_allclose(ref["paired_bone_T_image"], start, atol=1e-9)
    stored = client.get(f"/api/plans/{plan['id']}").json()
    assert stored["registration"]["method"] == "paired-point + surface ICP"
    np.testing.assert_allclose(stored["bone_T_image"], out["bone_T_image"])
    # the same points 30 mm away: refused with the reason, the paired-point result stands
    r = _post(
        client,
        fid,
        _apply(start, fid),
        plan_id=plan["id"],
        surface_points=(surface + [30.0, 0, 0]).tolist(),
    )
    out = r.json()
    assert out["refinement"]["accepted"] is False
    assert any("Surface refinement refused: No bone surface" in w for w in out["warnings"])
    np.testing.assert_allclose(out["bone_T_image"], start, atol=1e-9)
    # surface points need a plan (its scan)
    r = _post(client, fid, _apply(start, fid), surface_points=surface.tolist())
    assert r.status_code == 422
    assert "plan_id" in r.json()["detail"]


def test_imported_transforms_are_validated(client, plan):
    rng = np.random.default_rng(8)
    fid = _fiducials(plan, rng)
    assert _post(client, fid, _apply(BONE_T_IMAGE, fid), plan_id=plan["id"]).status_code == 200
    doc = client.get(f"/api/plans/{plan['id']}/export").json()

    def attempt(mutate):
        d = json.loads(json.dumps(doc))
        d["plan"]["id"] = f"{int(rng.integers(1 << 62)):032x}"  # a new id, of the exported form
        mutate(d)
        return client.post("/api/plans/import", json=d)

    r = attempt(lambda d: None)
    assert r.status_code == 201, r.text

    def collapse(d):  # every point onto one: entry and target the same, FRE 0.01 mm
        d["plan"]["bone_T_image"] = [[0, 0, 0, 5], [0, 0, 0, 5], [0, 0, 0, 5], [0, 0, 0, 1]]

    r = attempt(collapse)
    assert r.status_code == 422
    assert "not orthonormal" in r.json()["detail"]

    def mirror(d):
        d["plan"]["bone_T_image"][2] = [-v for v in d["plan"]["bone_T_image"][2]]

    assert "reflection" in attempt(mirror).json()["detail"]

    def nudge(d):  # still rigid, but no longer what its own fiducials give
        d["plan"]["bone_T_image"][0][3] += 1.0

    r = attempt(nudge)
    assert r.status_code == 422
    assert "disagrees with its own fiducials by 1" in r.json()["detail"]


def test_a_stored_registration_is_told_to_the_live_subscribers(client, plan, monkeypatch):
    """The OpenIGTLink publisher keeps each plan's frame; storing a registration must tell it
    (a RegistrationChanged event) with the new bone_T_image, and judging alone must not."""
    told: list[tuple[str, object]] = []
    manager = client.app.state.manager
    monkeypatch.setattr(manager, "registration_changed", lambda pid, m: told.append((pid, m)))
    rng = np.random.default_rng(9)
    fid = _fiducials(plan, rng)
    assert _post(client, fid, _apply(BONE_T_IMAGE, fid)).status_code == 200
    assert told == []  # nothing stored, nothing to tell
    r = _post(client, fid, _apply(BONE_T_IMAGE, fid), plan_id=plan["id"])
    assert r.status_code == 200
    assert [pid for pid, _ in told] == [plan["id"]]
    np.testing.assert_allclose(told[0][1], r.json()["bone_T_image"])
