"""The job runtime every task shares: claim, heartbeat, progress, cancellation, completion.

A task is ``run_job(job_id, body)`` where ``body(ctx)`` does the work through ``services`` and
returns the job's result dict. The runtime

- claims the job row (queued, or running with a dead owner or a stale heartbeat), so a
  duplicate delivery of a finished or live job does nothing;
- beats a heartbeat from a thread while the body runs, so other workers can tell a live job
  from one whose worker was killed (``requeue_stale``);
- turns ``ctx.progress`` into job-row updates and cancellation checks (``JobCancelled``);
- writes the final state, fires webhooks, and starts follow-up jobs after the commit;
- fans a job out to child jobs and back in (``FanOut``: ``spawn_children`` / ``child_done``),
  with the counter in the parent's row under its lock, so any broker and any machine works;
- removes this machine's cached inputs of root jobs that have ended (``sweep_caches``).
"""

from __future__ import annotations

import os
import re
import shutil
import socket
import threading
import time
import traceback
from collections.abc import Callable
from dataclasses import dataclass, field
from datetime import UTC, datetime, timedelta
from pathlib import Path
from typing import Any

from sqlalchemy import func, select

from services.db.models import Job, JobState
from services.db.session import session_scope
from services.errors import InvalidInput, JobCancelled, NotFound
from services.settings import Settings, get_settings
from services.storage import open_store

HEARTBEAT_S = 5.0
CHILDREN = "children"  # Job.worker of a job that waits on its child jobs
_PROGRESS_MIN_INTERVAL_S = 0.5
_DIGITS = re.compile(r"\d+(?:\.\d+)?")


def worker_identity() -> str:
    return f"{socket.gethostname()}:{os.getpid()}"


def cache_dir(settings: Settings, root_job_id: str) -> Path:
    """This machine's folder for a root job's fetched inputs, shared by its jobs run here.

    Computed on each machine from its own settings: no job parameter carries a local path.
    Removed by ``sweep_caches`` once the root job has ended.
    """
    return settings.work_dir / "cache" / root_job_id


def _now() -> datetime:
    return datetime.now(UTC)


def _aware(t: datetime | None) -> datetime | None:
    if t is not None and t.tzinfo is None:
        return t.replace(tzinfo=UTC)
    return t


def _process_gone(pid: int) -> bool:
    """No process ``pid`` on this host, or only its zombie: a killed worker's child whose
    parent died with it stays a zombie until something reaps it (at once under a reaping
    init, never under a container's plain PID 1), and ``kill(pid, 0)`` still finds it."""
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return True
    except PermissionError:
        return False
    try:
        with open(f"/proc/{pid}/stat", "rb") as fh:
            state = fh.read().rsplit(b")", 1)[1].split()[0]
    except (OSError, IndexError):
        return False  # no /proc (not Linux): the heartbeat's lease decides
    return state in (b"Z", b"X")


def _owner_dead(job: Job, lease_s: float) -> bool:
    """A running job's owner is gone: same host and no such process (or its zombie), or
    heartbeat too old."""
    if job.worker == CHILDREN:
        return False  # waiting on child jobs, which have leases of their own
    beat = _aware(job.heartbeat_at)
    if beat is None or (_now() - beat).total_seconds() > lease_s:
        return True
    if job.worker and ":" in job.worker:
        host, pid = job.worker.rsplit(":", 1)
        if host == socket.gethostname() and pid.isdigit():
            if int(pid) == os.getpid():
                return False
            return _process_gone(int(pid))
    return False


