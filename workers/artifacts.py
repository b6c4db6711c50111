"""Storing job outputs as artifacts: object store by content address, then a database row."""

from __future__ import annotations

import io
import os
import uuid
from pathlib import Path
from typing import Any

import numpy as np
from sqlalchemy.orm import Session

from services.db.models import Artifact
from services.errors import InvalidInput, NotFound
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
    """Bring an object to a local path (a link-free copy for the local store too).

    Written under a temporary name and renamed: a file at ``dest`` is always complete, also
    when two processes of one machine fetch it at once into a shared cache.
    """
    if dest.exists():
        return dest
    dest.parent.mkdir(parents=True, exist_ok=True)
    tmp = dest.with_name(f".{dest.name}.{uuid.uuid4().hex[:8]}.part")
    try:
        store.get_to_file(key, tmp)
        os.replace(tmp, dest)
    finally:
        tmp.unlink(missing_ok=True)
    return dest


def fetch_npy_rows(store, key: str, dest: Path, row0: int, row1: int) -> Path:
    """Rows ``row0 .. row1`` (end excluded) of a stored C-order ``.npy`` array, as an ``.npy``
    of those rows alone at ``dest``: two ranged reads (the header, then the rows' bytes), so a
    tile that reads a window of the scan does not download all of it. Written under a
    temporary name and renamed, as ``fetch``."""
    if dest.exists():
        return dest
    head = b"".join(store.open_range(key, 0, 4095))
    f = io.BytesIO(head)
    version = np.lib.format.read_magic(f)
    read_header = np.lib.format.read_array_header_1_0 if version == (1, 0) else np.lib.format.read_array_header_2_0
    shape, fortran, dtype = read_header(f)
    if fortran or len(shape) < 1 or not 0 <= row0 < row1 <= shape[0]:
        raise InvalidInput(f"{key}: rows {row0}..{row1} of a {'Fortran' if fortran else 'C'}-order "
                           f"array of shape {shape}")
    offset = f.tell()
    row_bytes = int(np.prod(shape[1:], dtype=np.int64)) * dtype.itemsize
    dest.parent.mkdir(parents=True, exist_ok=True)
    tmp = dest.with_name(f".{dest.name}.{uuid.uuid4().hex[:8]}.part")
    try:
        out = np.lib.format.open_memmap(tmp, mode="w+", dtype=dtype, shape=(row1 - row0, *shape[1:]))
        flat = out.reshape(-1).view(np.uint8)
        at = 0
        for block in store.open_range(key, offset + row0 * row_bytes, offset + row1 * row_bytes - 1):
            flat[at:at + len(block)] = np.frombuffer(block, np.uint8)
            at += len(block)
        if at != flat.size:
            raise InvalidInput(f"{key}: {at} of {flat.size} bytes of rows {row0}..{row1} read")
        out.flush()
        del out, flat
        os.replace(tmp, dest)
    finally:
        tmp.unlink(missing_ok=True)
    return dest


def delete_artifacts(db: Session, artifacts: list[Artifact]) -> set[str]:
    """Delete artifact rows; returns the object keys no other row still names.

    Objects are content addressed, so the same bytes may belong to another job's artifact
    (two syntheses of one scan share ``meso.npy``): those keys are not returned. The caller
    commits, then removes the returned objects (``delete_objects``): a rolled-back deletion
    never loses bytes.
    """
    keys = {a.key for a in artifacts}
    for a in artifacts:
        db.delete(a)
    db.flush()
    still = {k for (k,) in db.query(Artifact.key).filter(Artifact.key.in_(keys))} if keys else set()
    return keys - still


def delete_objects(store, keys) -> int:
    """Remove objects from the store (already gone: fine). Returns how many were asked."""
    for key in sorted(keys):
        try:
            store.delete(key)
        except NotFound:
            pass
    return len(keys)
