"""Errors as ``application/problem+json`` (RFC 9457) for every route, known or not.

Every error the API answers, from an unknown route to a failed checksum, has the members
``type`` (``urn:microgeo:problem:<slug>``), ``title``, ``status`` and ``detail``, and where it
helps ``errors`` (a list naming each bad field) or other members (``missing`` frames, the
current ``offset`` of an upload).
"""

from __future__ import annotations

import http
import logging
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
    body: dict[str, Any] = {
        "type": type_for(slug or _SLUGS.get(status, "error")),
        "title": title or title_for(status),
        "status": status,
    }
    if detail:
        body["detail"] = detail
    if request is not None:
        body["instance"] = request.url.path
    body.update({k: v for k, v in extra.items() if v is not None})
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
        return problem_response(request, exc.status_code, detail=detail, headers=headers or None)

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
        log.exception("unhandled error on %s %s", request.method, request.url.path)
        return problem_response(request, 500, detail="an internal error occurred; see the API log")
