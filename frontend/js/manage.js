// Page features for routes that had only the API (issue 15 item 5): rename and delete of scans
// and plans, the scans' DICOM study information, 3D Slicer markups out and in, the material fit
// from a recording (CSV or ROS bag) drawn over the model, and a recording replayed into the
// monitor. Every number comes from the server; nothing here computes physics.

import { api, download, upload } from "./api.js";
import { plotlyReady } from "./plots.js";
import { clear, fmt, h, onJsonFile, planName, say, table, toast } from "./ui.js";

const errText = (exc) => exc.detail || exc.message || String(exc);

// --- small dialogs -------------------------------------------------------------------------

/**
 * A small modal dialog of `content` with Cancel and `ok`: resolves with `accept()`'s value when
 * `ok` is pressed (`undefined` keeps it open), with `cancelled` on Cancel or Escape.
 */
function modal({ id, labelledBy, content, ok, cancel, accept, cancelled, focus }) {
  return new Promise((resolve) => {
    const dialog = h(
      "dialog",
      { id, class: "small-dialog", "aria-labelledby": labelledBy },
      h("form", { method: "dialog" }, ...content, h("div", { class: "actions" }, cancel, ok)),
    );
    const done = (v) => {
      dialog.close();
      dialog.remove();
      resolve(v);
    };
    ok.addEventListener("click", (ev) => {
      ev.preventDefault();
      const v = accept();
      if (v !== undefined) done(v);
    });
    cancel.addEventListener("click", () => done(cancelled));
    dialog.addEventListener("cancel", (ev) => {
      ev.preventDefault();
      done(cancelled);
    });
    document.body.append(dialog);
    dialog.showModal();
    focus();
  });
}

/** A modal question; resolves true when `okLabel` is pressed. */
export function confirmAction(text, okLabel, { danger = true } = {}) {
  const ok = h("button", { type: "submit", class: danger ? "danger" : "primary", id: "confirm-ok" }, okLabel);
  const cancel = h("button", { type: "button", id: "confirm-cancel" }, "Cancel");
  return modal({
    id: "confirm-dialog",
    labelledBy: "confirm-text",
    content: [h("p", { id: "confirm-text" }, text)],
    ok,
    cancel,
    accept: () => true,
    cancelled: false,
    focus: () => cancel.focus(),
  });
}

/** Ask for a new name; resolves with it (trimmed, not empty) or null when cancelled. */
export function askName(title, current) {
  const input = h("input", { type: "text", id: "rename-input", maxlength: 255, value: current || "", required: true, size: 40 });
  const err = h("div", { class: "msg", id: "rename-msg" });
  return modal({
    id: "rename-dialog",
    labelledBy: "rename-title",
    content: [h("h2", { id: "rename-title" }, title), h("label", { for: "rename-input" }, "Name"), input, err],
    ok: h("button", { type: "submit", class: "primary", id: "rename-ok" }, "Save name"),
    cancel: h("button", { type: "button", id: "rename-cancel" }, "Cancel"),
    accept: () => {
      const v = input.value.trim();
      if (v) return v;
      say(err, "error", "A name cannot be empty.");
      return undefined;
    },
    cancelled: null,
    focus: () => input.select(),
  });
}

// --- rename and delete ---------------------------------------------------------------------

/** "Rename" and "Delete" buttons of a scan; `after()` is called once something changed. */
export function scanActions(scan, msgEl, after) {
  const rename = h("button", { type: "button", class: "small-button", "data-action": "rename-scan" }, "Rename");
  rename.addEventListener("click", async () => {
    const name = await askName("Rename the scan", scan.name);
    if (name === null || name === scan.name) return;
    try {
      await api(`/api/scans/${scan.id}`, { method: "PATCH", json: { name } });
      toast(`Scan renamed to \u201c${name}\u201d`);
      await after();
    } catch (exc) {
      say(msgEl, "error", `The scan was not renamed: ${errText(exc)}`);
    }
  });
  const del = h("button", { type: "button", class: "small-button danger", "data-action": "delete-scan" }, "Delete");
  del.addEventListener("click", async () => {
    try {
      const plans = await api(`/api/plans?scan_id=${encodeURIComponent(scan.id)}`);
      const what = plans.length
        ? `Delete the scan \u201c${scan.name}\u201d, its files, and its ${plans.length} plan${plans.length > 1 ? "s" : ""} with their recorded runs? This cannot be undone.`
        : `Delete the scan \u201c${scan.name}\u201d and its files? This cannot be undone.`;
      if (!(await confirmAction(what, plans.length ? "Delete scan and plans" : "Delete scan"))) return;
      await api(`/api/scans/${scan.id}${plans.length ? "?cascade=true" : ""}`, { method: "DELETE" });
      toast(`Scan \u201c${scan.name}\u201d deleted`);
      await after();
    } catch (exc) {
      say(msgEl, "error", `The scan was not deleted: ${errText(exc)}`);
    }
  });
  return [rename, del];
}

