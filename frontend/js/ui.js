// Small DOM helpers. Text from the server always goes in as text nodes, never as HTML.

/** h("div", {class: "card"}, child, "text", ...): build an element. */
export function h(tag, attrs = {}, ...children) {
  const el = document.createElement(tag);
  for (const [k, v] of Object.entries(attrs || {})) {
    if (v === undefined || v === null || v === false) continue;
    if (k === "class") el.className = v;
    else if (k === "dataset") Object.assign(el.dataset, v);
    else if (k.startsWith("on") && typeof v === "function") el.addEventListener(k.slice(2), v);
    else if (v === true) el.setAttribute(k, "");
    else el.setAttribute(k, String(v));
  }
  append(el, children);
  return el;
}

function append(el, children) {
  for (const c of children.flat(Infinity)) {
    if (c === undefined || c === null || c === false) continue;
    el.append(c instanceof Node ? c : document.createTextNode(String(c)));
  }
}

export function clear(el, ...children) {
  el.replaceChildren();
  append(el, children);
  return el;
}

/** A number with fixed decimals, or an em dash when there is none. */
export function fmt(v, digits = 2) {
  if (v === null || v === undefined || Number.isNaN(v)) return "\u2014";
  return Number(v).toFixed(digits);
}

export function fmtSigned(v, digits = 2) {
  if (v === null || v === undefined || Number.isNaN(v)) return "\u2014";
  const s = Number(v).toFixed(digits);
  if (Number(s) === 0) return (0).toFixed(digits);
  return v > 0 ? `+${s}` : s;
}

export function fmtVec(v, digits = 2) {
  if (!Array.isArray(v)) return "\u2014";
  return `(${v.map((x) => fmt(x, digits)).join(", ")})`;
}

export function fmtDate(iso) {
  if (!iso) return "\u2014";
  const d = new Date(iso);
  if (Number.isNaN(d.getTime())) return iso;
  return d.toLocaleString(undefined, { dateStyle: "medium", timeStyle: "short" });
}

export function planName(plan) {
  return plan.name || `plan ${plan.id.slice(0, 8)}`;
}

let toastTimer = null;
export function toast(text) {
  const el = document.getElementById("toast");
  el.textContent = text;
  el.hidden = false;
  clearTimeout(toastTimer);
  toastTimer = setTimeout(() => (el.hidden = true), 3500);
}

/** Put a message in a .msg element: kind is "error", "ok", "info" or "warn". */
export function say(el, kind, text) {
  el.className = `msg ${kind}`;
  el.setAttribute("role", kind === "error" ? "alert" : "status");
  el.textContent = text;
}

export function hush(el) {
  el.textContent = "";
}

/** Three labelled number inputs for an [x, y, z] in mm. */
export function xyzInputs(name, label, values) {
  const inputs = ["x", "y", "z"].map((axis, i) =>
    h("input", {
      type: "number",
      step: "any",
      required: true,
      name: `${name}_${axis}`,
      id: `${name}-${axis}`,
      "aria-label": `${label} ${axis} (mm)`,
      value: values ? values[i] : "",
    }),
  );
  const el = h(
    "div",
    { class: "field" },
    h("span", { class: "label", id: `${name}-label` }, label, " (mm)"),
    h(
      "div",
      { class: "xyz", role: "group", "aria-labelledby": `${name}-label` },
      inputs.flatMap((inp, i) => [h("span", { class: "axis", "aria-hidden": "true" }, "xyz"[i]), inp]),
    ),
  );
  // An empty field is no number (NaN), never 0 (issue 15): the caller refuses it with a message.
  el.read = () => inputs.map((inp) => (inp.value.trim() === "" ? NaN : Number(inp.value)));
  el.write = (v) => inputs.forEach((inp, i) => (inp.value = Number(v[i]).toFixed(3)));
  return el;
}

/** A table: columns [{label, num?}] and rows of cells (nodes or text). */
export function table(columns, rows, { caption, rowAttrs } = {}) {
  return h(
    "table",
    {},
    caption ? h("caption", { class: "muted small" }, caption) : null,
    h("thead", {}, h("tr", {}, columns.map((c) => h("th", { class: c.num ? "num" : null, scope: "col" }, c.label)))),
    h(
      "tbody",
      {},
      rows.map((r, i) =>
        h(
          "tr",
          rowAttrs ? rowAttrs(i) : {},
          r.map((cell, j) => h("td", { class: columns[j].num ? "num" : null }, cell)),
        ),
      ),
    ),
  );
}

/** A two-column key/value table: rows [[label, value, title?]]. */
export function kvTable(rows, { label } = {}) {
  return h(
    "table",
    { class: "kv", "aria-label": label },
    h(
      "tbody",
      {},
      rows.map(([k, v, title]) => h("tr", { title }, h("th", { scope: "row" }, k), h("td", {}, v))),
    ),
  );
}

/** When the user picks a file in `input`, parse it as JSON and call `use(doc, file)`; a file
 *  that is not JSON is reported in `msgEl` instead. (The input is cleared so the same file can
 *  be chosen again.) */
export function onJsonFile(input, msgEl, use) {
  input.addEventListener("change", async () => {
    const f = input.files[0];
    input.value = "";
    if (!f) return;
    let doc;
    try {
      doc = JSON.parse(await f.text());
    } catch (exc) {
      say(msgEl, "error", `${f.name} is not a JSON document (${exc.message}).`);
      return;
    }
    await use(doc, f);
  });
}
