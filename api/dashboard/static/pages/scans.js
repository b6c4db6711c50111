// Face scans: the list, and one scan with its region mask over the diffuse albedo for review
// (issue 17, item 3). The overlay is made by the server (region_overlay.png, an artifact of the
// scan: services/landmarks.py); where the mask was found from facial landmarks, the frontal
// render with the landmarks and the regions' outlines (landmarks.png) and the model's figures
// are shown beside it.

import { api } from "../api.js";
import { defList, fmtNumber, fmtTime, h, link, notice, shortId } from "../ui.js";
import { lazyImage } from "./exemplars.js";
import { emptyRow, pager } from "./common.js";

// services/preview.py's region colours (label 1..6, SPEC section 3).
export const REGION_COLOURS = [
  ["forehead", "rgb(230, 153, 51)"],
  ["temples", "rgb(77, 179, 230)"],
  ["nose", "rgb(230, 77, 77)"],
  ["cheeks", "rgb(102, 204, 102)"],
  ["chin", "rgb(179, 128, 230)"],
  ["upper_eyelids", "rgb(242, 230, 102)"],
];

function regionMask(scan) {
  const imp = (scan.meta && scan.meta.import) || {};
  return imp.region_mask || null;
}

function maskSource(info) {
  if (!info) return "uploaded with the scan";
  if (info.method === "landmarks") return "found from facial landmarks";
  if (info.method === "given") return "given with the import";
  return String(info.method);
}

export async function scansPage(ctx) {
  ctx.title("Face scans");
  const body = h("tbody");
  ctx.main.append(h("section", { class: "card" },
    h("h1", {}, "Face scans"),
    h("p", {}, "Each scan's region mask over its albedo, for review before synthesis. ",
      "Start a synthesis on ", link("#/synthesis", "Scans & synthesis"), "."),
    h("div", { class: "table-wrap" }, h("table", { class: "data", id: "scan-list" },
      h("caption", {}, "Face scans, newest first"),
      h("thead", {}, h("tr", {}, ...["Name", "Subject", "Size", "Pitch (µm/px)", "Regions", "Mask", "Created"]
        .map((t) => h("th", { scope: "col" }, t)))),
      body)),
    pager(ctx, null, "scan pages")));
  const page = await api("/v1/scans", { query: { limit: 50, cursor: ctx.query.get("cursor") || undefined }, signal: ctx.signal });
  for (const s of page.items) {
    body.append(h("tr", { "data-id": s.id },
      h("th", { scope: "row" }, link(`#/scans/${encodeURIComponent(s.id)}`, s.name)),
      h("td", {}, s.subject_id || "—"),
      h("td", { class: "num" }, `${s.width} × ${s.height}`),
      h("td", { class: "num" }, fmtNumber(s.pixel_size_um)),
      h("td", {}, ((s.meta && s.meta.regions) || []).join(", ").replace(/_/g, " ")),
      h("td", {}, maskSource(regionMask(s))),
      h("td", {}, fmtTime(s.created_at))));
  }
  if (!page.items.length) emptyRow(body, 7, "No face scans yet.");
  const old = ctx.main.querySelector("nav.pager");
  if (old) old.replaceWith(pager(ctx, page.next_cursor, "scan pages"));
}

export async function scanPage(ctx) {
  const [id] = ctx.params;
  const scan = await api(`/v1/scans/${encodeURIComponent(id)}`, { signal: ctx.signal });
  ctx.title(`Scan ${scan.name}`);
  const files = (scan.meta && scan.meta.files) || {};
  const info = regionMask(scan);
  const facts = [
    ["Scan", `${scan.name} (${shortId(scan.id)})`],
    ["Subject", scan.subject_id || "—"],
    ["Size", `${scan.width} × ${scan.height} px at ${fmtNumber(scan.pixel_size_um)} µm/px`],
    ["Regions", ((scan.meta && scan.meta.regions) || []).join(", ").replace(/_/g, " ") || "none"],
    ["Region mask", maskSource(info)],
  ];
  if (info && info.method === "landmarks") {
    facts.push(
      ["Landmarks", `${info.landmarks} (${info.landmarks_on_mesh} on the mesh), view ${info.view}` +
        (info.frontal ? ", turned to face the eyes" : "")],
      ["Face presence", fmtNumber(info.face_score, 4)],
      ["Model", info.model],
    );
    if (info.regions_missing) facts.push(["Regions not found", info.regions_missing.join(", ")]);
  }
  const legend = h("ul", { class: "legend", id: "region-legend", "aria-label": "Region colours" },
    ...REGION_COLOURS.map(([name, colour]) => h("li", {},
      h("span", { class: "swatch", style: `display:inline-block;width:1em;height:1em;margin-right:.4em;vertical-align:middle;background:${colour}`, "aria-hidden": "true" }),
      name.replace(/_/g, " "))));
  const figures = [];
  if (files["region_overlay.png"]) {
    figures.push(h("li", {}, h("figure", { class: "map", id: "region-overlay" },
      lazyImage(files["region_overlay.png"], `region mask over the diffuse albedo of ${scan.name}`, "map-img"),
      h("figcaption", {}, "Region mask over the diffuse albedo (texture space)"))));
  }
  if (files["landmarks.png"]) {
    figures.push(h("li", {}, h("figure", { class: "map", id: "landmark-view" },
      lazyImage(files["landmarks.png"], `facial landmarks on the frontal render of ${scan.name}`, "map-img"),
      h("figcaption", {}, "Frontal render: landmarks and region outlines"))));
  }
  ctx.main.append(h("section", { class: "card" },
    h("h1", {}, `Scan ${scan.name}`),
    defList(facts),
    h("p", {}, link(`#/synthesis?scan=${encodeURIComponent(scan.id)}`, "Synthesize this scan")),
    h("h2", {}, "Region mask for review"),
    figures.length
      ? h("ul", { class: "maps", id: "scan-review", style: "grid-template-columns: repeat(auto-fill, minmax(420px, 1fr))" }, ...figures)
      : notice("info", "No review image: this scan has no diffuse albedo (it was uploaded as maps)."),
    legend));
}
