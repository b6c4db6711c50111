"""Bands of a height map: the ISO 16610-61 Gaussian low-pass at a cut-off wavelength, its
high-pass complement and the split (Graham et al. 2013, sections 5-6: the synthesis keeps B's
low band and synthesizes the high-pass band).

This filter is the measure's own: it does not use the synthesis' pyramid filter (nor
``services.bands``), so that an error there cannot hide in its own measure. Both follow the
same ISO convention (sigma = 0.1874 cut-off / pitch).
"""

from __future__ import annotations

import math
from typing import Any

import cv2
import numpy as np

from services.metrics._common import _map, _pitch

__all__ = [
    "ISO_SIGMA_PER_CUTOFF",
    "band_split",
    "highpass",
    "lowpass",
    "sigma_for_cutoff",
    "split_highpass",
]

# ISO 16610-61: the Gaussian weighting function s(x) = exp(-pi (x / (a lc))^2) / (a lc) with
# a = sqrt(ln 2 / pi) transmits 50 % of a sine of wavelength lc. As exp(-x^2 / (2 sigma^2)),
# sigma = a lc / sqrt(2 pi) = 0.1874 lc (the same constant as services.synthesis.pyramid).
ISO_SIGMA_PER_CUTOFF = math.sqrt(math.log(2.0) / math.pi) / math.sqrt(2.0 * math.pi)


def sigma_for_cutoff(cutoff_um: float, pixel_size_um: float) -> float:
    """Gaussian sigma in pixels of the ISO 16610-61 low-pass with cut-off ``cutoff_um``.

    Notes
    -----
    ``sigma = sqrt(ln 2 / pi) / sqrt(2 pi) * cutoff_um / pixel_size_um = 0.1874 cutoff / pitch``.
    The transfer function is ``G(f) = exp(-2 pi^2 sigma^2 f^2) = 2^-(f lc)^2``: 50 % at the
    cut-off wavelength, 94 % at twice it, 6 % at half of it.
    """
    return (
        ISO_SIGMA_PER_CUTOFF
        * _pitch(cutoff_um, "cutoff_um")
        / _pitch(pixel_size_um, "pixel_size_um")
    )


def lowpass(h: Any, *, pixel_size_um: float, cutoff_um: float) -> np.ndarray:
    """Gaussian low-pass band of a height map (ISO 16610-61).

    Parameters
    ----------
    h : (H, W) array
        Height map (any unit; micrometres by convention).
    pixel_size_um : float
        Pixel pitch of ``h``.
    cutoff_um : float
        Cut-off wavelength: a sine of this wavelength keeps 50 % of its amplitude.

    Returns
    -------
    (H, W) float64 array.

    Notes
    -----
    ``lowpass(h) = g_sigma * h`` with ``sigma = 0.1874 cutoff_um / pixel_size_um`` pixels
    (see ``sigma_for_cutoff``), separable, truncated at 4 sigma, mirrored (half-sample
    symmetric) borders. Cost O(H W sigma).

    References
    ----------
    ISO 16610-61:2015, eq. (1).

    Examples
    --------
    >>> import numpy as np
    >>> x = np.arange(1000) * 10.0
    >>> h = np.tile(np.sin(2 * np.pi * x / 2000.0), (4, 1))
    >>> low = lowpass(h, pixel_size_um=10.0, cutoff_um=2000.0)
    >>> round(float(low[2, 400:600].std() / h[2, 400:600].std()), 2)
    0.5
    """
    a = _map(h, "h")
    sigma = sigma_for_cutoff(cutoff_um, pixel_size_um)
    k = 2 * math.ceil(4.0 * sigma) + 1
    # OpenCV's separable filter equals scipy.ndimage.gaussian_filter(mode="reflect",
    # truncate=4) to 1e-15 here, at half the time.
    return cv2.GaussianBlur(a, (k, k), sigma, sigmaY=sigma, borderType=cv2.BORDER_REFLECT)