@dataclass
class JobContext:
    """What a task body gets: its job's params, the store, a scratch folder, progress."""

    job_id: str
    kind: str
    params: dict[str, Any]
    settings: Settings
    attempt: int
    workdir: Path
    _last: float = 0.0
    _log: list[str] = field(default_factory=list)
    follow_ups: list[tuple[str, dict[str, Any]]] = field(default_factory=list)
    deferred: bool = False
    can_retry: bool = True  # False on the last attempt: a TransientError then fails the job
    _stage_key: str | None = None
    _stage_last: str = ""
    _stage_t0: float = 0.0
    #: a running job whose progress and message follow this job's (a follow-up that ends its
    #: parent shows its work on the job the user waits on)
    shown_on: str | None = None

    @property
    def db_url(self) -> str:
        return self.settings.database_url

    @property
    def store(self):
        return open_store(self.settings.store_url, s3_endpoint_url=self.settings.s3_endpoint_url or None)

    def log(self, line: str) -> None:
        stamp = time.strftime("%H:%M:%S")
        self._log.append(f"{stamp} {line}")

    def progress(self, fraction: float, message: str = "", *, force: bool = False) -> None:
        """Record progress (0..1) and stop here if the job was cancelled.

        Each new stage (a message that differs from the last one other than in its numbers:
        ``tile 3/9`` and ``tile 4/9`` are one stage) ends the previous stage with a log line
        that gives its time, so every job's log shows where its time went."""
        now = time.monotonic()
        if message:
            self._stage_change(message, now)
        if not force and now - self._last < _PROGRESS_MIN_INTERVAL_S and fraction < 1.0:
            return
        self._last = now
        with session_scope(self.db_url) as db:
            job = db.get(Job, self.job_id)
            if job is None:
                raise JobCancelled("job deleted")
            if job.cancel_requested:
                raise JobCancelled("cancel requested")
            job.progress = float(min(max(fraction, 0.0), 1.0))
            if message:
                job.message = message
            job.heartbeat_at = _now()
            shown = db.get(Job, self.shown_on) if self.shown_on else None
            if shown is not None and shown.state == JobState.running:
                shown.progress = max(shown.progress or 0.0, min(job.progress, 0.99))
                shown.message = job.message
            if self._log:
                job.log = (job.log or "") + "\n".join(self._log) + "\n"
                self._log.clear()

    def _stage_change(self, message: str, now: float) -> None:
        key = _DIGITS.sub("#", message)
        if key == self._stage_key:
            self._stage_last = message
            return
        self.end_stage(now)
        self._stage_key, self._stage_last, self._stage_t0 = key, message, now

    def end_stage(self, now: float | None = None) -> None:
        """Log the running stage's time (called at each new stage and when the body ends)."""
        if self._stage_key is not None:
            now = time.monotonic() if now is None else now
            self.log(f"{self._stage_last}: {now - self._stage_t0:.2f} s")
            self._stage_key = None

    def defer_to_children(self) -> None:
        """Leave this job running when the body returns: its child jobs will finish it."""
        self.deferred = True

    def then(self, kind: str, params: dict[str, Any]) -> None:
        """Queue a follow-up job once this one has succeeded (chained, not waited on)."""
        self.follow_ups.append((kind, params))


def _claim(job_id: str, settings: Settings) -> tuple[str, dict[str, Any], int] | None:
    with session_scope(settings.database_url) as db:
        job = db.execute(select(Job).where(Job.id == job_id).with_for_update()).scalar_one_or_none()
        if job is None:
            return None
        if job.state == JobState.running and not _owner_dead(job, settings.job_lease_s):
            return None  # a live worker has it
        if job.state not in (JobState.queued, JobState.running):
            return None  # finished: a duplicate delivery
        if job.cancel_requested:
            job.state = JobState.cancelled
            job.finished_at = _now()
            return None
        resumed = job.state == JobState.running
        job.state = JobState.running
        job.attempts = (job.attempts or 0) + 1
        job.worker = worker_identity()
        job.started_at = job.started_at or _now()
        job.heartbeat_at = _now()
        job.message = "restarted after its worker was lost" if resumed else "running"
        if resumed:
            job.log = (job.log or "") + f"{time.strftime('%H:%M:%S')} previous worker lost; attempt {job.attempts}\n"
        return job.kind, dict(job.params or {}), job.attempts


def _heartbeat(job_id: str, settings: Settings, stop: threading.Event) -> None:
    while not stop.wait(HEARTBEAT_S):
        try:
            with session_scope(settings.database_url) as db:
                job = db.get(Job, job_id)
                if job is None or job.state != JobState.running:
                    return
                job.heartbeat_at = _now()
        except Exception:  # noqa: BLE001, S110 - a missed beat is not fatal; the next one tries again
            pass


