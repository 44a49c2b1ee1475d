"""The browser page against a real server: token, scans, plans, the force plot, export and
import, demo drilling on the live monitor, registration. Screenshots go to test-artifacts/."""

from __future__ import annotations

import json
import re
import uuid
from pathlib import Path
from typing import Any

import httpx
import pytest

from tests.app.conftest import TOKEN
from tests.e2e.conftest import VIEWPORT

PLOT_READY = "document.getElementById('force-plot')?.data"


def upload_file(name: str, mime: str, data: bytes) -> dict[str, Any]:
    """A file for playwright's set_input_files."""
    return {"name": name, "mimeType": mime, "buffer": data}


def test_token_is_asked_once_and_asked_again_when_refused(
    browser: Any, server: str, artifacts: Path
) -> None:
    context = browser.new_context(viewport=VIEWPORT, base_url=server, locale="en-US")
    page = context.new_page()
    page.set_default_timeout(15_000)
    page.goto("/#/scans")
    dialog = page.locator("#token-dialog")
    dialog.wait_for(state="visible")
    page.screenshot(path=artifacts / "token-dialog.png")
    page.fill("#token-input", "not-the-token")
    page.click("#token-dialog button[type=submit]")
    # the server answers 403: the dialog comes back and says so
    page.wait_for_selector("#token-message.error")
    assert "not accepted" in page.inner_text("#token-message")
    assert dialog.is_visible()
    page.fill("#token-input", TOKEN)
    page.click("#token-dialog button[type=submit]")
    page.wait_for_selector("#scans-list table, #scans-list .empty")
    assert not dialog.is_visible()
    assert page.evaluate("sessionStorage.getItem('bonedrill.token')") == TOKEN
    # kept for the tab: another view does not ask again
    page.goto("/#/plans")
    page.wait_for_selector("#plans-h")
    assert not dialog.is_visible()
    context.close()


def test_demo_phantom_button_adds_a_scan(page: Any, api: httpx.Client) -> None:
    before = len(api.get("/api/scans").json())
    page.goto("/#/scans")
    page.wait_for_selector("#scans-list table, #scans-list .empty")
    page.fill("#phantom-seed", "7")
    page.fill("#phantom-lateral", "4")
    page.click("#create-phantom")
    page.wait_for_selector("#phantom-msg.ok", timeout=30_000)
    scans = api.get("/api/scans").json()
    assert len(scans) == before + 1
    assert scans[-1]["kind"] == "phantom"
    assert page.locator(f'tr[data-scan-id="{scans[-1]["id"]}"]').count() == 1


def test_plan_page_draws_the_force_plot_and_downloads_the_export(
    page: Any, api: httpx.Client, plan: dict[str, Any], artifacts: Path
) -> None:
    pid = plan["id"]
    page.goto(f"/#/plans/{pid}")
    page.wait_for_function(f"{PLOT_READY} && document.querySelector('#force-plot .main-svg')")
    fig = page.evaluate(
        """() => {
            const d = document.getElementById('force-plot');
            return {
                n: d.data[0].x.length,
                y_max: Math.max(...d.data[0].y),
                names: d.data.map(t => t.name),
                shapes: d.layout.shapes.length,
                labels: d.layout.annotations.map(a => a.text),
                path_len: document.querySelector('#force-plot .scatterlayer .js-line')
                    .getAttribute('d').length,
            };
        }"""
    )
    sim = api.post(f"/api/plans/{pid}/simulate").json()
    assert fig["n"] == len(sim["depth_mm"]) > 100
    assert fig["y_max"] == pytest.approx(max(sim["force_N"]), rel=1e-9)
    assert fig["path_len"] > 500  # the drawn svg line, not an empty box
    labels = " ".join(fig["labels"])
    for name in ("cortical 1", "cancellous", "cortical 2", "B1", "B4", "f_th1", "f_th4", "P_s5"):
        assert name in labels
    assert fig["shapes"] >= 3 + 4 + 4  # layer bands, B1..B4 and P_s2..P_s5 lines
    kp = plan["simulation_summary"]["key_parameters"]
    key_text = page.inner_text("#key-parameters")
    assert f"{kp['f_peak1']:.2f} N" in key_text
    assert f"{kp['h_s']:.2f} mm" in key_text
    # the viewer is this server's /viewer/ (the address the session call answers)
    page.wait_for_function("document.querySelector('#open-viewer').hasAttribute('aria-disabled')")
    assert page.get_attribute("#open-viewer", "href") == f"/viewer/?plan={pid}"
    assert "off on this server" in page.get_attribute("#open-viewer", "title")  # viser_port=0
    cookies = {c["name"]: c for c in page.context.cookies()}
    assert cookies["bonedrill_viewer"]["httpOnly"]
    assert cookies["bonedrill_viewer"]["sameSite"] == "Strict"
    assert cookies["bonedrill_viewer"]["path"] == "/viewer"
    page.screenshot(path=artifacts / "plan-detail.png", full_page=True)

    # hover shows values; a drag zooms the depth axis
    box = page.locator("#force-plot .nsewdrag").first.bounding_box()
    page.mouse.move(box["x"] + box["width"] * 0.3, box["y"] + box["height"] * 0.5)
    page.wait_for_selector("#force-plot .hoverlayer .hovertext, #force-plot .hoverlayer .legend")
    page.mouse.down()
    page.mouse.move(box["x"] + box["width"] * 0.6, box["y"] + box["height"] * 0.5, steps=5)
    page.mouse.up()
    page.wait_for_function(
        f"document.getElementById('force-plot').layout.xaxis.range[0] > {sim['depth_mm'][0] + 0.5}"
    )

    page.click("#simulate-again")
    page.wait_for_selector("#plan-msg.ok")
    assert page.evaluate("document.getElementById('force-plot').data[0].x.length") == fig["n"]

    with page.expect_download() as info:
        page.click("#download-plan")
    download = info.value
    assert download.suggested_filename == f"plan-{pid}.json"
    saved = Path(download.path()).read_text()
    exported = api.get(f"/api/plans/{pid}/export")
    assert saved == exported.text
    assert json.loads(saved) == exported.json()


