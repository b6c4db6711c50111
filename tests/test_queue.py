"""The job queue on real parts: Celery worker processes, the filesystem broker and Redis,
SQLite and PostgreSQL. A worker killed mid-task gives its job to the next run, once."""

from __future__ import annotations

import os
import signal
import time
from datetime import UTC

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


def _state(settings, jid) -> JobState:
    with session_scope(settings.database_url) as db:
        return db.get(Job, jid).state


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
    # The log gives each stage its time (``step 1/3`` .. ``step 3/3`` are one stage: three
    # pauses of 0.05 s), then the whole run's.
    import re

    stage = re.search(r"^\d\d:\d\d:\d\d step 3/3: (\d+\.\d+) s$", job.log, re.MULTILINE)
    total = re.search(r"^\d\d:\d\d:\d\d done in (\d+\.\d+) s \(attempt 1\)$", job.log, re.MULTILINE)
    assert stage and total, job.log
    assert 0.15 <= float(stage.group(1)) <= float(total.group(1)), job.log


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


@pytest.mark.alldb
def test_queued_jobs_whose_message_was_lost_are_sent_again_once(workspace, tmp_path):
    """A job committed as queued whose message never reached the broker (a crash between the
    commit and the send, a worker killed holding it reserved, a broker restarted empty) is sent
    again by the reaper once its lease has passed and its queue is empty; never while the queue
    holds messages, so a backlog is not doubled. Each such job then runs exactly once."""
    from datetime import datetime, timedelta

    from workers.dispatch import queue_depth
    from workers.runtime import resend_stranded

    marker = tmp_path / "marker.txt"
    lost = []
    with session_scope(workspace.database_url) as db:
        for _ in range(2):
            job = create_job(db, kind="probe", params={"marker_file": str(marker)})
            job.heartbeat_at = datetime.now(UTC) - timedelta(seconds=workspace.job_lease_s + 5)
            lost.append(job.id)
        fresh = create_job(db, kind="probe", params={"marker_file": str(marker)}).id  # sent just now
    enqueue(fresh, "probe")
    # The probe's queue holds the fresh job's message, and only that queue does.
    assert (queue_depth("measure"), queue_depth("synthesis"), queue_depth("render")) == (1, 0, 0)
    assert resend_stranded(workspace) == []  # a queue with a backlog: nothing is sent
    with session_scope(workspace.database_url) as db:
        db.get(Job, fresh).heartbeat_at = datetime.now(UTC) - timedelta(seconds=1)

    w = WorkerProcess(workspace, concurrency=1)
    try:
        assert wait_job(workspace, fresh, timeout=60).state == JobState.succeeded
        # Now the queue is empty: the two lost jobs are sent again (by this call or by the
        # worker's own reaper), once each: a second call right after sends nothing.
        resent: set[str] = set()
        t0 = time.time()
        while not all(_state(workspace, j).finished for j in lost):
            assert time.time() - t0 < 60, ("the stranded jobs were never run", w.log()[-2000:])
            resent |= set(resend_stranded(workspace))
            assert resend_stranded(workspace) == []
            time.sleep(0.2)
        assert resent <= set(lost)
        for jid in lost:
            job = wait_job(workspace, jid, timeout=60)
            assert job.state == JobState.succeeded and job.attempts == 1, (job.state, w.log()[-2000:])
        assert sorted(marker.read_text().splitlines()) == sorted(f"{j} attempt 1" for j in [*lost, fresh])
    finally:
        w.stop()


def test_each_kind_reaches_its_own_queue_only_on_redis(workspace, redis_url, monkeypatch):
    """A message goes to its kind's queue and no other: a machine that serves only ``measure``
    never receives synthesis work (each queue has its own exchange and binding)."""
    import redis

    from services.settings import get_settings, reset_settings
    from workers.dispatch import queue_depth
    from workers.kinds import KINDS

    monkeypatch.setenv("MICROGEO_BROKER_URL", redis_url)
    reset_settings()
    settings = get_settings()
    redis.Redis.from_url(redis_url).flushdb()
    # Redis deletes a queue's key with its last message: an empty queue is empty, not unknown
    # (the reaper sends stranded jobs again only into an empty queue).
    assert {q: queue_depth(q) for q in ("measure", "synthesis", "render")} == {
        "measure": 0, "synthesis": 0, "render": 0}
    sent = {}
    for kind in ("probe", "synthesis_tile", "render"):
        enqueue(f"no-such-job-{kind}", kind)
        sent[KINDS[kind].queue] = sent.get(KINDS[kind].queue, 0) + 1
    assert settings.broker_url == redis_url
    assert {q: queue_depth(q) for q in ("measure", "synthesis", "render")} == {
        "measure": sent.get("measure", 0), "synthesis": sent.get("synthesis", 0), "render": sent.get("render", 0)}
    assert sent == {"measure": 1, "synthesis": 1, "render": 1}


