"""The schedule of one integration: a direct solve, or coarse level then windows, row by row.

``_run(src, sink, tile, progress)`` integrates a source and hands finished float32 rows, top
to bottom, to ``sink(y0, rows)``: the array entry points copy them into the output,
``integrate_file`` writes them to EXR as they come. Maps up to ``tile`` on a side: one direct
float64 solve. Larger: the float64 coarse level (:mod:`.coarse`), then one row of windows at
a time (:mod:`.windows`) blended into a band of rows; rows no later window touches go to the
sink. Memory: the coarse grid, the windows in flight and one band
(``(tile + 2 margin) x W`` float64), not the map.

Output: height minus its mean over the domain (orthographic), or ``exp(log depth - mean)``
(perspective: geometric mean 1); 0 outside the mask.
"""

from __future__ import annotations

from concurrent.futures import ThreadPoolExecutor

import numpy as np

# The rectangle solve is looked up on its module at call time, so that patching
# ``services.integrate.solvers._solve_rect`` (the dtype test does) reaches every call.
import services.integrate.solvers as _solvers
from services.integrate.coarse import _coarse_solve
from services.integrate.parallel import _THREADS, _ordered_map
from services.integrate.plan import _plan
from services.integrate.solvers import _fix_components, _solve_masked
from services.integrate.sources import _Source
from services.integrate.steps import _edges
from services.integrate.windows import _apply_ramp, _ramp, _window
from services.progress import Progress, noop, scaled


def _run(src: _Source, sink, tile: int, progress: Progress | None) -> None:
    """Integrate ``src`` and hand finished rows to ``sink(y0, rows)`` top to bottom."""
    progress = progress or noop
    H, W = src.shape
    p = _plan((H, W), tile)
    dtype = src.dtype

    def finish(y0, rows):
        used = src.used(y0, y0 + rows.shape[0], 0, W)
        out = np.exp(rows - offset) if src.perspective else rows - offset
        if used is not None:
            out = np.where(used, out, 0)
        sink(y0, out.astype(np.float32))

    if p.s == 1:  # small: one direct float64 solve
        progress(0.0, "reading")
        e = _edges(src, 0, H, 0, W)
        progress(0.2, "solving")
        if e.node is None:
            z = _solvers._solve_rect(e.gx, e.gy, np.float64)
        else:
            z = _fix_components(_solve_masked(e.gx, e.gy, e.ex, e.ey, e.node, np.float64), e.node)
        offset = float(z.mean()) if e.node is None else 0.0
        finish(0, z)
        progress(1.0, "done")
        return

    pool = ThreadPoolExecutor(_THREADS) if _THREADS > 1 else None
    try:
        Zc, full, offset = _coarse_solve(src, p.s, scaled(progress, 0.0, 0.25), pool)
        m, yc, xc = p.margin, p.ycuts, p.xcuts
        ntiles = (len(yc) - 1) * (len(xc) - 1)
        fine = scaled(progress, 0.25, 1.0)
        done = 0
        carry = None  # accumulated rows shared with the next row of windows
        for ty in range(len(yc) - 1):
            c0, c1 = yc[ty], yc[ty + 1]
            wy0, wy1 = max(0, c0 - m), min(H, c1 + m)
            band = np.zeros((wy1 - wy0, W), np.float64)
            if carry is not None:
                band[: carry.shape[0]] += carry
            wy = _ramp(wy0, wy1, c0, c1, m, H)
            spans = [(max(0, xc[k] - m), min(W, xc[k + 1] + m), xc[k], xc[k + 1]) for k in range(len(xc) - 1)]
            items = [(src, Zc, full, p, wy0, wy1, a, b, dtype) for a, b, _, _ in spans]
            for (wx0, wx1, d0, d1), z in zip(spans, _ordered_map(_window, items, pool)):
                _apply_ramp(z, wy, axis=0)
                _apply_ramp(z, _ramp(wx0, wx1, d0, d1, m, W), axis=1)
                band[:, wx0:wx1] += z
                del z
                done += 1
                fine(done / ntiles, f"window {done}/{ntiles}")
            keep = 2 * m if c1 < H else 0  # rows still awaiting the next row of windows
            ready = band.shape[0] - keep
            finish(wy0, band[:ready])
            carry = band[ready:].copy() if keep else None
    finally:
        if pool is not None:
            pool.shutdown(wait=True, cancel_futures=True)
