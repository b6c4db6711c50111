"""Capture sessions: create (idempotent by client_session_id), list, get, commit."""

from __future__ import annotations

import json
from datetime import UTC, datetime
from typing import Annotated, Any

from fastapi import APIRouter, Body, Query, Response
from sqlalchemy import select, update
from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import Session

from api.deletion import commit_and_remove, may_delete, refuse_in_use
from api.deps import (
    DB,
    AnyToken,
    CaptureToken,
    Enqueue,
    SessionForToken,
    SettingsDep,
    Store,
    visible_sessions,
)
from api.job_views import job_out, send_or_fail
from api.pagination import Cursor, Limit, paginate
from api.problems import Problem, problems, scrub
from api.routing import StrictJsonRoute
from api.schemas import FrameOut, JobOut, SessionDetail, SessionOut, SessionPage, UploadBrief
from services.db.models import (
    CaptureSession,
    Frame,
    Job,
    SessionState,
    Subject,
    Upload,
    UploadState,
)
from services.manifest import normalize_region, validate_manifest
from services.regions import REGIONS
from services.storage import key_for
from workers.dispatch import create_job

router = APIRouter(prefix="/sessions", tags=["sessions"], route_class=StrictJsonRoute)


def _canonical(manifest: dict[str, Any]) -> str:
    return json.dumps(manifest, sort_keys=True, separators=(",", ":"))


def _latest_uploads(db: Session, session_ids: list[str]) -> dict[tuple[str, str], Upload]:
    latest: dict[tuple[str, str], Upload] = {}
    if not session_ids:
        return latest
    rows = db.scalars(
        select(Upload).where(Upload.session_id.in_(session_ids)).order_by(Upload.updated_at)
    )
    for up in rows:
        latest[(up.session_id, up.file)] = up  # later rows win
    return latest


def _frame_fraction(frame: Frame, up: Upload | None) -> float:
    if frame.object_key:
        return 1.0
    if up is None or up.state != UploadState.in_progress or up.length <= 0:
        return 0.0
    return min(up.offset / up.length, 1.0)


def session_summaries(db: Session, sessions: list[CaptureSession]) -> list[SessionOut]:
    """SessionOut for many sessions with three queries, not one per session."""
    ids = [s.id for s in sessions]
    frames: dict[str, list[Frame]] = {i: [] for i in ids}
    if ids:
        for fr in db.scalars(select(Frame).where(Frame.session_id.in_(ids))):
            frames[fr.session_id].append(fr)
    latest = _latest_uploads(db, ids)
    failed_jobs = [s.measure_job_id for s in sessions if s.state == SessionState.failed and s.measure_job_id]
    reasons = {}
    if failed_jobs:  # why each failed session failed: its measurement's error, as users see it
        for job in db.scalars(select(Job).where(Job.id.in_(failed_jobs))):
            reasons[job.id] = scrub(job.error or job.message or "")
    out = []
    for s in sessions:
        fl = frames[s.id]
        fractions = [_frame_fraction(f, latest.get((s.id, f.file))) for f in fl]
        out.append(
            SessionOut.model_validate(
                {
                    **_columns(s),
                    "failure": reasons.get(s.measure_job_id) if s.state == SessionState.failed else None,
                    "frames_total": len(fl),
                    "frames_uploaded": sum(1 for f in fl if f.object_key),
                    "upload_progress": sum(fractions) / len(fl) if fl else 0.0,
                }
            )
        )
    return out


def _columns(s: CaptureSession) -> dict[str, Any]:
    return {
        k: getattr(s, k)
        for k in (
            "id",
            "client_session_id",
            "subject_id",
            "region",
            "rig_kind",
            "state",
            "measure_job_id",
            "exemplar_id",
            "created_at",
            "committed_at",
        )
    }


