"""The ASGI middleware around every route, and the route table it shares with the 405 answers.

Outermost first (``api.main.create_app`` adds them in the reverse order):

- ``RequestIdMiddleware``: every request gets a request id (the client's ``X-Request-ID``
  when it is plain, else a new one), echoed in the ``X-Request-ID`` of the answer and in every
  problem body, and logged with the problem's full detail.
- ``SecurityHeadersMiddleware``: ``X-Content-Type-Options: nosniff`` and a
  ``Content-Security-Policy`` (``API_CSP`` unless the route set its own) on every answer.
- ``BodyGateMiddleware``: before a byte of a request body is received, the bearer token and
  its role for the route (401/403), the route's body limit against ``Content-Length`` (413)
  and the token's concurrent large bodies (429); while the body is received, the limit again,
  counted (413). The roles are read from the route's own dependencies, so the gate and the
  route cannot disagree.
- ``TusHeaderMiddleware``: ``Tus-Resumable`` on every answer under ``/v1/uploads``.
- ``QueryCheckMiddleware``: unknown, repeated or NUL-bearing query parameters answer 422.
- ``RouteTable`` / ``route_table(app)``: paths, methods and query parameters read from the
  OpenAPI document; ``allowed_methods(request)`` gives the ``Allow`` header of a 405.

Their answers are problem documents (``api.problems``), written straight to ASGI ``send``.
"""

from __future__ import annotations

import json
import re
from dataclasses import dataclass
from typing import Any
from urllib.parse import parse_qsl

from fastapi.routing import APIRoute
from starlette.concurrency import run_in_threadpool
from starlette.exceptions import HTTPException as StarletteHTTPException
from starlette.requests import Request
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from api.deps import BAD_TOKEN, NO_TOKEN, current_token, forbidden_detail
from api.problems import (
    PROBLEM_JSON,
    REQUEST_ID_HEADER,
    new_request_id,
    problem_body,
    request_id_of,
)
from api.tus import TUS_VERSION
from services.db.models import Role
from services.db.session import make_session
from services.settings import Settings
from services.tokens import authenticate

API_PREFIX = "/v1"
_TUS_PATH = f"{API_PREFIX}/uploads"

#: The Content-Security-Policy of every answer that does not set its own: API answers are data,
#: never documents that may run or load anything (an artifact opened in a tab included).
API_CSP = "default-src 'none'; frame-ancestors 'none'; base-uri 'none'; form-action 'none'"

#: Which setting bounds the body of which operation (by operationId); every other: max_json_bytes.
BODY_LIMITS = {
    "upload_patch": "max_chunk_bytes",
    "create_scan": "max_scan_bytes",
    "import_scan": "max_scan_bytes",
    "create_exemplar": "max_scan_bytes",
    "create_session": "max_manifest_bytes",
}
DEFAULT_BODY_LIMIT = "max_json_bytes"
RETRY_AFTER_S = 5


class _BodyTooLarge(StarletteHTTPException):
    pass


def _header(scope: Scope, name: bytes) -> bytes | None:
    for key, value in scope.get("headers") or ():
        if key.lower() == name:
            return value
    return None


class RequestIdMiddleware:
    """A request id for every request: in ``scope["state"]["request_id"]`` for the problem
    handlers and in the ``X-Request-ID`` header of the answer."""

    def __init__(self, app: ASGIApp):
        self.app = app

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        given = _header(scope, REQUEST_ID_HEADER.lower().encode())
        rid = new_request_id(given.decode("latin-1") if given else None)
        scope.setdefault("state", {})["request_id"] = rid

        async def send_with_id(message: Message) -> None:
            if message["type"] == "http.response.start":
                headers = [
                    h
                    for h in message.get("headers", [])
                    if h[0].lower() != REQUEST_ID_HEADER.lower().encode()
                ]
                headers.append((REQUEST_ID_HEADER.lower().encode(), rid.encode()))
                message = {**message, "headers": headers}
            await send(message)

        await self.app(scope, receive, send_with_id)


