"""Fetching a job's inputs by id: what a job body reads, from the database and the object store
into a folder of this machine (docs/jobs.md: jobs pass ids, never local paths).

- :func:`session_folder`: a capture session's manifest and frames (SPEC section 4);
- :func:`exemplar_folder`: an exemplar's folder (SPEC section 5) from its artifacts;
- :func:`scan_files`: a face scan's maps (displacement, mask, specular albedo);
- :func:`job_outputs`: the stored outputs of a finished job (for its render);
- :func:`job_inputs`: the files a request stored as a job's inputs (a scan import's mesh and
  maps), by artifact id.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from services.db.models import Artifact, CaptureSession, Exemplar, FaceScan, Job
from services.db.session import session_scope
from services.errors import InvalidInput, NotFound
from workers.artifacts import fetch
from workers.runtime import JobContext

__all__ = ["exemplar_folder", "job_inputs", "job_outputs", "scan_files", "session_folder"]


def session_folder(ctx: JobContext, session_id: str) -> tuple[Path, dict[str, Any]]:
    """Write the session's manifest and frames into the job's scratch folder.

    Returns the folder and the session's ``subject_id`` and ``region``. Progress goes from 0
    to 0.1 as the frames arrive.
    """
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


def exemplar_folder(ctx: JobContext, exemplar_id: str, dest: Path, *, only: tuple[str, ...] | None = None) -> Path:
    """Rebuild an exemplar's on-disk folder (SPEC section 5) from its artifacts (``only``: those
    files); its previews and its check against the photographs (``check/``) are not fetched."""
    with session_scope(ctx.db_url) as db:
        ex = db.get(Exemplar, exemplar_id)
        if ex is None:
            raise NotFound(f"exemplar {exemplar_id} no longer exists")
        arts = [(a.name, a.key) for a in db.query(Artifact).filter(Artifact.exemplar_id == exemplar_id)]
    store = ctx.store
    for name, key in arts:
        if name.startswith(("previews/", "check/")) or (only is not None and name not in only):
            continue
        fetch(store, key, dest / name)
    return dest


def scan_files(ctx: JobContext, scan_id: str, dest: Path, only: tuple[str, ...] | None = None) -> dict[str, Path]:
    """A face scan's maps in ``dest`` ({map name: path}; ``only``: those maps)."""
    with session_scope(ctx.db_url) as db:
        scan = db.get(FaceScan, scan_id)
        if scan is None:
            raise NotFound(f"face scan {scan_id} no longer exists")
        maps = dict(scan.maps)
        keys = {name: db.get(Artifact, aid).key for name, aid in maps.items() if db.get(Artifact, aid)}
    out = {}
    for name, key in keys.items():
        if only is not None and name not in only:
            continue
        suffix = ".png" if name == "mask" else ".exr"
        out[name] = fetch(ctx.store, key, dest / f"{name}{suffix}")
    return out


def job_outputs(ctx: JobContext, job_id: str, dest: Path) -> Path:
    """A finished job's stored outputs (not its previews, nor kept intermediates) in ``dest``."""
    with session_scope(ctx.db_url) as db:
        job = db.get(Job, job_id)
        if job is None:
            raise NotFound(f"job {job_id} no longer exists")
        arts = [(a.name, a.key) for a in db.query(Artifact).filter(Artifact.job_id == job_id)
                if a.kind not in ("plan", "tile")]  # intermediates kept for debugging
    if not arts:
        raise InvalidInput(f"job {job_id} has no outputs to render")
    for name, key in arts:
        if not name.startswith("previews/"):
            fetch(ctx.store, key, dest / name)
    return dest


def job_inputs(ctx: JobContext, artifact_ids: dict[str, str], dest: Path) -> dict[str, Path]:
    """The job's input artifacts ({field: artifact id}, each named ``inputs/<file>``) in
    ``dest``: {field: path}, each under its stored file name."""
    with session_scope(ctx.db_url) as db:
        arts = {}
        for field, aid in artifact_ids.items():
            art = db.get(Artifact, aid)
            if art is None or art.job_id != ctx.job_id:
                raise NotFound(f"input {field} ({aid}) of job {ctx.job_id} no longer exists")
            arts[field] = (art.name.rpartition("/")[2], art.key)
    return {field: fetch(ctx.store, key, dest / name) for field, (name, key) in arts.items()}
