"""Probe job body: queue health (docs/jobs.md), used by the benchmarks and the tests of the queue
(latency, kill/restart, cancellation). No science."""

from __future__ import annotations

import time

from workers.runtime import JobContext

__all__ = ["probe"]


def probe(ctx: JobContext) -> dict:
    """Sleep ``steps`` times ``step_s``, reporting progress; append to ``marker_file`` when done."""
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
