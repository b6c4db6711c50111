// Face scans and synthesis: pick a scan, an exemplar per region, alpha, kappa, seed and scale;
// submit; follow the job and its tiles; compare the mesostructure-only and the synthesized
// previews side by side, and zoom into full-resolution pixels.

import { api, plainWords } from "../api.js";
import { add, badge, defList, fmtNumber, fmtTime, h, link, notice, progressBar, setProgress, setText, shortId } from "../ui.js";
import { openExr, openPng, ZoomViewer } from "../zoom.js";
import { REGIONS, emptyRow, syncRows } from "./common.js";
import { isFinished, jobActions } from "./jobs.js";
import { lazyImage, previewsByStem } from "./exemplars.js";

const SCALES = ["1", "2", "4", "8"];

// The request's defaults as the API states them (its OpenAPI document), so the form starts
// where a request without those fields would (kappa lives in SynthesisParams alone).
let requestDefaults = null;
async function synthesisDefaults() {
  if (!requestDefaults) {
    try {
      const doc = await (await fetch("/openapi.json")).json();
      requestDefaults = doc.components.schemas.SynthesisRequest.properties;
    } catch {
      requestDefaults = {};
    }
  }
  return requestDefaults;
}

export async function synthesisPage(ctx) {
  ctx.title("Scans & synthesis");
  const formStatus = h("div", { id: "synthesis-status", "aria-live": "assertive" });
  const scanBody = h("tbody");
  const moreScans = h("div");
  const regionsBox = h("div", { id: "region-exemplars" });
  let scans = [];
  let selected = null;
  // The exemplar lists are the newest 100 per region, narrowed on the server by subject.
  const exSubject = h("input", { id: "ex-subject", type: "text", size: "14", autocomplete: "off" });
  const exFilter = h("div", { class: "field-row" }, h("label", { for: "ex-subject" }, "only exemplars of subject"), exSubject,
    h("button", { type: "button", id: "ex-subject-apply", onclick: () => renderRegions().catch((err) => ctx.error(err)) }, "Show"),
    h("span", { class: "muted" }, " (empty: every subject; the lists hold the newest 100 per region)"));
  exSubject.addEventListener("keydown", (e) => {
    if (e.key === "Enter") {
      e.preventDefault();
      renderRegions().catch((err) => ctx.error(err));
    }
  });

  const renderRegions = async () => {
    regionsBox.replaceChildren();
    if (!selected) {
      regionsBox.append(notice("info", "Pick a scan first."));
      return;
    }
    const subject = exSubject.value.trim() || undefined;
    const regions = (selected.meta && Array.isArray(selected.meta.regions) && selected.meta.regions.length) ? selected.meta.regions : REGIONS;
    const [allExemplars, ...perRegion] = await Promise.all([
      api("/v1/exemplars", { query: { subject, limit: 100 }, signal: ctx.signal }),
      ...regions.map((r) => api("/v1/exemplars", { query: { region: r, subject, limit: 100 }, signal: ctx.signal }))]);
    regions.forEach((r, i) => {
      const id = `ex-${r}`;
      const own = perRegion[i].items;
      const others = allExemplars.items.filter((e) => e.region !== r);
      const label = (e) => `${e.region.replace(/_/g, " ")} · ${e.subject_id} · ${fmtNumber(e.pixel_size_um)} µm · ${e.width}×${e.height} · ${shortId(e.id)}`;
      const select = h("select", { id, name: r, "data-region": r },
        h("option", { value: "" }, "— none: upsample the scan here —"),
        own.length ? h("optgroup", { label: `${r.replace(/_/g, " ")} exemplars` }, ...own.map((e, k) => h("option", { value: e.id, selected: k === 0 }, label(e)))) : null,
        others.length ? h("optgroup", { label: "exemplars of other regions" }, ...others.map((e) => h("option", { value: e.id }, label(e)))) : null);
      regionsBox.append(h("div", { class: "field-row" }, h("label", { for: id }, r.replace(/_/g, " ")), select,
        own.length ? null : h("span", { class: "muted" }, ` no ${r.replace(/_/g, " ")} exemplar yet`)));
    });
  };

  // The API's default alpha for the scan: 1 where the import reconstructed its fine band from a
  // coarser normal map (meta.resolution_um: nothing of the scan to follow below that), else 0.5.
  const scanAlpha = (s) => (s && s.meta && s.meta.resolution_um ? "1" : "0.5");
  const scanRow = (s) => {
    const radio = h("input", { type: "radio", name: "scan", id: `scan-${s.id}`, value: s.id });
    radio.addEventListener("change", async () => {
      selected = s;
      alpha.value = alphaRange.value = scanAlpha(s);
      await renderRegions().catch((err) => ctx.error(err));
    });
    const tr = h("tr", {},
      h("td", {}, radio),
      h("th", { scope: "row" }, h("label", { for: `scan-${s.id}` }, s.name)),
      h("td", {}, s.subject_id || "—"), h("td", {}, `${s.width} × ${s.height}`), h("td", {}, `${fmtNumber(s.pixel_size_um)} µm`),
      h("td", {}, ((s.meta && s.meta.regions) || []).map((r) => r.replace(/_/g, " ")).join(", ")), h("td", {}, fmtTime(s.created_at)));
    tr.radio = radio;
    return tr;
  };
  const loadScans = async (cursor) => {
    const page = await api("/v1/scans", { query: { limit: 20, cursor }, signal: ctx.signal });
    const empty = scanBody.querySelector("tr.empty");
    if (empty) empty.remove();
    for (const s of page.items) {
      scans.push(s);
      scanBody.append(scanRow(s));
    }
    if (!scans.length) emptyRow(scanBody, 7, "No face scans yet: upload one below.");
    moreScans.replaceChildren();
    if (page.next_cursor) {
      const b = h("button", { type: "button", id: "more-scans" }, "More scans");
      b.addEventListener("click", () => loadScans(page.next_cursor).catch((err) => ctx.error(err)));
      moreScans.append(b);
    }
  };
  await loadScans();
  const want = ctx.query.get("scan");
  const initial = scans.find((s) => s.id === want) || scans[0];
  if (initial) {
    selected = initial;
    scanBody.querySelector(`#scan-${CSS.escape(initial.id)}`).checked = true;
  }
  await renderRegions();

  const alpha = h("input", { id: "alpha", name: "alpha", type: "number", min: "0", max: "1", step: "0.05", value: "0.5", required: "" });
  const alphaRange = h("input", { id: "alpha-range", type: "range", min: "0", max: "1", step: "0.05", value: "0.5", "aria-label": "alpha slider" });
  alphaRange.addEventListener("input", () => { alpha.value = alphaRange.value; });
  alpha.addEventListener("input", () => { alphaRange.value = alpha.value; });
  alpha.value = alphaRange.value = scanAlpha(selected);
  const kappaDefault = (await synthesisDefaults()).kappa?.default;
  const kappa = h("input", { id: "kappa", name: "kappa", type: "number", min: "0", max: "100", step: "0.1", value: kappaDefault === undefined ? "" : String(kappaDefault), required: "" });
  const seed = h("input", { id: "seed", name: "seed", type: "number", min: "0", step: "1", value: "0", required: "" });
  const scale = h("select", { id: "scale", name: "scale" }, ...SCALES.map((s) => h("option", { value: s, selected: s === "4" }, `${s}×`)));
  const submit = h("button", { type: "submit", class: "primary", id: "synthesis-submit" }, "Start synthesis");
  const form = h("form", { id: "synthesis-form", class: "card", novalidate: "" },
    h("h2", {}, "New synthesis"),
    h("fieldset", {}, h("legend", {}, "1. Face scan"),
      h("div", { class: "table-wrap" }, h("table", { class: "data", id: "scans-table" },
        h("caption", {}, "Face scans, newest first"),
        h("thead", {}, h("tr", {}, ...["Pick", "Name", "Subject", "Size", "Pitch", "Regions", "Uploaded"].map((t) => h("th", { scope: "col" }, t)))),
        scanBody)), moreScans),
    h("fieldset", {}, h("legend", {}, "2. An exemplar per region"), exFilter, regionsBox),
    h("fieldset", { class: "params" }, h("legend", {}, "3. Parameters"),
      h("div", { class: "field-row" }, h("label", { for: "alpha" }, "alpha"), alpha, alphaRange,
        h("span", { class: "muted" }, " weight of the exemplar's own neighbourhoods against the scan's (1 ignores the mesostructure)")),
      h("div", { class: "field-row" }, h("label", { for: "kappa" }, "kappa"), kappa, h("span", { class: "muted" }, " coherence: larger keeps larger pieces of the exemplar together")),
      h("div", { class: "field-row" }, h("label", { for: "seed" }, "seed"), seed, h("span", { class: "muted" }, " the same seed gives the same result")),
      h("div", { class: "field-row" }, h("label", { for: "scale" }, "output scale"), scale, h("span", { class: "muted" }, " output size over the scan's size"))),
    formStatus,
    h("div", { class: "actions" }, submit));
  form.addEventListener("submit", async (e) => {
    e.preventDefault();
    formStatus.replaceChildren();
    for (const el of form.querySelectorAll("[aria-invalid]")) el.removeAttribute("aria-invalid");
    if (!selected) {
      formStatus.append(notice("error", "Pick a face scan first (upload one below if there is none)."));
      return;
    }
    const exemplars = {};
    for (const sel of regionsBox.querySelectorAll("select")) if (sel.value) exemplars[sel.dataset.region] = sel.value;
    if (!Object.keys(exemplars).length) {
      formStatus.append(notice("error", "Pick an exemplar for at least one region."));
      return;
    }
    const body = { scan_id: selected.id, exemplars, alpha: Number(alpha.value), kappa: Number(kappa.value), seed: Number(seed.value), scale: Number(scale.value) };
    for (const [k, v] of Object.entries({ alpha: body.alpha, kappa: body.kappa, seed: body.seed })) {
      if (!Number.isFinite(v)) {
        formStatus.append(notice("error", `${k} must be a number.`));
        form.querySelector(`#${k}`).setAttribute("aria-invalid", "true");
        return;
      }
    }
    submit.disabled = true;
    try {
      const job = await api("/v1/synthesis", { method: "POST", json: body, signal: ctx.signal });
      ctx.navigate(`#/synthesis/${job.id}`);
    } catch (err) {
      formStatus.append(notice("error", plainWords(err)));
      for (const fe of (err.problem && err.problem.errors) || []) {
        const f = String(fe.field || "").replace(/^body\./, "");
        const target = f.startsWith("exemplars.") ? regionsBox.querySelector(`#ex-${CSS.escape(f.split(".")[1])}`) : form.querySelector(`#${CSS.escape(f)}`);
        if (target) target.setAttribute("aria-invalid", "true");
      }
    } finally {
      submit.disabled = false;
    }
  });

  const recentBody = h("tbody");
  const recent = h("section", { class: "card", "aria-labelledby": "recent-h" }, h("h2", { id: "recent-h" }, "Recent syntheses"),
    h("div", { class: "table-wrap" }, h("table", { class: "data", id: "recent-synthesis" },
      h("caption", {}, "The latest synthesis jobs, live"),
      h("thead", {}, h("tr", {}, ...["Job", "State", "Progress", "Message", "Created"].map((t) => h("th", { scope: "col" }, t)))),
      recentBody)), h("p", {}, link("#/jobs?kind=synthesis", "All synthesis jobs")));
  const loadRecent = async () => {
    const page = await api("/v1/jobs", { query: { kind: "synthesis", limit: 10 }, signal: ctx.signal });
    const empty = recentBody.querySelector("tr.empty");
    if (empty) empty.remove();
    syncRows(recentBody, page.items, (j) => {
      const tr = h("tr", {}, h("td", {}, link(`#/synthesis/${j.id}`, shortId(j.id), { class: "mono" })), h("td"), h("td", {}, progressBar(j.progress, `progress of synthesis ${shortId(j.id)}`)), h("td"), h("td"));
      return tr;
    }, (tr, j) => {
      const [, st, pr, msg, cr] = tr.children;
      if (st.dataset.v !== j.state) { st.replaceChildren(badge(j.state)); st.dataset.v = j.state; }
      setProgress(pr.firstElementChild, j.progress);
      setText(msg, j.error || j.message);
      setText(cr, fmtTime(j.created_at));
    });
    if (!page.items.length) emptyRow(recentBody, 5, "No synthesis yet.");
  };
  await loadRecent();

  add(ctx.main, 
    h("h1", {}, "Scans & synthesis"),
    h("p", { class: "lede" }, "Synthesize a face's microgeometry from its scanned mesostructure and measured exemplars (constrained image analogies, one exemplar per region)."),
    form,
    ctx.can("operate") ? uploadScanForm(ctx) : null,
    recent,
  );
  ctx.every(2000, loadRecent);
}

