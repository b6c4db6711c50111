"""Edge steps: the discretisation of the least-squares problem (Simchony et al. 1990).

The unknown z lives on the pixels, the data on the edges between neighbours (Queau et al.
2018, section 3): ``gx[i, j]`` is the height step from pixel (i, j) to (i, j+1), ``gy[i, j]``
from (i, j) to (i+1, j). A step is integrated from the per-pixel steps s of a source with the
fourth-order rule

    g = (-s[j-1] + 13 s[j] + 13 s[j+1] - s[j+2]) / 24

where all four pixels are used, else the trapezoid ``(s[j] + s[j+1]) / 2`` (image or mask
edge; second order only: ~1 % step errors on pores of 2-3 px radius). An edge is used only
when both its pixels are inside the mask (natural boundary).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from services.integrate.sources import _Source


@dataclass
class _Edges:
    gx: np.ndarray  # (h, w - 1) height step to the right
    gy: np.ndarray  # (h - 1, w) height step downwards
    ex: np.ndarray | None  # edge is used (None: all)
    ey: np.ndarray | None
    node: np.ndarray | None  # pixel is used (None: all)


def _steps_along_x(a: np.ndarray, valid: np.ndarray | None):
    """Steps between horizontal neighbours: 4th order inside, trapezoid at the edges."""
    g = a[:, :-1] + a[:, 1:]
    g *= 0.5
    if a.shape[1] >= 4:
        t = a[:, :-3] + a[:, 3:]
        t *= 1.0 / 24.0
        mid = g[:, 1:-1]
        if valid is None:
            mid *= 13.0 / 12.0
            mid -= t
        else:
            use4 = valid[:, :-3] & valid[:, 1:-2] & valid[:, 2:-1] & valid[:, 3:]
            np.copyto(mid, mid * (13.0 / 12.0) - t, where=use4)
    return g, None if valid is None else valid[:, :-1] & valid[:, 1:]


def _steps_along_y(b: np.ndarray, valid: np.ndarray | None):
    """Steps between vertical neighbours (rows), as :func:`_steps_along_x`."""
    g = b[:-1] + b[1:]
    g *= 0.5
    if b.shape[0] >= 4:
        t = b[:-3] + b[3:]
        t *= 1.0 / 24.0
        mid = g[1:-1]
        if valid is None:
            mid *= 13.0 / 12.0
            mid -= t
        else:
            use4 = valid[:-3] & valid[1:-2] & valid[2:-1] & valid[3:]
            np.copyto(mid, mid * (13.0 / 12.0) - t, where=use4)
    return g, None if valid is None else valid[:-1] & valid[1:]


def _edges(src: _Source, y0: int, y1: int, x0: int, x1: int, check: bool = True) -> _Edges:
    """Edge steps of the window rows y0:y1, columns x0:x1 (reads one pixel more each side)."""
    H, W = src.shape
    ry0, ry1, rx0, rx1 = max(0, y0 - 1), min(H, y1 + 1), max(0, x0 - 1), min(W, x1 + 1)
    a, b, used = src.steps(ry0, ry1, rx0, rx1, check)
    oy, ox, h, w = y0 - ry0, x0 - rx0, y1 - y0, x1 - x0
    gx, ex = _steps_along_x(a[oy:oy + h], None if used is None else used[oy:oy + h])
    gy, ey = _steps_along_y(b[:, ox:ox + w], None if used is None else used[:, ox:ox + w])
    gx, gy = gx[:, ox:ox + w - 1], gy[oy:oy + h - 1]
    node = None
    if used is not None:
        ex, ey = ex[:, ox:ox + w - 1], ey[oy:oy + h - 1]
        node = used[oy:oy + h, ox:ox + w]
        if node.all():
            ex = ey = node = None
    return _Edges(gx, gy, ex, ey, node)
