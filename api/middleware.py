"""The ASGI middleware around every route, and the route table it shares with the 405 answers.

- ``LimitsMiddleware``: request bodies above their route's limit answer 413, before or while
  they are read.
- ``TusHeaderMiddleware``: ``Tus-Resumable`` on every answer under ``/v1/uploads``.
- ``QueryCheckMiddleware``: unknown, repeated or NUL-bearing query parameters answer 422.
- ``RouteTable`` / ``route_table(app)``: paths, methods and query parameters read from the
  OpenAPI document; ``allowed_methods(request)`` gives the ``Allow`` header of a 405.

Their answers are problem documents (``api.problems``), written straight to ASGI ``send``.
"""

from __future__ import annotations

import json
import re
from typing import Any
from urllib.parse import parse_qsl

from starlette.exceptions import HTTPException as StarletteHTTPException
from starlette.requests import Request
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from api.problems import PROBLEM_JSON, title_for, type_for
from api.tus import TUS_VERSION
from services.settings import Settings

API_PREFIX = "/v1"
_TUS_PATH = f"{API_PREFIX}/uploads"


class _BodyTooLarge(StarletteHTTPException):
    pass


class LimitsMiddleware:
    """Refuse request bodies above the limit for their route (413), before or while reading.

    Frame chunks (PATCH /v1/uploads/...) may be ``max_chunk_bytes``, scan uploads
    ``max_upload_bytes``; every other body (manifests, JSON requests) ``max_manifest_bytes``.
    """

    def __init__(self, app: ASGIApp, settings: Settings):
        self.app = app
        self.settings = settings

    def limit_for(self, scope: Scope) -> int:
        path, method = scope.get("path", ""), scope.get("method", "")
        if method == "PATCH" and path.startswith(_TUS_PATH + "/"):
            return self.settings.max_chunk_bytes
        if method == "POST" and path.rstrip("/") == f"{API_PREFIX}/scans":
            return self.settings.max_upload_bytes
        return self.settings.max_manifest_bytes

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        limit = self.limit_for(scope)
        declared = dict(scope.get("headers") or []).get(b"content-length")
        if declared is not None and declared.isdigit() and int(declared) > limit:
            await _send_problem(
                send,
                413,
                f"the request body ({int(declared)} bytes) is above the limit of "
                f"{limit} bytes for {scope.get('path')}",
                scope,
            )
            return
        seen = 0

        async def limited() -> Message:
            nonlocal seen
            message = await receive()
            if message["type"] == "http.request":
                seen += len(message.get("body", b""))
                if seen > limit:
                    raise _BodyTooLarge(
                        413, f"the request body is above the limit of {limit} bytes"
                    )
            return message

        await self.app(scope, limited, send)


async def _send_problem(
    send: Send, status: int, detail: str, scope: Scope, *, slug: str = "too-large", **extra: Any
) -> None:
    body = json.dumps(
        {
            "type": type_for(slug),
            "title": title_for(status),
            "status": status,
            "detail": detail,
            "instance": scope.get("path"),
            **extra,
        }
    ).encode()
    await send(
        {
            "type": "http.response.start",
            "status": status,
            "headers": [
                (b"content-type", PROBLEM_JSON.encode()),
                (b"content-length", str(len(body)).encode()),
                (b"connection", b"close"),
            ],
        }
    )
    await send({"type": "http.response.body", "body": body})


class TusHeaderMiddleware:
    """``Tus-Resumable: 1.0.0`` on every answer under /v1/uploads, errors included."""

    def __init__(self, app: ASGIApp):
        self.app = app

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http" or not scope.get("path", "").startswith(_TUS_PATH):
            await self.app(scope, receive, send)
            return

        async def send_with_header(message: Message) -> None:
            if message["type"] == "http.response.start":
                headers = [
                    h for h in message.get("headers", []) if h[0].lower() != b"tus-resumable"
                ]
                headers.append((b"tus-resumable", TUS_VERSION.encode()))
                message = {**message, "headers": headers}
            await send(message)

        await self.app(scope, receive, send_with_header)


class RouteTable:
    """Paths, methods and query parameters, read from the OpenAPI document: the one source
    for ``Allow`` on 405 answers and for refusing unknown query parameters."""

    def __init__(self, doc: dict[str, Any]):
        self.entries: list[tuple[re.Pattern[str], dict[str, set[str]]]] = []
        for template, item in doc.get("paths", {}).items():
            regex = re.sub(r"\\{[^/]+?\\}", "[^/]+", re.escape(template))
            methods = {
                m.upper(): {p["name"] for p in op.get("parameters", []) if p.get("in") == "query"}
                for m, op in item.items()
            }
            self.entries.append((re.compile(f"^{regex}$"), methods))

    def methods_for(self, path: str) -> dict[str, set[str]] | None:
        found: dict[str, set[str]] = {}
        for regex, methods in self.entries:
            if regex.match(path):
                found.update(methods)
        return found or None


def route_table(app: Any) -> RouteTable:
    table = getattr(app.state, "route_table", None)
    if table is None:
        table = app.state.route_table = RouteTable(app.openapi())
    return table


class QueryCheckMiddleware:
    """Refuse query parameters an operation does not define (422), so that a misspelt filter
    (``?sesion=``) is an error, not a silently unfiltered list."""

    def __init__(self, app: ASGIApp):
        self.app = app

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] == "http" and scope.get("query_string"):
            methods = route_table(scope["app"]).methods_for(scope.get("path", ""))
            known = (methods or {}).get(scope.get("method", ""))
            if known is not None:
                query = scope["query_string"].decode("latin-1")
                pairs = parse_qsl(query, keep_blank_values=True)
                unknown = sorted({k for k, _ in pairs} - known)
                if unknown:
                    listed = ", ".join(repr(u) for u in unknown)
                    takes = ", ".join(sorted(known)) or "none"
                    errors = [
                        {"field": f"query.{u}", "message": "unknown query parameter"}
                        for u in unknown
                    ]
                    detail = f"unknown query parameter(s) {listed}; this operation takes: {takes}"
                    await _send_problem(
                        send, 422, detail, scope, slug="invalid-input", errors=errors
                    )
                    return
                # Every query parameter here is a scalar: a repeated one is ambiguous.
                names = [k for k, _ in pairs]
                repeated = sorted({k for k in names if names.count(k) > 1})
                if repeated:
                    errors = [
                        {"field": f"query.{k}", "message": "given more than once"} for k in repeated
                    ]
                    detail = (
                        f"query parameter(s) {', '.join(map(repr, repeated))} given more than once"
                    )
                    await _send_problem(
                        send, 422, detail, scope, slug="invalid-input", errors=errors
                    )
                    return
                # PostgreSQL text cannot hold NUL: refuse it here rather than fail in a query.
                nul = sorted({k for k, v in pairs if "\x00" in v})
                if nul:
                    errors = [
                        {"field": f"query.{k}", "message": "contains a NUL character"} for k in nul
                    ]
                    detail = (
                        f"query parameter(s) {', '.join(map(repr, nul))} contain a NUL character"
                    )
                    await _send_problem(
                        send, 422, detail, scope, slug="invalid-input", errors=errors
                    )
                    return
        await self.app(scope, receive, send)


def allowed_methods(request: Request) -> list[str]:
    """The methods the route table has for the request's path (the ``Allow`` of a 405)."""
    return sorted(route_table(request.app).methods_for(request.url.path) or ())