function uploadScanForm(ctx) {
  const status = h("div", { "aria-live": "assertive" });
  const field = (id, label, input, help) => h("div", { class: "field-row" }, h("label", { for: id }, label), input, help ? h("span", { class: "muted" }, ` ${help}`) : null);
  const name = h("input", { id: "scan-name", name: "name", type: "text", required: "", size: "30" });
  const subject = h("input", { id: "scan-subject", name: "subject_id", type: "text", size: "16" });
  const disp = h("input", { id: "scan-displacement", name: "displacement", type: "file", accept: ".exr", required: "" });
  const mask = h("input", { id: "scan-mask", name: "mask", type: "file", accept: ".png", required: "" });
  const spec = h("input", { id: "scan-specular", name: "specular_albedo", type: "file", accept: ".exr" });
  const pitch = h("input", { id: "scan-pitch", name: "pixel_size_um", type: "number", min: "0", step: "any", size: "8" });
  const submit = h("button", { type: "submit" }, "Upload scan");
  const form = h("form", { id: "scan-upload" },
    field("scan-name", "Name", name), field("scan-subject", "Subject", subject, "optional"),
    field("scan-displacement", "Displacement (EXR, µm)", disp), field("scan-mask", "Region mask (PNG, labels 0–6)", mask),
    field("scan-specular", "Specular albedo (EXR)", spec, "optional"), field("scan-pitch", "Pixel pitch (µm)", pitch, "only if the EXR does not carry it"),
    status, h("div", { class: "actions" }, submit));
  form.addEventListener("submit", async (e) => {
    e.preventDefault();
    status.replaceChildren();
    if (!name.value.trim() || !disp.files.length || !mask.files.length) {
      status.append(notice("error", "A scan needs a name, a displacement EXR and a region mask PNG."));
      return;
    }
    const fd = new FormData();
    fd.append("name", name.value.trim());
    if (subject.value.trim()) fd.append("subject_id", subject.value.trim());
    fd.append("displacement", disp.files[0]);
    fd.append("mask", mask.files[0]);
    if (spec.files.length) fd.append("specular_albedo", spec.files[0]);
    if (pitch.value) fd.append("pixel_size_um", pitch.value);
    submit.disabled = true;
    try {
      const scan = await api("/v1/scans", { method: "POST", body: fd, signal: ctx.signal });
      ctx.setQuery({ scan: scan.id });
    } catch (err) {
      status.append(notice("error", plainWords(err)));
    } finally {
      submit.disabled = false;
    }
  });
  return h("details", { class: "card" }, h("summary", {}, "Upload a face scan"), form);
}

