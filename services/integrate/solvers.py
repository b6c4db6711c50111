"""Least squares on a rectangle (DCT-II) and on a masked domain (preconditioned CG).

Minimise the sum over used edges of ``(z[i, j+1] - z[i, j] - gx[i, j])^2`` and
``(z[i+1, j] - z[i, j] - gy[i, j])^2``. The normal equations ``L z = D^T g`` are the 5-point
graph Laplacian with natural (Neumann) boundary.

- Rectangle (:func:`_solve_rect`, :func:`_dct_solve`): L is diagonal in the DCT-II basis,
  eigenvalues ``4 sin^2(pi k / 2H) + 4 sin^2(pi l / 2W)`` (Simchony, Chellappa & Shao 1990,
  the cosine counterpart of Frankot & Chellappa 1988): two DCTs and a division, exact for any
  consistent step field.
- Mask (:func:`_solve_masked`): only edges with both pixels inside; conjugate gradients
  preconditioned by the rectangle's DCT solve of the residual extended by zero (Queau et al.
  2018, sections 3-4), to a relative residual of 1e-10 in float64 (1e-5 in float32). Each
  connected part has its own constant (:func:`_fix_components`: zero mean on each).

Precision: a DCT solve's rounding is amplified by ``1 / lambda_min``, which grows as the
square of the grid side, so the callers solve the coarse level (the map's low frequencies)
in float64 always.
"""

from __future__ import annotations

import numpy as np
import scipy.fft as sfft
from scipy import ndimage

from services.integrate.parallel import _CPUS, _tls

_PCG_RTOL = {np.dtype(np.float64): 1e-10, np.dtype(np.float32): 1e-5}
_PCG_MAXITER = 500


def _div(gx, gy, ex, ey, shape, dtype) -> np.ndarray:
    """Right-hand side D^T g of the normal equations (zero sum per connected component)."""
    f = np.zeros(shape, dtype)
    wx = gx if ex is None else np.where(ex, gx, 0)
    wy = gy if ey is None else np.where(ey, gy, 0)
    f[:, :-1] -= wx
    f[:, 1:] += wx
    f[:-1] -= wy
    f[1:] += wy
    return f


def _laplacian_apply(z, ex, ey) -> np.ndarray:
    """(D^T W D) z: the graph Laplacian of the used edges applied to z."""
    dx = (z[:, 1:] - z[:, :-1]) * ex
    dy = (z[1:] - z[:-1]) * ey
    out = np.zeros_like(z)
    out[:, :-1] -= dx
    out[:, 1:] += dx
    out[:-1] -= dy
    out[1:] += dy
    return out


def _fast_len(n: int) -> int:
    return sfft.next_fast_len(n, real=True)


def _dct_solve(f: np.ndarray, dtype, pad: bool = True) -> np.ndarray:
    """Zero-mean solution of the Neumann problem L z = f on the full rectangle (DCT-II).

    ``L`` has eigenvalues 4 sin^2(pi k / 2H) + 4 sin^2(pi l / 2W) on the DCT-II basis
    (Simchony et al. 1990); the constant mode is dropped. Cost: two DCTs, O(N log N).
    """
    dtype = np.dtype(dtype)
    h, w = f.shape
    hp, wp = (_fast_len(h), _fast_len(w)) if pad else (h, w)
    if (hp, wp) != (h, w):  # zero extension of the residual (the PCG preconditioner only)
        fp = np.zeros((hp, wp), dtype)
        fp[:h, :w] = f
    else:
        fp = f.astype(dtype, copy=True)  # the transform overwrites its input
    workers = getattr(_tls, "workers", _CPUS)
    F = sfft.dctn(fp, type=2, norm="ortho", workers=workers, overwrite_x=True)
    ly = (4.0 * np.sin(np.pi * np.arange(hp) / (2 * hp)) ** 2).astype(dtype)
    lx = (4.0 * np.sin(np.pi * np.arange(wp) / (2 * wp)) ** 2).astype(dtype)
    lam = ly[:, None] + lx[None, :]
    lam[0, 0] = 1
    F /= lam
    F[0, 0] = 0
    z = sfft.idctn(F, type=2, norm="ortho", workers=workers, overwrite_x=True)
    return z[:h, :w]


def _pads(n: int, before_open: bool, after_open: bool) -> tuple[int, int]:
    extra = _fast_len(n) - n
    if extra == 0 or not (before_open or after_open):
        return 0, 0
    return (0, extra) if after_open else (extra, 0)


