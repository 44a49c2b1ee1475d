// Trajectory sweep (issue 18.4): POST /api/plans/{id}/sweep, a map of the candidates around
// the plan's entry, and a button that stores the best feasible one as a new plan.
//
// The map is the plane through the plan's surface point perpendicular to the plan (axes e1,
// e2 of the answer's frame, mm). Each candidate is a dot at its offset with a short stroke
// towards its tilt (length proportional to the tilt, full cone = the stroke of the legend);
// green: the automatic stop can work (darker = better ranked), red: it cannot. The plan is
// the ringed dot at the centre, the best feasible one the ringed star.

import { api } from "./api.js";
import { clear, fmt, h, kvTable, say } from "./ui.js";

const SVG = "http://www.w3.org/2000/svg";

function s(tag, attrs = {}, ...children) {
  const el = document.createElementNS(SVG, tag);
  for (const [k, v] of Object.entries(attrs)) if (v !== null && v !== undefined) el.setAttribute(k, String(v));
  for (const c of children) if (c) el.append(c instanceof Node ? c : document.createTextNode(String(c)));
  return el;
}

/** The SVG map of a sweep answer. */
export function sweepMap(res, { size = 360 } = {}) {
  const r = Math.max(res.radius_mm, 0.5);
  const pad = 28;
  const scale = (size / 2 - pad) / r;
  const c = size / 2;
  const rank = new Map(res.ranking.map((n, i) => [n, i]));
  const stroke = (0.18 * r) / Math.max(res.cone_deg, 1e-9);
  const svg = s("svg", {
    viewBox: `0 0 ${size} ${size}`,
    width: size,
    height: size,
    role: "img",
    id: "sweep-map",
    "aria-label": `Map of ${res.candidates.length} candidate paths around the entry: ${res.n_feasible} feasible`,
  });
  svg.append(
    s("circle", { cx: c, cy: c, r: r * scale, fill: "none", stroke: "#9ca3af", "stroke-dasharray": "4 3" }),
    s("line", { x1: pad / 2, y1: c, x2: size - pad / 2, y2: c, stroke: "#e5e7eb" }),
    s("line", { x1: c, y1: pad / 2, x2: c, y2: size - pad / 2, stroke: "#e5e7eb" }),
    s("text", { x: size - pad / 2, y: c - 4, "text-anchor": "end", "font-size": 11, fill: "#6b7280" }, "e1"),
    s("text", { x: c + 4, y: pad / 2 + 8, "font-size": 11, fill: "#6b7280" }, "e2"),
    s("text", { x: c + r * scale, y: c + r * scale * 0.75 + 14, "text-anchor": "end", "font-size": 11, fill: "#6b7280" }, `${fmt(res.radius_mm, 1)} mm`),
  );
  const n = Math.max(res.ranking.length, 1);
  for (const cand of res.candidates) {
    const x = c + cand.offset_mm[0] * scale;
    const y = c - cand.offset_mm[1] * scale;
    const i = rank.get(cand.number);
    const colour = i === undefined ? "#dc2626" : `hsl(145, 70%, ${Math.round(25 + 40 * (i / n))}%)`;
    const az = (cand.tilt_azimuth_deg * Math.PI) / 180;
    const len = cand.tilt_deg * stroke * scale;
    const g = s("g", { class: i === undefined ? "cand infeasible" : "cand feasible", "data-number": cand.number });
    g.append(
      s("line", { x1: x, y1: y, x2: x + len * Math.cos(az), y2: y - len * Math.sin(az), stroke: colour, "stroke-width": 1 }),
      s("circle", { cx: x, cy: y, r: 2.2, fill: colour },
        s("title", {}, candidateTitle(cand, i))),
    );
    svg.append(g);
  }
  svg.append(s("circle", { cx: c, cy: c, r: 6, fill: "none", stroke: "#111827", "stroke-width": 1.5 }, s("title", {}, "the plan")));
  const best = res.best;
  if (best) {
    const x = c + best.offset_mm[0] * scale;
    const y = c - best.offset_mm[1] * scale;
    svg.append(s("circle", { cx: x, cy: y, r: 7, fill: "none", stroke: "#047857", "stroke-width": 2, id: "sweep-best-mark" }, s("title", {}, "best feasible")));
  }
  return svg;
}

function candidateTitle(cand, i) {
  const head = i === undefined ? "not feasible" : `feasible, rank ${i + 1}`;
  const lines = [
    `#${cand.number}: ${head}`,
    `offset ${fmt(Math.hypot(...cand.offset_mm))} mm, tilt ${fmt(cand.tilt_deg, 1)}\u00b0`,
    `cortical purchase ${fmt(cand.cortical_purchase_mm)} mm`,
  ];
  if (cand.reasons.length) lines.push(cand.reasons[0]);
  return lines.join("\n");
}

