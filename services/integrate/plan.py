"""How a map is split for the two-level solve: block size, overlap, window grid.

Maps up to ``tile`` on a side are solved in one piece (``s = 1``). Larger ones: the block size
s is the smallest power of two with ``max(H, W) / s <= tile`` (the coarse grid is at most
``tile`` on a side); the overlap half-width is ``margin = max(2 s, tile / 32)`` rounded up to
a multiple of s (64 px at 16K, tile 2048); window cores of about ``tile - 2 margin`` are cut
on multiples of s.
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass

from services.integrate.checks import _check_tile


@dataclass
class _Plan:
    s: int  # coarse block size (1: one direct solve)
    margin: int  # overlap half-width of the windows
    ycuts: list[int]  # core boundaries along rows
    xcuts: list[int]


def _cuts(n: int, core: int, align: int) -> list[int]:
    k = max(1, math.ceil(n / core))
    cuts = [0] + [round(i * n / k / align) * align for i in range(1, k)] + [n]
    return sorted(set(cuts))


def plan(shape: tuple[int, int], tile: int = 2048) -> dict:
    """How a map of ``shape`` is split: coarse block size, overlap and window grid.

    Returns
    -------
    dict with ``block`` (s), ``coarse_shape``, ``margin``, ``windows`` (count) and
    ``window_max`` (largest window side): the memory of the solve scales with
    ``window_max ** 2`` and ``coarse_shape``, not with the map.
    """
    p = _plan(tuple(shape), _check_tile(tile))
    H, W = shape
    nwin = (len(p.ycuts) - 1) * (len(p.xcuts) - 1) if p.s > 1 else 1
    wmax = max(max(b - a for a, b in itertools.pairwise(c)) for c in (p.ycuts, p.xcuts)) + 2 * p.margin
    return {"block": p.s, "coarse_shape": (math.ceil(H / p.s), math.ceil(W / p.s)), "margin": p.margin,
            "windows": nwin, "window_max": min(wmax, max(H, W)) if p.s > 1 else max(H, W)}


def _plan(shape: tuple[int, int], tile: int) -> _Plan:
    H, W = shape
    n = max(H, W)
    if n <= tile:
        return _Plan(1, 0, [0, H], [0, W])
    s = 1 << math.ceil(math.log2(n / tile))
    margin = max(2 * s, tile // 32)
    margin = -(-margin // s) * s
    core = max(tile - 2 * margin, 4 * margin + 2 * s)  # cores >= 2 margins after rounding
    return _Plan(s, margin, _cuts(H, core, s), _cuts(W, core, s))
