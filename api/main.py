"""The FastAPI application (SPEC section 7): every route under ``/v1``, errors as
``application/problem+json``, request size limits, the OpenAPI document at ``/openapi.json``.

``create_app(settings)`` builds an application around one Settings object; ``microgeo serve``
runs it with uvicorn. The database is migrated when the application starts. The middleware and
the route table are in ``api.middleware``, the error handlers in ``api.problems``.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import logging
import sys
from contextlib import asynccontextmanager
from typing import Any

from fastapi import FastAPI
from fastapi.openapi.utils import get_openapi
from fastapi.routing import APIRoute
from starlette.concurrency import run_in_threadpool

from api import problems
from api.middleware import (
    API_PREFIX,
    BodyGateMiddleware,
    QueryCheckMiddleware,
    RequestIdMiddleware,
    SecurityHeadersMiddleware,
    TusHeaderMiddleware,
    allowed_methods,
    route_policy,
)
from api.problems import ProblemOut
from api.routers import (
    artifacts,
    exemplars,
    health,
    jobs,
    scans,
    sessions,
    synthesis,
    tokens,
    uploads,
    webhooks,
)
from api.routers.health import VERSION
from api.routing import StrictJsonRoute
from api.schemas import Manifest
from services.db.session import migrate
from services.settings import Settings, get_settings
from services.storage import open_store

DESCRIPTION = """\
microgeo's HTTP API: capture sessions and their resumable (tus 1.0) frame uploads, jobs,
exemplars, face scans, synthesis, renders, artifacts and webhooks. Every route but
`/v1/health` needs `Authorization: Bearer <token>`; errors are `application/problem+json`.
See docs/api.md.
"""


def _openapi(app: FastAPI) -> dict[str, Any]:
    if app.openapi_schema:
        return app.openapi_schema
    doc = get_openapi(
        title=app.title, version=app.version, description=app.description, routes=app.routes
    )
    schemas = doc.setdefault("components", {}).setdefault("schemas", {})
    ref = "#/components/schemas/{model}"
    schemas["Problem"] = ProblemOut.model_json_schema(ref_template=ref)
    manifest = Manifest.model_json_schema(ref_template=ref, by_alias=True)
    schemas.update(manifest.pop("$defs", {}))
    schemas["Manifest"] = manifest
    for path_item in doc.get("paths", {}).values():
        for op in path_item.values():
            name = op.pop("x-body-schema", None)
            if name:
                op["requestBody"]["content"]["application/json"]["schema"] = {
                    "$ref": f"#/components/schemas/{name}"
                }
        for op in path_item.values():
            if "requestBody" in op:
                _body_example(op["requestBody"], schemas)
                op["responses"].setdefault("413", problems.problems(413)[413])
                op["responses"].setdefault(
                    "400",
                    problems.problems(400, descriptions={400: "a body that cannot be parsed"})[400],
                )
    text = json.dumps(doc)
    for unused in ("HTTPValidationError", "ValidationError"):
        if f"#/components/schemas/{unused}" not in text:
            schemas.pop(unused, None)
    app.openapi_schema = doc
    return doc


#: Examples of the multipart bodies (their fields; the files are binary parts).
_MULTIPART_EXAMPLES = {
    "Body_create_scan": {"name": "lps-4k", "subject_id": "LPS", "pixel_size_um": 60.0},
    "Body_create_exemplar": {"region": "forehead", "subject_id": "S1"},
}


def _body_example(body: dict[str, Any], schemas: dict[str, Any]) -> None:
    """Every request body carries an example: a JSON body its model's first example (the
    manifest SPEC section 4's), a multipart body its fields' (files declared binary, sent as
    ``application/octet-stream`` parts)."""
    for media, content in body.get("content", {}).items():
        ref = content.get("schema", {}).get("$ref", "")
        name = ref.rsplit("/", 1)[-1]
        schema = schemas.get(name, {})
        if "example" in content:
            continue
        if media == "application/json":
            if name == "Manifest":
                from services.manifest import example_manifest

                content["example"] = example_manifest(2)
            elif schema.get("examples"):
                content["example"] = schema["examples"][0]
        elif media == "multipart/form-data":
            files = [
                k for k, v in schema.get("properties", {}).items()
                if "binary" in json.dumps(v)
            ]
            content.setdefault("encoding", {}).update(
                {k: {"contentType": "application/octet-stream"} for k in files}
            )
            if name in _MULTIPART_EXAMPLES:
                content["example"] = _MULTIPART_EXAMPLES[name]


_AUTH_PROBLEMS = problems.problems(
    401,
    403,
    422,
    descriptions={
        401: "no token, or an unknown or revoked one",
        403: "the token's role may not do this",
        422: "invalid parameters or body (each listed in `errors`)",
    },
)


def _mount_dashboard(app: FastAPI) -> None:
    """The studio dashboard (issue 7) at ``/``."""
    from api import dashboard

    dashboard.mount(app)


def _log_to_stderr() -> None:
    """The ``microgeo.api`` log (problems with their request ids and full details) on stderr,
    where ``microgeo serve`` writes uvicorn's own, unless the process configured logging."""
    log = logging.getLogger("microgeo.api")
    if log.handlers or logging.getLogger().handlers:
        return
    handler = logging.StreamHandler(sys.stderr)
    handler.setFormatter(logging.Formatter("%(asctime)s %(levelname)s %(name)s: %(message)s"))
    log.addHandler(handler)
    log.setLevel(logging.INFO)