def test_plan_created_from_the_form_with_the_phantom_path(
    page: Any, phantom: dict[str, Any], plan: dict[str, Any], artifacts: Path
) -> None:
    page.goto(f"/#/plans?scan={phantom['id']}")
    page.wait_for_selector("#plan-form")
    default = phantom["ground_truth"]["default_path"]
    assert float(page.input_value("#entry-z")) == pytest.approx(default["entry_mm"][2], abs=1e-3)
    assert float(page.input_value("#target-z")) == pytest.approx(default["target_mm"][2], abs=1e-3)
    page.fill("#plan-name", "from the form")
    page.screenshot(path=artifacts / "plans.png", full_page=True)
    page.click("#create-plan")
    page.wait_for_url(re.compile(r"#/plans/[0-9a-f]+$"))
    page.wait_for_function(f"{PLOT_READY}?.[0]?.x.length > 100")
    assert page.inner_text("#plan-title") == "from the form"


def test_import_plan_json_from_the_file_picker(
    page: Any, api: httpx.Client, plan: dict[str, Any]
) -> None:
    doc = api.get(f"/api/plans/{plan['id']}/export").json()
    new_id = uuid.uuid4().hex
    doc["plan"]["id"] = new_id
    doc["plan"]["name"] = "imported copy"
    page.goto("/#/plans")
    page.wait_for_selector("#import-btn")
    page.set_input_files(
        "#import-file",
        files=[upload_file("plan.json", "application/json", json.dumps(doc).encode())],
    )
    page.wait_for_url(re.compile(f"#/plans/{new_id}$"))
    page.wait_for_selector("#plan-title")
    assert page.inner_text("#plan-title") == "imported copy"
    # a document that is not JSON is refused in words
    page.goto("/#/plans")
    page.wait_for_selector("#import-btn")
    page.set_input_files(
        "#import-file", files=[upload_file("junk.json", "application/json", b"{nope")]
    )
    page.wait_for_selector(".msg.error")
    assert "junk.json is not a JSON document" in page.inner_text(".msg.error")


