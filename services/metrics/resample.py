"""Resampling between pitches for the measures (pixel X covers [X p, (X + 1) p) micrometres,
as in the synthesis): Keys cubic upsampling, Gaussian downsampling (sigma half a destination
pixel), mirrored borders, as separable sparse matrices.

The measure's own resampler, independent of the synthesis' (``services.resampling``), so that
an error there cannot hide in its own measure.
"""

from __future__ import annotations

import math

import numpy as np
import scipy.sparse

__all__: list[str] = []


def _keys(t: np.ndarray) -> np.ndarray:
    t = np.abs(t)
    a = -0.5
    return np.where(
        t < 1,
        (a + 2) * t**3 - (a + 3) * t**2 + 1,
        np.where(t < 2, a * t**3 - 5 * a * t**2 + 8 * a * t - 4 * a, 0.0),
    )


def _weights(n_dst: int, n_src: int, ratio: float, start: int = 0) -> scipy.sparse.csr_matrix:
    """(n_dst, n_src) interpolation matrix; ``ratio`` = source pixels per destination pixel,
    destination pixels ``start .. start + n_dst - 1`` of the full destination grid.

    Upsampling (ratio <= 1): Keys cubic. Downsampling: Gaussian of sigma = ratio / 2 source
    pixels (as the synthesis pyramid does). Mirrored borders, rows summing to one.
    """
    centre = (np.arange(start, start + n_dst) + 0.5) * ratio - 0.5
    if ratio <= 1.0:
        offs = np.arange(-1, 3)
        base = np.floor(centre).astype(np.int64)
        idx = base[:, None] + offs[None, :]
        w = _keys(centre[:, None] - idx)
    else:
        sigma = 0.5 * ratio
        rad = math.ceil(3.0 * sigma)
        base = np.round(centre).astype(np.int64)
        idx = base[:, None] + np.arange(-rad, rad + 1)[None, :]
        w = np.exp(-0.5 * ((centre[:, None] - idx) / sigma) ** 2)
    period = 2 * n_src
    idx = np.mod(idx, period)
    idx = np.where(idx >= n_src, period - 1 - idx, idx)
    w = w / w.sum(axis=1, keepdims=True)
    rows = np.repeat(np.arange(n_dst), idx.shape[1])
    mat = scipy.sparse.coo_matrix((w.ravel(), (rows, idx.ravel())), shape=(n_dst, n_src))
    return mat.tocsr()


def _resample(
    h: np.ndarray,
    src_pitch: float,
    dst_pitch: float,
    shape: tuple[int, int],
    origin: tuple[int, int] = (0, 0),
) -> np.ndarray:
    """Resample ``h`` (any float dtype) to ``shape`` at ``dst_pitch``, origins aligned; float64.

    ``origin``: (row, col) of the first destination pixel in the full destination grid, to
    resample a window only.
    """
    r = dst_pitch / src_pitch
    wy = _weights(shape[0], h.shape[0], r, origin[0])
    wx = _weights(shape[1], h.shape[1], r, origin[1])
    tmp = wy @ h  # (shape[0], W) float64
    return np.ascontiguousarray((wx @ tmp.T).T)


def _check_extent(a_shape, a_pitch, b_shape, b_pitch, names: str) -> None:
    for k, axis in ((0, "height"), (1, "width")):
        ea, eb = a_shape[k] * a_pitch, b_shape[k] * b_pitch
        if abs(ea - eb) > max(a_pitch, b_pitch) + 1e-6 * max(ea, eb):
            raise ValueError(
                f"{names} cover different areas: {axis} {ea:.1f} um vs {eb:.1f} um "
                "(shape x pixel size must agree)"
            )