def _sweep_keys(settings: Settings) -> int:
    from api.idempotency import sweep_idempotency_keys
    from services.db.session import session_scope

    with session_scope(settings.database_url) as db:
        return sweep_idempotency_keys(db)


async def _sweep_uploads(app: FastAPI, settings: Settings) -> None:
    """Expire idle uploads and remove this machine's leftover ``.part`` files, at the start and
    every ``upload_sweep_interval_s`` (only this process can remove its local partial files);
    delete idempotency keys past their 24 h."""
    from api.upload_store import sweep_uploads

    log = logging.getLogger("microgeo.api")
    while True:
        try:
            ids = await run_in_threadpool(sweep_uploads, settings, app.state.store)
            if ids:
                log.info("expired %d idle upload(s): %s", len(ids), ids)
            keys = await run_in_threadpool(_sweep_keys, settings)
            if keys:
                log.info("deleted %d idempotency key(s) past their 24 h", keys)
        except Exception:  # the sweep must never take the API down
            log.warning("upload sweep failed", exc_info=True)
        await asyncio.sleep(settings.upload_sweep_interval_s)


def create_app(settings: Settings | None = None) -> FastAPI:
    """The microgeo API around ``settings`` (default: the process-wide settings)."""
    settings = settings or get_settings()

    @asynccontextmanager
    async def lifespan(app: FastAPI):
        await run_in_threadpool(migrate, settings.database_url)
        sweeper = asyncio.create_task(_sweep_uploads(app, settings))
        try:
            yield
        finally:
            sweeper.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await sweeper

    app = FastAPI(
        title="microgeo",
        version=VERSION,
        description=DESCRIPTION,
        openapi_url="/openapi.json",
        docs_url=None,  # served by api.docs_ui, from the installed package, with a CSP
        redoc_url=None,
        lifespan=lifespan,
        generate_unique_id_function=lambda route: route.name,
    )
    app.router.route_class = StrictJsonRoute
    app.state.settings = settings
    _log_to_stderr()
    app.state.store = open_store(
        settings.store_url, s3_endpoint_url=settings.s3_endpoint_url or None
    )
    (settings.home / "uploads").mkdir(parents=True, exist_ok=True)
    problems.install(app, allowed_methods=allowed_methods)
    app.include_router(health.router, prefix=API_PREFIX)
    modules = (tokens, sessions, uploads, jobs, artifacts, exemplars, scans, synthesis, webhooks)
    for module in modules:
        app.include_router(module.router, prefix=API_PREFIX, responses=_AUTH_PROBLEMS)
    # What the body gate checks before a body is read, by operationId (api.middleware).
    app.state.route_policies = {
        route.name: route_policy(route)
        for module in (health, *modules)
        for route in module.router.routes
        if isinstance(route, APIRoute)
    }
    _mount_dashboard(app)
    if settings.api_docs:
        from api import docs_ui

        docs_ui.mount(app)
    # Added innermost first: a request meets RequestId, SecurityHeaders, Tus, BodyGate, Query
    # (so that the gate's own answers carry Tus-Resumable, a request id and the headers).
    app.add_middleware(QueryCheckMiddleware)
    app.add_middleware(BodyGateMiddleware, settings=settings)
    app.add_middleware(TusHeaderMiddleware)
    app.add_middleware(SecurityHeadersMiddleware)
    app.add_middleware(RequestIdMiddleware)
    app.openapi = lambda: _openapi(app)  # type: ignore[method-assign]
    return app
