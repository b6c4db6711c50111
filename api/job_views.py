"""The job answers every router shares: a job row as ``JobOut`` (with its children) and sending
a committed job to its queue (503 when the queue does not take it). A job's ``error`` and
``message`` are answered through ``api.problems.scrub``: no server paths, no tracebacks.

Routers that create or show jobs (jobs, sessions, synthesis) import these from here, never
from one another.
"""

from __future__ import annotations

from collections.abc import Callable
from datetime import UTC, datetime

from sqlalchemy import select
from sqlalchemy.orm import Session

from api.problems import Problem, scrub
from api.schemas import JobOut
from services.db.models import Job, JobState


def _columns(job: Job) -> dict:
    out = {c: getattr(job, c) for c in JobOut.model_fields if c != "children"}
    # What any token may read carries no server paths or tracebacks (the row keeps them all).
    for c in ("error", "message"):
        if isinstance(out.get(c), str):
            out[c] = scrub(out[c])
    return out


def job_out(db: Session, job: Job) -> JobOut:
    """One job with the ids of its children (oldest first)."""
    children = list(
        db.scalars(select(Job.id).where(Job.parent_id == job.id).order_by(Job.created_at, Job.id))
    )
    return JobOut.model_validate({**_columns(job), "children": children})


def job_outs(db: Session, jobs: list[Job]) -> list[JobOut]:
    """Many jobs with their children, in one query for all the children."""
    children: dict[str, list[str]] = {j.id: [] for j in jobs}
    if jobs:
        for cid, pid in db.execute(
            select(Job.id, Job.parent_id)
            .where(Job.parent_id.in_(list(children)))
            .order_by(Job.created_at, Job.id)
        ):
            children[pid].append(cid)
    return [JobOut.model_validate({**_columns(j), "children": children[j.id]}) for j in jobs]


def send_or_fail(db: Session, job: Job, enqueue: Callable[[str, str], None]) -> None:
    """Send a committed job to its queue; if the queue is unreachable the job is marked failed
    (so that ``retry`` sends it again) and the request answers 503."""
    try:
        enqueue(job.id, job.kind)
    except Exception as exc:
        job.state = JobState.failed
        job.error = f"the queue did not take the job: {type(exc).__name__}: {exc}"
        job.message = "queue unreachable"
        job.finished_at = datetime.now(UTC)
        db.commit()
        raise Problem(
            503,
            f"job {job.id} is recorded but the queue is unreachable; retry it later with "
            f"POST /v1/jobs/{job.id}/retry",
            job_id=job.id,
        ) from exc
