"""Exemplar check job body: an exemplar re-rendered under its session's conditions and compared
with the photographs (issue 17 item 5; Graham et al. 2013, Figs. 4, 5; docs/exemplar-check.md).

Queued by the measure job once its exemplar is stored (a child on the measure queue, so the
measurement's own time does not grow and a failed check never fails the measurement), and by
``POST /v1/exemplars/{id}/check``. It fetches the session's frames and the exemplar's maps by
id into its own work folder, runs :func:`services.measure_check.check_exemplar` with separate
photograph / render / difference images, and stores ``check/check.json`` (kind ``check``; its
``meta`` holds :func:`services.check_report.summarize_check` with the images' artifact ids) and
``check/<frame>/<image>.png`` (kind ``check_preview``) as artifacts of the exemplar and of this
job. The previous check's artifacts of the exemplar are removed once the new ones are stored.
No science here.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from sqlalchemy.orm import Session

from services.db.models import Artifact, CaptureSession, Exemplar
from services.db.session import session_scope
from services.errors import NotFound
from workers.artifacts import delete_artifacts, delete_objects, store_file
from workers.inputs import exemplar_folder, session_folder
from workers.runtime import JobContext

__all__ = ["CHECK_PREFIX", "exemplar_check", "store_check"]

#: Every artifact of an exemplar's check is named under this folder.
CHECK_PREFIX = "check/"
_RENDERED = ("normals.exr", "diffuse_normals.exr", "specular_albedo.exr", "single_scatter_albedo.exr",
             "diffuse_albedo.exr")
_MAPS = (*_RENDERED, "brdf.json", "report.json")  # report.json: the albedos' units and gain


def exemplar_check(ctx: JobContext) -> dict[str, Any]:
    """Check exemplar ``params["exemplar_id"]`` against its session's frames; an exemplar without
    a session (imported, or its session deleted) has no photographs, and one without specular
    layers (measured from an unpolarized session) cannot be rendered: the job says so in its
    result's ``reason`` and succeeds."""
    from services.check_report import no_photographs
    from services.measure_check import check_exemplar

    exemplar_id = ctx.params["exemplar_id"]
    with session_scope(ctx.db_url) as db:
        ex = db.get(Exemplar, exemplar_id)
        if ex is None:
            raise NotFound(f"exemplar {exemplar_id} no longer exists")
        session_id = ex.session_id
        gone = session_id is not None and db.get(CaptureSession, session_id) is None
    if session_id is None or gone:
        why = "its capture session was deleted" if gone else "it was imported without a capture session"
        summary = no_photographs(f"no photographs to check against: {why}")
        return {"exemplar_id": exemplar_id, "verdict": summary["verdict"], "reason": summary["reason"]}
    sess_dir, _ = session_folder(ctx, session_id)
    ctx.progress(0.1, "fetching the exemplar's maps")
    ex_dir = exemplar_folder(ctx, exemplar_id, ctx.workdir / "exemplar", only=_MAPS)
    missing = [name for name in _RENDERED if not (ex_dir / name).is_file()]
    if missing:  # an unpolarized (photometric stereo) exemplar: no specular layers to render
        report_path = ex_dir / "report.json"
        why = (json.loads(report_path.read_text(encoding="utf-8")).get("not_measured_reason")
               if report_path.is_file() else None)
        reason = f"not checkable: the exemplar has no {', '.join(missing)}" + (f" ({why})" if why else "")
        return {"exemplar_id": exemplar_id, "verdict": None, "reason": reason}
    ctx.progress(0.2, "rendering the exemplar under every condition")
    out = ctx.workdir / "check"
    report = check_exemplar(ex_dir, sess_dir, out_dir=out, previews="separate")
    report["exemplar"], report["session"] = exemplar_id, session_id  # ids, not this machine's paths
    (out / "check.json").write_text(json.dumps(report, indent=2) + "\n", encoding="utf-8")
    ctx.progress(0.8, "storing the check")
    with session_scope(ctx.db_url) as db:
        if db.get(Exemplar, exemplar_id) is None:
            raise NotFound(f"exemplar {exemplar_id} no longer exists")
        art, stale = store_check(db, ctx.store, out, report, exemplar_id=exemplar_id, session_id=session_id,
                                 job_id=ctx.job_id)
        summary, report_id = art.meta, art.id
    delete_objects(ctx.store, stale)  # after the commit: a rolled-back check loses no bytes
    return {"exemplar_id": exemplar_id, "verdict": summary["verdict"], "outside": summary["outside"],
            "check": report_id}


def store_check(db: Session, store, out: Path, report: dict[str, Any], *, exemplar_id: str,
                session_id: str | None, job_id: str | None) -> tuple[Artifact, set[str]]:
    """Store a check folder (``check.json`` and the images :func:`check_exemplar` wrote in
    ``out``) as artifacts of the exemplar and the job, and delete the rows of its previous
    check. Returns the ``check/check.json`` artifact (``meta``: the summary, the images by
    artifact id) and the object keys no row names any more (the caller removes them from the
    store after the commit)."""
    from services.check_report import summarize_check

    summary = summarize_check(report)
    ids: dict[str, str] = {}
    for path in sorted(out.rglob("*.png")):
        rel = path.relative_to(out).as_posix()
        ids[rel] = store_file(db, store, path, name=CHECK_PREFIX + rel, kind="check_preview", job_id=job_id,
                              exemplar_id=exemplar_id).id
    for cond in summary["conditions"]:
        for row in [*cond["frames"], cond["polarization_difference"]]:
            if row and "previews" in row:
                row["previews"] = {k: ids[v] for k, v in row["previews"].items()}
    summary.update(exemplar_id=exemplar_id, session_id=session_id, job_id=job_id)
    art = store_file(db, store, out / "check.json", name=CHECK_PREFIX + "check.json", kind="check", job_id=job_id,
                     exemplar_id=exemplar_id, meta=summary)
    mine = set(ids.values()) | {art.id}
    old = [a for a in db.query(Artifact).filter(Artifact.exemplar_id == exemplar_id,
                                                 Artifact.name.startswith(CHECK_PREFIX)) if a.id not in mine]
    return art, delete_artifacts(db, old)