class SecurityHeadersMiddleware:
    """``X-Content-Type-Options: nosniff`` on every answer, and ``API_CSP`` where the answer
    has no Content-Security-Policy of its own (the dashboard's pages and ``/docs`` set theirs)."""

    def __init__(self, app: ASGIApp):
        self.app = app

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return

        async def send_with_headers(message: Message) -> None:
            if message["type"] == "http.response.start":
                headers = list(message.get("headers", []))
                names = {h[0].lower() for h in headers}
                if b"x-content-type-options" not in names:
                    headers.append((b"x-content-type-options", b"nosniff"))
                if b"content-security-policy" not in names:
                    headers.append((b"content-security-policy", API_CSP.encode()))
                message = {**message, "headers": headers}
            await send(message)

        await self.app(scope, receive, send_with_headers)


@dataclass(frozen=True)
class RoutePolicy:
    """What the gate knows of an operation: the roles that may call it (None: no token
    needed) and the setting that bounds its body."""

    name: str
    roles: frozenset[Role] | None
    limit_setting: str


def route_policy(route: APIRoute) -> RoutePolicy:
    """The roles an operation's dependencies let through (``require_roles`` checks and
    ``current_token``, however deep), intersected; and its body limit's setting."""
    needs_token = False
    allowed = set(Role)
    stack = [route.dependant]
    while stack:
        dependant = stack.pop()
        for sub in dependant.dependencies:
            roles = getattr(sub.call, "roles", None)
            if roles is not None:
                allowed &= set(roles)
                needs_token = True
            elif sub.call is current_token:
                needs_token = True
            stack.append(sub)
    return RoutePolicy(
        name=route.name,
        roles=frozenset(allowed) if needs_token else None,
        limit_setting=BODY_LIMITS.get(route.name, DEFAULT_BODY_LIMIT),
    )


_UNMATCHED = RoutePolicy(name="", roles=None, limit_setting=DEFAULT_BODY_LIMIT)


class BodyGateMiddleware:
    """Nothing of a request body is received before the token, its role and the size are
    known to be acceptable.

    For a request with a body (``Content-Length`` above 0 or ``Transfer-Encoding``) to an
    operation that needs a token: no token or an unknown one answers 401, a role the operation
    refuses 403, without receiving the body (the connection is then closed). Then the body's
    limit (``BODY_LIMITS``: ``max_chunk_bytes`` for a tus PATCH, ``max_scan_bytes`` for
    ``POST /v1/scans``, ``max_manifest_bytes`` for ``POST /v1/sessions``, ``max_json_bytes`` for
    every other): a larger ``Content-Length`` answers 413 at once; a body without one is counted
    while it is received and refused (413) when it passes the limit. A large body (above
    ``large_body_bytes``, or chunked to a route whose limit is larger) counts against its
    token's ``max_large_bodies_per_token`` in this process while it is received and handled:
    one more answers 429 with ``Retry-After``.

    The settings are read on each request (tests change them on the running application).
    """

    def __init__(self, app: ASGIApp, settings: Settings):
        self.app = app
        self.settings = settings
        self._large: dict[str, int] = {}

    def policy_for(self, scope: Scope) -> RoutePolicy:
        """The policy of the operation the request is for (from the route table), or
        ``_UNMATCHED`` for a path or method no operation has (answered 404/405 unread)."""
        app = scope.get("app")
        if app is None:
            return _UNMATCHED
        name = route_table(app).operation_for(scope.get("path", ""), scope.get("method", ""))
        return getattr(app.state, "route_policies", {}).get(name, _UNMATCHED)

    def limit_for(self, scope: Scope) -> int:
        return int(getattr(self.settings, self.policy_for(scope).limit_setting))

    def _lookup(self, plain: str) -> tuple[str, Role] | None:
        db = make_session(self.settings.database_url)
        try:
            row = authenticate(db, plain)
            return (row.id, row.role) if row is not None else None
        finally:
            db.close()

    async def _authorize(
        self, scope: Scope, send: Send, roles: frozenset[Role]
    ) -> tuple[str, Role] | None:
        """The token's (id, role), or None once a 401/403 has been answered."""
        header = (_header(scope, b"authorization") or b"").decode("latin-1")
        scheme, _, plain = header.partition(" ")
        if scheme.lower() != "bearer" or not plain.strip():
            await send_problem(
                send, 401, NO_TOKEN[0], scope, headers={"WWW-Authenticate": NO_TOKEN[1]}
            )
            return None
        found = await run_in_threadpool(self._lookup, plain.strip())
        if found is None:
            await send_problem(
                send, 401, BAD_TOKEN[0], scope, headers={"WWW-Authenticate": BAD_TOKEN[1]}
            )
            return None
        if found[1] not in roles:
            await send_problem(send, 403, forbidden_detail(found[1], roles), scope)
            return None
        return found

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        raw_length = _header(scope, b"content-length")
        declared = int(raw_length) if raw_length is not None and raw_length.isdigit() else None
        chunked = _header(scope, b"transfer-encoding") is not None
        has_body = chunked or bool(declared)
        policy = self.policy_for(scope) if has_body else _UNMATCHED
        limit = int(getattr(self.settings, policy.limit_setting))
        token_id = None
        if has_body and policy.roles is not None:
            found = await self._authorize(scope, send, policy.roles)
            if found is None:
                return
            token_id = found[0]
        if declared is not None and declared > limit:
            await send_problem(
                send,
                413,
                f"the request body ({declared} bytes) is above the limit of {limit} bytes "
                f"for {scope.get('path')} ({policy.limit_setting})",
                scope,
                limit=limit,
            )
            return
        threshold = self.settings.large_body_bytes
        large = has_body and (
            (declared is not None and declared > threshold)
            or (declared is None and limit > threshold)
        )
        counted = large and token_id is not None
        if counted:
            most = self.settings.max_large_bodies_per_token
            if self._large.get(token_id, 0) >= most:
                await send_problem(
                    send,
                    429,
                    f"this token is already sending {most} large request bodies to this "
                    f"server (max_large_bodies_per_token); try again when one has finished",
                    scope,
                    slug="too-many-requests",
                    headers={"Retry-After": str(RETRY_AFTER_S)},
                )
                return
            self._large[token_id] = self._large.get(token_id, 0) + 1
        seen = 0

        async def limited() -> Message:
            nonlocal seen
            message = await receive()
            if message["type"] == "http.request":
                seen += len(message.get("body", b""))
                if seen > limit:
                    raise _BodyTooLarge(
                        413,
                        f"the request body is above the limit of {limit} bytes "
                        f"({policy.limit_setting})",
                    )
            return message

        try:
            await self.app(scope, limited, send)
        finally:
            if counted:
                left = self._large.get(token_id, 1) - 1
                if left > 0:
                    self._large[token_id] = left
                else:
                    self._large.pop(token_id, None)