def highpass(h: Any, *, pixel_size_um: float, cutoff_um: float) -> np.ndarray:
    """High-pass band ``h - lowpass(h)`` (50 % transmission at the cut-off).

    See ``lowpass`` for the parameters; the transfer function is ``1 - 2^-(f lc)^2``.
    """
    a = _map(h, "h")
    return a - lowpass(a, pixel_size_um=pixel_size_um, cutoff_um=cutoff_um)


# The restored split's ramp (``services.bands.RESTORE_RAMP``, the synthesis' definition of
# its band, written here again as this module keeps its own filters).
_RESTORE_RAMP = (0.4, 0.05)


def split_highpass(
    h: Any,
    *,
    pixel_size_um: float,
    cutoff_um: float,
    k: float = 1.0,
    recording_pitch_um: float | None = None,
) -> np.ndarray:
    """The high-pass band of a split ``(1 - G^k)^(1/k)`` of the ISO Gaussian ``G``: ``k = 1`` is
    ``highpass``; other ``k`` the band a synthesis with ``SynthesisParams.band_split_k = k``
    gives its exemplar (``2`` the power complement of ``G``). ``recording_pitch_um`` (the
    scan's pitch; ``SynthesisParams.band_split = "restore"``): above the cut-off the band also
    carries the power the scan's recording (a Gaussian of sigma half its pixel, ``T``) lacks,
    ``H + w(G) (sqrt(1 - G^2 T^2) - H)`` with ``w`` a smoothstep from ``G = 0.4`` to ``0.05``.

    Otherwise the transfer function is applied to the FFT of the map mirrored to twice its
    size (its even extension, as the borders of ``lowpass``), float64.

    Examples
    --------
    >>> import numpy as np
    >>> x = np.cos(2 * np.pi * (np.arange(64) + 0.5) / 16.0)[None, :].repeat(64, 0)
    >>> y = split_highpass(x, pixel_size_um=1.0, cutoff_um=16.0, k=2.0)  # at the cut-off: G = 1/2
    >>> round(float(np.abs(y / x).max()), 3), round(float(np.abs(y / x).min()), 3)  # sqrt(3/4)
    (0.866, 0.866)
    >>> y = split_highpass(x, pixel_size_um=1.0, cutoff_um=16.0, recording_pitch_um=4.0)
    >>> round(float(np.abs(y / x).max()), 3)  # G = 1/2 > 0.4: the ISO high-pass's 1/2
    0.5
    """
    a = _map(h, "h")
    if k == 1.0 and recording_pitch_um is None:
        return highpass(a, pixel_size_um=pixel_size_um, cutoff_um=cutoff_um)
    if not k > 0:
        raise ValueError(f"k must be positive, got {k}")
    sigma = sigma_for_cutoff(cutoff_um, pixel_size_um)
    hh, ww = a.shape
    m = np.concatenate([a, a[::-1]], axis=0)
    m = np.concatenate([m, m[:, ::-1]], axis=1)
    fy = np.fft.fftfreq(2 * hh)[:, None]
    fx = np.fft.rfftfreq(2 * ww)[None, :]
    f2 = fy**2 + fx**2
    g = np.minimum(np.exp(-2.0 * math.pi**2 * sigma**2 * f2), 1.0)
    tf = (1.0 - g**k) ** (1.0 / k)
    if recording_pitch_um is not None:
        s = 0.5 * _pitch(recording_pitch_um, "recording_pitch_um") / float(pixel_size_um)
        full = np.sqrt(np.maximum(0.0, 1.0 - g * g * np.exp(-4.0 * math.pi**2 * s * s * f2)))
        hi, lo = _RESTORE_RAMP
        x = np.clip((hi - g) / (hi - lo), 0.0, 1.0)
        tf = tf + x * x * (3.0 - 2.0 * x) * np.maximum(full - tf, 0.0)
    return np.fft.irfft2(np.fft.rfft2(m) * tf, s=m.shape)[:hh, :ww]


def band_split(h: Any, *, pixel_size_um: float, cutoff_um: float) -> tuple[np.ndarray, np.ndarray]:
    """``(low, high)`` with ``low + high == h`` (float64); see ``lowpass``."""
    a = _map(h, "h")
    low = lowpass(a, pixel_size_um=pixel_size_um, cutoff_um=cutoff_um)
    return low, a - low
