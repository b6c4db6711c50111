"""Exemplars (measured skin patches, SPEC section 5): list, filter by subject and region, get,
and upload an exemplar folder measured elsewhere (``POST /v1/exemplars``, multipart), and the
exemplar's check against its photographs (``GET``/``POST /v1/exemplars/{id}/check``, issue 17
item 5; docs/exemplar-check.md).

An upload's files are named by their path in the folder (``displacement.exr``,
``previews/displacement.png``); they are written into a temporary folder and registered by
``services.exemplar_import.import_exemplar``, the very checks of ``microgeo exemplar import``
(every map read, its size and pitch compared with the displacement's, JSON objects, previews
PNG or JPEG by content), so that a refused upload stores nothing.
"""

from __future__ import annotations

import inspect
import shutil
import tempfile
from pathlib import Path, PurePosixPath
from typing import Annotated, Any

from fastapi import APIRouter, File, Form, Query, Response, UploadFile
from sqlalchemy import select
from sqlalchemy.orm import Session

from api.deletion import commit_and_remove, may_delete, refuse_in_use
from api.deps import DB, Enqueue, IdPath, SettingsDep, StaffToken, Store
from api.job_views import job_out, send_or_fail
from api.pagination import Cursor, Limit, paginate
from api.problems import Problem, problems
from api.routing import StrictJsonRoute
from api.schemas import ExemplarCheck, ExemplarDetail, ExemplarOut, ExemplarPage, JobOut
from services.db.models import Artifact, CaptureSession, Exemplar, Job, JobState
from services.manifest import normalize_region
from services.regions import REGIONS

router = APIRouter(prefix="/exemplars", tags=["exemplars"], route_class=StrictJsonRoute)

#: Files an exemplar folder may hold (SPEC section 5) and previews: at most this many parts.
MAX_EXEMPLAR_FILES = 64
_FORM_LIMITS: dict[str, Any] = (
    {"form_limits": {"max_files": MAX_EXEMPLAR_FILES, "max_fields": 4}}
    if "form_limits" in inspect.signature(APIRouter.post).parameters
    else {}
)

_COLUMNS = (
    "id",
    "subject_id",
    "region",
    "pixel_size_um",
    "width",
    "height",
    "brdf",
    "maps",
    "session_id",
    "job_id",
    "created_at",
)


def _previews(db: Session, exemplars: list[Exemplar]) -> dict[str, dict[str, str]]:
    """Preview artifacts (kind ``preview``) per exemplar, plus any ``maps["previews"]`` entry."""
    out: dict[str, dict[str, str]] = {e.id: {} for e in exemplars}
    for e in exemplars:
        extra = (e.maps or {}).get("previews")
        if isinstance(extra, dict):
            out[e.id].update({str(k): str(v) for k, v in extra.items()})
    if exemplars:
        rows = db.execute(
            select(Artifact.exemplar_id, Artifact.name, Artifact.id).where(
                Artifact.exemplar_id.in_(list(out)), Artifact.kind == "preview"
            )
        )
        for ex_id, name, art_id in rows:
            out[ex_id].setdefault(name, art_id)
    return out


def exemplar_out(e: Exemplar, previews: dict[str, str]) -> ExemplarOut:
    return ExemplarOut.model_validate(
        {**{c: getattr(e, c) for c in _COLUMNS}, "previews": previews}
    )


@router.get("", response_model=ExemplarPage, responses=problems(400))
def list_exemplars(
    db: DB,
    token: StaffToken,
    subject: Annotated[str | None, Query(max_length=100)] = None,
    region: Annotated[str | None, Query(max_length=40, description=", ".join(REGIONS))] = None,
    limit: Limit = 50,
    cursor: Cursor = None,
) -> ExemplarPage:
    """Exemplars, newest first, filtered by subject and region."""
    stmt = select(Exemplar)
    if subject:
        stmt = stmt.where(Exemplar.subject_id == subject)
    if region:
        try:
            stmt = stmt.where(Exemplar.region == normalize_region(region))
        except ValueError as exc:
            raise Problem(422, f"region: {exc}") from None
    rows, next_cursor = paginate(db, stmt, Exemplar, limit=limit, cursor=cursor)
    previews = _previews(db, rows)
    return ExemplarPage(
        items=[exemplar_out(e, previews[e.id]) for e in rows], next_cursor=next_cursor
    )


@router.get("/{exemplar_id}", response_model=ExemplarDetail, responses=problems(404))
def get_exemplar(exemplar_id: IdPath, db: DB, token: StaffToken) -> ExemplarDetail:
    """One exemplar: maps (name -> artifact id), BRDF, quality report, previews."""
    e = db.get(Exemplar, exemplar_id)
    if e is None:
        raise Problem(404, f"no exemplar {exemplar_id}")
    out = exemplar_out(e, _previews(db, [e])[e.id])
    return ExemplarDetail(**out.model_dump(), report=e.report or {})


