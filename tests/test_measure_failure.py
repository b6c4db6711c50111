"""A measure job that fails marks its session ``failed`` and the session says why (its
measurement's error, without server paths); a transient store failure leaves it committed for
the retry (issue 12). Real parts: the API in-process, tus uploads, the real measure job body."""

from __future__ import annotations

import pytest

from tests.api_fixtures import bearer, create_session, make_manifest, upload_frame


def _committed(client, tokens, frames) -> tuple[str, str]:
    cap = tokens["capture"]
    sess = create_session(client, cap, make_manifest(frames))
    for name, data in frames.items():
        upload_frame(client, cap, sess["id"], name, data)
    r = client.post(f"/v1/sessions/{sess['id']}/commit", headers=bearer(cap))
    assert r.status_code == 202, r.text
    return sess["id"], r.json()["id"]


def test_a_failed_measurement_marks_the_session_failed_with_its_reason(client, tokens, frames, workspace):
    from services.db.models import CaptureSession, Job, SessionState
    from services.db.session import session_scope
    from workers import jobs_measure
    from workers.runtime import run_job

    # The frames are the manifest's bytes (the API checks bytes) but not images.
    session_id, job_id = _committed(client, tokens, frames)
    assert run_job(job_id, jobs_measure.measure, settings=workspace) == "failed"
    with session_scope(workspace.database_url) as db:
        assert db.get(CaptureSession, session_id).state == SessionState.failed
        error = db.get(Job, job_id).error
    assert "frame_00.exr" in error, error
    got = client.get(f"/v1/sessions/{session_id}", headers=bearer(tokens["capture"])).json()
    assert got["state"] == "failed" and "frame_00.exr" in got["failure"], got
    assert str(workspace.home) not in got["failure"] and "/work/" not in got["failure"]
    listed = client.get("/v1/sessions", headers=bearer(tokens["capture"])).json()["items"]
    assert [s["failure"] for s in listed if s["id"] == session_id] == [got["failure"]]


def test_transient_errors_leave_the_session_committed(client, tokens, frames, workspace, monkeypatch):
    """The store unreachable (an S3 endpoint on a closed port): the job goes back to the queue for
    Celery's retry and the session stays committed, with no failure."""
    from services.db.models import CaptureSession, Job, JobState, SessionState
    from services.db.session import session_scope
    from services.errors import TransientError
    from tests.conftest import free_port
    from workers import jobs_measure
    from workers.runtime import run_job

    session_id, job_id = _committed(client, tokens, frames)
    monkeypatch.setenv("AWS_ACCESS_KEY_ID", "test")
    monkeypatch.setenv("AWS_SECRET_ACCESS_KEY", "test")
    monkeypatch.setenv("AWS_DEFAULT_REGION", "us-east-1")
    monkeypatch.setenv("AWS_MAX_ATTEMPTS", "1")
    workspace.store_url = "s3://microgeo/gone"
    workspace.s3_endpoint_url = f"http://127.0.0.1:{free_port()}"  # nothing listens there
    with pytest.raises(TransientError):
        run_job(job_id, jobs_measure.measure, settings=workspace)
    with session_scope(workspace.database_url) as db:
        assert db.get(CaptureSession, session_id).state == SessionState.committed
        assert db.get(Job, job_id).state == JobState.queued
    # The last retry's transient error fails the job (and so the session), never leaves it queued.
    assert run_job(job_id, jobs_measure.measure, settings=workspace, can_retry=False) == "failed"
    with session_scope(workspace.database_url) as db:
        assert db.get(CaptureSession, session_id).state == SessionState.failed
        assert "TransientError" in db.get(Job, job_id).error
