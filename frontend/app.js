// bonedrill browser page: a hash router and the scan / plan views. It talks only to the
// routes of spec/api.md; every number shown comes from the server.

import { api, askToken, download, ensureToken, forgetToken, loadMeta, meta, upload } from "./js/api.js";
import { forceFigure, layerKind, plotlyReady, rgba } from "./js/plots.js";
import { liveView } from "./js/live.js";
import { registrationSummary, registrationView } from "./js/registration.js";
import { slicesView } from "./js/slices.js";
import {
  identifyCard, planActions, replayCard, resolvePlanPrefix, scanActions, slicerExportButton, slicerImportControl, studyText,
} from "./js/manage.js";
import { clear, fmt, fmtDate, fmtVec, h, kvTable, onJsonFile, planName, say, table, toast, xyzInputs } from "./js/ui.js";

const main = document.getElementById("main");

// --- router ------------------------------------------------------------------------------

const routes = [
  [/^\/scans$/, "scans", (root, ctx) => scansView(root, ctx)],
  [/^\/plans$/, "plans", (root, ctx) => plansView(root, ctx)],
  [/^\/plans\/([\w-]+)$/, "plans", (root, ctx, id) => planView(root, ctx, id)],
  [/^\/plans\/([\w-]+)\/live$/, "plans", (root, ctx, id) => liveWithReplay(root, ctx, id)],
  [/^\/registration$/, "registration", (root, ctx) => registrationView(root, ctx)],
  [/^\/scans\/([\w-]+)\/slices$/, "scans", (root, ctx, id) => slicesView(root, ctx, { scanId: id })],
  [/^\/plans\/([\w-]+)\/slices$/, "plans", (root, ctx, id) => slicesView(root, ctx, { planId: id })],
];

let current = null;

