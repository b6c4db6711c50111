"""The interactive API pages at ``/docs``: Swagger UI served from this server, never a CDN.

FastAPI's own ``/docs`` loads Swagger UI's script and style sheet from a public CDN, with no
integrity check, on the dashboard's origin, where the dashboard keeps its token in
``sessionStorage``: whoever serves that script could read it. Here the assets come from the
``swagger-ui-py`` package (a project dependency; its ``static/`` folder holds the Swagger UI 5
distribution, which renders OpenAPI 3.1 as FastAPI writes it), the page has no inline script
(``/docs/init.js`` starts Swagger UI), and every answer carries ``DOCS_CSP``, which lets the
page load and call nothing but this origin.

``settings.api_docs = false`` switches the pages off (404); the OpenAPI document stays at
``/openapi.json``.
"""

from __future__ import annotations

import importlib.util
from pathlib import Path

from fastapi import FastAPI, Request
from fastapi.responses import FileResponse, HTMLResponse, Response

from api.problems import problem_response

#: Scripts, styles, data and images from this origin only; nothing inline (Swagger UI's
#: components set their styles through the DOM, which style-src does not govern).
DOCS_CSP = (
    "default-src 'none'; script-src 'self'; style-src 'self'; "
    "img-src 'self' data:; font-src 'self' data:; connect-src 'self'; base-uri 'none'; "
    "form-action 'none'; frame-ancestors 'none'"
)
ASSETS = {
    "swagger-ui-bundle.js": "text/javascript; charset=utf-8",
    "swagger-ui.css": "text/css; charset=utf-8",
    "favicon-32x32.png": "image/png",
}
_HEADERS = {
    "Content-Security-Policy": DOCS_CSP,
    "X-Content-Type-Options": "nosniff",
    "Referrer-Policy": "no-referrer",
    "Cache-Control": "no-cache",
}
# Relative URLs, so that the pages also work behind a proxy that mounts the API under a prefix.
_PAGE = """<!DOCTYPE html>
<html lang="en">
<head>
<meta charset="utf-8">
<title>{title} API</title>
<link rel="stylesheet" href="docs/assets/swagger-ui.css">
<link rel="icon" type="image/png" href="docs/assets/favicon-32x32.png">
</head>
<body>
<div id="swagger-ui"></div>
<script src="docs/assets/swagger-ui-bundle.js"></script>
<script src="docs/init.js"></script>
</body>
</html>
"""
_INIT = """window.ui = SwaggerUIBundle({
  url: "openapi.json",
  dom_id: "#swagger-ui",
  layout: "BaseLayout",
  deepLinking: true,
  showExtensions: true,
  showCommonExtensions: true,
  presets: [SwaggerUIBundle.presets.apis, SwaggerUIBundle.SwaggerUIStandalonePreset],
});
"""


def swagger_ui_dir() -> Path | None:
    """The folder of Swagger UI's distribution files in the installed ``swagger-ui-py``."""
    spec = importlib.util.find_spec("swagger_ui")
    for location in (spec.submodule_search_locations or []) if spec else []:
        folder = Path(location) / "static"
        if (folder / "swagger-ui-bundle.js").is_file():
            return folder
    return None


def mount(app: FastAPI) -> None:
    """``GET /docs``, ``/docs/init.js`` and ``/docs/assets/{name}`` on ``app``."""
    folder = swagger_ui_dir()

    @app.get("/docs", include_in_schema=False)
    def docs_page(request: Request) -> Response:
        if folder is None:
            return problem_response(
                request,
                503,
                detail="Swagger UI is not installed (the swagger-ui-py package); "
                "the OpenAPI document is at /openapi.json",
            )
        return HTMLResponse(_PAGE.format(title=app.title), headers=_HEADERS)

    @app.get("/docs/init.js", include_in_schema=False)
    def docs_init() -> Response:
        return Response(_INIT, media_type="text/javascript; charset=utf-8", headers=_HEADERS)

    @app.get("/docs/assets/{name}", include_in_schema=False)
    def docs_asset(name: str, request: Request) -> Response:
        if folder is None or name not in ASSETS:
            return problem_response(request, 404, detail=f"no asset {name}")
        return FileResponse(folder / name, media_type=ASSETS[name], headers=_HEADERS)
