"""Webhooks (admin): URLs called when a job ends. Delivery is the workers' (signed with the
webhook's secret, HMAC-SHA256 over ``timestamp.body``); here they are created, listed and
deleted. A URL is refused (422 naming the reason) when it carries credentials or its host is,
or resolves to, a loopback, private, link-local, multicast, reserved or unspecified address,
unless the ``webhook_allow_hosts`` setting names it (:func:`services.webhook_targets.check_url`; the
workers check again at each delivery)."""

from __future__ import annotations

import secrets

from fastapi import APIRouter, Response
from sqlalchemy import select

from api.deps import DB, AdminToken, IdPath, SettingsDep
from api.pagination import Cursor, Limit, paginate
from api.problems import Problem, problems
from api.routing import StrictJsonRoute
from api.schemas import WebhookCreate, WebhookCreated, WebhookOut, WebhookPage
from services.db.models import Webhook
from services.webhook_targets import RefusedTarget, check_url

router = APIRouter(prefix="/webhooks", tags=["webhooks"], route_class=StrictJsonRoute)


@router.post("", status_code=201, response_model=WebhookCreated, responses=problems(422))
def create_webhook(
    body: WebhookCreate, db: DB, admin: AdminToken, response: Response, settings: SettingsDep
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
        secret=secret,
        active=True,
        owner_token_id=admin.id,
    )
    db.add(hook)
    db.commit()
    response.headers["Location"] = f"/v1/webhooks/{hook.id}"
    return WebhookCreated.model_validate(
        {**WebhookOut.model_validate(hook).model_dump(), "secret": secret}
    )


@router.get("", response_model=WebhookPage, responses=problems(400))
def list_webhooks(
    db: DB, admin: AdminToken, limit: Limit = 50, cursor: Cursor = None
) -> WebhookPage:
    rows, next_cursor = paginate(db, select(Webhook), Webhook, limit=limit, cursor=cursor)
    return WebhookPage(items=[WebhookOut.model_validate(r) for r in rows], next_cursor=next_cursor)


@router.get("/{webhook_id}", response_model=WebhookOut, responses=problems(404))
def get_webhook(webhook_id: IdPath, db: DB, admin: AdminToken) -> WebhookOut:
    hook = db.get(Webhook, webhook_id)
    if hook is None:
        raise Problem(404, f"no webhook {webhook_id}")
    return WebhookOut.model_validate(hook)


@router.delete("/{webhook_id}", status_code=204, response_class=Response, responses=problems(404))
def delete_webhook(webhook_id: IdPath, db: DB, admin: AdminToken) -> Response:
    hook = db.get(Webhook, webhook_id)
    if hook is None:
        raise Problem(404, f"no webhook {webhook_id}")
    db.delete(hook)
    db.commit()
    return Response(status_code=204)