def _solve_rect(gx, gy, dtype, open_sides=(False, False, False, False)) -> np.ndarray:
    """Least squares on the full rectangle (DCT solve; right-hand side in float64).

    The DCT is fastest on sizes with small prime factors, so the rectangle is padded up to
    one on its *open* sides (top, bottom, left, right: those inside the map, whose edge
    effects the blending discards) by replicating z's edge row or column: zero steps across
    the pad and the edge row's steps repeated along it, which keeps a consistent field
    consistent. Image edges are never padded (the repeated steps would weigh them twice).
    """
    h, w = gx.shape[0], gy.shape[1]
    pt, pb = _pads(h, open_sides[0], open_sides[1])
    pl, pr = _pads(w, open_sides[2], open_sides[3])
    f = _div(gx, gy, None, None, (h, w), np.float64)
    if pt or pb or pl or pr:
        fp = np.zeros((h + pt + pb, w + pl + pr))
        fp[pt:pt + h, pl:pl + w] = f
        for rows, grow in ((slice(0, pt), gx[0]), (slice(pt + h, pt + h + pb), gx[-1])):
            if rows.stop > rows.start:  # div of the replicated row's steps
                fp[rows, pl:pl + w - 1] -= grow
                fp[rows, pl + 1:pl + w] += grow
        for cols, gcol in ((slice(0, pl), gy[:, 0]), (slice(pl + w, pl + w + pr), gy[:, -1])):
            if cols.stop > cols.start:
                fp[pt:pt + h - 1, cols] -= gcol[:, None]
                fp[pt + 1:pt + h, cols] += gcol[:, None]
        f = fp
    return _dct_solve(f, dtype, pad=False)[pt:pt + h, pl:pl + w]


def _solve_masked(gx, gy, ex, ey, node, dtype, x0=None) -> np.ndarray:
    """Least squares over the used edges (natural boundary): PCG, DCT-preconditioned.

    The preconditioner solves the full rectangle's Neumann problem with the residual extended
    by zero outside ``node``: its inverse is the Schur complement of the rectangle's Laplacian
    on the domain, spectrally equivalent to the domain's own (an extension argument), so the
    iteration count does not grow with the image size.
    """
    dtype = np.dtype(dtype)
    rows, cols = np.flatnonzero(node.any(axis=1)), np.flatnonzero(node.any(axis=0))
    if rows.size == 0:
        return np.zeros(node.shape, dtype)
    r0, r1, c0, c1 = rows[0], rows[-1] + 1, cols[0], cols[-1] + 1
    if (r1 - r0, c1 - c0) != node.shape:  # work on the mask's bounding box
        out = np.zeros(node.shape, dtype)
        out[r0:r1, c0:c1] = _solve_masked(
            gx[r0:r1, c0:c1 - 1], gy[r0:r1 - 1, c0:c1], ex[r0:r1, c0:c1 - 1], ey[r0:r1 - 1, c0:c1],
            node[r0:r1, c0:c1], dtype, None if x0 is None else x0[r0:r1, c0:c1])
        return out
    exf, eyf = ex.astype(dtype), ey.astype(dtype)
    nodef = node.astype(dtype)
    b = _div(gx, gy, ex, ey, node.shape, dtype)
    x = np.zeros(node.shape, dtype) if x0 is None else np.where(node, x0, 0).astype(dtype)
    r = b - _laplacian_apply(x, exf, eyf) if x0 is not None else b.copy()
    nb = float(np.linalg.norm(b))
    if nb == 0.0:
        return x
    tol = _PCG_RTOL[dtype] * nb
    z = _dct_solve(r, dtype) * nodef
    p = z.copy()
    rz = float(np.vdot(r, z))
    for _ in range(_PCG_MAXITER):
        if float(np.linalg.norm(r)) <= tol or rz == 0.0:
            break
        Ap = _laplacian_apply(p, exf, eyf)
        alpha = rz / float(np.vdot(p, Ap))
        x += alpha * p
        r -= alpha * Ap
        z = _dct_solve(r, dtype) * nodef
        rz_new = float(np.vdot(r, z))
        p *= rz_new / rz
        p += z
        rz = rz_new
    return x


def _fix_components(z: np.ndarray, node: np.ndarray) -> np.ndarray:
    """Zero mean on each 4-connected component of ``node`` (each has its own free constant)."""
    lab, n = ndimage.label(node)
    if n == 0:
        return np.where(node, z, 0)
    cnt = np.bincount(lab.ravel(), minlength=n + 1)
    mean = np.bincount(lab.ravel(), weights=np.where(node, z, 0).ravel(), minlength=n + 1) / np.maximum(cnt, 1)
    return np.where(node, z - mean[lab], 0)
