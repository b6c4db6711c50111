"""What the DELETE routes share: who may delete (an admin, or the token that made the thing),
the 409 while a job uses it, and removing the objects no row names once the rows are gone
(``services.retention``)."""

from __future__ import annotations

from sqlalchemy.orm import Session

from api.problems import Problem
from services import retention
from services.db.models import ApiToken, Role


def may_delete(token: ApiToken, owner_token_id: str | None, what: str) -> None:
    """403 unless the token is an admin or ``what``'s owner."""
    if token.role != Role.admin and (owner_token_id is None or owner_token_id != token.id):
        raise Problem(403, f"only an admin or the token that made it may delete {what}")


def refuse_in_use(job_ids: list[str], what: str) -> None:
    if job_ids:
        raise Problem(
            409,
            f"{what} is used by {len(job_ids)} queued or running job(s) ({', '.join(job_ids[:5])});"
            " cancel them or wait until they end",
            jobs=job_ids,
        )


def commit_and_remove(db: Session, store, keys: set[str]) -> int:
    """Commit the deleted rows, then remove the objects no row names any more."""
    loose = retention.orphans(db, keys)
    db.commit()
    return retention.remove_objects(store, loose)
