"""The CLI's progress bar, driven by a ``services.progress.Progress`` callback."""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager

from services.progress import Progress


@contextmanager
def cli_bar(desc: str, *, disable: bool = False) -> Iterator[Progress]:
    """A tqdm bar on stderr driven by a ``Progress`` callback."""
    from tqdm import tqdm

    bar = tqdm(total=1000, desc=desc, unit="‰", disable=disable, leave=True,
               bar_format="{desc}: {percentage:3.0f}%|{bar}| {elapsed} {postfix}")

    def update(fraction: float, message: str = "") -> None:
        n = round(min(max(fraction, 0.0), 1.0) * 1000)
        if n > bar.n:
            bar.update(n - bar.n)
        if message:
            bar.set_postfix_str(message[:60], refresh=True)

    try:
        yield update
    finally:
        update(1.0)
        bar.close()
