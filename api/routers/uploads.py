"""Resumable frame uploads: the tus 1.0 protocol (https://tus.io/protocols/resumable-upload),
core plus the creation, checksum and termination extensions.

Implemented here rather than with tuspyserver because a frame is only visible once its bytes
are verified against the session manifest and moved into the content-addressed object store,
and because uploads are authorized by our bearer tokens; both would have to be bolted onto a
library's own storage and routes.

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

import base64
import binascii
import fcntl
import hashlib
import logging
import os
import re
import tempfile
from collections.abc import AsyncIterator, Callable
from contextlib import asynccontextmanager, contextmanager
from datetime import UTC, datetime
from pathlib import Path
from typing import Annotated, Any

from fastapi import APIRouter, Depends, Header, Request, Response
from sqlalchemy import select
from sqlalchemy.exc import OperationalError, SQLAlchemyError
from sqlalchemy.orm import Session
from starlette.concurrency import run_in_threadpool
from starlette.requests import ClientDisconnect

from api.deps import DB, CaptureToken, IdPath, SettingsDep, Store, UploadForToken
from api.problems import Problem, problems
from services.db.models import CaptureSession, Frame, Role, SessionState, Upload, UploadState
from services.files import sha256_file
from services.manifest import check_file_name
from services.settings import Settings
from services.storage import LocalStore

log = logging.getLogger(__name__)

router = APIRouter(prefix="/uploads", tags=["uploads"])

TUS_VERSION = "1.0.0"
TUS_EXTENSIONS = "creation,checksum,termination"
# sha256 is the one we ask for; sha1 and md5 because common tus clients (tuspy) send sha1.
CHECKSUMS: dict[str, Callable[[], Any]] = {
    "sha256": hashlib.sha256,
    "sha1": hashlib.sha1,
    "md5": hashlib.md5,
}
OFFSET_STREAM = "application/offset+octet-stream"
_HEX64 = re.compile(r"^[0-9a-f]{64}$")


def require_tus(
    tus_resumable: Annotated[
        str | None,
        Header(
            alias="Tus-Resumable",
            json_schema_extra={"enum": [TUS_VERSION]},
            description="the tus protocol version: 1.0.0",
        ),
    ] = None,
) -> None:
    if tus_resumable != TUS_VERSION:
        raise Problem(
            412,
            f"Tus-Resumable must be {TUS_VERSION}, got {tus_resumable!r}",
            headers={"Tus-Version": TUS_VERSION},
        )


TUS = [Depends(require_tus)]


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


def parse_metadata(header: str | None) -> dict[str, str]:
    """``Upload-Metadata``: comma-separated ``key base64value`` pairs (value optional)."""
    meta: dict[str, str] = {}
    if not header or not header.strip():
        return meta
    for pair in header.split(","):
        parts = pair.strip().split(" ")
        if not parts[0] or len(parts) > 2 or parts[0] in meta:
            raise Problem(400, f"Upload-Metadata: malformed pair {pair.strip()!r}")
        value = ""
        if len(parts) == 2:
            try:
                value = base64.b64decode(parts[1], validate=True).decode("utf-8")
            except (binascii.Error, UnicodeDecodeError):
                raise Problem(
                    400, f"Upload-Metadata: the value of {parts[0]!r} is not base64 of UTF-8 text"
                ) from None
        if "\x00" in value:
            raise Problem(
                400, f"Upload-Metadata: the value of {parts[0]!r} contains a NUL character"
            )
        meta[parts[0]] = value
    return meta


def encode_metadata(meta: dict[str, str]) -> str:
    return ",".join(
        f"{k} {base64.b64encode(v.encode()).decode()}" if v else k for k, v in meta.items()
    )


def parse_checksum(header: str | None) -> tuple[str, bytes] | None:
    if header is None:
        return None
    parts = header.strip().split(" ")
    if len(parts) != 2:
        raise Problem(400, "Upload-Checksum must be '<algorithm> <base64 digest>'")
    algo, b64 = parts
    if algo not in CHECKSUMS:
        raise Problem(400, f"Upload-Checksum: algorithm {algo!r} is not supported (use sha256)")
    try:
        digest = base64.b64decode(b64, validate=True)
    except binascii.Error:
        raise Problem(400, "Upload-Checksum: the digest is not base64") from None
    if len(digest) != CHECKSUMS[algo]().digest_size:
        raise Problem(
            400, f"Upload-Checksum: a {algo} digest has {CHECKSUMS[algo]().digest_size} bytes"
        )
    return algo, digest


_TUS_RESPONSE = {"Tus-Resumable": {"schema": {"type": "string"}, "description": "1.0.0"}}


@router.options(
    "",
    status_code=204,
    response_class=Response,
    responses={
        204: {
            "description": "the server's tus capabilities",
            "headers": {
                "Tus-Version": {"schema": {"type": "string"}},
                "Tus-Extension": {"schema": {"type": "string"}},
                "Tus-Checksum-Algorithm": {"schema": {"type": "string"}},
                "Tus-Max-Size": {"schema": {"type": "integer"}},
            },
        }
    },
)
def tus_options(settings: SettingsDep, token: CaptureToken) -> Response:
    """tus discovery: versions, extensions, checksum algorithms and the size limit."""
    return Response(
        status_code=204,
        headers={
            "Tus-Version": TUS_VERSION,
            "Tus-Extension": TUS_EXTENSIONS,
            "Tus-Checksum-Algorithm": ",".join(CHECKSUMS),
            "Tus-Max-Size": str(settings.max_upload_bytes),
        },
    )


@router.post(
    "",
    status_code=201,
    response_class=Response,
    dependencies=TUS,
    responses={
        201: {
            "description": "created; Location is the upload's URL",
            "headers": {"Location": {"schema": {"type": "string"}}, **_TUS_RESPONSE},
        },
        **problems(
            400,
            404,
            409,
            412,
            413,
            descriptions={
                400: "malformed Upload-Metadata or a file name that is not a plain name",
                409: "the session is committed, the frame is already uploaded, or its sha256 differs",
                413: "Upload-Length above max_upload_bytes (Tus-Max-Size)",
            },
        ),
    },
)
def create_upload(
    db: DB,
    token: CaptureToken,
    settings: SettingsDep,
    store: Store,
    request: Request,
    upload_length: Annotated[
        int,
        Header(alias="Upload-Length", ge=0, le=2**63 - 1, description="the frame's size in bytes"),
    ],
    upload_metadata: Annotated[
        str | None,
        Header(
            alias="Upload-Metadata",
            max_length=4096,
            description="base64 pairs: session_id, filename (the manifest frame's file), sha256 (hex, optional)",
        ),
    ] = None,
) -> Response:
    """Create an upload for one frame of an open session (tus creation)."""
    if upload_length > settings.max_upload_bytes:
        raise Problem(
            413,
            f"Upload-Length {upload_length} is above the limit of {settings.max_upload_bytes} bytes",
            headers={"Tus-Max-Size": str(settings.max_upload_bytes)},
        )
    meta = parse_metadata(upload_metadata)
    session_id = meta.get("session_id")
    if not session_id:
        raise Problem(400, "Upload-Metadata must give session_id")
    filename = meta.get("filename")
    try:
        check_file_name(filename)
    except ValueError as exc:
        raise Problem(400, f"Upload-Metadata filename: {exc}") from None
    session = db.get(CaptureSession, session_id)
    if session is None or (token.role != Role.admin and session.owner_token_id != token.id):
        raise Problem(404, f"no session {session_id}")
    if session.state != SessionState.open:
        raise Problem(
            409, f"session {session.id} is {session.state.value}; it takes no more uploads"
        )
    frame = db.scalars(
        select(Frame).where(Frame.session_id == session.id, Frame.file == filename)
    ).first()
    if frame is None:
        raise Problem(409, f"{filename!r} is not a frame of session {session.id}'s manifest")
    digest = meta.get("sha256")
    if digest is not None:
        digest = digest.strip().lower()
        if not _HEX64.match(digest):
            raise Problem(400, "Upload-Metadata sha256 must be 64 hexadecimal digits")
        if digest != frame.sha256:
            raise Problem(
                409, f"sha256 {digest} differs from the manifest's {frame.sha256} for {filename!r}"
            )
    if frame.object_key is not None:
        raise Problem(
            409, f"frame {filename!r} of session {session.id} is already uploaded and verified"
        )
    up = Upload(
        session_id=session.id,
        owner_token_id=token.id,
        file=filename,
        length=upload_length,
        offset=0,
        sha256=frame.sha256,
        state=UploadState.in_progress,
        meta=meta,
    )
    db.add(up)
    db.commit()
    headers = {
        "Location": f"{request.scope.get('root_path', '')}/v1/uploads/{up.id}",
        "Upload-Offset": "0",
    }
    if staged(store):
        if upload_length == 0:  # raises 460 when the empty file is not the frame
            _finish_staged(db, store, settings, up, 0)
        return Response(status_code=201, headers=headers)
    part = part_path(settings, up.id)  # made now, so that a refused first PATCH leaves no trace
    part.parent.mkdir(parents=True, exist_ok=True)
    part.touch()
    if upload_length == 0:
        _finish(db, store, settings, up)  # raises 460 when the empty file is not the frame
    return Response(status_code=201, headers=headers)


@router.head(
    "/{upload_id}",
    response_class=Response,
    dependencies=TUS,
    responses={
        200: {
            "description": "the upload's offset and length",
            "headers": {
                "Upload-Offset": {"schema": {"type": "integer"}},
                "Upload-Length": {"schema": {"type": "integer"}},
                "Cache-Control": {"schema": {"type": "string"}},
                **_TUS_RESPONSE,
            },
        },
        401: {"description": "no token, or an unknown or revoked one"},
        403: {"description": "the token's role may not upload"},
        404: {"description": "no such upload"},
        422: {"description": "invalid parameters"},
        410: {"description": "the upload failed verification; create a new one"},
        412: {"description": "unsupported Tus-Resumable"},
    },
)
def upload_head(upload: UploadForToken) -> Response:
    """The upload's current offset (tus core): resume a PATCH from here."""
    if upload.state == UploadState.failed:
        raise Problem(
            410,
            f"upload {upload.id} failed: {upload.meta.get('error', '')}",
            headers={"Cache-Control": "no-store"},
        )
    return Response(
        status_code=200,
        headers={
            "Upload-Offset": str(upload.offset),
            "Upload-Length": str(upload.length),
            "Upload-Metadata": encode_metadata(
                {k: v for k, v in (upload.meta or {}).items() if isinstance(v, str)}
            ),
            "Cache-Control": "no-store",
        },
    )


