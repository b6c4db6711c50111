"""Exemplars (measured skin patches, SPEC section 5): list, filter by subject and region, get."""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, Query
from sqlalchemy import select
from sqlalchemy.orm import Session

from api.deps import DB, IdPath, StaffToken
from api.pagination import Cursor, Limit, paginate
from api.problems import Problem, problems
from api.routing import StrictJsonRoute
from api.schemas import ExemplarDetail, ExemplarOut, ExemplarPage
from services.db.models import Artifact, Exemplar
from services.manifest import normalize_region
from services.regions import REGIONS

router = APIRouter(prefix="/exemplars", tags=["exemplars"], route_class=StrictJsonRoute)

_COLUMNS = (
    "id",
    "subject_id",
    "region",
    "pixel_size_um",
    "width",
    "height",
    "brdf",
    "maps",
    "session_id",
    "job_id",
    "created_at",
)


def _previews(db: Session, exemplars: list[Exemplar]) -> dict[str, dict[str, str]]:
    """Preview artifacts (kind ``preview``) per exemplar, plus any ``maps["previews"]`` entry."""
    out: dict[str, dict[str, str]] = {e.id: {} for e in exemplars}
    for e in exemplars:
        extra = (e.maps or {}).get("previews")
        if isinstance(extra, dict):
            out[e.id].update({str(k): str(v) for k, v in extra.items()})
    if exemplars:
        rows = db.execute(
            select(Artifact.exemplar_id, Artifact.name, Artifact.id).where(
                Artifact.exemplar_id.in_(list(out)), Artifact.kind == "preview"
            )
        )
        for ex_id, name, art_id in rows:
            out[ex_id].setdefault(name, art_id)
    return out


def exemplar_out(e: Exemplar, previews: dict[str, str]) -> ExemplarOut:
    return ExemplarOut.model_validate(
        {**{c: getattr(e, c) for c in _COLUMNS}, "previews": previews}
    )


@router.get("", response_model=ExemplarPage, responses=problems(400))
def list_exemplars(
    db: DB,
    token: StaffToken,
    subject: Annotated[str | None, Query(max_length=100)] = None,
    region: Annotated[str | None, Query(max_length=40, description=", ".join(REGIONS))] = None,
    limit: Limit = 50,
    cursor: Cursor = None,
) -> ExemplarPage:
    """Exemplars, newest first, filtered by subject and region."""
    stmt = select(Exemplar)
    if subject:
        stmt = stmt.where(Exemplar.subject_id == subject)
    if region:
        try:
            stmt = stmt.where(Exemplar.region == normalize_region(region))
        except ValueError as exc:
            raise Problem(422, f"region: {exc}") from None
    rows, next_cursor = paginate(db, stmt, Exemplar, limit=limit, cursor=cursor)
    previews = _previews(db, rows)
    return ExemplarPage(
        items=[exemplar_out(e, previews[e.id]) for e in rows], next_cursor=next_cursor
    )


@router.get("/{exemplar_id}", response_model=ExemplarDetail, responses=problems(404))
def get_exemplar(exemplar_id: IdPath, db: DB, token: StaffToken) -> ExemplarDetail:
    """One exemplar: maps (name -> artifact id), BRDF, quality report, previews."""
    e = db.get(Exemplar, exemplar_id)
    if e is None:
        raise Problem(404, f"no exemplar {exemplar_id}")
    out = exemplar_out(e, _previews(db, [e])[e.id])
    return ExemplarDetail(**out.model_dump(), report=e.report or {})
