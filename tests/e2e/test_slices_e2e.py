"""The planning view in a real browser: pick entry and target on slices, simulate, and find the
plan stored with the picked coordinates; window/level changes the image. Screenshots go to
test-artifacts/ (gitignored)."""

from __future__ import annotations

import io
import json
import zipfile
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import pytest

from tests.conftest import shared_data
from tests.e2e.slice_view import geometry, screen_xy, wait_drawn

PLOT_READY = "document.querySelector('#slices-force .main-svg')"


def _seq(page: Any, kind: str) -> int:
    return int(page.get_attribute(f"#slice-{kind}", "data-seq") or 0)


def _scroll_to(page: Any, kind: str, value_mm: float, step_mm: float) -> None:
    """Wheel through the slices until the panel shows the plane at value_mm."""
    page.hover(f"#slice-{kind}")
    for _ in range(200):
        pos = float(page.get_attribute(f"#slice-{kind}", "data-position"))
        if abs(pos - value_mm) < step_mm / 2:
            break
        page.mouse.wheel(0, 100 if value_mm > pos else -100)
        page.wait_for_timeout(20)
    page.wait_for_function(
        f"Math.abs(JSON.parse(document.getElementById('slice-{kind}')?.dataset.geometry || '{{}}')"
        f".position_mm - {value_mm}) < {step_mm / 2}"
    )


def _pixels(page: Any, kind: str) -> np.ndarray:
    data = page.evaluate(
        f"""() => {{
            const c = document.getElementById('slice-{kind}');
            return Array.from(c.getContext('2d').getImageData(0, 0, c.width, c.height).data);
        }}"""
    )
    return np.asarray(data, dtype=np.uint8)


def _pick_and_simulate(
    page: Any, api: httpx.Client, kind: str, entry: list[float], target: list[float]
) -> tuple[dict[str, Any], float]:
    x, y = screen_xy(page, kind, entry)
    seq = _seq(page, kind)
    page.mouse.click(x, y)
    wait_drawn(page, kind, seq)
    x, y = screen_xy(page, kind, target)
    page.mouse.click(x, y)
    wait_drawn(page, "inline")
    page.click("#slices-simulate")
    page.wait_for_selector("#slices-msg[data-plan-id]", timeout=60_000)
    page.wait_for_function(PLOT_READY, timeout=30_000)
    plan_id = page.get_attribute("#slices-msg", "data-plan-id")
    ms = float(page.get_attribute("#slices-sim-time", "data-ms"))
    plan = api.get(f"/api/plans/{plan_id}").json()
    return plan, ms


