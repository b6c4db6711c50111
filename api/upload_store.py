"""Where an upload's bytes live until its frame is published, and the verification that
publishes it (the routes are in ``api.routers.uploads``, the wire protocol in ``api.tus``).

The upload's state (offset, length, sha256, state) is a database row, and the offset in the
database is the truth. Where the partial bytes live depends on the object store:

- A local (``file://``) store is one machine: partial bytes live in
  ``$MICROGEO_HOME/uploads/<id>.part``. A PATCH holds an exclusive ``flock`` on that file,
  truncates it to the offset in the database, appends the chunk, ``fsync``s and only then
  advances the offset: a crash at any point leaves the database offset true, and the next PATCH
  discards any bytes past it.
- An S3 store serves several API machines, so any replica may take the next PATCH. Each PATCH
  spools its chunk to a local temporary file; once the chunk is complete (and its
  ``Upload-Checksum`` matches) it is stored as a *staging object* ``uploads/<id>/<offset:020d>``
  under the store's prefix, and only then is the offset in the database advanced. A chunk that
  fails its checksum, or whose client disconnects with a checksum given, is never stored.
  Staging objects past the database offset (a replica that crashed between storing and
  committing) are overwritten by the next PATCH at that offset, or ignored: the file is
  assembled by following the chain of chunks from offset 0 (``0``, then ``0 + size``, ...) up
  to ``Upload-Length``. The replica that receives the last byte streams the chain in offset
  order into a local temporary file while hashing it, verifies the SHA-256 against the
  manifest, stores the file at its content address and deletes the staging objects; the chunk
  that completes the file, the offset and the frame's publication are committed together, so
  a failure while finishing leaves the last chunk to be sent again. Staging objects rather than
  S3 multipart uploads (one part per PATCH) because S3 requires 5 MiB for every part but the
  last, while tus clients choose their chunk size freely (and a PATCH cut off midway leaves
  any number of bytes); staging objects take any size, and re-sending a chunk simply replaces
  its object.
  Two PATCHes on one upload never interleave: on PostgreSQL the PATCH (and DELETE) holds
  ``SELECT ... FOR UPDATE NOWAIT`` on the upload's row for its whole duration, which works
  across machines; on SQLite (one machine) a ``flock`` on ``$MICROGEO_HOME/uploads/<id>.lock``.

Either way a PATCH finding the upload locked answers 423. A chunk whose ``Upload-Checksum``
does not match is discarded (460). Without a checksum, the bytes of a PATCH cut off midway are
kept, so the client resumes from HEAD's offset. When the last byte arrives the whole file's
SHA-256 is checked against the manifest; on a match the file goes into the object store and
the frame becomes visible, otherwise the upload fails (460) and the frame stays not uploaded.
DELETE (termination) drops the partial bytes: the ``.part`` file or the staging objects.
"""

from __future__ import annotations

import fcntl
import hashlib
import logging
import os
import tempfile
from collections.abc import AsyncIterator
from contextlib import asynccontextmanager, contextmanager
from datetime import UTC, datetime
from pathlib import Path

from fastapi import Request, Response
from sqlalchemy import select
from sqlalchemy.exc import OperationalError, SQLAlchemyError
from sqlalchemy.orm import Session
from starlette.concurrency import run_in_threadpool
from starlette.requests import ClientDisconnect

from api.problems import Problem
from api.tus import CHECKSUMS
from services.db.models import Frame, Upload, UploadState
from services.files import sha256_file
from services.settings import Settings
from services.storage import LocalStore

log = logging.getLogger(__name__)


def part_path(settings: Settings, upload_id: str) -> Path:
    return settings.home / "uploads" / f"{upload_id}.part"


def lock_path(settings: Settings, upload_id: str) -> Path:
    """The flock file of a staged upload on a one-machine database (SQLite)."""
    return settings.home / "uploads" / f"{upload_id}.lock"


def staged(store) -> bool:
    """Whether uploads keep their chunks in the object store (any store but a local one)."""
    return not isinstance(store, LocalStore)


