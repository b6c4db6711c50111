"""The ISO 16610-61 Gaussian band filter: low-pass, high-pass and mixes of low-passes.

The Gaussian profile filter has 50 % transmission at the cut-off wavelength ``lambda_c``:
``sigma = alpha lambda_c / sqrt(2 pi)`` with ``alpha = sqrt(ln 2 / pi)`` (ISO 16610-61:2015,
eq. (1)). Graham et al. 2013 split every map into a mesostructure (low-pass) band and a
microstructure (high-pass) band at such a cut-off (section 4; SPEC section 6).
"""

from __future__ import annotations

import math

import cv2
import numpy as np

__all__ = [
    "ISO_SIGMA_PER_CUTOFF",
    "complement_highpass",
    "gauss_kernel",
    "gaussian_lowpass",
    "gaussian_mix",
    "highpass",
    "sigma_for_cutoff",
]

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


def gauss_kernel(sigma: float) -> np.ndarray:
    """Normalized 1-D Gaussian taps (float64) over ``[-ceil(4 sigma), ceil(4 sigma)]``."""
    r = max(1, math.ceil(4.0 * sigma))
    x = np.arange(-r, r + 1, dtype=np.float64)
    k = np.exp(-0.5 * (x / sigma) ** 2)
    return k / k.sum()


def gaussian_lowpass(image: np.ndarray, sigma: float) -> np.ndarray:
    """Separable Gaussian low-pass (sigma in pixels, support 4 sigma, mirrored borders).

    float32 in, float32 out; other dtypes become float64.
    """
    img = np.asarray(image)
    dtype = np.float32 if img.dtype == np.float32 else np.float64
    img = img.astype(dtype, copy=False)
    if sigma <= 0:
        return img.copy()
    k = gauss_kernel(sigma).astype(dtype)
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


def complement_highpass(image: np.ndarray, sigma: float, k: float = 1.0) -> np.ndarray:
    """The high-pass ``H = (1 - G^k)^(1/k)`` of the Gaussian ``G`` of ``sigma`` pixels, float32.

    ``k = 1`` is ``image - gaussian_lowpass(image, sigma)`` (computed so). ``k = 2`` is the power
    complement of ``G``: a band independent of the low band ``G b`` then adds up with it to the
    full power at every frequency (``G^2 + H^2 = 1``), where the amplitude complement loses up
    to 3/4 of it at the cut-off. Between them ``k`` trades the band's power near the cut-off
    against its leakage below it (``H ~ (k a f^2)^(1/k)`` at low frequencies).

    Notes
    -----
    For ``k != 1``: one real FFT of the image mirrored to twice its size (half-sample
    symmetric borders, as ``gaussian_lowpass``).
    """
    a = np.asarray(image, np.float32)
    if k == 1.0:
        return a - gaussian_lowpass(a, sigma)
    if not k > 0:
        raise ValueError(f"k must be positive, got {k}")
    h, w = a.shape
    m = np.pad(a.astype(np.float64), ((0, h), (0, w)), mode="symmetric")
    fy = np.fft.fftfreq(2 * h)[:, None]
    fx = np.fft.rfftfreq(2 * w)[None, :]
    g = np.exp(-2.0 * math.pi**2 * sigma**2 * (fx * fx + fy * fy))
    hf = np.clip(1.0 - g**k, 0.0, 1.0) ** (1.0 / k)
    return np.fft.irfft2(np.fft.rfft2(m) * hf, s=m.shape)[:h, :w].astype(np.float32)
