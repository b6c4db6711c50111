"""Webhooks: the target policy, signing, and delivery when a job ends (``job.succeeded``,
``job.failed``, ``job.cancelled``; for a measurement also ``session.measured`` and
``exemplar.created``). Child jobs' ends (a synthesis' tiles and stitch) reach only webhooks
registered with ``include_children``.

A job's end only *enqueues* one Celery task ``microgeo.webhook_deliver`` per webhook
(:func:`job_finished`); the task (:mod:`workers.tasks`) calls :func:`deliver`, which

- resolves the URL's host again and refuses it (no retry) when any address is loopback,
  private, link-local, multicast, reserved or unspecified (IPv4, IPv6, IPv4-mapped IPv6, and
  the decimal/octal/hex forms of IPv4 such as ``http://2852039166/``), or when the URL carries
  credentials, unless ``Settings.webhook_allow_hosts`` names the host or a network holding
  the address;
- connects to the very address it checked (the URL's host replaced by the IP, ``Host`` set
  and TLS SNI/certificate checked against the original name), never follows redirects;
- signs ``f"{timestamp}.{body}"`` with HMAC-SHA256 of the webhook's secret:
  ``X-Microgeo-Timestamp: <unix seconds>`` and ``X-Microgeo-Signature: t=<ts>,v1=<hex>``
  (Stripe's scheme), so that receivers can reject stale or replayed deliveries;
- any answer but 2xx or a network error is retried by the task with exponential backoff;
  ``Webhook.last_status`` is only ``delivered`` or ``failed`` (never what answered).

The target policy and the signing are :mod:`services.webhook_targets` (``POST /v1/webhooks``
applies the same :func:`check_url` at registration).
"""

from __future__ import annotations

import json
import logging
from collections.abc import Callable

import httpx

from services.db.models import Job, Webhook
from services.db.session import session_scope
from services.settings import Settings
from services.webhook_targets import (  # noqa: F401 - re-exported for the workers and tests
    RefusedTarget,
    check_url,
    is_ip_literal,
    sign_headers,
    signature,
    verify,
)

log = logging.getLogger("microgeo.webhooks")

DELIVER_TASK = "microgeo.webhook_deliver"
DELIVER_QUEUE = "render"


class RetryDelivery(Exception):
    """This attempt failed in a way worth retrying (network error, non-2xx answer)."""

# --- delivery ------------------------------------------------------------------------------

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


def _send(webhook_id: str, event: str, body: str, job_id: str) -> None:
    from workers.app import get_app

    get_app().send_task(DELIVER_TASK, args=[webhook_id, event, body, job_id], queue=DELIVER_QUEUE)


#: How a delivery is queued: ``send(webhook_id, event, body, job_id)``; tests replace it.
send: Callable[[str, str, str, str], None] = _send


def job_events(job: Job) -> list[tuple[str, dict]]:
    """The events a finished job makes: ``job.<state>``, and for a measurement that succeeded
    ``session.measured`` and ``exemplar.created``; each with its payload."""
    summary = job_summary(job)
    event = f"job.{job.state.value}"
    out = [(event, {"event": event, "job": summary})]
    if job.kind == "measure" and job.state.value == "succeeded":
        if job.session_id:
            out.append(("session.measured", {"event": "session.measured", "job": summary,
                                             "session": {"id": job.session_id}}))
        ex_id = (job.result or {}).get("exemplar_id")
        if ex_id:
            out.append(("exemplar.created", {"event": "exemplar.created", "job": summary,
                                             "exemplar": {"id": ex_id}}))
    return out


def _wants(hook: Webhook, event: str, job: Job) -> bool:
    if job.parent_id is not None and not hook.include_children:
        return False  # a synthesis' ~100 tiles and its stitch: the root's end is the event
    if not hook.events:  # registered before events were chosen: every job event
        return event.startswith("job.")
    return event in hook.events or (event.startswith("job.") and "job.*" in hook.events)


def job_finished(job_id: str, settings: Settings) -> None:
    """Queue one delivery task per active webhook and event it wants (no HTTP here).

    Child jobs (``parent_id`` set: tiles, the stitch) reach only the webhooks registered with
    ``include_children``; the root job's end is the event a pipeline waits for."""
    with session_scope(settings.database_url) as db:
        job = db.get(Job, job_id)
        if job is None or not job.state.finished:
            return
        hooks = db.query(Webhook).filter(Webhook.active.is_(True)).all()
        sends = [(h.id, event, json.dumps(payload, default=str))
                 for event, payload in job_events(job) for h in hooks if _wants(h, event, job)]
    for hid, event, body in sends:
        try:
            send(hid, event, body, job_id)
        except Exception:  # the broker being down must not fail the job's end
            log.exception("webhook %s: could not queue the delivery of %s for job %s", hid, event, job_id)


def _record(settings: Settings, webhook_id: str, job_id: str | None, status: str) -> None:
    with session_scope(settings.database_url) as db:
        hook = db.get(Webhook, webhook_id)
        if hook is not None:
            hook.last_status = status
        job = db.get(Job, job_id) if job_id else None
        if job is not None:
            job.log = (job.log or "") + f"webhook {webhook_id}: {status}\n"


def backoff_s(retries: int, settings: Settings) -> float:
    """The wait before retry number ``retries + 1``: base * 2**retries, capped."""
    return min(settings.webhook_backoff_s * (2 ** retries), settings.webhook_backoff_max_s)


def deliver(webhook_id: str, event: str, body: str, settings: Settings, *, job_id: str | None = None,
            final: bool = True) -> str:
    """One delivery attempt; the outcome (``delivered``/``failed``/``gone``).

    Raises :class:`RetryDelivery` when the attempt failed and ``final`` is false (the task
    retries later); a refused target is final at once.
    """
    with session_scope(settings.database_url) as db:
        hook = db.get(Webhook, webhook_id)
        if hook is None or not hook.active:
            return "gone"
        url, secret = hook.url, hook.secret
    try:
        target = check_url(url, settings, require_resolution=True)
    except RefusedTarget as exc:
        log.warning("webhook %s: target refused: %s", webhook_id, exc)
        _record(settings, webhook_id, job_id, "failed")
        return "failed"
    data = body.encode()
    headers = {"Content-Type": "application/json", "X-Microgeo-Event": event,
               "Host": target.host_header(), **sign_headers(secret, data)}
    extensions = {"sni_hostname": target.host} if target.scheme == "https" and not is_ip_literal(target.host) else {}
    try:
        with httpx.Client(timeout=settings.webhook_timeout_s, follow_redirects=False, trust_env=False) as client:
            r = client.post(target.pinned_url(), content=data, headers=headers, extensions=extensions)
        ok = 200 <= r.status_code < 300
        why = f"answered {r.status_code}"
    except httpx.HTTPError as exc:
        ok, why = False, type(exc).__name__
    if ok:
        _record(settings, webhook_id, job_id, "delivered")
        return "delivered"
    log.info("webhook %s: attempt failed (%s)%s", webhook_id, why, "" if final else "; will retry")
    if not final:
        raise RetryDelivery(why)
    _record(settings, webhook_id, job_id, "failed")
    return "failed"
