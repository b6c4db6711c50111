// Exemplars: a grid of thumbnails (previews fetched with the token, lazily, as they scroll
// into view) with subject, region, pitch and the fitted BRDF lobes as in Table 1 of Graham et
// al. 2013 (m1, m2, w); one exemplar's maps side by side, with the zoom, and its check against
// the photographs (Figs. 4, 5): per condition photograph / render / difference side by side
// with the residual over the camera noise (GET /v1/exemplars/{id}/check).

import { api, artifactURL, downloadArtifact, plainWords } from "../api.js";
import { add, defList, fmtNumber, fmtTime, h, jsonBlock, link, notice, shortId } from "../ui.js";
import { openExr, openPng, ZoomViewer } from "../zoom.js";
import { REGIONS, filterForm, filtersFromQuery, pager } from "./common.js";

const PAGE = 24;

// The maps of an exemplar folder (SPEC section 5), in the order they are shown.
export const MAPS = [
  ["normals", "Specular normals"],
  ["diffuse_normals", "Diffuse normals"],
  ["displacement", "Displacement"],
  ["specular_albedo", "Specular albedo"],
  ["diffuse_albedo", "Diffuse albedo"],
  ["single_scatter_albedo", "Single-scattering albedo"],
];

/** The name without folder, ``_4k`` and extension: "previews/normals_4k.png" -> "normals". */
export function stem(name) {
  return name.split("/").pop().replace(/\.(png|jpe?g|exr)$/i, "").replace(/_4k$/i, "");
}

/** Preview images of an artifact map {name: id}: {stem: {thumb, full, name}}, renders apart. */
export function previewsByStem(named) {
  const out = new Map();
  for (const [name, id] of Object.entries(named || {})) {
    if (typeof id !== "string" || !/\.(png|jpe?g)$/i.test(name)) continue;
    const s = stem(name);
    const render = /^renders\//.test(name) || /render/i.test(s);
    const key = render ? `render:${s}` : s;
    const entry = out.get(key) || { stem: s, render, names: [] };
    if (/_4k\.(png|jpe?g)$/i.test(name)) entry.full = id;
    else entry.thumb = id;
    entry.names.push(name);
    out.set(key, entry);
  }
  for (const e of out.values()) {
    if (!e.thumb) e.thumb = e.full;
    if (!e.full) e.full = e.thumb;
  }
  return out;
}

/** The preview that best stands for an exemplar in a grid. */
export function pickThumb(previews) {
  const by = previewsByStem(previews);
  // A render shows the microgeometry best: parallel-polarized (with the specular) first.
  const order = [
    (e) => e.render && /parallel/i.test(e.stem) && !/compar|strip|vs/i.test(e.stem),
    (e) => e.render && !/cross|compar|strip|vs/i.test(e.stem),
    (e) => e.render && !/compar|strip|vs/i.test(e.stem),
    (e) => e.stem === "displacement",
    (e) => e.stem === "normals",
    (e) => e.stem === "specular_albedo",
    () => true,
  ];
  for (const test of order) for (const e of by.values()) if (test(e)) return e;
  return null;
}

/** m1, m2, w from brdf.json ({"lobes": [{"m", "weight"}, ...]}): w is the first lobe's weight. */
export function lobes(brdf) {
  const ls = (brdf && Array.isArray(brdf.lobes)) ? brdf.lobes : [];
  return { m1: ls[0] ? ls[0].m : null, m2: ls[1] ? ls[1].m : null, w: ls[0] ? ls[0].weight : null, eta: brdf && brdf.eta, residual: brdf && brdf.residual };
}

/** An <img> that fetches its artifact (with the token) when it comes near the viewport. */
export function lazyImage(id, alt, cls = "thumb") {
  const img = h("img", { alt, class: cls, decoding: "async", width: "256", height: "256" });
  if (!id) {
    img.classList.add("missing");
    return h("div", { class: `${cls} missing`, role: "img", "aria-label": `${alt} (no preview yet)` }, "no preview yet");
  }
  img.dataset.artifact = id;
  observer().observe(img);
  return img;
}

let io = null;
function observer() {
  if (io) return io;
  io = new IntersectionObserver((entries) => {
    for (const e of entries) {
      if (!e.isIntersecting) continue;
      io.unobserve(e.target);
      loadInto(e.target);
    }
  }, { rootMargin: "400px" });
  return io;
}

export async function loadInto(img) {
  const id = img.dataset.artifact;
  try {
    img.src = await artifactURL(id);
    img.removeAttribute("width");
    img.removeAttribute("height");
  } catch (err) {
    img.alt = `${img.alt} (could not load: ${plainWords(err)})`;
    img.classList.add("broken");
  }
}

