// Plotly figures of the force-depth curve: layers shaded, B1..B4, thresholds, switch positions.
// Only drawing here: every number comes from the server's simulation and run answers, every
// layer name and colour from GET /api/meta.

import { meta } from "./api.js";

export const COLOURS = {
  force: "#0f172a",
  model: "#94a3b8",
  cutting: "#2563eb",
  elastic: "#9333ea",
  live: "#0284c7",
  threshold: "#b45309",
  predicted: "#c2410c",
  recognized: "#dc2626",
  boundary: "#64748b",
};

/** `#rrggbb` at opacity `alpha` as a CSS rgba() colour. */
export function rgba(hex, alpha) {
  const n = parseInt(hex.slice(1), 16);
  return `rgba(${(n >> 16) & 255}, ${(n >> 8) & 255}, ${n & 255}, ${alpha})`;
}

/** The meta entry of a layer kind ("cortical", "cancellous", "marrow"). */
export function layerKind(kind) {
  const m = meta();
  const k = m && m.layer_kinds.find((x) => x.key === kind);
  return k || { key: kind, name: kind, colour: "#94a3b8" };
}
const SWITCH = ["P_s2", "P_s3", "P_s4", "P_s5"];
const THRESHOLDS = ["f_th1", "f_th2", "f_th3", "f_th4"];

export function plotlyReady() {
  return typeof window.Plotly !== "undefined";
}

function finite(v) {
  return typeof v === "number" && Number.isFinite(v);
}

function depthRange(sim) {
  const d = sim.depth_mm;
  return [d[0], d[d.length - 1]];
}

function forceMax(sim) {
  let m = 0;
  for (const f of sim.force_N) if (f > m) m = f;
  return m;
}

/** Layer rectangles and B1..B4 lines with their labels. */
function layerDecor(sim) {
  const b = sim.boundaries_mm || {};
  const shapes = [];
  const annotations = [];
  let cortices = 0;
  for (const layer of sim.layers || []) {
    const x0 = layer.start_mm;
    const x1 = layer.end_mm;
    if (!finite(x0) || !finite(x1)) continue;
    const kind = layerKind(layer.kind);
    shapes.push({
      type: "rect", xref: "x", yref: "paper", x0, x1, y0: 0, y1: 1,
      fillcolor: rgba(kind.colour, 0.12), line: { width: 0 }, layer: "below",
    });
    // cortices numbered in depth order, as the states name them ("cortical 1", "cortical 2")
    const name = layer.kind === "cortical" ? `cortical ${++cortices}` : layer.kind;
    annotations.push({
      x: (x0 + x1) / 2, y: 0.995, xref: "x", yref: "paper", yanchor: "top", showarrow: false,
      text: name, font: { size: 12, color: "#334155" },
      hovertext: finite(layer.bvtv) ? `BV/TV ${layer.bvtv.toFixed(2)}` : undefined,
    });
  }
  for (const name of ["B1", "B2", "B3", "B4"]) {
    const x = b[name];
    if (!finite(x)) continue;
    shapes.push({
      type: "line", xref: "x", yref: "paper", x0: x, x1: x, y0: 0, y1: 1,
      line: { color: COLOURS.boundary, width: 1, dash: "dot" },
    });
    annotations.push({
      x, y: 1, xref: "x", yref: "paper", yanchor: "bottom", showarrow: false,
      text: `${name} ${x.toFixed(2)}`, font: { size: 11, color: COLOURS.boundary },
    });
  }
  return { shapes, annotations };
}

/** Vertical lines at switch positions; `row` staggers the labels (0 bottom row). */
export function switchDecor(positions, { colour, dash, row = 0, suffix = "" }) {
  const shapes = [];
  const annotations = [];
  for (const name of SWITCH) {
    const x = positions ? positions[name] : null;
    if (!finite(x)) continue;
    shapes.push({
      type: "line", xref: "x", yref: "paper", x0: x, x1: x, y0: 0, y1: 1,
      line: { color: colour, width: 1.6, dash },
    });
    annotations.push({
      x, y: 0.01 + 0.075 * row, xref: "x", yref: "paper", yanchor: "bottom", xanchor: "left",
      showarrow: false, text: `${name}${suffix}`, font: { size: 11, color: colour },
      bgcolor: "rgba(255,255,255,0.8)",
    });
  }
  return { shapes, annotations };
}

/**
 * Each threshold drawn over the state it is tested in: f_th1 before P_s2, f_th2 from P_s2
 * to P_s3, f_th3 from P_s3 to P_s4, f_th4 after P_s4 (full width when a position is missing).
 */
function thresholdTraces(sim) {
  const th = sim.thresholds || {};
  const p = sim.predicted_switch_mm || {};
  const [lo, hi] = depthRange(sim);
  const ends = [lo, p.P_s2, p.P_s3, p.P_s4, hi];
  const traces = [];
  const annotations = [];
  THRESHOLDS.forEach((name, i) => {
    const y = th[name];
    if (!finite(y)) return;
    const x0 = finite(ends[i]) ? ends[i] : lo;
    const x1 = finite(ends[i + 1]) ? ends[i + 1] : hi;
    traces.push({
      type: "scatter", mode: "lines", x: [x0, x1], y: [y, y], name,
      legendgroup: "thresholds", showlegend: i === 0,
      line: { color: COLOURS.threshold, width: 1.6, dash: "dash" },
      hoverinfo: "skip",
    });
    annotations.push({
      x: (x0 + x1) / 2, y, xref: "x", yref: "y", yanchor: "bottom", showarrow: false,
      text: `${name} ${y.toFixed(2)} N`, font: { size: 11, color: COLOURS.threshold },
      bgcolor: "rgba(255,255,255,0.85)", yshift: 3,
    });
  });
  if (traces.length) traces[0].name = "thresholds f_th1..f_th4";
  return { traces, annotations };
}

