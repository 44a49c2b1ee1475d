// The planning view (issue 16): axial, coronal and sagittal slices of a scan's image, the
// trajectory reslice ("inline", rotatable about the path) beside the force plot, and the
// probe's-eye view normal to the path. Click on a slice to set the entry or the target, drag
// a marker to adjust it, then Simulate: the plan is stored with the picked coordinates.
// Every slice is drawn by the server (GET /api/scans/{id}/slice); this file only overlays
// markers, using the plane geometry the server sends in X-Slice-Geometry.
// Fiducial mode (issue 17): each click appends a numbered image-frame fiducial, drawn on every
// slice; "Use for registration" opens the registration page with them filled in, and the
// fiducials that page's answer flags (flagged_fiducials) stay highlighted here.

import { api } from "./api.js";
import { forceFigure, plotlyReady } from "./plots.js";
import { loadPicked, savePicked } from "./registration.js";
import { clear, fmt, h, say } from "./ui.js";

const ORTHO = ["axial", "coronal", "sagittal"];
const NORMAL_AXIS = { axial: 2, coronal: 1, sagittal: 0 }; // x=0, y=1, z=2
const IN_PLANE = { axial: [0, 1], coronal: [0, 2], sagittal: [1, 2] };
const ORTHO_PX = 384;
const INLINE_W = 640;
const INLINE_H = 240;
const PROBE_PX = 240;
const INLINE_MARGIN_MM = 10; // the server's default margin before the entry and after the target
const PLOT_MARGIN = { l: 56, r: 12 }; // the reslice is padded the same, so depth axes line up
const COLOUR = {
  entry: "#22c55e", target: "#ef4444", path: "#facc15", drill: "rgba(250, 204, 21, 0.85)",
  boundary: "#38bdf8", predicted: "#fb923c", cross: "rgba(96, 165, 250, 0.55)", text: "#f8fafc",
  fiducial: "#22d3ee", flagged: "#ff00ff",
};
const PRESET_LABEL = { bone: "Bone", soft_tissue: "Soft tissue", full: "Full range" };

const STYLE = `
.slices-grid { display: grid; grid-template-columns: repeat(3, minmax(0, 1fr)); gap: 0.75rem; }
.slices-row2 { display: grid; grid-template-columns: minmax(0, 2.6fr) minmax(0, 1fr); gap: 0.75rem; margin-top: 0.75rem; }
.slice-panel { background: #0b1220; border-radius: 6px; padding: 0.35rem; color: #e2e8f0; position: relative; }
.slice-panel h3 { color: #cbd5e1; font-size: 0.82rem; margin: 0 0 0.25rem; display: flex; gap: 0.5rem; }
.slice-panel h3 .pos { margin-left: auto; font-weight: 400; font-variant-numeric: tabular-nums; }
.slice-panel canvas { width: 100%; height: auto; display: block; cursor: crosshair; touch-action: none; background: #000; }
.slice-panel .hint { position: absolute; inset: 2rem 0 auto 0; text-align: center; color: #94a3b8; font-size: 0.85rem; pointer-events: none; }
.inline-wrap { padding-left: ${PLOT_MARGIN.l}px; padding-right: ${PLOT_MARGIN.r}px; }
.slices-toolbar { display: flex; gap: 0.75rem; flex-wrap: wrap; align-items: center; margin-bottom: 0.6rem; }
.slices-toolbar .group { display: flex; gap: 0.3rem; align-items: center; }
.slices-toolbar button[aria-pressed="true"] { background: #0b5cad; color: #fff; border-color: #0b5cad; }
.slices-readout { font-variant-numeric: tabular-nums; min-width: 22rem; }
#slices-force { background: #fff; }
.slices-fiducials { display: flex; gap: 0.6rem; flex-wrap: wrap; align-items: center; margin: 0.4rem 0; }
.slices-fiducials ol { flex-basis: 100%; order: 1; display: flex; flex-wrap: wrap; gap: 0.2rem 0.9rem; margin: 0; padding-left: 1.4rem; }
.slices-fiducials li.outlier { color: var(--danger, #b00020); font-weight: 700; }
.slices-fiducials li button { padding: 0 0.3rem; margin-left: 0.2rem; font-size: 0.75rem; }
`;

/** A plane geometry from the server: pixel (row, col) at origin + col u + row v (mm). */
function project(g, p) {
  const s2 = g.pixel_mm * g.pixel_mm;
  const d = [p[0] - g.origin_mm[0], p[1] - g.origin_mm[1], p[2] - g.origin_mm[2]];
  const n = cross(g.u_mm, g.v_mm);
  const nn = Math.hypot(...n);
  return { col: dot(d, g.u_mm) / s2, row: dot(d, g.v_mm) / s2, dist: dot(d, n) / nn };
}

function toMm(g, col, row) {
  return [0, 1, 2].map((i) => g.origin_mm[i] + col * g.u_mm[i] + row * g.v_mm[i]);
}

const dot = (a, b) => a[0] * b[0] + a[1] * b[1] + a[2] * b[2];
const cross = (a, b) => [a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]];
const sub = (a, b) => [a[0] - b[0], a[1] - b[1], a[2] - b[2]];
const add = (a, b, k = 1) => [a[0] + k * b[0], a[1] + k * b[1], a[2] + k * b[2]];
const norm = (a) => Math.hypot(a[0], a[1], a[2]);
const clamp = (v, lo, hi) => Math.min(hi, Math.max(lo, v));
const vecText = (p) => p.map((v) => v.toFixed(2)).join(", ");