// --- one synthesis -------------------------------------------------------------------------

// The comparison strips services/preview.py writes (issue 5), captioned with the paper's figures.
const STRIPS = {
  compare_meso_vs_synthesized: "Mesostructure only (left) against synthesized microstructure (right), one exposure for both (Graham et al. 2013, Fig. 8)",
  compare_brdf_scales: "The mesostructure under the meso-scale BRDF against the microgeometry under the micro-scale BRDF (Fig. 10)",
  compare_constrained_vs_unconstrained: "Constrained against unconstrained synthesis (Fig. 9)",
};
const isStrip = (p) => p.stem in STRIPS || /^compare_|_vs_|strip/i.test(p.stem);

/** Sort a job's previews {name: id}: comparison strips; a mesostructure-only and a synthesized
 * render for the two panels (by name: "meso...", "synth..."/"micro...", else the renders). */
export function comparePreviews(named) {
  const all = [...previewsByStem(named).values()];
  const strips = all.filter(isStrip).sort((a, b) => (a.stem in STRIPS ? Object.keys(STRIPS).indexOf(a.stem) : 9) - (b.stem in STRIPS ? Object.keys(STRIPS).indexOf(b.stem) : 9));
  const rest = all.filter((p) => !isStrip(p));
  const meso = rest.find((p) => /meso/i.test(p.stem));
  const synth = rest.find((p) => p !== meso && /synth|micro/i.test(p.stem)) ||
    rest.find((p) => p !== meso && p.render && /parallel/i.test(p.stem)) || rest.find((p) => p !== meso && p.render) ||
    rest.find((p) => p !== meso && /displacement/.test(p.stem)) || rest.find((p) => p !== meso);
  const other = rest.find((p) => p !== synth && p.render) || rest.find((p) => p !== synth);
  return { all, rest, meso, synth, other, strips };
}

