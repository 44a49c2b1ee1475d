// Live monitor of a plan: the drilling state as a large indicator, the depth, the live thrust
// over the simulated curve, the recognized switch positions and, after the run, the accuracy
// report. Fed by the watch websocket /api/plans/{id}/watch (hello, then ~30 state messages/s).

import { api, stateName, wsUrl } from "./api.js";
import { liveDecor, liveFigure, plotlyReady } from "./plots.js";
import { clear, fmt, fmtDate, fmtSigned, h, planName, say, table, toast } from "./ui.js";

const SWITCH = [
  ["P_s2", "cortical 1 entered"],
  ["P_s3", "cancellous entered"],
  ["P_s4", "cortical 2 entered"],
  ["P_s5", "penetrated"],
];
const LAYERS = [
  ["h_p1", "cortical 1"],
  ["h_s", "cancellous"],
  ["h_p2", "cortical 2"],
];
const TOLERANCE_MM = 0.5; // the surgeons' tolerance, only for highlighting

const capital = (s) => (s ? s[0].toUpperCase() + s.slice(1) : s);

function errCell(v) {
  if (v === null || v === undefined) return "\u2014";
  return h("span", { class: Math.abs(v) > TOLERANCE_MM ? "bad" : "good" }, fmtSigned(v, 2));
}

/** The accuracy report of a run (recognized vs predicted, per layer). */
export function accuracyReport(run) {
  const acc = run.accuracy;
  if (!acc) return h("p", { class: "empty" }, "No accuracy report: the plan has no key parameters.");
  const sw = acc.switch || {};
  const th = acc.thickness || {};
  const stopRow = run.stop
    ? h("p", { class: "msg error" }, `Stopped: ${run.reason || "no reason given"}`)
    : h("p", { class: "msg info" }, `Ended without a stop in ${run.state_name}.`);
  return h(
    "div",
    { id: "accuracy-report" },
    h("p", { class: "muted small" },
      `Run ${run.id.slice(0, 8)} (${run.source}), ${run.n_samples.toLocaleString()} samples, ${fmtDate(run.created_at)}. `,
      `Errors are recognized minus reference; beyond ${TOLERANCE_MM} mm in red.`),
    stopRow,
    h("div", { class: "grid grid-2" },
      h("div", {},
        h("h3", {}, "Switch positions (mm)"),
        table(
          [{ label: "Switch" }, { label: "Predicted", num: true }, { label: "Recognized", num: true }, { label: "Error", num: true }],
          SWITCH.map(([k, label]) => {
            const r = sw[k] || {};
            return [h("span", {}, h("span", { class: "mono" }, k), " ", h("span", { class: "muted" }, label)), fmt(r.predicted, 2), fmt(r.recognized, 2), errCell(r.error_mm)];
          }),
          { caption: `largest |error| ${fmt(acc.max_abs_switch_error_mm, 2)} mm` },
        )),
      h("div", {},
        h("h3", {}, "Layer thickness (mm)"),
        table(
          [{ label: "Layer" }, { label: "Model", num: true }, { label: "Predicted", num: true }, { label: "Recognized", num: true }, { label: "Error vs model", num: true }],
          LAYERS.map(([k, label]) => {
            const r = th[k] || {};
            return [h("span", {}, h("span", { class: "mono" }, k), " ", h("span", { class: "muted" }, label)), fmt(r.model, 2), fmt(r.predicted, 2), fmt(r.recognized, 2), errCell(r.error_mm)];
          }),
          { caption: `largest |error| ${fmt(acc.max_abs_thickness_error_mm, 2)} mm` },
        ))),
    run.transitions && run.transitions.length
      ? h("details", { class: "section-gap" }, h("summary", {}, `Transitions (${run.transitions.length})`),
          table(
            [{ label: "#" }, { label: "t (s)", num: true }, { label: "Depth (mm)", num: true }, { label: "Event" }],
            run.transitions.map((t) => [String(t.seq), fmt(t.t_s, 3), fmt(t.depth_mm, 3), t.kind === "stop" ? `STOP: ${t.reason}` : `\u2192 ${t.state_name}`]),
          ))
      : null,
  );
}