def _finish(job_id: str, settings: Settings, *, state: JobState, result: dict | None = None,
            error: str | None = None, message: str = "", log: list[str] | None = None,
            timings: dict | None = None) -> None:
    with session_scope(settings.database_url) as db:
        job = db.get(Job, job_id)
        if job is None:
            return
        job.state = state
        job.finished_at = _now()
        if result is not None:
            job.result = result
        job.error = error
        if state == JobState.succeeded:
            job.progress = 1.0
        job.message = message or state.value
        if timings:
            job.timings = {**(job.timings or {}), **timings}
        if log:
            job.log = (job.log or "") + "\n".join(log) + "\n"


def run_job(job_id: str, body: Callable[[JobContext], dict[str, Any]], *, settings: Settings | None = None,
            can_retry: bool = True) -> str:
    """Run one job to its end state; returns that state's name (or 'skipped').

    A :class:`TransientError` puts the job back in the queue and is raised again for Celery's
    retry while ``can_retry``; on the last attempt it fails the job like any other error (a job
    must never be left queued with no message to run it)."""
    settings = settings or get_settings()
    claimed = _claim(job_id, settings)
    if claimed is None:
        return "skipped"
    kind, params, attempt = claimed
    workdir = settings.work_dir / job_id
    workdir.mkdir(parents=True, exist_ok=True)
    ctx = JobContext(job_id=job_id, kind=kind, params=params, settings=settings, attempt=attempt, workdir=workdir,
                     can_retry=can_retry)
    stop = threading.Event()
    beat = threading.Thread(target=_heartbeat, args=(job_id, settings, stop), daemon=True)
    beat.start()
    t0 = time.perf_counter()
    state = JobState.failed
    try:
        result = body(ctx) or {}
        ctx.end_stage()
        ctx.log(f"{'planned' if ctx.deferred else 'done'} in {time.perf_counter() - t0:.2f} s (attempt {attempt})")
        if ctx.deferred:
            _wait_for_children(job_id, settings, result, ctx._log, time.perf_counter() - t0)
            return "waiting"
        state = JobState.succeeded
        _finish(job_id, settings, state=state, result=result, log=ctx._log,
                timings={"total_s": round(time.perf_counter() - t0, 3)})
    except JobCancelled as exc:
        state = JobState.cancelled
        _finish(job_id, settings, state=state, message=f"cancelled: {exc}", log=ctx._log)
    except (InvalidInput, NotFound) as exc:
        _finish(job_id, settings, state=state, error=str(exc), message=f"failed: {exc}", log=ctx._log)
    except Exception as exc:
        from services.errors import TransientError

        if isinstance(exc, TransientError) and can_retry:
            # Back to queued so a retry (Celery autoretry) can claim it again.
            with session_scope(settings.database_url) as db:
                job = db.get(Job, job_id)
                if job is not None:
                    job.state = JobState.queued
                    job.message = f"transient error, will retry: {exc}"
            raise
        tb = traceback.format_exc(limit=8)
        _finish(job_id, settings, state=state, error=f"{type(exc).__name__}: {exc}",
                message=f"failed: {type(exc).__name__}: {exc}", log=[*ctx._log, tb])
    finally:
        stop.set()
        shutil.rmtree(workdir, ignore_errors=True)
    _after(job_id, state, ctx, settings)
    sweep_caches(settings)
    return state.value


def _wait_for_children(job_id: str, settings: Settings, result: dict, log: list[str], elapsed: float) -> None:
    with session_scope(settings.database_url) as db:
        job = db.get(Job, job_id)
        if job is None:
            return
        job.worker = CHILDREN
        job.result = {**(job.result or {}), **result}
        job.timings = {**(job.timings or {}), "plan_s": round(elapsed, 3)}
        if log:
            job.log = (job.log or "") + "\n".join(log) + "\n"


def complete_parent(parent_id: str, settings: Settings, *, state: JobState, result: dict | None = None,
                    message: str = "", error: str | None = None) -> None:
    """End a job that was waiting on its children, tell its webhooks, and tell its own parent
    where it is itself a fanned-out child (``_tell_parent``: a synthesis a render waits on)."""
    with session_scope(settings.database_url) as db:
        job = db.execute(select(Job).where(Job.id == parent_id).with_for_update()).scalar_one_or_none()
        if job is None or job.state != JobState.running:
            return
        kind = job.kind
        job.state = state
        job.finished_at = _now()
        job.result = {**(job.result or {}), **(result or {})}
        job.message = message or state.value
        job.error = error
        if state == JobState.succeeded:
            job.progress = 1.0
        started = _aware(job.started_at)
        if started:
            job.timings = {**(job.timings or {}), "total_s": round((_now() - started).total_seconds(), 3)}
    from workers import webhooks

    webhooks.job_finished(parent_id, settings)
    _tell_parent(parent_id, kind, state, settings, deferred=True)


