"""``Idempotency-Key`` on the POSTs that make something (``/v1/scans``, ``/v1/synthesis``,
``/v1/renders``), after the IETF draft "The Idempotency-Key HTTP Header Field" and Stripe.

A key is scoped to its token and operation and kept ``IDEMPOTENCY_TTL_S`` (24 h). The request's
content has a fingerprint (the SHA-256 of its validated JSON body, or of a multipart's fields and
files' digests, so that a new multipart boundary is still the same body):

- first use: a row is reserved (``status`` null) and committed before the work; the work writes
  the answer's status and the id of what it made into the row in the same transaction as that
  thing, so a crash leaves either both or a reservation that ``abort`` removes;
- same key, same content, finished: the same answer (status and the same job or scan, as it is
  now), with ``Idempotent-Replayed: true``;
- same key, other content: 409; same key while the first request still runs: 409 with
  ``Retry-After``.

Only successful answers are kept: a refused request (422, ...) changes nothing, so sending it
again gives the same refusal anyway, and a 503 (queue unreachable) may be retried.
"""

from __future__ import annotations

import hashlib
import json
from datetime import UTC, datetime, timedelta
from typing import Annotated, Any

from fastapi import Header
from sqlalchemy import delete, select
from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import Session

from api.problems import Problem
from services.db.models import ApiToken, IdempotencyKey

IDEMPOTENCY_TTL_S = 24 * 3600

IdempotencyKeyHeader = Annotated[
    str | None,
    Header(
        alias="Idempotency-Key",
        min_length=1,
        max_length=255,
        pattern=r"^[\x21-\x7e]+$",
        description="a client-made unique key (a UUID, say): the same key and body within 24 h "
        "answer the first request's result instead of making a second one; the same key with "
        "another body answers 409",
    ),
]


def fingerprint(content: Any) -> str:
    """SHA-256 of ``content`` as canonical JSON (sorted keys, no spaces)."""
    text = json.dumps(content, sort_keys=True, separators=(",", ":"), default=str)
    return hashlib.sha256(text.encode()).hexdigest()


class Idempotency:
    """One request's key: ``begin`` (replay, refuse or reserve), ``finish``, ``abort``."""

    def __init__(
        self, db: Session, token: ApiToken, operation: str, key: str | None, content: Any
    ) -> None:
        self.db, self.token, self.operation, self.key = db, token, operation, key
        self.fingerprint = fingerprint(content) if key else ""
        self.row: IdempotencyKey | None = None

    def _find(self) -> IdempotencyKey | None:
        return self.db.scalar(
            select(IdempotencyKey).where(
                IdempotencyKey.token_id == self.token.id,
                IdempotencyKey.operation == self.operation,
                IdempotencyKey.key == self.key,
            )
        )

    def begin(self) -> tuple[int, str] | None:
        """None to go ahead (the key reserved, or no key given); ``(status, resource id)`` to
        answer again. Raises 409 for another body or a request still in progress."""
        if not self.key:
            return None
        now = datetime.now(UTC)
        for _ in range(2):
            row = self._find()
            if row is not None and _utc(row.expires_at) <= now:
                self.db.delete(row)
                self.db.commit()
                row = None
            if row is not None:
                if row.fingerprint != self.fingerprint:
                    raise Problem(
                        409,
                        f"Idempotency-Key {self.key!r} was already used with another request "
                        f"body for {self.operation}; use a new key for a new request",
                        idempotency_key=self.key,
                    )
                if row.status is None:
                    raise Problem(
                        409,
                        f"a request with Idempotency-Key {self.key!r} is still in progress",
                        headers={"Retry-After": "2"},
                        idempotency_key=self.key,
                    )
                return row.status, row.resource_id or ""
            self.row = IdempotencyKey(
                token_id=self.token.id,
                operation=self.operation,
                key=self.key,
                fingerprint=self.fingerprint,
                expires_at=now + timedelta(seconds=IDEMPOTENCY_TTL_S),
            )
            self.db.add(self.row)
            try:
                self.db.commit()
                return None
            except IntegrityError:  # another request reserved it between our look and insert
                self.db.rollback()
                self.row = None
        raise Problem(409, f"a request with Idempotency-Key {self.key!r} is still in progress",
                      headers={"Retry-After": "2"})

    def finish(self, status: int, resource_id: str) -> None:
        """Record the answer, in the caller's transaction (commit it with what it made)."""
        if self.row is not None:
            self.row.status = status
            self.row.resource_id = resource_id

    def abort(self) -> None:
        """Drop a reservation whose request did not finish (an error): the key is free again."""
        if self.row is None:
            return
        self.db.rollback()
        self.db.execute(
            delete(IdempotencyKey).where(
                IdempotencyKey.id == self.row.id, IdempotencyKey.status.is_(None)
            )
        )
        self.db.commit()
        self.row = None


def sweep_idempotency_keys(db: Session) -> int:
    """Delete the keys past their 24 h; returns how many."""
    n = db.execute(
        delete(IdempotencyKey).where(IdempotencyKey.expires_at <= datetime.now(UTC))
    ).rowcount
    db.commit()
    return int(n or 0)


def _utc(dt: datetime) -> datetime:
    return dt.replace(tzinfo=UTC) if dt.tzinfo is None else dt
