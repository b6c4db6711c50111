"""The guide B of the A/B term: the scan's band remapped to A's spectrum and histogram.

``scan_band`` is the scan's band, B - lowpass(B) at the cut-off (Graham et al. 2013, section 5).

Hertzmann et al. 2001 (section 3.4) remap luminance by mean and standard deviation; here the
scan's band is brought to A's radial spectrum by a short linear filter ``c0 + c1 G_0.6 +
c2 G_1.2`` fitted to ``sqrt(S_A / S_B)`` over ``GUIDE_BINS`` bins (``fit_guide_filter``,
``guide_edges``) and then to A's histogram on ``GUIDE_QUANTILES`` quantiles (``GuideMap``),
since a real scan's band is not A's kind of signal (Graham et al. 2013, section 5: A and B
high-passed at the same cut-off).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from services.bands import gaussian_lowpass, gaussian_mix, lowpass_transfer, sigma_for_cutoff
from services.synthesis.params import GUIDE_BINS, GUIDE_SIGMAS_PX

__all__ = [
    "GuideMap",
    "fit_guide_filter",
    "guide_edges",
    "guide_filter",
    "guide_noise_gain",
    "scan_band",
]


def scan_band(
    meso_b: np.ndarray,
    b_pitch_um: float,
    cutoff_um: float,
    *,
    b_origin: tuple[int, int] = (0, 0),
    b_full_shape: tuple[int, int] | None = None,
) -> np.ndarray:
    """The scan's high-pass band B - lowpass(B) at its own pitch (float32)."""
    b = np.asarray(meso_b, dtype=np.float32)
    return b - gaussian_lowpass(b, sigma_for_cutoff(cutoff_um, b_pitch_um))


def guide_filter(band: np.ndarray, coef) -> np.ndarray:
    """The guide's spectral filter ``c0 band + c1 G_0.6 band + c2 G_1.2 band`` (float32)."""
    return gaussian_mix(band, coef[0], coef[1:], GUIDE_SIGMAS_PX)


def _filter_response(fp: np.ndarray) -> np.ndarray:
    """The columns ``1, G_0.6(f), G_1.2(f)`` of the guide filter's transfer function at ``fp``
    cycles per scan pixel."""
    return np.stack(
        [np.ones_like(fp)] + [np.exp(-2.0 * np.pi**2 * sg**2 * fp**2) for sg in GUIDE_SIGMAS_PX],
        axis=1,
    )


def guide_edges(b_pitch_um: float, cutoff_um: float) -> np.ndarray:
    """Frequency bins (cycles/um) of the guide's spectral remapping: the scan's band."""
    return np.geomspace(0.8 / cutoff_um, 0.5 / b_pitch_um, GUIDE_BINS + 1)


