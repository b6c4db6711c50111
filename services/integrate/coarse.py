"""The coarse level, in float64: exact steps of the s x s block means, one pass, one solve.

For block row I, ``P[I, m] = sum_{i in I} (z[i, m] - z[i, 0])`` is a running sum along the
row of the block-row sums of ``gx``, and the block mean is
``Zc[I, J] = mean_{m in J} P[I, m] / |I| + const_I``; so the step between coarse blocks J and
J+1 is a difference of block means of P (a triangle filter of width 2s - 1 of the fine
steps). Columns likewise, with the running sum carried from strip to strip. These coarse
steps are exact for the block means of any z with the given fine steps, so the coarse grid
(at most ``tile`` on a side) obeys a least-squares problem of the same form, solved in
float64 by :mod:`.solvers` (one streamed pass over strips of rows collects the steps).

Without a mask the slopes are summed over the blocks before the steps are taken (the
stencil is linear and the same on every row). With a mask the coarse level is made of the
blocks wholly inside it; the other blocks take their nearest whole block's value for the
interpolation.
"""

from __future__ import annotations

import math

import numpy as np
from scipy import ndimage

# The rectangle solve is looked up on its module at call time, so that patching
# ``services.integrate.solvers._solve_rect`` (the dtype test does) reaches every call.
import services.integrate.solvers as _solvers
from services.integrate.parallel import _ordered_map
from services.integrate.solvers import _fix_components, _solve_masked
from services.integrate.sources import _Source
from services.integrate.steps import _edges, _steps_along_x, _steps_along_y
from services.progress import Progress, scaled

_STRIP_PIXELS = 1 << 22  # pixels per strip of the coarse pass


