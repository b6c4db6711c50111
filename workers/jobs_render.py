"""Render job body: previews of an exemplar or a finished synthesis (issue 5), and the paper's
face figures of a synthesis rendered with Mitsuba 3 (``face: true``; issue 17, item 4).

Fig. 9 sets the synthesis against an alpha 1.0 one of the same scan. Without ``compare_job_id``
the face render fans out to that synthesis itself (``ALPHA_1``: one child ``synthesis`` job with
every parameter of the rendered one but alpha 1.0, queued through ``workers.runtime.FanOut``),
waits for it without holding a worker, and its follow-up, a ``render`` job with
``{"root_job_id"}``, renders the figures from both and ends the face render.

Renders land in a fresh folder and are stored as new artifacts; earlier previews stay until
the new ones are complete, so a failed render never replaces a good preview.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from services.db.models import Artifact, Exemplar, FaceScan, Job, JobState
from services.db.session import session_scope
from services.errors import InvalidInput, NotFound
from services.progress import scaled
from services.render.face import FIGURES as FACE_FIGURES
from workers.artifacts import fetch, store_folder
from workers.inputs import exemplar_folder, job_outputs, scan_files
from workers.runtime import FanOut, JobContext, complete_parent, spawn_children

__all__ = ["ALPHA_1", "render"]

#: Fig. 9's alpha 1.0 synthesis, a child of the face render (a synthesis users see: owned);
#: its follow-up renders the figures and ends the face render.
ALPHA_1 = FanOut(child_kind="synthesis", key="compare_index", then_kind="render", owned=True)
FIG9 = "fig09_alpha"


def _synthesis_context(ctx: JobContext, job_id: str, dest: Path) -> dict[str, Any]:
    """The scan's mesostructure, mask and per-region lobes of a synthesis job, for the strips."""
    from services import imageio
    from services.regions import REGION_LABELS

    with session_scope(ctx.db_url) as db:
        job = db.get(Job, job_id)
        params = dict(job.params or {}) if job else {}
        brdfs = {}
        for region, ex_id in (params.get("exemplars") or {}).items():
            ex = db.get(Exemplar, ex_id)
            if ex is not None and ex.brdf and region in REGION_LABELS:
                brdfs[REGION_LABELS[region]] = ex.brdf
    if not params.get("scan_id"):
        return {}
    files = scan_files(ctx, params["scan_id"], dest)
    out: dict[str, Any] = {}
    if "displacement" in files:
        out["meso_displacement"] = files["displacement"]  # an EXR path carries its pitch
    if "mask" in files and brdfs:
        out["region_mask"] = imageio.read_mask_png(files["mask"])
        out["region_brdfs"] = brdfs
    return out


def _outputs(ctx: JobContext, job_id: str, names: tuple[str, ...], dest: Path) -> dict[str, Path]:
    """Some stored outputs of a finished job ({stem: path}); a missing one is an InvalidInput."""
    with session_scope(ctx.db_url) as db:
        job = db.get(Job, job_id)
        if job is None:
            raise NotFound(f"job {job_id} no longer exists")
        keys = {a.name: a.key for a in db.query(Artifact).filter(Artifact.job_id == job_id,
                                                                 Artifact.name.in_(names))}
    missing = [n for n in names if n not in keys]
    if missing:
        raise InvalidInput(f"job {job_id} has no {', '.join(missing)} to render the face with")
    return {n.rpartition(".")[0]: fetch(ctx.store, keys[n], dest / n) for n in names}


def _face(ctx: JobContext) -> dict[str, Any]:
    """A face render job: the figures at once, or first Fig. 9's alpha 1.0 synthesis.

    With Fig. 9 asked for, no ``compare_job_id`` and a synthesis whose alpha is not 1.0, the
    alpha 1.0 synthesis is fanned out (``ALPHA_1``; on a retry only what is missing runs: a
    succeeded child is kept and the figures alone rendered again) and the job waits on it."""
    from services.synthesis.params import SynthesisParams

    params = ctx.params
    figures = list(params.get("face_figures") or FACE_FIGURES)
    skipped = {}
    if FIG9 in figures and not params.get("compare_job_id"):
        sp = _synthesis_params(ctx, params["job_id"])
        if SynthesisParams.from_mapping(sp).alpha == 1.0:
            figures.remove(FIG9)
            skipped[FIG9] = "this synthesis is alpha 1.0: there is nothing to compare it with"
        else:
            counts = spawn_children(ctx, ALPHA_1, 1, {"root_job_id": ctx.job_id},
                                    child_params={**sp, "alpha": 1.0})
            with session_scope(ctx.db_url) as db:
                child = _alpha_1_child(db, ctx.job_id)
            ctx.log(f"alpha 1.0 synthesis {child.id} for Fig. 9: {counts['created']} created, "
                    f"{counts['requeued']} re-queued, {counts['kept']} kept")
            ctx.progress(0.02, f"waiting for the alpha 1.0 synthesis {child.id} (Fig. 9)", force=True)
            return {"compare_job_id": child.id}
    return _face_figures(ctx, params, figures=figures, compare_id=params.get("compare_job_id"),
                         skipped=skipped)


