"""Patch reuse from a source map: how evenly the exemplar is used and how large the verbatim
copies are (Ashikhmin 2001's coherent patches; SPEC section 8)."""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import scipy.ndimage as ndi

from services.metrics._common import _mask, _sel

__all__ = ["source_coverage", "verbatim_copies"]


def _source(source_map: Any, order: str) -> tuple[np.ndarray, np.ndarray]:
    s = np.asarray(source_map, dtype=np.float64)
    if s.ndim != 3 or s.shape[2] != 2:
        raise ValueError(f"source_map must be (H, W, 2), got shape {s.shape}")
    if order == "xy":
        return s[..., 0], s[..., 1]
    if order == "rc":
        return s[..., 1], s[..., 0]
    raise ValueError(
        f"order must be 'xy' (x = column, y = row) or 'rc' (row, column), got {order!r}"
    )


def source_coverage(
    source_map: Any,
    *,
    exemplar_shape: tuple[int, int],
    bins: Any = None,
    mask: Any = None,
    order: str = "xy",
) -> dict[str, float]:
    """How evenly a source map uses its exemplar.

    Parameters
    ----------
    source_map : (H, W, 2) array
        Exemplar pixel coordinates per output pixel; ``order="xy"``: (x = column, y = row)
        as in ``source_map.exr``; ``"rc"``: (row, column).
    exemplar_shape : (rows, cols)
        Extent of the exemplar in the source map's coordinates.
    bins : (by, bx), optional
        Histogram cells over the exemplar. Default: at most 64 x 64, fewer so that a perfectly
        even map puts at least 16 output pixels in each cell.
    mask : (H, W) bool array, optional
        Output pixels counted.

    Returns
    -------
    dict
        ``entropy`` (normalized, 1 = perfectly even, 0 = one cell), ``fraction_used`` (cells
        hit at least once), ``max_over_mean`` (the busiest cell's count over the mean),
        ``bins`` and ``outside`` (fraction of coordinates off the exemplar, not counted).

    Notes
    -----
    With c_i the counts of the n cells and q_i = c_i / sum c:
    ``entropy = -sum q_i log q_i / log n``. Cost O(H W).
    """
    x, y = _source(source_map, order)
    ey, ex = (int(v) for v in exemplar_shape)
    if ey < 1 or ex < 1:
        raise ValueError(f"exemplar_shape must be positive, got {exemplar_shape!r}")
    m = _mask(mask, x.shape)
    xs, ys = _sel(x, m), _sel(y, m)
    fin = np.isfinite(xs) & np.isfinite(ys)
    inside = fin & (xs >= -0.5) & (xs < ex - 0.5) & (ys >= -0.5) & (ys < ey - 0.5)
    n = int(inside.sum())
    if n == 0:
        raise ValueError("no source coordinate falls on the exemplar")
    if bins is None:
        cells = max(1, n // 16)
        by, bx = min(ey, 64), min(ex, 64)
        while by * bx > cells and (by > 1 or bx > 1):
            by, bx = max(1, by // 2), max(1, bx // 2)
    else:
        by, bx = (int(v) for v in bins)
        if by < 1 or bx < 1:
            raise ValueError(f"bins must be positive, got {bins!r}")
    iy = np.minimum(((ys[inside] + 0.5) * (by / ey)).astype(np.int64), by - 1)
    ix = np.minimum(((xs[inside] + 0.5) * (bx / ex)).astype(np.int64), bx - 1)
    hist = np.bincount(iy * bx + ix, minlength=by * bx).reshape(by, bx).astype(np.float64)
    q = hist.ravel() / n
    nz = q[q > 0]
    ncell = by * bx
    ent = float(-(nz * np.log(nz)).sum() / math.log(ncell)) if ncell > 1 else 1.0
    return {
        "entropy": ent,
        "fraction_used": float((hist > 0).mean()),
        "max_over_mean": float(hist.max() / hist.mean()),
        "bins": [by, bx],
        "outside": float(1.0 - n / xs.size),
    }


def verbatim_copies(
    source_map: Any, *, step: float = 1.0, tol: float = 0.05, mask: Any = None, order: str = "xy"
) -> dict[str, float]:
    """Sizes of the verbatim copies in a source map (coherent patches).

    Parameters
    ----------
    source_map : (H, W, 2) array
        Exemplar coordinates per output pixel (see ``source_coverage`` for ``order``).
    step : float
        Exemplar pixels per output pixel: a verbatim copy advances by ``step`` in the
        exemplar per output pixel (1 where the coordinates are at the output's pitch).
    tol : float
        Tolerance on the advance, exemplar pixels.
    mask : (H, W) bool array, optional
        Output pixels considered (others break copies).

    Returns
    -------
    dict
        ``largest_px`` (area of the largest copy, output pixels), ``largest_fraction`` (of the
        pixels considered), ``mean_px`` (area-weighted mean copy size: the size of the copy a
        random pixel lies in), ``count`` (number of copies).

    Notes
    -----
    Neighbours q and q + (0, 1) are coherent when ``S(q + (0, 1)) - S(q) = (step, 0)`` in
    (x, y), q and q + (1, 0) when it is ``(0, step)``; a copy is a connected component of
    the graph of coherent neighbours (Ashikhmin 2001's coherent patches). Components are
    found with ``scipy.ndimage.label`` on a (2H - 1, 2W - 1) grid whose odd cells are the
    edges. Cost O(H W), memory about 20 bytes per output pixel.
    """
    x, y = _source(source_map, order)
    h, w = x.shape
    m = _mask(mask, x.shape)
    valid = np.isfinite(x) & np.isfinite(y)
    if m is not None:
        valid &= m
    st = float(step)
    coh_x = (np.abs(np.diff(x, axis=1) - st) <= tol) & (np.abs(np.diff(y, axis=1)) <= tol)
    coh_x &= valid[:, 1:] & valid[:, :-1]
    coh_y = (np.abs(np.diff(y, axis=0) - st) <= tol) & (np.abs(np.diff(x, axis=0)) <= tol)
    coh_y &= valid[1:, :] & valid[:-1, :]
    grid = np.zeros((2 * h - 1, 2 * w - 1), dtype=bool)
    grid[::2, ::2] = valid
    grid[::2, 1::2] = coh_x
    grid[1::2, ::2] = coh_y
    labels, count = ndi.label(grid)
    del grid
    sizes = np.bincount(labels[::2, ::2].ravel(), minlength=count + 1)[1:]
    total = int(valid.sum())
    if total == 0:
        raise ValueError("source_map has no valid pixel")
    largest = int(sizes.max()) if sizes.size else 0
    return {
        "largest_px": largest,
        "largest_fraction": largest / total,
        "mean_px": float((sizes.astype(np.float64) ** 2).sum() / total),
        "count": int(count),
    }
