"""Retention: deleting scans, exemplars, sessions and job outputs, and collecting the store's
garbage (objects no row names).

The store is content addressed, so one object may belong to several rows (two syntheses of one
scan, an exemplar imported twice): a deletion removes the rows, and then only the objects that
no row names any more. Rows are deleted first and committed, objects after: a rolled-back
deletion never loses bytes, and a crash between the two leaves only garbage, which
``collect_garbage`` removes.

What a queued or running job uses is never deleted: ``users_of`` names those jobs and the API
answers 409. The rows that name objects are ``artifacts.key``, ``frames.object_key`` and
``uploads.object_key``.

``collect_garbage`` lists the content-addressed objects (``sha256/``) and removes those that no
row names and that are older than ``grace_s`` (default one hour): a job stores an object before
it commits the row that names it, and that object must not be taken in between.
"""

from __future__ import annotations

import time
from datetime import UTC, datetime
from typing import Any

from sqlalchemy import delete, select, update
from sqlalchemy.orm import Session

from services.db.models import (
    Artifact,
    CaptureSession,
    Exemplar,
    FaceScan,
    Frame,
    Job,
    JobState,
    Upload,
    UploadState,
)
from services.errors import NotFound

GC_GRACE_S = 3600.0
#: Job kinds whose outputs ``delete_job_outputs`` removes (a measurement's outputs are its
#: exemplar's maps: delete the exemplar instead).
OUTPUT_KINDS = ("synthesis", "render")
_ACTIVE = (JobState.queued, JobState.running)
#: Artifact kinds a synthesis makes for its own steps (its stitch deletes them).
INTERMEDIATE_KINDS = ("plan", "tile")


def referenced_keys(db: Session, keys: set[str] | None = None) -> set[str]:
    """The object keys some row names (of ``keys`` only, when given)."""
    out: set[str] = set()
    for col in (Artifact.key, Frame.object_key, Upload.object_key):
        stmt = select(col).where(col.is_not(None))
        if keys is not None:
            if not keys:
                return set()
            stmt = stmt.where(col.in_(sorted(keys)))
        out.update(k for (k,) in db.execute(stmt))
    return out


def users_of(db: Session, *, scan_id: str | None = None, exemplar_id: str | None = None,
             session_id: str | None = None, job_id: str | None = None) -> list[str]:
    """Ids of the queued or running jobs that read the scan, exemplar, session or job."""
    out = []
    for job in db.scalars(select(Job).where(Job.state.in_(_ACTIVE)).order_by(Job.created_at)):
        p = job.params or {}
        uses = (
            (scan_id is not None and p.get("scan_id") == scan_id)
            or (exemplar_id is not None and (
                p.get("exemplar_id") == exemplar_id
                or exemplar_id in (p.get("exemplars") or {}).values()))
            or (session_id is not None and job.session_id == session_id)
            or (job_id is not None and job.id != job_id and job_id in (
                p.get("job_id"), p.get("root_job_id")))
        )
        if uses:
            out.append(job.id)
    return out


def _drop_artifacts(db: Session, where) -> set[str]:
    keys = {k for (k,) in db.execute(select(Artifact.key).where(where))}
    db.execute(delete(Artifact).where(where))
    return keys


def delete_scan(db: Session, scan: FaceScan) -> set[str]:
    """Delete a scan and its artifacts; returns the keys to remove once committed
    (``orphans``)."""
    keys = _drop_artifacts(db, Artifact.scan_id == scan.id)
    db.delete(scan)
    return keys


def delete_exemplar(db: Session, ex: Exemplar) -> set[str]:
    """Delete an exemplar and its artifacts; its session forgets it."""
    keys = _drop_artifacts(db, Artifact.exemplar_id == ex.id)
    db.execute(update(CaptureSession).where(CaptureSession.exemplar_id == ex.id)
               .values(exemplar_id=None))
    db.delete(ex)
    return keys


def delete_session(db: Session, sess: CaptureSession) -> set[str]:
    """Delete a capture session with its frames and uploads (the raw captures); an exemplar
    measured from it stays (it forgets the session). Jobs keep their history."""
    keys = {k for (k,) in db.execute(select(Frame.object_key).where(
        Frame.session_id == sess.id, Frame.object_key.is_not(None)))}
    keys |= {k for (k,) in db.execute(select(Upload.object_key).where(
        Upload.session_id == sess.id, Upload.object_key.is_not(None)))}
    db.execute(update(Exemplar).where(Exemplar.session_id == sess.id).values(session_id=None))
    db.execute(delete(Upload).where(Upload.session_id == sess.id))
    db.delete(sess)
    return keys


def uploads_in_progress(db: Session, session_id: str) -> list[str]:
    return list(db.scalars(select(Upload.id).where(
        Upload.session_id == session_id, Upload.state == UploadState.in_progress)))


def delete_job_outputs(db: Session, job: Job) -> set[str]:
    """Delete the artifacts of a finished synthesis or render job and of its children; the
    job row stays, its result saying when its outputs were deleted."""
    ids = [job.id, *db.scalars(select(Job.id).where(Job.parent_id == job.id))]
    keys = _drop_artifacts(db, Artifact.job_id.in_(ids))
    job.result = {**(job.result or {}), "outputs_deleted_at": datetime.now(UTC).isoformat()}
    return keys