@dataclass(eq=False)
class GuideMap:
    """How the scan's band becomes the guide B of the A/B term (the same for every tile).

    ``apply(band) = Q(c0 band + c1 G_0.6 band + c2 G_1.2 band)``: a short linear filter
    (Gaussians of ``GUIDE_SIGMAS_PX`` scan pixels) that gives the band A's radial spectrum,
    then ``Q``, the monotone map of the filtered band's quantiles over the region onto A's
    (histogram matching). It generalizes Hertzmann et al.'s luminance remapping (mean and
    standard deviation, section 3.4) to the spectrum and the histogram: on a real scan the
    band the guide comes from (4 to 2 scan pixels) has a different spectrum and a lighter-
    tailed histogram than A (the Lee Perry-Smith band is mostly 8-bit quantization terraces),
    and matching A's windows to such a guide selects against the exemplar's distinctive
    features (the nose's deep pores, the temples' cell scale) so the output loses them.
    """

    coef: tuple[float, ...]  # fitted over the band only; below 0.8 / cut-off it is not held
    qb: np.ndarray  # (GUIDE_QUANTILES,) quantiles of the filtered band over the region
    qa: np.ndarray  # (GUIDE_QUANTILES,) quantiles of A
    signal_gain: float = 1.0  # k, from the filtered band's signal fraction; see ``apply``

    def filtered(self, band: np.ndarray) -> np.ndarray:
        return guide_filter(band, self.coef)

    def apply(self, band: np.ndarray) -> np.ndarray:
        """``k Q(filter(band))``. ``Q`` gives the band A's histogram, noise included; where
        a share ``1 - f`` of the band's variance is the scan's noise, its signal keeps only
        ``sqrt(f)`` of A's amplitude, and the A/B term ``|N_A - N_B|^2`` then prefers
        exemplar windows that much shallower than the scan's (the energy ``|N_A|^2`` each
        candidate pays outweighs its correlation with a weakened B). ``k = 1 / sqrt(f)``
        would bring the signal back to A's amplitude; the synthesis takes part of that,
        ``k = f^(-e / 2)`` (``SynthesisParams.guide_signal``, ``ExemplarPyramid.
        guide_signal_gain``), since the term then follows the noise more too."""
        out = np.interp(self.filtered(band), self.qb, self.qa)
        if self.signal_gain != 1.0:
            out *= self.signal_gain
        return out.astype(np.float32)

    @property
    def gain(self) -> float:
        """An equivalent scalar gain for reports: A's spread over the filtered band's, between
        the 16th and 84th percentiles (one standard deviation either side for a Gaussian)."""
        n = len(self.qb) - 1
        i0, i1 = round(0.1587 * n), round(0.8413 * n)
        sb = float(self.qb[i1] - self.qb[i0])
        g = float(self.qa[i1] - self.qa[i0]) / sb if sb > 0 else 1.0
        return g * self.signal_gain

    def arrays(self, prefix: str = "guide_") -> dict[str, np.ndarray]:
        return {
            f"{prefix}coef": np.asarray(self.coef, np.float64),
            f"{prefix}qb": np.asarray(self.qb, np.float64),
            f"{prefix}qa": np.asarray(self.qa, np.float64),
            f"{prefix}signal_gain": np.asarray(self.signal_gain, np.float64),
        }

    @classmethod
    def from_arrays(cls, z, prefix: str = "guide_") -> GuideMap | None:
        if f"{prefix}coef" not in z:
            return None
        k = f"{prefix}signal_gain"
        return cls(
            tuple(float(v) for v in z[f"{prefix}coef"]),
            np.asarray(z[f"{prefix}qb"], np.float64),
            np.asarray(z[f"{prefix}qa"], np.float64),
            float(z[k]) if k in z else 1.0,  # a solution saved before session 18: none
        )


def guide_noise_gain(coef, b_pitch_um: float, cutoff_um: float, n: int = 256) -> float:
    """A white noise's variance in the filtered band over its variance per pixel: the mean of
    ``|(1 - G_cut(f)) h(f)|^2`` over the scan's frequency square (``h`` the guide filter
    ``coef``, ``G_cut`` the cut-off's Gaussian), from the transfer functions of the very
    kernels ``gaussian_lowpass`` applies (``services.bands.lowpass_transfer``), on an ``n x n``
    grid."""
    f = np.fft.fftfreq(n)  # cycles per scan pixel

    def transfer(sigma: float) -> np.ndarray:
        t = lowpass_transfer(sigma, f)
        return np.outer(t, t)

    hp = 1.0 - transfer(sigma_for_cutoff(cutoff_um, b_pitch_um))
    h = coef[0] + sum(
        c * transfer(sg) for c, sg in zip(coef[1:], GUIDE_SIGMAS_PX, strict=True)
    )
    return float(np.mean((hp * h) ** 2))


def _increasing(q: np.ndarray) -> np.ndarray:
    """Quantiles made strictly increasing (``np.interp`` needs it; ties come from flat maps)."""
    q = np.maximum.accumulate(np.asarray(q, np.float64))
    span = max(float(q[-1] - q[0]), 1e-6)
    return q + np.arange(q.size) * (span * 1e-9)


def fit_guide_filter(s_b: np.ndarray, s_a: np.ndarray, f: np.ndarray, b_pitch_um: float):
    """Coefficients of ``c0 + c1 G_0.6(f) + c2 G_1.2(f)`` closest (least squares over the bins)
    to ``sqrt(S_A / S_B)``; ``(1, 0, 0)`` where too few bins hold power or the fit is not
    positive over the band."""
    ok = np.isfinite(s_b) & np.isfinite(s_a) & (s_b > 0) & (s_a > 0)
    if ok.sum() < 4:
        return (1.0, 0.0, 0.0)
    h = np.sqrt(s_a[ok] / s_b[ok])
    h = h / h.mean()
    fp = f[ok] * b_pitch_um
    coef, *_ = np.linalg.lstsq(_filter_response(fp), h, rcond=None)
    gd = _filter_response(np.linspace(fp.min(), 0.5, 64))
    if not np.all(np.isfinite(coef)) or np.min(gd @ coef) <= 0.1 * h.min():
        return (1.0, 0.0, 0.0)
    return tuple(float(c) for c in coef)
