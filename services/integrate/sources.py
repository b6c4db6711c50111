"""Per-pixel height steps from normals or slopes, with the mask (SPEC section 2).

A source hands out, for any rectangle, ``a[i, j]`` = dz per column step and ``b[i, j]`` =
dz per row step (rows go down, so ``b = -pitch * dz/dy``), and the pixels used (None: all):

- orthographic normals: slopes ``p = dz/dx = -nx/nz``, ``q = dz/dy = -ny/nz`` with x and y in
  micrometres, so ``a = -pitch nx / nz`` and ``b = pitch ny / nz`` are micrometres per pixel;
- perspective normals (``K`` given): the log-depth steps of :mod:`.perspective`;
- slopes ``p, q``: ``a = pitch p``, ``b = -pitch q``.

It also checks the values where used (NaN or Inf, ``nz <= 0``, a normal facing away from its
ray), naming the parameter, the count of bad pixels and the rows; pixels outside the mask are
never checked.
"""

from __future__ import annotations

import math

import numpy as np

from services.integrate.perspective import _perspective_steps


class _Source:
    shape: tuple[int, int]
    dtype: np.dtype
    mask: np.ndarray | None
    perspective: bool = False

    def steps(self, y0, y1, x0, x1, check=True):  # pragma: no cover - interface
        raise NotImplementedError

    def used(self, y0, y1, x0, x1) -> np.ndarray | None:
        return None if self.mask is None else self.mask[y0:y1, x0:x1]


class _NormalSource(_Source):
    def __init__(self, read, shape, dtype, mask, pitch, K, name="normals"):
        self._read, self.shape, self.dtype = read, tuple(shape), np.dtype(dtype)
        self.mask, self.pitch, self.K, self.name = mask, pitch, K, name
        self.perspective = K is not None

    def steps(self, y0, y1, x0, x1, check=True):
        n = self._read(y0, y1, x0, x1)
        nx, ny, nz = (n[:, :, c] if n.dtype == self.dtype else n[:, :, c].astype(self.dtype) for c in range(3))
        used = self.used(y0, y1, x0, x1)
        if self.K is None and used is None:  # the common case, in few passes
            if check and not nz.min() > 0:  # NaN fails too
                self._fail(nx, ny, nz, used, y0, y1, "nz must be > 0")
            inv = np.divide(-self.pitch, nz, dtype=self.dtype)
            a = nx * inv
            b = ny * inv
            b *= -1
            if check and not (math.isfinite(float(a.sum())) and math.isfinite(float(b.sum()))):
                self._fail(nx, ny, nz, used, y0, y1, "")
            return a, b, None
        if check:
            self._check_finite(nx, ny, nz, used, y0, y1)
        if used is not None:
            nx, ny, nz = (np.where(used, c, 0) for c in (nx, ny, nz))
        if self.K is None:
            den = nz
            bad = ~(den > 0) & used
            if bad.any():
                self._fail(nx, ny, nz, used, y0, y1, "nz must be > 0")
            den = np.where(used, den, 1)
            a = (-self.pitch) * nx / den
            b = self.pitch * ny / den
        else:
            a, b = _perspective_steps(nx, ny, nz, used, self.K, y0, y1, x0, x1, self.dtype, self.name)
        return a, b, used

    def _check_finite(self, nx, ny, nz, used, y0, y1):
        fin = np.isfinite(nx) & np.isfinite(ny) & np.isfinite(nz)
        bad = ~fin if used is None else ~fin & used
        if bad.any():
            raise ValueError(f"{self.name}: {int(bad.sum())} pixels are NaN or Inf where used "
                             f"(rows {y0}..{y1 - 1}); give a mask to leave them out")

    def _fail(self, nx, ny, nz, used, y0, y1, what):
        self._check_finite(nx, ny, nz, used, y0, y1)
        bad = ~(nz > 0) if used is None else ~(nz > 0) & used
        raise ValueError(f"{self.name}: {what or 'nz must be > 0'} where used; {int(bad.sum())} pixels "
                         f"are not (rows {y0}..{y1 - 1}); give a mask to leave them out")


class _GradientSource(_Source):
    def __init__(self, p, q, mask, pitch):
        self.p, self.q, self.mask, self.pitch = p, q, mask, pitch
        self.shape = p.shape
        self.dtype = np.result_type(p.dtype, q.dtype)

    def steps(self, y0, y1, x0, x1, check=True):
        p = self.p[y0:y1, x0:x1].astype(self.dtype, copy=False)
        q = self.q[y0:y1, x0:x1].astype(self.dtype, copy=False)
        used = self.used(y0, y1, x0, x1)
        for name, arr in (("p", p), ("q", q)) if check else ():
            bad = ~np.isfinite(arr) if used is None else ~np.isfinite(arr) & used
            if bad.any():
                raise ValueError(f"{name}: {int(bad.sum())} values are NaN or Inf where used "
                                 f"(rows {y0}..{y1 - 1}); give a mask to leave them out")
        if used is not None:
            p, q = np.where(used, p, 0), np.where(used, q, 0)
        return p * self.pitch, q * (-self.pitch), used
