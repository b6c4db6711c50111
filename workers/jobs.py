"""Job bodies: fetch inputs by id, call ``services``, store results. No science here."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from services.db.models import Artifact, CaptureSession, Exemplar, SessionState
from services.db.session import session_scope
from services.errors import InvalidInput, NotFound
from services.progress import scaled
from workers.artifacts import fetch, store_folder
from workers.runtime import JobContext


# --------------------------------------------------------------------------- measure
def _materialize_session(ctx: JobContext, session_id: str) -> tuple[Path, dict[str, Any]]:
    """Write the session's manifest and frames into the job's scratch folder."""
    with session_scope(ctx.db_url) as db:
        sess = db.get(CaptureSession, session_id)
        if sess is None:
            raise NotFound(f"capture session {session_id} no longer exists")
        manifest = dict(sess.manifest)
        frames = [(f.file, f.object_key) for f in sess.frames]
        info = {"subject_id": sess.subject_id, "region": sess.region}
    folder = ctx.workdir / "session"
    folder.mkdir(parents=True, exist_ok=True)
    store = ctx.store
    for i, (name, key) in enumerate(frames):
        if not key:
            raise InvalidInput(f"frame {name}: not uploaded")
        fetch(store, key, folder / name)
        ctx.progress(0.1 * (i + 1) / len(frames), f"fetched {name}")
    (folder / "session.json").write_text(json.dumps(manifest, indent=2))
    return folder, info


def measure(ctx: JobContext) -> dict[str, Any]:
    from services.measure import process_session

    session_id = ctx.params["session_id"]
    with session_scope(ctx.db_url) as db:  # a retried job that already made its exemplar is done
        done = db.query(Exemplar).filter(Exemplar.job_id == ctx.job_id).first()
        if done is not None:
            return {"exemplar_id": done.id}
    try:
        folder, info = _materialize_session(ctx, session_id)
        out = ctx.workdir / "exemplar"
        report = process_session(folder, out, progress=scaled(ctx.progress, 0.1, 0.9))
    except InvalidInput:
        _mark_session(ctx, session_id, SessionState.failed)
        raise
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
    return {"exemplar_id": exemplar_id, "report": _summary(report)}


def _summary(report: dict[str, Any]) -> dict[str, Any]:
    keep = ("brdf", "normals", "timings", "displacement")
    return {k: report[k] for k in keep if k in report}


def _mark_session(ctx: JobContext, session_id: str, state: SessionState) -> None:
    with session_scope(ctx.db_url) as db:
        sess = db.get(CaptureSession, session_id)
        if sess is not None:
            sess.state = state


def exemplar_folder(ctx: JobContext, exemplar_id: str, dest: Path, *, only: tuple[str, ...] | None = None) -> Path:
    """Rebuild an exemplar's on-disk folder (SPEC section 5) from its artifacts (``only``: those files)."""
    with session_scope(ctx.db_url) as db:
        ex = db.get(Exemplar, exemplar_id)
        if ex is None:
            raise NotFound(f"exemplar {exemplar_id} no longer exists")
        arts = [(a.name, a.key) for a in db.query(Artifact).filter(Artifact.exemplar_id == exemplar_id)]
    store = ctx.store
    for name, key in arts:
        if name.startswith("previews/") or (only is not None and name not in only):
            continue
        fetch(store, key, dest / name)
    return dest


# The synthesis and render bodies are defined in workers/jobs_synthesis.py and
# workers/jobs_render.py; they are imported here so tasks find one module.
from workers.jobs_render import render  # noqa: E402,F401
from workers.jobs_synthesis import synthesis, synthesis_stitch, synthesis_tile  # noqa: E402,F401