function niceLength(mm) {
  const steps = [0.1, 0.2, 0.5, 1, 2, 5, 10, 20, 50, 100, 200];
  let best = steps[0];
  for (const s of steps) if (s <= mm) best = s;
  return best;
}

const FRAME_LABEL = {
  dicom: "patient LPS from the DICOM header",
  nifti: "patient LPS from the NIfTI sform/qform",
  assumed: "assumed: image axes taken as patient LPS",
};

/** The plain warning for a scan whose file says nothing about the patient's orientation. */
export const ASSUMED_FRAME_WARNING =
  "This file does not say how the patient lay in the scanner: left and right, and the patient axes "
  + "(anterior/posterior, superior/inferior), are not known from it. bonedrill takes the image axes as "
  + "patient LPS, so the 3D Slicer export and the OpenIGTLink tip assume that identity too. Check "
  + "left and right on the anatomy before relying on them.";

/** The same, short enough for a table cell (the full text is its tooltip). */
export const ASSUMED_FRAME_SHORT =
  "Left and right, and the patient axes, are not known from this file: the 3D Slicer export and "
  + "the OpenIGTLink tip assume identity (image axes = patient LPS).";

/**
 * A scan's frame: where patient_T_image comes from, the 4x4 itself (image mm -> patient LPS mm)
 * and, when it is only assumed, the plain warning. `compact`: the matrix folded away (lists).
 */
export function frameView(scan, { compact = false, id = null, warn = true } = {}) {
  const source = scan.frame_source || "assumed";
  const m = scan.patient_T_image;
  const matrix = Array.isArray(m)
    ? h("table", { class: "matrix frame-matrix", "aria-label": "patient_T_image, 4 by 4 (image frame to patient LPS, mm)",
        "data-matrix": JSON.stringify(m) },
      h("tbody", {}, m.map((row) => h("tr", {}, row.map((v) => h("td", {}, fmt(v, 3)))))))
    : null;
  const tag = h("span", { class: `tag frame-${source}${source === "assumed" ? " stop" : ""}`, "data-frame-source": source },
    source === "assumed" ? "frame assumed \u26a0" : `frame: ${source}`);
  const warning = source === "assumed" && warn
    ? h("p", { class: "msg warn frame-warning", role: "alert" }, ASSUMED_FRAME_WARNING)
    : null;
  if (compact) {
    return h("div", { class: "scan-frame", id, "data-frame-source": source },
      tag,
      matrix ? h("details", {}, h("summary", { class: "small" }, "patient_T_image"), matrix) : null,
      source === "assumed" && warn ? h("p", { class: "bad small frame-warning", title: ASSUMED_FRAME_WARNING }, ASSUMED_FRAME_SHORT) : null);
  }
  return h("section", { class: "card scan-frame", id, "data-frame-source": source, "aria-label": "The scan's patient frame" },
    h("h2", {}, "Patient frame ", tag),
    h("p", { class: "small" }, `patient_T_image (image frame \u2192 patient LPS, mm): ${FRAME_LABEL[source] || source}.`),
    matrix, warning);
}

/**
 * The planning view. `scanId` is the scan to plan on; `planId` (optional) an existing plan
 * whose entry, target and drill start the view.
 */
