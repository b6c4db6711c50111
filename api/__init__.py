"""microgeo's HTTP API (FastAPI): ``create_app(settings)`` builds the application.

``create_app`` is loaded on first use, so that importing one of the package's modules
(``api.problems``, ``api.schemas``) does not import the whole application.
"""

from __future__ import annotations

from typing import Any

__all__ = ["create_app"]


def __getattr__(name: str) -> Any:
    if name == "create_app":
        from api.main import create_app

        return create_app
    raise AttributeError(f"module 'api' has no attribute {name!r}")
