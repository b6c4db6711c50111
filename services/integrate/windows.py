"""The fine level: one window's residual solve, its constants, and the blending ramps.

Each window (``tile`` on a side, overlapping its neighbours by 2 x margin) solves the
residual steps ``g - grad(U)``, U the separable Catmull-Rom interpolation of the coarse block
means ``Zc`` (:mod:`services.resampling`, in global pixel coordinates), by the rectangle's
DCT solve in the input's dtype (float32 stays float32: the residual is a small high-pass
signal), or by PCG under a mask. The residual's constant (one
per connected part of a mask) makes the window's block means equal ``Zc``; its remaining
low-frequency departure from ``Zc`` (what the window's own boundary makes of the data's curl)
is removed, smoothed over ``_LF_SIGMA`` = 2 blocks. Windows are then weighted by linear ramps
over the overlaps (:func:`_ramp`, a partition of unity) and summed. For a consistent field
both corrections vanish and the result is exact to rounding.
"""

from __future__ import annotations

import numpy as np
from scipy import ndimage

# The rectangle solve is looked up on its module at call time, so that patching
# ``services.integrate.solvers._solve_rect`` (the dtype test does) reaches every call.
import services.integrate.solvers as _solvers
from services.integrate.coarse import _block_sizes, _block_sum
from services.integrate.plan import _Plan
from services.integrate.solvers import _solve_masked
from services.integrate.sources import _Source
from services.integrate.steps import _edges
from services.resampling import resample_weights, source_span

_LF_SIGMA = 2.0  # blocks: smoothing of the windows' low-frequency correction


def _upsample(Zc: np.ndarray, s: int, y0, y1, x0, x1, origin=(0, 0)) -> np.ndarray:
    """Separable cubic interpolation of block values to the pixels of a window (4 taps).

    Block k of ``Zc`` is pixel ``origin + k`` at pitch ``s`` (it holds pixels
    ``(origin + k) * s ... (origin + k + 1) * s - 1``), so the interpolation is
    :func:`services.resampling.resample_weights` from pitch ``s`` to pitch 1 in global pixel
    coordinates: Keys' cubic (a = -0.5, Catmull-Rom) from the block centres, edge blocks
    replicated beyond ``Zc``. Columns first on the few coarse rows involved, then rows: a
    sparse (4 per row) product whose output is the window itself, so the full-size work is one
    pass.
    """
    y0, y1 = y0 - origin[0] * s, y1 - origin[0] * s
    x0, x1 = x0 - origin[1] * s, x1 - origin[1] * s
    ylo, yhi = source_span(y0, y1 - y0, 1.0, float(s), Zc.shape[0])
    xlo, xhi = source_span(x0, x1 - x0, 1.0, float(s), Zc.shape[1])
    ry = resample_weights(y0, y1 - y0, 1.0, ylo, yhi - ylo, float(s), Zc.shape[0], sparse=True)
    rx = resample_weights(x0, x1 - x0, 1.0, xlo, xhi - xlo, float(s), Zc.shape[1], sparse=True)
    Zs = np.ascontiguousarray(Zc[ylo:yhi, xlo:xhi])
    T = np.ascontiguousarray((rx @ Zs.T).T)  # (coarse rows, w)
    return ry @ T


def _ramp(n0: int, n1: int, c0: int, c1: int, m: int, n: int) -> np.ndarray:
    """Weights over window n0:n1 for core c0:c1: linear ramps across each inner overlap."""
    y = np.arange(n0, n1) + 0.5
    w = np.ones(n1 - n0)
    if c0 > 0:
        w = np.minimum(w, (y - (c0 - m)) / (2 * m))
    if c1 < n:
        w = np.minimum(w, ((c1 + m) - y) / (2 * m))
    return np.clip(w, 0.0, 1.0)


def _apply_ramp(z: np.ndarray, w: np.ndarray, axis: int) -> None:
    """z *= w along ``axis``, touching only the runs where w < 1 (the overlaps)."""
    below = np.flatnonzero(w < 1)
    if below.size == 0:
        return
    runs = np.split(below, np.flatnonzero(np.diff(below) > 1) + 1)
    for run in runs:
        sl = slice(run[0], run[-1] + 1)
        if axis == 0:
            z[sl] *= w[sl, None]
        else:
            z[:, sl] *= w[None, sl]