export async function slicesView(root, ctx, { scanId, planId } = {}) {
  if (!document.getElementById("slices-style")) {
    document.head.append(h("style", { id: "slices-style" }, STYLE));
  }
  let plan = null;
  if (planId) {
    plan = await api(`/api/plans/${planId}`);
    scanId = plan.scan_id;
  }
  const scan = await api(`/api/scans/${scanId}`);
  let info;
  try {
    info = await api(`/api/scans/${scanId}/image`);
  } catch (exc) {
    clear(root, h("div", { class: "card" },
      h("h1", {}, "No slices for this scan"),
      h("p", { class: "msg warn", role: "alert", id: "slices-no-image" }, exc.detail || exc.message),
      h("p", {}, "Slices need the scan's image: upload the volume (DICOM, TIFF, NIfTI, NumPy) rather than a point cloud.")));
    return;
  }
  if (!ctx.alive) return;

  const lo = info.bounds_mm[0];
  const hi = info.bounds_mm[1];
  const centre = [0, 1, 2].map((i) => (lo[i] + hi[i]) / 2);
  const state = {
    entry: plan ? plan.entry_mm.slice() : null,
    target: plan ? plan.target_mm.slice() : null,
    diameter: plan && plan.drill ? plan.drill.diameter_mm : 3.0,
    drill: plan ? plan.drill : null,
    mode: "entry",
    preset: "bone",
    window: null, // {level, width} once dragged; null = the preset
    pos: { axial: centre[2], coronal: centre[1], sagittal: centre[0] },
    angle: 0,
    probeDepth: 0,
    sim: null,
    hoverDepth: null,
    planId: plan ? plan.id : null,
    // image-frame fiducials picked here; `flagged`: 0-based indices the last registration of
    // exactly these points named (outlier, swapped pair)
    fiducials: [],
    flagged: [],
  };
  {
    const kept = loadPicked(scanId);
    if (kept) {
      state.fiducials = kept.points;
      state.flagged = kept.flagged || [];
    }
  }
  if (state.entry) {
    state.pos = { axial: state.entry[2], coronal: state.entry[1], sagittal: state.entry[0] };
    for (const k of ORTHO) state.pos[k] = clamp(state.pos[k], lo[NORMAL_AXIS[k]], hi[NORMAL_AXIS[k]]);
  }
  if (state.entry && state.target) state.probeDepth = norm(sub(state.target, state.entry)) / 2;

  const msg = h("div", { class: "msg", id: "slices-msg" });
  const readout = h("span", { class: "slices-readout mono", id: "slices-cursor" }, "cursor: \u2014");
  const picks = h("span", { class: "mono small", id: "slices-picks" });
  const simTime = h("span", { class: "muted small", id: "slices-sim-time" });
  const warnBox = h("div", { id: "slices-warnings" });
  const plotBox = h("div", { id: "slices-force-box" },
    h("p", { class: "muted small" }, "The force along the path appears here after Simulate; its depth axis is the reslice's."));

  // --- toolbar -------------------------------------------------------------------------
  const modeButtons = {};
  const MODE_LABEL = { entry: "Click sets entry", target: "Click sets target", fiducial: "Click adds a fiducial" };
  for (const m of ["entry", "target", "fiducial"]) {
    modeButtons[m] = h("button", { type: "button", id: `slices-mode-${m}`, "aria-pressed": String(state.mode === m) },
      MODE_LABEL[m]);
    modeButtons[m].addEventListener("click", () => setMode(m));
  }
  const presetButtons = {};
  for (const p of Object.keys(PRESET_LABEL)) {
    presetButtons[p] = h("button", { type: "button", id: `slices-preset-${p}`, "aria-pressed": String(p === state.preset) }, PRESET_LABEL[p]);
    presetButtons[p].addEventListener("click", () => {
      state.preset = p;
      state.window = null;
      for (const [k, b] of Object.entries(presetButtons)) b.setAttribute("aria-pressed", String(k === p));
      refreshAll();
    });
  }
  const windowText = h("span", { class: "mono small", id: "slices-window" });
  const angle = h("input", { type: "range", id: "slices-angle", min: "-180", max: "180", step: "5", value: "0", "aria-label": "Reslice rotation about the path (degrees)" });
  angle.addEventListener("input", () => {
    state.angle = Number(angle.value);
    refresh(panels.inline);
    refresh(panels.probe);
  });
  const simulateBtn = h("button", { type: "button", class: "primary", id: "slices-simulate" }, "Simulate");
  simulateBtn.addEventListener("click", () => simulate());

  function setMode(m) {
    state.mode = m;
    for (const [k, b] of Object.entries(modeButtons)) b.setAttribute("aria-pressed", String(k === m));
  }

  // --- panels --------------------------------------------------------------------------
  const panels = {};
  function makePanel(kind, title, w, hgt) {
    const canvas = h("canvas", { id: `slice-${kind}`, width: String(w), height: String(hgt), "data-kind": kind,
      role: "img", "aria-label": `${title} slice` });
    const pos = h("span", { class: "pos", id: `slice-${kind}-pos` });
    const hint = h("div", { class: "hint" });
    const el = h("div", { class: "slice-panel", id: `panel-${kind}` }, h("h3", {}, title, pos), canvas, hint);
    const panel = { kind, canvas, pos, hint, el, geom: null, bitmap: null, busy: false, dirty: false, w, h: hgt, seq: 0 };
    panels[kind] = panel;
    attachPointer(panel);
    return panel;
  }

  function orthoSize(kind) {
    const [a, b] = IN_PLANE[kind];
    const ea = hi[a] - lo[a] + info.spacing_mm[a];
    const eb = hi[b] - lo[b] + info.spacing_mm[b];
    // tall planes are capped (the server then fits the extent by the height)
    return [ORTHO_PX, clamp(Math.round((ORTHO_PX * eb) / ea), 96, Math.round(1.25 * ORTHO_PX))];
  }

  for (const kind of ORTHO) {
    const [w, hgt] = orthoSize(kind);
    makePanel(kind, kind[0].toUpperCase() + kind.slice(1), w, hgt);
  }
  makePanel("inline", "Trajectory reslice (depth left to right)", INLINE_W, INLINE_H).el.classList.add("inline-wrap");
  makePanel("probe", "Probe\u2019s eye (normal to the path)", PROBE_PX, PROBE_PX);

  function windowQuery(q) {
    if (state.window) {
      q.set("level", state.window.level.toFixed(3));
      q.set("width", state.window.width.toFixed(3));
    } else q.set("preset", state.preset);
  }

  function sliceQuery(panel) {
    const q = new URLSearchParams();
    q.set("plane", panel.kind);
    q.set("width_px", String(panel.w));
    q.set("height_px", String(panel.h));
    if (ORTHO.includes(panel.kind)) {
      q.set("position_mm", String(state.pos[panel.kind]));
    } else {
      if (!state.entry || !state.target || norm(sub(state.target, state.entry)) < 1e-6) return null;
      q.set("entry_mm", state.entry.join(","));
      q.set("target_mm", state.target.join(","));
      q.set("angle_deg", String(state.angle));
      if (panel.kind === "probe") {
        q.set("depth_mm", String(state.probeDepth));
        // a field of 8 drill diameters: the hole and the bone around it
        q.set("pixel_mm", String((8 * state.diameter) / (panel.w - 1)));
      }
    }
    windowQuery(q);
    return q;
  }

  /** Fetch the panel's slice; a request made while one is on its way is sent after it. */
  async function refresh(panel) {
    if (!ctx.alive) return;
    if (panel.busy) {
      panel.dirty = true;
      return;
    }
    const q = sliceQuery(panel);
    if (!q) {
      panel.geom = null;
      panel.bitmap = null;
      panel.hint.textContent = "Pick an entry and a target to see the path\u2019s planes.";
      draw(panel);
      return;
    }
    panel.busy = true;
    panel.dirty = false;
    try {
      const res = await api(`/api/scans/${scanId}/slice?${q}`, { raw: true });
      const geom = JSON.parse(res.headers.get("X-Slice-Geometry"));
      const bitmap = await createImageBitmap(await res.blob());
      if (!ctx.alive) return;
      panel.geom = geom;
      panel.bitmap = bitmap;
      panel.seq += 1;
      panel.hint.textContent = "";
      panel.canvas.dataset.geometry = JSON.stringify(geom);
      panel.canvas.dataset.seq = String(panel.seq);
      if (panel.kind === ORTHO[0]) windowText.textContent = `W ${fmt(geom.window.width, 0)} / L ${fmt(geom.window.level, 0)}${info.units === "HU" ? " HU" : ""}`;
      draw(panel);
    } catch (exc) {
      panel.hint.textContent = exc.detail || exc.message;
    } finally {
      panel.busy = false;
      if (panel.dirty && ctx.alive) refresh(panel);
    }
  }

  function refreshAll() {
    for (const p of Object.values(panels)) refresh(p);
  }

  // --- drawing -------------------------------------------------------------------------
  function pathPoints() {
    if (!state.entry || !state.target) return null;
    const d = sub(state.target, state.entry);
    const len = norm(d);
    if (len < 1e-6) return null;
    return { len, dir: d.map((v) => v / len) };
  }

  function depthMarks() {
    const s = state.sim;
    if (!s) return [];
    const out = [];
    for (const [k, v] of Object.entries(s.boundaries_mm || {})) if (Number.isFinite(v)) out.push({ label: k, depth: v, colour: COLOUR.boundary });
    for (const [k, v] of Object.entries(s.predicted_switch_mm || {})) if (Number.isFinite(v)) out.push({ label: k, depth: v, colour: COLOUR.predicted });
    return out.sort((a, b) => a.depth - b.depth);
  }

  function draw(panel) {
    const c = panel.canvas.getContext("2d");
    c.save();
    c.fillStyle = "#000";
    c.fillRect(0, 0, panel.w, panel.h);
    const g = panel.geom;
    if (!panel.bitmap || !g) {
      c.restore();
      return;
    }
    c.drawImage(panel.bitmap, 0, 0);
    const px = (p) => project(g, p);
    const slab = ORTHO.includes(panel.kind) ? Math.max(info.spacing_mm[NORMAL_AXIS[panel.kind]] / 2, g.pixel_mm) : g.pixel_mm * 2;

    if (ORTHO.includes(panel.kind)) {
      // where the other two planes cut this one
      c.strokeStyle = COLOUR.cross;
      c.lineWidth = 1;
      c.setLineDash([4, 4]);
      for (const other of ORTHO) {
        if (other === panel.kind) continue;
        const axis = NORMAL_AXIS[other];
        const p0 = centre.slice();
        p0[axis] = state.pos[other];
        const u = g.u_mm.map((v) => v / g.pixel_mm);
        const q0 = px(p0);
        if (Math.abs(u[axis]) > 0.5) line(c, q0.col, 0, q0.col, panel.h);
        else line(c, 0, q0.row, panel.w, q0.row);
      }
      c.setLineDash([]);
    }

    const path = pathPoints();
    if (path) {
      const a = px(state.entry);
      const b = px(state.target);
      const r = state.diameter / 2 / g.pixel_mm;
      const dx = b.col - a.col;
      const dy = b.row - a.row;
      const l = Math.hypot(dx, dy);
      if (panel.kind === "probe") {
        c.strokeStyle = COLOUR.drill;
        c.lineWidth = 1.5;
        c.beginPath();
        c.arc((panel.w - 1) / 2, (panel.h - 1) / 2, r, 0, 2 * Math.PI);
        c.stroke();
      } else if (l > 0.5) {
        // the drill's outline: the cylinder's two silhouette lines, diameter to scale
        const nx = (-dy / l) * r;
        const ny = (dx / l) * r;
        c.strokeStyle = COLOUR.drill;
        c.lineWidth = 1;
        c.setLineDash([6, 3]);
        line(c, a.col + nx, a.row + ny, b.col + nx, b.row + ny);
        line(c, a.col - nx, a.row - ny, b.col - nx, b.row - ny);
        c.setLineDash([]);
        c.strokeStyle = COLOUR.path;
        c.lineWidth = 1.5;
        line(c, a.col, a.row, b.col, b.row);
        // B1..B4 and the predicted switch positions across the path, labels staggered
        const marks = depthMarks();
        c.font = "11px system-ui, sans-serif";
        marks.forEach((m, i) => {
          const p = px(add(state.entry, path.dir, m.depth));
          c.strokeStyle = m.colour;
          c.lineWidth = 1.5;
          line(c, p.col - nx * 1.6, p.row - ny * 1.6, p.col + nx * 1.6, p.row + ny * 1.6);
          c.fillStyle = m.colour;
          const side = i % 2 === 0 ? 1 : -1;
          const lx = p.col + side * nx * 2.2 + (panel.kind === "inline" ? -8 : 2);
          const ly = p.row + side * ny * 2.2 + (panel.kind === "inline" ? (side > 0 ? 10 : -2) : 4);
          // kept inside the canvas (a tilted path pushes the labels of one end out)
          c.fillText(m.label.replace("P_s", "P"), clamp(lx, 2, panel.w - 24), clamp(ly, 12, panel.h - 4));
        });
        if (panel.kind === "inline" && state.hoverDepth !== null) {
          const p = px(add(state.entry, path.dir, state.hoverDepth));
          c.strokeStyle = "rgba(255,255,255,0.7)";
          c.lineWidth = 1;
          line(c, p.col, 0, p.col, panel.h);
        }
      }
      if (panel.kind !== "probe") {
        marker(c, a, slab, COLOUR.entry, "entry");
        marker(c, b, slab, COLOUR.target, "target");
      }
    } else {
      for (const [name, p] of [["entry", state.entry], ["target", state.target]]) {
        if (p) marker(c, px(p), slab, COLOUR[name], name);
      }
    }
    if (panel.kind !== "probe") {
      const flagged = new Set(state.flagged);
      state.fiducials.forEach((p, i) => fiducialMarker(c, px(p), slab, i, flagged.has(i)));
    }
    letters(c, panel, g.letters);
    scaleBar(c, panel, g.pixel_mm);
    c.restore();
  }

  function line(c, x0, y0, x1, y1) {
    c.beginPath();
    c.moveTo(x0, y0);
    c.lineTo(x1, y1);
    c.stroke();
  }

  function marker(c, q, slab, colour, label) {
    const near = Math.abs(q.dist) <= slab;
    c.strokeStyle = colour;
    c.fillStyle = colour;
    c.lineWidth = 2;
    c.beginPath();
    c.arc(q.col, q.row, 5, 0, 2 * Math.PI);
    if (near) c.fill();
    else c.stroke();
    c.font = "11px system-ui, sans-serif";
    // entry above, target below its marker: the two labels never overlap when seen end-on
    c.fillText(label, q.col + 7, label === "entry" ? q.row - 7 : q.row + 15);
  }

  /** A numbered fiducial: filled in (or near) this plane, a ring elsewhere; flagged: magenta, ringed twice. */
  function fiducialMarker(c, q, slab, i, flagged) {
    const near = Math.abs(q.dist) <= slab;
    const colour = flagged ? COLOUR.flagged : COLOUR.fiducial;
    c.strokeStyle = colour;
    c.fillStyle = colour;
    c.lineWidth = 2;
    c.beginPath();
    c.rect(q.col - 4, q.row - 4, 8, 8);
    if (near) c.fill();
    else c.stroke();
    if (flagged) {
      c.beginPath();
      c.arc(q.col, q.row, 10, 0, 2 * Math.PI);
      c.stroke();
    }
    c.font = "bold 11px system-ui, sans-serif";
    c.fillText(`F${i + 1}${flagged ? " \u26a0" : ""}`, q.col + 8, q.row + 4);
  }

  function letters(c, panel, L) {
    c.fillStyle = COLOUR.text;
    c.font = "bold 13px system-ui, sans-serif";
    c.textBaseline = "middle";
    c.textAlign = "left";
    c.fillText(L.left, 4, panel.h / 2);
    c.textAlign = "right";
    c.fillText(L.right, panel.w - 4, panel.h / 2);
    c.textAlign = "center";
    c.textBaseline = "top";
    c.fillText(L.top, panel.w / 2, 3);
    c.textBaseline = "bottom";
    c.fillText(L.bottom, panel.w / 2, panel.h - 3);
    c.textAlign = "left";
    c.textBaseline = "alphabetic";
  }

  function scaleBar(c, panel, pixelMm) {
    const mm = niceLength(panel.w * 0.2 * pixelMm);
    const len = mm / pixelMm;
    const x = 10;
    const y = panel.h - 8;
    c.strokeStyle = COLOUR.text;
    c.lineWidth = 2;
    line(c, x, y, x + len, y);
    line(c, x, y - 4, x, y + 4);
    line(c, x + len, y - 4, x + len, y + 4);
    c.fillStyle = COLOUR.text;
    c.font = "11px system-ui, sans-serif";
    c.fillText(`${mm} mm`, x, y - 7); // above the bar, clear of the bottom letter
  }

  function drawAll() {
    for (const p of Object.values(panels)) draw(p);
  }

  // --- pointer: pick, drag, window/level, scroll ----------------------------------------
  function eventPixel(panel, ev) {
    const r = panel.canvas.getBoundingClientRect();
    return {
      col: ((ev.clientX - r.left) * panel.w) / r.width - 0.5,
      row: ((ev.clientY - r.top) * panel.h) / r.height - 0.5,
    };
  }

  function pointAt(panel, ev) {
    const { col, row } = eventPixel(panel, ev);
    const p = toMm(panel.geom, col, row);
    if (ORTHO.includes(panel.kind)) p[NORMAL_AXIS[panel.kind]] = state.pos[panel.kind];
    return p;
  }

  function setPoint(which, p, { follow = true } = {}) {
    state[which] = p;
    const path = pathPoints();
    // the probe's eye starts half-way along the path (the entry is usually outside the bone)
    if (path && (state.probeDepth <= 0 || state.probeDepth > path.len)) state.probeDepth = path.len / 2;
    if (follow) {
      state.pos = { axial: p[2], coronal: p[1], sagittal: p[0] };
      for (const k of ORTHO) state.pos[k] = clamp(state.pos[k], lo[NORMAL_AXIS[k]], hi[NORMAL_AXIS[k]]);
    }
    showPicks();
  }

  function showPicks() {
    const e = state.entry ? vecText(state.entry) : "\u2014";
    const t = state.target ? vecText(state.target) : "\u2014";
    const path = pathPoints();
    picks.textContent = `entry (${e}) \u00b7 target (${t})${path ? ` \u00b7 length ${fmt(path.len)} mm` : ""}`;
    picks.dataset.entry = state.entry ? JSON.stringify(state.entry) : "";
    picks.dataset.target = state.target ? JSON.stringify(state.target) : "";
    simulateBtn.disabled = !path;
    for (const k of ORTHO) {
      panels[k].pos.textContent = `${"xyz"[NORMAL_AXIS[k]]} = ${fmt(state.pos[k])} mm`;
      panels[k].canvas.dataset.position = String(state.pos[k]);
    }
    panels.probe.pos.textContent = `depth ${fmt(state.probeDepth)} mm`;
  }

  function attachPointer(panel) {
    const cv = panel.canvas;
    let drag = null;
    cv.addEventListener("contextmenu", (ev) => ev.preventDefault());
    cv.addEventListener("pointerdown", (ev) => {
      if (!panel.geom) return;
      cv.setPointerCapture(ev.pointerId);
      if (ev.button === 2 || ev.shiftKey) {
        const w = state.window || { level: panel.geom.window.level, width: panel.geom.window.width };
        drag = { kind: "window", x: ev.clientX, y: ev.clientY, level: w.level, width: w.width };
        return;
      }
      if (ev.button !== 0 || panel.kind === "probe") return;
      const { col, row } = eventPixel(panel, ev);
      // grab a marker within 8 pixels that lies in (or near) this plane (not while picking
      // fiducials: a fiducial on the entry must not move the plan's entry)
      for (const which of state.mode === "fiducial" ? [] : ["entry", "target"]) {
        const p = state[which];
        if (!p) continue;
        const q = project(panel.geom, p);
        const slab = ORTHO.includes(panel.kind) ? Math.max(info.spacing_mm[NORMAL_AXIS[panel.kind]] / 2, panel.geom.pixel_mm) : panel.geom.pixel_mm * 2;
        if (Math.hypot(q.col - col, q.row - row) <= 8 && Math.abs(q.dist) <= slab) {
          drag = { kind: "marker", which, moved: false };
          return;
        }
      }
      drag = { kind: "pick", which: state.mode };
    });
    cv.addEventListener("pointermove", (ev) => {
      if (!panel.geom) return;
      const p = pointAt(panel, ev);
      let text = `cursor (${vecText(p)}) mm`;
      const path = pathPoints();
      if (panel.kind === "inline" && path) {
        const depth = dot(sub(p, state.entry), path.dir);
        text += ` \u00b7 depth ${fmt(depth)} mm`;
        setHoverDepth(depth, { fromPlot: false });
      }
      readout.textContent = text;
      if (!drag) return;
      if (drag.kind === "window") {
        const k = drag.width / 256;
        state.window = {
          width: Math.max(1e-3, drag.width + (ev.clientX - drag.x) * k * 2),
          level: drag.level - (ev.clientY - drag.y) * k,
        };
        for (const b of Object.values(presetButtons)) b.setAttribute("aria-pressed", "false");
        refreshAll();
      } else if (drag.kind === "marker") {
        drag.moved = true;
        setPoint(drag.which, p, { follow: false });
        drawAll();
      }
    });
    cv.addEventListener("pointerup", (ev) => {
      if (!drag || !panel.geom) {
        drag = null;
        return;
      }
      const d = drag;
      drag = null;
      if (d.kind === "pick" && d.which === "fiducial") {
        addFiducial(pointAt(panel, ev));
      } else if (d.kind === "pick") {
        setPoint(d.which, pointAt(panel, ev));
        if (d.which === "entry" && !state.target) setMode("target");
        refreshAll();
      } else if (d.kind === "marker" && d.moved) {
        refreshAll();
      }
    });
    cv.addEventListener("wheel", (ev) => {
      ev.preventDefault();
      const sign = ev.deltaY > 0 ? 1 : -1;
      if (ORTHO.includes(panel.kind)) {
        const axis = NORMAL_AXIS[panel.kind];
        const s = info.spacing_mm[axis];
        // go to the next voxel plane (5 with Shift): scrolled slices are the image's own
        const x = (state.pos[panel.kind] - lo[axis]) / s;
        const n = sign > 0 ? Math.floor(x + 1e-6) + (ev.shiftKey ? 5 : 1) : Math.ceil(x - 1e-6) - (ev.shiftKey ? 5 : 1);
        state.pos[panel.kind] = clamp(lo[axis] + n * s, lo[axis], hi[axis]);
        showPicks();
        refresh(panel);
        for (const k of ORTHO) if (k !== panel.kind) draw(panels[k]);
      } else if (panel.kind === "inline") {
        state.angle = ((state.angle + sign * 5 + 540) % 360) - 180;
        angle.value = String(state.angle);
        refresh(panels.inline);
        refresh(panels.probe);
      } else {
        const path = pathPoints();
        if (!path) return;
        state.probeDepth = clamp(state.probeDepth + sign * Math.max(0.1, path.len / 100), 0, path.len);
        panels.probe.pos.textContent = `depth ${fmt(state.probeDepth)} mm`;
        refresh(panels.probe);
      }
    }, { passive: false });
  }

  // --- fiducials: picked here, registered on the registration page ----------------------
  const fidList = h("ol", { id: "slices-fiducial-list", "aria-label": "Fiducials picked in the image frame" });
  const fidCount = h("span", { class: "small", id: "slices-fiducial-count" });
  const fidUse = h("button", { type: "button", id: "slices-use-fiducials" }, "Use for registration");
  const fidUndo = h("button", { type: "button", id: "slices-fiducial-undo" }, "Remove last");
  const fidClear = h("button", { type: "button", id: "slices-fiducial-clear" }, "Clear fiducials");
  fidUse.addEventListener("click", () => {
    savePicked(scanId, { points: state.fiducials, flagged: state.flagged });
    const q = new URLSearchParams({ scan: scanId, fiducials: "slices" });
    if (state.planId) q.set("plan", state.planId);
    window.location.hash = `#/registration?${q}`;
  });
  fidUndo.addEventListener("click", () => removeFiducial(state.fiducials.length - 1));
  fidClear.addEventListener("click", () => {
    state.fiducials = [];
    state.flagged = [];
    fiducialsChanged();
  });

  function addFiducial(p) {
    state.fiducials = [...state.fiducials, p];
    state.flagged = []; // a flag belongs to the registered set, not to a changed one
    fiducialsChanged();
  }

  function removeFiducial(i) {
    if (i < 0 || i >= state.fiducials.length) return;
    state.fiducials = state.fiducials.filter((_, k) => k !== i);
    state.flagged = [];
    fiducialsChanged();
  }

  function fiducialsChanged() {
    savePicked(scanId, { points: state.fiducials, flagged: state.flagged });
    showFiducials();
    drawAll();
  }

  function showFiducials() {
    const flagged = new Set(state.flagged);
    clear(fidList, state.fiducials.map((p, i) => {
      const rm = h("button", { type: "button", title: `remove fiducial ${i + 1}`, "aria-label": `remove fiducial ${i + 1}` }, "\u00d7");
      rm.addEventListener("click", () => removeFiducial(i));
      return h("li", { class: flagged.has(i) ? "outlier" : null, "data-index": String(i),
        title: flagged.has(i) ? "the last registration named this fiducial: it stands out" : null },
      h("span", { class: "mono" }, `(${vecText(p)})`), flagged.has(i) ? " \u26a0 stands out" : null, rm);
    }));
    fidList.dataset.points = JSON.stringify(state.fiducials);
    fidList.dataset.flagged = JSON.stringify(state.flagged);
    const n = state.fiducials.length;
    fidCount.textContent = n ? `${n} fiducial${n === 1 ? "" : "s"} (image frame, mm)${n < 3 ? ": a registration needs at least 3" : ""}` : "No fiducial picked: choose \u201cClick adds a fiducial\u201d and click on a slice.";
    fidUse.disabled = n < 3;
    fidUndo.disabled = n === 0;
    fidClear.disabled = n === 0;
  }

  // --- the force plot, sharing the reslice's depth axis ---------------------------------
  let plotDiv = null;
  let plotShapes = [];

  function depthRange() {
    const g = panels.inline.geom;
    const path = pathPoints();
    if (!g || !path) return null;
    const c0 = project(g, state.entry).col;
    return [(-0.5 - c0) * g.pixel_mm, (panels.inline.w - 0.5 - c0) * g.pixel_mm];
  }

  function setHoverDepth(depth, { fromPlot }) {
    state.hoverDepth = depth;
    draw(panels.inline);
    if (!fromPlot && plotDiv && plotlyReady()) {
      window.Plotly.relayout(plotDiv, {
        shapes: [...plotShapes, { type: "line", xref: "x", yref: "paper", x0: depth, x1: depth, y0: 0, y1: 1, line: { color: "#0f172a", width: 1, dash: "dot" } }],
      });
    }
  }

  async function drawForce(sim) {
    if (!plotlyReady()) {
      clear(plotBox, h("p", { class: "msg warn" }, "The plot library is not available: the force plot is on the plan page."));
      return;
    }
    const fig = forceFigure(sim);
    fig.layout.height = 300;
    fig.layout.margin = { ...(fig.layout.margin || {}), l: PLOT_MARGIN.l, r: PLOT_MARGIN.r };
    fig.layout.showlegend = false;
    const range = depthRange();
    if (range) fig.layout.xaxis = { ...(fig.layout.xaxis || {}), range, autorange: false };
    plotShapes = fig.layout.shapes || [];
    if (plotDiv) window.Plotly.purge(plotDiv);
    plotDiv = h("div", { id: "slices-force", role: "img", "aria-label": "Thrust force against depth along the planned path" });
    clear(plotBox, plotDiv);
    await window.Plotly.newPlot(plotDiv, fig.data, fig.layout, fig.config);
    plotDiv.on("plotly_hover", (ev) => {
      if (ev.points && ev.points.length) setHoverDepth(ev.points[0].x, { fromPlot: true });
    });
  }
  ctx.onLeave(() => {
    if (plotDiv && plotlyReady()) window.Plotly.purge(plotDiv);
  });

  // --- simulate: store a plan with the picked points, then simulate it -------------------
  async function simulate() {
    const path = pathPoints();
    if (!path) return;
    const t0 = performance.now();
    simulateBtn.disabled = true;
    say(msg, "info", "Storing the plan and simulating\u2026");
    try {
      const body = { scan_id: scanId, name: `slices ${new Date().toISOString().slice(0, 16).replace("T", " ")}`, entry_mm: state.entry, target_mm: state.target };
      if (state.drill) body.drill = state.drill;
      const stored = await api("/api/plans", { method: "POST", json: body });
      const sim = await api(`/api/plans/${stored.id}/simulate`, { method: "POST", json: {} });
      if (!ctx.alive) return;
      state.sim = sim;
      state.planId = stored.id;
      await drawForce(sim);
      drawAll();
      const ms = performance.now() - t0;
      simTime.textContent = `click to drawn simulation: ${Math.round(ms)} ms`;
      simTime.dataset.ms = String(ms);
      const found = Object.entries(sim.boundaries_mm || {}).filter(([, v]) => Number.isFinite(v)).map(([k]) => k);
      clear(msg);
      msg.className = found.length === 4 ? "msg ok" : "msg warn"; // no green for a partial answer
      msg.append(`Plan stored (${stored.id}); boundaries found: ${found.length ? found.join(", ") : "none"}. `,
        h("a", { href: `#/plans/${stored.id}`, id: "slices-plan-link" }, "Open the plan page"));
      msg.dataset.planId = stored.id;
      const notes = [...(sim.warnings || [])];
      if (sim.safety && sim.safety.stop_feasible === false) notes.unshift(`Do not rely on the automatic stop for this path: ${(sim.safety.reasons || []).join(" ")}`);
      if (found.length < 4) notes.push("Not all four layer boundaries were found along this path: the model cannot be trusted to stop the drill at the planned layer here.");
      clear(warnBox, notes.map((w) => h("p", { class: "msg warn" }, w)));
    } catch (exc) {
      say(msg, "error", `The plan could not be simulated: ${exc.detail || exc.message}`);
    } finally {
      simulateBtn.disabled = !pathPoints();
    }
  }

  // --- layout --------------------------------------------------------------------------
  clear(
    root,
    h("div", { class: "page-head" },
      h("div", { class: "titles" },
        h("h1", { id: "slices-title" }, "Plan on the slices"),
        h("div", { class: "sub" }, "scan ", scan.name, " \u00b7 ", h("span", { class: `tag${scan.frame_source === "assumed" ? " stop" : ""}`, id: "slices-frame-tag" }, `frame: ${scan.frame_source || "assumed"}`), ` \u00b7 ${info.shape[2]}\u00d7${info.shape[1]}\u00d7${info.shape[0]} voxels of ${info.spacing_mm.map((v) => fmt(v, 3)).join(" \u00d7 ")} mm \u00b7 ${info.units === "HU" ? "CT (HU)" : "raw intensities"} \u00b7 letters ${info.patient_T_image ? "in the patient frame" : "name image axes (no patient frame)"}`)),
      h("div", { class: "toolbar" }, plan ? h("a", { class: "button", href: `#/plans/${plan.id}` }, "Back to the plan") : null)),
    h("div", { class: "slices-toolbar" },
      h("div", { class: "group", role: "group", "aria-label": "What a click sets" }, modeButtons.entry, modeButtons.target, modeButtons.fiducial),
      h("div", { class: "group", role: "group", "aria-label": "Window presets" }, ...Object.values(presetButtons), windowText),
      h("label", { class: "group" }, "Reslice angle", angle),
      simulateBtn, simTime),
    h("p", { class: "muted small" }, "Click to set the entry or the target; drag a marker to move it; scroll to move through slices (Shift: 5 at a time); right- or Shift-drag for window (left-right) and level (up-down). Scroll on the reslice rotates it; on the probe view, moves it along the path."),
    h("div", { class: "small" }, readout, " ", picks),
    h("div", { class: "slices-fiducials", id: "slices-fiducials" }, fidCount, fidList, fidUse, fidUndo, fidClear),
    msg,
    scan.frame_source === "assumed" || !scan.frame_source
      ? h("p", { class: "msg warn frame-warning", role: "alert", id: "slices-frame-warning" }, ASSUMED_FRAME_WARNING)
      : null,
    h("div", { class: "slices-grid" }, ...ORTHO.map((k) => panels[k].el)),
    h("div", { class: "slices-row2" },
      h("div", {}, panels.inline.el, plotBox),
      panels.probe.el),
    warnBox,
    frameView(scan, { id: "slices-frame", warn: false }),
  );
  showPicks();
  showFiducials();
  refreshAll();
  if (plan) {
    try {
      state.sim = await api(`/api/plans/${plan.id}/simulate`, { method: "POST", json: {} });
      if (ctx.alive) {
        drawAll();
        // the reslice's geometry may still be on its way: wait for it so the axes match
        for (let i = 0; i < 50 && !panels.inline.geom && ctx.alive; i++) await new Promise((r) => setTimeout(r, 100));
        await drawForce(state.sim);
      }
    } catch (exc) {
      say(msg, "error", `The plan's simulation failed: ${exc.detail || exc.message}`);
    }
  }
}