def staging_prefix(upload_id: str) -> str:
    return f"uploads/{upload_id}/"


def staging_key(upload_id: str, offset: int) -> str:
    return f"uploads/{upload_id}/{offset:020d}"


@contextmanager
def locked_part(path: Path):
    path.parent.mkdir(parents=True, exist_ok=True)
    fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o600)
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            raise Problem(423, "another request is writing this upload; retry after HEAD") from None
        yield fd
    finally:
        os.close(fd)  # also releases the lock


def _write_all(fd: int, data: bytes) -> None:
    view = memoryview(data)
    while view:
        n = os.write(fd, view)
        view = view[n:]


def fresh_upload(db: Session, upload_id: str) -> Upload:
    db.expire_all()
    up = db.get(Upload, upload_id)
    if up is None:
        raise Problem(404, f"no upload {upload_id}")
    return up


def check_state(up: Upload, offset: int) -> None:
    if up.state == UploadState.failed:
        raise Problem(410, f"upload {up.id} failed verification; create a new upload")
    if up.state == UploadState.complete:
        raise Problem(409, f"upload {up.id} is already complete", offset=up.offset)
    if offset != up.offset:
        raise Problem(
            409,
            f"Upload-Offset {offset} does not match the upload's offset {up.offset}",
            offset=up.offset,
        )


def _fail(db: Session, up: Upload, why: str, digest: str | None, expected: str | None) -> Problem:
    """Mark the upload failed (committed) and return the 460 to raise."""
    up.state = UploadState.failed
    up.meta = {**(up.meta or {}), "error": why}
    up.updated_at = datetime.now(UTC)
    db.commit()
    return Problem(
        460,
        f"upload {up.id} of {up.file!r} failed verification: {why}; the frame is not uploaded",
        sha256=digest,
        expected=expected,
    )


def _verified_frame(db: Session, up: Upload, digest: str) -> Frame:
    """The upload's frame when ``digest`` is its sha256; else the upload fails (460)."""
    frame = db.scalars(
        select(Frame).where(Frame.session_id == up.session_id, Frame.file == up.file)
    ).first()
    expected = frame.sha256 if frame is not None else up.sha256
    if frame is None or digest != expected or (up.sha256 and digest != up.sha256):
        why = (
            f"the file's sha256 is {digest}, the manifest says {expected}"
            if frame is not None
            else "its frame no longer exists"
        )
        raise _fail(db, up, why, digest, expected)
    return frame


def _publish(db: Session, up: Upload, frame: Frame, key: str, size: int) -> None:
    frame.object_key = key
    frame.size = size
    up.state = UploadState.complete
    up.object_key = key
    up.updated_at = datetime.now(UTC)
    db.commit()


def finish(db: Session, store, settings: Settings, up: Upload) -> None:
    """All bytes are in: verify the whole file and publish the frame, or fail the upload."""
    part = part_path(settings, up.id)
    digest = sha256_file(part)
    try:
        frame = _verified_frame(db, up, digest)
    except Problem:
        part.unlink(missing_ok=True)
        raise
    # The verified file moves into the store (a rename on the same file system): no second copy.
    key, size = store.put_file(part, digest=digest, move=True)
    _publish(db, up, frame, key, size)
    part.unlink(missing_ok=True)


def _spool_file(settings: Settings) -> tuple[int, Path]:
    folder = settings.home / "uploads"
    folder.mkdir(parents=True, exist_ok=True)
    fd, name = tempfile.mkstemp(dir=folder, prefix=".spool-")
    return fd, Path(name)


def _assemble(store, upload_id: str, length: int, dest: Path) -> str | None:
    """Concatenate the staged chunks 0 .. ``length`` into ``dest``; returns the SHA-256, or None
    when the chain of chunks is broken (a chunk missing, or one running past the length)."""
    prefix = staging_prefix(upload_id)
    sizes: dict[int, int] = {}
    for key, size in store.list_staged(prefix):
        name = key[len(prefix) :]
        if name.isdigit() and size > 0:
            sizes[int(name)] = size
    h = hashlib.sha256()
    pos = 0
    with open(dest, "wb") as f:
        while pos < length:
            size = sizes.get(pos)
            if size is None or pos + size > length:
                return None
            got = 0
            for block in store.open_range(staging_key(upload_id, pos)):
                f.write(block)
                h.update(block)
                got += len(block)
            if got != size:
                return None
            pos += size
        f.flush()
        os.fsync(f.fileno())
    return h.hexdigest()


