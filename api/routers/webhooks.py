"""Webhooks (admin, and pipeline tokens for their own): URLs called when a root job ends, a
session is measured or an exemplar made (child jobs' events only with ``include_children``). Delivery is the workers' (signed with the
webhook's secret, HMAC-SHA256 over ``timestamp.body``); here they are created, listed and
deleted. A URL is refused (422 naming the reason) when it carries credentials or its host is,
or resolves to, a loopback, private, link-local, multicast, reserved or unspecified address,
unless the ``webhook_allow_hosts`` setting names it (:func:`services.webhook_targets.check_url`; the
workers check again at each delivery)."""

from __future__ import annotations

import secrets
from typing import Annotated

from fastapi import APIRouter, Depends, Response
from sqlalchemy import select

from api.deps import DB, IdPath, SettingsDep, require_roles
from api.pagination import Cursor, Limit, paginate
from api.problems import Problem, problems
from api.routing import StrictJsonRoute
from api.schemas import WebhookCreate, WebhookCreated, WebhookOut, WebhookPage
from services.db.models import ApiToken, Role, Webhook
from services.webhook_targets import RefusedTarget, check_url

router = APIRouter(prefix="/webhooks", tags=["webhooks"], route_class=StrictJsonRoute)

#: An admin manages every webhook; a pipeline token registers, sees and deletes its own.
HookToken = Annotated[ApiToken, Depends(require_roles(Role.pipeline, Role.admin))]


def _own(db, webhook_id: str, token: ApiToken) -> Webhook:
    hook = db.get(Webhook, webhook_id)
    if hook is None or (token.role != Role.admin and hook.owner_token_id != token.id):
        raise Problem(404, f"no webhook {webhook_id}")
    return hook


@router.post("", status_code=201, response_model=WebhookCreated, responses=problems(422))
def create_webhook(
    body: WebhookCreate, db: DB, token: HookToken, response: Response, settings: SettingsDep
) -> WebhookCreated:
    """Register a URL for job events; the answer holds the signing secret (shown once).

    Refused (422) when the URL carries credentials or its host is or resolves to a
    non-public address (unless the ``webhook_allow_hosts`` setting names it)."""
    try:
        check_url(body.url, settings, require_resolution=False)
    except RefusedTarget as exc:
        raise Problem(422, f"url {exc}", errors=[{"field": "url", "message": str(exc)}]) from None
    secret = body.secret or secrets.token_urlsafe(32)
    hook = Webhook(
        url=body.url,
        events=sorted(set(body.events)),
        include_children=body.include_children,
        secret=secret,
        active=True,
        owner_token_id=token.id,
    )
    db.add(hook)
    db.commit()
    response.headers["Location"] = f"/v1/webhooks/{hook.id}"
    return WebhookCreated.model_validate(
        {**WebhookOut.model_validate(hook).model_dump(), "secret": secret}
    )


@router.get("", response_model=WebhookPage, responses=problems(400))
def list_webhooks(
    db: DB, token: HookToken, limit: Limit = 50, cursor: Cursor = None
) -> WebhookPage:
    """Webhooks, newest first (a pipeline token's own)."""
    stmt = select(Webhook)
    if token.role != Role.admin:
        stmt = stmt.where(Webhook.owner_token_id == token.id)
    rows, next_cursor = paginate(db, stmt, Webhook, limit=limit, cursor=cursor)
    return WebhookPage(items=[WebhookOut.model_validate(r) for r in rows], next_cursor=next_cursor)


@router.get("/{webhook_id}", response_model=WebhookOut, responses=problems(404))
def get_webhook(webhook_id: IdPath, db: DB, token: HookToken) -> WebhookOut:
    hook = _own(db, webhook_id, token)
    return WebhookOut.model_validate(hook)


@router.delete("/{webhook_id}", status_code=204, response_class=Response, responses=problems(404))
def delete_webhook(webhook_id: IdPath, db: DB, token: HookToken) -> Response:
    hook = _own(db, webhook_id, token)
    db.delete(hook)
    db.commit()
    return Response(status_code=204)
