"""Health: the one route without a token; checks that the database answers."""

from __future__ import annotations

from importlib import metadata

from fastapi import APIRouter
from sqlalchemy import text
from sqlalchemy.exc import SQLAlchemyError

from api.deps import DB
from api.problems import Problem, problems
from api.routing import StrictJsonRoute
from api.schemas import Health

router = APIRouter(tags=["health"], route_class=StrictJsonRoute)

try:
    VERSION = metadata.version("microgeo")
except metadata.PackageNotFoundError:  # running from a checkout that is not installed
    VERSION = "0+unknown"


@router.get("/health", response_model=Health, responses=problems(503))
def health(db: DB) -> Health:
    """``ok`` when the API runs and its database answers; 503 otherwise."""
    try:
        db.execute(text("SELECT 1"))
    except SQLAlchemyError as exc:
        raise Problem(503, f"the database does not answer ({type(exc).__name__})") from None
    return Health(status="ok", database="ok", version=VERSION)