def test_demo_drilling_passes_the_states_to_stop_at_cortical_2(
    page: Any, api: httpx.Client, phantom: dict[str, Any], artifacts: Path
) -> None:
    # The stall watchdog runs on wall time: on a busy 2-core machine a slow commit can hold
    # the demo feeder past the default 0.1 s and the run stops "stalled" (correctly shown, but
    # not the layer stop this test is about), so this plan allows 2 s.
    r = api.post(
        "/api/plans",
        json={
            "scan_id": phantom["id"],
            "name": "e2e demo drilling",
            **phantom["ground_truth"]["default_path"],
            "recognition": {"stop_at": 4, "stall_timeout_s": 2.0},
        },
    )
    assert r.status_code == 201, r.text
    pid = r.json()["id"]
    page.goto(f"/#/plans/{pid}/live")
    page.wait_for_selector("#conn.on")
    page.wait_for_function("document.getElementById('live-plot').data")
    # every text the indicator shows, in order
    page.evaluate(
        """() => {
            const el = document.getElementById('state-indicator');
            window.__seen = [el.innerText];
            new MutationObserver(() => {
                const t = el.innerText;
                if (t !== window.__seen[window.__seen.length - 1]) window.__seen.push(t);
            }).observe(el, {subtree: true, childList: true, characterData: true, attributes: true});
        }"""
    )
    page.fill("#demo-speed", "10")
    page.click("#demo-run")
    page.wait_for_function(
        "document.getElementById('indicator-state').textContent === 'Cancellous'", polling="raf"
    )
    page.screenshot(path=artifacts / "live-monitor-drilling.png")
    page.wait_for_function(
        "document.getElementById('indicator-state').textContent === 'STOP'", timeout=30_000
    )
    page.wait_for_selector("#accuracy-report", timeout=15_000)
    seen = [s.lower() for s in page.evaluate("window.__seen")]

    def first(word: str) -> int:
        hits = [i for i, s in enumerate(seen) if word in s]
        assert hits, f"the indicator never showed {word!r}: {seen}"
        return hits[0]

    # stop_at=4: the STOP comes with the entry into cortical 2 ("STOP / in cortical 2")
    assert first("cortical 1") < first("cancellous") < first("cortical 2") <= first("stop")
    assert "cortical 2" in seen[first("stop")]
    runs = api.get(f"/api/plans/{pid}/runs").json()
    run = runs[-1]
    assert run["stop"]
    assert run["state_name"] == "cortical 2"
    assert page.inner_text("#indicator-reason") == run["reason"] != ""
    assert "stop_at=4" in run["reason"]
    assert page.locator("#state-indicator").get_attribute("class") == "indicator stop"
    colour = page.evaluate(
        "getComputedStyle(document.getElementById('state-indicator')).backgroundColor"
    )
    assert colour == "rgb(220, 38, 38)"  # STOP is red
    n_live = page.evaluate(
        "(() => { const d = document.getElementById('live-plot'); "
        "return d.data.find(t => t.name === 'thrust (live)').x.length; })()"
    )
    assert n_live > 100
    report = api.get(f"/api/runs/{run['id']}", params={"samples": "false"}).json()
    rec = report["switch_positions"]["P_s3"]
    assert rec is not None
    assert f"{rec:.2f}" in page.inner_text("#accuracy-report")
    assert page.inner_text('#switch-table td[data-switch="P_s4"]') == (
        f"{report['switch_positions']['P_s4']:.2f}"
    )
    page.screenshot(path=artifacts / "live-monitor.png", full_page=True)


def test_upload_shows_progress_and_lists_the_scan(page: Any, api: httpx.Client) -> None:
    tif = Path(__file__).resolve().parents[1] / "data" / "bone_128x128x128.tif"
    page.goto("/#/scans")
    page.wait_for_selector("#upload-form")
    page.evaluate(
        """() => {
            const el = document.getElementById('upload-percent');
            window.__progress = [];
            new MutationObserver(() => window.__progress.push(el.textContent))
                .observe(el, {subtree: true, childList: true, characterData: true});
        }"""
    )
    page.set_input_files("#scan-file", str(tif))
    page.fill("#scan-spacing", "0.05,0.05,0.05")
    page.click("#upload-btn")
    page.wait_for_selector("#upload-msg.ok", timeout=30_000)
    assert "100 %" in page.evaluate("window.__progress")
    scan = api.get("/api/scans").json()[-1]
    assert scan["original_filename"] == tif.name
    assert scan["spacing_mm"] == [0.05, 0.05, 0.05]
    assert f"{scan['n_points']:,} points" in page.inner_text("#upload-msg")
    assert page.locator(f'tr[data-scan-id="{scan["id"]}"]').count() == 1