def orphans(db: Session, keys: set[str]) -> set[str]:
    """Of ``keys``, those no row names (call after the deletion is flushed)."""
    db.flush()
    return set(keys) - referenced_keys(db, set(keys))


def remove_objects(store, keys: set[str]) -> int:
    """Remove objects from the store (already gone: fine); returns how many were removed."""
    n = 0
    for key in sorted(keys):
        try:
            store.delete(key)
            n += 1
        except NotFound:
            pass
    return n


def expire(db_url: str, store, *, outputs_days: float | None = None,
           intermediates_days: float | None = None, dry_run: bool = True,
           now: datetime | None = None) -> dict[str, Any]:
    """The retention policy: delete what is older than its period.

    - ``outputs_days``: the outputs of ``synthesis`` and ``render`` jobs that finished that many
      days ago (``delete_job_outputs``), unless a queued or running job reads them;
    - ``intermediates_days``: the plan and tile artifacts left by synthesis jobs that ended
      that many days ago without their stitch deleting them (failed, cancelled, or
      ``MICROGEO_KEEP_INTERMEDIATES``); a retry after that plans the face again.

    Returns ``{"jobs": [ids whose outputs go], "intermediates": [root ids], "artifacts": n,
    "removed": objects removed, "dry_run"}``.
    """
    from datetime import timedelta

    from services.db.session import session_scope

    now = now or datetime.now(UTC)
    out: dict[str, Any] = {"jobs": [], "intermediates": [], "artifacts": 0, "removed": 0,
                           "dry_run": dry_run}
    keys: set[str] = set()
    with session_scope(db_url) as db:
        finished = (JobState.succeeded, JobState.failed, JobState.cancelled)
        if outputs_days is not None:
            cut = now - timedelta(days=outputs_days)
            for job in db.scalars(select(Job).where(
                    Job.kind.in_(OUTPUT_KINDS), Job.parent_id.is_(None),
                    Job.state.in_(finished), Job.finished_at <= cut)):
                if (job.result or {}).get("outputs_deleted_at") or users_of(db, job_id=job.id):
                    continue
                n = db.query(Artifact).filter(Artifact.job_id == job.id,
                                              Artifact.kind.not_in(INTERMEDIATE_KINDS)).count()
                if not n:  # nothing but intermediates: those follow intermediates_days
                    continue
                out["jobs"].append(job.id)
                out["artifacts"] += n
                if not dry_run:
                    keys |= delete_job_outputs(db, job)
        if intermediates_days is not None:
            cut = now - timedelta(days=intermediates_days)
            for root in db.scalars(select(Job).where(
                    Job.kind == "synthesis", Job.state.in_(finished), Job.finished_at <= cut)):
                ids = [root.id, *db.scalars(select(Job.id).where(Job.parent_id == root.id))]
                where = Artifact.job_id.in_(ids) & Artifact.kind.in_(INTERMEDIATE_KINDS)
                n = db.query(Artifact).filter(where).count()
                if not n:
                    continue
                out["intermediates"].append(root.id)
                out["artifacts"] += n
                if not dry_run:
                    keys |= _drop_artifacts(db, where)
        if not dry_run:
            loose = orphans(db, keys)
            db.commit()
            out["removed"] = remove_objects(store, loose)
    return out


def collect_garbage(db_url: str, store, *, dry_run: bool = True, grace_s: float = GC_GRACE_S,
                    now: float | None = None) -> dict[str, Any]:
    """Find (and unless ``dry_run`` remove) the objects no row names, older than ``grace_s``.

    Returns ``{"objects", "bytes", "unreferenced": [{"key", "size", "age_s"}], "young"
    (unreferenced but within the grace), "removed", "removed_bytes", "dry_run"}``. Before
    removing, the references are read again, so a row committed meanwhile keeps its object.
    """
    from services.db.session import session_scope

    now = time.time() if now is None else now
    objects = store.list_objects()
    with session_scope(db_url) as db:
        refs = referenced_keys(db)
    loose = [(k, s, now - m) for k, s, m in objects if k not in refs]
    old = [(k, s, a) for k, s, a in loose if a >= grace_s]
    out: dict[str, Any] = {
        "objects": len(objects),
        "bytes": sum(s for _, s, _ in objects),
        "unreferenced": [{"key": k, "size": s, "age_s": round(a, 1)} for k, s, a in old],
        "young": len(loose) - len(old),
        "removed": 0,
        "removed_bytes": 0,
        "dry_run": dry_run,
    }
    if dry_run or not old:
        return out
    with session_scope(db_url) as db:
        still = referenced_keys(db, {k for k, _, _ in old})
    gone = [(k, s) for k, s, _ in old if k not in still]
    out["removed"] = remove_objects(store, {k for k, _ in gone})
    out["removed_bytes"] = sum(s for _, s in gone)
    return out