def _tell_parent(job_id: str, kind: str, state: JobState, settings: Settings, *, deferred: bool) -> None:
    """A child job has ended: tell the parent waiting on it (``worker == CHILDREN``).

    A failed or cancelled child ends its parent so, the message naming the child. A succeeded
    ``deferred`` child (one that waited on children of its own and was ended by
    ``complete_parent``, so no ``child_done`` of its body counts it) is counted done in the
    parent's fan-out (``_mark_done``); the last one queues the parent's follow-up.
    """
    with session_scope(settings.database_url) as db:
        job = db.get(Job, job_id)
        parent = db.get(Job, job.parent_id) if job is not None and job.parent_id else None
        if parent is None or parent.worker != CHILDREN:
            return
        parent_id, error, params = parent.id, job.error, dict(job.params or {})
        fan = dict((parent.result or {}).get("fan_out") or {})
    if state in (JobState.failed, JobState.cancelled):
        complete_parent(parent_id, settings, state=state,
                        message=f"{kind} {job_id} {state.value}: {error or ''}".strip(), error=error)
    elif (state == JobState.succeeded and deferred and fan.get("child_kind") == kind
          and params.get(fan.get("key")) is not None):
        _mark_done(settings.database_url, parent_id, FanOut(kind, fan["key"], fan["then_kind"]),
                   int(params[fan["key"]]), dict(fan.get("then_params") or {}), progress=None,
                   message=f"{kind} {job_id} succeeded")


def _after(job_id: str, state: JobState, ctx: JobContext, settings: Settings) -> None:
    from workers import webhooks
    from workers.dispatch import create_job, enqueue

    if state == JobState.succeeded and ctx.follow_ups:
        made = []
        with session_scope(settings.database_url) as db:
            parent = db.get(Job, job_id)
            for kind, params in ctx.follow_ups:
                child = create_job(db, kind=kind, params=params, subject_id=parent.subject_id if parent else None,
                                   session_id=parent.session_id if parent else None,
                                   owner_token_id=parent.owner_token_id if parent else None)
                made.append((child.id, kind))
            if parent is not None:
                parent.result = {**(parent.result or {}), "follow_ups": [m[0] for m in made]}
        for cid, kind in made:
            enqueue(cid, kind)
    webhooks.job_finished(job_id, settings)
    if state in (JobState.failed, JobState.cancelled):
        _tell_parent(job_id, ctx.kind, state, settings, deferred=False)


def requeue_stale(settings: Settings | None = None) -> list[str]:
    """Re-queue running jobs whose worker is gone (killed, machine lost). Returns their ids."""
    from workers.dispatch import enqueue

    settings = settings or get_settings()
    stale: list[tuple[str, str]] = []
    with session_scope(settings.database_url) as db:
        for job in db.execute(select(Job).where(Job.state == JobState.running)).scalars():
            if _owner_dead(job, settings.job_lease_s):
                job.message = "worker lost; re-queued"
                stale.append((job.id, job.kind))
    for jid, kind in stale:
        enqueue(jid, kind)
    return [j for j, _ in stale]