def test_corrupt_upload_shows_the_server_detail(page: Any, artifacts: Path) -> None:
    page.goto("/#/scans")
    page.wait_for_selector("#upload-form")
    page.set_input_files(
        "#scan-file",
        files=[upload_file("broken.tif", "image/tiff", b"this is not a tiff at all")],
    )
    page.click("#upload-btn")
    page.wait_for_selector("#upload-msg.error")
    text = page.inner_text("#upload-msg")
    assert "HTTP 400" in text
    assert "'broken.tif' is not a TIFF file" in text
    page.screenshot(path=artifacts / "scans-upload-error.png", full_page=True)
    page.set_input_files(
        "#scan-file",
        files=[upload_file("series.zip", "application/zip", b"PK\x03\x04 truncated")],
    )
    page.click("#upload-btn")
    page.wait_for_function(
        "(() => { const m = document.getElementById('upload-msg'); "
        "return m.classList.contains('error') && m.textContent.includes('series.zip'); })()"
    )
    assert "not a zip" in page.inner_text("#upload-msg")


def test_registration_shows_fre_and_residuals_and_stores_on_the_plan(
    page: Any, api: httpx.Client, phantom: dict[str, Any], artifacts: Path
) -> None:
    path = phantom["ground_truth"]["default_path"]
    other = api.post(
        "/api/plans",
        json={"scan_id": phantom["id"], "name": "to register", **path},
    ).json()
    page.goto(f"/#/registration?plan={other['id']}")
    page.wait_for_selector("#reg-form")
    assert page.input_value("#reg-plan") == other["id"]
    page.click("#reg-example")
    # example points are not stored on a plan without the explicit tick (issue 17)
    page.click("#reg-submit")
    page.wait_for_selector("#reg-fre")
    assert "not stored" in page.inner_text("#reg-msg")
    assert api.get(f"/api/plans/{other['id']}").json()["registration"] is None
    page.check("#reg-example-ok")
    page.click("#reg-submit")
    page.wait_for_function(
        "document.getElementById('reg-msg').textContent.includes('stored on the plan')"
    )
    image = [[float(v) for v in ln.split()] for ln in page.input_value("#fid-image").splitlines()]
    bone = [[float(v) for v in ln.split()] for ln in page.input_value("#fid-bone").splitlines()]
    expected = api.post(
        "/api/registration", json={"image_points": image, "bone_points": bone}
    ).json()
    assert page.inner_text("#reg-fre") == f"{expected['fre_mm']:.3f} mm"
    assert page.locator("tr.residual-row").count() == len(expected["residuals_mm"]) == 5
    page.screenshot(path=artifacts / "registration.png", full_page=True)
    stored = api.get(f"/api/plans/{other['id']}").json()
    assert stored["registration"]["fre_mm"] == pytest.approx(expected["fre_mm"], rel=1e-9)
    # the plan page now shows the path in the bone frame
    page.goto(f"/#/plans/{other['id']}")
    page.wait_for_selector("#path-h")
    path_text = page.inner_text("#path-h >> xpath=..")
    assert f"{stored['entry_bone_mm'][0]:.3f}" in path_text
    # a malformed line is refused before sending, naming the line
    page.goto("/#/registration")
    page.wait_for_selector("#reg-form")
    page.fill("#fid-image", "1 2 3\n4 5\n")
    page.fill("#fid-bone", "1 2 3\n4 5 6\n")
    page.click("#reg-submit")
    page.wait_for_selector("#reg-msg.error")
    assert "line 2" in page.inner_text("#reg-msg")


def test_without_the_plot_library_the_server_svg_is_shown(page: Any, plan: dict[str, Any]) -> None:
    page.route("**/vendor/plotly.min.js", lambda route: route.fulfill(status=404, body=""))
    page.goto(f"/#/plans/{plan['id']}")
    page.wait_for_selector("#force-plot-img")
    page.wait_for_function("document.getElementById('force-plot-img').naturalWidth > 100")
    assert "not available" in page.inner_text("#force-plot-box")
    page.goto(f"/#/plans/{plan['id']}/live")
    page.wait_for_selector("#conn.on")
    assert "not available" in page.inner_text("#live-plot")


