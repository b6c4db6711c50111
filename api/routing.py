"""The route class of every router: JSON request bodies parsed strictly.

Starlette's ``Request.json`` is Python's ``json.loads``, which takes ``NaN``, ``Infinity`` and
``-Infinity`` (not JSON, RFC 8259 section 6) and turns ``1e400`` into ``inf``; a manifest
holding them was stored as invalid JSON. ``StrictJsonRoute`` gives each handler a request whose
``json()`` refuses those (422), and refuses any array longer than ``max_list_items`` (or
``max_frames``, the larger) before a model or validator walks it, so that a 200k-item list
costs neither a 10 MB error list nor the time to make one.
"""

from __future__ import annotations

import json
import math
from collections.abc import Callable, Coroutine
from typing import Any

from fastapi import HTTPException
from fastapi.routing import APIRoute
from starlette.requests import Request
from starlette.responses import Response


class BodyRefused(HTTPException):
    """A 422 raised while the body is parsed (FastAPI lets HTTP exceptions through there)."""

    def __init__(self, field: str, message: str):
        super().__init__(422, f"{field}: {message}")
        self.errors = [{"field": field, "message": message, "type": "json_invalid"}]


def _constant(name: str) -> Any:
    raise BodyRefused("body", f"{name} is not a JSON number (NaN and Infinity are refused)")


def _finite_float(text: str) -> float:
    value = float(text)
    if not math.isfinite(value):
        raise BodyRefused(
            "body", f"the number {text[:40]} is beyond the range of a 64-bit float"
        )
    return value


def _check_lists(value: Any, max_items: int) -> None:
    stack: list[tuple[Any, str]] = [(value, "")]
    while stack:
        item, path = stack.pop()
        if isinstance(item, dict):
            stack.extend((v, f"{path}.{k}" if path else str(k)) for k, v in item.items())
        elif isinstance(item, list):
            if len(item) > max_items:
                raise BodyRefused(
                    path or "body",
                    f"a list of {len(item)} items, above the limit of {max_items} "
                    "(max_list_items)",
                )
            stack.extend((v, f"{path}[{i}]") for i, v in enumerate(item))


def strict_loads(body: bytes | str, *, max_items: int) -> Any:
    """``json.loads`` without NaN, Infinity or out-of-range numbers, with arrays of at most
    ``max_items`` items; refusals raise ``BodyRefused`` (422)."""
    value = json.loads(body, parse_constant=_constant, parse_float=_finite_float)
    _check_lists(value, max_items)
    return value


class StrictJsonRequest(Request):
    async def json(self) -> Any:
        if not hasattr(self, "_json"):
            body = await self.body()
            settings = self.app.state.settings
            self._json = strict_loads(
                body, max_items=max(settings.max_list_items, settings.max_frames)
            )
        return self._json


class StrictJsonRoute(APIRoute):
    """An ``APIRoute`` whose handler parses JSON bodies with ``strict_loads``."""

    def get_route_handler(self) -> Callable[[Request], Coroutine[Any, Any, Response]]:
        handler = super().get_route_handler()

        async def strict_handler(request: Request) -> Response:
            return await handler(
                StrictJsonRequest(request.scope, request.receive, request._send)
            )

        return strict_handler