_CHECK_KIND = "exemplar_check"


def _check_jobs(db: Session, e: Exemplar) -> list[Job]:
    """The exemplar's check jobs, newest first (a measurement's follow-up carries its session)."""
    stmt = select(Job).where(Job.kind == _CHECK_KIND)
    if e.session_id is not None:
        stmt = stmt.where(Job.session_id == e.session_id)
    rows = db.scalars(stmt.order_by(Job.created_at.desc(), Job.id.desc())).all()
    return [j for j in rows if (j.params or {}).get("exemplar_id") == e.id]


@router.get("/{exemplar_id}/check", response_model=ExemplarCheck, responses=problems(404))
def get_exemplar_check(exemplar_id: IdPath, db: DB, token: StaffToken) -> ExemplarCheck:
    """The exemplar re-rendered under every condition of its session, against the photographs:
    per condition each frame's residual over the camera noise, whether it is within the noise,
    and its photograph / render / difference images (artifact ids). ``state``: ``checked``,
    ``pending`` (a check is queued or running), ``failed`` (the last check job failed),
    ``not_checked`` (with the reason: not yet, or nothing to render), or ``no_photographs``
    (imported without a session, or its session deleted: nothing to compare with, not a
    failure)."""
    e = db.get(Exemplar, exemplar_id)
    if e is None:
        raise Problem(404, f"no exemplar {exemplar_id}")
    art = db.scalars(
        select(Artifact)
        .where(Artifact.exemplar_id == e.id, Artifact.name == "check/check.json", Artifact.kind == "check")
        .order_by(Artifact.created_at.desc(), Artifact.id.desc())
    ).first()
    jobs = _check_jobs(db, e)
    latest = jobs[0] if jobs else None
    if art is not None:
        summary = dict(art.meta or {})
        return ExemplarCheck.model_validate({
            **{k: v for k, v in summary.items() if k in ExemplarCheck.model_fields},
            "exemplar_id": e.id, "state": "checked", "job_id": art.job_id,
            "report_artifact_id": art.id, "checked_at": art.created_at,
        })
    if e.session_id is None or db.get(CaptureSession, e.session_id) is None:
        why = "its capture session was deleted" if e.session_id else "it was imported without a capture session"
        return ExemplarCheck(exemplar_id=e.id, state="no_photographs", verdict="no_photographs",
                             reason=f"no photographs to check against: {why}")
    if latest is not None and latest.state in (JobState.queued, JobState.running):
        return ExemplarCheck(exemplar_id=e.id, state="pending", job_id=latest.id,
                             reason=f"check job {latest.id} is {latest.state.value}")
    if latest is not None and latest.state == JobState.failed:
        return ExemplarCheck(exemplar_id=e.id, state="failed", job_id=latest.id,
                             reason=f"check job {latest.id} failed (its error: GET /v1/jobs/{latest.id})")
    if latest is not None and latest.state == JobState.succeeded and (latest.result or {}).get("reason"):
        # the job found nothing to check (an unpolarized exemplar has no specular layers)
        return ExemplarCheck(exemplar_id=e.id, state="not_checked", job_id=latest.id,
                             reason=str(latest.result["reason"]))
    return ExemplarCheck(exemplar_id=e.id, state="not_checked",
                         reason=f"not checked yet: POST /v1/exemplars/{e.id}/check")


@router.post("/{exemplar_id}/check", status_code=202, response_model=JobOut, responses=problems(404, 409, 503))
def check_exemplar(exemplar_id: IdPath, db: DB, token: StaffToken, enqueue: Enqueue,
                   response: Response) -> JobOut:
    """Queue a check of the exemplar against its session's photographs (``exemplar_check``, on
    the measure queue); the new check replaces the previous one when it has been stored. 409
    when the exemplar has no photographs or a check of it is already queued or running."""
    from workers.dispatch import create_job

    e = db.get(Exemplar, exemplar_id)
    if e is None:
        raise Problem(404, f"no exemplar {exemplar_id}")
    if e.session_id is None or db.get(CaptureSession, e.session_id) is None:
        raise Problem(409, f"exemplar {exemplar_id} has no photographs to check against (no capture session)")
    busy = [j for j in _check_jobs(db, e) if j.state in (JobState.queued, JobState.running)]
    if busy:
        raise Problem(409, f"a check of exemplar {exemplar_id} is already {busy[0].state.value}: job {busy[0].id}",
                      job_id=busy[0].id)
    job = create_job(db, kind=_CHECK_KIND, params={"exemplar_id": e.id}, owner_token_id=token.id,
                     subject_id=e.subject_id, session_id=e.session_id)
    db.commit()
    send_or_fail(db, job, enqueue)
    response.headers["Location"] = f"/v1/jobs/{job.id}"
    return job_out(db, job)