export async function synthesisJobPage(ctx) {
  const [id] = ctx.params;
  let job = await api(`/v1/jobs/${id}`, { signal: ctx.signal });
  ctx.title(`Synthesis ${shortId(id)}`);
  if (job.kind !== "synthesis") {
    add(ctx.main, h("h1", {}, `Job ${shortId(id)} is not a synthesis`),
      h("p", {}, `It is a ${job.kind} job. `, link(`#/jobs/${id}`, "Open it on the jobs page"), "."));
    return;
  }
  const p = job.params || {};
  const [scan, exemplars] = await Promise.all([
    api(`/v1/scans/${p.scan_id}`, { signal: ctx.signal }).catch(() => null),
    Promise.all(Object.entries(p.exemplars || {}).map(([r, eid]) => api(`/v1/exemplars/${eid}`, { signal: ctx.signal }).then((e) => [r, e], () => [r, { id: eid }]))),
  ]);
  const head = h("p", { class: "job-head" });
  const bar = progressBar(job.progress, "synthesis progress");
  const message = h("p", { class: "job-message", id: "synthesis-message", "aria-live": "polite" });
  const tiles = h("p", { id: "synthesis-tiles" });
  const status = h("div", { class: "action-status", "aria-live": "polite" });
  const actions = h("span");
  const compare = h("section", { class: "card", "aria-labelledby": "compare-h", id: "compare" },
    h("h2", { id: "compare-h" }, "Mesostructure only against synthesized microstructure"));
  const compareBody = h("div", {}, notice("info", "The previews appear here when the synthesis and its render have finished."));
  compare.append(compareBody);
  const zoomBox = h("section", { class: "card", "aria-labelledby": "szoom-h", id: "zoom-section", hidden: true },
    h("h2", { id: "szoom-h" }, "Zoom: full-resolution pixels"));
  const zoomRoot = h("div");
  zoomBox.append(zoomRoot);
  const faceBox = h("section", { class: "card", "aria-labelledby": "face-h", id: "face-renders" },
    h("h2", { id: "face-h" }, "Face renders (Mitsuba 3)"));
  const faceBody = h("div", {}, notice("info", "No face renders yet."));
  faceBox.append(faceBody);
  add(ctx.main, 
    h("nav", { class: "crumbs", "aria-label": "breadcrumb" }, link("#/synthesis", "Scans & synthesis"), " / ", shortId(id)),
    h("h1", {}, "Synthesis ", h("span", { class: "mono" }, shortId(id))),
    head, h("div", { class: "job-progress" }, bar, actions), message, tiles, status,
    h("section", { class: "card", "aria-labelledby": "sparams-h" }, h("h2", { id: "sparams-h" }, "Inputs"),
      defList([
        ["Scan", scan ? `${scan.name} (${scan.width} × ${scan.height}, ${fmtNumber(scan.pixel_size_um)} µm)` : shortId(p.scan_id)],
        ["Exemplars", h("ul", { class: "plain" }, ...exemplars.map(([r, e]) => h("li", {}, `${r.replace(/_/g, " ")}: `,
          link(`#/exemplars/${e.id}`, e.subject_id ? `${e.region} · ${e.subject_id}` : shortId(e.id)))))],
        ["alpha", fmtNumber(p.alpha)], ["kappa", fmtNumber(p.kappa)], ["seed", String(p.seed)], ["Output scale", `${p.scale}×`],
        ["Job", link(`#/jobs/${id}`, "details, timings and log")],
      ])),
    compare,
    zoomBox,
    faceBox,
  );
  let lastFace = null;
  let lastKey = null;
  let lastState = null;
  let finishedAt = null;
  const render = async () => {
    job = await api(`/v1/jobs/${id}`, { signal: ctx.signal });
    head.replaceChildren(badge(job.state), job.cancel_requested && !isFinished(job) ? h("span", { class: "muted" }, " cancel requested") : "");
    setProgress(bar, job.progress);
    setText(message, job.error ? `Error: ${job.error}` : job.message || "");
    const key = `${job.state}|${job.cancel_requested}`;
    if (key !== lastState) {
      actions.replaceChildren(jobActions(ctx, job, render, status));
      lastState = key;
    }
    if (job.children.length) {
      const kids = await api("/v1/jobs", { query: { parent: id, limit: 200 }, signal: ctx.signal });
      const t = kids.items.filter((k) => k.kind === "synthesis_tile");
      const done = t.filter((k) => k.state === "succeeded").length;
      const running = t.filter((k) => k.state === "running").length;
      setText(tiles, `${t.length} tiles: ${done} done, ${running} running` + (kids.items.some((k) => k.kind === "synthesis_stitch") ? "; stitching" : ""));
    }
    const r = job.result || {};
    const named = { ...(r.artifacts || {}), ...(r.previews || {}) };
    const k = JSON.stringify(Object.values(named).sort());
    if (k !== lastKey && Object.keys(named).length) {
      lastKey = k;
      renderCompare(ctx, compareBody, zoomBox, zoomRoot, named, scan, job);
    }
    const faceKey = `${job.state}|${JSON.stringify(r.face_renders || {})}`;
    if (faceKey !== lastFace) {
      lastFace = faceKey;
      renderFace(ctx, faceBody, job, r.face_renders || {});
    }
    if (isFinished(job) && !finishedAt) finishedAt = Date.now();
  };
  await render();
  // Keep looking a while after the end: the render job adds its previews to the result.
  ctx.every(() => (!isFinished(job) ? 1000 : 2000), async () => {
    if (finishedAt && Date.now() - finishedAt > 10 * 60 * 1000) return;
    await render();
  });
}