def test_registration_refusal_names_and_highlights_the_swapped_pair(
    page: Any, api: httpx.Client, phantom: dict[str, Any], artifacts: Path
) -> None:
    path = phantom["ground_truth"]["default_path"]
    other = api.post(
        "/api/plans", json={"scan_id": phantom["id"], "name": "swapped", **path}
    ).json()
    image = [[0, 0, 0], [20, 0, 2], [0, 20, 4], [20, 20, 12], [8, 8, 18], [15, 3, 9]]
    bone = [[p[0] + 10.0, p[1] - 5.0, p[2] + 2.0] for p in image]
    bone[1], bone[4] = bone[4], bone[1]
    page.goto(f"/#/registration?plan={other['id']}")
    page.wait_for_selector("#reg-form")
    page.fill("#fid-image", "\n".join(" ".join(map(str, p)) for p in image))
    page.fill("#fid-bone", "x,y,z\n" + "\n".join(",".join(map(str, p)) for p in bone))
    page.click("#reg-submit")
    page.wait_for_selector("#reg-msg.error")
    assert "Not stored on the plan" in page.inner_text("#reg-msg")
    page.wait_for_selector("tr.outlier")
    assert page.locator("tr.outlier").count() == 2
    assert "Fiducials 2 and 5 look swapped" in page.inner_text("#reg-warnings")
    # judged against the plan without storing: the expected error at its target is shown
    assert "target" in page.inner_text("#reg-tre")
    page.screenshot(path=artifacts / "registration-refused.png", full_page=True)
    assert api.get(f"/api/plans/{other['id']}").json()["registration"] is None


def test_plan_page_shows_the_safety_verdict_layers_and_stop_depth(
    page: Any, api: httpx.Client, phantom: dict[str, Any], plan: dict[str, Any], artifacts: Path
) -> None:
    # a feasible plan: no red banner; stop depth, margin and layers beside the plot
    sim = api.post(f"/api/plans/{plan['id']}/simulate").json()
    v = sim["safety"]
    assert v["stop_feasible"] is True
    page.goto(f"/#/plans/{plan['id']}")
    page.wait_for_selector("#safety-verdict.msg.ok")
    assert page.locator(".banner-danger").count() == 0
    assert page.inner_text("#stop-depth") == f"{v['stop_depth_mm']:.2f} mm"
    assert page.inner_text("#stop-margin") == f"{v['margin_to_far_surface_mm']:.2f} mm"
    rows = page.locator("#stop-panel .layer-row")
    assert rows.count() == len(sim["layers"]) == 3
    assert "cancellous" in rows.nth(1).inner_text()
    assert f"{sim['layers'][1]['bvtv']:.2f}" in rows.nth(1).inner_text()

    # a path beside the bone: the red banner with the server's reasons, and no demo run
    hi = phantom["bounds_mm"][1]
    r = api.post(
        "/api/plans",
        json={
            "scan_id": phantom["id"],
            "name": "e2e path in the air",
            "entry_mm": [hi[0] + 10, hi[1] + 10, 0.0],
            "target_mm": [hi[0] + 10, hi[1] + 10, 9.0],
        },
    )
    assert r.status_code == 201, r.text
    air = r.json()
    reasons = api.post(f"/api/plans/{air['id']}/simulate").json()["safety"]["reasons"]
    assert reasons
    page.goto(f"/#/plans/{air['id']}")
    banner = page.locator("#safety-verdict.banner-danger")
    banner.wait_for()
    text = banner.inner_text()
    assert "NOT feasible" in text
    for reason in reasons:
        assert reason in text
    colour = page.evaluate(
        "getComputedStyle(document.getElementById('safety-verdict')).backgroundColor"
    )
    assert colour == "rgb(185, 28, 28)"  # red, not a muted note
    assert page.inner_text("#stop-depth") == "\u2014 mm"
    assert page.locator("#no-layers").is_visible()
    page.screenshot(path=artifacts / "plan-safety-banner.png", full_page=True)
    page.goto(f"/#/plans/{air['id']}/live")
    page.click("#demo-run")
    page.wait_for_selector("#demo-msg.error")
    assert "automatic stop not feasible" in page.inner_text("#demo-msg")
    assert api.get(f"/api/plans/{air['id']}/runs").json() == []


def test_an_empty_coordinate_is_refused_not_read_as_zero(
    page: Any, api: httpx.Client, phantom: dict[str, Any]
) -> None:
    before = len(api.get("/api/plans").json())
    page.goto(f"/#/plans?scan={phantom['id']}")
    page.wait_for_selector("#plan-form")
    page.fill("#target-y", "")
    page.click("#create-plan")
    page.wait_for_selector("#create-msg.error")
    assert "three numbers" in page.inner_text("#create-msg")
    assert len(api.get("/api/plans").json()) == before  # nothing stored