export function brdfTable(rows, caption, id) {
  return h("table", { class: "data brdf", id },
    h("caption", {}, caption),
    h("thead", {}, h("tr", {},
      h("th", { scope: "col" }, "Region"), h("th", { scope: "col" }, "Subject"),
      h("th", { scope: "col", title: "RMS slope of the first lobe" }, "m", h("sub", {}, "1")),
      h("th", { scope: "col", title: "RMS slope of the second lobe" }, "m", h("sub", {}, "2")),
      h("th", { scope: "col", title: "weight of the first lobe (the second has 1 − w)" }, "w"),
      h("th", { scope: "col" }, "residual"))),
    h("tbody", {}, ...rows.map((e) => {
      const l = lobes(e.brdf);
      return h("tr", {},
        h("th", { scope: "row" }, e.href ? link(e.href, e.region.replace(/_/g, " ")) : e.region.replace(/_/g, " ")),
        h("td", {}, e.subject_id), h("td", { class: "num" }, fmtNumber(l.m1)), h("td", { class: "num" }, fmtNumber(l.m2)),
        h("td", { class: "num" }, fmtNumber(l.w)), h("td", { class: "num" }, fmtNumber(l.residual, 2)));
    })));
}

// The images of one checked frame, in the order they are shown (services/check_report.py).
export const CHECK_IMAGES = [
  ["photograph", "Photograph"],
  ["render", "Render"],
  ["difference", "Difference (render − photograph)"],
];

const CONDITION_LABELS = {
  full_on: "Full on", gradient_x: "Gradient x", gradient_y: "Gradient y", gradient_z: "Gradient z",
  gradient_x_inv: "Gradient x complement", gradient_y_inv: "Gradient y complement",
  gradient_z_inv: "Gradient z complement", point: "Point flash",
};

export function conditionLabel(c) {
  return CONDITION_LABELS[c] || String(c).replace(/_/g, " ");
}

/** One checked frame's rows: [label, residual] for its frames and its polarization difference. */
export function checkRows(cond) {
  const rows = (cond.frames || []).map((f) => [`${f.polarization}`, f]);
  if (cond.polarization_difference) rows.push(["parallel − cross", cond.polarization_difference]);
  return rows;
}

function verdictText(check) {
  const bound = fmtNumber(check.within_noise_bound);
  if (check.verdict === "within_noise") return `Within the camera noise in every condition (residual RMS at most ${bound} × the noise expected).`;
  if (check.verdict === "outside_noise") return `Outside the camera noise in: ${check.outside.map(conditionLabel).join(", ")} (residual RMS above ${bound} × the noise expected).`;
  if (check.verdict === "no_noise_model") return "The session declares no camera noise model: residuals are shown, not judged.";
  return check.reason || "";
}

/** "within noise" / "outside noise" as a badge; null (not judged) as nothing. */
export function withinBadge(within) {
  if (within === null || within === undefined) return null;
  return h("span", { class: `badge state-${within ? "succeeded" : "failed"}` }, within ? "within noise" : "outside noise");
}

function withinCell(r) {
  return h("td", {}, withinBadge(r.within_noise) || "—");
}

