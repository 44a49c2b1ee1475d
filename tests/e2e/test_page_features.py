"""Page features for what had only the API (issue 15 item 5): rename and delete of scans and
plans, DICOM study information, short plan ids, Slicer markups out and in, the material fit
from a recording over the model, a recording replayed into the monitor, and a path that
misses the bone refused before anything is stored. Screenshots go to test-artifacts/."""

from __future__ import annotations

import io
import json
import re
import zipfile
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import pytest

from tests.conftest import TEST_DATA

SCALE = 1.2  # the recording's "true" material: 1.2 x the plan's


def _phantom(api: httpx.Client, seed: int) -> dict[str, Any]:
    r = api.post("/api/scans/phantom", json={"seed": seed, "lateral_mm": 4.0})
    assert r.status_code == 201, r.text
    return r.json()


def _plan(api: httpx.Client, scan: dict[str, Any], name: str, **extra: Any) -> dict[str, Any]:
    path = scan["ground_truth"]["default_path"]
    body = {"scan_id": scan["id"], "name": name, **path} | extra
    r = api.post("/api/plans", json=body)
    assert r.status_code == 201, r.text
    return r.json()


def _file(name: str, mime: str, data: bytes) -> dict[str, Any]:
    return {"name": name, "mimeType": mime, "buffer": data}


# --- scans: study, rename, delete ------------------------------------------------------------


def test_scan_study_rename_and_delete_with_its_plans(
    page: Any, api: httpx.Client, artifacts: Path
) -> None:
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w") as zf:
        for f in sorted((TEST_DATA / "clinicalct_3slices").iterdir()):
            zf.write(f, f.name)
    r = api.post("/api/scans", files={"file": ("leg-ct.zip", buf.getvalue())})
    assert r.status_code == 201, r.text
    ct = r.json()
    doomed = _phantom(api, seed=21)
    doomed_plan = _plan(api, doomed, "to be deleted")

    page.goto("/#/scans")
    row = page.locator(f'tr[data-scan-id="{ct["id"]}"]')
    row.wait_for()
    study = row.locator(".study").inner_text()
    assert "CT" in study
    assert "2001-05-28" in study
    assert "side not stated" in study
    assert "SUBJECT005B" not in page.inner_text("#scans-list")  # no patient name by default
    page.screenshot(path=artifacts / "scans-study.png", full_page=True)

    row.locator('[data-action="rename-scan"]').click()
    page.fill("#rename-input", "   ")
    page.click("#rename-ok")
    page.wait_for_selector("#rename-msg.error")
    page.fill("#rename-input", "lower legs, clinical CT")
    page.click("#rename-ok")
    row.locator(".scan-name", has_text="lower legs, clinical CT").wait_for()
    assert api.get(f"/api/scans/{ct['id']}").json()["name"] == "lower legs, clinical CT"

    drow = page.locator(f'tr[data-scan-id="{doomed["id"]}"]')
    drow.locator('[data-action="delete-scan"]').click()
    text = page.inner_text("#confirm-text")
    assert "1 plan" in text
    assert "cannot be undone" in text
    page.click("#confirm-cancel")  # cancelled: nothing deleted
    assert api.get(f"/api/scans/{doomed['id']}").status_code == 200
    drow.locator('[data-action="delete-scan"]').click()
    page.click("#confirm-ok")
    drow.wait_for(state="detached")
    assert api.get(f"/api/scans/{doomed['id']}").status_code == 404
    assert api.get(f"/api/plans/{doomed_plan['id']}").status_code == 404
    assert page.locator(f'tr[data-scan-id="{ct["id"]}"]').count() == 1


# --- plans: rename, delete, short ids ----------------------------------------------------------


