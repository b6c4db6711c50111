"""Errors as ``application/problem+json`` (RFC 9457) for every route, known or not.

Every error the API answers, from an unknown route to a failed checksum, has the members
``type`` (``urn:microgeo:problem:<slug>``), ``title``, ``status`` and ``detail``, and where it
helps ``errors`` (a list naming each bad field) or other members (``missing`` frames, the
current ``offset`` of an upload).

Every problem also carries ``request_id``: the ``X-Request-ID`` of the request (the client's,
when it sent a plain one, else one the server made; ``api.middleware.RequestIdMiddleware``),
echoed in the answer's header and logged with the full detail (``microgeo.api`` logger). What
a user reads is scrubbed: absolute server paths become their file names (``scrub``), and a
list of ``errors`` is cut at ``MAX_ERRORS`` entries (``errors_total`` gives the full count).
"""

from __future__ import annotations

import http
import logging
import re
import uuid
from collections.abc import Callable
from typing import Any

from fastapi import FastAPI, Request
from fastapi.encoders import jsonable_encoder
from fastapi.exceptions import RequestValidationError
from pydantic import BaseModel, ConfigDict
from starlette.exceptions import HTTPException as StarletteHTTPException
from starlette.responses import JSONResponse, Response

from services.errors import InvalidInput, NotFound, TransientError

PROBLEM_JSON = "application/problem+json"
log = logging.getLogger("microgeo.api")

#: The most entries of ``errors`` a problem lists (a 200k-light manifest gave a 10.7 MB 422).
MAX_ERRORS = 50
REQUEST_ID_HEADER = "X-Request-ID"
_CLIENT_REQUEST_ID = re.compile(r"^[A-Za-z0-9._:-]{1,64}$")
# An absolute file-system path of two or more parts (``/srv/x/mask.png``), not one of the
# API's own URL paths (``/v1/...``, ``/static/...``, ``/docs``).
_ABS_PATH = re.compile(
    r"(?<![\w.:/~-])/(?!(?:v\d+|static|docs)(?:/|\b))(?:[^\s/'\"`()\[\]{}<>,;|]+/)+"
    r"([^\s/'\"`()\[\]{}<>,;|]*)"
)
_TRACEBACK = re.compile(r"Traceback \(most recent call last\):.*?(?=\n\S|\Z)", re.DOTALL)


def new_request_id(client_value: str | None = None) -> str:
    """The client's ``X-Request-ID`` when it is a plain token of at most 64 characters, else
    a fresh one."""
    if client_value and _CLIENT_REQUEST_ID.match(client_value):
        return client_value
    return uuid.uuid4().hex


def request_id_of(scope: Any) -> str | None:
    state = scope.get("state") if isinstance(scope, dict) else None
    return state.get("request_id") if isinstance(state, dict) else None


def scrub(text: str) -> str:
    """``text`` without server paths or tracebacks: an absolute path becomes its last part
    (``/srv/microgeo/tmp/scan-1/mask.png`` -> ``mask.png``), a traceback block is dropped."""
    text = _TRACEBACK.sub("(traceback in the server log)", text)
    return _ABS_PATH.sub(lambda m: m.group(1) or "(path)", text)


