"""Artifacts: metadata and content, downloadable with HTTP ranges (RFC 9110 section 14).

Content is served ``inline`` only when it is an image; anything else (JSON reports, text,
SVG, HTML that an import stored) as an ``attachment``.
"""

from __future__ import annotations

import re
from typing import Annotated

from fastapi import APIRouter, Header, Response
from fastapi.responses import StreamingResponse

from api.artifact_views import artifact_out
from api.deps import ArtifactForToken, Store
from api.problems import Problem, problems
from api.routing import StrictJsonRoute
from api.schemas import ArtifactOut
from services.errors import NotFound

router = APIRouter(prefix="/artifacts", tags=["artifacts"], route_class=StrictJsonRoute)

_RANGE = re.compile(r"^bytes=(\d*)-(\d*)$")
#: The media types artifacts are served with (``Artifact.content_type``): maps, previews, and
#: anything else as bytes. Declared one by one, not ``*/*``, so that client generators keep
#: the response (as a file) instead of dropping it.
CONTENT_TYPES = ("application/octet-stream", "image/x-exr", "image/png", "image/jpeg")
_BINARY = {t: {"schema": {"type": "string", "format": "binary"}} for t in CONTENT_TYPES}
_CONTENT_HEADERS = {
    "Accept-Ranges": {"schema": {"type": "string"}},
    "ETag": {"schema": {"type": "string"}, "description": "the content's sha256, quoted"},
    "Content-Length": {"schema": {"type": "integer"}},
}


def parse_range(header: str | None, size: int) -> tuple[int, int] | None:
    """One ``bytes=`` range as (start, end) inclusive; None to send the whole object.

    Malformed and multi-range headers are ignored (RFC 9110 allows it); an unsatisfiable
    range raises a 416 problem.
    """
    if not header:
        return None
    m = _RANGE.match(header.strip())
    if not m or (not m.group(1) and not m.group(2)):
        return None
    first, last = m.groups()
    if not first:
        suffix = int(last)
        if suffix == 0 or size == 0:
            raise _unsatisfiable(size)
        return max(0, size - suffix), size - 1
    start = int(first)
    end = int(last) if last else size - 1
    if last and end < start:
        return None
    if start >= size:
        raise _unsatisfiable(size)
    return start, min(end, size - 1)


def _unsatisfiable(size: int) -> Problem:
    return Problem(
        416,
        f"the range is outside the content ({size} bytes)",
        headers={"Content-Range": f"bytes */{size}"},
    )


@router.get("/{artifact_id}", response_model=ArtifactOut, responses=problems(404))
def get_artifact(artifact: ArtifactForToken) -> ArtifactOut:
    """An artifact's metadata: name, kind, size, content type, sha256, owner."""
    return artifact_out(artifact)


@router.get(
    "/{artifact_id}/content",
    response_class=Response,
    responses={
        200: {"description": "the whole content", "content": _BINARY, "headers": _CONTENT_HEADERS},
        206: {
            "description": "one range of the content",
            "content": _BINARY,
            "headers": {**_CONTENT_HEADERS, "Content-Range": {"schema": {"type": "string"}}},
        },
        304: {"description": "If-None-Match matched the ETag"},
        **problems(404, 416),
    },
)
def get_artifact_content(
    artifact: ArtifactForToken,
    store: Store,
    range_: Annotated[
        str | None, Header(alias="Range", max_length=200, description="e.g. bytes=0-1023")
    ] = None,
    if_range: Annotated[str | None, Header(alias="If-Range", max_length=200)] = None,
    if_none_match: Annotated[str | None, Header(alias="If-None-Match", max_length=2000)] = None,
) -> Response:
    """The artifact's bytes; ``Range: bytes=a-b`` answers 206 with Content-Range."""
    try:
        size = store.size(artifact.key)
    except NotFound:
        raise Problem(
            404, f"artifact {artifact.id}'s content is missing from the object store"
        ) from None
    etag = f'"{artifact.key.rsplit("/", 1)[-1]}"'
    headers = {
        "Accept-Ranges": "bytes",
        "ETag": etag,
        "Cache-Control": "private, max-age=31536000, immutable",  # content-addressed
        "Content-Disposition": f'{disposition(artifact.content_type)}; '
        f'filename="{_safe_filename(artifact.name)}"',
    }
    if if_none_match and (
        if_none_match.strip() == "*" or etag in [t.strip() for t in if_none_match.split(",")]
    ):
        return Response(status_code=304, headers=headers)
    rng = parse_range(range_, size)
    if rng is not None and if_range is not None and if_range.strip() != etag:
        rng = None  # the client's copy is stale: send it all
    if rng is None:
        start, end, status = 0, size - 1, 200
    else:
        (start, end), status = rng, 206
        headers["Content-Range"] = f"bytes {start}-{end}/{size}"
    headers["Content-Length"] = str(max(end - start + 1, 0))
    body = store.open_range(artifact.key, start, end) if size else iter(())
    return StreamingResponse(
        body,
        status_code=status,
        headers=headers,
        media_type=artifact.content_type or "application/octet-stream",
    )


def disposition(content_type: str | None) -> str:
    """``inline`` for images (an EXR, a PNG preview), ``attachment`` for anything else, SVG
    included (it can hold scripts): a browser saves it rather than rendering it on the API's
    origin. With ``X-Content-Type-Options: nosniff`` and the API's CSP on every answer."""
    media = (content_type or "").split(";")[0].strip().lower()
    return "inline" if media.startswith("image/") and "svg" not in media else "attachment"


def _safe_filename(name: str) -> str:
    return "".join(c if c.isalnum() or c in "._-" else "_" for c in name)[:200] or "artifact"
