"""Resumable frame uploads: the tus 1.0 routes (OPTIONS, POST, HEAD, PATCH, DELETE under
``/v1/uploads``).

Implemented here rather than with tuspyserver because a frame is only visible once its bytes
are verified against the session manifest and moved into the content-addressed object store,
and because uploads are authorized by our bearer tokens; both would have to be bolted onto a
library's own storage and routes. The wire protocol (headers, metadata, checksums) is in
``api.tus``; where the partial bytes live (a local ``.part`` file or staging objects in a shared
store), the locks and the verification, in ``api.upload_store``.

A PATCH finding the upload locked answers 423. A chunk whose ``Upload-Checksum``
does not match is discarded (460). Without a checksum, the bytes of a PATCH cut off midway are
kept, so the client resumes from HEAD's offset. When the last byte arrives the whole file's
SHA-256 is checked against the manifest; on a match the file goes into the object store and
the frame becomes visible, otherwise the upload fails (460) and the frame stays not uploaded.
DELETE (termination) drops the partial bytes: the ``.part`` file or the staging objects.
"""

from __future__ import annotations

import hashlib
import re
from typing import Annotated

from fastapi import APIRouter, Header, Request, Response
from sqlalchemy import func, select

from api.deps import DB, CaptureToken, IdPath, SettingsDep, Store, UploadForToken
from api.problems import Problem, problems
from api.routing import StrictJsonRoute
from api.tus import (
    CHECKSUMS,
    OFFSET_STREAM,
    TUS,
    TUS_EXTENSIONS,
    TUS_RESPONSE,
    TUS_VERSION,
    encode_metadata,
    parse_checksum,
    parse_metadata,
)
from api.upload_store import (
    check_state,
    delete_part,
    delete_staged,
    finish,
    finish_staged,
    part_path,
    patch_part,
    patch_staged,
    replace_active_uploads,
    staged,
)
from services.db.models import (
    ApiToken,
    CaptureSession,
    Frame,
    Role,
    SessionState,
    Upload,
    UploadState,
)
from services.manifest import check_file_name

router = APIRouter(prefix="/uploads", tags=["uploads"], route_class=StrictJsonRoute)

_HEX64 = re.compile(r"^[0-9a-f]{64}$")
_EMPTY_SHA256 = hashlib.sha256(b"").hexdigest()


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
            "headers": {"Location": {"schema": {"type": "string"}}, **TUS_RESPONSE},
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
                413: "Upload-Length above max_upload_bytes (Tus-Max-Size), or above the token's max_upload_bytes_in_flight",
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
    if upload_length == 0 and frame.sha256 != _EMPTY_SHA256:
        # Refused before any row is written (it used to leave a failed upload behind).
        raise Problem(
            460,
            f"an empty file is not frame {filename!r} (the manifest's sha256 is {frame.sha256})",
            sha256=_EMPTY_SHA256,
            expected=frame.sha256,
        )
    # A quota of bytes in flight per token, counted without the uploads this one replaces.
    db.execute(select(ApiToken.id).where(ApiToken.id == token.id).with_for_update())  # serialize per token
    in_flight = db.scalar(
        select(func.coalesce(func.sum(Upload.length - Upload.offset), 0)).where(
            Upload.owner_token_id == token.id,
            Upload.state == UploadState.in_progress,
            ~((Upload.session_id == session.id) & (Upload.file == filename)),
        )
    )
    if int(in_flight) + upload_length > settings.max_upload_bytes_in_flight:
        raise Problem(
            413,
            f"this token's unfinished uploads hold {int(in_flight)} bytes still to come; "
            f"{upload_length} more is above max_upload_bytes_in_flight "
            f"({settings.max_upload_bytes_in_flight}): finish or delete some uploads first",
        )
    # One active upload per frame: a new one ends the old ones (their bytes removed).
    replace_active_uploads(db, settings, store, session.id, filename)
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
            finish_staged(db, store, settings, up, 0)
        return Response(status_code=201, headers=headers)
    part = part_path(settings, up.id)  # made now, so that a refused first PATCH leaves no trace
    part.parent.mkdir(parents=True, exist_ok=True)
    part.touch()
    if upload_length == 0:
        finish(db, store, settings, up)  # raises 460 when the empty file is not the frame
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
                **TUS_RESPONSE,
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
            "headers": {"Upload-Offset": {"schema": {"type": "integer"}}, **TUS_RESPONSE},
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
    check_state(upload, upload_offset)
    remaining = upload.length - upload.offset
    declared = request.headers.get("content-length")
    if declared is not None and declared.isdigit() and int(declared) > remaining:
        raise Problem(
            413, f"the chunk ({declared} bytes) goes past Upload-Length ({remaining} bytes left)"
        )
    if staged(store):
        return await patch_staged(request, upload_id, db, settings, store, upload_offset, checksum)
    return await patch_part(
        request, upload_id, db, settings, store, upload_offset, checksum, remaining
    )


@router.delete(
    "/{upload_id}",
    status_code=204,
    response_class=Response,
    dependencies=TUS,
    responses={
        204: {"description": "terminated", "headers": TUS_RESPONSE},
        **problems(404, 412, 423),
    },
)
def delete_upload(upload: UploadForToken, db: DB, settings: SettingsDep, store: Store) -> Response:
    """Terminate an upload and drop its partial bytes (tus termination). A frame already
    verified stays uploaded."""
    if staged(store):
        delete_staged(db, settings, store, upload.id)
        return Response(status_code=204)
    delete_part(db, settings, upload)
    return Response(status_code=204)