/** "Rename" and "Delete" buttons of a plan. */
export function planActions(plan, msgEl, { renamed, deleted }) {
  const rename = h("button", { type: "button", class: "small-button", "data-action": "rename-plan" }, "Rename");
  rename.addEventListener("click", async () => {
    const name = await askName("Rename the plan", plan.name);
    if (name === null || name === plan.name) return;
    try {
      const out = await api(`/api/plans/${plan.id}`, { method: "PATCH", json: { name } });
      toast(`Plan renamed to \u201c${name}\u201d`);
      await renamed(out);
    } catch (exc) {
      say(msgEl, "error", `The plan was not renamed: ${errText(exc)}`);
    }
  });
  const del = h("button", { type: "button", class: "small-button danger", "data-action": "delete-plan" }, "Delete");
  del.addEventListener("click", async () => {
    if (!(await confirmAction(`Delete the plan \u201c${planName(plan)}\u201d with its recorded runs? This cannot be undone.`, "Delete plan"))) return;
    try {
      await api(`/api/plans/${plan.id}`, { method: "DELETE" });
      toast(`Plan \u201c${planName(plan)}\u201d deleted`);
      await deleted();
    } catch (exc) {
      say(msgEl, "error", `The plan was not deleted: ${errText(exc)}`);
    }
  });
  return [rename, del];
}

// --- DICOM study information ---------------------------------------------------------------

const LATERALITY = { R: "right", L: "left", B: "both sides", U: "unpaired" };

/** One line of a scan's study: modality, series, date, side (and the patient when allowed). */
export function studyText(scan) {
  const s = scan.study;
  if (!s) return null;
  const side = s.laterality ? `side: ${LATERALITY[s.laterality] || s.laterality}` : "side not stated";
  return [s.modality, s.series_description, s.body_part, s.study_date, side, s.patient_name]
    .filter((v) => v)
    .join(" \u00b7 ");
}

// --- unique id prefixes ----------------------------------------------------------------------

/** The full id of the plan whose id starts with `prefix`; throws a message when not exactly one. */
export async function resolvePlanPrefix(prefix) {
  const plans = await api("/api/plans");
  const hits = plans.filter((p) => p.id.startsWith(prefix.toLowerCase()));
  if (hits.length === 1) return hits[0].id;
  const e = new Error(
    hits.length
      ? `\u201c${prefix}\u201d is the start of ${hits.length} plan ids (${hits.map((p) => p.id.slice(0, 12)).join(", ")}); give more characters.`
      : `No plan has an id starting with \u201c${prefix}\u201d.`,
  );
  e.detail = e.message;
  throw e;
}

// --- 3D Slicer -------------------------------------------------------------------------------

export function slicerExportButton(planId, msgEl) {
  const btn = h("button", { type: "button", id: "download-slicer" }, "Slicer markup");
  btn.title = "The path as a 3D Slicer Line markup (.mrk.json, patient LPS frame)";
  btn.addEventListener("click", async () => {
    try {
      const name = await download(`/api/plans/${planId}/slicer.mrk.json`, `plan-${planId}.mrk.json`);
      toast(`Saved ${name}`);
    } catch (exc) {
      say(msgEl, "error", `The Slicer markup could not be exported: ${errText(exc)}`);
    }
  });
  return btn;
}

/** A button that reads a .mrk.json and makes a plan on the scan `scanId()` from its Line. */
export function slicerImportControl(scanId, msgEl) {
  const input = h("input", { type: "file", accept: ".json,.mrk.json,application/json", id: "slicer-file", hidden: true });
  const btn = h("button", { type: "button", id: "slicer-import-btn" }, "Import Slicer markup\u2026");
  btn.addEventListener("click", () => {
    if (!scanId()) {
      say(msgEl, "error", "Choose the scan the markup was placed on first (the new-plan form below).");
      return;
    }
    input.click();
  });
  onJsonFile(input, msgEl, async (doc, f) => {
    try {
      const plan = await api("/api/plans/import-slicer", { method: "POST", json: { scan_id: scanId(), document: doc } });
      toast(`Plan ${planName(plan)} made from ${f.name}`);
      location.hash = `#/plans/${plan.id}`;
    } catch (exc) {
      say(msgEl, "error", `The Slicer markup could not be imported: ${errText(exc)}`);
    }
  });
  return h("span", {}, btn, input);
}

