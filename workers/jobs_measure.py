"""Measure job body: a committed capture session into an exemplar (issue 3; docs/jobs.md).

Fetches the session by id (:func:`workers.inputs.session_folder`), runs
:func:`services.measure.process_session`, stores the exemplar folder as artifacts of a new
``Exemplar`` row keyed by this job (a retried job that made its exemplar is done), and queues a
render of it and its check against the photographs (:mod:`workers.jobs_check`). No science here.
"""

from __future__ import annotations

import json
from typing import Any

from services.db.models import CaptureSession, Exemplar, SessionState
from services.db.session import session_scope
from services.errors import JobCancelled, TransientError
from services.progress import scaled
from workers.artifacts import store_folder
from workers.inputs import session_folder
from workers.runtime import JobContext

__all__ = ["measure"]


def measure(ctx: JobContext) -> dict[str, Any]:
    """Any failure but a cancellation or a transient one that will be retried (MemoryError
    included) marks the session ``failed``; the reason is the measure job's ``error`` (the
    session's ``measure_job_id``), shown as the session's ``failure``."""
    session_id = ctx.params["session_id"]
    try:
        return _measure(ctx, session_id)
    except JobCancelled:
        raise
    except TransientError:
        if not ctx.can_retry:  # the last attempt: the job fails, and so does its session
            _mark_session(ctx, session_id, SessionState.failed)
        raise
    except Exception:  # MemoryError is one
        _mark_session(ctx, session_id, SessionState.failed)
        raise


def _measure(ctx: JobContext, session_id: str) -> dict[str, Any]:
    with session_scope(ctx.db_url) as db:  # a retried job that already made its exemplar is done
        done = db.query(Exemplar).filter(Exemplar.job_id == ctx.job_id).first()
        if done is not None:
            return {"exemplar_id": done.id}
    folder, info = session_folder(ctx, session_id)
    from services.measure import process_session

    out = ctx.workdir / "exemplar"
    report = process_session(folder, out, progress=scaled(ctx.progress, 0.1, 0.9))
    ctx.progress(0.9, "storing the exemplar")
    brdf = json.loads((out / "brdf.json").read_text())
    from services.imageio import read_map

    disp = read_map(out / "displacement.exr", "displacement")
    with session_scope(ctx.db_url) as db:
        ex = Exemplar(subject_id=info["subject_id"], region=info["region"],
                      pixel_size_um=float(disp.pixel_size_um), width=disp.shape[1], height=disp.shape[0],
                      brdf=brdf, report=report, session_id=session_id, job_id=ctx.job_id)
        db.add(ex)
        db.flush()
        ex.maps = store_folder(db, ctx.store, out, exemplar_id=ex.id, job_id=ctx.job_id)
        sess = db.get(CaptureSession, session_id)
        if sess is not None:
            sess.state = SessionState.measured
            sess.exemplar_id = ex.id
        exemplar_id = ex.id
    ctx.then("render", {"exemplar_id": exemplar_id})
    ctx.then("exemplar_check", {"exemplar_id": exemplar_id})  # its own job: the measurement's time stays
    return {"exemplar_id": exemplar_id, "report": _summary(report)}


def _summary(report: dict[str, Any]) -> dict[str, Any]:
    keep = ("brdf", "normals", "timings", "displacement")
    return {k: report[k] for k in keep if k in report}


def _mark_session(ctx: JobContext, session_id: str, state: SessionState) -> None:
    with session_scope(ctx.db_url) as db:
        sess = db.get(CaptureSession, session_id)
        if sess is not None:
            sess.state = state