def test_plan_rename_delete_and_short_id(page: Any, api: httpx.Client, phantom: dict) -> None:
    plan = _plan(api, phantom, "short id plan")
    page.goto(f"/#/plans/{plan['id'][:8]}")
    page.wait_for_url(re.compile(rf"#/plans/{plan['id']}$"))
    page.wait_for_selector("#plan-title")
    assert page.inner_text("#plan-title") == "short id plan"

    page.goto("/#/plans/zzzz")
    page.wait_for_selector(".view .msg.error")
    assert "No plan has an id starting with" in page.inner_text(".view .msg.error")

    page.goto(f"/#/plans/{plan['id']}")
    page.wait_for_selector("#plan-title")
    page.click('.page-head [data-action="rename-plan"]')
    page.fill("#rename-input", "renamed on the page")
    page.click("#rename-ok")
    page.wait_for_function(
        "document.getElementById('plan-title').textContent === 'renamed on the page'"
    )
    assert api.get(f"/api/plans/{plan['id']}").json()["name"] == "renamed on the page"

    page.goto("/#/plans")
    prow = page.locator(f'tr[data-plan-id="{plan["id"]}"]')
    assert "renamed on the page" in prow.inner_text()
    prow.locator('[data-action="delete-plan"]').click()
    page.click("#confirm-ok")
    prow.wait_for(state="detached")
    assert api.get(f"/api/plans/{plan['id']}").status_code == 404


def test_a_path_beside_the_bone_is_refused_before_it_is_stored(
    page: Any, api: httpx.Client, phantom: dict[str, Any], artifacts: Path
) -> None:
    before = len(api.get("/api/plans").json())
    hi = phantom["bounds_mm"][1]
    page.goto(f"/#/plans?scan={phantom['id']}")
    page.wait_for_selector("#plan-form")
    for axis, v in zip("xyz", (hi[0] + 10, hi[1] + 10, 0.0), strict=True):
        page.fill(f"#entry-{axis}", str(v))
    for axis, v in zip("xyz", (hi[0] + 10, hi[1] + 10, 9.0), strict=True):
        page.fill(f"#target-{axis}", str(v))
    page.click("#create-plan")
    page.wait_for_selector("#create-msg.error")
    text = page.inner_text("#create-msg")
    assert "does not meet bone" in text
    page.screenshot(path=artifacts / "plan-misses-bone.png", full_page=True)
    assert len(api.get("/api/plans").json()) == before  # nothing stored


# --- Slicer markups ----------------------------------------------------------------------------


def test_slicer_markup_download_and_import(
    page: Any, api: httpx.Client, phantom: dict[str, Any], plan: dict[str, Any]
) -> None:
    page.goto(f"/#/plans/{plan['id']}")
    page.wait_for_selector("#download-slicer")
    with page.expect_download() as info:
        page.click("#download-slicer")
    saved = Path(info.value.path()).read_text()
    assert saved == api.get(f"/api/plans/{plan['id']}/slicer.mrk.json").text
    doc = json.loads(saved)
    assert doc["markups"][0]["type"] == "Line"

    page.goto(f"/#/plans?scan={phantom['id']}")
    page.wait_for_selector("#plan-form")
    before = {p["id"] for p in api.get("/api/plans").json()}
    page.set_input_files("#slicer-file", _file("path.mrk.json", "application/json", saved.encode()))
    page.wait_for_url(re.compile(r"#/plans/[0-9a-f]{32}$"))
    new_id = page.url.rsplit("/", 1)[-1]
    assert new_id not in before
    made = api.get(f"/api/plans/{new_id}").json()
    assert made["scan_id"] == phantom["id"]
    np.testing.assert_allclose(made["entry_mm"], plan["entry_mm"], atol=1e-3)
    np.testing.assert_allclose(made["target_mm"], plan["target_mm"], atol=1e-3)

    page.goto(f"/#/plans?scan={phantom['id']}")
    page.wait_for_selector("#plan-form")
    page.set_input_files("#slicer-file", _file("bad.mrk.json", "application/json", b'{"a": 1}'))
    page.wait_for_selector(".view .msg.error")
    assert "Slicer markup could not be imported" in page.inner_text(".view .msg.error")


# --- recordings --------------------------------------------------------------------------------