def _window(src: _Source, Zc, full, p: _Plan, y0, y1, x0, x1, dtype) -> np.ndarray:
    """Height (or log depth) over one window: interpolated coarse + residual solve.

    The residual's free constant (one per connected part of the mask) is set so that the
    window's block means equal ``Zc``; then the window's remaining low-frequency departure
    from ``Zc`` (what the window's own boundary makes of the data's curl: a smooth error at
    the scale of the window) is removed, smoothed over ``_LF_SIGMA`` blocks so that the
    frequencies near the coarse Nyquist still come from the fine solve. For a consistent
    field both corrections are zero.
    """
    s = p.s
    H, W = src.shape
    e = _edges(src, y0, y1, x0, x1, check=False)  # the coarse pass has checked every pixel
    h = _upsample(Zc, s, y0, y1, x0, x1)  # U, float64
    rgx = np.subtract(e.gx, h[:, 1:], dtype=np.float64)
    rgx += h[:, :-1]
    rgy = np.subtract(e.gy, h[1:], dtype=np.float64)
    rgy += h[:-1]
    open_sides = (y0 > 0, y1 < H, x0 > 0, x1 < W)
    if e.node is None:
        h_u = None
        h += _solvers._solve_rect(rgx, rgy, dtype, open_sides)
    else:
        h_u = h.copy()
        h += _solve_masked(rgx, rgy, e.ex, e.ey, e.node, np.float64)
    del rgx, rgy
    by, bx = slice(y0 // s, -(-y1 // s)), slice(x0 // s, -(-x1 // s))
    Zsub = Zc[by, bx]
    area = _block_sizes(H, s)[by][:, None] * _block_sizes(W, s)[bx][None, :]
    if e.node is None:
        c = float(np.sum(Zsub * area) / area.sum()) - float(h.mean())
        bm = _block_sum(h, s) / area + c
        wgt = None
    else:
        lab, n = ndimage.label(e.node)
        fsub = full[by, bx]
        inblock = np.repeat(np.repeat(fsub, s, 0), s, 1)[: y1 - y0, : x1 - x0] & e.node
        Zexp = np.repeat(np.repeat(Zsub, s, 0), s, 1)[: y1 - y0, : x1 - x0]
        labf = lab.ravel()
        d = Zexp - h
        cnt_b = np.bincount(labf, weights=inblock.ravel(), minlength=n + 1)
        sum_b = np.bincount(labf, weights=np.where(inblock, d, 0).ravel(), minlength=n + 1)
        cnt = np.bincount(labf, minlength=n + 1)
        sum_u = np.bincount(labf, weights=np.where(e.node, h_u - h, 0).ravel(), minlength=n + 1)
        # Parts without a whole block inside keep the coarse level: zero-mean residual.
        cc = np.where(cnt_b > 0, sum_b / np.maximum(cnt_b, 1), sum_u / np.maximum(cnt, 1))
        h += cc[lab]
        h[~e.node] = 0
        nb = _block_sum(e.node.astype(np.float64), s)
        bm = _block_sum(h, s) / np.maximum(nb, 1)
        wgt = fsub.astype(np.float64)
        c = 0.0
    delta = Zsub - bm
    if wgt is not None:  # normalised convolution over the whole blocks only
        delta *= wgt
    if _LF_SIGMA > 0:
        delta = ndimage.gaussian_filter(delta, _LF_SIGMA, mode="nearest")
        if wgt is not None:
            norm = ndimage.gaussian_filter(wgt, _LF_SIGMA, mode="nearest")
            delta = np.where(norm > 1e-3, delta / np.maximum(norm, 1e-3), 0)
    delta += c
    h += _upsample(delta, s, y0, y1, x0, x1, origin=(y0 // s, x0 // s))
    if e.node is not None:
        h[~e.node] = 0
    return h
