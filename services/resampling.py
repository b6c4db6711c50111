"""Resampling maps between pitches in global pixel coordinates (SPEC section 6).

Pixel ``X`` of a map at pitch ``p`` covers micrometres ``[X p, (X + 1) p)``; its resampled
value is taken from source pixels around ``(X + 0.5) p / p_src - 0.5``, with explicit 1-D
weight matrices. A crop therefore resamples to exactly the pixels the whole map would give,
which is what lets tiles of a 16K face agree at their borders. Upsampling uses Keys' cubic
(a = -0.5); downsampling a Gaussian anti-aliasing prefilter.
"""

from __future__ import annotations

import math

import numpy as np
import scipy.sparse as sp

__all__ = ["keys_cubic", "resample", "resample_weights", "source_span"]


def keys_cubic(t: np.ndarray, a: float = -0.5) -> np.ndarray:
    """Keys' cubic convolution kernel (a = -0.5: "bicubic") at offsets ``t``."""
    t = np.abs(t)
    return np.where(
        t <= 1,
        (a + 2) * t**3 - (a + 3) * t**2 + 1,
        np.where(t < 2, a * t**3 - 5 * a * t**2 + 8 * a * t - 4 * a, 0.0),
    )


def resample_weights(
    dst0: int, n_dst: int, dst_pitch: float, src0: int, n_src: int, src_pitch: float, src_size: int,
    *, sparse: bool = False,
):
    """1-D resampling matrix (n_dst, n_src) in global pixel coordinates (``sparse``: as a SciPy
    CSR matrix, a few taps per row, built without the dense one).

    Parameters
    ----------
    dst0, n_dst : first global pixel and count of the destination.
    src0, n_src : first global pixel and count of the source crop.
    src_size : the whole source's length (edge pixels are replicated beyond it).

    Notes
    -----
    Upsampling (``dst_pitch < src_pitch``) uses Keys' cubic (a = -0.5, "bicubic");
    downsampling uses a Gaussian of sigma = 0.5 * (dst_pitch / src_pitch) source pixels, the
    usual anti-aliasing prefilter. Rows sum to one. Every source pixel a destination needs
    must lie in the crop (or beyond the whole source's edges): ``ValueError`` otherwise.
    """
    ratio = dst_pitch / src_pitch
    u = (np.arange(dst0, dst0 + n_dst, dtype=np.float64) + 0.5) * ratio - 0.5
    if ratio < 1.0 + 1e-9:
        radius, sigma = 2, None
    else:
        sigma = 0.5 * ratio
        radius = math.ceil(3.0 * sigma)
    base = np.floor(u).astype(np.int64)
    offs = np.arange(-radius + 1 if sigma is None else -radius, radius + 1)
    idx = base[:, None] + offs[None, :]
    t = u[:, None] - idx
    w = keys_cubic(t) if sigma is None else np.exp(-0.5 * (t / sigma) ** 2)
    w = w / w.sum(axis=1, keepdims=True)
    idx = np.clip(idx, 0, src_size - 1) - src0
    if idx.min() < 0 or idx.max() >= n_src:
        raise ValueError(
            f"source crop [{src0}, {src0 + n_src}) does not hold the pixels needed for "
            f"[{dst0}, {dst0 + n_dst}) at pitch {dst_pitch} from {src_pitch}"
        )
    if sparse:
        from scipy.sparse import csr_matrix

        rows = np.repeat(np.arange(n_dst), idx.shape[1])
        m = csr_matrix((w.ravel(), (rows, idx.ravel())), shape=(n_dst, n_src))
        m.sum_duplicates()
        return m
    m = np.zeros((n_dst, n_src), np.float64)
    np.add.at(m, (np.repeat(np.arange(n_dst), idx.shape[1]), idx.ravel()), w.ravel())
    return m


def source_span(
    dst0: int, n_dst: int, dst_pitch: float, src_pitch: float, src_size: int
) -> tuple[int, int]:
    """The source pixels ``[a, b)`` that ``resample_weights`` needs for a destination span."""
    ratio = dst_pitch / src_pitch
    radius = 2 if ratio < 1.0 + 1e-9 else math.ceil(1.5 * ratio)
    lo = math.floor((dst0 + 0.5) * ratio - 0.5) - radius
    hi = math.floor((dst0 + n_dst - 0.5) * ratio - 0.5) + radius + 1
    return max(0, lo), min(src_size, hi)


def resample(
    image: np.ndarray,
    *,
    src_pitch: float,
    dst_pitch: float,
    dst_box: tuple[int, int, int, int] | None = None,
    src_origin: tuple[int, int] = (0, 0),
    src_shape: tuple[int, int] | None = None,
) -> np.ndarray:
    """Resample a map to another pitch in global pixel coordinates.

    Parameters
    ----------
    image : (H, W) source, or a crop of it whose top-left global pixel is ``src_origin``.
    src_pitch, dst_pitch : pitches in micrometres per pixel.
    dst_box : (y0, y1, x0, x1) destination pixels to compute, global at ``dst_pitch``;
        default: the whole destination ``floor(size * src_pitch / dst_pitch)``.
    src_shape : the whole source's shape (default: ``image.shape``, with no offset).

    Returns
    -------
    float32 array (y1 - y0, x1 - x0), computed in float32.
    """
    # float32 products: the weights sum to one and the maps are micrometres, so float32's
    # 1e-7 relative error is far below any band of interest (and twice as fast).
    img = np.asarray(image, dtype=np.float32)
    if img.ndim != 2:
        raise ValueError(f"image must be 2-D, got shape {img.shape}")
    full = src_shape or img.shape
    if dst_box is None:
        f = src_pitch / dst_pitch
        dst_box = (0, max(1, int(full[0] * f)), 0, max(1, int(full[1] * f)))
    y0, y1, x0, x1 = dst_box
    # The weights are banded (4 cubic taps, or a 3-sigma Gaussian): sparse products cost what
    # a separable filter does.
    ry = sp.csr_matrix(
        resample_weights(
            y0, y1 - y0, dst_pitch, src_origin[0], img.shape[0], src_pitch, full[0]
        ).astype(np.float32)
    )
    rx = sp.csr_matrix(
        resample_weights(
            x0, x1 - x0, dst_pitch, src_origin[1], img.shape[1], src_pitch, full[1]
        ).astype(np.float32)
    )
    tmp = np.asarray(ry @ img)  # (h_dst, w_src)
    out = np.asarray(rx @ tmp.T).T
    return out.astype(np.float32)