function baseLayout(sim, { yMax, height }) {
  const [lo, hi] = depthRange(sim);
  return {
    height,
    margin: { l: 62, r: 18, t: 30, b: 78 },
    font: { family: "system-ui, -apple-system, 'Segoe UI', Roboto, Arial, sans-serif", size: 12, color: "#0f172a" },
    paper_bgcolor: "#ffffff",
    plot_bgcolor: "#ffffff",
    hovermode: "x unified",
    hoverlabel: { bgcolor: "#ffffff" },
    xaxis: {
      title: { text: "depth along the path (mm, 0 at the entry)" },
      range: [lo, hi], gridcolor: "#e8ecf1", zeroline: false, ticksuffix: "",
      hoverformat: ".2f", showspikes: true, spikemode: "across", spikethickness: 1, spikecolor: "#94a3b8",
    },
    yaxis: {
      title: { text: "thrust force (N)" },
      range: [0, yMax], gridcolor: "#e8ecf1", zeroline: true, zerolinecolor: "#cbd5e1",
    },
    legend: { orientation: "h", x: 0, y: -0.2, yanchor: "top", font: { size: 12 } },
  };
}

export const CONFIG = {
  responsive: true,
  displaylogo: false,
  modeBarButtonsToRemove: ["lasso2d", "select2d", "autoScale2d"],
  toImageButtonOptions: { format: "png", filename: "bonedrill-force", scale: 2 },
};

/** The plan's force-depth figure. */
export function forceFigure(sim) {
  const layers = layerDecor(sim);
  const sw = switchDecor(sim.predicted_switch_mm, { colour: COLOURS.predicted, dash: "dashdot", suffix: " predicted" });
  const th = thresholdTraces(sim);
  const data = [
    {
      type: "scatter", mode: "lines", name: "thrust (model)", x: sim.depth_mm, y: sim.force_N,
      line: { color: COLOURS.force, width: 2.2 }, hovertemplate: "%{y:.2f} N",
    },
    {
      type: "scatter", mode: "lines", name: "cutting part", x: sim.depth_mm, y: sim.cutting_N,
      line: { color: COLOURS.cutting, width: 1.2, dash: "dash" }, visible: "legendonly",
      hovertemplate: "%{y:.2f} N",
    },
    {
      type: "scatter", mode: "lines", name: "elastic part", x: sim.depth_mm, y: sim.elastic_N,
      line: { color: COLOURS.elastic, width: 1.2, dash: "dot" }, visible: "legendonly",
      hovertemplate: "%{y:.2f} N",
    },
    ...th.traces,
    // legend entry for the predicted switch lines (the lines themselves are shapes)
    {
      type: "scatter", mode: "lines", name: "predicted switch P_s2..P_s5", x: [null], y: [null],
      line: { color: COLOURS.predicted, width: 1.6, dash: "dashdot" }, hoverinfo: "skip",
    },
  ];
  const layout = baseLayout(sim, { yMax: Math.max(1, forceMax(sim) * 1.28), height: 430 });
  layout.shapes = [...layers.shapes, ...sw.shapes];
  layout.annotations = [...layers.annotations, ...sw.annotations, ...th.annotations];
  return { data, layout, config: CONFIG };
}

/**
 * The live figure: the model curve in grey, the live thrust trace on top, the predicted
 * switch positions dashed and the recognized ones solid (see `liveDecor`).
 */
export function liveFigure(sim) {
  const th = thresholdTraces(sim);
  const data = [
    {
      type: "scatter", mode: "lines", name: "thrust (model)", x: sim.depth_mm, y: sim.force_N,
      line: { color: COLOURS.model, width: 2 }, hovertemplate: "model %{y:.2f} N",
    },
    ...th.traces,
    {
      type: "scatter", mode: "lines", name: "thrust (live)", x: [], y: [],
      line: { color: COLOURS.live, width: 2.2 }, hovertemplate: "live %{y:.2f} N",
    },
    {
      type: "scatter", mode: "lines", name: "predicted switch", x: [null], y: [null],
      line: { color: COLOURS.predicted, width: 1.6, dash: "dashdot" }, hoverinfo: "skip",
    },
    {
      type: "scatter", mode: "lines", name: "recognized switch", x: [null], y: [null],
      line: { color: COLOURS.recognized, width: 2 }, hoverinfo: "skip",
    },
  ];
  const layout = baseLayout(sim, { yMax: Math.max(1, forceMax(sim) * 1.35), height: 470 });
  layout.xaxis.range = depthRange(sim);
  const decor = liveDecor(sim, null);
  layout.shapes = decor.shapes;
  layout.annotations = [...decor.annotations, ...th.annotations];
  return { data, layout, config: CONFIG, liveIndex: 1 + th.traces.length, thresholdAnnotations: th.annotations };
}

/** Layers, predicted and recognized switch positions of the live figure. */
export function liveDecor(sim, recognized) {
  const layers = layerDecor(sim);
  const pred = switchDecor(sim.predicted_switch_mm, { colour: COLOURS.predicted, dash: "dashdot", row: 0 });
  const rec = switchDecor(recognized, { colour: COLOURS.recognized, dash: "solid", row: 1, suffix: " \u2713" });
  return {
    shapes: [...layers.shapes, ...pred.shapes, ...rec.shapes],
    annotations: [...layers.annotations, ...pred.annotations, ...rec.annotations],
  };
}
