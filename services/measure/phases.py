"""One progress manager over a measurement's named phases, and their timings.

A measurement runs as a list of :class:`Phase` (name, share of the progress bar, message, the
function that does it), in the manner of a task run as a list of named steps: the manager
reports each phase's start with its message, hands the phase a progress callback mapped onto
the phase's share, and accumulates the seconds of named stages (``report.json``'s
``timings``; a stage may recur, e.g. ``calibration`` in every BRDF round).
"""

from __future__ import annotations

import contextlib
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from typing import Any

from services.progress import Progress, noop, scaled

__all__ = ["Phase", "PhaseProgress"]


@dataclass(frozen=True)
class Phase:
    """A named step: ``run(state, progress)`` over the share ``[start, stop]`` of the bar."""

    name: str
    start: float
    stop: float
    message: str | None
    run: Callable[[Any, Progress], None]
    #: whether the phase applies to a plan (motion compensation may be off)
    applies: Callable[[Any], bool] = lambda plan: True


class PhaseProgress:
    """Progress (``progress(fraction, message)``) and stage timings of one run."""

    def __init__(self, progress: Progress | None = None) -> None:
        self.report: Progress = progress or noop
        self.stages: dict[str, float] = {}
        self._t0 = time.perf_counter()

    @contextlib.contextmanager
    def timer(self, name: str) -> Iterator[None]:
        """Add the block's seconds to stage ``name`` (rounded to ms, as ``report.json`` keeps them)."""
        t0 = time.perf_counter()
        try:
            yield
        finally:
            self.stages[name] = round(self.stages.get(name, 0.0) + time.perf_counter() - t0, 3)

    def run(self, phases: tuple[Phase, ...], state: Any, plan: Any) -> None:
        """Run the phases that apply to ``plan`` in order, each with its share of the bar."""
        for phase in phases:
            if not phase.applies(plan):
                continue
            if phase.message is not None:
                self.report(phase.start, phase.message)
            phase.run(state, scaled(self.report, phase.start, phase.stop))

    def timings(self) -> dict[str, float]:
        """The stages' seconds and the run's ``total``."""
        return {**self.stages, "total": round(time.perf_counter() - self._t0, 3)}