def _alpha_1_child(db, render_id: str) -> Job:
    child = db.query(Job).filter(Job.parent_id == render_id, Job.kind == ALPHA_1.child_kind).first()
    if child is None:
        raise InvalidInput(f"face render {render_id} has no alpha 1.0 synthesis; retry the face render")
    return child


def _synthesis_params(ctx: JobContext, job_id: str) -> dict[str, Any]:
    with session_scope(ctx.db_url) as db:
        job = db.get(Job, job_id)
        if job is None or job.kind != "synthesis":
            raise InvalidInput(f"job {job_id}: face renders are made of a synthesis job")
        return dict(job.params or {})


def _face_after_alpha_1(ctx: JobContext) -> dict[str, Any]:
    """The follow-up of a face render whose alpha 1.0 synthesis has succeeded: the figures,
    stored as the face render's artifacts, then the face render ended (its progress follows
    this job's)."""
    root = ctx.params["root_job_id"]
    with session_scope(ctx.db_url) as db:
        job = db.get(Job, root)
        if job is None or job.kind != "render":
            raise NotFound(f"face render {root} no longer exists")
        params = dict(job.params or {})
        child = _alpha_1_child(db, root)
        if child.state != JobState.succeeded:
            raise InvalidInput(f"alpha 1.0 synthesis {child.id} is {child.state.value}, not succeeded")
        compare_id = child.id
    ctx.shown_on = root
    result = _face_figures(ctx, params, figures=list(params.get("face_figures") or FACE_FIGURES),
                           compare_id=compare_id, owner=root)
    complete_parent(root, ctx.settings, state=JobState.succeeded, result=result,
                    message=f"{len(result['face_figures'])} face figures")
    return {"rendered_for": root, "compare_job_id": compare_id, "face_figures": result["face_figures"]}


