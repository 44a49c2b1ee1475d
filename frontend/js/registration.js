// Registration: paired fiducials in the image and the bone (robot) frame -> bone_T_image,
// FRE, per-fiducial residuals, the checks (outlier, swapped pair, units, configuration) and
// the expected error at the plan's entry and target (POST /api/registration); optionally
// refined with points digitized on the bone surface and stored on a plan.
// The image side can come from the planning view's fiducial mode (slices.js): those points are
// kept per scan in sessionStorage with the flagged_fiducials of their last registration, so the
// slices show the outlier too. No arithmetic on the points here: the server judges them.

import { api } from "./api.js";
import { clear, fmt, fmtVec, h, planName, say, table } from "./ui.js";

const EXAMPLE_IMAGE = "0.00 0.00 0.00\n8.00 0.00 1.00\n0.00 8.00 2.00\n8.00 8.00 6.00\n4.00 4.00 9.00";
const EXAMPLE_BONE = "12.51 -4.01 30.05\n19.44 -0.28 31.71\n8.60 2.55 33.12\n15.33 5.67 37.81\n13.78 -0.20 39.71";

const isNum = (s) => s !== "" && Number.isFinite(Number(s));
const PICKED_KEY = (scanId) => `bonedrill.fiducials.${scanId}`;

/** The image-frame fiducials picked on a scan's slices: {points, flagged} or null. */
export function loadPicked(scanId) {
  try {
    const v = JSON.parse(sessionStorage.getItem(PICKED_KEY(scanId)) || "null");
    if (!v || !Array.isArray(v.points)) return null;
    const points = v.points.filter((p) => Array.isArray(p) && p.length === 3 && p.every(Number.isFinite));
    const flagged = (Array.isArray(v.flagged) ? v.flagged : []).filter((i) => Number.isInteger(i) && i >= 0 && i < points.length);
    return { points, flagged };
  } catch {
    return null;
  }
}

export function savePicked(scanId, { points, flagged = [] }) {
  try {
    if (!points.length) sessionStorage.removeItem(PICKED_KEY(scanId));
    else sessionStorage.setItem(PICKED_KEY(scanId), JSON.stringify({ points, flagged }));
  } catch {
    /* storage full or off: the picks stay on the page only */
  }
}

const pointsText = (points) => points.map((p) => p.map((v) => v.toFixed(3)).join(" ")).join("\n");
const samePoints = (a, b) => a.length === b.length && a.every((p, i) => p.every((v, k) => Math.abs(v - b[i][k]) < 5e-4));

/**
 * Lines of "x y z" (spaces, commas, semicolons or tabs) -> [[x, y, z], ...]; throws with the line.
 * CSV files are accepted too: a header line before the first point is skipped, and a line
 * "label, x, y, z, ..." (a non-numeric first field, as in Slicer's markups files) gives x y z.
 */