function parseHash() {
  const raw = location.hash.replace(/^#/, "") || "/plans";
  const [path, qs] = raw.split("?");
  return { path, query: new URLSearchParams(qs || "") };
}

async function route() {
  if (current) current.leave();
  const { path, query } = parseHash();
  const leaveFns = [];
  const ctx = {
    query,
    alive: true,
    onLeave(fn) {
      if (ctx.alive) leaveFns.push(fn);
      else fn();
    },
    leave() {
      ctx.alive = false;
      for (const fn of leaveFns.splice(0)) {
        try {
          fn();
        } catch (exc) {
          console.warn("leaving the view:", exc);
        }
      }
    },
  };
  current = ctx;
  const root = h("div", { class: "view" });
  clear(main, root);
  let found = null;
  for (const [re, nav, view] of routes) {
    const m = re.exec(path);
    if (m) {
      found = [nav, view, m.slice(1)];
      break;
    }
  }
  if (!found) {
    location.replace("#/plans");
    return;
  }
  const [nav, view, args] = found;
  for (const a of document.querySelectorAll(".mainnav a")) {
    if (a.dataset.nav === nav) a.setAttribute("aria-current", "page");
    else a.removeAttribute("aria-current");
  }
  try {
    await view(root, ctx, ...args);
  } catch (exc) {
    if (!ctx.alive) return;
    console.error(exc);
    clear(
      root,
      h(
        "div",
        { class: "card" },
        h("h1", {}, "This page could not be shown"),
        h("p", { class: "msg error", role: "alert" }, exc.detail || exc.message || String(exc)),
        h("p", {}, h("a", { href: "#/plans" }, "Back to the plans")),
      ),
    );
  }
}

// --- scans -------------------------------------------------------------------------------

const SCAN_ACCEPT = ".zip,.dcm,.tif,.tiff,.npy,.npz,.nii,.nii.gz,.ply,.pcd";

function scanRows(scans, msgEl, refresh) {
  if (!scans.length) return h("p", { class: "empty" }, "No scans yet: upload one or create a demo phantom.");
  return h(
    "div",
    { class: "table-scroll" },
    table(
      [
        { label: "Name" },
        { label: "Kind" },
        { label: "Points", num: true },
        { label: "Bounds (mm)" },
        { label: "Voxel (mm)" },
        { label: "Threshold", num: true },
        { label: "Study" },
        { label: "Created" },
        { label: "" },
      ],
      scans.map((s) => [
        h("span", { class: "scan-name" }, s.name),
        h("span", { class: `tag ${s.kind}` }, s.kind),
        s.n_points.toLocaleString(),
        h("span", { class: "mono" }, `${fmtVec(s.bounds_mm[0], 1)} \u2013 ${fmtVec(s.bounds_mm[1], 1)}`),
        s.spacing_mm ? h("span", { class: "mono" }, s.spacing_mm.map((v) => fmt(v, 3)).join(" \u00d7 ")) : "\u2014",
        s.threshold === null ? "\u2014" : fmt(s.threshold, 1),
        h("span", { class: "study small" }, studyText(s) || "\u2014"),
        fmtDate(s.created_at),
        h("span", { class: "row-actions" }, h("a", { href: `#/plans?scan=${encodeURIComponent(s.id)}` }, "Plan a path \u2192"),
          s.kind === "cloud" ? null : [" \u00b7 ", h("a", { href: `#/scans/${s.id}/slices`, class: "slices-link" }, "on slices")],
          " ", scanActions(s, msgEl, refresh)),
      ]),
      { rowAttrs: (i) => ({ "data-scan-id": scans[i].id }) },
    ),
  );
}

async function scansView(root, ctx) {
  const listBox = h("div", { id: "scans-list" }, h("p", { class: "muted" }, "Loading\u2026"));
  const listMsg = h("div", { class: "msg", id: "scans-msg" });
  const refresh = async () => clear(listBox, scanRows(await api("/api/scans"), listMsg, refresh));

  // demo phantom
  const seed = h("input", { type: "number", id: "phantom-seed", min: 0, step: 1, value: 0 });
  const lateral = h("input", { type: "number", id: "phantom-lateral", min: 3, max: 40, step: "any", value: 8 });
  const phantomMsg = h("div", { class: "msg", id: "phantom-msg" });
  const phantomBtn = h("button", { type: "button", class: "primary", id: "create-phantom" }, "Create demo phantom");
  phantomBtn.addEventListener("click", async () => {
    phantomBtn.disabled = true;
    say(phantomMsg, "info", "Generating the phantom (a few seconds)\u2026");
    try {
      const s = await api("/api/scans/phantom", {
        method: "POST",
        json: { seed: Number(seed.value) || 0, lateral_mm: Number(lateral.value) || 8 },
      });
      say(phantomMsg, "ok", `Phantom \u201c${s.name}\u201d created: ${s.n_points.toLocaleString()} points.`);
      await refresh();
    } catch (exc) {
      say(phantomMsg, "error", `The phantom could not be created: ${exc.detail || exc.message}`);
    } finally {
      phantomBtn.disabled = false;
    }
  });

  // upload
  const file = h("input", { type: "file", id: "scan-file", name: "file", accept: SCAN_ACCEPT, required: true });
  const spacing = h("input", { type: "text", id: "scan-spacing", name: "spacing_mm", placeholder: "0.05 or 0.05,0.05,0.05", size: 22 });
  const threshold = h("input", { type: "number", id: "scan-threshold", name: "threshold", step: "any", placeholder: "Otsu" });
  const origin = h("input", { type: "text", id: "scan-origin", name: "origin_mm", placeholder: "0,0,0", size: 14 });
  const progress = h("progress", { id: "upload-progress", max: 100, value: 0, hidden: true, "aria-label": "Upload progress" });
  const percent = h("span", { id: "upload-percent", class: "muted small" });
  const uploadMsg = h("div", { class: "msg", id: "upload-msg" });
  const uploadBtn = h("button", { type: "submit", class: "primary", id: "upload-btn" }, "Upload scan");
  const form = h(
    "form",
    { id: "upload-form", novalidate: true },
    h(
      "div",
      { class: "form-row" },
      h("div", { class: "field" }, h("label", { for: "scan-file" }, "Scan file"), file,
        h("span", { class: "hint" }, "DICOM series (.zip), TIFF stack, NumPy (.npy/.npz), NIfTI, PLY/PCD cloud")),
      h("div", { class: "field" }, h("label", { for: "scan-spacing" }, "Voxel spacing (mm)"), spacing,
        h("span", { class: "hint" }, "x,y,z, when the file lacks it")),
      h("div", { class: "field" }, h("label", { for: "scan-threshold" }, "Bone threshold"), threshold,
        h("span", { class: "hint" }, "optional")),
      h("div", { class: "field" }, h("label", { for: "scan-origin" }, "Origin (mm)"), origin,
        h("span", { class: "hint" }, "optional")),
    ),
    h("div", { class: "toolbar" }, uploadBtn, progress, percent),
    uploadMsg,
  );
  form.addEventListener("submit", async (ev) => {
    ev.preventDefault();
    const f = file.files[0];
    if (!f) {
      say(uploadMsg, "error", "Choose a scan file first.");
      return;
    }
    const fd = new FormData();
    fd.append("file", f, f.name);
    if (spacing.value.trim()) fd.append("spacing_mm", spacing.value.trim());
    if (threshold.value.trim()) fd.append("threshold", threshold.value.trim());
    if (origin.value.trim()) fd.append("origin_mm", origin.value.trim());
    uploadBtn.disabled = true;
    progress.hidden = false;
    progress.value = 0;
    say(uploadMsg, "info", `Uploading ${f.name}\u2026`);
    try {
      const s = await upload("/api/scans", fd, (frac) => {
        if (frac === null) {
          progress.value = 100;
          percent.textContent = "100 %";
          say(uploadMsg, "info", "Uploaded; the server is reconstructing the point cloud\u2026");
        } else {
          progress.value = Math.round(frac * 100);
          percent.textContent = `${Math.round(frac * 100)} %`;
        }
      });
      say(uploadMsg, "ok", `Scan \u201c${s.name}\u201d stored: ${s.n_points.toLocaleString()} points.`);
      form.reset();
      await refresh();
    } catch (exc) {
      const code = exc.status ? ` (HTTP ${exc.status})` : "";
      say(uploadMsg, "error", `The server refused the scan${code}: ${exc.detail || exc.message}`);
    } finally {
      uploadBtn.disabled = false;
      progress.hidden = true;
      percent.textContent = "";
    }
  });

  clear(
    root,
    h("div", { class: "page-head" }, h("div", { class: "titles" }, h("h1", {}, "Scans"),
      h("div", { class: "sub" }, "Micro-CT volumes and point clouds of the bone, reconstructed on the server."))),
    h("section", { class: "card", "aria-labelledby": "scans-h" }, h("h2", { id: "scans-h" }, "Stored scans"), listMsg, listBox),
    h(
      "div",
      { class: "grid grid-2" },
      h("section", { class: "card", "aria-labelledby": "upload-h" }, h("h2", { id: "upload-h" }, "Upload a scan"), form),
      h(
        "section",
        { class: "card", "aria-labelledby": "phantom-h" },
        h("h2", { id: "phantom-h" }, "Demo phantom"),
        h("p", { class: "muted small" }, "A synthetic lamellar bone (cortical 1 / cancellous / cortical 2) with known layer surfaces, for trying the planner without a scan."),
        h("div", { class: "form-row" },
          h("div", { class: "field" }, h("label", { for: "phantom-seed" }, "Seed"), seed),
          h("div", { class: "field" }, h("label", { for: "phantom-lateral" }, "Lateral size (mm)"), lateral),
          phantomBtn),
        phantomMsg,
      ),
    ),
  );
  await refresh();
}

// --- plans -------------------------------------------------------------------------------

function importControl(msgEl) {
  const input = h("input", { type: "file", accept: ".json,application/json", id: "import-file", class: "visually-hidden", hidden: true });
  const btn = h("button", { type: "button", id: "import-btn" }, "Import plan JSON\u2026");
  btn.addEventListener("click", () => input.click());
  onJsonFile(input, msgEl, async (doc) => {
    try {
      const plan = await api("/api/plans/import", { method: "POST", json: doc });
      toast(`Imported ${planName(plan)}`);
      location.hash = `#/plans/${plan.id}`;
    } catch (exc) {
      say(msgEl, "error", `The plan could not be imported: ${exc.detail || exc.message}`);
    }
  });
  return h("span", {}, btn, input);
}

function foundCount(summary) {
  if (!summary || !summary.boundaries_mm) return "\u2014";
  const b = summary.boundaries_mm;
  const n = ["B1", "B2", "B3", "B4"].filter((k) => b[k] !== null && b[k] !== undefined).length;
  return `${n} of 4`;
}

async function plansView(root, ctx) {
  const [plans, scans] = await Promise.all([api("/api/plans"), api("/api/scans")]);
  const scanName = Object.fromEntries(scans.map((s) => [s.id, s.name]));
  const listMsg = h("div", { class: "msg" });
  const list = plans.length
    ? h(
        "div",
        { class: "table-scroll" },
        table(
          [
            { label: "Plan" },
            { label: "Scan" },
            { label: "Length (mm)", num: true },
            { label: "Boundaries" },
            { label: "Registered" },
            { label: "Created" },
            { label: "" },
          ],
          [...plans].reverse().map((p) => [
            h("a", { href: `#/plans/${p.id}`, class: "plan-link" }, planName(p)),
            scanName[p.scan_id] || p.scan_id.slice(0, 8),
            fmt(p.simulation_summary && p.simulation_summary.path_length_mm, 2),
            foundCount(p.simulation_summary),
            p.registration ? h("span", { class: p.registration.accepted_high_fre ? "bad" : null }, `FRE ${fmt(p.registration.fre_mm, 2)} mm${p.registration.accepted_high_fre ? " (above the limit)" : ""}`) : "no",
            fmtDate(p.created_at),
            h("span", { class: "row-actions" }, h("a", { href: `#/plans/${p.id}/live` }, "Live monitor"), " ",
              planActions(p, listMsg, { renamed: () => route(), deleted: () => route() })),
          ]),
          { rowAttrs: (i) => ({ "data-plan-id": plans[plans.length - 1 - i].id }) },
        ),
      )
    : h("p", { class: "empty" }, "No plans yet: create one below.");

  // the new-plan form
  const scanSel = h(
    "select",
    { id: "plan-scan", name: "scan_id", required: true },
    scans.map((s) => h("option", { value: s.id }, `${s.name} (${s.kind}, ${s.n_points.toLocaleString()} points)`)),
  );
  const want = ctx.query.get("scan");
  if (want && scans.some((s) => s.id === want)) scanSel.value = want;
  else if (scans.length) scanSel.value = scans[scans.length - 1].id;
  const name = h("input", { type: "text", id: "plan-name", name: "name", maxlength: 255, placeholder: "e.g. left pedicle screw", size: 30 });
  const entry = xyzInputs("entry", "Entry point");
  const target = xyzInputs("target", "Target point");
  const bounds = h("p", { class: "muted small", id: "scan-bounds" });
  const prefill = h("button", { type: "button", id: "prefill-path" }, "Use the phantom\u2019s default path");
  const num = (id, label, value, attrs = {}) =>
    h("div", { class: "field" }, h("label", { for: id }, label), h("input", { type: "number", step: "any", id, value, ...attrs }));
  const stopAt = h(
    "select",
    { id: "plan-stop-at" },
    h("option", { value: "3" }, "entering cancellous (3)"),
    h("option", { value: "4", selected: true }, "entering cortical 2 (4)"),
    h("option", { value: "5" }, "penetrated (5)"),
    h("option", { value: "none" }, "never (no automatic stop)"),
  );
  const advanced = h(
    "details",
    {},
    h("summary", {}, "Drill and recognition settings"),
    h("div", { class: "form-row" },
      num("drill-diameter", "Drill diameter (mm)", 3.0, { min: 0.1 }),
      num("drill-angle", "Vertex angle (deg)", 118, { min: 1, max: 179 }),
      num("drill-feed", "Feed (mm/s)", 0.5, { min: 0.01 }),
      num("drill-rpm", "Spindle (rpm)", 8000, { min: 0 })),
    h("div", { class: "form-row" },
      h("div", { class: "field" }, h("label", { for: "plan-stop-at" }, "Stop when"), stopAt),
      num("rec-k1", "k1 (eq. 6)", 0.5, { min: 0.01, max: 0.99 }),
      num("rec-k2", "k2 (eq. 6)", 0.3, { min: 0.01, max: 0.99 })),
    h("p", { class: "muted small" }, "Material parameters keep their defaults here; identify them from a measured curve with POST /api/plans/{id}/identify."),
  );
  const createMsg = h("div", { class: "msg", id: "create-msg" });
  const createBtn = h("button", { type: "submit", class: "primary", id: "create-plan" }, "Create plan and simulate");
  const form = h(
    "form",
    { id: "plan-form", novalidate: true },
    h("div", { class: "form-row" },
      h("div", { class: "field" }, h("label", { for: "plan-scan" }, "Scan"), scanSel),
      h("div", { class: "field" }, h("label", { for: "plan-name" }, "Name"), name)),
    h("div", { class: "form-row" }, entry, target, prefill),
    bounds,
    advanced,
    h("div", { class: "toolbar" }, createBtn),
    createMsg,
  );

  const onScan = () => {
    const s = scans.find((x) => x.id === scanSel.value);
    const path = s && s.ground_truth && s.ground_truth.default_path;
    prefill.hidden = !path;
    bounds.textContent = s ? `Scan bounds: ${fmtVec(s.bounds_mm[0], 2)} to ${fmtVec(s.bounds_mm[1], 2)} mm (image frame).` : "";
    if (path) {
      entry.write(path.entry_mm);
      target.write(path.target_mm);
    }
  };
  scanSel.addEventListener("change", onScan);
  prefill.addEventListener("click", onScan);
  onScan();

  form.addEventListener("submit", async (ev) => {
    ev.preventDefault();
    if (!scanSel.value) {
      say(createMsg, "error", "Create or upload a scan first.");
      return;
    }
    const e = entry.read();
    const t = target.read();
    if ([...e, ...t].some((v) => !Number.isFinite(v))) {
      say(createMsg, "error", "Entry and target need three numbers each (x, y, z in mm).");
      return;
    }
    const val = (id) => Number(document.getElementById(id).value);
    const body = {
      scan_id: scanSel.value,
      name: name.value.trim(),
      entry_mm: e,
      target_mm: t,
      drill: {
        diameter_mm: val("drill-diameter"),
        vertex_angle_deg: val("drill-angle"),
        feed_mm_s: val("drill-feed"),
        spindle_rpm: val("drill-rpm"),
      },
      recognition: {
        k1: val("rec-k1"),
        k2: val("rec-k2"),
        stop_at: stopAt.value === "none" ? null : Number(stopAt.value),
      },
    };
    createBtn.disabled = true;
    say(createMsg, "info", "Simulating the thrust force along the path\u2026");
    try {
      // require_bone: the server refuses, before storing, a path that meets no bone at all
      const plan = await api("/api/plans?require_bone=true", { method: "POST", json: body });
      const summ = plan.simulation_summary || {};
      if (Array.isArray(summ.layers) && summ.layers.length === 0) {
        // the server found no bone along the path: say so here, before the plan is used
        const words = (summ.warnings || []).join(" ") || "The path does not meet bone.";
        clear(createMsg, h("div", { class: "banner-danger", id: "no-bone-warning", role: "alert" },
          h("strong", {}, "This path misses the bone. "), words,
          h("p", { class: "small" }, "Check the entry and target against the scan bounds above. The plan was stored as ",
            h("a", { href: `#/plans/${plan.id}` }, planName(plan)), "; delete it or re-plan.")));
        createMsg.className = "msg";
        createBtn.disabled = false;
        return;
      }
      location.hash = `#/plans/${plan.id}`;
    } catch (exc) {
      say(createMsg, "error", `The plan was not created: ${exc.detail || exc.message}`);
      createBtn.disabled = false;
    }
  });

  clear(
    root,
    h("div", { class: "page-head" },
      h("div", { class: "titles" }, h("h1", {}, "Plans"), h("div", { class: "sub" }, "Screw paths on a scan, with their simulated thrust force.")),
      h("div", { class: "toolbar" }, importControl(listMsg), slicerImportControl(() => scanSel.value, listMsg))),
    h("section", { class: "card", "aria-labelledby": "plans-h" }, h("h2", { id: "plans-h" }, "Stored plans"), listMsg, list),
    h("section", { class: "card", "aria-labelledby": "new-plan-h" }, h("h2", { id: "new-plan-h" }, "New plan"),
      scans.length ? form : h("p", { class: "empty" }, h("a", { href: "#/scans" }, "Upload a scan or create a demo phantom"), " first.")),
  );
}

// --- one plan ----------------------------------------------------------------------------

const KEY_ROWS = [
  ["f_peak1", "Peak thrust, cortical 1", "N"],
  ["f_peak2", "Peak thrust, cortical 2", "N"],
  ["f_s", "Mean thrust, cancellous", "N"],
  ["h_p1", "Thickness, cortical 1", "mm"],
  ["h_s", "Thickness, cancellous", "mm"],
  ["h_p2", "Thickness, cortical 2", "mm"],
];
const STOP_LABEL = { 3: "entering cancellous", 4: "entering cortical 2", 5: "penetrated" };

function keyParameterTable(sim) {
  const kp = sim.key_parameters || {};
  const b = sim.boundaries_mm || {};
  const th = sim.thresholds || {};
  const p = sim.predicted_switch_mm || {};
  const group = (title, rows) =>
    h(
      "div",
      {},
      h("h3", {}, title),
      h(
        "table",
        { class: "params", "aria-label": title },
        h("tbody", {}, rows.map(([sym, label, v, unit]) =>
          h("tr", {}, h("th", { scope: "row", class: "mono" }, sym), h("td", { class: "muted" }, label), h("td", { class: "num" }, `${fmt(v, 2)} ${unit}`)))),
      ),
    );
  return h(
    "div",
    { class: "grid grid-2 params-grid" },
    group("Model key parameters", KEY_ROWS.map(([k, label, unit]) => [k, label, kp[k], unit])),
    group("Layer boundaries", ["B1", "B2", "B3", "B4"].map((k, i) => [k, ["near surface", "cortical 1 / cancellous", "cancellous / cortical 2", "far surface"][i], b[k], "mm"])),
    group("Recognition thresholds (eq. 6)", ["f_th1", "f_th2", "f_th3", "f_th4"].map((k, i) => [k, ["contact (state 1)", "leave cortical 1", "reach cortical 2", "penetration"][i], th[k], "N"])),
    group("Predicted switch positions", ["P_s2", "P_s3", "P_s4", "P_s5"].map((k, i) => [k, ["cortical 1 entered", "cancellous entered", "cortical 2 entered", "penetrated"][i], p[k], "mm"])),
  );
}

function pathCard(plan, summary) {
  const reg = plan.registration;
  return h(
    "section",
    { class: "card", "aria-labelledby": "path-h" },
    h("h2", { id: "path-h" }, "Path"),
    h("h3", {}, "Image frame (mm)"),
    kvTable([
      ["Entry", h("span", { class: "mono" }, fmtVec(plan.entry_mm, 3))],
      ["Target", h("span", { class: "mono" }, fmtVec(plan.target_mm, 3))],
      ["Length", `${fmt(summary && summary.path_length_mm, 2)} mm`],
    ], { label: "path in the image frame" }),
    h("h3", { class: "section-gap" }, "Bone frame (mm)"),
    plan.bone_T_image
      ? kvTable([
          ["Entry", h("span", { class: "mono" }, fmtVec(plan.entry_bone_mm, 3))],
          ["Target", h("span", { class: "mono" }, fmtVec(plan.target_bone_mm, 3))],
          ["Registration", registrationSummary(reg)],
        ], { label: "path in the bone frame" })
      : h("p", { class: "muted small" }, "Not registered yet. ", h("a", { href: `#/registration?plan=${plan.id}` }, "Register fiducials"), " to see the path in the bone (robot) frame."),
  );
}

function settingsCard(plan, summary) {
  const d = plan.drill;
  const m = plan.material;
  const r = plan.recognition;
  return h(
    "section",
    { class: "card", "aria-labelledby": "drill-h" },
    h("h2", { id: "drill-h" }, "Drill and material"),
    kvTable([
      ["Diameter", `${fmt(d.diameter_mm, 2)} mm`],
      ["Vertex angle", `${fmt(d.vertex_angle_deg, 0)} deg`],
      ["Feed", `${fmt(d.feed_mm_s, 2)} mm/s`],
      ["Spindle", `${fmt(d.spindle_rpm, 0)} rpm`],
    ], { label: "drill" }),
    h("h3", { class: "section-gap" }, "Material (eq. 1\u20133)"),
    kvTable([
      ["K_p1 (cortical 1)", `${fmt(m.K_p1, 3)} N/mm\u00b2`],
      ["K_s (cancellous)", `${fmt(m.K_s, 3)} N/mm\u00b2`],
      ["K_p2 (cortical 2)", `${fmt(m.K_p2, 3)} N/mm\u00b2`],
      ["E_p1", `${fmt(m.E_p1, 4)} N/mm\u00b2`],
      ["E_p2", `${fmt(m.E_p2, 4)} N/mm\u00b2`],
    ], { label: "material" }),
    h("p", { class: "muted small" }, "K_area: N per mm\u00b2 of bone cross-section removed, the same on any voxel size."),
    h("h3", { class: "section-gap" }, "Recognition"),
    kvTable([
      ["k1, k2", `${fmt(r.k1, 2)}, ${fmt(r.k2, 2)}`],
      ["Debounce", `${fmt(r.debounce_s, 2)} s`],
      ["Automatic stop", r.stop_at ? STOP_LABEL[r.stop_at] : "none"],
    ], { label: "recognition" }),
  );
}

async function drawForce(box, sim, planId, ctx) {
  if (plotlyReady()) {
    const fig = forceFigure(sim);
    const div = h("div", { id: "force-plot", class: "plot", role: "img", "aria-label": "Thrust force against depth, with the layers shaded, boundaries, thresholds and predicted switch positions" });
    clear(box, div);
    await window.Plotly.newPlot(div, fig.data, fig.layout, fig.config);
    ctx.onLeave(() => window.Plotly.purge(div));
    return;
  }
  // The plot library is missing: show the server's rendering instead.
  const res = await api(`/api/plans/${planId}/force.svg`, { raw: true });
  const url = URL.createObjectURL(await res.blob());
  ctx.onLeave(() => URL.revokeObjectURL(url));
  clear(
    box,
    h("p", { class: "msg warn" }, "The interactive plot library (plotly.min.js) is not available; showing the server\u2019s static plot."),
    h("div", { class: "plot-fallback" }, h("img", { id: "force-plot-img", src: url, alt: "Thrust force against depth (static)" })),
  );
}

function overridesForm(plan, onRun) {
  const m = plan.material;
  const s = plan.simulation;
  const num = (id, label, value) =>
    h("div", { class: "field" }, h("label", { for: id }, label), h("input", { type: "number", step: "any", id, value }));
  const rule = h("select", { id: "ov-rule" }, h("option", { value: "point" }, "point"), h("option", { value: "tip" }, "tip"));
  rule.value = s.layer_rule;
  const form = h(
    "form",
    { id: "override-form" },
    h("div", { class: "form-row" },
      num("ov-K_p1", "K_p1 (N/mm\u00b2)", m.K_p1), num("ov-K_s", "K_s (N/mm\u00b2)", m.K_s), num("ov-K_p2", "K_p2 (N/mm\u00b2)", m.K_p2),
      num("ov-E_p1", "E_p1 (N/mm\u00b2)", m.E_p1), num("ov-E_p2", "E_p2 (N/mm\u00b2)", m.E_p2)),
    h("div", { class: "form-row" },
      num("ov-a", "a (eq. 5)", s.a), num("ov-step", "Step (mm, empty: from the scan)", s.step_mm ?? ""),
      h("div", { class: "field" }, h("label", { for: "ov-rule" }, "Layer rule"), rule),
      h("button", { type: "submit" }, "Simulate with these values")),
    h("p", { class: "muted small" }, "Overrides apply to this simulation only; the stored plan is not changed."),
  );
  form.addEventListener("submit", (ev) => {
    ev.preventDefault();
    const v = (id) => Number(document.getElementById(id).value);
    const step = document.getElementById("ov-step").value.trim();
    // Only the fields of this form: the server merges them into the plan's values.
    onRun({
      material: { K_p1: v("ov-K_p1"), K_s: v("ov-K_s"), K_p2: v("ov-K_p2"), E_p1: v("ov-E_p1"), E_p2: v("ov-E_p2") },
      simulation: { a: v("ov-a"), step_mm: step === "" ? null : Number(step), layer_rule: rule.value },
    });
  });
  return h("details", { class: "section-gap" }, h("summary", {}, "What if: simulate with other material or model values"), form);
}

/**
 * The "Open in 3D viewer" link. The viewer is served by this server (its address comes from
 * the server) behind the token: the authenticated call sets the viewer's session cookie
 * (HttpOnly, so this page never holds it), then the link opens the plan there.
 */
function viewerLink(planId) {
  const q = `?plan=${encodeURIComponent(planId)}`;
  const a = h("a", { class: "button", href: `/viewer/${q}`, target: "_blank", rel: "noopener", id: "open-viewer" }, "Open in 3D viewer \u2197");
  api("/api/viewer/session", { method: "POST" })
    .then((s) => {
      a.href = `${s.url}${q}`;
      if (!s.running) {
        a.setAttribute("aria-disabled", "true");
        a.title = "The 3D viewer is off on this server (BONEDRILL_VISER_PORT=0) or could not start.";
      }
    })
    .catch((exc) => {
      a.title = `The 3D viewer could not be signed in: ${exc.detail || exc.message}`;
    });
  return a;
}

/** The safety verdict: a red banner with the reasons when the automatic stop cannot work. */
function verdictBanner(sim, plan) {
  const v = sim.safety;
  if (!v) return null;
  if (v.stop_feasible) {
    return h("p", { class: "msg ok", id: "safety-verdict" }, "The automatic stop can work on this path.");
  }
  const armed = plan.recognition.stop_at != null;
  return h("div", { class: "banner-danger", id: "safety-verdict", role: "alert" },
    h("strong", {}, "Automatic stop NOT feasible \u2014 do not rely on it."),
    h("ul", {}, v.reasons.map((r) => h("li", {}, r))),
    h("p", { class: "small" }, armed
      ? "Live drilling and demo runs of this plan are refused. Re-plan the path, or set \u201cStop when\u201d to never and stop the drill by hand."
      : "No automatic stop is armed: the drill must be stopped by hand."));
}

/** Predicted stop depth, margin to the far surface, and the layers, shown beside the plot. */
function stopPanel(sim) {
  const v = sim.safety || {};
  const layers = sim.layers || [];
  return h("div", { class: "stop-panel", id: "stop-panel" },
    h("h3", {}, "Automatic stop"),
    kvTable([
      ["Predicted stop depth", h("span", { id: "stop-depth" }, `${fmt(v.stop_depth_mm, 2)} mm`)],
      ["Margin to the far surface", h("span", { id: "stop-margin" }, `${fmt(v.margin_to_far_surface_mm, 2)} mm`)],
      ["Step / window used", `${fmt(sim.step_mm, 3)} / ${fmt(sim.w_seg_mm, 3)} mm`],
    ], { label: "automatic stop" }),
    h("h3", { class: "section-gap" }, "Layers crossed"),
    layers.length
      ? h("div", { class: "table-scroll" }, table(
          [{ label: "Layer" }, { label: "From", num: true }, { label: "To (mm)", num: true }, { label: "BV/TV", num: true }],
          layers.map((la) => [
            h("span", {}, h("span", { class: "swatch", style: `background: ${rgba(layerKind(la.kind).colour, 0.35)}` }), layerKind(la.kind).name),
            fmt(la.start_mm, 2), fmt(la.end_mm, 2), fmt(la.bvtv, 2),
          ]),
          { rowAttrs: () => ({ class: "layer-row" }) },
        ))
      : h("p", { class: "msg warn", id: "no-layers" }, "No bone layer was found along this path."),
  );
}

function layerLegend() {
  const m = meta();
  const kinds = m ? m.layer_kinds : [];
  return kinds.flatMap((k) => [h("span", { class: "swatch", style: `background: ${rgba(k.colour, 0.25)}` }), `${k.name} `]);
}

async function planView(root, ctx, planId) {
  if (!/^[0-9a-f]{32}$/.test(planId)) {
    // #/plans/<short id>: a unique prefix of a plan id stands for the plan
    location.replace(`#/plans/${await resolvePlanPrefix(planId)}`);
    return;
  }
  const plan = await api(`/api/plans/${planId}`);
  const scan = await api(`/api/scans/${plan.scan_id}`).catch(() => null);
  const summary = plan.simulation_summary;
  const msg = h("div", { class: "msg", id: "plan-msg" });
  const plotBox = h("div", { id: "force-plot-box" }, h("p", { class: "muted" }, "Simulating\u2026"));
  const keyBox = h("div", { id: "key-parameters" }, summary ? keyParameterTable(summary) : null);
  const warnBox = h("div", { id: "sim-warnings" });
  const verdictBox = h("div", { id: "safety-box" });
  const stopBox = h("div", { id: "stop-box" });

  const simulate = async (overrides) => {
    const t0 = performance.now();
    const sim = await api(`/api/plans/${planId}/simulate`, { method: "POST", json: overrides || {} });
    if (!ctx.alive) return;
    if (plotlyReady()) {
      const old = document.getElementById("force-plot");
      if (old) window.Plotly.purge(old);
    }
    await drawForce(plotBox, sim, planId, ctx);
    clear(keyBox, keyParameterTable(sim));
    clear(verdictBox, verdictBanner(sim, plan));
    clear(stopBox, stopPanel(sim));
    clear(warnBox, (sim.warnings || []).map((w) => h("p", { class: "msg warn" }, w)));
    return performance.now() - t0;
  };

  const again = h("button", { type: "button", id: "simulate-again" }, "Simulate again");
  again.addEventListener("click", async () => {
    again.disabled = true;
    try {
      const ms = await simulate();
      say(msg, "ok", `Simulated again (${Math.round(ms)} ms).`);
    } catch (exc) {
      say(msg, "error", `The simulation failed: ${exc.detail || exc.message}`);
    } finally {
      again.disabled = false;
    }
  });
  const dl = h("button", { type: "button", id: "download-plan" }, "Download plan JSON");
  dl.addEventListener("click", async () => {
    try {
      const name = await download(`/api/plans/${planId}/export`, `plan-${planId}.json`);
      toast(`Saved ${name}`);
    } catch (exc) {
      say(msg, "error", `The plan could not be exported: ${exc.detail || exc.message}`);
    }
  });

  clear(
    root,
    h("div", { class: "page-head" },
      h("div", { class: "titles" },
        h("h1", { id: "plan-title" }, planName(plan)),
        h("div", { class: "sub" }, "on scan ", scan ? scan.name : plan.scan_id, " \u00b7 created ", fmtDate(plan.created_at), " \u00b7 ", h("span", { class: "mono" }, plan.id))),
      h("div", { class: "toolbar" },
        h("a", { class: "button primary", href: `#/plans/${planId}/live`, id: "open-live" }, "Live monitor"),
        h("a", { class: "button", href: `#/plans/${planId}/slices`, id: "open-slices" }, "Slices"),
        viewerLink(planId),
        again, dl, slicerExportButton(planId, msg), importControl(msg),
        planActions(plan, msg, {
          renamed: (p) => {
            plan.name = p.name;
            document.getElementById("plan-title").textContent = planName(p);
          },
          deleted: () => location.replace("#/plans"),
        }))),
    msg,
    h("section", { class: "card", "aria-labelledby": "force-h" },
      h("h2", { id: "force-h" }, "Thrust force along the path"),
      verdictBox,
      h("div", { class: "plot-with-side" }, plotBox, stopBox),
      h("p", { class: "legend-note" },
        ...layerLegend(), "\u00b7 ",
        "drag to zoom, double-click to reset; each threshold is drawn over the state it is tested in."),
      warnBox,
      overridesForm(plan, async (ov) => {
        try {
          await simulate(ov);
          say(msg, "info", "Showing a what-if simulation (not stored). Press \u201cSimulate again\u201d for the stored plan.");
        } catch (exc) {
          say(msg, "error", `The simulation failed: ${exc.detail || exc.message}`);
        }
      })),
    h("div", { class: "grid grid-plan" },
      h("div", { class: "stack" },
        h("section", { class: "card", "aria-labelledby": "kp-h" }, h("h2", { id: "kp-h" }, "Key parameters"), keyBox),
        pathCard(plan, summary)),
      settingsCard(plan, summary)),
    identifyCard(plan, ctx),
  );
  await simulate();
}

/** The live monitor (js/live.js) with a card below it that replays a recording into it. */
async function liveWithReplay(root, ctx, planId) {
  await liveView(root, ctx, planId);
  if (ctx.alive) root.append(replayCard(planId, ctx));
}

// --- start -------------------------------------------------------------------------------

document.getElementById("change-token").addEventListener("click", async () => {
  forgetToken();
  await askToken("Enter the new access token.");
  route();
});

async function start() {
  fetch("/api/health")
    .then((r) => r.json())
    .then((b) => (document.getElementById("server-version").textContent = `server ${b.version}`))
    .catch(() => {});
  await ensureToken();
  await loadMeta().catch(() => {}); // names fall back to codes if the table cannot load
  window.addEventListener("hashchange", route);
  await route();
}

start();