def _relative(name: str | None) -> PurePosixPath:
    """A file's path in the exemplar folder: relative, no ``..``, at most one folder deep."""
    text = (name or "").replace("\\", "/")
    rel = PurePosixPath(text)
    ok = (
        text
        and not rel.is_absolute()
        and all(part not in ("", ".", "..") and part.isprintable() for part in rel.parts)
        and len(rel.parts) <= 2
        and len(text) <= 200
    )
    if not ok:
        shown = "".join(c for c in text if c.isprintable())[:100]
        raise Problem(
            422,
            f"files: {shown!r} is not a file name of an exemplar folder (SPEC section 5: "
            "displacement.exr, ..., previews/NAME)",
            errors=[{"field": "files", "message": f"bad name {shown!r}"}],
        )
    return rel


@router.post(
    "",
    status_code=201,
    response_model=ExemplarDetail,
    responses=problems(413, 429),
    openapi_extra={
        "requestBody": {
            "content": {
                "multipart/form-data": {
                    "encoding": {"files": {"contentType": "application/octet-stream"}}
                }
            }
        }
    },
    **_FORM_LIMITS,
)
def create_exemplar(
    db: DB,
    token: StaffToken,
    settings: SettingsDep,
    response: Response,
    files: Annotated[
        list[UploadFile],
        File(
            description="the folder's files, each named by its path in the folder "
            "(displacement.exr required; previews/NAME.png)"
        ),
    ],
    region: Annotated[str, Form(min_length=1, max_length=40, description=", ".join(REGIONS))],
    subject_id: Annotated[str | None, Form(min_length=1, max_length=100)] = None,
) -> ExemplarDetail:
    """Register an exemplar folder measured elsewhere (multipart, one part per file)."""
    from services.errors import InvalidInput
    from services.exemplar_import import import_exemplar

    tmp_root = settings.home / "tmp"
    tmp_root.mkdir(parents=True, exist_ok=True)
    work = Path(tempfile.mkdtemp(prefix="exemplar-", dir=tmp_root))
    folder = work / "upload"
    try:
        seen: set[str] = set()
        for f in files:
            rel = _relative(f.filename)
            if rel.as_posix() in seen:
                raise Problem(
                    422,
                    f"files: {rel.as_posix()} is given twice",
                    errors=[{"field": "files", "message": f"{rel.as_posix()} twice"}],
                )
            seen.add(rel.as_posix())
            path = folder.joinpath(*rel.parts)
            path.parent.mkdir(parents=True, exist_ok=True)
            with open(path, "wb") as out:
                shutil.copyfileobj(f.file, out, 1 << 20)
        folder.mkdir(exist_ok=True)
        try:
            rec = import_exemplar(
                folder, region=region, subject=subject_id, settings=settings, origin="upload",
                owner_token_id=token.id,
            )
        except InvalidInput as exc:
            # Name the files by their path in the folder, never by the server's.
            text = str(exc).replace(f"{folder}/", "").replace(str(folder), "the upload")
            field = "region" if text.startswith("region") else (
                "subject_id" if text.startswith("subject") else "files"
            )
            raise Problem(422, text, errors=[{"field": field, "message": text}]) from None
    finally:
        shutil.rmtree(work, ignore_errors=True)
    e = db.get(Exemplar, rec["id"])
    response.headers["Location"] = f"/v1/exemplars/{e.id}"
    out = exemplar_out(e, _previews(db, [e])[e.id])
    return ExemplarDetail(**out.model_dump(), report=e.report or {})


@router.delete("/{exemplar_id}", status_code=204, responses=problems(403, 404, 409))
def delete_exemplar(exemplar_id: IdPath, db: DB, token: StaffToken, store: Store) -> Response:
    """Delete an exemplar and its maps (an admin, or the token that uploaded it); 409 while a
    queued or running job reads it."""
    from services import retention

    e = db.get(Exemplar, exemplar_id)
    if e is None:
        raise Problem(404, f"no exemplar {exemplar_id}")
    may_delete(token, e.owner_token_id, f"exemplar {exemplar_id}")
    refuse_in_use(retention.users_of(db, exemplar_id=e.id), f"exemplar {exemplar_id}")
    commit_and_remove(db, store, retention.delete_exemplar(db, e))
    return Response(status_code=204)
