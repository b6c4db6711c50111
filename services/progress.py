"""Progress reporting for long work: one callback type shared by services, tasks, the CLI and
the capture agent.

``progress(fraction in [0, 1], message) -> None``; services accept ``progress=None``. The job
runtime turns it into job-row updates, the CLI into a tqdm bar (``microgeo.progress.cli_bar``).
"""

from __future__ import annotations

from collections.abc import Callable

Progress = Callable[[float, str], None]


def noop(fraction: float, message: str = "") -> None:
    return None


def scaled(progress: Progress | None, start: float, stop: float) -> Progress:
    """A callback mapping [0, 1] onto [start, stop] of ``progress``."""
    if progress is None:
        return noop
    return lambda f, m="": progress(start + (stop - start) * min(max(f, 0.0), 1.0), m)