export async function liveView(root, ctx, planId) {
  const [plan, sim] = await Promise.all([
    api(`/api/plans/${planId}`),
    api(`/api/plans/${planId}/simulate`, { method: "POST", json: {} }),
  ]);
  if (!ctx.alive) return;
  const predicted = sim.predicted_switch_mm || {};

  // --- the indicator and readouts ---
  const indState = h("div", { class: "indicator-state", id: "indicator-state" }, "No run");
  const indDetail = h("div", { class: "indicator-detail", id: "indicator-detail" }, "Waiting for a drilling run");
  const indReason = h("div", { class: "indicator-reason", id: "indicator-reason" });
  const indicator = h(
    "div",
    { class: "indicator idle", id: "state-indicator", role: "status", "aria-live": "assertive", "aria-atomic": "true" },
    h("div", { class: "indicator-label" }, "Drilling state"),
    indState, indDetail, indReason,
  );
  const steps = [1, 2, 3, 4, 5].map((s) => h("div", { class: "step", dataset: { state: String(s) } }, stateName(s)));
  const stepper = h("div", { class: "stepper", "aria-hidden": "true" }, steps);
  const vDepth = h("span", { id: "readout-depth" }, "\u2014");
  const vThrust = h("span", { id: "readout-thrust" }, "\u2014");
  const vSamples = h("span", { id: "readout-samples" }, "\u2014");
  const vRun = h("span", { id: "readout-run", class: "mono" }, "\u2014");
  const readout = (k, v, unit) => h("div", { class: "readout" }, h("div", { class: "k" }, k), h("div", { class: "v" }, v, unit ? h("small", {}, ` ${unit}`) : null));
  const conn = h("div", { class: "conn", id: "conn" }, h("span", { class: "dot" }), h("span", { class: "conn-text" }, "connecting\u2026"));
  const vStored = h("span", { id: "readout-stored" }, "\u2014");

  // --- the manual STOP: delivered in the robot's next answer, stored with its reason ---
  const stopBtn = h(
    "button",
    { type: "button", class: "stop-button", id: "stop-button", disabled: true, "aria-describedby": "stop-msg" },
    "STOP",
  );
  const stopMsg = h("div", { class: "msg", id: "stop-msg" }, "Stops the connected run now; the robot is told in its next answer.");
  let stopRunId = null; // the connected, not yet stopped run the button stops
  stopBtn.addEventListener("click", async () => {
    if (!stopRunId) return;
    const id = stopRunId;
    stopBtn.disabled = true;
    try {
      const out = await api(`/api/runs/${id}/stop`, { method: "POST", json: { reason: "STOP pressed in the live monitor" } });
      say(stopMsg, out.stored ? "ok" : "warn", out.stored
        ? `Run ${id.slice(0, 8)} stopped: ${out.reason}.`
        : `Run ${id.slice(0, 8)} stopped, but the stop could not be stored: check the server.`);
    } catch (exc) {
      say(stopMsg, "error", `The STOP was not accepted: ${exc.detail || exc.message}`);
      stopBtn.disabled = false;
    }
  });

  // --- recognized vs predicted switch positions (live) ---
  const switchBody = h("tbody", {});
  const switchTable = h(
    "table",
    { id: "switch-table" },
    h("thead", {}, h("tr", {}, h("th", { scope: "col" }, "Switch"), h("th", { class: "num", scope: "col" }, "Predicted"), h("th", { class: "num", scope: "col" }, "Recognized"))),
    switchBody,
  );
  const renderSwitches = (rec) =>
    clear(
      switchBody,
      SWITCH.map(([k, label]) =>
        h("tr", {}, h("td", {}, h("span", { class: "mono" }, k), " ", h("span", { class: "muted small" }, label)), h("td", { class: "num" }, fmt(predicted[k], 2)), h("td", { class: "num", dataset: { switch: k } }, fmt(rec ? rec[k] : null, 2))),
      ),
    );
  renderSwitches(null);

  // --- demo drilling ---
  const speed = h("input", { type: "number", id: "demo-speed", min: 0.1, max: 200, step: "any", value: 10 });
  const seed = h("input", { type: "number", id: "demo-seed", min: 0, step: 1, value: 0 });
  const scale = h("input", { type: "number", id: "demo-scale", min: 0.25, max: 5, step: "any", value: 1 });
  const demoMsg = h("div", { class: "msg", id: "demo-msg" });
  const demoBtn = h("button", { type: "submit", class: "primary", id: "demo-run" }, "Start demo drilling");
  const demoForm = h(
    "form",
    { id: "demo-form" },
    h("div", { class: "form-row" },
      h("div", { class: "field" }, h("label", { for: "demo-speed" }, "Speed (\u00d7 real time)"), speed),
      h("div", { class: "field" }, h("label", { for: "demo-seed" }, "Seed"), seed),
      h("div", { class: "field" }, h("label", { for: "demo-scale" }, "Material scale"), scale)),
    h("div", { class: "toolbar" }, demoBtn),
    h("p", { class: "muted small" }, "The wrench simulator streams a drilling of this plan into the live endpoint, as a robot would."),
    demoMsg,
  );
  demoForm.addEventListener("submit", async (ev) => {
    ev.preventDefault();
    demoBtn.disabled = true;
    try {
      const out = await api(`/api/plans/${planId}/demo-run`, {
        method: "POST",
        json: { speed: Number(speed.value) || 10, seed: Number(seed.value) || 0, material_scale: Number(scale.value) || 1 },
      });
      say(demoMsg, "ok", `Demo run ${out.run_id.slice(0, 8)} started.`);
    } catch (exc) {
      say(demoMsg, "error", `The demo could not start: ${exc.detail || exc.message}`);
    } finally {
      demoBtn.disabled = false;
    }
  });

  const reportBox = h("div", { id: "report-box" }, h("p", { class: "empty" }, "The report appears when a run ends."));
  const runsBox = h("div", { id: "runs-box" });
  const plotDiv = h("div", { id: "live-plot", class: "plot plot-live", role: "img", "aria-label": "Live thrust against depth over the simulated curve" });

  clear(
    root,
    h("div", { class: "page-head" },
      h("div", { class: "titles" },
        h("h1", {}, "Live monitor"),
        h("div", { class: "sub" }, h("a", { href: `#/plans/${planId}` }, planName(plan)), " \u00b7 robots stream to ", h("span", { class: "mono" }, `/api/plans/${planId}/live`)))),
    h("div", { class: "grid grid-live" },
      h("div", { class: "stack" },
        h("section", { class: "card", "aria-label": "drilling state" },
          indicator, stepper,
          h("div", { class: "readouts" },
            readout("Depth", vDepth, "mm"), readout("Thrust", vThrust, "N"),
            readout("Samples", vSamples), readout("Stored", vStored), readout("Run", vRun)),
          stopBtn, stopMsg,
          conn),
        h("section", { class: "card", "aria-labelledby": "demo-h" }, h("h2", { id: "demo-h" }, "Demo drilling"), demoForm)),
      h("div", { class: "stack" },
        h("section", { class: "card", "aria-labelledby": "live-plot-h" }, h("h2", { id: "live-plot-h" }, "Thrust: live over the model"), plotDiv),
        h("section", { class: "card", "aria-labelledby": "switch-h" }, h("h2", { id: "switch-h" }, "Switch positions (mm)"), switchTable))),
    h("section", { class: "card section-gap", "aria-labelledby": "report-h" }, h("h2", { id: "report-h" }, "Accuracy report"), reportBox),
    h("section", { class: "card", "aria-labelledby": "runs-h" }, h("h2", { id: "runs-h" }, "Recorded runs"), runsBox),
  );

  // --- the plot ---
  let fig = null;
  let yMax = 0;
  if (plotlyReady()) {
    fig = liveFigure(sim);
    yMax = fig.layout.yaxis.range[1];
    await window.Plotly.newPlot(plotDiv, fig.data, fig.layout, fig.config);
    ctx.onLeave(() => window.Plotly.purge(plotDiv));
  } else {
    clear(plotDiv, h("p", { class: "msg warn" }, "The plot library (plotly.min.js) is not available; the state and numbers still update."));
  }
  const resetTrace = () => fig && window.Plotly.restyle(plotDiv, { x: [[]], y: [[]] }, [fig.liveIndex]);
  const extendTrace = (points) => {
    if (!fig || !points.length) return;
    const xs = [];
    const ys = [];
    let top = 0;
    for (const [d, f] of points) {
      if (d === null || f === null) continue;
      xs.push(d);
      ys.push(f);
      if (f > top) top = f;
    }
    if (!xs.length) return;
    window.Plotly.extendTraces(plotDiv, { x: [xs], y: [ys] }, [fig.liveIndex], 50_000);
    if (top > yMax) {
      yMax = top * 1.15;
      window.Plotly.relayout(plotDiv, { "yaxis.range": [0, yMax] });
    }
  };
  const drawSwitches = (rec) => {
    if (!fig) return;
    const decor = liveDecor(sim, rec);
    window.Plotly.relayout(plotDiv, { shapes: decor.shapes, annotations: [...decor.annotations, ...fig.thresholdAnnotations] });
  };

  // --- runs and reports ---
  const showReport = async (runId) => {
    try {
      const run = await api(`/api/runs/${runId}?samples=false`);
      if (ctx.alive) clear(reportBox, accuracyReport(run));
    } catch (exc) {
      if (ctx.alive) clear(reportBox, h("p", { class: "msg error" }, `The report could not be read: ${exc.detail || exc.message}`));
    }
  };
  const refreshRuns = async () => {
    const runs = await api(`/api/plans/${planId}/runs`);
    if (!ctx.alive) return;
    if (!runs.length) {
      clear(runsBox, h("p", { class: "empty" }, "No runs recorded for this plan yet."));
      return;
    }
    const list = [...runs].reverse();
    clear(
      runsBox,
      table(
        [{ label: "Started" }, { label: "Source" }, { label: "Samples", num: true }, { label: "Final state" }, { label: "Stop" }, { label: "Largest switch error", num: true }, { label: "" }],
        list.map((r) => {
          const btn = h("button", { type: "button", class: "small" }, "Show report");
          btn.addEventListener("click", () => showReport(r.id));
          return [
            fmtDate(r.created_at),
            r.source,
            r.n_samples.toLocaleString(),
            r.state_name,
            r.stop ? h("span", { class: "tag stop" }, r.reason || "STOP") : r.active ? "running" : "\u2014",
            r.accuracy ? `${fmt(r.accuracy.max_abs_switch_error_mm, 2)} mm` : "\u2014",
            btn,
          ];
        }),
      ),
    );
  };
  refreshRuns().catch(() => {});

  // --- state messages ---
  let runId = null;
  let switchKey = "";
  let endKey = "";
  let lastText = "";
  let stopDepth = null; // the depth at the first STOP message of the run
  const visited = new Set();

  const setIndicator = (msg) => {
    const label = msg.state_name || stateName(msg.state);
    let cls;
    let big;
    let detail;
    if (msg.stop) {
      cls = "indicator stop";
      big = "STOP";
      detail = `in ${label}`;
    } else {
      cls = `indicator state-${msg.state}`;
      big = capital(label);
      detail = msg.connected ? "drilling run in progress" : "run ended";
    }
    // The indicator is an assertive live region: it changes with the state only (the depth
    // has its own readout), except at STOP, where the depth it stopped at is worth saying.
    if (msg.stop && stopDepth === null) stopDepth = msg.depth_mm ?? null;
    if (msg.stop && stopDepth !== null) detail += ` \u00b7 depth ${fmt(stopDepth, 2)} mm`;
    const reason = msg.stop ? msg.reason || "no reason given" : "";
    const text = `${cls}|${big}|${detail}|${reason}`;
    if (text === lastText) return;
    lastText = text;
    indicator.className = cls;
    indState.textContent = big;
    indDetail.textContent = detail;
    indReason.textContent = reason;
    visited.add(msg.state);
    steps.forEach((el, i) => {
      const s = i + 1;
      el.classList.toggle("current", s === msg.state);
      el.classList.toggle("done", s !== msg.state && (s < msg.state || visited.has(s)));
    });
  };

  const startRun = (id, history) => {
    runId = id;
    switchKey = "";
    endKey = "";
    stopDepth = null;
    visited.clear();
    resetTrace();
    extendTrace(history || []);
    vRun.textContent = id.slice(0, 8);
    clear(reportBox, h("p", { class: "empty" }, "The report appears when the run ends."));
  };

  const apply = (msg) => {
    if (msg.run_id !== runId) startRun(msg.run_id, []);
    extendTrace(msg.trace || []);
    setIndicator(msg);
    vDepth.textContent = fmt(msg.depth_mm, 2);
    vThrust.textContent = fmt(msg.thrust_N, 2);
    vSamples.textContent = (msg.n_samples || 0).toLocaleString();
    // storage goes on alongside the answers: the lag is what the robot was told but not stored
    if (typeof msg.stored_through === "number") {
      const lag = (msg.n_samples || 0) - (msg.stored_through + 1);
      vStored.textContent = lag > 0 ? `${(msg.stored_through + 1).toLocaleString()} (\u2212${lag.toLocaleString()})` : (msg.stored_through + 1).toLocaleString();
    }
    stopRunId = msg.connected && !msg.stop ? msg.run_id : null;
    stopBtn.disabled = stopRunId === null;
    const rec = msg.switch_positions || {};
    const key = JSON.stringify(rec);
    if (key !== switchKey) {
      switchKey = key;
      renderSwitches(rec);
      drawSwitches(rec);
    }
    const ended = msg.stop || (!msg.connected && msg.n_samples > 0);
    const ek = `${msg.stop}|${msg.connected}`;
    if (ended && ek !== endKey) {
      endKey = ek;
      showReport(msg.run_id);
      refreshRuns().catch(() => {});
      if (msg.stop && msg.connected) toast(`STOP: ${msg.reason || ""}`);
    }
  };

  const onMessage = (msg) => {
    if (msg.type === "hello") {
      if (msg.run) {
        startRun(msg.run.run_id, msg.history);
        apply(msg.run);
      }
      return;
    }
    if (msg.type === "state") apply(msg);
  };

  // --- the websocket, reconnecting while the view is shown ---
  let ws = null;
  let retry = null;
  const setConn = (state, text) => {
    conn.className = `conn ${state}`;
    conn.querySelector(".conn-text").textContent = text;
  };
  const connect = () => {
    if (!ctx.alive) return;
    let opened = false;
    ws = new WebSocket(wsUrl(`/api/plans/${planId}/watch`));
    ws.addEventListener("open", () => {
      opened = true;
      setConn("on", "watching the plan\u2019s runs");
    });
    ws.addEventListener("message", (ev) => {
      try {
        onMessage(JSON.parse(ev.data));
      } catch (exc) {
        console.error("watch message:", exc);
      }
    });
    ws.addEventListener("close", async () => {
      if (!ctx.alive) return;
      setConn("off", "disconnected; reconnecting\u2026");
      if (!opened) {
        // The handshake was refused: an ordinary call tells a bad token (and asks again).
        try {
          await api(`/api/plans/${planId}`);
        } catch (exc) {
          setConn("off", `cannot watch: ${exc.detail || exc.message}`);
        }
      }
      retry = setTimeout(connect, opened ? 500 : 2000);
    });
  };
  ctx.onLeave(() => {
    clearTimeout(retry);
    if (ws) ws.close();
  });
  connect();
}