def _scrubbed(value: Any) -> Any:
    if isinstance(value, str):
        return scrub(value)
    if isinstance(value, dict):
        return {k: _scrubbed(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_scrubbed(v) for v in value]
    return value


def problem_body(
    status: int,
    *,
    title: str | None = None,
    detail: str | None = None,
    slug: str | None = None,
    instance: str | None = None,
    request_id: str | None = None,
    method: str = "",
    **extra: Any,
) -> dict[str, Any]:
    """A problem document as a dict: scrubbed, ``errors`` capped, logged with the full
    detail under its request id. The one builder for handlers and middleware alike."""
    body: dict[str, Any] = {
        "type": type_for(slug or _SLUGS.get(status, "error")),
        "title": title or title_for(status),
        "status": status,
    }
    if detail:
        body["detail"] = detail
    if instance is not None:
        body["instance"] = instance
    body.update({k: v for k, v in extra.items() if v is not None})
    errors = body.get("errors")
    if isinstance(errors, (list, tuple)) and len(errors) > MAX_ERRORS:
        body["errors"] = list(errors[:MAX_ERRORS])
        body["errors_total"] = len(errors)
    full = {k: body[k] for k in ("detail", "errors") if k in body}
    public = {k: v for k, v in body.items() if k not in ("instance", "type", "title")}
    public = _scrubbed(public)
    body.update(public)
    if request_id:
        body["request_id"] = request_id
    level = logging.ERROR if status >= 500 else logging.INFO
    if status < 500 and (public.get("detail") != full.get("detail")):
        level = logging.WARNING  # the user saw less than the server knows
    log.log(
        level,
        "problem %s request_id=%s %s %s: %s%s",
        status,
        request_id or "-",
        method,
        instance or "",
        full.get("detail", ""),
        f" errors={full['errors']!r}"[:4000] if "errors" in full else "",
    )
    return body

_EXTRA_TITLES = {460: "Checksum Mismatch"}
_SLUGS = {
    400: "bad-request",
    401: "unauthorized",
    403: "forbidden",
    404: "not-found",
    405: "method-not-allowed",
    409: "conflict",
    410: "gone",
    412: "precondition-failed",
    413: "too-large",
    415: "unsupported-media-type",
    416: "range-not-satisfiable",
    422: "invalid-input",
    423: "locked",
    429: "too-many-requests",
    460: "checksum-mismatch",
    500: "server-error",
    503: "unavailable",
}


def title_for(status: int) -> str:
    if status in _EXTRA_TITLES:
        return _EXTRA_TITLES[status]
    try:
        return http.HTTPStatus(status).phrase
    except ValueError:
        return "Error"


def type_for(slug: str) -> str:
    return f"urn:microgeo:problem:{slug}"


class Problem(Exception):
    """Raise anywhere in a request to answer with a problem document."""

    def __init__(
        self,
        status: int,
        detail: str | None = None,
        *,
        title: str | None = None,
        slug: str | None = None,
        headers: dict[str, str] | None = None,
        **extra: Any,
    ):
        super().__init__(detail or title_for(status))
        self.status = status
        self.detail = detail
        self.title = title or title_for(status)
        self.slug = slug or _SLUGS.get(status, "error")
        self.headers = headers or {}
        self.extra = extra


class ProblemOut(BaseModel):
    """A problem document (RFC 9457)."""

    model_config = ConfigDict(extra="allow", title="Problem")
    type: str
    title: str
    status: int
    detail: str | None = None
    instance: str | None = None
    errors: list[Any] | None = None
    errors_total: int | None = None
    request_id: str | None = None


def problem_response(
    request: Request | None,
    status: int,
    *,
    title: str | None = None,
    detail: str | None = None,
    slug: str | None = None,
    headers: dict[str, str] | None = None,
    **extra: Any,
) -> Response:
    rid = request_id_of(request.scope) if request is not None else None
    body = problem_body(
        status,
        title=title,
        detail=detail,
        slug=slug,
        instance=request.url.path if request is not None else None,
        request_id=rid,
        method=request.method if request is not None else "",
        **extra,
    )
    if request is not None and request.method == "HEAD":
        return Response(status_code=status, headers=headers)  # HEAD answers carry no body
    return JSONResponse(
        jsonable_encoder(body), status_code=status, headers=headers, media_type=PROBLEM_JSON
    )


def problems(
    *codes: int, descriptions: dict[int, str] | None = None
) -> dict[int | str, dict[str, Any]]:
    """OpenAPI ``responses`` entries documenting problem answers."""
    descriptions = descriptions or {}
    out: dict[int | str, dict[str, Any]] = {}
    for code in codes:
        out[code] = {
            "description": descriptions.get(code, title_for(code)),
            "content": {PROBLEM_JSON: {"schema": {"$ref": "#/components/schemas/Problem"}}},
        }
    return out


def _loc(loc: tuple | list) -> str:
    parts: list[str] = []
    for p in loc:
        if isinstance(p, int):
            parts.append(f"[{p}]")
        else:
            parts.append(("." if parts else "") + str(p))
    return "".join(parts)


def install(app: FastAPI, *, allowed_methods: Callable[[Request], list[str]] | None = None) -> None:
    """Register the handlers that turn every error into a problem document.

    ``allowed_methods(request)`` lists every method of the request's path for the ``Allow``
    of a 405 (``api.middleware.allowed_methods``, from the route table); without it the
    405 keeps Starlette's ``Allow``.
    """

    @app.exception_handler(Problem)
    async def _problem(request: Request, exc: Problem) -> Response:
        return problem_response(
            request,
            exc.status,
            title=exc.title,
            detail=exc.detail,
            slug=exc.slug,
            headers=exc.headers,
            **exc.extra,
        )

    @app.exception_handler(StarletteHTTPException)
    async def _http(request: Request, exc: StarletteHTTPException) -> Response:
        detail = (
            exc.detail
            if isinstance(exc.detail, str) and exc.detail != title_for(exc.status_code)
            else None
        )
        if exc.status_code == 404 and detail is None:
            detail = f"no route {request.url.path}"
        headers = dict(getattr(exc, "headers", None) or {})
        if exc.status_code == 405:
            # Starlette names only the first route that matched the path; list them all.
            listed = allowed_methods(request) if allowed_methods is not None else []
            headers["Allow"] = ", ".join(listed) or headers.get("Allow", "")
            if detail is None:
                detail = f"{request.method} is not allowed on {request.url.path}; allowed: {headers['Allow']}"
        return problem_response(
            request,
            exc.status_code,
            detail=detail,
            headers=headers or None,
            errors=getattr(exc, "errors", None),
        )

    @app.exception_handler(RequestValidationError)
    async def _validation(request: Request, exc: RequestValidationError) -> Response:
        errors = []
        for e in exc.errors():
            loc = [p for p in e.get("loc", ()) if p != "body" or len(e.get("loc", ())) == 1]
            errors.append(
                {
                    "field": _loc(loc) or "body",
                    "message": e.get("msg", ""),
                    "type": e.get("type", ""),
                }
            )
        first = errors[0] if errors else {"field": "request", "message": "invalid"}
        more = f" (and {len(errors) - 1} more)" if len(errors) > 1 else ""
        return problem_response(
            request, 422, detail=f"{first['field']}: {first['message']}{more}", errors=errors
        )

    @app.exception_handler(InvalidInput)
    async def _invalid(request: Request, exc: InvalidInput) -> Response:
        errors = getattr(exc, "errors", None)
        return problem_response(
            request, 422, detail=str(exc), errors=list(errors) if errors else None
        )

    @app.exception_handler(NotFound)
    async def _not_found(request: Request, exc: NotFound) -> Response:
        return problem_response(request, 404, detail=str(exc))

    @app.exception_handler(TransientError)
    async def _transient(request: Request, exc: TransientError) -> Response:
        log.warning("transient error on %s %s: %s", request.method, request.url.path, exc)
        return problem_response(
            request,
            503,
            detail=f"a storage or network hiccup; try again ({exc})",
            headers={"Retry-After": "5"},
        )

    @app.exception_handler(Exception)
    async def _server_error(request: Request, exc: Exception) -> Response:
        rid = request_id_of(request.scope)
        log.exception(
            "unhandled error request_id=%s on %s %s", rid, request.method, request.url.path
        )
        return problem_response(
            request,
            500,
            detail=f"an internal error occurred; the API log has it under request id {rid}",
        )
