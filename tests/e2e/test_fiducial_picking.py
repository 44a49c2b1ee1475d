"""Issue 17 item 5 in a real browser: the image-side fiducials of a registration are picked on the
phantom's slices, registered against bone points made in the test from a known bone_T_image
(FRE small, stored on the plan), and with one bone point moved 5 mm the fiducial the server
names is highlighted on the registration page and on the slices."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from tests.conftest import TEST_DATA
from tests.e2e.slice_view import geometry, pixel_of, screen_xy, wait_drawn

ORTHO_AXIS = {"axial": 2, "coronal": 1, "sagittal": 0}
FIDUCIAL_RGB = (0x22, 0xD3, 0xEE)  # slices.js COLOUR.fiducial
FLAGGED_RGB = (0xFF, 0x00, 0xFF)  # slices.js COLOUR.flagged


def _click_at(page: Any, kind: str, p_mm: np.ndarray) -> None:
    page.mouse.click(*screen_xy(page, kind, p_mm))


def _rgb_at(page: Any, kind: str, p_mm: np.ndarray) -> tuple[int, int, int]:
    col, row = pixel_of(page, kind, p_mm)
    rgba = page.evaluate(
        "([id, c, r]) => Array.from(document.getElementById(id).getContext('2d')"
        ".getImageData(c, r, 1, 1).data)",
        [f"slice-{kind}", round(col), round(row)],
    )
    return int(rgba[0]), int(rgba[1]), int(rgba[2])


def _fiducials(page: Any) -> tuple[np.ndarray, list[int]]:
    points = json.loads(page.get_attribute("#slices-fiducial-list", "data-points"))
    flagged = json.loads(page.get_attribute("#slices-fiducial-list", "data-flagged"))
    return np.asarray(points, dtype=float), flagged


def _image_points_on_page(page: Any) -> np.ndarray:
    text = page.input_value("#fid-image")
    return np.asarray([[float(v) for v in line.split()] for line in text.splitlines()])


def _register(page: Any, bone: np.ndarray) -> None:
    page.fill("#fid-bone", "\n".join(" ".join(f"{v:.6f}" for v in p) for p in bone))
    page.evaluate("document.getElementById('reg-fre')?.remove()")
    page.click("#reg-submit")
    page.wait_for_selector("#reg-fre")


def test_fiducials_picked_on_the_slices_register_and_the_outlier_is_highlighted(
    page: Any, api: httpx.Client, phantom: dict[str, Any], artifacts: Path
) -> None:
    path = phantom["ground_truth"]["default_path"]
    r = api.post(
        "/api/plans",
        json={
            "scan_id": phantom["id"],
            "name": "e2e fiducials picked on slices",
            "entry_mm": path["entry_mm"],
            "target_mm": path["target_mm"],
        },
    )
    assert r.status_code == 201, r.text
    plan_id = r.json()["id"]
    entry = np.asarray(path["entry_mm"])
    # a plan on another scan (the real NIfTI cube), to choose by mistake
    r = api.post(
        "/api/scans", files={"file": ("test25a.nii", (TEST_DATA / "test25a.nii").read_bytes())}
    )
    assert r.status_code == 201, r.text
    other = r.json()
    o, sp = np.asarray(other["origin_mm"]), np.asarray(other["spacing_mm"])
    r = api.post(
        "/api/plans",
        json={
            "scan_id": other["id"],
            "name": "e2e plan on another scan",
            "entry_mm": (o + np.array([12.0, 12.0, 0.0]) * sp).tolist(),
            "target_mm": (o + np.array([12.0, 12.0, 24.0]) * sp).tolist(),
        },
    )
    assert r.status_code == 201, r.text
    other_plan_id = r.json()["id"]

    page.goto(f"/#/plans/{plan_id}/slices")
    for kind in ORTHO_AXIS:
        wait_drawn(page, kind)
    # the planes start at the plan's entry: axial z, coronal y, sagittal x
    planes = {k: geometry(page, k)["position_mm"] for k in ORTHO_AXIS}
    assert planes["coronal"] == pytest.approx(entry[1])
    assert planes["sagittal"] == pytest.approx(entry[0])

    # two fiducials on each of the three planes: a set spread in 3D (not coplanar)
    wanted_2d = {
        "axial": [(1.0, 1.0), (5.0, 1.5)],
        "coronal": [(1.0, 8.0), (5.0, 6.0)],
        "sagittal": [(0.8, 4.0), (5.2, 9.0)],
    }
    wanted: list[tuple[str, np.ndarray]] = []
    for kind, pairs in wanted_2d.items():
        axis = ORTHO_AXIS[kind]
        for a, b in pairs:
            p = np.empty(3)
            p[axis] = planes[kind]
            p[[i for i in range(3) if i != axis]] = (a, b)
            wanted.append((kind, p))

    page.click("#slices-mode-fiducial")
    assert page.get_attribute("#slices-mode-fiducial", "aria-pressed") == "true"
    assert page.is_disabled("#slices-use-fiducials")
    for n, (kind, p) in enumerate(wanted, start=1):
        _click_at(page, kind, p)
        page.wait_for_function(
            f"document.querySelectorAll('#slices-fiducial-list li').length === {n}"
        )
    picked, flagged = _fiducials(page)
    assert flagged == []
    pixel_mm = geometry(page, "axial")["pixel_mm"]
    # each pick is the clicked image-frame point (within a screen pixel), on its plane exactly
    for (kind, p), q in zip(wanted, picked, strict=True):
        assert np.max(np.abs(q - p)) <= 1.5 * pixel_mm, (kind, p, q)
        assert q[ORTHO_AXIS[kind]] == pytest.approx(p[ORTHO_AXIS[kind]], abs=1e-9)
    # the entry did not move: fiducial clicks never set the plan's points
    assert json.loads(page.get_attribute("#slices-picks", "data-entry")) == pytest.approx(
        list(entry)
    )
    # numbered markers, drawn on their own slice in the fiducial colour
    for kind, _ in wanted:
        wait_drawn(page, kind)
    for (kind, _), q in zip(wanted, picked, strict=True):
        assert _rgb_at(page, kind, q) == FIDUCIAL_RGB, kind
    page.screenshot(path=artifacts / "fiducials-picked.png", full_page=True)

    # use them for registration: the registration page opens with them filled in, on this plan
    page.click("#slices-use-fiducials")
    page.wait_for_selector("#reg-picked-list")
    assert page.input_value("#reg-plan") == plan_id
    image = _image_points_on_page(page)
    np.testing.assert_allclose(image, picked, atol=5e-4)  # written with 3 decimals
    assert page.locator("#reg-picked-list li").count() == 6

    rot_axis = np.array([0.3, -0.5, 0.81])
    rot = Rotation.from_rotvec(np.deg2rad(35.0) * rot_axis / np.linalg.norm(rot_axis))
    bone_T_image = np.eye(4)
    bone_T_image[:3, :3] = rot.as_matrix()
    bone_T_image[:3, 3] = (12.0, -40.0, 105.0)
    bone = image @ bone_T_image[:3, :3].T + bone_T_image[:3, 3]

    # a plan on another scan is refused before anything is sent: these points are this scan's
    page.select_option("#reg-plan", other_plan_id)
    page.fill("#fid-bone", "\n".join(" ".join(f"{v:.6f}" for v in p) for p in bone))
    page.click("#reg-submit")
    page.wait_for_selector("#reg-msg.error")
    assert "another scan" in page.inner_text("#reg-msg")
    assert page.locator("#reg-fre").count() == 0
    assert api.get(f"/api/plans/{other_plan_id}").json()["registration"] is None
    page.select_option("#reg-plan", plan_id)

    _register(page, bone)
    page.wait_for_function(
        "document.getElementById('reg-msg').textContent.includes('stored on the plan')"
    )
    stored = api.get(f"/api/plans/{plan_id}").json()
    assert stored["registration"]["fre_mm"] < 0.01
    np.testing.assert_allclose(stored["registration"]["image_points"], image, atol=1e-9)
    np.testing.assert_allclose(np.asarray(stored["bone_T_image"]), bone_T_image, atol=1e-4)
    assert float(page.inner_text("#reg-fre").split()[0]) < 0.01
    assert page.locator("#reg-picked-list li.outlier").count() == 0

    # one bone point moved 5 mm: the server names that fiducial, and the page highlights it
    moved = 2
    bad = bone.copy()
    bad[moved] += (5.0, 0.0, 0.0)
    _register(page, bad)
    page.wait_for_selector("#reg-picked-list li.outlier")
    outliers = page.locator("#reg-picked-list li.outlier")
    assert outliers.count() == 1
    assert outliers.inner_text().startswith(f"F{moved + 1} ")
    assert page.locator("tr.residual-row.outlier").count() == 1
    assert f"Fiducial {moved + 1} stands out" in page.inner_text("#reg-warnings")
    # never a green answer for it: stored with warnings, or refused
    assert page.locator("#reg-msg.warn, #reg-msg.error").count() == 1
    page.screenshot(path=artifacts / "fiducials-registered-outlier.png", full_page=True)

    # back on the slices, the flagged fiducial is drawn in the highlight colour, the others not
    page.click("#reg-picked-back")
    page.wait_for_selector("#slices-fiducial-list li.outlier")
    for kind in ORTHO_AXIS:
        wait_drawn(page, kind)
    again, flagged = _fiducials(page)
    np.testing.assert_allclose(again, picked, atol=1e-12)
    assert flagged == [moved]
    assert page.get_attribute("#slices-fiducial-list li.outlier", "data-index") == str(moved)
    for i, ((kind, _), q) in enumerate(zip(wanted, picked, strict=True)):
        assert _rgb_at(page, kind, q) == (FLAGGED_RGB if i == moved else FIDUCIAL_RGB), i
    page.screenshot(path=artifacts / "fiducials-outlier-on-slices.png", full_page=True)