def _drop_staged(store, upload_id: str) -> None:
    """Delete an upload's staging objects after the database no longer needs them; a failure
    only leaves garbage under ``uploads/`` (an S3 lifecycle rule may expire it), so it is
    logged, not raised."""
    try:
        store.delete_prefix(staging_prefix(upload_id))
    except Exception:
        log.warning("could not delete the staging objects of upload %s", upload_id, exc_info=True)


def finish_staged(db: Session, store, settings: Settings, up: Upload, offset: int) -> None:
    """The chunk that ends the file is staged: assemble, verify and publish, committing the new
    ``offset`` with the outcome; any other failure leaves the database as it was."""
    fd, tmp = _spool_file(settings)
    os.close(fd)
    try:
        digest = _assemble(store, up.id, up.length, tmp)
        up.offset = offset
        try:
            if digest is None:
                raise _fail(db, up, "its staged chunks are incomplete", None, up.sha256)
            frame = _verified_frame(db, up, digest)
        except Problem:
            _drop_staged(store, up.id)
            raise
        key, size = store.put_file(tmp, digest=digest)
        _publish(db, up, frame, key, size)
    except Problem:
        raise
    except BaseException:
        db.rollback()  # the offset stays where it was: the client sends the last chunk again
        raise
    finally:
        tmp.unlink(missing_ok=True)
    _drop_staged(store, up.id)


def _row_locks(db: Session, store) -> bool:
    """Whether uploads are locked by their database row (PostgreSQL with a shared store)."""
    return staged(store) and db.get_bind().dialect.name == "postgresql"


_LOCKED = "another request is writing this upload; retry after HEAD"


def _lock_row(db: Session, upload_id: str) -> Upload:
    """``SELECT ... FOR UPDATE NOWAIT`` on the upload: held until this session's transaction
    ends (commit or rollback); 423 when another transaction, on any machine, holds it."""
    db.rollback()  # start a fresh transaction: the lock and a current row
    try:
        up = db.execute(
            select(Upload)
            .where(Upload.id == upload_id)
            .with_for_update(nowait=True)
            .execution_options(populate_existing=True)
        ).scalar_one_or_none()
    except OperationalError as exc:
        db.rollback()
        code = getattr(exc.orig, "sqlstate", None) or getattr(exc.orig, "pgcode", None)
        if code == "55P03":  # lock_not_available
            raise Problem(423, _LOCKED) from None
        raise
    if up is None:
        raise Problem(404, f"no upload {upload_id}")
    return up


@asynccontextmanager
async def _staged_lock(
    db: Session, settings: Settings, store, upload_id: str
) -> AsyncIterator[Upload]:
    """Exclusive access to a staged upload for one request; yields the current row."""
    if _row_locks(db, store):
        try:
            yield await run_in_threadpool(_lock_row, db, upload_id)
        finally:
            await run_in_threadpool(db.rollback)  # releases the lock where no commit did
    else:
        path = lock_path(settings, upload_id)
        with locked_part(path):
            up = await run_in_threadpool(fresh_upload, db, upload_id)
            try:
                yield up
            finally:
                try:
                    done = up.state != UploadState.in_progress
                except SQLAlchemyError:  # the row could not be read back: keep the lock file
                    done = False
                if done:
                    path.unlink(missing_ok=True)  # no request will write it again


