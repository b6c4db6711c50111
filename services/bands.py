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
from scipy import fft as sfft

__all__ = [
    "ISO_SIGMA_PER_CUTOFF",
    "RESTORE_RAMP",
    "complement_highpass",
    "gauss_kernel",
    "gaussian_lowpass",
    "gaussian_mix",
    "highpass",
    "lowpass_transfer",
    "sigma_for_cutoff",
    "split_transfer",
]

# ISO 16610-61 Gaussian profile filter: 50 % transmission at the cut-off wavelength
# lambda_c, sigma = alpha lambda_c / sqrt(2 pi) with alpha = sqrt(ln 2 / pi).
ISO_SIGMA_PER_CUTOFF = math.sqrt(math.log(2) / math.pi) / math.sqrt(2 * math.pi)

# The restored split's ramp in the values of G: the split's own filter where G >= 0.4 (up to
# 0.91 of the cut-off's wavelength, so nothing changes in the band B keeps), the power that B's
# recording lacks fully restored where G <= 0.05 (below 0.49 of it), a smoothstep between.
RESTORE_RAMP = (0.4, 0.05)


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


def lowpass_transfer(sigma: float, f: np.ndarray) -> np.ndarray:
    """The 1-D frequency response of ``gaussian_lowpass``'s kernel (``gauss_kernel``) at ``f``
    cycles per pixel: the sampled, truncated Gaussian's, which differs from the continuous
    ``exp(-2 pi^2 sigma^2 f^2)`` near Nyquist for small ``sigma``. Separable: the 2-D response
    is the outer product of the rows' and the columns'."""
    k = gauss_kernel(sigma)
    r = (len(k) - 1) // 2
    return k @ np.cos(2.0 * math.pi * np.outer(np.arange(-r, r + 1), np.asarray(f, np.float64)))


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


def split_transfer(
    g: np.ndarray, f2: np.ndarray, k: float = 1.0, recording_sigma: float | None = None
) -> np.ndarray:
    """The exemplar band's filter at the values ``g`` of B's low-pass ``G`` and the squared
    frequencies ``f2`` (cycles per pixel, squared).

    ``H_k = (1 - G^k)^(1/k)`` (``k = 1`` the ISO high-pass). With ``recording_sigma`` (the
    scan's recording as the cut-off rule models it, a Gaussian of sigma half a scan pixel, in
    pixels of this map: ``T = exp(-2 pi^2 s^2 f^2)``), the band also carries the power that
    ``G B`` lacks above the cut-off: ``H = H_k + w(G) (sqrt(1 - G^2 T^2) - H_k)``, ``w`` a
    smoothstep from 0 at ``G = 0.4`` to 1 at ``G = 0.05`` (``RESTORE_RAMP``), so that an
    independent band and ``G B`` add up to the surface's power there, while below the cut-off
    the split stays ``H_k`` (nothing leaks into the band the scan keeps). Graham et al. 2013
    split by the ISO filter alone (section 5); the restoration is this project's (issue 14).
    """
    g = np.minimum(np.asarray(g, np.float64), 1.0)
    h = 1.0 - g if k == 1.0 else (1.0 - g**k) ** (1.0 / k)
    if recording_sigma is None:
        return h
    t2 = np.exp(-4.0 * math.pi**2 * float(recording_sigma) ** 2 * np.asarray(f2, np.float64))
    full = np.sqrt(np.maximum(0.0, 1.0 - g * g * t2))
    hi, lo = RESTORE_RAMP
    x = np.clip((hi - g) / (hi - lo), 0.0, 1.0)
    return h + x * x * (3.0 - 2.0 * x) * np.maximum(full - h, 0.0)


def complement_highpass(
    image: np.ndarray, sigma: float, k: float = 1.0, recording_sigma: float | None = None
) -> np.ndarray:
    """The exemplar's band ``split_transfer(G, k, recording_sigma)`` applied to ``image``, with
    ``G`` the Gaussian of ``sigma`` pixels; float32.

    ``k = 1`` without ``recording_sigma`` is ``image - gaussian_lowpass(image, sigma)``
    (computed so). ``k = 2`` is the power complement of ``G``: a band independent of the low
    band ``G b`` then adds up with it to the full power at every frequency (``G^2 + H^2 = 1``),
    where the amplitude complement loses up to 3/4 of it at the cut-off. Between them ``k``
    trades the band's power near the cut-off against its leakage below it (``H ~ (k a
    f^2)^(1/k)`` at low frequencies). ``recording_sigma`` restores the power above the cut-off
    only (``split_transfer``).

    Notes
    -----
    Otherwise one real FFT of the image mirrored to twice its size (half-sample symmetric
    borders, as ``gaussian_lowpass``), in single precision on every core (SciPy).
    """
    a = np.asarray(image, np.float32)
    if k == 1.0 and recording_sigma is None:
        return a - gaussian_lowpass(a, sigma)
    if not k > 0:
        raise ValueError(f"k must be positive, got {k}")
    if recording_sigma is not None and not recording_sigma > 0:
        raise ValueError(f"recording_sigma must be positive, got {recording_sigma}")
    h, w = a.shape
    m = np.pad(a, ((0, h), (0, w)), mode="symmetric")
    fy = np.fft.fftfreq(2 * h)[:, None]
    fx = np.fft.rfftfreq(2 * w)[None, :]
    f2 = fx * fx + fy * fy
    g = np.exp(-2.0 * math.pi**2 * sigma**2 * f2)
    hf = split_transfer(g, f2, k, recording_sigma).astype(np.float32)
    spec = sfft.rfft2(m, workers=-1)  # single precision: an exemplar at 7 um is 8 Mpx
    spec *= hf
    return sfft.irfft2(spec, s=m.shape, workers=-1)[:h, :w].astype(np.float32)