def session_detail(db: Session, s: CaptureSession) -> SessionDetail:
    summary = session_summaries(db, [s])[0]
    latest = _latest_uploads(db, [s.id])
    frames = []
    for f in sorted(s.frames, key=lambda f: f.index):
        up = latest.get((s.id, f.file))
        frames.append(
            FrameOut(
                index=f.index,
                file=f.file,
                condition=f.condition,
                polarization=f.polarization,
                sha256=f.sha256,
                uploaded=f.object_key is not None,
                size=f.size,
                upload=UploadBrief.model_validate(up) if up is not None else None,
            )
        )
    return SessionDetail(**summary.model_dump(), frames=frames, manifest=s.manifest)


def _ensure_subject(db: Session, subject_id: str) -> None:
    if db.get(Subject, subject_id) is not None:
        return
    try:
        with db.begin_nested():
            db.add(Subject(id=subject_id))
    except IntegrityError:
        pass  # another request made it meanwhile


def _find(db: Session, owner: str, client_session_id: str) -> CaptureSession | None:
    return db.scalars(
        select(CaptureSession).where(
            CaptureSession.owner_token_id == owner,
            CaptureSession.client_session_id == client_session_id,
        )
    ).first()


def _same_or_conflict(existing: CaptureSession, manifest: dict[str, Any]) -> None:
    if _canonical(existing.manifest) != _canonical(manifest):
        raise Problem(
            409,
            f"client_session_id {manifest['client_session_id']!r} is already used by session "
            f"{existing.id} with a different manifest",
            session_id=existing.id,
        )


@router.post(
    "",
    status_code=201,
    response_model=SessionDetail,
    responses={
        200: {
            "model": SessionDetail,
            "description": "the same manifest was sent before: its session",
        },
        **problems(
            409,
            413,
            descriptions={
                409: "client_session_id already used with a different manifest",
                413: "manifest larger than max_manifest_bytes",
            },
        ),
    },
    openapi_extra={"x-body-schema": "Manifest"},
)
def create_session(
    manifest: Annotated[dict[str, Any], Body(description="session.json (SPEC section 4)")],
    db: DB,
    token: CaptureToken,
    settings: SettingsDep,
    response: Response,
) -> SessionDetail:
    """Create a capture session from its manifest, with one frame per manifest entry.

    Idempotent by (token, ``client_session_id``): sending the same manifest again answers
    200 with the existing session; a different manifest under the same id is a 409.
    """
    m = validate_manifest(manifest, max_frames=settings.max_frames)
    existing = _find(db, token.id, m["client_session_id"])
    if existing is not None:
        _same_or_conflict(existing, m)
        response.status_code = 200
        return session_detail(db, existing)
    _ensure_subject(db, m["subject"]["id"])
    s = CaptureSession(
        client_session_id=m["client_session_id"],
        owner_token_id=token.id,
        subject_id=m["subject"]["id"],
        region=m["subject"]["region"],
        rig_kind=m["rig"]["kind"],
        manifest=m,
        state=SessionState.open,
    )
    s.frames = [
        Frame(
            index=i,
            file=f["file"],
            condition=f["condition"],
            polarization=f["polarization"],
            sha256=f["sha256"],
        )
        for i, f in enumerate(m["frames"])
    ]
    db.add(s)
    try:
        db.commit()
    except IntegrityError:
        db.rollback()  # the same client_session_id raced in from another request
        existing = _find(db, token.id, m["client_session_id"])
        if existing is None:
            raise
        _same_or_conflict(existing, m)
        response.status_code = 200
        return session_detail(db, existing)
    response.headers["Location"] = f"/v1/sessions/{s.id}"
    return session_detail(db, s)


