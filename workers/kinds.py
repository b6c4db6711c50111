"""The job kinds: one table of kind, Celery task name and queue (docs/jobs.md).

Everything that names a kind derives from :data:`KINDS`: :mod:`workers.app` makes the queues
and routes each task to its queue, :mod:`workers.dispatch` creates jobs and sends them to
their task, :mod:`workers.tasks` registers one task per kind. Nothing here imports Celery.
"""

from __future__ import annotations

from dataclasses import dataclass

__all__ = ["KINDS", "KIND_TASK", "QUEUES", "TASK_QUEUE", "JobKind", "job_kind"]


@dataclass(frozen=True)
class JobKind:
    """A kind of job: its name (``jobs.kind``), its queue and what its task does."""

    name: str
    queue: str
    doc: str

    @property
    def task(self) -> str:
        """The Celery task name."""
        return f"microgeo.{self.name}"


KINDS: dict[str, JobKind] = {k.name: k for k in (
    JobKind("measure", "measure", "Measure a committed capture session into an exemplar (issue 3)."),
    JobKind("synthesis", "synthesis", "Plan a face synthesis, run its global stage, and fan out its tiles "
                                      "(issue 4)."),
    JobKind("synthesis_tile", "synthesis", "Synthesize one tile of a face; the last tile to finish queues "
                                           "the stitch."),
    JobKind("synthesis_stitch", "synthesis", "Stitch a face's tiles into the output maps and report."),
    JobKind("exemplar_check", "measure", "Check an exemplar against its photographs (issue 17): its maps "
                                         "rendered under every condition of its session, residual per frame."),
    JobKind("render", "render", "Render previews of an exemplar or a synthesis result (issue 5)."),
    JobKind("scan_import", "measure", "Import a face scan from its mesh and maps (issue 17): tangent-space "
                                      "normals, the displacement integrated or fused, the scan's row."),
    JobKind("probe", "measure", "Queue health probe: its params' ``steps`` pauses of ``step_s``, reporting "
                                "progress.\n\nUsed by the benchmarks and the tests of the queue "
                                "(latency, kill/restart, cancellation)."),
)}

#: The queues, in the order of their first kind: ``measure``, ``synthesis``, ``render``.
QUEUES: tuple[str, ...] = tuple(dict.fromkeys(k.queue for k in KINDS.values()))
KIND_TASK: dict[str, str] = {name: k.task for name, k in KINDS.items()}
TASK_QUEUE: dict[str, str] = {k.task: k.queue for k in KINDS.values()}
# Not a job kind: a plain task (workers.webhooks), one per webhook delivery, on the render queue.
TASK_QUEUE["microgeo.webhook_deliver"] = "render"


def job_kind(name: str) -> JobKind:
    """The kind called ``name``; ValueError naming the known ones otherwise."""
    try:
        return KINDS[name]
    except KeyError:
        raise ValueError(f"unknown job kind {name!r}; known: {sorted(KINDS)}") from None
