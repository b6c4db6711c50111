"""The job queue on real parts: Celery worker processes, the filesystem broker and Redis,
SQLite and PostgreSQL. A worker killed mid-task gives its job to the next run, once."""

from __future__ import annotations

import os
import signal
import time

import pytest

from services.db.models import Job, JobState
from services.db.session import session_scope
from tests.conftest import WorkerProcess, wait_job
from workers.dispatch import create_job, enqueue, request_cancel, reset_for_retry


def _submit(settings, **params) -> str:
    with session_scope(settings.database_url) as db:
        job = create_job(db, kind="probe", params=params)
        jid = job.id
    enqueue(jid, "probe")
    return jid


def _wait_running(settings, jid, timeout=60, min_progress=0.0):
    t0 = time.time()
    while time.time() - t0 < timeout:
        with session_scope(settings.database_url) as db:
            job = db.get(Job, jid)
            if job.state == JobState.running and job.progress >= min_progress:
                return job.worker
        time.sleep(0.05)
    raise TimeoutError(f"job {jid} never ran")


@pytest.mark.alldb
def test_probe_job_runs_to_success_with_progress(workspace, worker, tmp_path):
    marker = tmp_path / "marker.txt"
    jid = _submit(workspace, steps=3, step_s=0.05, marker_file=str(marker))
    job = wait_job(workspace, jid, timeout=60)
    assert job.state == JobState.succeeded, (job.error, worker.log())
    assert job.progress == 1.0
    assert job.attempts == 1
    assert job.result["steps"] == 3
    assert "step 3/3" in job.message or job.message == "succeeded"
    assert marker.read_text().count(jid) == 1


def test_killed_worker_child_reruns_job_exactly_once(workspace, worker, tmp_path):
    marker = tmp_path / "marker.txt"
    jid = _submit(workspace, steps=40, step_s=0.1, marker_file=str(marker))
    owner = _wait_running(workspace, jid, min_progress=0.05)
    pid = int(owner.rsplit(":", 1)[1])
    assert pid in worker.children()
    os.kill(pid, signal.SIGKILL)  # the pool process dies mid-task; the worker replaces it
    job = wait_job(workspace, jid, timeout=90)
    assert job.state == JobState.succeeded, (job.state, job.error, worker.log()[-3000:])
    assert job.attempts == 2
    assert "previous worker lost" in job.log
    assert marker.read_text().splitlines() == [f"{jid} attempt 2"]  # the effect happened once


def test_killed_whole_worker_job_recovered_by_next_worker(workspace, tmp_path):
    marker = tmp_path / "marker.txt"
    w1 = WorkerProcess(workspace, concurrency=1)
    jid = _submit(workspace, steps=40, step_s=0.1, marker_file=str(marker))
    _wait_running(workspace, jid, min_progress=0.05)
    os.killpg(w1.proc.pid, signal.SIGKILL)  # the machine is lost: no goodbye
    w1.proc.wait(10)
    w2 = WorkerProcess(workspace, concurrency=1)  # its reaper re-queues the orphan at start
    try:
        job = wait_job(workspace, jid, timeout=90)
        assert job.state == JobState.succeeded, (job.state, job.error, w2.log()[-3000:])
        assert job.attempts == 2
        assert marker.read_text().splitlines() == [f"{jid} attempt 2"]
    finally:
        w2.stop()
        w1._log.close()


def test_cancel_stops_running_work_and_retry_completes(workspace, worker, tmp_path):
    marker = tmp_path / "marker.txt"
    jid = _submit(workspace, steps=200, step_s=0.05, marker_file=str(marker))
    _wait_running(workspace, jid, min_progress=0.02)
    with session_scope(workspace.database_url) as db:
        request_cancel(db, db.get(Job, jid))
    t0 = time.time()
    job = wait_job(workspace, jid, timeout=30)
    assert job.state == JobState.cancelled
    assert time.time() - t0 < 5, "cancellation must stop the work promptly, not run it out"
    assert job.progress < 0.5
    assert not marker.exists()
    with session_scope(workspace.database_url) as db:
        j = db.get(Job, jid)
        j.params = {**j.params, "steps": 2}
        reset_for_retry(db, j)
    enqueue(jid, "probe")
    job = wait_job(workspace, jid, timeout=60)
    assert job.state == JobState.succeeded
    assert marker.read_text().count(jid) == 1


def test_cancel_queued_job_never_runs(workspace, tmp_path):
    marker = tmp_path / "marker.txt"
    jid = _submit(workspace, steps=1, marker_file=str(marker))
    with session_scope(workspace.database_url) as db:
        request_cancel(db, db.get(Job, jid))
    w = WorkerProcess(workspace, concurrency=1)
    try:
        time.sleep(1.5)
        job = wait_job(workspace, jid, timeout=5)
        assert job.state == JobState.cancelled
        assert not marker.exists()
    finally:
        w.stop()


def test_redis_broker_runs_jobs_and_survives_killed_child(workspace, redis_url, monkeypatch, tmp_path):
    from services.settings import get_settings, reset_settings

    monkeypatch.setenv("MICROGEO_BROKER_URL", redis_url)
    reset_settings()
    settings = get_settings()
    assert settings.broker_url == redis_url
    marker = tmp_path / "marker.txt"
    w = WorkerProcess(settings, concurrency=1)
    try:
        jid = _submit(settings, steps=30, step_s=0.1, marker_file=str(marker))
        owner = _wait_running(settings, jid, min_progress=0.05)
        os.kill(int(owner.rsplit(":", 1)[1]), signal.SIGKILL)
        job = wait_job(settings, jid, timeout=90)
        assert job.state == JobState.succeeded, (job.error, w.log()[-3000:])
        assert job.attempts == 2
        assert marker.read_text().splitlines() == [f"{jid} attempt 2"]
    finally:
        w.stop()