/** The check against the photographs: the verdict, a table of residuals, the images per condition. */
export function checkSection(check, ctx) {
  const sec = h("section", { class: "card", "aria-labelledby": "check-h", id: "exemplar-check" },
    h("h2", { id: "check-h" }, "Checked against its photographs"));
  if (!check) return add(sec, notice("error", "The check could not be loaded."));
  if (check.state !== "checked") {
    const kind = check.state === "failed" ? "error" : "info";
    return add(sec, notice(kind, check.reason || check.state.replace(/_/g, " ")),
      check.job_id ? h("p", {}, link(`#/jobs/${check.job_id}`, `check job ${shortId(check.job_id)}`)) : null);
  }
  const judged = check.verdict === "within_noise" ? "ok" : (check.verdict === "outside_noise" ? "error" : "info");
  const table = h("table", { class: "data", id: "check-table" },
    h("caption", {}, `Residual per frame, ${check.units || "in the frames' units"}: render minus photograph`),
    h("thead", {}, h("tr", {},
      h("th", { scope: "col" }, "Condition"), h("th", { scope: "col" }, "Frame"),
      h("th", { scope: "col", title: "residual RMS over the photograph's RMS" }, "Relative RMS"),
      h("th", { scope: "col", title: "residual RMS over the camera noise predicted from the frame" }, "× noise"),
      h("th", { scope: "col", title: "residual RMS over the noise plus what the albedos carry from the full-on pair" }, "× expected"),
      h("th", { scope: "col", title: "pixels beyond 5 sigma of their noise" }, "Outliers"),
      h("th", { scope: "col" }, "Within noise"))),
    h("tbody", {}, ...check.conditions.flatMap((c) => checkRows(c).map(([label, r], i) => h("tr", { "data-condition": c.condition },
      i === 0 ? h("th", { scope: "row", rowspan: String(checkRows(c).length) }, conditionLabel(c.condition)) : null,
      h("td", {}, label),
      h("td", { class: "num" }, `${fmtNumber(100 * r.relative_rms, 3)} %`),
      h("td", { class: "num" }, fmtNumber(r.ratio_to_noise)),
      h("td", { class: "num" }, fmtNumber(r.ratio_to_expected)),
      h("td", { class: "num" }, r.outlier_fraction === null || r.outlier_fraction === undefined ? "—" : `${fmtNumber(100 * r.outlier_fraction, 2)} %`),
      withinCell(r))))));
  // One block per condition, open where the residual is outside the noise (else the first):
  // its rows (parallel, cross, parallel − cross), each photograph | render | difference.
  const open = new Set(check.outside.length ? check.outside : check.conditions.slice(0, 1).map((c) => c.condition));
  const blocks = check.conditions.map((c) => h("details", { class: "check-condition", "data-condition": c.condition, open: open.has(c.condition) },
    h("summary", {}, h("strong", {}, conditionLabel(c.condition)), " ", withinBadge(c.within_noise), " photograph, render and difference"),
    ...checkRows(c).map(([label, r]) => h("div", { class: "check-row" },
      h("p", { class: "muted" }, `${label}${r.file ? ` (${r.file})` : ""}: ${fmtNumber(100 * r.relative_rms, 3)} % of the photograph, ${r.ratio === null || r.ratio === undefined ? "no noise model" : `${fmtNumber(r.ratio)} × the noise expected`}`),
      h("ul", { class: "maps", style: "grid-template-columns: repeat(3, minmax(0, 240px))", "aria-label": `${conditionLabel(c.condition)} ${label}` },
        ...CHECK_IMAGES.map(([k, caption]) => h("li", {}, h("figure", { class: "map" },
          lazyImage((r.previews || {})[k], `${caption}: ${conditionLabel(c.condition)}, ${label}`, "map-img"),
          h("figcaption", {}, caption)))))))));
  const actions = h("p", {});
  if (check.report_artifact_id) {
    const b = h("button", { type: "button" }, "Download check.json");
    b.addEventListener("click", () => downloadArtifact(check.report_artifact_id, "check.json").catch((err) => ctx.error(err, "download")));
    actions.append(b);
  }
  return add(sec,
    notice(judged, verdictText(check)),
    h("p", { class: "muted" }, "The exemplar's measured maps rendered under every condition of the session it was measured from (Graham et al. 2013, Figs. 4, 5), beside the photographs at one exposure; the difference is mid grey where they agree, black or white at 4 noise RMS (docs/exemplar-check.md)."),
    defList([
      ["Checked", fmtTime(check.checked_at)],
      ["By", check.job_id ? link(`#/jobs/${check.job_id}`, `job ${shortId(check.job_id)}`) : ""],
      ["Camera noise", check.camera_noise ? `${check.camera_noise.source}: full well ${fmtNumber(check.camera_noise.full_well_e)} e⁻, read noise ${fmtNumber(check.camera_noise.read_noise_e)} e⁻` : "none declared"],
    ]),
    table, actions, ...blocks);
}