#: Kept for callers of the earlier name.
LimitsMiddleware = BodyGateMiddleware


async def send_problem(
    send: Send,
    status: int,
    detail: str,
    scope: Scope,
    *,
    slug: str | None = "too-large",
    headers: dict[str, str] | None = None,
    **extra: Any,
) -> None:
    """Answer a problem straight to ASGI ``send`` and close the connection (the request's
    body, if any, is left unread)."""
    if slug == "too-large" and status != 413:
        slug = None
    body = json.dumps(
        problem_body(
            status,
            detail=detail,
            slug=slug,
            instance=scope.get("path"),
            request_id=request_id_of(scope),
            method=scope.get("method", ""),
            **extra,
        )
    ).encode()
    raw_headers = [
        (b"content-type", PROBLEM_JSON.encode()),
        (b"content-length", str(len(body)).encode()),
        (b"connection", b"close"),
    ]
    raw_headers += [(k.lower().encode(), v.encode()) for k, v in (headers or {}).items()]
    await send({"type": "http.response.start", "status": status, "headers": raw_headers})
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
        self.operations: list[tuple[re.Pattern[str], dict[str, str]]] = []
        for template, item in doc.get("paths", {}).items():
            regex = re.compile("^" + re.sub(r"\\{[^/]+?\\}", "[^/]+", re.escape(template)) + "$")
            methods = {
                m.upper(): {p["name"] for p in op.get("parameters", []) if p.get("in") == "query"}
                for m, op in item.items()
            }
            self.entries.append((regex, methods))
            self.operations.append(
                (regex, {m.upper(): op.get("operationId", "") for m, op in item.items()})
            )

    def operation_for(self, path: str, method: str) -> str | None:
        """The operationId (the route's function name) of ``method path``, if any."""
        for regex, ops in self.operations:
            if method in ops and regex.match(path):
                return ops[method]
        return None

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
                    await send_problem(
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
                    await send_problem(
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
                    await send_problem(
                        send, 422, detail, scope, slug="invalid-input", errors=errors
                    )
                    return
        await self.app(scope, receive, send)


def allowed_methods(request: Request) -> list[str]:
    """The methods the route table has for the request's path (the ``Allow`` of a 405)."""
    return sorted(route_table(request.app).methods_for(request.url.path) or ())
