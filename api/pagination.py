"""Cursor pagination, newest first: ``?limit=&cursor=`` -> ``{"items": [...], "next_cursor"}``.

The cursor is an opaque URL-safe string holding the (created_at, id) of the last item of the
previous page; rows are ordered by ``created_at DESC, id DESC``, so pages stay stable while
new rows arrive at the front.
"""

from __future__ import annotations

import base64
import json
from datetime import UTC, datetime
from typing import Annotated, Any

from fastapi import Query
from sqlalchemy import Select, and_, or_
from sqlalchemy.orm import Session

from api.problems import Problem

Limit = Annotated[int, Query(ge=1, le=200, description="page size")]
Cursor = Annotated[
    str | None, Query(max_length=200, description="next_cursor of the previous page")
]


def _utc(dt: datetime) -> datetime:
    return dt.replace(tzinfo=UTC) if dt.tzinfo is None else dt.astimezone(UTC)


def encode_cursor(created_at: datetime, row_id: str) -> str:
    raw = json.dumps([_utc(created_at).isoformat(), row_id]).encode()
    return base64.urlsafe_b64encode(raw).decode().rstrip("=")


def decode_cursor(cursor: str) -> tuple[datetime, str]:
    try:
        raw = base64.urlsafe_b64decode(cursor + "=" * (-len(cursor) % 4))
        ts, row_id = json.loads(raw)
        if not isinstance(row_id, str) or not isinstance(ts, str):
            raise ValueError("not a cursor")  # noqa: TRY004 (handled just below)
        if len(row_id) > 64 or "\x00" in row_id:  # PostgreSQL text cannot hold NUL
            raise ValueError("not a cursor")
        return _utc(datetime.fromisoformat(ts)), row_id
    except (ValueError, TypeError, OverflowError, json.JSONDecodeError, UnicodeDecodeError):
        # OverflowError: a time that UTC cannot hold (0001-01-01T00:00:00+14:00).
        raise Problem(
            400, "cursor: not a cursor this API handed out", errors=[{"field": "cursor"}]
        ) from None


def paginate(
    db: Session, stmt: Select, model: Any, *, limit: int, cursor: str | None
) -> tuple[list[Any], str | None]:
    """Run ``stmt`` (a select of ``model``) one page at a time."""
    if cursor:
        ts, row_id = decode_cursor(cursor)
        if db.get_bind().dialect.name == "sqlite":
            ts = ts.replace(tzinfo=None)  # SQLite stores UTC wall time without an offset
        stmt = stmt.where(
            or_(model.created_at < ts, and_(model.created_at == ts, model.id < row_id))
        )
    stmt = stmt.order_by(model.created_at.desc(), model.id.desc()).limit(limit + 1)
    rows = list(db.scalars(stmt))
    next_cursor = None
    if len(rows) > limit:
        rows = rows[:limit]
        next_cursor = encode_cursor(rows[-1].created_at, rows[-1].id)
    return rows, next_cursor