function bestTable(res) {
  const b = res.best;
  const plan = res.candidates[0];
  return kvTable(
    [
      ["Cortical purchase", `${fmt(b.cortical_purchase_mm)} mm (plan ${fmt(plan.cortical_purchase_mm)} mm)`, "h_p1 + h_p2 along the path"],
      ["Offset / tilt from the plan", `${fmt(Math.hypot(...b.offset_mm))} mm / ${fmt(b.tilt_deg, 1)}\u00b0`],
      ["Predicted stop depth", `${fmt(b.stop_depth_mm)} mm`],
      ["Margin to the far surface", `${fmt(b.margin_to_far_surface_mm)} mm`],
      ["Smallest threshold margin", `${fmt(Math.min(...[b.margin_th1_n, b.margin_th2_n, b.margin_th3_n, b.margin_th4_n].filter((m) => m !== null)))} N`],
      ["Entry / target", `${b.entry_mm.map((v) => fmt(v)).join(", ")} \u2192 ${b.target_mm.map((v) => fmt(v)).join(", ")} mm`],
    ],
    { label: "Best feasible candidate" },
  );
}

/** The plan's body for POST /api/plans with another path (everything else as the plan's). */
export function planBodyWithPath(plan, cand) {
  return {
    scan_id: plan.scan_id,
    name: `${plan.name || `plan ${plan.id.slice(0, 8)}`} (sweep #${cand.number})`.slice(0, 255),
    entry_mm: cand.entry_mm,
    target_mm: cand.target_mm,
    drill: plan.drill,
    simulation: plan.simulation,
    material: plan.material,
    recognition: plan.recognition,
  };
}

/** The sweep card of a plan's page. */
export function sweepCard(plan, ctx) {
  const msg = h("div", { class: "msg", id: "sweep-msg" });
  const out = h("div", { id: "sweep-result" });
  const num = (name, label, value, min, max, step) =>
    h("label", { class: "field" }, h("span", { class: "label" }, label),
      h("input", { type: "number", name, id: `sweep-${name}`, value, min, max, step, required: true }));
  const form = h("form", { id: "sweep-form", class: "row" },
    num("radius_mm", "Entry radius (mm)", 2, 0, 20, "any"),
    num("cone_deg", "Cone half-angle (\u00b0)", 10, 0, 45, "any"),
    num("n_candidates", "Candidates", 1000, 1, 5000, 1),
    h("button", { type: "submit", id: "sweep-run" }, "Sweep trajectories"));
  form.addEventListener("submit", async (ev) => {
    ev.preventDefault();
    const btn = form.querySelector("button");
    const body = Object.fromEntries(["radius_mm", "cone_deg", "n_candidates"].map((k) => [k, Number(form.elements[k].value)]));
    btn.disabled = true;
    say(msg, "info", `Simulating ${body.n_candidates} candidate paths\u2026`);
    try {
      const res = await api(`/api/plans/${plan.id}/sweep`, { method: "POST", json: body });
      if (!ctx.alive) return;
      show(res);
    } catch (exc) {
      say(msg, "error", `The sweep failed: ${exc.detail || exc.message}`);
    } finally {
      btn.disabled = false;
    }
  });

  const show = (res) => {
    const warn = res.warnings.map((w) => h("p", { class: "msg warn" }, w));
    say(msg, res.n_feasible ? "ok" : "warn",
      `${res.n_feasible} of ${res.candidates.length} candidates let the automatic stop work (${Math.round(res.elapsed_ms)} ms on ${res.executor}).`);
    const parts = [sweepMap(res), warn];
    if (res.best) {
      const adopt = h("button", { type: "button", class: "primary", id: "sweep-adopt" }, "Create a plan from the best candidate");
      adopt.addEventListener("click", async () => {
        adopt.disabled = true;
        try {
          const created = await api("/api/plans", { method: "POST", json: planBodyWithPath(plan, res.best) });
          location.hash = `#/plans/${created.id}`;
        } catch (exc) {
          say(msg, "error", `The plan could not be created: ${exc.detail || exc.message}`);
          adopt.disabled = false;
        }
      });
      parts.push(h("h3", {}, "Best feasible candidate"), bestTable(res), adopt);
    }
    clear(out, ...parts);
  };

  return h("section", { class: "card", "aria-labelledby": "sweep-h", id: "sweep-card" },
    h("h2", { id: "sweep-h" }, "Trajectory sweep"),
    h("p", { class: "muted small" },
      "Candidate paths around this plan (entry within the radius, direction within the cone), each simulated and judged like the plan; the page offers the feasible one with the most cortical purchase."),
    form, msg, out);
}