// --- recordings: the material fit and the replay ---------------------------------------------

const RECORDING_ACCEPT = ".csv,.txt,.bag,.db3,.mcap,.zip";

function recordingFields(prefix) {
  const file = h("input", { type: "file", id: `${prefix}-file`, accept: RECORDING_ACCEPT, required: true });
  const topic = h("input", { type: "text", id: `${prefix}-topic`, size: 18, placeholder: "the bag's only one" });
  const fields = h("div", { class: "form-row" },
    h("div", { class: "field" }, h("label", { for: `${prefix}-file` }, "Recording"), file,
      h("span", { class: "hint" }, "CSV (depth_mm,force_n or t_s,depth_mm,fx..tz), ROS 1 .bag, ROS 2 .db3/.mcap or a zipped bag folder")),
    h("div", { class: "field" }, h("label", { for: `${prefix}-topic` }, "Wrench topic"), topic,
      h("span", { class: "hint" }, "bags only; optional")));
  return { file, topic, fields };
}

function fitTable(fit) {
  const m = fit.material;
  const rows = [
    ["K_p1", "cortical 1", m.K_p1, "N/mm\u00b2"],
    ["K_s", "cancellous", m.K_s, "N/mm\u00b2"],
    ["K_p2", "cortical 2", m.K_p2, "N/mm\u00b2"],
    ["E_p1", "elastic, cortical 1", m.E_p1, "N/mm\u00b2"],
    ["E_p2", "elastic, cortical 2", m.E_p2, "N/mm\u00b2"],
  ];
  const layers = Object.entries(fit.layers || {});
  return h("div", { class: "grid grid-2" },
    h("div", {}, h("h3", {}, "Fitted material"),
      table([{ label: "Parameter" }, { label: "Layer" }, { label: "Value", num: true }],
        rows.map(([k, label, v, unit]) => [h("span", { class: "mono" }, k), label, `${fmt(v, 3)} ${unit}`]))),
    h("div", {}, h("h3", {}, "Fit per layer"),
      table([{ label: "Layer" }, { label: "RMSE (N)", num: true }, { label: "R\u00b2", num: true }, { label: "Samples", num: true }, { label: "" }],
        layers.map(([name, lf]) => [name, fmt(lf.rmse_N, 2), fmt(lf.r2, 3), String(lf.n), lf.fitted ? "fitted" : h("span", { class: "bad" }, lf.reason || "not fitted")]),
        { caption: `overall RMSE ${fmt(fit.rmse_N, 2)} N` })));
}

async function drawFit(box, modelSim, fittedSim, fit, ctx) {
  if (!plotlyReady()) {
    clear(box, h("p", { class: "msg warn" }, "The plot library (plotly.min.js) is not available: the fit is in the tables only."));
    return;
  }
  const data = [
    { x: modelSim.depth_mm, y: modelSim.force_N, name: "model, the plan's material", mode: "lines", line: { color: "#94a3b8", dash: "dash", width: 2 } },
    { x: fittedSim.depth_mm, y: fittedSim.force_N, name: "model, fitted material", mode: "lines", line: { color: "#0f172a", width: 2 } },
  ];
  if (fit.measured && fit.measured.depth_mm && fit.measured.depth_mm.length) {
    data.push({ x: fit.measured.depth_mm, y: fit.measured.force_N, name: "recording", mode: "markers", marker: { color: "#dc2626", size: 3, opacity: 0.6 } });
  }
  const div = h("div", { id: "fit-plot", class: "plot", role: "img", "aria-label": "Recorded thrust against depth over the model with the plan's and the fitted material" });
  clear(box, div);
  await window.Plotly.newPlot(div, data, {
    margin: { l: 60, r: 20, t: 20, b: 50 },
    xaxis: { title: { text: "depth along the path (mm)" } },
    yaxis: { title: { text: "thrust force (N)" }, rangemode: "tozero" },
    legend: { orientation: "h", y: -0.2 },
  }, { responsive: true, displaylogo: false });
  ctx.onLeave(() => window.Plotly.purge(div));
}

