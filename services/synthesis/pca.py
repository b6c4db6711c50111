"""PCA-reduced neighbourhoods (Hertzmann et al. 2001, section 3.1; Lefebvre & Hoppe 2006).

A neighbourhood is the ``n x n`` window around a pixel, weighted by a Gaussian ``g``
(Hertzmann's "Gaussian kernel" on the window). Its squared distance to another is
``sum g (N1 - N2)^2``; with the windows projected onto the leading ``d`` principal components
of the exemplar's windows it becomes ``|P^T (sqrt(g) N1) - P^T (sqrt(g) N2)|^2``, a ``d``-vector
distance instead of an ``n^2`` one. Projection is a correlation of the image with ``d``
filters ``sqrt(g) * P[:, k]``, so feature maps of a whole exemplar cost ``d`` 2-D filterings.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from scipy.spatial import cKDTree

__all__ = [
    "Basis",
    "identity_basis",
    "k_coherence",
    "pca_basis",
    "project",
    "upsample_kset",
    "window_weights",
]


def window_weights(n: int) -> np.ndarray:
    """Gaussian weights (n, n), sigma = n / 3, peak 1."""
    if n < 1 or n % 2 == 0:
        raise ValueError(f"window n must be odd and >= 1, got {n}")
    r = n // 2
    y, x = np.mgrid[-r : r + 1, -r : r + 1]
    s = n / 3.0
    return np.exp(-(x * x + y * y) / (2 * s * s))


@dataclass
class Basis:
    """Projection filters of one neighbourhood term.

    ``filters`` (n, n, d) float32 already include ``sqrt(g)`` and the term's weight, so a
    feature is ``sum_window filters[..., k] * image`` and distances are plain squared L2.
    ``explained`` is the fraction of the (weighted) window variance the d components keep,
    ``total_variance`` the trace of the windows' covariance (before weighting).
    """

    filters: np.ndarray
    explained: float
    total_variance: float

    @property
    def n(self) -> int:
        return int(self.filters.shape[0])

    @property
    def dims(self) -> int:
        return int(self.filters.shape[2])


def _windows(image: np.ndarray, n: int, max_samples: int) -> np.ndarray:
    r = n // 2
    h, w = image.shape
    ny, nx = h - 2 * r, w - 2 * r
    if ny <= 0 or nx <= 0:
        raise ValueError(f"image {h}x{w} is smaller than the {n}x{n} window")
    step = max(1, int(np.ceil(np.sqrt(ny * nx / max_samples))))
    ys = np.arange(r, h - r, step)
    xs = np.arange(r, w - r, step)
    offs = np.arange(-r, r + 1)
    yy = ys[:, None, None, None] + offs[None, None, :, None]
    xx = xs[None, :, None, None] + offs[None, None, None, :]
    return image[yy, xx].reshape(-1, n * n).astype(np.float64)


def pca_basis(
    image: np.ndarray, n: int, dims: int, *, weight: float = 1.0, max_samples: int = 20000
) -> Basis:
    """Principal components of the Gaussian-weighted ``n x n`` windows of ``image``.

    Parameters
    ----------
    image : (H, W) exemplar band at one level.
    n : window side (odd).
    dims : components kept (``n`` in the paper's setting).
    weight : the term's weight (alpha or 1 - alpha); the filters are scaled by
        ``sqrt(weight / total_variance)`` so that each term's distances are relative to the
        exemplar's own variance and alpha is a true balance whatever the bands' amplitudes.
    max_samples : windows sampled on a regular grid (deterministic).

    Notes
    -----
    Cost: ``O(S n^4 + n^6)`` for S samples (covariance and its eigendecomposition).

    References
    ----------
    Hertzmann et al. 2001, "Image Analogies", section 3.1 (PCA of neighbourhoods to speed the
    approximate nearest-neighbour search); Lefebvre & Hoppe 2006, "Appearance-space texture
    synthesis" (projection as filtering).
    """
    if not 1 <= dims <= n * n:
        raise ValueError(f"dims must be in 1..{n * n}, got {dims}")
    g = np.sqrt(window_weights(n)).ravel()
    x = (_windows(np.asarray(image), n, max_samples) * g).astype(np.float32)
    x -= x.mean(axis=0)
    cov = (x.T @ x).astype(np.float64) / max(1, x.shape[0] - 1)
    evals, evecs = np.linalg.eigh(cov)
    order = np.argsort(evals)[::-1]
    evals, evecs = np.clip(evals[order], 0, None), evecs[:, order]
    # Fix the sign of each component (largest |entry| positive) so the basis is reproducible.
    idx = np.argmax(np.abs(evecs), axis=0)
    evecs = evecs * np.sign(evecs[idx, np.arange(evecs.shape[1])])
    total = float(evals.sum())
    raw_total = float(np.trace(cov / np.outer(g, g)))  # variance of the unweighted windows
    scale = np.sqrt(weight / total) if total > 0 else 0.0
    filt = (evecs[:, :dims] * g[:, None]) * scale
    explained = float(evals[:dims].sum() / total) if total > 0 else 1.0
    return Basis(filt.reshape(n, n, dims).astype(np.float32), explained, raw_total)


def identity_basis(
    image: np.ndarray, n: int, *, weight: float = 1.0, max_samples: int = 20000
) -> Basis:
    """The full ``n^2``-dimensional window (no PCA), weighted like ``pca_basis``."""
    g = np.sqrt(window_weights(n)).ravel()
    x = _windows(np.asarray(image), n, max_samples) * g
    total = float(x.var(axis=0).sum())
    scale = np.sqrt(weight / total) if total > 0 else 0.0
    filt = np.diag(g * scale)
    return Basis(filt.reshape(n, n, n * n).astype(np.float32), 1.0, total)


def project(image: np.ndarray, basis: Basis) -> np.ndarray:
    """Feature maps (H, W, d) float32: ``F[y, x, k] = sum filters[.., k] * window(y, x)``.

    Border pixels see a replicated edge; synthesis only samples exemplar pixels whose window
    lies inside the image.
    """
    img = np.ascontiguousarray(image, dtype=np.float32)
    h, w = img.shape
    out = np.empty((h, w, basis.dims), np.float32)
    for k in range(basis.dims):
        out[:, :, k] = cv2.filter2D(
            img,
            cv2.CV_32F,
            np.ascontiguousarray(basis.filters[:, :, k]),
            borderType=cv2.BORDER_REPLICATE,
        )
    return out


def k_coherence(
    features: np.ndarray,
    k: int,
    *,
    radius: int,
    exclude: int,
    max_points: int = 8000,
    max_dims: int = 8,
) -> np.ndarray:
    """k-coherence sets: for each exemplar pixel, ``k`` similar pixels elsewhere (Tong et al. 2002).

    Parameters
    ----------
    features : (H, W, D) exemplar features.
    radius : only pixels with the whole window inside (``radius`` from the edges) are used.
    exclude : candidates closer than this (Chebyshev) to the pixel itself are skipped.
    max_points : above this many valid pixels the sets are computed on every other pixel
        (index space halved) and expanded, to bound the k-d tree's cost.
    max_dims : leading feature dimensions the k-d tree uses (it degrades to brute force in
        many dimensions).

    Returns
    -------
    (H, W, k, 2) int32 (row, col); pixels outside the valid area copy their nearest valid one.
    """
    h, w, _d = features.shape
    ys = np.arange(radius, h - radius)
    xs = np.arange(radius, w - radius)
    step = 1
    while len(ys[::step]) * len(xs[::step]) > max_points:
        step *= 2
    gy, gx = np.meshgrid(ys[::step], xs[::step], indexing="ij")
    pts = features[gy, gx][..., :max_dims].reshape(gy.size, -1).astype(np.float32)
    coords = np.stack([gy.ravel(), gx.ravel()], 1).astype(np.int32)
    tree = cKDTree(pts)
    extra = max(1, int(np.ceil((2 * exclude / step + 1) ** 2)))
    _, idx = tree.query(pts, k=min(len(pts), k + extra + 1), workers=-1)
    idx = np.atleast_2d(idx)
    cand = coords[idx]  # (P, K', 2)
    far = np.abs(cand - coords[:, None, :]).max(axis=2) >= exclude
    # Stable pick of the first k far candidates (fallback: the nearest ones).
    rank = np.where(
        far, np.arange(far.shape[1])[None, :], far.shape[1] + np.arange(far.shape[1])[None, :]
    )
    pick = np.argsort(rank, axis=1, kind="stable")[:, :k]
    sets = np.take_along_axis(cand, pick[:, :, None], axis=1).reshape(gy.shape + (k, 2))
    if k > pick.shape[1]:
        sets = np.concatenate([sets] + [sets[..., -1:, :]] * (k - pick.shape[1]), axis=2)
    # Expand to every pixel: nearest sampled pixel, offset by the pixel's distance to it.
    yi = np.clip((np.arange(h) - radius + step // 2) // step, 0, gy.shape[0] - 1)
    xi = np.clip((np.arange(w) - radius + step // 2) // step, 0, gy.shape[1] - 1)
    out = sets[yi[:, None], xi[None, :]].copy()
    if step > 1:
        dy = np.arange(h)[:, None] - gy[yi, 0][:, None]
        dx = np.arange(w)[None, :] - gx[0, xi][None, :]
        out[..., 0] += dy[:, :, None]
        out[..., 1] += dx[:, :, None]
    out[..., 0] = np.clip(out[..., 0], radius, h - radius - 1)
    out[..., 1] = np.clip(out[..., 1], radius, w - radius - 1)
    return out.astype(np.int32)


def upsample_kset(coarse: np.ndarray, shape: tuple[int, int], radius: int) -> np.ndarray:
    """k-coherence sets of a finer level from the coarser one: K(p) = 2 K(p // 2) + p mod 2.

    Pixels similar at the coarser level are the finer level's candidates; this keeps the
    k-d tree to the small coarse levels (Lefebvre & Hoppe 2005 build the sets per level).
    """
    h, w = shape
    py = np.minimum(np.arange(h) // 2, coarse.shape[0] - 1)
    px = np.minimum(np.arange(w) // 2, coarse.shape[1] - 1)
    out = 2 * coarse[py[:, None], px[None, :]]
    out[..., 0] += (np.arange(h) % 2)[:, None, None]
    out[..., 1] += (np.arange(w) % 2)[None, :, None]
    out[..., 0] = np.clip(out[..., 0], radius, h - radius - 1)
    out[..., 1] = np.clip(out[..., 1], radius, w - radius - 1)
    return out.astype(np.int32)