function renderCompare(ctx, body, zoomBox, zoomRoot, named, scan, job) {
  const { all, rest, meso, synth, other, strips } = comparePreviews(named);
  body.replaceChildren();
  if (!all.length) {
    body.append(notice("info", "No previews yet: the render job adds them when it finishes."));
  } else {
    for (const strip of strips) {
      body.append(h("figure", { class: "compare-strip", "data-stem": strip.stem },
        lazyImage(strip.full, `comparison: ${strip.stem.replace(/_/g, " ")}`, "strip-img"),
        h("figcaption", {}, STRIPS[strip.stem] || `Comparison: ${strip.stem.replace(/_/g, " ")}`)));
    }
    const panel = (title, initial, idp) => {
      const img = h("div", { class: "compare-img" });
      const sel = h("select", { id: `${idp}-pick` }, ...rest.map((p, i) => h("option", { value: String(i), selected: p === initial }, p.stem.replace(/_/g, " "))));
      const show = () => {
        const p = rest[Number(sel.value)];
        img.replaceChildren(lazyImage(p.thumb, `${title}: ${p.stem.replace(/_/g, " ")}`, "compare-thumb"));
      };
      sel.addEventListener("change", show);
      if (initial) show();
      else img.append(h("div", { class: "compare-thumb missing" }, "no such preview yet"));
      return h("figure", { class: "compare-panel", id: idp }, img,
        h("figcaption", {}, h("strong", {}, title), " ", h("label", { for: `${idp}-pick`, class: "inline" }, "preview "), sel));
    };
    if (rest.length) {
      // Separate mesostructure-only and synthesized renders side by side where there are
      // both; otherwise any two previews of the result (the strip above has the meso render).
      body.append(meso
        ? h("div", { class: "compare-row" }, panel("Mesostructure only", meso, "compare-meso"), panel("Synthesized microstructure", synth, "compare-synth"))
        : h("div", { class: "compare-row" }, panel("Synthesized", synth, "compare-meso"), panel("Synthesized, another view", other, "compare-synth")));
    }
  }
  // Zoom: the displacements themselves where both exist (EXR, byte ranges), else the
  // largest previews (PNG).
  const left = [], right = [];
  const scanDisp = scan && scan.maps && scan.maps.displacement;
  const synthDisp = named["displacement.exr"];
  if (scanDisp && synthDisp) left.push({ label: "scan displacement (EXR, byte ranges)", open: () => openExr(scanDisp, "scan displacement") });
  if (meso) left.push({ label: `${meso.stem.replace(/_/g, " ")} (PNG preview)`, open: () => openPng(meso.full, meso.stem.replace(/_/g, " ")) });
  if (synthDisp) right.push({ label: "synthesized displacement (EXR, byte ranges)", open: () => openExr(synthDisp, "synthesized displacement") });
  if (synth) right.push({ label: `${synth.stem.replace(/_/g, " ")} (PNG preview)`, open: () => openPng(synth.full, synth.stem.replace(/_/g, " ")) });
  for (const p of rest) {
    if (p !== meso && p !== synth) {
      const o = { label: `${p.stem.replace(/_/g, " ")} (PNG preview)`, open: () => openPng(p.full, p.stem.replace(/_/g, " ")) };
      left.push(o);
      right.push(o);
    }
  }
  if (!right.length || job.state !== "succeeded") {
    zoomBox.hidden = true;
    return;
  }
  if (!left.length) left.push(...right);
  zoomBox.hidden = false;
  new ZoomViewer(zoomRoot, {
    panels: [
      { title: "Mesostructure only", options: left, initial: 0 },
      { title: "Synthesized", options: right, initial: 0 },
    ],
  });
}