def _face_figures(ctx: JobContext, params: dict[str, Any], *, figures: list[str], compare_id: str | None,
                  skipped: dict[str, str] | None = None, owner: str | None = None) -> dict[str, Any]:
    """The face figures of synthesis ``params["job_id"]`` (``services.render.face.face_figures``):
    the scan's mesh, 4K mesostructure and diffuse albedo, the synthesis' 16K normals and
    specular albedo, its per-region lobes; Fig. 9 from ``compare_id`` (an alpha 1.0
    synthesis). Stored as artifacts of ``owner`` (this job by default)."""
    from services.render.face import face_figures

    job_id = params["job_id"]
    sp = _synthesis_params(ctx, job_id)
    with session_scope(ctx.db_url) as db:
        scan = db.get(FaceScan, sp.get("scan_id"))
        if scan is None:
            raise NotFound(f"face scan {sp.get('scan_id')} no longer exists")
        files = dict((scan.meta or {}).get("files") or {})
        imported = (scan.meta or {}).get("import") or {}
        uv_origin = imported.get("uv_origin") or "bottom"
        # the face's front, given or found with the landmarks at import (else the mesh's axes)
        front = imported.get("front")
        meshes = imported.get("meshes")  # the meshes the maps belong to, when the import named them
        mesh_name = next((n for n in files if n.startswith("mesh.")), None)
        if mesh_name is None:
            raise InvalidInput(f"scan {scan.id} has no mesh: face renders need a scan imported as "
                               "mesh + maps (POST /v1/scans/import)")
        extra = {n: db.get(Artifact, files[n]).key for n in (mesh_name, "diffuse_albedo.exr")
                 if n in files and db.get(Artifact, files[n]) is not None}
        scan_id = scan.id
    ctx.progress(0.02, "fetching the mesh and maps")
    dest = ctx.workdir / "face_in"
    mesh = fetch(ctx.store, extra[mesh_name], dest / "scan" / mesh_name)
    if meshes:
        from services.scan_mesh import load_mesh

        mesh = load_mesh(mesh, meshes=meshes)
    diffuse = (fetch(ctx.store, extra["diffuse_albedo.exr"], dest / "scan" / "diffuse_albedo.exr")
               if "diffuse_albedo.exr" in extra else 0.5)
    context = _synthesis_context(ctx, job_id, dest / "scan")
    names = ("normals.exr", "specular_albedo.exr", "displacement.exr")
    synth = _outputs(ctx, job_id, names, dest / "synthesis")
    compare = _outputs(ctx, compare_id, names[:2], dest / "compare") if compare_id and FIG9 in figures else None
    ctx.progress(0.08, "rendering the face figures (Mitsuba 3)")
    out = ctx.workdir / "render"
    result = face_figures(
        mesh, out / "face", synthesis=synth, meso_displacement=context.get("meso_displacement")
        or scan_files(ctx, scan_id, dest / "scan", only=("displacement",))["displacement"],
        compare=compare, alpha=sp.get("alpha"), diffuse_albedo=diffuse,
        region_mask=context.get("region_mask"), region_brdfs=context.get("region_brdfs"),
        uv_origin=uv_origin, front=front, figures=figures,
        width=int(params.get("face_width") or 1024),
        spp=int(params.get("face_spp") or 16), workdir=dest / "textures",
        progress=scaled(ctx.progress, 0.08, 0.95))
    result["skipped"] = {**{f: "not asked for" for f in FACE_FIGURES if f not in figures},
                         **(skipped or {}), **result["skipped"]}
    ctx.progress(0.95, f"storing {len(result['figures'])} face figures")
    with session_scope(ctx.db_url) as db:
        stored = store_folder(db, ctx.store, out, job_id=owner or ctx.job_id, meta={"rendered_for": job_id})
        target = db.get(Job, job_id)
        if target is not None:
            target.result = {**(target.result or {}), "face_renders": stored}
    summary = {k: result.get(k) for k in ("variant", "spp", "width", "height", "skipped",
                                          "micro_rms_slope", "front", "seconds")}
    if compare:
        summary["compare_job_id"] = compare_id
    return {"artifacts": stored, "face_figures": sorted(result["figures"]), **summary}


def render(ctx: JobContext) -> dict[str, Any]:
    from services.preview import folder_previews

    params = ctx.params
    if params.get("root_job_id"):
        return _face_after_alpha_1(ctx)
    if params.get("face"):
        if not params.get("job_id"):
            raise InvalidInput("face renders need job_id (a synthesis job)")
        return _face(ctx)
    light = tuple(params["light"]) if params.get("light") else None
    out = ctx.workdir / "render"
    extra: dict[str, Any] = {}
    if params.get("exemplar_id"):
        src = exemplar_folder(ctx, params["exemplar_id"], ctx.workdir / "input")
        owner = params["exemplar_id"]
    elif params.get("job_id"):
        src = job_outputs(ctx, params["job_id"], ctx.workdir / "input")
        extra = _synthesis_context(ctx, params["job_id"], ctx.workdir / "scan")
        owner = None
    else:
        raise InvalidInput("a render job needs exemplar_id or job_id")
    ctx.progress(0.1, "rendering previews")
    paths = folder_previews(src, out_dir=out / "previews", light=light, progress=scaled(ctx.progress, 0.1, 0.9), **extra)
    ctx.progress(0.9, f"storing {len(paths)} previews")
    with session_scope(ctx.db_url) as db:
        if owner and db.get(Exemplar, owner) is None:
            raise NotFound(f"exemplar {owner} no longer exists")
        stored = store_folder(db, ctx.store, out, job_id=ctx.job_id, exemplar_id=owner,
                              meta={"rendered_for": params.get("job_id") or owner})
        if owner:
            ex = db.get(Exemplar, owner)
            ex.maps = {**(ex.maps or {}), **stored}  # new previews replace old names only now
        else:
            target = db.get(Job, params["job_id"])
            if target is not None:
                target.result = {**(target.result or {}), "previews": stored}
    return {"artifacts": stored, "previews": len(stored)}
