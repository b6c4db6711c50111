"""Render job body: previews of an exemplar or a finished synthesis (issue 5).

Renders land in a fresh folder and are stored as new artifacts; earlier previews stay until
the new ones are complete, so a failed render never replaces a good preview.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from services.db.models import Exemplar, Job
from services.db.session import session_scope
from services.errors import InvalidInput, NotFound
from services.progress import scaled
from workers.artifacts import store_folder
from workers.inputs import exemplar_folder, job_outputs, scan_files
from workers.runtime import JobContext

__all__ = ["render"]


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


def render(ctx: JobContext) -> dict[str, Any]:
    from services.preview import folder_previews

    params = ctx.params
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
