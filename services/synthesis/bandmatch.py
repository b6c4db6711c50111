"""Variance matching of the synthesized band, whole or per octave sub-band.

Parallel L2 correction favours the exemplar's shallower parts, so the output band is scaled
to the exemplar band's standard deviation (as the histogram matching of Kaspar et al. 2015):
one gain (``band_gain``, ``band_match = "std"``) or one per octave sub-band (``subbands``,
Gaussians of ``BAND_SIGMAS_PX`` output pixels; ``subband_gains`` from ``subband_stats``
sums, which add up over tiles; ``apply_subband_gains``), since the loss depends on frequency.
"""

from __future__ import annotations

import math

import numpy as np

from services.bands import gaussian_lowpass, gaussian_mix
from services.synthesis.exemplar import ExemplarPyramid
from services.synthesis.params import BAND_MARGIN_PX, BAND_SIGMAS_PX

__all__ = [
    "apply_subband_gains",
    "band_gain",
    "exemplar_subband_std",
    "subband_cov",
    "subband_gains",
    "subband_stats",
    "subband_std_of",
    "subbands",
]


def band_gain(band: np.ndarray, pyr: ExemplarPyramid, *, std: float | None = None) -> float:
    """Variance matching: the exemplar band's std over the synthesized band's (``std`` when
    given), limited to [0.5, 2] so a degenerate tile cannot blow up."""
    sd = float(np.std(band)) if std is None else float(std)
    if sd <= 1e-12:
        return 1.0
    return float(np.clip(pyr.hp_std / sd, 0.5, 2.0))


def subbands(band: np.ndarray, sigmas=BAND_SIGMAS_PX) -> list[np.ndarray]:
    """The band split into octave sub-bands, finest first: ``band - G_s0 band``,
    ``G_s0 band - G_s1 band``, ..., ``G_sK band`` (Gaussians of ``sigmas`` pixels, mirrored
    borders); they sum to the band."""
    b = np.asarray(band, dtype=np.float32)
    lows = [gaussian_lowpass(b, sg) for sg in sigmas]
    out = [b - lows[0]]
    out += [lows[i] - lows[i + 1] for i in range(len(lows) - 1)]
    out.append(lows[-1])
    return out


def subband_stats(band: np.ndarray, weight: np.ndarray | None = None, *, core=None) -> np.ndarray:
    """Weighted sums of the sub-bands (``subbands``) of ``band`` over ``core`` (y0, y1, x0, x1
    inside ``band``; the sub-bands are taken over all of ``band``, so a core
    ``BAND_MARGIN_PX`` inside its edges sees no border): a (K, K + 2) array whose row k holds
    the weights' sum, the sum of w b_k and the sums of w b_k b_l (l = 0..K-1). Sums of tiles
    add up to the whole region's."""
    subs = subbands(band)
    if core is not None:
        y0, y1, x0, x1 = core
        subs = [sb[y0:y1, x0:x1] for sb in subs]
    k = len(subs)
    v = np.stack([sb.ravel() for sb in subs]).astype(np.float64)
    w = np.ones(v.shape[1]) if weight is None else np.asarray(weight, np.float64).ravel()
    wv = v * w
    out = np.empty((k, k + 2))
    out[:, 0] = w.sum()
    out[:, 1] = wv.sum(axis=1)
    out[:, 2:] = wv @ v.T
    return out


def subband_cov(stats: np.ndarray) -> np.ndarray:
    """The sub-bands' (K, K) covariance from ``subband_stats`` sums."""
    st = np.asarray(stats, np.float64)
    n = max(float(st[0, 0]), 1e-300)
    m = st[:, 1] / n
    return st[:, 2:] / n - np.outer(m, m)


def subband_std_of(stats: np.ndarray) -> np.ndarray:
    return np.sqrt(np.maximum(np.diag(subband_cov(stats)), 0.0))


def exemplar_subband_std(pyr: ExemplarPyramid) -> np.ndarray:
    """The exemplar band's (A' at the output pitch) standard deviation in each sub-band, over
    its interior (as ``hp_std``)."""
    ex = pyr.levels[-1].ex
    r = pyr.levels[-1].r
    m = r + BAND_MARGIN_PX
    if min(ex.shape) <= 2 * m + 8:
        m = r
    subs = subbands(ex)
    return np.array([float(sb[m:-m, m:-m].std()) for sb in subs])


def subband_gains(stats: np.ndarray, ex_std, total_std: float) -> tuple[float, ...]:
    """Per-sub-band variance matching from the output band's ``subband_stats``: the
    exemplar's std over the output's in each sub-band (``ex_std``, 1 where the output has
    none), then one common factor so the whole band's std is ``total_std`` (the sub-bands
    overlap in frequency, so matching each alone leaves the total a few per cent off); each
    limited to [0.5, 2]."""
    cov = subband_cov(stats)
    so = np.sqrt(np.maximum(np.diag(cov), 0.0))
    se = np.asarray(ex_std, float)
    g = np.array([se[k] / so[k] if so[k] > 1e-12 else 1.0 for k in range(len(so))])
    g = np.clip(g, 0.5, 2.0)
    var = float(g @ cov @ g)
    if var > 1e-24 and total_std > 0:
        g = g * (total_std / math.sqrt(var))
    return tuple(float(v) for v in np.clip(g, 0.5, 2.0))


def apply_subband_gains(band: np.ndarray, gains, sigmas=BAND_SIGMAS_PX) -> np.ndarray:
    """``sum_k g_k subband_k(band)``, as the filter ``g_0 band + sum_k (g_{k+1} - g_k) G_sk
    band``; a pixel reads at most ``BAND_MARGIN_PX - 1`` pixels around it."""
    g = [float(v) for v in gains]
    if len(g) != len(sigmas) + 1:
        raise ValueError(f"{len(sigmas) + 1} sub-band gains expected, got {len(g)}")
    return gaussian_mix(band, g[0], [g[k + 1] - g[k] for k in range(len(sigmas))], sigmas)