/** The "identify from a recording" card of a plan: upload, fit (eq. 4), the fit over the model. */
export function identifyCard(plan, ctx) {
  const { file, topic, fields } = recordingFields("identify");
  const start = h("input", { type: "number", id: "identify-start", step: "any", value: 0 });
  const msg = h("div", { class: "msg", id: "identify-msg" });
  const out = h("div", { id: "identify-out" });
  const plotBox = h("div", { id: "fit-plot-box" });
  const btn = h("button", { type: "submit", class: "primary", id: "identify-btn" }, "Fit the material");
  const form = h("form", { id: "identify-form", novalidate: true },
    fields,
    h("div", { class: "form-row" },
      h("div", { class: "field" }, h("label", { for: "identify-start" }, "Start time (s)"), start,
        h("span", { class: "hint" }, "when the tip is at the plan's start depth; for recordings without depth"))),
    h("div", { class: "toolbar" }, btn), msg);
  form.addEventListener("submit", async (ev) => {
    ev.preventDefault();
    const f = file.files[0];
    if (!f) {
      say(msg, "error", "Choose a recording first (a CSV or a ROS bag).");
      return;
    }
    if (start.value.trim() === "" || !Number.isFinite(Number(start.value))) {
      say(msg, "error", "The start time needs a number of seconds (0 when the recording starts at the plan's start depth).");
      return;
    }
    const fd = new FormData();
    fd.append("file", f, f.name);
    if (topic.value.trim()) fd.append("topic", topic.value.trim());
    fd.append("start_time_s", start.value.trim());
    btn.disabled = true;
    say(msg, "info", `Fitting the material to ${f.name}\u2026`);
    try {
      const fit = await upload(`/api/plans/${plan.id}/identify-recording`, fd);
      const [modelSim, fittedSim] = await Promise.all([
        api(`/api/plans/${plan.id}/simulate`, { method: "POST", json: {} }),
        api(`/api/plans/${plan.id}/simulate`, { method: "POST", json: { material: fit.material } }),
      ]);
      if (!ctx.alive) return;
      const rec = fit.recording;
      say(msg, fit.converged ? "ok" : "warn",
        `${fit.converged ? "Fitted" : "The fit did not converge"}: ${fit.message}` +
          (rec ? ` (${rec.n_samples.toLocaleString()} samples, ${fmt(rec.duration_s, 1)} s, topic ${rec.topic})` : ""));
      clear(out, fitTable(fit),
        h("p", { class: "muted small" }, "Not stored: to use the fitted material, simulate with it (What if, above) or make a plan with it."));
      await drawFit(plotBox, modelSim, fittedSim, fit, ctx);
    } catch (exc) {
      say(msg, "error", `The material could not be fitted: ${errText(exc)}`);
    } finally {
      btn.disabled = false;
    }
  });
  return h("section", { class: "card", "aria-labelledby": "identify-h" },
    h("h2", { id: "identify-h" }, "Identify the material from a recording"),
    h("p", { class: "muted small" }, "A drilling recording of this path (thrust against depth) fits K and E of each layer (eq. 4)."),
    form, out, plotBox);
}

/** The "replay a recording" card of the live monitor: the run appears in the monitor. */
export function replayCard(planId, ctx) {
  const { file, topic, fields } = recordingFields("replay");
  const msg = h("div", { class: "msg", id: "replay-msg" });
  const btn = h("button", { type: "submit", class: "primary", id: "replay-btn" }, "Replay into the monitor");
  const form = h("form", { id: "replay-form", novalidate: true }, fields, h("div", { class: "toolbar" }, btn), msg);
  form.addEventListener("submit", async (ev) => {
    ev.preventDefault();
    const f = file.files[0];
    if (!f) {
      say(msg, "error", "Choose a recording first (a CSV or a ROS bag).");
      return;
    }
    const fd = new FormData();
    fd.append("file", f, f.name);
    if (topic.value.trim()) fd.append("topic", topic.value.trim());
    btn.disabled = true;
    say(msg, "info", `Replaying ${f.name} through the recognizer\u2026`);
    try {
      const out = await upload(`/api/plans/${planId}/replay`, fd);
      if (!ctx.alive) return;
      const run = out.run;
      say(msg, run.stop ? "warn" : "ok",
        `Run ${run.id.slice(0, 8)} replayed: ${run.n_samples.toLocaleString()} samples, ended in ${run.state_name}` +
          (run.stop ? `, STOP: ${run.reason}` : "") + ". It is listed under Recorded runs.");
      ctx.replayed && ctx.replayed(run);
    } catch (exc) {
      say(msg, "error", `The recording could not be replayed: ${errText(exc)}`);
    } finally {
      btn.disabled = false;
    }
  });
  return h("section", { class: "card", "aria-labelledby": "replay-h" },
    h("h2", { id: "replay-h" }, "Replay a recording"),
    h("p", { class: "muted small" }, "A recorded wrench stream (CSV or ROS bag) runs through the recognizer as a new stored run of this plan; the monitor above follows it."),
    form);
}
