"""A measure job that fails in any way (MemoryError included) marks its session ``failed``; the
reason is the job's ``error`` (issue 12)."""

from __future__ import annotations

import pytest

from tests.api_fixtures import create_session, make_manifest


@pytest.mark.parametrize("exc", [MemoryError(), RuntimeError("boom"), ValueError("bad frame")])
def test_measure_failure_marks_the_session_failed(client, tokens, frames, workspace, monkeypatch, exc):
    from services.db.models import CaptureSession, Job, SessionState
    from services.db.session import session_scope
    from workers import jobs_measure
    from workers.dispatch import create_job
    from workers.runtime import run_job

    sess = create_session(client, tokens["capture"], make_manifest(frames))
    with session_scope(workspace.database_url) as db:
        job = create_job(db, kind="measure", params={"session_id": sess["id"]}, session_id=sess["id"])
        row = db.get(CaptureSession, sess["id"])
        row.state, row.measure_job_id = SessionState.committed, job.id
        job_id = job.id

    def explode(ctx, session_id):
        raise exc

    monkeypatch.setattr(jobs_measure, "session_folder", explode)
    assert run_job(job_id, jobs_measure.measure, settings=workspace) == "failed"
    with session_scope(workspace.database_url) as db:
        assert db.get(CaptureSession, sess["id"]).state == SessionState.failed
        assert type(exc).__name__ in db.get(Job, job_id).error


def test_transient_errors_leave_the_session_committed(client, tokens, frames, workspace, monkeypatch):
    from services.db.models import CaptureSession, SessionState
    from services.db.session import session_scope
    from services.errors import TransientError
    from workers import jobs_measure
    from workers.dispatch import create_job
    from workers.runtime import run_job

    sess = create_session(client, tokens["capture"], make_manifest(frames))
    with session_scope(workspace.database_url) as db:
        job = create_job(db, kind="measure", params={"session_id": sess["id"]}, session_id=sess["id"])
        db.get(CaptureSession, sess["id"]).state = SessionState.committed
        job_id = job.id

    def flaky(ctx, session_id):
        raise TransientError("store unreachable")

    monkeypatch.setattr(jobs_measure, "session_folder", flaky)
    with pytest.raises(TransientError):
        run_job(job_id, jobs_measure.measure, settings=workspace)
    with session_scope(workspace.database_url) as db:
        assert db.get(CaptureSession, sess["id"]).state == SessionState.committed
