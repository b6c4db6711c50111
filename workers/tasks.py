"""Celery tasks: thin wrappers that take a job id and run a job body through the runtime.

One task per job kind of :data:`workers.kinds.KINDS` (its name, its queue and its docstring come
from there); each body is imported from its own module. Every task is idempotent (results go
to temporary paths, then are renamed or stored by content address; database records are keyed
by the job id) and acks late, so a lost worker's task simply runs again. Transient store or
network errors retry with backoff and jitter.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

from services import opencl
from services.errors import TransientError
from services.settings import get_settings
from workers import webhooks
from workers.app import app
from workers.jobs_check import exemplar_check
from workers.jobs_measure import measure
from workers.jobs_probe import probe
from workers.jobs_render import render
from workers.jobs_scan import scan_import
from workers.jobs_synthesis import synthesis, synthesis_stitch, synthesis_tile
from workers.kinds import KINDS, JobKind
from workers.runtime import JobContext, run_job

__all__ = ["BODIES", "TASKS", "webhook_deliver"]

opencl.configure(get_settings().opencl_device)  # the worker's device, from its settings

_COMMON = {
    "bind": True,
    "acks_late": True,
    "autoretry_for": (TransientError,),
    "retry_backoff": 2,
    "retry_backoff_max": 120,
    "retry_jitter": True,
    "max_retries": 5,
}

#: The body of each job kind: ``body(ctx) -> result dict``.
BODIES: dict[str, Callable[[JobContext], dict[str, Any]]] = {
    "measure": measure,
    "synthesis": synthesis,
    "synthesis_tile": synthesis_tile,
    "synthesis_stitch": synthesis_stitch,
    "exemplar_check": exemplar_check,
    "render": render,
    "scan_import": scan_import,
    "probe": probe,
}
if set(BODIES) != set(KINDS):  # pragma: no cover - a kind added to one table only
    raise RuntimeError(f"job kinds without a body or bodies without a kind: {sorted(set(BODIES) ^ set(KINDS))}")


def _register(kind: JobKind):
    body = BODIES[kind.name]

    def task(self, job_id: str) -> str:
        return run_job(job_id, body, can_retry=(self.request.retries or 0) < (self.max_retries or 0))

    task.__name__ = task.__qualname__ = kind.name
    task.__doc__ = kind.doc
    return app.task(name=kind.task, **_COMMON)(task)


#: The registered Celery tasks by kind.
TASKS = {name: _register(kind) for name, kind in KINDS.items()}


@app.task(name=webhooks.DELIVER_TASK, bind=True, acks_late=True, max_retries=None)
def webhook_deliver(self, webhook_id: str, event: str, body: str, job_id: str | None = None) -> str:
    """Deliver one job event to one webhook (:func:`workers.webhooks.deliver`); a failed
    attempt is retried ``webhook_max_retries`` times with exponential backoff."""
    settings = get_settings()
    retries = self.request.retries or 0
    try:
        return webhooks.deliver(webhook_id, event, body, settings, job_id=job_id,
                                final=retries >= settings.webhook_max_retries)
    except webhooks.RetryDelivery as exc:
        raise self.retry(exc=exc, countdown=webhooks.backoff_s(retries, settings), max_retries=None) from None