export async function exemplarsPage(ctx) {
  ctx.title("Exemplars");
  const filters = filtersFromQuery(ctx, ["subject", "region"]);
  const page = await api("/v1/exemplars", { query: { ...filters, limit: PAGE, cursor: ctx.query.get("cursor") }, signal: ctx.signal });
  const grid = h("ul", { class: "cards", id: "exemplar-grid", "aria-label": "exemplars" });
  for (const e of page.items) {
    const l = lobes(e.brdf);
    const thumb = pickThumb({ ...(e.maps || {}), ...(e.previews || {}) });
    grid.append(h("li", { class: "card exemplar", "data-id": e.id },
      h("a", { href: `#/exemplars/${e.id}`, class: "thumb-link", "aria-label": `${e.region.replace(/_/g, " ")} of ${e.subject_id}: open` },
        lazyImage(thumb && thumb.thumb, `${thumb ? thumb.stem.replace(/_/g, " ") : "preview"} of exemplar ${e.region} ${e.subject_id}`)),
      h("h2", { class: "card-title" }, link(`#/exemplars/${e.id}`, `${e.region.replace(/_/g, " ")} · ${e.subject_id}`)),
      h("p", { class: "card-meta" }, `${fmtNumber(e.pixel_size_um)} µm/px · ${e.width} × ${e.height} px`),
      h("table", { class: "lobes-mini", "aria-label": `fitted BRDF lobes of ${e.region} ${e.subject_id}` },
        h("thead", {}, h("tr", {}, h("th", { scope: "col" }, "m", h("sub", {}, "1")), h("th", { scope: "col" }, "m", h("sub", {}, "2")),
          h("th", { scope: "col" }, "w"))),
        h("tbody", {}, h("tr", {}, h("td", {}, fmtNumber(l.m1)), h("td", {}, fmtNumber(l.m2)), h("td", {}, fmtNumber(l.w)))))));
  }
  add(ctx.main, 
    h("h1", {}, "Exemplars"),
    h("p", { class: "lede" }, "Measured skin patches: their maps, previews and fitted two-lobe specular BRDF."),
    filterForm(ctx, [
      { name: "subject", label: "Subject", type: "text" },
      { name: "region", label: "Region", type: "select", options: REGIONS },
    ]),
    page.items.length ? grid : notice("info", Object.keys(filters).length ? "No exemplar matches these filters." : "No exemplars yet: they appear when a capture session has been measured."),
    pager(ctx, page.next_cursor, "exemplar pages"),
    page.items.length ? h("section", { class: "card", "aria-labelledby": "table1-h" },
      h("h2", { id: "table1-h" }, "Fitted specular lobes"),
      h("p", { class: "muted" }, "As in Table 1 of Graham et al. 2013: Beckmann RMS slopes m1 and m2 of the two lobes and the weight w of the first (the second has 1 − w)."),
      brdfTable(page.items.map((e) => ({ ...e, href: `#/exemplars/${e.id}` })), "Two-lobe BRDF of the exemplars on this page", "brdf-table")) : null,
  );
}

