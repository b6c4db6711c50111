"""The Celery application (SPEC section 7).

Queues per kind of work (``measure``, ``synthesis``, ``render``); late acks with prefetch 1 so a
worker that dies mid-task gives its message back; a visibility timeout above the longest task;
hard and soft time limits. The queues and each task's queue come from the one table of job
kinds (:mod:`workers.kinds`). Results live in the database (the ``jobs`` table), not in Celery's
result backend. The embedded default broker is kombu's filesystem transport (no server); set
``MICROGEO_BROKER_URL=redis://...`` for many machines.
"""

from __future__ import annotations

from celery import Celery
from kombu import Exchange, Queue

from services.settings import Settings, get_settings
from workers.kinds import QUEUES, TASK_QUEUE

__all__ = ["QUEUES", "app", "broker_options", "ensure_queue_dirs", "get_app", "make_app"]


def ensure_queue_dirs(settings: Settings) -> None:
    """Make the filesystem broker's folders (before the first send or the worker's start)."""
    if settings.broker_url.startswith("filesystem"):
        for name in ("messages", "processed", "control"):
            (settings.queue_dir / name).mkdir(parents=True, exist_ok=True)


def broker_options(settings: Settings) -> dict:
    if settings.broker_url.startswith("filesystem"):
        folder = settings.queue_dir / "messages"
        processed = settings.queue_dir / "processed"
        return {
            "data_folder_in": str(folder),
            "data_folder_out": str(folder),
            "processed_folder": str(processed),
            # the exchange-to-queue tables; kombu's default is ``control`` in the working directory
            "control_folder": str(settings.queue_dir / "control"),
            "store_processed": False,
        }
    return {"visibility_timeout": settings.visibility_timeout_s}


def make_app(settings: Settings | None = None) -> Celery:
    settings = settings or get_settings()
    app = Celery("microgeo", broker=settings.broker_url, include=["workers.tasks"])
    filesystem = settings.broker_url.startswith("filesystem")
    app.conf.update(
        broker_transport_options=broker_options(settings),
        broker_connection_retry_on_startup=True,
        # One direct exchange per queue, bound by the queue's own name. A bare ``Queue(q)`` takes
        # Celery's default exchange and routing key (the default queue's name) for every queue,
        # so each message went to all three queues: a measure-only machine ran synthesis jobs.
        task_queues=[Queue(q, Exchange(f"microgeo.{q}", type="direct"), routing_key=q) for q in QUEUES],
        task_default_queue="measure",
        task_routes={name: {"queue": q} for name, q in TASK_QUEUE.items()},
        task_acks_late=True,
        task_reject_on_worker_lost=True,
        worker_prefetch_multiplier=1,
        task_ignore_result=True,
        task_time_limit=settings.task_time_limit_s,
        task_soft_time_limit=settings.task_time_limit_s - 60,
        task_serializer="json",
        accept_content=["json"],
        worker_hijack_root_logger=False,
        # The filesystem transport has no fan-out exchange: remote control and events need one.
        worker_enable_remote_control=not filesystem,
        worker_send_task_events=False,
        broker_pool_limit=10,
    )
    return app


app = make_app()

_producers: dict[tuple[str, str], Celery] = {}


def get_app() -> Celery:
    """A Celery app for the current settings (the process-wide one, or one per workspace).

    Producers (the API, the CLI, tests) may switch workspace after import; the app built at
    import time keeps serving worker processes, which are started with their settings set.
    """
    settings = get_settings()
    ensure_queue_dirs(settings)
    if settings.broker_url == app.conf.broker_url and broker_options(settings) == app.conf.broker_transport_options:
        return app
    key = (settings.broker_url, str(settings.queue_dir))
    if key not in _producers:
        _producers[key] = make_app(settings)
    return _producers[key]