def resend_stranded(settings: Settings | None = None) -> list[str]:
    """Send again the messages of queued jobs that no message will run. Returns their ids.

    A job's message can be lost while its row says queued: a worker killed while it held the
    message reserved or waiting for a retry's countdown (Redis gives such a message back only
    after the visibility timeout), a broker restarted without persistence, a crash between a
    commit and its send. The database is the record: a job queued for longer than the lease
    (``heartbeat_at`` is when its message was last sent) while its queue on the broker is empty
    is sent again. A duplicate is harmless (skipped at claim); with a backlog nothing is sent,
    so the queue never floods.
    """
    from workers.dispatch import enqueue, queue_depth

    settings = settings or get_settings()
    cutoff = _now() - timedelta(seconds=settings.job_lease_s)
    sent: list[tuple[str, str]] = []
    with session_scope(settings.database_url) as db:
        # Only the jobs queued past their lease leave the database (a backlog stays there).
        old = db.execute(select(Job).where(
            Job.state == JobState.queued,
            func.coalesce(Job.heartbeat_at, Job.created_at) < cutoff)).scalars().all()
        empty = {q: queue_depth(q) == 0 for q in {j.queue for j in old}}
        for job in old:
            if empty[job.queue] and not job.cancel_requested:
                job.heartbeat_at = _now()
                sent.append((job.id, job.kind))
    for jid, kind in sent:
        enqueue(jid, kind)
    return [j for j, _ in sent]



# --------------------------------------------------------------------------------------------
# Fan-out and fan-in


@dataclass(frozen=True)
class FanOut:
    """A job that fans out to ``child_kind`` jobs keyed ``0..total-1`` by the param ``key``,
    then, once every child has succeeded, to one ``then_kind`` job that finishes the parent.

    A child either marks itself done from its body (``child_done``: a synthesis' tiles) or, if
    it waits on children of its own, is counted when ``complete_parent`` ends it (a synthesis a
    face render fans out to). ``owned``: the children are jobs users see in their own right,
    with the parent's owner and subject (not steps of it, like tiles)."""

    child_kind: str
    key: str
    then_kind: str
    owned: bool = False


def spawn_children(ctx: JobContext, fan: FanOut, total: int, params: dict[str, Any], *,
                   child_params: dict[str, Any] | None = None) -> dict[str, int]:
    """Create the parent's children, or on a retry re-queue exactly what is missing.

    Succeeded and running children are kept; failed or cancelled ones are reset, queued ones
    sent again (their message may be lost; a duplicate is skipped at claim); missing ones are
    created with ``{**params, fan.key: i}`` (``child_params`` instead of ``params`` where the
    children's differ from the follow-up's). When every child has already succeeded (a retry
    after a failed follow-up) the follow-up (``params``) is queued instead. The parent then
    waits on its children (``defer_to_children``). Returns counts for the log.
    """
    from workers.dispatch import create_job, enqueue, reset_for_retry

    send: list[tuple[str, str]] = []
    counts = {"created": 0, "requeued": 0, "kept": 0}
    with session_scope(ctx.db_url) as db:
        parent = db.execute(select(Job).where(Job.id == ctx.job_id).with_for_update()).scalar_one()
        if parent.cancel_requested:  # asked to stop while it planned: no children, it ends cancelled
            raise JobCancelled("cancel requested")
        children = db.query(Job).filter(Job.parent_id == ctx.job_id, Job.kind == fan.child_kind).all()
        by_key = {int(c.params.get(fan.key)): c for c in children if c.params.get(fan.key) is not None}
        done = []
        for i in range(total):
            child = by_key.get(i)
            if child is None:
                owner = {"owner_token_id": parent.owner_token_id, "subject_id": parent.subject_id} if fan.owned else {}
                child = create_job(db, kind=fan.child_kind, parent_id=ctx.job_id,
                                   params={**(params if child_params is None else child_params), fan.key: i}, **owner)
                send.append((child.id, fan.child_kind))
                counts["created"] += 1
            elif child.state in (JobState.failed, JobState.cancelled):
                reset_for_retry(db, child)
                send.append((child.id, fan.child_kind))
                counts["requeued"] += 1
            elif child.state == JobState.queued:
                send.append((child.id, fan.child_kind))
                counts["requeued"] += 1
            else:
                counts["kept"] += 1
                if child.state == JobState.succeeded:
                    done.append(i)
        parent.result = {**(parent.result or {}),
                         "fan_out": {"child_kind": fan.child_kind, "key": fan.key, "then_kind": fan.then_kind,
                                     "then_params": params, "total": total, "done": done}}
        parent.worker = CHILDREN  # now, not when the body returns: a child may end first
        if len(done) == total:
            then = _follow_up_job(db, ctx.job_id, fan, params)
            if then is not None:
                send.append((then.id, fan.then_kind))
    for jid, kind in send:
        enqueue(jid, kind)
    ctx.defer_to_children()
    return counts


