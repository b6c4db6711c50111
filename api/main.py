"""The FastAPI application (SPEC section 7): every route under ``/v1``, errors as
``application/problem+json``, request size limits, the OpenAPI document at ``/openapi.json``.

``create_app(settings)`` builds an application around one Settings object; ``microgeo serve``
runs it with uvicorn. The database is migrated when the application starts. The middleware and
the route table are in ``api.middleware``, the error handlers in ``api.problems``.
"""

from __future__ import annotations

import json
from contextlib import asynccontextmanager
from typing import Any

from fastapi import FastAPI
from fastapi.openapi.utils import get_openapi
from starlette.concurrency import run_in_threadpool

from api import problems
from api.middleware import (
    API_PREFIX,
    LimitsMiddleware,
    QueryCheckMiddleware,
    TusHeaderMiddleware,
    allowed_methods,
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


def create_app(settings: Settings | None = None) -> FastAPI:
    """The microgeo API around ``settings`` (default: the process-wide settings)."""
    settings = settings or get_settings()

    @asynccontextmanager
    async def lifespan(app: FastAPI):
        await run_in_threadpool(migrate, settings.database_url)
        yield

    app = FastAPI(
        title="microgeo",
        version=VERSION,
        description=DESCRIPTION,
        openapi_url="/openapi.json",
        docs_url="/docs",
        redoc_url=None,
        lifespan=lifespan,
        generate_unique_id_function=lambda route: route.name,
    )
    app.state.settings = settings
    app.state.store = open_store(
        settings.store_url, s3_endpoint_url=settings.s3_endpoint_url or None
    )
    (settings.home / "uploads").mkdir(parents=True, exist_ok=True)
    problems.install(app, allowed_methods=allowed_methods)
    app.include_router(health.router, prefix=API_PREFIX)
    for module in (
        tokens,
        sessions,
        uploads,
        jobs,
        artifacts,
        exemplars,
        scans,
        synthesis,
        webhooks,
    ):
        app.include_router(module.router, prefix=API_PREFIX, responses=_AUTH_PROBLEMS)
    _mount_dashboard(app)
    app.add_middleware(QueryCheckMiddleware)
    app.add_middleware(LimitsMiddleware, settings=settings)
    app.add_middleware(TusHeaderMiddleware)
    app.openapi = lambda: _openapi(app)  # type: ignore[method-assign]
    return app