@contextmanager
def _locked_part(path: Path):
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


def _fresh(db: Session, upload_id: str) -> Upload:
    db.expire_all()
    up = db.get(Upload, upload_id)
    if up is None:
        raise Problem(404, f"no upload {upload_id}")
    return up


def _check_state(up: Upload, offset: int) -> None:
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


def _finish(db: Session, store, settings: Settings, up: Upload) -> None:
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


def _finish_staged(db: Session, store, settings: Settings, up: Upload, offset: int) -> None:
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
        with _locked_part(path):
            up = await run_in_threadpool(_fresh, db, upload_id)
            try:
                yield up
            finally:
                try:
                    done = up.state != UploadState.in_progress
                except SQLAlchemyError:  # the row could not be read back: keep the lock file
                    done = False
                if done:
                    path.unlink(missing_ok=True)  # no request will write it again


@router.patch(
    "/{upload_id}",
    status_code=204,
    response_class=Response,
    dependencies=TUS,
    openapi_extra={
        "requestBody": {
            "required": True,
            "content": {OFFSET_STREAM: {"schema": {"type": "string", "format": "binary"}}},
        }
    },
    responses={
        204: {
            "description": "the chunk is stored; Upload-Offset is the new offset",
            "headers": {"Upload-Offset": {"schema": {"type": "integer"}}, **_TUS_RESPONSE},
        },
        **problems(
            400,
            404,
            409,
            410,
            412,
            413,
            415,
            423,
            460,
            descriptions={
                409: "Upload-Offset differs from the upload's offset (see `offset`)",
                413: "chunk above max_chunk_bytes or past Upload-Length",
                460: "the chunk's Upload-Checksum, or the whole file's sha256, does not match",
            },
        ),
    },
)
async def upload_patch(
    request: Request,
    upload_id: IdPath,
    upload: UploadForToken,
    db: DB,
    settings: SettingsDep,
    store: Store,
    upload_offset: Annotated[int, Header(alias="Upload-Offset", ge=0, le=2**63 - 1)],
    content_type: Annotated[
        str | None, Header(alias="Content-Type", json_schema_extra={"enum": [OFFSET_STREAM]})
    ] = None,
    upload_checksum: Annotated[
        str | None,
        Header(
            alias="Upload-Checksum",
            max_length=200,
            description="'sha256 <base64 digest of this chunk>'",
        ),
    ] = None,
) -> Response:
    """Append a chunk at Upload-Offset (tus core, with the checksum extension)."""
    if (content_type or "").split(";")[0].strip().lower() != OFFSET_STREAM:
        raise Problem(415, f"Content-Type must be {OFFSET_STREAM}")
    checksum = parse_checksum(upload_checksum)
    _check_state(upload, upload_offset)
    remaining = upload.length - upload.offset
    declared = request.headers.get("content-length")
    if declared is not None and declared.isdigit() and int(declared) > remaining:
        raise Problem(
            413, f"the chunk ({declared} bytes) goes past Upload-Length ({remaining} bytes left)"
        )
    if staged(store):
        return await _patch_staged(request, upload_id, db, settings, store, upload_offset, checksum)
    with _locked_part(part_path(settings, upload.id)) as fd:
        up = await run_in_threadpool(_fresh, db, upload_id)
        _check_state(up, upload_offset)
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
            await run_in_threadpool(_finish, db, store, settings, up)
    return Response(status_code=204, headers={"Upload-Offset": str(up.offset)})


