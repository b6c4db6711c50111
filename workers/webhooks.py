"""Webhook delivery when a job ends (``job.succeeded``, ``job.failed``, ``job.cancelled``).

The body is the job's JSON summary, signed with HMAC-SHA256 of the webhook's secret in
``X-Microgeo-Signature: sha256=<hex>``. Delivery is best effort with a short timeout and three
tries; the outcome is kept in ``Webhook.last_status`` and the job's log.
"""

from __future__ import annotations

import hashlib
import hmac
import json
import time

import httpx

from services.db.models import Job, Webhook
from services.db.session import session_scope
from services.settings import Settings


def job_summary(job: Job) -> dict:
    return {
        "id": job.id,
        "kind": job.kind,
        "state": job.state.value,
        "progress": job.progress,
        "message": job.message,
        "error": job.error,
        "subject_id": job.subject_id,
        "session_id": job.session_id,
        "parent_id": job.parent_id,
        "result": job.result,
        "finished_at": job.finished_at.isoformat() if job.finished_at else None,
    }


def sign(secret: str, body: bytes) -> str:
    return "sha256=" + hmac.new(secret.encode(), body, hashlib.sha256).hexdigest()


def job_finished(job_id: str, settings: Settings) -> None:
    with session_scope(settings.database_url) as db:
        job = db.get(Job, job_id)
        if job is None or not job.state.finished:
            return
        event = f"job.{job.state.value}"
        payload = {"event": event, "job": job_summary(job)}
        hooks = [(h.id, h.url, h.secret) for h in db.query(Webhook).filter(Webhook.active.is_(True)).all()
                 if not h.events or event in h.events or "job.*" in h.events]
    if not hooks:
        return
    body = json.dumps(payload, default=str).encode()
    outcomes = {}
    for hid, url, secret in hooks:
        status = "not delivered"
        for attempt in range(3):
            try:
                r = httpx.post(url, content=body, timeout=settings.webhook_timeout_s,
                               headers={"Content-Type": "application/json", "X-Microgeo-Event": event,
                                        "X-Microgeo-Signature": sign(secret, body)})
                status = f"{r.status_code} at {time.strftime('%Y-%m-%dT%H:%M:%SZ', time.gmtime())}"
                if r.status_code < 500:
                    break
            except httpx.HTTPError as exc:
                status = f"error {type(exc).__name__}"
            time.sleep(0.2 * (2**attempt))
        outcomes[hid] = status
    with session_scope(settings.database_url) as db:
        for hid, status in outcomes.items():
            hook = db.get(Webhook, hid)
            if hook is not None:
                hook.last_status = status
        job = db.get(Job, job_id)
        if job is not None:
            job.log = (job.log or "") + "".join(f"webhook {hid}: {s}\n" for hid, s in outcomes.items())
