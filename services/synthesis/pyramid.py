"""Filters, resampling and the level plan of the synthesis pyramid (SPEC section 6).

Every level of the pyramid works at one physical pitch: level ``l`` (0 = coarsest, ``L - 1`` =
the output) has pitch ``p_out * 2 ** (L - 1 - l)`` micrometres per pixel. Exemplars (about
7 um/px) and the scan (about 60 um/px) are resampled to each level's pitch, so a pore keeps
its size in micrometres at every level.

Resampling is done with explicit 1-D weight matrices in *global* pixel coordinates: pixel
``X`` of a level covers micrometres ``[X p, (X + 1) p)``, and its value is taken from source
pixels around ``(X + 0.5) p / p_src - 0.5``. A crop of the scan therefore resamples to exactly
the pixels the whole scan would give, which is what lets tiles of a 16K face agree at their
borders.
"""

from __future__ import annotations

import contextlib
import math
from dataclasses import dataclass

import numpy as np

__all__ = [
    "ISO_SIGMA_PER_CUTOFF",
    "LevelPlan",
    "gaussian_lowpass",
    "gaussian_mix",
    "highpass",
    "plan_levels",
    "resample",
    "resample_weights",
    "sigma_for_cutoff",
]


def single_blas():
    """Limit BLAS to one thread in a block: the matrices here are small, and a threaded BLAS
    spinning beside the OpenCL runtime (or other jobs) on a shared machine runs many times
    slower. A no-op without threadpoolctl."""
    try:
        from threadpoolctl import threadpool_limits
    except ImportError:  # pragma: no cover
        return contextlib.nullcontext()
    return threadpool_limits(limits=1, user_api="blas")


# ISO 16610-61 Gaussian profile filter: 50 % transmission at the cut-off wavelength
# lambda_c, sigma = alpha lambda_c / sqrt(2 pi) with alpha = sqrt(ln 2 / pi).
ISO_SIGMA_PER_CUTOFF = math.sqrt(math.log(2) / math.pi) / math.sqrt(2 * math.pi)


def sigma_for_cutoff(cutoff_um: float, pixel_size_um: float) -> float:
    """Gaussian sigma in pixels of a low-pass with 50 % transmission at ``cutoff_um``."""
    if not cutoff_um > 0 or not pixel_size_um > 0:
        raise ValueError(
            f"cutoff_um and pixel_size_um must be positive, got {cutoff_um}, {pixel_size_um}"
        )
    return ISO_SIGMA_PER_CUTOFF * cutoff_um / pixel_size_um


def _gauss_kernel(sigma: float) -> np.ndarray:
    r = max(1, int(math.ceil(4.0 * sigma)))
    x = np.arange(-r, r + 1, dtype=np.float64)
    k = np.exp(-0.5 * (x / sigma) ** 2)
    return k / k.sum()


def gaussian_lowpass(image: np.ndarray, sigma: float) -> np.ndarray:
    """Separable Gaussian low-pass (sigma in pixels, support 4 sigma, mirrored borders).

    float32 in, float32 out; other dtypes become float64.
    """
    import cv2

    img = np.asarray(image)
    dtype = np.float32 if img.dtype == np.float32 else np.float64
    img = img.astype(dtype, copy=False)
    if sigma <= 0:
        return img.copy()
    k = _gauss_kernel(sigma).astype(dtype)
    return cv2.sepFilter2D(img, -1, k, k, borderType=cv2.BORDER_REFLECT_101)


def gaussian_mix(image: np.ndarray, c0: float, coefs, sigmas) -> np.ndarray:
    """The linear filter ``c0 image + sum_k coefs[k] gaussian_lowpass(image, sigmas[k])`` in
    float32 (a zero coefficient's low-pass is skipped)."""
    b = np.asarray(image, dtype=np.float32)
    out = np.float32(c0) * b
    for c, sg in zip(coefs, sigmas, strict=True):
        if c != 0.0:
            out += np.float32(c) * gaussian_lowpass(b, sg)
    return out


def highpass(image: np.ndarray, *, cutoff_um: float, pixel_size_um: float) -> np.ndarray:
    """``image - gaussian_lowpass(image)`` with the ISO cut-off ``cutoff_um``."""
    img = np.asarray(image)
    return img - gaussian_lowpass(img, sigma_for_cutoff(cutoff_um, pixel_size_um))