async def patch_part(
    request: Request,
    upload_id: str,
    db: Session,
    settings: Settings,
    store,
    upload_offset: int,
    checksum: tuple[str, bytes] | None,
    remaining: int,
) -> Response:
    """PATCH of an upload whose bytes are a local ``.part`` file (see the module doc);
    ``remaining`` is the bytes the upload still takes."""
    with locked_part(part_path(settings, upload_id)) as fd:
        up = await run_in_threadpool(fresh_upload, db, upload_id)
        check_state(up, upload_offset)
        os.ftruncate(fd, up.offset)  # drop bytes a crashed request wrote past the offset
        os.lseek(fd, up.offset, os.SEEK_SET)
        hasher = CHECKSUMS[checksum[0]]() if checksum else None
        received = 0
        disconnected = False
        try:
            async for chunk in request.stream():
                if not chunk:
                    continue
                received += len(chunk)
                if received > remaining or received > settings.max_chunk_bytes:
                    os.ftruncate(fd, up.offset)
                    raise Problem(
                        413,
                        f"the chunk goes past Upload-Length or max_chunk_bytes "
                        f"({min(remaining, settings.max_chunk_bytes)} bytes allowed)",
                    )
                _write_all(fd, chunk)
                if hasher is not None:
                    hasher.update(chunk)
        except ClientDisconnect:
            disconnected = True
        except BaseException:
            os.ftruncate(fd, up.offset)
            raise
        if hasher is not None and (disconnected or hasher.digest() != checksum[1]):
            os.ftruncate(fd, up.offset)
            if disconnected:
                return Response(status_code=400)  # nobody is listening; the chunk is discarded
            raise Problem(
                460,
                f"the chunk's {checksum[0]} does not match Upload-Checksum; it was discarded",
                offset=up.offset,
            )
        await run_in_threadpool(os.fsync, fd)
        up.offset += received
        up.updated_at = datetime.now(UTC)
        await run_in_threadpool(db.commit)
        if up.offset == up.length:
            await run_in_threadpool(finish, db, store, settings, up)
    return Response(status_code=204, headers={"Upload-Offset": str(up.offset)})


async def patch_staged(
    request: Request,
    upload_id: str,
    db: Session,
    settings: Settings,
    store,
    upload_offset: int,
    checksum: tuple[str, bytes] | None,
) -> Response:
    """PATCH of an upload whose chunks are staged in the object store (see the module doc)."""
    async with _staged_lock(db, settings, store, upload_id) as up:
        check_state(up, upload_offset)
        remaining = up.length - up.offset
        fd, spool = _spool_file(settings)
        try:
            with os.fdopen(fd, "wb") as f:
                hasher = CHECKSUMS[checksum[0]]() if checksum else None
                received = 0
                disconnected = False
                try:
                    async for chunk in request.stream():
                        if not chunk:
                            continue
                        received += len(chunk)
                        if received > remaining or received > settings.max_chunk_bytes:
                            raise Problem(
                                413,
                                f"the chunk goes past Upload-Length or max_chunk_bytes "
                                f"({min(remaining, settings.max_chunk_bytes)} bytes allowed)",
                            )
                        f.write(chunk)
                        if hasher is not None:
                            hasher.update(chunk)
                except ClientDisconnect:
                    disconnected = True
            if hasher is not None and (disconnected or hasher.digest() != checksum[1]):
                if disconnected:
                    return Response(status_code=400)  # nobody is listening; the chunk is discarded
                raise Problem(
                    460,
                    f"the chunk's {checksum[0]} does not match Upload-Checksum; it was discarded",
                    offset=up.offset,
                )
            if received:
                # Stored before the offset moves; a stale object at this key is replaced.
                await run_in_threadpool(store.put_staged, staging_key(up.id, up.offset), spool)
            new_offset = up.offset + received
            if new_offset == up.length:
                await run_in_threadpool(finish_staged, db, store, settings, up, new_offset)
            else:
                up.offset = new_offset
                up.updated_at = datetime.now(UTC)
                await run_in_threadpool(db.commit)
        finally:
            spool.unlink(missing_ok=True)
    return Response(status_code=204, headers={"Upload-Offset": str(new_offset)})