export function parsePoints(text, what) {
  const points = [];
  text.split(/\r?\n/).forEach((line, i) => {
    const clean = line.replace(/#.*/, "").trim();
    if (!clean) return;
    const parts = clean.split(/[\s,;]+/).filter(Boolean);
    if (parts.length === 3 && parts.every(isNum)) {
      points.push(parts.map(Number));
      return;
    }
    if (parts.length >= 4 && !isNum(parts[0]) && parts.slice(1, 4).every(isNum)) {
      points.push(parts.slice(1, 4).map(Number));
      return;
    }
    if (points.length === 0 && !parts.some(isNum)) return; // a CSV header
    throw new Error(`${what}, line ${i + 1}: expected three numbers \u201cx y z\u201d, got \u201c${clean}\u201d`);
  });
  return points;
}

/** A file picker that puts the text of the chosen file into `textarea`. */
function fileInto(textarea, id, label) {
  const input = h("input", { type: "file", id, accept: ".csv,.txt,.fcsv,text/csv,text/plain", class: "file-small" });
  input.addEventListener("change", async () => {
    const file = input.files && input.files[0];
    if (file) textarea.value = await file.text();
    textarea.dispatchEvent(new Event("input"));
  });
  return h("label", { class: "hint", for: id }, label, " ", input);
}

/** FRE and expected TRE of a plan's stored registration, with the red mark when forced. */
export function registrationSummary(reg) {
  if (!reg) return "\u2014";
  const tre = reg.tre_mm ? `, expected error at the target ${fmt(reg.tre_mm.target, 2)} mm` : "";
  return h(
    "span",
    { class: reg.accepted_high_fre ? "bad" : null, id: "plan-registration" },
    `FRE ${fmt(reg.fre_mm, 3)} mm (${reg.n_fiducials ?? "?"} fiducials)${tre}`,
    reg.method && reg.method !== "paired-point" ? ` \u00b7 ${reg.method}` : "",
    reg.accepted_high_fre
      ? h("span", { class: "tag stop", title: "stored although FRE was above the limit" }, " FRE above the limit: accepted by hand ")
      : null,
  );
}

export async function registrationView(root, ctx) {
  const plans = await api("/api/plans");
  const imageText = h("textarea", { id: "fid-image", rows: 8, spellcheck: "false", placeholder: "x y z\nx y z\n\u2026" });
  const boneText = h("textarea", { id: "fid-bone", rows: 8, spellcheck: "false", placeholder: "x y z\nx y z\n\u2026" });
  const surfaceText = h("textarea", { id: "surface-bone", rows: 4, spellcheck: "false", placeholder: "optional: x y z of points digitized on the bone surface" });
  const planSel = h(
    "select",
    { id: "reg-plan" },
    h("option", { value: "" }, "(do not store)"),
    [...plans].reverse().map((p) => h("option", { value: p.id }, planName(p))),
  );
  const want = ctx.query.get("plan");
  if (want && plans.some((p) => p.id === want)) planSel.value = want;
  // fiducials picked on a scan's slices (slices.js, "Use for registration")
  const pickedScan = ctx.query.get("fiducials") === "slices" ? ctx.query.get("scan") : null;
  const picked = pickedScan ? loadPicked(pickedScan) : null;
  const pickedBox = h("div", { id: "reg-picked" });
  if (pickedScan && !picked) {
    pickedBox.append(h("p", { class: "msg warn" }, "No fiducials picked on that scan's slices are kept in this tab: pick them again on the slices."));
  }
  if (picked) imageText.value = pointsText(picked.points);
  const scanOfPlan = (id) => (plans.find((p) => p.id === id) || {}).scan_id;
  function showPicked(flaggedNow) {
    if (!picked) return;
    const flagged = new Set(flaggedNow ?? picked.flagged);
    // back to the plan's slices when the chosen plan is on that scan (its planes start at its entry)
    const onPlan = planSel.value && scanOfPlan(planSel.value) === pickedScan;
    const back = h("a", { href: onPlan ? `#/plans/${planSel.value}/slices` : `#/scans/${pickedScan}/slices`, id: "reg-picked-back" }, "Show them on the slices");
    clear(pickedBox, h("div", { class: "msg info", id: "reg-picked-info" },
      `${picked.points.length} image fiducials picked on the slices of scan ${pickedScan.slice(0, 8)}, filled in below in their order (F1 = line 1). `, back),
    h("ol", { id: "reg-picked-list", class: "small mono", "data-flagged": JSON.stringify([...flagged]) },
      picked.points.map((p, i) => h("li", { class: flagged.has(i) ? "bad outlier" : null },
        `F${i + 1} (${p.map((v) => fmt(v, 2)).join(", ")})`, flagged.has(i) ? " \u26a0 stands out" : ""))));
  }
  showPicked();
  planSel.addEventListener("change", () => showPicked());
  const acceptHigh = h("input", { type: "checkbox", id: "reg-accept-high" });
  const exampleOk = h("input", { type: "checkbox", id: "reg-example-ok" });
  const exampleNote = h(
    "div",
    { class: "msg warn", id: "reg-example-note", hidden: true },
    "Example points, not measured on a patient: they are not stored on a plan unless you tick ",
    h("label", { for: "reg-example-ok" }, exampleOk, " store the example on the plan anyway"),
    ".",
  );
  const isExample = () => imageText.value === EXAMPLE_IMAGE && boneText.value === EXAMPLE_BONE;
  const syncExample = () => {
    exampleNote.hidden = !isExample();
    if (!isExample()) exampleOk.checked = false;
  };
  imageText.addEventListener("input", syncExample);
  boneText.addEventListener("input", syncExample);
  const msg = h("div", { class: "msg", id: "reg-msg" });
  const result = h("div", { id: "reg-result" });
  const example = h("button", { type: "button", id: "reg-example" }, "Fill in an example");
  example.addEventListener("click", () => {
    imageText.value = EXAMPLE_IMAGE;
    boneText.value = EXAMPLE_BONE;
    syncExample();
  });
  const submit = h("button", { type: "submit", class: "primary", id: "reg-submit" }, "Register");
  const form = h(
    "form",
    { id: "reg-form", novalidate: true },
    h("div", { class: "grid grid-2" },
      h("div", { class: "field" }, h("label", { for: "fid-image" }, "Fiducials in the image frame (mm)"),
        h("span", { class: "hint" }, "one \u201cx y z\u201d per line, or picked on a scan\u2019s slices (\u201cClick adds a fiducial\u201d, then \u201cUse for registration\u201d)"), imageText,
        fileInto(imageText, "fid-image-file", "or a CSV file:")),
      h("div", { class: "field" }, h("label", { for: "fid-bone" }, "The same fiducials in the bone / robot frame (mm)"),
        h("span", { class: "hint" }, "same order, one \u201cx y z\u201d per line, pasted or uploaded as CSV"), boneText,
        fileInto(boneText, "fid-bone-file", "or a CSV file:"))),
    h("div", { class: "field section-gap" },
      h("label", { for: "surface-bone" }, "Surface points in the bone frame (mm), optional"),
      h("span", { class: "hint" }, "pointer tip positions on the exposed bone: refine by ICP against the plan's scan (needs a plan)"),
      surfaceText, fileInto(surfaceText, "surface-bone-file", "or a CSV file:")),
    h("div", { class: "form-row section-gap" },
      h("div", { class: "field" }, h("label", { for: "reg-plan" }, "Store the transform on plan"), planSel),
      h("label", { for: "reg-accept-high", class: "hint" }, acceptHigh, " store even if FRE is above the limit (the plan is marked)"),
      submit, example),
    exampleNote,
    msg,
  );

  /** The server's flagged fiducials go back to the slices, which highlight them. */
  function keepFlags(flagged) {
    savePicked(pickedScan, { points: picked.points, flagged });
    picked.flagged = flagged;
    showPicked(flagged);
  }

  form.addEventListener("submit", async (ev) => {
    ev.preventDefault();
    let image;
    let bone;
    let surface = [];
    try {
      image = parsePoints(imageText.value, "image fiducials");
      bone = parsePoints(boneText.value, "bone fiducials");
      surface = parsePoints(surfaceText.value, "surface points");
    } catch (exc) {
      say(msg, "error", exc.message);
      return;
    }
    const fromSlices = picked && samePoints(image, picked.points);
    if (fromSlices && planSel.value && scanOfPlan(planSel.value) !== pickedScan) {
      say(msg, "error", "These image fiducials were picked on another scan's slices than the chosen plan's scan: their coordinates mean nothing in that plan's image. Choose a plan on the same scan.");
      return;
    }
    if (image.length !== bone.length) {
      say(msg, "error", `${image.length} image fiducials but ${bone.length} bone fiducials: they must be paired.`);
      return;
    }
    const body = { image_points: image, bone_points: bone };
    const held = planSel.value && isExample() && !exampleOk.checked;
    if (planSel.value) body.plan_id = planSel.value;
    if (held) body.store = false; // judged against the plan, never stored without the tick
    if (acceptHigh.checked) body.accept_high_fre = true;
    if (surface.length) {
      if (!body.plan_id) {
        say(msg, "error", "Surface points are matched against a plan's scan: choose the plan to store on.");
        return;
      }
      body.surface_points = surface;
    }
    submit.disabled = true;
    try {
      const out = await api("/api/registration", { method: "POST", json: body });
      const warned = out.warnings.length > 0;
      const text = out.stored
        ? out.accepted_high_fre
          ? "Registered and stored on the plan, marked: FRE is above the limit."
          : warned ? "Registered and stored on the plan, with warnings: read them below." : "Registered and stored on the plan."
        : held
          ? "Example points registered, not stored on the plan (tick the box to store them)."
          : warned ? "Registered, with warnings: read them below." : "Registered.";
      say(msg, out.accepted_high_fre ? "error" : warned || held ? "warn" : "ok", text);
      clear(result, resultView(out, image, bone));
      if (fromSlices) keepFlags(out.flagged_fiducials);
    } catch (exc) {
      const why = exc.detail || exc.message;
      clear(result);
      if (body.plan_id && exc.status === 409) {
        // refused on the plan: show why, and the analysis of the same points without storing
        say(msg, "error", why);
        try {
          const judged = { ...body, store: false };
          const out = await api("/api/registration", { method: "POST", json: judged });
          clear(result, resultView(out, image, bone));
          if (fromSlices) keepFlags(out.flagged_fiducials);
        } catch {
          /* the refusal above says enough */
        }
      } else {
        say(msg, "error", `The registration was refused: ${why}`);
      }
    } finally {
      submit.disabled = false;
    }
  });

  clear(
    root,
    h("div", { class: "page-head" }, h("div", { class: "titles" }, h("h1", {}, "Registration"),
      h("div", { class: "sub" }, "Point-based rigid registration of the image to the bone (navigation / robot) frame."))),
    h("section", { class: "card", "aria-labelledby": "fid-h" }, h("h2", { id: "fid-h" }, "Paired fiducials"), pickedBox, form),
    result,
  );
}

function findingsView(out) {
  if (!out.warnings.length) return h("p", { class: "good small", id: "reg-warnings" }, "No warning: the checks found nothing wrong.");
  const refused = new Set(out.findings.filter((f) => f.severity === "refuse").map((f) => f.message));
  return h(
    "ul",
    { id: "reg-warnings", class: "warnings" },
    out.warnings.map((w) => h("li", { class: refused.has(w) ? "bad" : null }, w)),
  );
}

function resultView(out, image, bone) {
  const m = out.bone_T_image;
  const flagged = new Set(out.flagged_fiducials);
  const ref = out.refinement;
  return h(
    "div",
    { class: "grid grid-2" },
    h("section", { class: "card", "aria-labelledby": "fre-h" },
      h("h2", { id: "fre-h" }, "Fiducial registration error"),
      h("div", { class: "big-number", id: "reg-fre" }, `${fmt(out.fre_mm, 3)} mm`),
      h("p", { class: "muted small" }, "RMS distance between the bone fiducials and the transformed image fiducials. It is not the error at the target."),
      out.tre_mm
        ? h("div", { id: "reg-tre" },
            h("h3", {}, "Expected error at the plan"),
            h("p", {}, `Entry ${fmt(out.tre_mm.entry, 2)} mm, target `, h("strong", {}, `${fmt(out.tre_mm.target, 2)} mm`),
              ` RMS (95 % within ${fmt(out.tre_p95_mm.target, 2)} mm at the target).`),
            h("p", { class: "muted small" }, out.tre_sentence))
        : h("p", { class: "muted small" }, "Choose a plan to see the expected error at its entry and target."),
      h("h3", { class: "section-gap" }, "Checks"),
      findingsView(out),
      ref
        ? h("div", { id: "reg-refinement" },
            h("h3", { class: "section-gap" }, "Surface refinement (point-to-plane ICP)"),
            h("p", { class: ref.accepted ? "good" : "bad" }, ref.accepted ? "Accepted." : `Refused: ${ref.reason}`),
            h("p", { class: "small" },
              `Fitness ${fmt(100 * ref.fitness, 0)} % of ${ref.n_points} points, inlier RMSE ${fmt(ref.inlier_rmse_mm, 3)} mm, `
              + `point-to-plane ${fmt(ref.surface_rms_mm, 3)} mm; moves the entry ${fmt(ref.shift_mm.entry, 2)} mm and the target ${fmt(ref.shift_mm.target, 2)} mm`
              + (ref.accepted && ref.uncertainty_mm != null ? `; noise-only uncertainty of the refined plan ${fmt(ref.uncertainty_mm, 2)} mm.` : ".")))
        : null,
      out.stored ? h("p", {}, h("a", { href: `#/plans/${out.plan_id}` }, "Open the plan \u2192")) : null,
      h("h3", { class: "section-gap" }, "bone_T_image"),
      h("table", { class: "matrix", "aria-label": "bone_T_image, 4 by 4" },
        h("tbody", {}, m.map((row) => h("tr", {}, row.map((v) => h("td", {}, fmt(v, 4)))))))),
    h("section", { class: "card", "aria-labelledby": "res-h" },
      h("h2", { id: "res-h" }, "Residual per fiducial"),
      table(
        [{ label: "#" }, { label: "Image (mm)" }, { label: "Bone (mm)" }, { label: "Residual (mm)", num: true }, { label: "Left out (mm)", num: true }],
        out.residuals_mm.map((r, i) => [
          flagged.has(i) ? h("span", { class: "bad", title: "this fiducial stands out" }, `${i + 1} \u26a0`) : String(i + 1),
          h("span", { class: "mono" }, fmtVec(image[i], 2)),
          h("span", { class: "mono" }, fmtVec(bone[i], 2)),
          fmt(r, 3),
          out.leave_one_out_error_mm[i] == null ? "\u2014" : fmt(out.leave_one_out_error_mm[i], 3),
        ]),
        {
          caption: "Left out: the distance at the fiducial from where the others put it.",
          rowAttrs: (i) => (flagged.has(i) ? { class: "residual-row outlier", style: "background: var(--danger-bg)", "aria-label": `fiducial ${i + 1} stands out` } : { class: "residual-row" }),
        },
      )),
  );
}
