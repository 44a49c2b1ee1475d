// Registration: paired fiducials in the image and the bone (robot) frame -> bone_T_image,
// FRE and per-fiducial residuals (POST /api/registration), optionally stored on a plan.

import { api } from "./api.js";
import { clear, fmt, fmtVec, h, planName, say, table } from "./ui.js";

const EXAMPLE_IMAGE = "0.00 0.00 0.00\n8.00 0.00 1.00\n0.00 8.00 2.00\n8.00 8.00 6.00\n4.00 4.00 9.00";
const EXAMPLE_BONE = "12.51 -4.01 30.05\n19.44 -0.28 31.71\n8.60 2.55 33.12\n15.33 5.67 37.81\n13.78 -0.20 39.71";

/** Lines of "x y z" (spaces, commas, semicolons or tabs) -> [[x, y, z], ...]; throws with the line. */
export function parsePoints(text, what) {
  const points = [];
  text.split(/\r?\n/).forEach((line, i) => {
    const clean = line.replace(/#.*/, "").trim();
    if (!clean) return;
    const parts = clean.split(/[\s,;]+/).filter(Boolean);
    const nums = parts.map(Number);
    if (parts.length !== 3 || nums.some((v) => !Number.isFinite(v))) {
      throw new Error(`${what}, line ${i + 1}: expected three numbers \u201cx y z\u201d, got \u201c${clean}\u201d`);
    }
    points.push(nums);
  });
  return points;
}

export async function registrationView(root, ctx) {
  const plans = await api("/api/plans");
  const imageText = h("textarea", { id: "fid-image", rows: 8, spellcheck: "false", placeholder: "x y z\nx y z\n\u2026" });
  const boneText = h("textarea", { id: "fid-bone", rows: 8, spellcheck: "false", placeholder: "x y z\nx y z\n\u2026" });
  const planSel = h(
    "select",
    { id: "reg-plan" },
    h("option", { value: "" }, "(do not store)"),
    [...plans].reverse().map((p) => h("option", { value: p.id }, planName(p))),
  );
  const want = ctx.query.get("plan");
  if (want && plans.some((p) => p.id === want)) planSel.value = want;
  const msg = h("div", { class: "msg", id: "reg-msg" });
  const result = h("div", { id: "reg-result" });
  const example = h("button", { type: "button", id: "reg-example" }, "Fill in an example");
  example.addEventListener("click", () => {
    imageText.value = EXAMPLE_IMAGE;
    boneText.value = EXAMPLE_BONE;
  });
  const submit = h("button", { type: "submit", class: "primary", id: "reg-submit" }, "Register");
  const form = h(
    "form",
    { id: "reg-form", novalidate: true },
    h("div", { class: "grid grid-2" },
      h("div", { class: "field" }, h("label", { for: "fid-image" }, "Fiducials in the image frame (mm)"),
        h("span", { class: "hint" }, "one \u201cx y z\u201d per line"), imageText),
      h("div", { class: "field" }, h("label", { for: "fid-bone" }, "The same fiducials in the bone / robot frame (mm)"),
        h("span", { class: "hint" }, "same order, one \u201cx y z\u201d per line"), boneText)),
    h("div", { class: "form-row section-gap" },
      h("div", { class: "field" }, h("label", { for: "reg-plan" }, "Store the transform on plan"), planSel),
      submit, example),
    msg,
  );

  form.addEventListener("submit", async (ev) => {
    ev.preventDefault();
    let image;
    let bone;
    try {
      image = parsePoints(imageText.value, "image fiducials");
      bone = parsePoints(boneText.value, "bone fiducials");
    } catch (exc) {
      say(msg, "error", exc.message);
      return;
    }
    if (image.length !== bone.length) {
      say(msg, "error", `${image.length} image fiducials but ${bone.length} bone fiducials: they must be paired.`);
      return;
    }
    const body = { image_points: image, bone_points: bone };
    if (planSel.value) body.plan_id = planSel.value;
    submit.disabled = true;
    try {
      const out = await api("/api/registration", { method: "POST", json: body });
      say(msg, "ok", out.plan_id ? "Registered and stored on the plan." : "Registered.");
      clear(result, resultView(out, image, bone));
    } catch (exc) {
      say(msg, "error", `The registration was refused: ${exc.detail || exc.message}`);
      clear(result);
    } finally {
      submit.disabled = false;
    }
  });

  clear(
    root,
    h("div", { class: "page-head" }, h("div", { class: "titles" }, h("h1", {}, "Registration"),
      h("div", { class: "sub" }, "Point-based rigid registration of the image to the bone (navigation / robot) frame."))),
    h("section", { class: "card", "aria-labelledby": "fid-h" }, h("h2", { id: "fid-h" }, "Paired fiducials"), form),
    result,
  );
}

function resultView(out, image, bone) {
  const m = out.bone_T_image;
  return h(
    "div",
    { class: "grid grid-2" },
    h("section", { class: "card", "aria-labelledby": "fre-h" },
      h("h2", { id: "fre-h" }, "Fiducial registration error"),
      h("div", { class: "big-number", id: "reg-fre" }, `${fmt(out.fre_mm, 3)} mm`),
      h("p", { class: "muted small" }, "RMS distance between the bone fiducials and the transformed image fiducials."),
      out.plan_id ? h("p", {}, h("a", { href: `#/plans/${out.plan_id}` }, "Open the plan \u2192")) : null,
      h("h3", { class: "section-gap" }, "bone_T_image"),
      h("table", { class: "matrix", "aria-label": "bone_T_image, 4 by 4" },
        h("tbody", {}, m.map((row) => h("tr", {}, row.map((v) => h("td", {}, fmt(v, 4)))))))),
    h("section", { class: "card", "aria-labelledby": "res-h" },
      h("h2", { id: "res-h" }, "Residual per fiducial"),
      table(
        [{ label: "#" }, { label: "Image (mm)" }, { label: "Bone (mm)" }, { label: "Residual (mm)", num: true }],
        out.residuals_mm.map((r, i) => [String(i + 1), h("span", { class: "mono" }, fmtVec(image[i], 2)), h("span", { class: "mono" }, fmtVec(bone[i], 2)), fmt(r, 3)]),
        { rowAttrs: () => ({ class: "residual-row" }) },
      )),
  );
}