def _block_sums(arr: np.ndarray, s: int, axis: int, dtype=None) -> np.ndarray:
    """Sums over runs of s along ``axis`` (the last run may be partial)."""
    n = arr.shape[axis]
    nb = -(-n // s)
    if n % s:
        pad = [(0, 0), (0, 0)]
        pad[axis] = (0, nb * s - n)
        arr = np.pad(arr, pad)
    if axis == 0:
        return arr.reshape(nb, s, arr.shape[1]).sum(axis=1, dtype=dtype)
    out = arr[:, 0::s].astype(dtype or arr.dtype)  # s strided adds beat a length-s inner loop
    for k in range(1, s):
        out += arr[:, k::s]
    return out


def _block_sizes(n: int, s: int) -> np.ndarray:
    return np.minimum(s, n - np.arange(0, n, s)).astype(np.float64)


def _block_sum(a: np.ndarray, s: int) -> np.ndarray:
    """Sums over s x s blocks (the last ones may be partial)."""
    return _block_sums(_block_sums(a, s, axis=0), s, axis=1)


def _coarse_strip(src: _Source, s: int, r0: int, r1: int):
    """One strip of the coarse pass: its block rows of Qx, Qy (carry-free) and counts."""
    H, W = src.shape
    nI = math.ceil((r1 - r0) / s)
    ne = min(r1, H - 1) - r0
    if src.mask is None:
        # The steps are linear in the slopes, with the same stencil on every row (column):
        # sum the slopes over the blocks first, then take the steps of the sums (float64).
        ry0, ry1 = max(0, r0 - 1), min(H, r1 + 2)
        a, b, _ = src.steps(ry0, ry1, 0, W)
        R, _ = _steps_along_x(_block_sums(a[r0 - ry0:r1 - ry0], s, axis=0, dtype=np.float64), None)
        C, _ = _steps_along_y(_block_sums(b, s, axis=1, dtype=np.float64), None)
        C = C[r0 - ry0:r0 - ry0 + ne]
        del a, b
        P = np.zeros((nI, W))
        np.cumsum(R, axis=1, out=P[:, 1:])
        Py = np.zeros((r1 - r0, C.shape[1]))
        np.cumsum(C[: r1 - r0 - 1], axis=0, out=Py[1:])
        return _block_sums(P, s, axis=1), _block_sums(Py, s, axis=0), C.sum(axis=0), None
    e = _edges(src, r0, min(H, r1 + 1), 0, W)
    gx = e.gx[: r1 - r0].astype(np.float64)
    if e.ex is not None:
        gx *= e.ex[: r1 - r0]
    R = _block_sums(gx, s, axis=0)
    del gx
    P = np.zeros((nI, W))
    np.cumsum(R, axis=1, out=P[:, 1:])
    qx = _block_sums(P, s, axis=1)
    gy = e.gy[:ne].astype(np.float64)
    if e.ey is not None:
        gy *= e.ey[:ne]
    del e
    C = _block_sums(gy, s, axis=1)
    Py = np.zeros((r1 - r0, C.shape[1]))
    np.cumsum(C[: r1 - r0 - 1], axis=0, out=Py[1:])
    qy = _block_sums(Py, s, axis=0)
    counts = None
    if src.mask is not None:
        used = src.used(r0, r1, 0, W)
        counts = _block_sums(_block_sums(used.astype(np.float64), s, 0), s, 1)
    return qx, qy, C.sum(axis=0), counts


def _coarse_pass(src: _Source, s: int, progress: Progress, pool=None):
    """Exact coarse steps of the s x s block means, collected in strips of rows (float64).

    For block row I: P[I, m] = sum_{i in I} (z[i, m] - z[i, 0]) is a running sum of the
    block-row sums of gx, and Zc[I, J] = mean_{m in J} P[I, m] / |I| + const_I, so the coarse
    step is a difference of block means of P; columns likewise with a running sum carried
    from strip to strip.
    """
    H, W = src.shape
    Hc, Wc = math.ceil(H / s), math.ceil(W / s)
    bh, bw = _block_sizes(H, s), _block_sizes(W, s)
    Qx = np.zeros((Hc, Wc))
    Qy = np.zeros((Hc, Wc))
    counts = np.zeros((Hc, Wc)) if src.mask is not None else None
    carry = np.zeros(Wc)
    strip = max(s, (_STRIP_PIXELS // W) // s * s)
    spans = [(r0, min(H, r0 + strip)) for r0 in range(0, H, strip)]
    items = [(src, s, r0, r1) for r0, r1 in spans]
    for (r0, r1), (qx, qy, csum, cnt) in zip(spans, _ordered_map(_coarse_strip, items, pool)):
        rows = slice(r0 // s, r0 // s + qx.shape[0])
        Qx[rows] = qx
        Qy[rows] = qy + bh[rows][:, None] * carry[None, :]  # the running sum from the strips above
        carry = carry + csum
        if counts is not None:
            counts[rows] = cnt
        progress(r1 / H, "coarse pass")
    area = bh[:, None] * bw[None, :]
    Qx /= area
    Qy /= area
    gxc, gyc = np.diff(Qx, axis=1), np.diff(Qy, axis=0)
    return gxc, gyc, counts, area


def _coarse_solve(src: _Source, s: int, progress: Progress, pool=None):
    """Block means ``Zc`` (float64), the blocks wholly inside the mask and the domain's mean."""
    gxc, gyc, counts, area = _coarse_pass(src, s, scaled(progress, 0.0, 0.9), pool)
    if counts is None:
        Zc = _solvers._solve_rect(gxc, gyc, np.float64)
        full = None
        offset = float(np.sum(Zc * area) / area.sum())
    else:
        full = counts >= area  # blocks wholly inside the mask: their coarse steps are exact
        if not full.any():
            Zc = np.zeros_like(area)
        else:
            ex, ey = full[:, :-1] & full[:, 1:], full[1:] & full[:-1]
            Zc = _solve_masked(gxc, gyc, ex, ey, full, np.float64)
            Zc = _fix_components(Zc, full)
            if not full.all():  # nearest filled, for interpolation near the mask's edge
                idx = ndimage.distance_transform_edt(~full, return_distances=False, return_indices=True)
                Zc = Zc[idx[0], idx[1]]
        offset = float(np.sum(Zc * counts) / max(counts.sum(), 1.0))
    progress(1.0, "coarse solve")
    return Zc, full, offset