def delete_staged(db: Session, settings: Settings, store, upload_id: str) -> None:
    """Termination of a staged upload under its lock: staging objects first (a failure leaves
    the upload to DELETE again), then the row."""

    def drop(up: Upload) -> None:
        store.delete_prefix(staging_prefix(up.id))
        db.delete(up)
        db.commit()

    if _row_locks(db, store):
        try:
            drop(_lock_row(db, upload_id))
        finally:
            db.rollback()
    else:
        path = lock_path(settings, upload_id)
        with locked_part(path):
            drop(fresh_upload(db, upload_id))
            path.unlink(missing_ok=True)


def delete_part(db: Session, settings: Settings, up: Upload) -> None:
    """Termination of a local upload under its ``flock``: the row, then the ``.part`` file."""
    part = part_path(settings, up.id)
    with locked_part(part):
        db.delete(up)
        db.commit()
        part.unlink(missing_ok=True)


# --- ending uploads: replacement and expiry ---------------------------------------------------

def _aware(ts: datetime | None) -> datetime | None:
    if ts is None:
        return None
    return ts if ts.tzinfo else ts.replace(tzinfo=UTC)


def remove_bytes(settings: Settings, store, upload_id: str) -> bool:
    """Remove an upload's partial bytes (its staging objects, or its ``.part`` file where this
    process can see it); False when a request holds the ``.part`` file (left to the next sweep)."""
    if staged(store):
        _drop_staged(store, upload_id)
        lock_path(settings, upload_id).unlink(missing_ok=True)
        return True
    part = part_path(settings, upload_id)
    if not part.exists():
        return True
    try:
        with locked_part(part):
            part.unlink(missing_ok=True)
    except Problem:  # 423: a PATCH is writing; it finds the upload ended (410) at its next try
        return False
    return True


def end_upload(db: Session, settings: Settings, store, up: Upload, why: str) -> None:
    """Mark an upload in progress failed (``why`` in its ``meta.error``, committed), then remove
    its partial bytes. HEAD and PATCH then answer 410."""
    up.state = UploadState.failed
    up.meta = {**(up.meta or {}), "error": why}
    up.updated_at = datetime.now(UTC)
    db.commit()
    remove_bytes(settings, store, up.id)


def replace_active_uploads(db: Session, settings: Settings, store, session_id: str, file: str) -> list[str]:
    """End the uploads in progress of one frame (a new upload of it replaces them)."""
    old = db.scalars(
        select(Upload).where(
            Upload.session_id == session_id, Upload.file == file, Upload.state == UploadState.in_progress
        )
    ).all()
    for up in old:
        end_upload(db, settings, store, up, "replaced by a newer upload of the same frame")
    return [up.id for up in old]


def expire_uploads(db: Session, settings: Settings, store, *, now: datetime | None = None) -> list[str]:
    """Expire the uploads in progress that received no bytes for ``upload_idle_expiry_s``
    (failed, ``meta.error`` says so, bytes removed), and remove the ``.part`` files this
    process can see whose upload is no longer in progress (ended by another process, or while
    a request held them). Returns the ids expired now."""
    now = now or datetime.now(UTC)
    limit = settings.upload_idle_expiry_s
    expired = []
    for up in db.scalars(select(Upload).where(Upload.state == UploadState.in_progress)).all():
        last = _aware(up.updated_at) or _aware(up.created_at)
        if last is not None and (now - last).total_seconds() > limit:
            end_upload(db, settings, store, up, f"expired: no bytes received for {limit} s")
            expired.append(up.id)
    folder = settings.home / "uploads"
    if not staged(store) and folder.is_dir():
        for part in folder.glob("*.part"):
            up = db.get(Upload, part.stem)
            if up is None or up.state != UploadState.in_progress:
                remove_bytes(settings, store, part.stem)
    return expired


def sweep_uploads(settings: Settings, store=None) -> list[str]:
    """:func:`expire_uploads` in its own database session (the API's periodic task, the
    workers' reaper)."""
    from services.db.session import session_scope
    from services.storage import open_store

    store = store or open_store(settings.store_url, s3_endpoint_url=settings.s3_endpoint_url or None)
    with session_scope(settings.database_url) as db:
        return expire_uploads(db, settings, store)
