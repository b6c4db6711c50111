"""Jobs: list (filters, cursor pagination, newest first), get, cancel, retry, logs."""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, Query, Response
from fastapi.responses import PlainTextResponse, StreamingResponse
from sqlalchemy import select

from api.artifact_views import artifact_out
from api.deletion import commit_and_remove, may_delete, refuse_in_use
from api.deps import DB, AnyToken, Enqueue, JobForToken, StaffToken, Store, visible_jobs
from api.job_views import job_out, job_outs, send_or_fail
from api.pagination import Cursor, Limit, paginate
from api.problems import Problem, problems, scrub
from api.routing import StrictJsonRoute
from api.schemas import ArtifactList, JobOut, JobPage
from api.zipstream import zip_artifacts
from services.db.models import Artifact, Job, JobState
from services.retention import INTERMEDIATE_KINDS
from workers.dispatch import request_cancel, reset_for_retry

router = APIRouter(prefix="/jobs", tags=["jobs"], route_class=StrictJsonRoute)


@router.get("", response_model=JobPage, responses=problems(400))
def list_jobs(
    db: DB,
    token: AnyToken,
    kind: Annotated[str | None, Query(max_length=40)] = None,
    state: JobState | None = None,
    subject: Annotated[str | None, Query(max_length=100)] = None,
    session: Annotated[str | None, Query(max_length=64)] = None,
    parent: Annotated[
        str | None, Query(max_length=64, description="only the children of this job")
    ] = None,
    limit: Limit = 50,
    cursor: Cursor = None,
) -> JobPage:
    """Jobs, newest first; a capture token sees only the jobs of its sessions."""
    stmt = select(Job)
    if (clause := visible_jobs(token)) is not None:
        stmt = stmt.where(clause)
    if kind:
        stmt = stmt.where(Job.kind == kind)
    if state:
        stmt = stmt.where(Job.state == state)
    if subject:
        stmt = stmt.where(Job.subject_id == subject)
    if session:
        stmt = stmt.where(Job.session_id == session)
    if parent:
        stmt = stmt.where(Job.parent_id == parent)
    rows, next_cursor = paginate(db, stmt, Job, limit=limit, cursor=cursor)
    return JobPage(items=job_outs(db, rows), next_cursor=next_cursor)


@router.get("/{job_id}", response_model=JobOut, responses=problems(404))
def get_job(job: JobForToken, db: DB) -> JobOut:
    """One job: state, progress, message, attempts, timings, parent, children, result."""
    return job_out(db, job)


@router.get("/{job_id}/artifacts", response_model=ArtifactList, responses=problems(404))
def list_job_artifacts(
    job: JobForToken,
    db: DB,
    intermediates: Annotated[
        bool, Query(description="also the plan and tile intermediates a synthesis deletes")
    ] = False,
) -> ArtifactList:
    """The job's own artifacts (its outputs), by name; ``microgeo download`` fetches these.
    A synthesis' plan and tiles (deleted after its stitch) only with ``?intermediates=true``."""
    stmt = select(Artifact).where(Artifact.job_id == job.id)
    if not intermediates:
        stmt = stmt.where(Artifact.kind.not_in(INTERMEDIATE_KINDS))
    rows = db.scalars(stmt.order_by(Artifact.name, Artifact.id))
    return ArtifactList(items=[artifact_out(a) for a in rows])


@router.get(
    "/{job_id}/outputs.zip",
    response_class=Response,
    responses={
        200: {
            "description": "every output of the job in one ZIP (stored, ZIP64), streamed",
            "content": {"application/zip": {"schema": {"type": "string", "format": "binary"}}},
        },
        **problems(404),
    },
)
def get_job_outputs_zip(job: JobForToken, db: DB, store: Store) -> StreamingResponse:
    """The job's outputs (as ``GET .../artifacts`` lists them) in one ZIP, made while it is
    sent: members stored uncompressed (EXR maps are compressed already) under their names."""
    rows = list(db.scalars(
        select(Artifact)
        .where(Artifact.job_id == job.id, Artifact.kind.not_in(INTERMEDIATE_KINDS))
        .order_by(Artifact.name, Artifact.id)
    ))
    members = [(a.name, a.key, a.size, a.created_at) for a in rows]
    return StreamingResponse(
        zip_artifacts(store, members),
        media_type="application/zip",
        headers={
            "Content-Disposition": f'attachment; filename="job-{job.id}.zip"',
            "Cache-Control": "no-store",
        },
    )


@router.delete("/{job_id}/outputs", status_code=204, responses=problems(403, 404, 409))
def delete_job_outputs(job: JobForToken, db: DB, token: StaffToken, store: Store) -> Response:
    """Delete a finished synthesis or render job's outputs (its artifacts and its tiles'); the
    job stays, ``result.outputs_deleted_at`` saying when. An admin or the job's owner; 409 while
    the job runs or a queued or running job (its render) reads them."""
    from services import retention

    may_delete(token, job.owner_token_id, f"job {job.id}'s outputs")
    if job.kind not in retention.OUTPUT_KINDS:
        raise Problem(409, f"job {job.id} is a {job.kind} job: only the outputs of "
                      f"{' and '.join(retention.OUTPUT_KINDS)} jobs are deleted this way")
    if not job.state.finished:
        raise Problem(409, f"job {job.id} is {job.state.value}: cancel it or wait until it ends",
                      state=job.state.value)
    refuse_in_use(retention.users_of(db, job_id=job.id), f"job {job.id}'s output")
    commit_and_remove(db, store, retention.delete_job_outputs(db, job))
    return Response(status_code=204)


@router.post("/{job_id}/cancel", response_model=JobOut, responses=problems(404, 409))
def cancel_job(job: JobForToken, db: DB, token: StaffToken) -> JobOut:
    """Cancel a job and its children: a queued one ends at once, a running one at its next
    progress report (``cancel_requested`` is then true). Cancelling a cancelled job is a no-op."""
    if job.state in (JobState.succeeded, JobState.failed):
        raise Problem(409, f"job {job.id} already ended: {job.state.value}", state=job.state.value)
    request_cancel(db, job)
    db.commit()
    return job_out(db, job)


@router.post(
    "/{job_id}/retry", status_code=202, response_model=JobOut, responses=problems(404, 409, 503)
)
def retry_job(
    job: JobForToken, db: DB, token: StaffToken, enqueue: Enqueue, response: Response
) -> JobOut:
    """Queue a failed or cancelled job again (202 + Location)."""
    try:
        reset_for_retry(db, job)
    except ValueError as exc:
        raise Problem(409, str(exc), state=job.state.value) from None
    db.commit()
    send_or_fail(db, job, enqueue)
    response.headers["Location"] = f"/v1/jobs/{job.id}"
    return job_out(db, job)


@router.get(
    "/{job_id}/logs",
    response_class=PlainTextResponse,
    responses={
        200: {
            "content": {"text/plain": {"schema": {"type": "string"}}},
            "description": "the job's log",
        },
        **problems(404),
    },
)
def get_job_logs(
    job: JobForToken,
    tail: Annotated[int | None, Query(ge=1, le=100000, description="only the last N lines")] = None,
) -> PlainTextResponse:
    """The job's log as plain text."""
    text = scrub(job.log or "")  # no server paths or tracebacks (the row keeps them)
    if tail is not None:
        text = "\n".join(text.splitlines()[-tail:]) + ("\n" if text else "")
    return PlainTextResponse(text, headers={"Cache-Control": "no-store"})