def _keys_cubic(t: np.ndarray, a: float = -0.5) -> np.ndarray:
    t = np.abs(t)
    return np.where(
        t <= 1,
        (a + 2) * t**3 - (a + 3) * t**2 + 1,
        np.where(t < 2, a * t**3 - 5 * a * t**2 + 8 * a * t - 4 * a, 0.0),
    )


def resample_weights(
    dst0: int, n_dst: int, dst_pitch: float, src0: int, n_src: int, src_pitch: float, src_size: int
) -> np.ndarray:
    """1-D resampling matrix (n_dst, n_src) in global pixel coordinates.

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
        radius = int(math.ceil(3.0 * sigma))
    base = np.floor(u).astype(np.int64)
    offs = np.arange(-radius + 1 if sigma is None else -radius, radius + 1)
    idx = base[:, None] + offs[None, :]
    t = u[:, None] - idx
    w = _keys_cubic(t) if sigma is None else np.exp(-0.5 * (t / sigma) ** 2)
    w = w / w.sum(axis=1, keepdims=True)
    idx = np.clip(idx, 0, src_size - 1) - src0
    if idx.min() < 0 or idx.max() >= n_src:
        raise ValueError(
            f"source crop [{src0}, {src0 + n_src}) does not hold the pixels needed for "
            f"[{dst0}, {dst0 + n_dst}) at pitch {dst_pitch} from {src_pitch}"
        )
    m = np.zeros((n_dst, n_src), np.float64)
    np.add.at(m, (np.repeat(np.arange(n_dst), idx.shape[1]), idx.ravel()), w.ravel())
    return m


def source_span(
    dst0: int, n_dst: int, dst_pitch: float, src_pitch: float, src_size: int
) -> tuple[int, int]:
    """The source pixels ``[a, b)`` that ``resample_weights`` needs for a destination span."""
    ratio = dst_pitch / src_pitch
    radius = 2 if ratio < 1.0 + 1e-9 else int(math.ceil(1.5 * ratio))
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
    import scipy.sparse as sp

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


@dataclass(frozen=True)
class LevelPlan:
    """Pitches and windows of the synthesis pyramid, coarsest level first."""

    pitches_um: tuple[float, ...]
    windows: tuple[int, ...]
    dims: tuple[int, ...]
    passes: tuple[int, ...]

    @property
    def n_levels(self) -> int:
        return len(self.pitches_um)


def plan_levels(
    out_pitch_um: float,
    *,
    cutoff_um: float,
    levels: int | None = None,
    window_coarsest: int = 5,
    window_finest: int = 13,
    pca_dims: int | None = None,
    passes: tuple[int, int, int] = (6, 3, 2),
) -> LevelPlan:
    """The level plan: ``levels`` pitches doubling from the output pitch up, windows from
    ``window_coarsest`` to ``window_finest`` (odd), PCA dims ``n`` for an ``n x n`` window.

    By default the coarsest pitch is about a quarter of the high-pass cut-off, so the coarsest
    5x5 window spans the longest wavelength that is synthesized. ``passes`` = (coarsest,
    middle, finest) correction passes.
    """
    if not out_pitch_um > 0:
        raise ValueError(f"out_pitch_um must be positive, got {out_pitch_um}")
    if (
        window_coarsest % 2 == 0
        or window_finest % 2 == 0
        or window_coarsest < 3
        or window_finest < window_coarsest
    ):
        raise ValueError(
            f"windows must be odd, >= 3 and growing, got {window_coarsest}, {window_finest}"
        )
    if levels is None:
        levels = 1 + int(round(math.log2(max(cutoff_um / (4.0 * out_pitch_um), 1.0))))
        levels = min(max(levels, 2), 7)
    if levels < 1:
        raise ValueError(f"levels must be >= 1, got {levels}")
    pitches = tuple(out_pitch_um * 2.0 ** (levels - 1 - l) for l in range(levels))
    if levels == 1:
        windows = (window_finest,)
    else:
        half_steps = (window_finest - window_coarsest) // 2
        windows = tuple(
            window_coarsest + 2 * int(round(half_steps * l / (levels - 1))) for l in range(levels)
        )
    dims = tuple(min(pca_dims, w * w) if pca_dims else w for w in windows)
    pc, pm, pf = passes
    pas = tuple(pc if l == 0 else (pf if l == levels - 1 else pm) for l in range(levels))
    return LevelPlan(pitches, windows, dims, pas)
