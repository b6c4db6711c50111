"""Following jobs through the API, for the queue benchmarks (``_measure_queue``, ``_face_queue``):
a job polled to its end with its state changes logged, the follow-up job another one queued,
and the spans between the jobs' timestamps."""

from __future__ import annotations

import time
from collections.abc import Callable
from datetime import datetime

from microgeo.client import Client, Json

__all__ = ["follow_up", "span", "stamp", "wait_logged"]


def stamp(value: str | None) -> float | None:
    """A job timestamp (ISO 8601, as the API gives it) in seconds since the epoch."""
    return datetime.fromisoformat(value).timestamp() if value else None


def span(a: float | None, b: float | None) -> float | None:
    """``b - a``, or None where either end is unknown."""
    return None if a is None or b is None else b - a


def wait_logged(api: Client, job_id: str, *, timeout_s: float, label: str, t0: float,
                log: Callable[[str], None], seen: list[str] | None = None) -> Json:
    """Poll a job to its end (``Client.wait``, every second), logging each change of its state
    or message with the seconds since ``t0``; ``seen`` collects each poll's ``worker``."""
    last = None

    def poll(job: Json) -> None:
        nonlocal last
        if seen is not None and job.get("worker"):
            seen.append(job["worker"])
        msg = (job["state"], job.get("message") or "")
        if msg != last:
            log(f"{label} +{time.time() - t0:6.1f} s {job['state']} "
                f"{float(job.get('progress') or 0) * 100:5.1f}% {msg[1]}")
            last = msg

    try:
        return api.wait(job_id, on_poll=poll, poll_s=1.0, timeout_s=timeout_s)
    except TimeoutError as exc:
        raise TimeoutError(f"{label}: {exc}") from None


def follow_up(api: Client, kind: str, param: str, value: str, *, timeout_s: float) -> Json | None:
    """The ``kind`` job whose params name ``param: value`` (the job another job queued at its
    end), waited for up to ``timeout_s``; None if none appears."""
    t = time.time()
    while True:
        for j in api.jobs(kind=kind, limit=50)["items"]:
            if (j.get("params") or {}).get(param) == value:
                return j
        if time.time() - t >= timeout_s:
            return None
        time.sleep(1.0)
