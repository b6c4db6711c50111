"""Celery tasks: thin wrappers that take a job id and run ``services`` through the runtime.

Every task is idempotent (results go to temporary paths, then are renamed or stored by
content address; database records are keyed by the job id) and acks late, so a lost worker's
task simply runs again. Transient store or network errors retry with backoff and jitter.
"""

from __future__ import annotations

import time

from services import opencl
from services.errors import TransientError
from services.settings import get_settings
from workers import jobs
from workers.app import app
from workers.runtime import JobContext, run_job

opencl.configure(get_settings().opencl_device)  # the worker's device, from its settings

_COMMON = dict(
    bind=True,
    acks_late=True,
    autoretry_for=(TransientError,),
    retry_backoff=2,
    retry_backoff_max=120,
    retry_jitter=True,
    max_retries=5,
)


@app.task(name="microgeo.probe", **_COMMON)
def probe(self, job_id: str) -> str:
    """Queue health probe: hashes its params' ``steps`` in ``step_s`` pauses, reporting progress.

    Used by the benchmarks and the tests of the queue (latency, kill/restart, cancellation).
    """

    def body(ctx: JobContext) -> dict:
        steps = int(ctx.params.get("steps", 1))
        step_s = float(ctx.params.get("step_s", 0.0))
        t_start = time.time()
        for i in range(steps):
            ctx.progress(i / steps, f"step {i + 1}/{steps}", force=True)
            time.sleep(step_s)
        marker = ctx.params.get("marker_file")
        if marker:  # appends one line per *completed* run: the tests count effects
            with open(marker, "a") as f:
                f.write(f"{ctx.job_id} attempt {ctx.attempt}\n")
        return {"steps": steps, "started_at_unix": t_start, "attempt": ctx.attempt}

    return run_job(job_id, body)


@app.task(name="microgeo.measure", **_COMMON)
def measure(self, job_id: str) -> str:
    """Measure a committed capture session into an exemplar (issue 3)."""
    return run_job(job_id, jobs.measure)


@app.task(name="microgeo.synthesis", **_COMMON)
def synthesis(self, job_id: str) -> str:
    """Plan a face synthesis, run its global stage, and fan out its tiles (issue 4)."""
    return run_job(job_id, jobs.synthesis)


@app.task(name="microgeo.synthesis_tile", **_COMMON)
def synthesis_tile(self, job_id: str) -> str:
    """Synthesize one tile of a face; the last tile to finish queues the stitch."""
    return run_job(job_id, jobs.synthesis_tile)


@app.task(name="microgeo.synthesis_stitch", **_COMMON)
def synthesis_stitch(self, job_id: str) -> str:
    """Stitch a face's tiles into the output maps and report."""
    return run_job(job_id, jobs.synthesis_stitch)


@app.task(name="microgeo.render", **_COMMON)
def render(self, job_id: str) -> str:
    """Render previews of an exemplar or a synthesis result (issue 5)."""
    return run_job(job_id, jobs.render)
