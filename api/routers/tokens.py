"""API tokens (admin): create (the secret is shown once), list, get, revoke; and ``/me``."""

from __future__ import annotations

from fastapi import APIRouter, Response
from sqlalchemy import select

from api.deps import DB, AdminToken, AnyToken, IdPath
from api.pagination import Cursor, Limit, paginate
from api.problems import Problem, problems
from api.routing import StrictJsonRoute
from api.schemas import TokenCreate, TokenCreated, TokenOut, TokenPage
from services.db.models import ApiToken, Role
from services.tokens import create_token, revoke

router = APIRouter(tags=["tokens"], route_class=StrictJsonRoute)


@router.get("/me", response_model=TokenOut)
def get_me(token: AnyToken) -> TokenOut:
    """The token making the request: its id, name and role."""
    return TokenOut.model_validate(token)


@router.post("/tokens", status_code=201, response_model=TokenCreated)
def create_api_token(
    body: TokenCreate, db: DB, admin: AdminToken, response: Response
) -> TokenCreated:
    """Make a token; the answer holds the secret, which is not stored and not shown again."""
    plain, row = create_token(db, role=body.role, name=body.name)
    db.commit()
    response.headers["Location"] = f"/v1/tokens/{row.id}"
    return TokenCreated.model_validate(
        {**TokenOut.model_validate(row).model_dump(), "token": plain}
    )


@router.get("/tokens", response_model=TokenPage, responses=problems(400))
def list_api_tokens(
    db: DB,
    admin: AdminToken,
    role: Role | None = None,
    active: bool | None = None,
    limit: Limit = 50,
    cursor: Cursor = None,
) -> TokenPage:
    """Tokens, newest first (never their secrets)."""
    stmt = select(ApiToken)
    if role:
        stmt = stmt.where(ApiToken.role == role)
    if active is True:
        stmt = stmt.where(ApiToken.revoked_at.is_(None))
    elif active is False:
        stmt = stmt.where(ApiToken.revoked_at.is_not(None))
    rows, next_cursor = paginate(db, stmt, ApiToken, limit=limit, cursor=cursor)
    return TokenPage(items=[TokenOut.model_validate(r) for r in rows], next_cursor=next_cursor)


@router.get("/tokens/{token_id}", response_model=TokenOut, responses=problems(404))
def get_api_token(token_id: IdPath, db: DB, admin: AdminToken) -> TokenOut:
    row = db.get(ApiToken, token_id)
    if row is None:
        raise Problem(404, f"no token {token_id}")
    return TokenOut.model_validate(row)


@router.delete(
    "/tokens/{token_id}", status_code=204, response_class=Response, responses=problems(404)
)
def revoke_api_token(token_id: IdPath, db: DB, admin: AdminToken) -> Response:
    """Revoke a token: it is refused from now on. Revoking twice is a no-op."""
    if revoke(db, token_id) is None:
        raise Problem(404, f"no token {token_id}")
    db.commit()
    return Response(status_code=204)