def _recording_csv(api: httpx.Client, plan: dict[str, Any]) -> bytes:
    """A wrench log of the plan drilled with 1.2 x its material: truth, then noise (seeded)."""
    truth = {k: v * SCALE for k, v in plan["material"].items()}
    sim = api.post(f"/api/plans/{plan['id']}/simulate", json={"material": truth}).json()
    feed = plan["drill"]["feed_mm_s"]
    d0, d1 = sim["depth_mm"][0], sim["depth_mm"][-1]
    rate_hz = 100.0
    t_air = np.arange(0, 0.5, 1 / rate_hz)  # the tip held in air first (the tare)
    t_drill = np.arange(0, (d1 - d0) / feed, 1 / rate_hz)
    t = np.concatenate([t_air, 0.5 + t_drill])
    depth = np.concatenate([np.full(t_air.size, d0), d0 + feed * t_drill])
    force = np.interp(depth, sim["depth_mm"], sim["force_N"])
    force[: t_air.size] = 0.0
    rng = np.random.default_rng(0)
    force = force + rng.normal(0.0, 0.05, force.size)
    lines = ["t_s,depth_mm,fx,fy,fz,tx,ty,tz"]
    lines += [f"{a:.4f},{d:.5f},0,0,{f:.5f},0,0,0" for a, d, f in zip(t, depth, force, strict=True)]
    return ("\n".join(lines) + "\n").encode()


def test_identify_from_a_recording_shows_the_fit_over_the_model(
    page: Any, api: httpx.Client, phantom: dict[str, Any], artifacts: Path
) -> None:
    plan = _plan(api, phantom, "identify on the page")
    csv = _recording_csv(api, plan)
    page.goto(f"/#/plans/{plan['id']}")
    page.wait_for_selector("#identify-form")
    page.click("#identify-btn")
    page.wait_for_selector("#identify-msg.error")  # no file chosen: said, nothing sent
    page.set_input_files("#identify-file", _file("run.csv", "text/csv", csv))
    page.click("#identify-btn")
    page.wait_for_selector("#identify-msg.ok", timeout=60_000)
    page.wait_for_function("document.getElementById('fit-plot')?.data")
    names = page.evaluate("document.getElementById('fit-plot').data.map(t => t.name)")
    assert "model, the plan's material" in names
    assert "model, fitted material" in names
    assert "recording" in names  # the measured curve the server fitted, drawn over the model
    page.screenshot(path=artifacts / "identify-fit.png", full_page=True)
    rows = page.locator("#identify-out table").first.locator("tbody tr")
    shown = {}
    for i in range(rows.count()):
        cells = rows.nth(i).locator("td")
        shown[cells.nth(0).inner_text()] = float(cells.nth(2).inner_text().split()[0])
    for k in ("K_p1", "K_s", "K_p2"):
        assert shown[k] == pytest.approx(plan["material"][k] * SCALE, rel=0.05), k


def test_replay_a_recording_into_the_monitor(
    page: Any, api: httpx.Client, phantom: dict[str, Any], artifacts: Path
) -> None:
    plan = _plan(api, phantom, "replay on the page")
    csv = _recording_csv(api, plan)
    page.goto(f"/#/plans/{plan['id']}/live")
    page.wait_for_selector("#replay-form")
    page.set_input_files("#replay-file", _file("run.csv", "text/csv", csv))
    page.click("#replay-btn")
    page.wait_for_selector("#replay-msg.warn, #replay-msg.ok", timeout=60_000)
    runs = api.get(f"/api/plans/{plan['id']}/runs").json()
    assert len(runs) == 1
    assert runs[0]["source"] == "replay"
    assert runs[0]["stop"] is True  # stop_at 4: the recognizer stops at cortical 2
    msg = page.inner_text("#replay-msg")
    assert runs[0]["id"][:8] in msg
    assert "STOP" in msg
    # the monitor followed the replayed run and lists it among the recorded runs
    page.wait_for_function(
        f"document.getElementById('readout-run').textContent === '{runs[0]['id'][:8]}'"
    )
    page.wait_for_function("document.getElementById('runs-box').textContent.includes('replay')")
    page.screenshot(path=artifacts / "replay-monitor.png", full_page=True)
