"""Issue 14's four measures: how a synthesis follows the scan band by band, and keeps the
exemplar's microstructure.

Bands at the output pitch, by Gaussian sigmas in output pixels (default 8 and 2):

- low  = G_8 * h;
- mid  = G_2 * h - G_8 * h (for a 4x synthesis: 0.5 to 2 scan pixels of sigma, the
  mesostructure the scan itself resolves);
- high = h - G_2 * h.

``scan_band_measures`` gives low-band and mid-band correlation of the output with the scan
(B resampled to the output grid, Keys cubic), the high band's std against the exemplar's
(the exemplar resampled to the output pitch) and the log-spectrum distance of the two high
bands (``spectrum_distance`` from the high band's edge, the ISO cut-off of sigma 2 px, to 0.8
of Nyquist). The filters are the measures' own (OpenCV's Gaussian, mirrored borders).
"""

from __future__ import annotations

from typing import Any

import cv2
import numpy as np

from services.metrics._common import _map, _pitch
from services.metrics.bands import ISO_SIGMA_PER_CUTOFF
from services.metrics.mesostructure import correlation
from services.metrics.resample import _check_extent, _resample
from services.metrics.spectra import spectrum_distance

__all__ = ["SCAN_BAND_GOALS", "gaussian_bands", "scan_band_measures"]

SCAN_BAND_GOALS = {
    "low_corr": (0.995, None),
    "mid_corr": (0.90, None),
    "high_std_ratio": (0.9, 1.1),
    "spectrum_distance": (None, 0.10),
}


def _blur(a: np.ndarray, sigma: float) -> np.ndarray:
    k = 2 * int(np.ceil(4.0 * sigma)) + 1
    return cv2.GaussianBlur(a, (k, k), sigma, sigmaY=sigma, borderType=cv2.BORDER_REFLECT)


def gaussian_bands(
    h: Any, *, sigmas_px: tuple[float, float] = (8.0, 2.0)
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(low, mid, high)`` of ``h`` (float64) with ``low + mid + high == h``: ``low = G_s0 h``,
    ``mid = G_s1 h - low``, ``high = h - G_s1 h`` (Gaussians of sigma in pixels, s0 > s1)."""
    a = _map(h, "h")
    s0, s1 = (float(s) for s in sigmas_px)
    if not s0 > s1 > 0:
        raise ValueError(f"sigmas_px must be decreasing and positive, got {sigmas_px!r}")
    low = _blur(a, s0)
    g1 = _blur(a, s1)
    return low, g1 - low, a - g1


def scan_band_measures(
    output: Any,
    meso_b: Any,
    exemplar: Any,
    *,
    out_pixel_size_um: float,
    meso_pixel_size_um: float,
    exemplar_pixel_size_um: float,
    sigmas_px: tuple[float, float] = (8.0, 2.0),
    margin_px: int | None = None,
) -> dict:
    """Issue 14's measures of one synthesized map against its scan and exemplar.

    Parameters
    ----------
    output : (H, W) synthesized displacement B' (um) at ``out_pixel_size_um``.
    meso_b : the scan B (um) covering the same area at ``meso_pixel_size_um``.
    exemplar : the exemplar A' (um, whole band) at ``exemplar_pixel_size_um``.
    sigmas_px : the bands' Gaussian sigmas in output pixels (low, high edge).
    margin_px : border left out of the correlations (default 4 sigma of the low band).

    Returns
    -------
    dict: ``low_corr``, ``mid_corr`` (Pearson, output against the scan upsampled),
    ``high_std_ratio`` (std of the output's high band over the exemplar's), ``spectrum_distance``
    (``spectrum_distance`` of the two high bands from ``1 / cutoff_um`` up, where ``cutoff_um``
    is the ISO cut-off of the high band's sigma), ``mid_std_ratio`` (output's mid band over the
    scan's), ``high_cutoff_um`` and ``goals`` (``SCAN_BAND_GOALS`` met or not).

    Notes
    -----
    The scan is resampled by the measures' own Keys cubic (pixel X covers [X p, (X + 1) p)),
    the exemplar by their Gaussian when it is finer than the output. Cost: six Gaussian
    filterings of the output, two FFTs of the high bands.

    References
    ----------
    Graham et al. 2013, section 6 and Fig. 9 (mesostructure kept, microstructure measured).
    """
    out = _map(output, "output")
    b = _map(meso_b, "meso_b")
    ex = _map(exemplar, "exemplar")
    po = _pitch(out_pixel_size_um, "out_pixel_size_um")
    pb = _pitch(meso_pixel_size_um, "meso_pixel_size_um")
    pe = _pitch(exemplar_pixel_size_um, "exemplar_pixel_size_um")
    _check_extent(out.shape, po, b.shape, pb, "output and meso_b")
    ub = _resample(b, pb, po, out.shape)
    if abs(pe - po) > 1e-9 * po:
        shape = (round(ex.shape[0] * pe / po), round(ex.shape[1] * pe / po))
        ex = _resample(ex, pe, po, shape)
    lo_o, mid_o, hi_o = gaussian_bands(out, sigmas_px=sigmas_px)
    lo_b, mid_b, _ = gaussian_bands(ub, sigmas_px=sigmas_px)
    _, _, hi_e = gaussian_bands(ex, sigmas_px=sigmas_px)
    m = int(np.ceil(4.0 * sigmas_px[0])) if margin_px is None else int(margin_px)
    crop = (slice(m, out.shape[0] - m or None), slice(m, out.shape[1] - m or None))
    me = int(np.ceil(4.0 * sigmas_px[1]))
    ecrop = (slice(me, ex.shape[0] - me or None), slice(me, ex.shape[1] - me or None))
    cut = float(sigmas_px[1]) * po / ISO_SIGMA_PER_CUTOFF
    res = {
        "low_corr": correlation(lo_o[crop], lo_b[crop]),
        "mid_corr": correlation(mid_o[crop], mid_b[crop]),
        "mid_std_ratio": float(mid_o[crop].std() / max(mid_b[crop].std(), 1e-300)),
        "high_std_ratio": float(hi_o[crop].std() / max(hi_e[ecrop].std(), 1e-300)),
        "spectrum_distance": spectrum_distance(
            hi_o[crop], hi_e[ecrop], pixel_sizes=(po, po), cutoff_um=cut
        ),
        "high_cutoff_um": cut,
    }
    goals = {}
    for k, (lo, hi) in SCAN_BAND_GOALS.items():
        v = res[k]
        goals[k] = bool((lo is None or v >= lo) and (hi is None or v <= hi))
    res["goals"] = goals
    return res