// The paper's face figures, rendered by a render job with ``face: true`` (services/render/face.py):
// each figure's PNG (panels side by side under one exposure) with its EXR, and the panels in the
// zoom at 1:1.
export const FACE_FIGURES = {
  fig08_meso_vs_synthesized: ["Fig. 8", "Mesostructure only against synthesized microstructure", { meso: "mesostructure only", synth: "synthesized" }],
  fig09_alpha: ["Fig. 9", "alpha 1.0 (the exemplar alone) against this synthesis' alpha", { alpha1: "alpha 1.0", synth: "this synthesis" }],
  fig10_brdf_scales: ["Fig. 10", "Meso-scale BRDF on the mesostructure against the micro-scale BRDF on the microstructure", { meso_wide: "meso-scale BRDF", synth: "micro-scale BRDF" }],
  fig12_face: ["Fig. 12", "The full face, parallel polarized (specular + diffuse) and cross polarized (diffuse)", { synth: "parallel polarized", cross: "cross polarized" }],
};

/** The face figures of ``named`` ({"face/<stem>.png": id, ...}): [{stem, num, caption, png, exr, panels: [{key, label, png}]}]. */
export function faceFigures(named) {
  const out = [];
  for (const [stem, [num, caption, panels]] of Object.entries(FACE_FIGURES)) {
    const png = named[`face/${stem}.png`];
    if (!png) continue;
    out.push({ stem, num, caption, png, exr: named[`face/${stem}.exr`],
      panels: Object.entries(panels).filter(([k]) => named[`face/${stem}_${k}.png`]).map(([key, label]) => ({ key, label, png: named[`face/${stem}_${key}.png`] })) });
  }
  return out;
}

