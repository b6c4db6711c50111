"""Scan import job body: a face scan from its mesh and maps (issue 17; docs/scan-import.md).

``POST /v1/scans/import`` checks and stores the files as the job's ``inputs/`` artifacts; this
body fetches them by id (:func:`workers.inputs.job_inputs`), runs
:func:`services.scan_mesh.import_scan`, writes the scan's maps (the reconstructed
mesostructure, else the given or integrated displacement; the specular albedo decoded to
linear), and makes the ``FaceScan`` and its artifacts as ``POST /v1/scans`` does
(:mod:`services.scan_records`). Without a given region mask, the mask is found from facial
landmarks on a frontal render of the mesh with its diffuse albedo
(:func:`services.landmarks.landmark_region_mask`); a given mask wins. Either way the mask over
the albedo (``region_overlay.png``) is stored for review. The scan's id is the job's: a
retried job that made its scan is done. No science here.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np

from services.db.models import FaceScan, Job
from services.db.session import session_scope
from services.files import atomic_write_json
from services.imageio import srgb_decode
from services.progress import scaled
from services.scan_records import check_scan_maps, store_face_scan
from workers.inputs import job_inputs
from workers.runtime import JobContext

__all__ = ["scan_import"]

#: The report's figures kept in the job's result (the whole report is an artifact of the scan).
_RESULT_KEYS = ("pixel_size_um", "agreement", "quantization", "height_scale_um",
                "reconstruction", "net_slope_removed", "normal_green", "uv_coverage",
                "triangles", "timings_s")


def scan_import(ctx: JobContext) -> dict[str, Any]:
    """Make the scan; result ``{"scan_id", "report"}`` (the integration's correlation with a
    given displacement, its quantization estimate, the pitch, the timings)."""
    p = ctx.params
    with session_scope(ctx.db_url) as db:
        done = db.get(FaceScan, ctx.job_id)
        if done is not None:
            return {"scan_id": done.id, "report": _summary((done.meta or {}).get("import", {}))}
    files = job_inputs(ctx, p["inputs"], ctx.workdir / "inputs")
    ctx.progress(0.05, "inputs fetched")
    from services.imageio import read_mask_png, write_exr
    from services.scan_mesh import import_report, import_scan, region_texel_aspect

    limit = ctx.settings.max_scan_pixels
    r = import_scan(
        files["mesh"], files["normals"], normal_space=p["normal_space"],
        displacement_path=files.get("displacement"), diffuse_path=files.get("diffuse_albedo"),
        specular_path=files.get("specular_albedo"), uv_origin=p["uv_origin"],
        normal_green=p.get("normal_green") or "auto", meshes=p.get("meshes"),
        unit_um=float(p["unit_um"]), max_pixels=limit,
        progress=scaled(ctx.progress, 0.05, 0.85),
    )
    ctx.progress(0.85, "writing the scan's maps")
    out = ctx.workdir / "scan"
    out.mkdir(parents=True, exist_ok=True)
    source = "microgeo scan_import job " + ctx.job_id
    pitch, dpitch = r["pixel_size_um"], r["displacement_pixel_size_um"]
    disp = write_exr(out / "displacement.exr", r["mesostructure_um"], kind="displacement",
                     pixel_size_um=dpitch, units="um", source=source)
    extra: list[tuple[str, str, Path]] = [
        ("mesh", f"mesh{files['mesh'].suffix}", files["mesh"]),
        ("normal", f"normals_source{files['normals'].suffix}", files["normals"]),
        ("normal", "normals.exr", write_exr(out / "normals.exr", r["tangent_normals"],
                                            kind="normal", pixel_size_um=pitch, source=source)),
    ]
    spec = None
    resampled = None
    for key, kind in (("diffuse", "diffuse_albedo"), ("specular", "specular_albedo")):
        if r[key] is None:
            continue
        px = _albedo(r[key], r["headers"][key])
        apitch = pitch * r["headers"]["normals"]["width"] / r["headers"][key]["width"]
        if kind == "specular_albedo" and px.shape[:2] != r["mesostructure_um"].shape:
            # A scan's maps share one size (POST /v1/scans); the Lee Perry-Smith specular map
            # is 1K beside a 4K displacement.
            resampled = {"from": list(px.shape[:2]), "to": list(r["mesostructure_um"].shape)}
            px = _resample(px, apitch, dpitch, r["mesostructure_um"].shape)
            apitch = dpitch
        path = write_exr(out / f"{kind}.exr", px, kind=kind, half=True, pixel_size_um=apitch,
                         source=source)
        if kind == "specular_albedo":
            spec = path
        else:
            extra.append((kind, f"{kind}.exr", path))
    report = import_report(r)
    report["checked"] = p.get("checked")
    report["specular_resampled"] = resampled
    ctx.progress(0.88, "region mask")
    mask, report["region_mask"], previews = _region_mask(files, r, out, p.get("front"))
    from services.landmarks import scan_front

    report.update(scan_front(p.get("front"), report["region_mask"]))
    extra.extend(previews)
    # the texels' shape per region on the face: the synthesis puts its exemplars on them
    texel_aspect = region_texel_aspect(r["frames"], read_mask_png(mask))
    report["texel_aspect"] = texel_aspect
    report = json.loads(json.dumps(report, default=_plain))
    extra.append(("report", "import_report.json",
                  atomic_write_json(out / "import_report.json", report)))
    checked = check_scan_maps(disp, mask, spec, max_pixels=limit)
    ctx.progress(0.95, "storing the scan")
    with session_scope(ctx.db_url) as db:
        scan = store_face_scan(
            db, ctx.store, checked, owner_token_id=_owner(db, ctx.job_id), name=p["name"],
            subject_id=p.get("subject_id"), scan_id=ctx.job_id, extra_files=tuple(extra),
            meta={"source_files": (p.get("checked") or {}).get("files", {}),
                  "import": report, "import_job_id": ctx.job_id, "texel_aspect": texel_aspect,
                  "resolution_um": (r.get("reconstruction") or {}).get("resolution_um")},
        )
        scan_id = scan.id
    return {"scan_id": scan_id, "report": _summary(report)}


def _region_mask(files: dict[str, Path], r: dict[str, Any], out: Path,
                 front: str | None = None) -> tuple[Path, dict[str, Any], list[tuple[str, str, Path]]]:
    """The scan's region mask: the given one (with the face's front from the landmarks when
    the import states none, ``landmarks.given_mask_front``), else found from landmarks on the
    diffuse albedo (``services.landmarks``, seen from ``front`` when the import gives it;
    ``NoFaceFound`` fails the job naming why); with the review previews (the mask over the
    albedo, the landmarks on the render) as extra artifacts."""
    from services import landmarks
    from services.imageio import read_mask_png, write_mask_png, write_png
    from services.scan_mesh import load_mesh

    previews: list[tuple[str, str, Path]] = []
    albedo = None if r["diffuse"] is None else _albedo(r["diffuse"], r["headers"]["diffuse"])
    if files.get("mask") is not None:
        path = files["mask"]
        info: dict[str, Any] = {"method": "given"}
        labels = read_mask_png(path) if albedo is not None else None
        if albedo is not None and front is None:  # the face renders' front
            info.update(landmarks.given_mask_front(load_mesh(files["mesh"], meshes=r["meshes"]),
                                                   albedo, uv_origin=r["uv_origin"]))
    else:
        if albedo is None:
            raise landmarks.NoFaceFound("no region mask given and no diffuse albedo to find "
                                        "the face's landmarks in")
        mesh = load_mesh(files["mesh"], meshes=r["meshes"])
        labels, info, render, lm = landmarks.landmark_region_mask(
            mesh, albedo, r["mesostructure_um"].shape, uv_origin=r["uv_origin"],
            view=front or "auto")
        path = write_mask_png(out / "mask.png", labels)
        previews.append(("preview", "landmarks.png",
                         write_png(out / "landmarks.png", landmarks.landmark_view(render, lm))))
    if labels is not None:
        previews.append(("preview", "region_overlay.png",
                         write_png(out / "region_overlay.png", landmarks.overlay(albedo, labels))))
    return path, info, previews


def _albedo(px: np.ndarray, hdr: dict[str, Any]) -> np.ndarray:
    """An albedo map as linear values: 8/16-bit files are sRGB-encoded colour (IEC 61966-2-1);
    an alpha channel is dropped (``services.imageio.srgb_decode``, as ``microgeo scan import``)."""
    if px.ndim == 3 and px.shape[2] == 4:
        px = px[..., :3]
    if hdr["integer"]:
        x = px / np.float32(2 ** hdr["bits"] - 1)
        px = srgb_decode(x)
    return np.ascontiguousarray(px, dtype=np.float32)


def _resample(px: np.ndarray, src_pitch: float, dst_pitch: float,
              shape: tuple[int, int]) -> np.ndarray:
    """An albedo map at ``shape`` (``services.resampling.resample`` per channel, clipped at 0:
    the cubic taps overshoot)."""
    from services.resampling import resample

    box = (0, shape[0], 0, shape[1])
    chans = px[..., None] if px.ndim == 2 else px
    out = np.stack([resample(chans[..., c], src_pitch=src_pitch, dst_pitch=dst_pitch,
                             dst_box=box) for c in range(chans.shape[2])], axis=2)
    return np.maximum(out if px.ndim == 3 else out[..., 0], 0).astype(np.float32)


def _owner(db, job_id: str) -> str | None:
    job = db.get(Job, job_id)
    return job.owner_token_id if job is not None else None


def _summary(report: dict[str, Any]) -> dict[str, Any]:
    return {k: report.get(k) for k in _RESULT_KEYS if k in report}


def _plain(value: Any) -> Any:
    """numpy scalars and arrays as JSON values."""
    if hasattr(value, "tolist"):
        return value.tolist()
    return str(value)