def test_pick_on_the_phantom_slices_simulate_and_store_the_picked_path(
    page: Any, api: httpx.Client, phantom: dict[str, Any], artifacts: Path
) -> None:
    info = api.get(f"/api/scans/{phantom['id']}/image").json()
    spacing = np.asarray(info["spacing_mm"])
    truth = phantom["ground_truth"]["default_path"]
    entry, target = truth["entry_mm"], truth["target_mm"]
    page.goto(f"/#/scans/{phantom['id']}/slices")
    for kind in ("axial", "coronal", "sagittal"):
        wait_drawn(page, kind)
    # the default coronal plane is the volume's middle y, where the phantom's default path runs
    assert geometry(page, "coronal")["position_mm"] == pytest.approx(entry[1], abs=1e-9)
    plan, ms = _pick_and_simulate(page, api, "coronal", entry, target)
    half_voxel = spacing / 2
    assert np.all(np.abs(np.asarray(plan["entry_mm"]) - entry) <= half_voxel), plan["entry_mm"]
    assert np.all(np.abs(np.asarray(plan["target_mm"]) - target) <= half_voxel), plan["target_mm"]
    # the picks moved the axial plane to the last picked point (kept inside the volume: the
    # phantom's default target lies half a voxel past its last slice)
    z = min(max(plan["target_mm"][2], info["bounds_mm"][0][2]), info["bounds_mm"][1][2])
    assert geometry(page, "axial")["position_mm"] == pytest.approx(z)
    assert "B1, B2, B3, B4" in page.inner_text("#slices-msg.ok")
    print(f"phantom: click to drawn simulation {ms:.0f} ms")
    page.screenshot(path=artifacts / "slices-phantom.png", full_page=True)

    # the reslice and the force plot share the depth axis: hovering at a depth on the
    # reslice draws that depth on the plot
    d = np.asarray(plan["target_mm"]) - plan["entry_mm"]
    depth = 4.0
    page.mouse.move(
        *screen_xy(page, "inline", list(plan["entry_mm"] + depth * d / np.linalg.norm(d)))
    )
    page.wait_for_function("document.getElementById('slices-force').layout.shapes.length > 0")
    hover_x = page.evaluate(
        "(() => { const s = document.getElementById('slices-force').layout.shapes;"
        " return s[s.length - 1].x0; })()"
    )
    assert hover_x == pytest.approx(depth, abs=geometry(page, "inline")["pixel_mm"])
    assert "depth 4.0" in page.inner_text("#slices-cursor")

    # drag the target marker 1 mm along +x and 1 mm up (-z) on the coronal slice
    moved = [target[0] + 1.0, target[1], target[2] - 1.0]
    x0, y0 = screen_xy(page, "coronal", plan["target_mm"])
    x1, y1 = screen_xy(page, "coronal", moved)
    page.mouse.move(x0, y0)
    page.mouse.down()
    page.mouse.move(x1, y1, steps=5)
    page.mouse.up()
    shown = json.loads(page.get_attribute("#slices-picks", "data-target"))
    assert np.all(np.abs(np.asarray(shown) - moved) <= half_voxel), shown
    page.click("#slices-simulate")
    page.wait_for_function(
        f"document.getElementById('slices-msg').dataset.planId !== '{plan['id']}'"
    )
    page.wait_for_selector("#slices-msg.ok")
    second = api.get(f"/api/plans/{page.get_attribute('#slices-msg', 'data-plan-id')}").json()
    assert np.all(np.abs(np.asarray(second["target_mm"]) - moved) <= half_voxel)
    np.testing.assert_allclose(second["entry_mm"], plan["entry_mm"])

    # window/level: a preset and a right-drag both change the image
    before = _pixels(page, "axial")
    seq = _seq(page, "axial")
    page.click("#slices-preset-full")
    wait_drawn(page, "axial", seq)
    full = _pixels(page, "axial")
    assert np.abs(full.astype(int) - before.astype(int)).mean() > 2
    box = page.locator("#slice-sagittal").bounding_box()
    cx, cy = box["x"] + box["width"] / 2, box["y"] + box["height"] / 2
    seq = _seq(page, "axial")
    page.mouse.move(cx, cy)
    page.mouse.down(button="right")
    page.mouse.move(cx - 120, cy + 60, steps=4)
    page.mouse.up(button="right")
    page.wait_for_function(
        "!document.getElementById('slices-preset-full').matches('[aria-pressed=true]')"
    )
    wait_drawn(page, "axial", seq)
    page.wait_for_timeout(300)  # the last of the drag's requests
    dragged = _pixels(page, "axial")
    assert np.abs(dragged.astype(int) - full.astype(int)).mean() > 2
    assert page.inner_text("#slices-window").startswith("W ")
    page.screenshot(path=artifacts / "slices-phantom-window.png", full_page=True)


def test_plan_page_links_to_its_slices(page: Any, plan: dict[str, Any]) -> None:
    page.goto(f"/#/plans/{plan['id']}")
    page.click("#open-slices")
    page.wait_for_function(PLOT_READY, timeout=30_000)
    picks = page.get_attribute("#slices-picks", "data-entry")
    np.testing.assert_allclose(json.loads(picks), plan["entry_mm"])


def _zip(folder: Path) -> bytes:
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", zipfile.ZIP_DEFLATED) as zf:
        for f in sorted(folder.glob("*.DCM")):
            zf.write(f, f.name)
    return buf.getvalue()


def test_pick_a_tibia_path_on_the_clinical_ct_axial_slice(
    page: Any, api: httpx.Client, artifacts: Path
) -> None:
    folder = shared_data("bonelab_clinicalCT_lowerleg")
    r = api.post("/api/scans", files={"file": ("lowerleg.zip", _zip(folder))})
    assert r.status_code == 201, r.text
    scan = r.json()
    info = api.get(f"/api/scans/{scan['id']}/image").json()
    spacing = np.asarray(info["spacing_mm"])
    # medio-lateral across the left tibia's shaft (as tests/services/test_real_scans.py)
    entry, target = [-150.0, 75.0, -1381.9], [-100.0, 75.0, -1381.9]
    page.goto(f"/#/scans/{scan['id']}/slices")
    wait_drawn(page, "axial")
    _scroll_to(page, "axial", entry[2], spacing[2])
    plan, ms = _pick_and_simulate(page, api, "axial", entry, target)
    half_voxel = spacing / 2
    assert np.all(np.abs(np.asarray(plan["entry_mm"]) - entry) <= half_voxel), plan["entry_mm"]
    assert np.all(np.abs(np.asarray(plan["target_mm"]) - target) <= half_voxel), plan["target_mm"]
    letters = geometry(page, "axial")["letters"]
    assert set(letters.values()) <= {"R", "L", "A", "P", "S", "I", "+x", "-x", "+y", "-y"}
    message = page.inner_text("#slices-msg")
    print(f"clinical CT: click to drawn simulation {ms:.0f} ms; {message}")
    if "B1, B2, B3, B4" not in message:  # a partial answer is said in plain words, not green
        assert page.locator("#slices-msg.warn").count() == 1
        assert "cannot be trusted" in page.inner_text("#slices-warnings")
    page.screenshot(path=artifacts / "slices-clinical-ct.png", full_page=True)