function renderFace(ctx, body, job, named) {
  const figs = faceFigures(named);
  body.replaceChildren();
  const status = h("div", { class: "action-status", id: "face-status", "aria-live": "polite" });
  if (!figs.length) {
    body.append(notice("info", job.state === "succeeded"
      ? "No face renders yet. They need a scan imported as mesh + maps; a render takes a few minutes per figure at 1024 × 1024."
      : "The face renders can be made when the synthesis has finished."));
  }
  if (job.state === "succeeded") {
    const width = h("select", { id: "face-width" }, ...["256", "512", "1024", "2048"].map((v) => h("option", { value: v, selected: v === "1024" }, `${v} px`)));
    const spp = h("select", { id: "face-spp" }, ...["4", "16", "64"].map((v) => h("option", { value: v, selected: v === "16" }, `${v} spp`)));
    const compare = h("input", { id: "face-compare", type: "text", size: "34", autocomplete: "off", placeholder: "empty: the render queues one" });
    const go = h("button", { type: "button", id: "face-render", onclick: async () => {
      go.disabled = true;
      try {
        const json = { job_id: job.id, face: true, face_width: Number(width.value), face_spp: Number(spp.value) };
        if (compare.value.trim()) json.compare_job_id = compare.value.trim();
        const made = await api("/v1/renders", { method: "POST", json, signal: ctx.signal });
        status.replaceChildren(notice("ok", h("span", {}, "Face render queued: ", link(`#/jobs/${made.id}`, `job ${shortId(made.id)}`), ". The figures appear here when it finishes.")));
      } catch (err) {
        status.replaceChildren(notice("error", plainWords(err)));
      } finally {
        go.disabled = false;
      }
    } }, figs.length ? "Render the face figures again" : "Render the face figures");
    body.append(h("div", { class: "field-row" },
      h("label", { for: "face-width" }, "panel size"), width, h("label", { for: "face-spp" }, "samples"), spp,
      h("label", { for: "face-compare" }, "alpha 1.0 synthesis for Fig. 9"), compare, go), status);
  }
  for (const f of figs) {
    body.append(h("figure", { class: "compare-strip", "data-stem": f.stem },
      lazyImage(f.png, `${f.num}: ${f.caption}`, "strip-img"),
      h("figcaption", {}, h("strong", {}, `${f.num}. `), f.caption,
        f.exr ? h("span", { class: "muted" }, " · linear HDR: ", h("a", { href: "#", "data-artifact": f.exr, onclick: (e) => { e.preventDefault(); downloadExr(f.exr, `${f.stem}.exr`).catch((err) => ctx.error(err)); } }, `${f.stem}.exr`)) : "")));
  }
  const options = figs.flatMap((f) => f.panels.map((p) => ({ label: `${f.num}: ${p.label}`, open: () => openPng(p.png, `${f.num} ${p.label}`) })));
  if (options.length) {
    const zoom = h("div", { id: "face-zoom" });
    body.append(h("h3", {}, "Zoom: the face renders' own pixels"), zoom);
    const right = Math.min(1, options.length - 1);
    new ZoomViewer(zoom, { panels: [
      { title: "Left", options, initial: 0 },
      { title: "Right", options, initial: right },
    ] });
  }
}

async function downloadExr(id, name) {
  const { artifactBlob } = await import("../api.js");
  const url = URL.createObjectURL(await artifactBlob(id));
  const a = h("a", { href: url, download: name });
  document.body.append(a);
  a.click();
  a.remove();
  setTimeout(() => URL.revokeObjectURL(url), 10000);
}
