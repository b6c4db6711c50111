"""The fine level: one window's residual solve, its constants, and the blending ramps.

Each window (``tile`` on a side, overlapping its neighbours by 2 x margin) solves the
residual steps ``g - grad(U)``, U the separable Catmull-Rom interpolation of the coarse block
means ``Zc``, by the rectangle's DCT solve in the input's dtype (float32 stays float32: the
residual is a small high-pass signal), or by PCG under a mask. The residual's constant (one
per connected part of a mask) makes the window's block means equal ``Zc``; its remaining
low-frequency departure from ``Zc`` (what the window's own boundary makes of the data's curl)
is removed, smoothed over ``_LF_SIGMA`` = 2 blocks. Windows are then weighted by linear ramps
over the overlaps (:func:`_ramp`, a partition of unity) and summed. For a consistent field
both corrections vanish and the result is exact to rounding.
"""

from __future__ import annotations

import numpy as np
from scipy import ndimage, sparse

# The rectangle solve is looked up on the package at call time, so that patching
# ``services.integrate._solve_rect`` (the dtype test does) reaches every call.
import services.integrate as _pkg  # partially initialised at import: used at call time only
from services.integrate.coarse import _block_sizes, _block_sum
from services.integrate.plan import _Plan
from services.integrate.solvers import _solve_masked
from services.integrate.sources import _Source
from services.integrate.steps import _edges

_LF_SIGMA = 2.0  # blocks: smoothing of the windows' low-frequency correction


def _cubic_taps(n_out: int, start: int, s: int, n_coarse: int, origin: int = 0):
    """Catmull-Rom taps from block centres to pixels start..start+n_out-1 (clamped).

    Block k of the coarse array holds pixels (origin + k) * s ... (origin + k + 1) * s - 1.
    Returns indices (n_out, 4) into the coarse axis and their weights (n_out, 4).
    """
    t = (np.arange(start, start + n_out) - (s - 1) / 2.0) / s - origin
    i0 = np.floor(t).astype(np.int64)
    f = t - i0
    w = np.stack([((-f + 2) * f - 1) * f / 2, ((3 * f - 5) * f * f + 2) / 2,
                  ((-3 * f + 4) * f + 1) * f / 2, (f - 1) * f * f / 2], axis=1)
    idx = np.clip(i0[:, None] + np.arange(-1, 3)[None, :], 0, n_coarse - 1)
    return idx, w


def _taps_matrix(idx: np.ndarray, w: np.ndarray, n_coarse: int) -> sparse.csr_matrix:
    n = idx.shape[0]
    return sparse.csr_matrix((w.ravel(), (np.repeat(np.arange(n), 4), idx.ravel())), shape=(n, n_coarse))


def _upsample(Zc: np.ndarray, s: int, y0, y1, x0, x1, origin=(0, 0)) -> np.ndarray:
    """Separable cubic interpolation of block values to the pixels of a window (4 taps).

    Columns first on the few coarse rows involved, then rows: a sparse (4 per row) product
    whose output is the window itself, so the full-size work is one pass.
    """
    iy, wy = _cubic_taps(y1 - y0, y0, s, Zc.shape[0], origin[0])
    ix, wx = _cubic_taps(x1 - x0, x0, s, Zc.shape[1], origin[1])
    ylo, yhi, xlo, xhi = int(iy.min()), int(iy.max()) + 1, int(ix.min()), int(ix.max()) + 1
    Zs = np.ascontiguousarray(Zc[ylo:yhi, xlo:xhi])
    T = np.ascontiguousarray((_taps_matrix(ix - xlo, wx, xhi - xlo) @ Zs.T).T)  # (coarse rows, w)
    return _taps_matrix(iy - ylo, wy, yhi - ylo) @ T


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
        h += _pkg._solve_rect(rgx, rgy, dtype, open_sides)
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
