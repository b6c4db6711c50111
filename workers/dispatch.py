"""Creating, queueing, cancelling and retrying jobs: used by the API, the CLI and tasks.

A job row is written and committed first; only then is its message sent (enqueue after
commit), so a worker never sees a job id the database does not have. Kinds, their tasks and
queues come from :mod:`workers.kinds`.
"""

from __future__ import annotations

from datetime import UTC, datetime
from typing import Any

from sqlalchemy.orm import Session

from services.db.models import Job, JobState
from workers.kinds import job_kind


def create_job(
    db: Session,
    *,
    kind: str,
    params: dict[str, Any] | None = None,
    owner_token_id: str | None = None,
    subject_id: str | None = None,
    session_id: str | None = None,
    parent_id: str | None = None,
) -> Job:
    """Add a queued job to the session (the caller commits, then calls ``enqueue``)."""
    queue = job_kind(kind).queue
    job = Job(
        kind=kind,
        queue=queue,
        state=JobState.queued,
        params=params or {},
        owner_token_id=owner_token_id,
        subject_id=subject_id,
        session_id=session_id,
        parent_id=parent_id,
        message="queued",
        heartbeat_at=datetime.now(UTC),  # while queued: when its message was last sent
    )
    db.add(job)
    db.flush()
    return job


def enqueue(job_id: str, kind: str, *, countdown: float | None = None) -> None:
    """Send the job's message to its queue (after the job row is committed)."""
    from workers.app import get_app

    k = job_kind(kind)
    get_app().send_task(k.task, args=[job_id], queue=k.queue, countdown=countdown)


def request_cancel(db: Session, job: Job) -> Job:
    """Cancel a job: a queued one ends at once, a running one at its next progress report.

    A child that ends at once here (no runtime will end it) ends the parent waiting on it too,
    named in the parent's message: a face render whose alpha 1.0 synthesis is cancelled, a
    synthesis one of whose queued tiles is, would otherwise wait for ever."""
    if job.state.finished:
        return job
    job.cancel_requested = True
    if job.state == JobState.queued or job.worker == "children":  # nothing of its own runs
        job.message = "cancelled before it started" if job.state == JobState.queued else "cancelled"
        job.state = JobState.cancelled
        job.finished_at = datetime.now(UTC)
        parent = db.get(Job, job.parent_id) if job.parent_id else None
        if (parent is not None and parent.worker == "children" and not parent.state.finished
                and not parent.cancel_requested):
            request_cancel(db, parent)
            parent.message = f"{job.kind} {job.id} cancelled"
    else:
        job.message = "cancel requested"
    for child in db.query(Job).filter(Job.parent_id == job.id).all():
        request_cancel(db, child)
    return job


def reset_for_retry(db: Session, job: Job) -> Job:
    """Put a failed or cancelled job back in the queue (the caller commits, then enqueues)."""
    if job.state not in (JobState.failed, JobState.cancelled):
        raise ValueError(f"only failed or cancelled jobs can be retried; job {job.id} is {job.state.value}")
    job.state = JobState.queued
    job.cancel_requested = False
    job.progress = 0.0
    job.error = None
    job.message = "queued for retry"
    job.finished_at = None
    job.started_at = None
    job.worker = None
    job.heartbeat_at = datetime.now(UTC)
    return job


def queue_depth(queue: str) -> int | None:
    """Messages waiting in ``queue`` on the broker (not those a worker holds); None if unknown.

    A queue the broker does not know holds nothing: Redis keeps a queue as a list and deletes
    the key with its last message, so a passive declare of an empty queue answers NOT_FOUND.
    """
    from kombu.exceptions import ChannelError

    from workers.app import get_app

    try:
        with get_app().connection_for_write() as conn:
            try:
                return int(conn.default_channel.queue_declare(queue=queue, passive=True).message_count)
            except ChannelError:  # NOT_FOUND: no such queue, so no message waits in it
                return 0
    except Exception:  # noqa: BLE001 - an unreachable broker: the caller does nothing this round
        return None
