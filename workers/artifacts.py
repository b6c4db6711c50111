"""Storing job outputs as artifacts: object store by content address, then a database row."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from sqlalchemy.orm import Session

from services.db.models import Artifact
from services.storage import content_type

_KIND_BY_NAME = {
    "normals.exr": "normal",
    "diffuse_normals.exr": "normal",
    "displacement.exr": "displacement",
    "specular_albedo.exr": "specular_albedo",
    "diffuse_albedo.exr": "diffuse_albedo",
    "single_scatter_albedo.exr": "single_scatter_albedo",
    "source_map.exr": "source_map",
    "brdf.json": "brdf",
    "report.json": "report",
}


def kind_of(path: Path, base: Path) -> str:
    rel = path.relative_to(base).as_posix()
    if rel.startswith("previews/"):
        return "preview"
    return _KIND_BY_NAME.get(path.name, "file")


def store_folder(db: Session, store, folder: Path, *, job_id: str | None = None,
                 exemplar_id: str | None = None, scan_id: str | None = None,
                 meta: dict[str, Any] | None = None) -> dict[str, str]:
    """Store every file under ``folder``; returns {relative name: artifact id}."""
    out: dict[str, str] = {}
    for path in sorted(p for p in folder.rglob("*") if p.is_file()):
        rel = path.relative_to(folder).as_posix()
        out[rel] = store_file(db, store, path, name=rel, kind=kind_of(path, folder), job_id=job_id,
                              exemplar_id=exemplar_id, scan_id=scan_id, meta=meta).id
    return out


def store_file(db: Session, store, path: Path, *, name: str, kind: str, job_id: str | None = None,
               exemplar_id: str | None = None, scan_id: str | None = None,
               meta: dict[str, Any] | None = None) -> Artifact:
    """One artifact; a second call for the same (owner, name, bytes) returns the first row."""
    key, size = store.put_file(path)
    q = db.query(Artifact).filter(Artifact.name == name, Artifact.key == key,
                                  Artifact.job_id == job_id, Artifact.exemplar_id == exemplar_id,
                                  Artifact.scan_id == scan_id)
    existing = q.first()
    if existing is not None:
        return existing
    art = Artifact(name=name, kind=kind, key=key, size=size, content_type=content_type(path),
                   job_id=job_id, exemplar_id=exemplar_id, scan_id=scan_id, meta=meta or {})
    db.add(art)
    db.flush()
    return art


def fetch(store, key: str, dest: Path) -> Path:
    """Bring an object to a local path (a link-free copy for the local store too)."""
    if dest.exists():
        return dest
    return store.get_to_file(key, dest)