export async function exemplarPage(ctx) {
  const [id] = ctx.params;
  const [e, check] = await Promise.all([
    api(`/v1/exemplars/${id}`, { signal: ctx.signal }),
    api(`/v1/exemplars/${id}/check`, { signal: ctx.signal }).catch((err) => {
      if (ctx.signal && ctx.signal.aborted) throw err;
      return null;
    }),
  ]);
  const title = `${e.region.replace(/_/g, " ")} · ${e.subject_id}`;
  ctx.title(`Exemplar ${title}`);
  const named = { ...(e.maps || {}), ...(e.previews || {}) };
  const previews = previewsByStem(named);
  const figures = h("ul", { class: "maps", id: "exemplar-maps", "aria-label": "maps side by side" });
  const zoomBox = h("section", { class: "card", "aria-labelledby": "zoom-h", id: "zoom-section" },
    h("h2", { id: "zoom-h" }, "Zoom: full-resolution pixels"));
  const zoomRoot = h("div");
  zoomBox.append(zoomRoot);
  const exrFor = (s) => named[`${s}.exr`];
  const sources = [];
  for (const [s, label] of MAPS) {
    const p = previews.get(s);
    if (!p && !exrFor(s)) continue;
    sources.push({ stem: s, label, preview: p, exr: exrFor(s) });
  }
  for (const p of previews.values()) {
    if (MAPS.some(([s]) => s === p.stem)) continue;
    sources.push({ stem: p.stem, label: p.render ? `Render: ${p.stem.replace(/_/g, " ")}` : p.stem.replace(/_/g, " "), preview: p });
  }
  for (const src of sources) {
    const actions = h("div", { class: "actions" });
    if (src.exr || src.preview) {
      const zb = h("button", { type: "button", "aria-label": `Zoom into ${src.label}` }, "Zoom");
      zb.addEventListener("click", () => openZoom(src));
      actions.append(zb);
    }
    if (src.exr) {
      const db = h("button", { type: "button", "aria-label": `Download ${src.stem}.exr` }, "Download EXR");
      db.addEventListener("click", () => downloadArtifact(src.exr, `${src.stem}.exr`).catch((err) => ctx.error(err, "download")));
      actions.append(db);
    }
    figures.append(h("li", {}, h("figure", { class: "map" },
      src.preview ? lazyImage(src.preview.thumb, src.label, "map-img") : h("div", { class: "map-img missing" }, "no preview (EXR only)"),
      h("figcaption", {}, src.label), actions)));
  }
  const zoomOptions = [];
  for (const src of sources) {
    if (src.exr) zoomOptions.push({ label: `${src.label} (EXR, byte ranges)`, stem: src.stem, open: () => openExr(src.exr, src.label) });
    if (src.preview) zoomOptions.push({ label: `${src.label} (PNG preview)`, stem: src.stem, open: () => openPng(src.preview.full, `${src.label} preview`) });
  }
  let viewer = null;
  function openZoom(src) {
    const k = zoomOptions.findIndex((o) => o.stem === src.stem);
    if (!viewer) makeViewer(k, k);
    else viewer.choose(0, k);
    zoomBox.scrollIntoView({ block: "start" });
    viewer.panels[0].canvas.focus({ preventScroll: true });
  }
  function makeViewer(left, right) {
    viewer = new ZoomViewer(zoomRoot, {
      panels: [
        { title: "Left", options: zoomOptions, initial: left },
        { title: "Right", options: zoomOptions, initial: right },
      ],
    });
  }
  const l = lobes(e.brdf);
  add(ctx.main, 
    h("nav", { class: "crumbs", "aria-label": "breadcrumb" }, link("#/exemplars", "Exemplars"), " / ", title),
    h("h1", {}, `Exemplar: ${title}`),
    h("div", { class: "grid-2" },
      h("section", { class: "card", "aria-labelledby": "ex-facts-h" }, h("h2", { id: "ex-facts-h" }, "Patch"),
        defList([
          ["Subject", e.subject_id],
          ["Region", e.region.replace(/_/g, " ")],
          ["Pitch", `${fmtNumber(e.pixel_size_um)} µm per pixel`],
          ["Size", `${e.width} × ${e.height} px (${fmtNumber((e.width * e.pixel_size_um) / 1000)} × ${fmtNumber((e.height * e.pixel_size_um) / 1000)} mm)`],
          ["Created", fmtTime(e.created_at)],
          ["Session", e.session_id ? link(`#/sessions/${e.session_id}`, shortId(e.session_id)) : ""],
          ["Measured by", e.job_id ? link(`#/jobs/${e.job_id}`, `job ${shortId(e.job_id)}`) : ""],
          ["Id", h("code", {}, e.id)],
        ])),
      h("section", { class: "card", "aria-labelledby": "ex-brdf-h" }, h("h2", { id: "ex-brdf-h" }, "Specular BRDF"),
        brdfTable([e], "Fitted two-lobe Beckmann BRDF (as in Table 1 of Graham et al. 2013)", "exemplar-brdf"),
        defList([["η (index of refraction)", fmtNumber(l.eta)],
          ["Specular lobe", (e.brdf && e.brdf.lobes ? e.brdf.lobes : []).map((x) => `${fmtNumber(x.weight)} × D(m = ${fmtNumber(x.m)})`).join(" + ")],
          // brdf_fit.lobe_resolution: whether the data resolve two lobes (docs/measurement.md section 4)
          ...(e.brdf && e.brdf.resolution ? [["Two lobes", `${{ two_lobes: "resolved", ambiguous: "ambiguous", one_lobe: "not resolved" }[e.brdf.resolution.verdict] || e.brdf.resolution.verdict}: ${e.brdf.resolution.reason}`]] : [])]))),
    h("section", { class: "card", "aria-labelledby": "maps-h" }, h("h2", { id: "maps-h" }, "Maps side by side"),
      sources.length ? figures : notice("info", "No maps or previews yet.")),
    zoomOptions.length ? zoomBox : null,
    checkSection(check, ctx),
    Object.keys(e.report || {}).length ? h("section", { class: "card", "aria-labelledby": "report-h" },
      h("h2", { id: "report-h" }, "Quality report"),
      defList(Object.entries(e.report).filter(([, v]) => typeof v !== "object").map(([k, v]) => [k.replace(/_/g, " "), typeof v === "number" ? fmtNumber(v, 4) : String(v)])),
      h("details", {}, h("summary", {}, "The whole report"), jsonBlock(e.report))) : null,
  );
  if (zoomOptions.length) {
    const d = zoomOptions.findIndex((o) => o.stem === "displacement");
    const n = zoomOptions.findIndex((o) => o.stem === "normals");
    makeViewer(d >= 0 ? d : 0, n >= 0 ? n : Math.min(1, zoomOptions.length - 1));
  }
}