@router.get("", response_model=SessionPage, responses=problems(400))
def list_sessions(
    db: DB,
    token: AnyToken,
    subject: Annotated[str | None, Query(max_length=100)] = None,
    region: Annotated[str | None, Query(max_length=40, description=", ".join(REGIONS))] = None,
    state: SessionState | None = None,
    limit: Limit = 50,
    cursor: Cursor = None,
) -> SessionPage:
    """Sessions, newest first; a capture token sees only its own."""
    stmt = select(CaptureSession)
    if (clause := visible_sessions(token)) is not None:
        stmt = stmt.where(clause)
    if subject:
        stmt = stmt.where(CaptureSession.subject_id == subject)
    if region:
        try:
            stmt = stmt.where(CaptureSession.region == normalize_region(region))
        except ValueError as exc:
            raise Problem(422, f"region: {exc}") from None
    if state:
        stmt = stmt.where(CaptureSession.state == state)
    rows, next_cursor = paginate(db, stmt, CaptureSession, limit=limit, cursor=cursor)
    return SessionPage(items=session_summaries(db, rows), next_cursor=next_cursor)


@router.get("/{session_id}", response_model=SessionDetail, responses=problems(404))
def get_session(session: SessionForToken, db: DB) -> SessionDetail:
    """One session with its frames, their upload state and the upload progress."""
    return session_detail(db, session)


@router.post(
    "/{session_id}/commit",
    status_code=202,
    response_model=JobOut,
    responses=problems(
        404,
        409,
        503,
        descriptions={
            409: "frames missing or not verified (listed in `missing`)",
            503: "the queue is unreachable",
        },
    ),
)
def commit_session(
    session: SessionForToken,
    db: DB,
    token: CaptureToken,
    store: Store,
    enqueue: Enqueue,
    response: Response,
) -> JobOut:
    """Check every frame against the manifest, then queue the measurement job (202 + Location).

    Committing again answers the same job.
    """
    if session.measure_job_id:
        job = db.get(Job, session.measure_job_id)
        if job is not None:
            response.headers["Location"] = f"/v1/jobs/{job.id}"
            return job_out(db, job)
    missing = []
    for f in sorted(session.frames, key=lambda f: f.index):
        ok = (
            f.object_key is not None
            and f.object_key == key_for(f.sha256)
            and store.exists(f.object_key)
        )
        if not ok:
            missing.append(f.file)
    if missing:
        shown = ", ".join(missing[:10]) + (" ..." if len(missing) > 10 else "")
        raise Problem(
            409,
            f"{len(missing)} of {len(session.frames)} frames are not uploaded and verified: {shown}",
            slug="frames-missing",
            missing=missing,
        )
    job = create_job(
        db,
        kind="measure",
        params={"session_id": session.id},
        owner_token_id=session.owner_token_id,
        subject_id=session.subject_id,
        session_id=session.id,
    )
    now = datetime.now(UTC)
    # Conditional update: of two commits racing, exactly one attaches its job.
    won = db.execute(
        update(CaptureSession)
        .where(CaptureSession.id == session.id, CaptureSession.measure_job_id.is_(None))
        .values(state=SessionState.committed, committed_at=now, measure_job_id=job.id)
        .execution_options(synchronize_session=False)
    ).rowcount
    if not won:
        db.rollback()
        db.refresh(session)
        job = db.get(Job, session.measure_job_id)
        response.headers["Location"] = f"/v1/jobs/{job.id}"
        return job_out(db, job)
    db.commit()
    send_or_fail(db, job, enqueue)
    response.headers["Location"] = f"/v1/jobs/{job.id}"
    return job_out(db, job)


@router.delete("/{session_id}", status_code=204, responses=problems(403, 404, 409))
def delete_session(session: SessionForToken, db: DB, token: CaptureToken, store: Store) -> Response:
    """Delete a capture session with its frames and uploads (an admin, or the capture token
    that made it); an exemplar measured from it stays. 409 while its measurement is queued or
    running, or a frame's upload is in progress."""
    from services import retention

    may_delete(token, session.owner_token_id, f"session {session.id}")
    refuse_in_use(retention.users_of(db, session_id=session.id), f"session {session.id}")
    uploading = retention.uploads_in_progress(db, session.id)
    if uploading:
        raise Problem(409, f"session {session.id} has {len(uploading)} upload(s) in progress; "
                      "terminate them (DELETE /v1/uploads/{id}) first", uploads=uploading)
    commit_and_remove(db, store, retention.delete_session(db, session))
    return Response(status_code=204)