async def _patch_staged(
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
        _check_state(up, upload_offset)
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
                await run_in_threadpool(_finish_staged, db, store, settings, up, new_offset)
            else:
                up.offset = new_offset
                up.updated_at = datetime.now(UTC)
                await run_in_threadpool(db.commit)
        finally:
            spool.unlink(missing_ok=True)
    return Response(status_code=204, headers={"Upload-Offset": str(new_offset)})


def _delete_staged(db: Session, settings: Settings, store, upload_id: str) -> None:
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
        with _locked_part(path):
            drop(_fresh(db, upload_id))
            path.unlink(missing_ok=True)


@router.delete(
    "/{upload_id}",
    status_code=204,
    response_class=Response,
    dependencies=TUS,
    responses={
        204: {"description": "terminated", "headers": _TUS_RESPONSE},
        **problems(404, 412, 423),
    },
)
def delete_upload(upload: UploadForToken, db: DB, settings: SettingsDep, store: Store) -> Response:
    """Terminate an upload and drop its partial bytes (tus termination). A frame already
    verified stays uploaded."""
    if staged(store):
        _delete_staged(db, settings, store, upload.id)
        return Response(status_code=204)
    part = part_path(settings, upload.id)
    with _locked_part(part):
        db.delete(upload)
        db.commit()
        part.unlink(missing_ok=True)
    return Response(status_code=204)