def _follow_up_job(db, parent_id: str, fan: FanOut, params: dict[str, Any]) -> Job | None:
    """The parent's follow-up, created or reset for a retry; None while one is queued or running."""
    from workers.dispatch import create_job, reset_for_retry

    then = db.query(Job).filter(Job.parent_id == parent_id, Job.kind == fan.then_kind).first()
    if then is None:
        return create_job(db, kind=fan.then_kind, parent_id=parent_id, params=dict(params))
    if then.state in (JobState.failed, JobState.cancelled):
        return reset_for_retry(db, then)
    if then.state == JobState.queued:
        return then  # sent again: its message may be lost
    return None


def child_done(ctx: JobContext, fan: FanOut, params: dict[str, Any], *, progress: tuple[float, float] = (0.0, 1.0)) -> bool:
    """Record that this child's output is stored; the last one queues the follow-up, once.

    The completion is counted in the parent's row under its lock (``fan_out.done``), not from
    the children's states: two children finishing together each see the other's mark. Moves the
    parent's progress within ``progress``. Returns True when this call queued the follow-up.
    """
    return _mark_done(ctx.db_url, ctx.params["root_job_id"], fan, int(ctx.params[fan.key]), params,
                      progress=progress)


def _mark_done(db_url: str, root: str, fan: FanOut, key: int, params: dict[str, Any], *,
               progress: tuple[float, float] | None, message: str | None = None) -> bool:
    """``child_done``'s count: child ``key`` of ``root`` is done (``progress`` None: leave the
    parent's progress; ``message`` instead of ``done/total``)."""
    then_id = None
    with session_scope(db_url) as db:
        parent = db.execute(select(Job).where(Job.id == root).with_for_update()).scalar_one_or_none()
        if parent is None or parent.state != JobState.running:
            return False  # failed or cancelled meanwhile: a retry decides what runs
        result = dict(parent.result or {})
        state = dict(result.get("fan_out") or {})
        total = int(state.get("total", 0))
        done = sorted(set(state.get("done", [])) | {key})
        state["done"] = done
        parent.result = {**result, "fan_out": state}
        if progress is not None:
            lo, hi = progress
            parent.progress = max(parent.progress or 0.0, min(hi, lo + (hi - lo) * len(done) / max(total, 1)))
        parent.message = message or f"{len(done)}/{total} {fan.child_kind.split('_')[-1]}s"
        if total and len(done) >= total:
            then = _follow_up_job(db, root, fan, params)
            then_id = then.id if then is not None else None
    if then_id:
        from workers.dispatch import enqueue

        enqueue(then_id, fan.then_kind)
    return then_id is not None


def collect_store_garbage(settings: Settings) -> dict[str, Any]:
    """The reaper's retention and garbage pass (``services.retention``): outputs and left-over
    intermediates past their retention, then the store objects no row names, older than the
    grace. Idempotent, so several machines may run it."""
    from services.retention import collect_garbage, expire

    store = open_store(settings.store_url, s3_endpoint_url=settings.s3_endpoint_url or None)
    out: dict[str, Any] = {}
    if settings.retention_outputs_days is not None or settings.retention_intermediates_days is not None:
        out["expired"] = expire(settings.database_url, store, outputs_days=settings.retention_outputs_days,
                                intermediates_days=settings.retention_intermediates_days, dry_run=False)
    out["gc"] = collect_garbage(settings.database_url, store, dry_run=False)
    return out


def sweep_caches(settings: Settings) -> list[str]:
    """Remove this machine's cached inputs (``cache_dir``) of root jobs that have ended."""
    base = settings.work_dir / "cache"
    try:
        roots = [p.name for p in base.iterdir() if p.is_dir()]
    except FileNotFoundError:
        return []
    if not roots:
        return []
    try:
        with session_scope(settings.database_url) as db:
            live = {j.id for j in db.query(Job).filter(Job.id.in_(roots)) if not j.state.finished}
    except Exception:  # noqa: BLE001 - the database is unreachable: keep everything, sweep next time
        return []
    gone = [r for r in roots if r not in live]
    for r in gone:
        shutil.rmtree(base / r, ignore_errors=True)
    return gone
