"""The level plan of the synthesis pyramid (SPEC section 6).

Every level of the pyramid works at one physical pitch: level ``l`` (0 = coarsest, ``L - 1`` =
the output) has pitch ``p_out * 2 ** (L - 1 - l)`` micrometres per pixel. Exemplars (about
7 um/px) and the scan (about 60 um/px) are resampled to each level's pitch, so a pore keeps
its size in micrometres at every level.

Resampling in global pixel coordinates lives in ``services.resampling`` and the ISO band
filter in ``services.bands``; their names stay importable from here for older callers.
``single_blas`` / ``with_single_blas`` keep BLAS on one thread while a level is prepared or
solved.
"""

from __future__ import annotations

import contextlib
import functools
import math
from dataclasses import dataclass

try:
    from threadpoolctl import threadpool_limits
except ImportError:  # pragma: no cover
    threadpool_limits = None

from services.bands import (  # noqa: F401  (re-exported for older callers)
    ISO_SIGMA_PER_CUTOFF,
    gaussian_lowpass,
    gaussian_mix,
    highpass,
    sigma_for_cutoff,
)
from services.resampling import resample, resample_weights, source_span  # noqa: F401

__all__ = ["LevelPlan", "plan_levels", "single_blas", "with_single_blas"]


def single_blas():
    """Limit BLAS to one thread in a block: the matrices here are small, and a threaded BLAS
    spinning beside the OpenCL runtime (or other jobs) on a shared machine runs many times
    slower. A no-op without threadpoolctl."""
    if threadpool_limits is None:  # pragma: no cover
        return contextlib.nullcontext()
    return threadpool_limits(limits=1, user_api="blas")


def with_single_blas(fn):
    """Decorator: run ``fn`` inside ``single_blas()``."""

    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        with single_blas():
            return fn(*args, **kwargs)

    return wrapper


@dataclass(frozen=True)
class LevelPlan:
    """Pitches and windows of the synthesis pyramid, coarsest level first."""

    pitches_um: tuple[float, ...]
    windows: tuple[int, ...]
    dims: tuple[int, ...]
    passes: tuple[int, ...]

    @property
    def n_levels(self) -> int:
        return len(self.pitches_um)


def plan_levels(
    out_pitch_um: float,
    *,
    cutoff_um: float,
    levels: int | None = None,
    window_coarsest: int = 5,
    window_finest: int = 13,
    pca_dims: int | None = None,
    passes: tuple[int, int, int] = (6, 3, 2),
) -> LevelPlan:
    """The level plan: ``levels`` pitches doubling from the output pitch up, windows from
    ``window_coarsest`` to ``window_finest`` (odd), PCA dims ``n`` for an ``n x n`` window.

    By default the coarsest pitch is about a quarter of the high-pass cut-off, so the coarsest
    5x5 window spans the longest wavelength that is synthesized. ``passes`` = (coarsest,
    middle, finest) correction passes.
    """
    if not out_pitch_um > 0:
        raise ValueError(f"out_pitch_um must be positive, got {out_pitch_um}")
    if (
        window_coarsest % 2 == 0
        or window_finest % 2 == 0
        or window_coarsest < 3
        or window_finest < window_coarsest
    ):
        raise ValueError(
            f"windows must be odd, >= 3 and growing, got {window_coarsest}, {window_finest}"
        )
    if levels is None:
        levels = 1 + round(math.log2(max(cutoff_um / (4.0 * out_pitch_um), 1.0)))
        levels = min(max(levels, 2), 7)
    if levels < 1:
        raise ValueError(f"levels must be >= 1, got {levels}")
    pitches = tuple(out_pitch_um * 2.0 ** (levels - 1 - l) for l in range(levels))
    if levels == 1:
        windows = (window_finest,)
    else:
        half_steps = (window_finest - window_coarsest) // 2
        windows = tuple(
            window_coarsest + 2 * round(half_steps * l / (levels - 1)) for l in range(levels)
        )
    dims = tuple(min(pca_dims, w * w) if pca_dims else w for w in windows)
    pc, pm, pf = passes
    pas = tuple(pc if l == 0 else (pf if l == levels - 1 else pm) for l in range(levels))
    return LevelPlan(pitches, windows, dims, pas)