def test_a_stranded_job_is_sent_again_into_an_empty_redis_queue(workspace, redis_url, monkeypatch):
    """On Redis too (where an empty queue has no key at all), a job queued past its lease with
    no message waiting is sent again, exactly once, and its message is then on the broker."""
    from datetime import datetime, timedelta

    import redis

    from services.settings import get_settings, reset_settings
    from workers.dispatch import queue_depth
    from workers.runtime import resend_stranded

    monkeypatch.setenv("MICROGEO_BROKER_URL", redis_url)
    reset_settings()
    settings = get_settings()
    redis.Redis.from_url(redis_url).flushdb()
    with session_scope(settings.database_url) as db:
        job = create_job(db, kind="probe", params={})
        job.heartbeat_at = datetime.now(UTC) - timedelta(seconds=settings.job_lease_s + 5)
        jid = job.id
    assert queue_depth("measure") == 0
    assert resend_stranded(settings) == [jid]
    assert queue_depth("measure") == 1
    assert resend_stranded(settings) == []  # sent just now, and the queue holds it


def test_the_reaper_removes_unreferenced_store_objects_past_the_grace(workspace):
    """Each worker's reaper runs the garbage collector every ``gc_interval_s``: an object no row
    names and older than the grace (an hour) goes; one a row names, or a young one, stays."""
    from services.db.models import Artifact
    from services.storage import open_store

    store = open_store(workspace.store_url)
    orphan, _ = store.put_bytes(b"nobody names me")
    kept, size = store.put_bytes(b"an artifact names me")
    young, _ = store.put_bytes(b"just stored, its row not yet committed")
    two_hours_ago = time.time() - 7200
    for key in (orphan, kept):
        os.utime(store.local_path(key), (two_hours_ago, two_hours_ago))
    with session_scope(workspace.database_url) as db:
        job = create_job(db, kind="probe")
        db.add(Artifact(name="x.bin", kind="output", key=kept, size=size, job_id=job.id))
    # The reaper wakes every lease / 2 (2 s here) and collects once gc_interval_s has passed.
    w = WorkerProcess(workspace, concurrency=1, env_extra={"MICROGEO_GC_INTERVAL_S": "1", "MICROGEO_JOB_LEASE_S": "4"})
    try:
        t0 = time.time()
        while "unreferenced object(s) removed" not in w.log():
            assert time.time() - t0 < 60, ("the garbage collector never ran", w.log()[-2000:])
            time.sleep(0.2)
        assert "1 unreferenced object(s) removed" in w.log(), w.log()[-2000:]
        assert not store.exists(orphan)
        assert store.exists(kept) and store.exists(young)
    finally:
        w.stop()


def test_the_reaper_is_its_own_process_and_ends_with_its_worker(workspace):
    """The reaper runs in a spawned process of its own, not as a thread of the worker: Celery
    forks pool processes from the worker, and a fork while the reaper thread held an import
    lock left a pool process blocked for ever (the first face in CI never started). Killed
    alone, the worker takes its reaper with it."""
    # Without the kernel warm-up, the worker's other spawned process on a machine that has not
    # compiled them yet (tests/test_synthesis_warmup.py).
    w = WorkerProcess(workspace, concurrency=1, env_extra={"MICROGEO_JOB_LEASE_S": "4", "MICROGEO_WORKER_WARMUP": "0"})
    try:
        def cmdline(pid):
            try:
                with open(f"/proc/{pid}/cmdline", "rb") as f:
                    return f.read()
            except FileNotFoundError:
                return b""

        reapers = [p for p in w.children() if b"multiprocessing.spawn" in cmdline(p)]
        assert len(reapers) == 1, [cmdline(p) for p in w.children()]
        os.kill(w.proc.pid, signal.SIGKILL)  # the worker alone, not its group
        w.proc.wait(10)
        t0 = time.time()
        while b"multiprocessing.spawn" in cmdline(reapers[0]):
            assert time.time() - t0 < 30, "the reaper outlived its worker"
            time.sleep(0.2)
    finally:
        try:
            os.killpg(w.proc.pid, signal.SIGKILL)
        except ProcessLookupError:
            pass
        w._log.close()


def test_a_killed_workers_zombie_child_counts_as_gone():
    # Killing a worker's process group can leave the child that ran the job a zombie (its
    # parent died with it; a container's PID 1 may never reap it), which kill(pid, 0) still
    # finds: the job must count as orphaned at once, not after its lease (71 s in CI before).
    import socket
    import subprocess
    import sys
    from datetime import datetime

    from workers import runtime

    child = subprocess.Popen([sys.executable, "-c", "pass"])
    alive = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"])
    try:
        deadline = time.time() + 10
        while time.time() < deadline:  # exited, not reaped: a zombie
            with open(f"/proc/{child.pid}/stat", "rb") as fh:
                if fh.read().rsplit(b")", 1)[1].split()[0] == b"Z":
                    break
            time.sleep(0.05)
        now = datetime.now(UTC)
        host = socket.gethostname()
        zombie_job = Job(state=JobState.running, worker=f"{host}:{child.pid}", heartbeat_at=now)
        alive_job = Job(state=JobState.running, worker=f"{host}:{alive.pid}", heartbeat_at=now)
        assert runtime._owner_dead(zombie_job, 600)
        assert not runtime._owner_dead(alive_job, 600)
    finally:
        alive.kill()
        alive.wait()
        child.wait()
