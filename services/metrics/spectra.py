"""Radially averaged power spectra in physical units and the log-spectrum distance between
two high-pass bands (SPEC section 8; Graham et al. 2013, section 6: spectral comparison of
synthesized and measured microstructure; Moisan 2011's periodic component)."""

from __future__ import annotations

from typing import Any

import numpy as np
import scipy.fft

from services.metrics._common import _map, _pitch

__all__ = ["radial_power_spectrum", "spectrum_distance"]

# Lowest frequency a spectrum is compared at: 16 cycles across the window. Lower rings hold
# too few frequency samples for a stable average (two independent realizations of one
# texture then differ by more than 0.03 in spectrum distance).
_MIN_CYCLES = 16.0


def _log_edges(f_lo: float, f_hi: float, n_bins: int) -> np.ndarray:
    return np.geomspace(f_lo, f_hi, n_bins + 1)


def _periodic_component(u: np.ndarray) -> np.ndarray:
    """Moisan's periodic component of ``u``: ``u`` minus the smooth image that carries its
    border discontinuities, so that its DFT has no leakage cross (Moisan 2011, eq. 9)."""
    m, n = u.shape
    v = np.zeros_like(u)
    d = u[-1, :] - u[0, :]
    v[0, :] += d
    v[-1, :] -= d
    d = u[:, -1] - u[:, 0]
    v[:, 0] += d
    v[:, -1] -= d
    q = np.arange(m)[:, None]
    r = np.arange(n // 2 + 1)[None, :]
    den = 2.0 * np.cos(2.0 * np.pi * q / m) + 2.0 * np.cos(2.0 * np.pi * r / n) - 4.0
    den[0, 0] = 1.0
    sh = scipy.fft.rfft2(v) / den
    sh[0, 0] = 0.0
    return u - scipy.fft.irfft2(sh, s=(m, n))


def radial_power_spectrum(
    h: Any,
    *,
    pixel_size_um: float,
    bin_edges: Any = None,
    n_bins: int = 16,
    window: str = "periodic",
) -> tuple[np.ndarray, np.ndarray]:
    """Radially averaged power spectral density of a height map, in physical units.

    Parameters
    ----------
    h : (H, W) array
        Height map in micrometres (its mean is removed).
    pixel_size_um : float
        Pixel pitch.
    bin_edges : 1-D array, optional
        Radial frequency bin edges in cycles/um. Default: ``n_bins`` log-spaced bins from
        16 cycles across the shorter side to the Nyquist frequency ``1 / (2 pitch)``.
    n_bins : int
        Number of default bins.
    window : {"periodic", "hann"}
        How the map's borders are made periodic: ``"periodic"`` takes Moisan's periodic
        component (no leakage, nearly independent frequency samples); ``"hann"`` multiplies
        by a 2-D Hann window (about 1.7 times noisier ring averages).

    Returns
    -------
    freqs : (n,) float64
        Geometric bin centres, cycles/um.
    psd : (n,) float64
        Mean PSD over each ring, um^2 / (cycles/um)^2 = um^4; NaN for an empty ring.

    Notes
    -----
    With z the periodic (or windowed, weights w) map and N = H W pixels,
    ``S(k) = |DFT(z)(k)|^2 p^2 / (N mean(w^2))`` so that the integral of S over the
    frequency plane is the variance of h: white noise of std s at pitch p has a flat
    S = s^2 p^2, and the same surface sampled at two pitches has the same S where both
    resolve it. Frequencies ``f = sqrt(fx^2 + fy^2)``, ``fx = k / (W p)``. Cost: two FFTs.

    References
    ----------
    L. Moisan, "Periodic plus Smooth Image Decomposition", J. Math. Imaging Vis. 39, 2011.

    Examples
    --------
    >>> import numpy as np
    >>> h = np.random.default_rng(0).standard_normal((256, 256))
    >>> f, s = radial_power_spectrum(h, pixel_size_um=2.0)
    >>> bool(abs(np.nanmean(s) / 4.0 - 1) < 0.05)
    True
    """
    a = _map(h, "h")
    p = _pitch(pixel_size_um, "pixel_size_um")
    ny, nx = a.shape
    if bin_edges is None:
        f_lo = _MIN_CYCLES / (min(ny, nx) * p)
        f_hi = 0.5 / p
        if not f_lo < f_hi:
            raise ValueError(
                f"h of shape {a.shape} is too small for a radial spectrum (needs > 32 px)"
            )
        edges = _log_edges(f_lo, f_hi, int(n_bins))
    else:
        edges = np.asarray(bin_edges, dtype=np.float64)
        if edges.ndim != 1 or edges.size < 2 or np.any(np.diff(edges) <= 0) or edges[0] < 0:
            raise ValueError(
                "bin_edges must be an increasing 1-D array of at least 2 frequencies >= 0"
            )
    z = a - a.mean()
    if window == "periodic":
        z = _periodic_component(z)
        wnorm = 1.0
    elif window == "hann":
        win = np.outer(np.hanning(ny), np.hanning(nx))
        z = z * win
        wnorm = float(np.mean(win * win))
    else:
        raise ValueError(f"window must be 'periodic' or 'hann', got {window!r}")
    spec = scipy.fft.rfft2(z)
    power = (spec.real**2 + spec.imag**2) * (p * p) / (a.size * wnorm)
    fy = np.fft.fftfreq(ny, d=p)
    fx = np.fft.rfftfreq(nx, d=p)
    f = np.hypot(fy[:, None], fx[None, :])
    # rfft2 keeps half the plane: interior columns stand for two frequencies (+/- fx).
    weight = np.full(fx.shape, 2.0)
    weight[0] = 1.0
    if nx % 2 == 0:
        weight[-1] = 1.0
    weight = np.broadcast_to(weight[None, :], f.shape)
    k = np.digitize(f.ravel(), edges) - 1
    ok = (k >= 0) & (k < edges.size - 1)
    nb = edges.size - 1
    wsum = np.bincount(k[ok], weights=weight.ravel()[ok], minlength=nb)
    psum = np.bincount(k[ok], weights=(power * weight).ravel()[ok], minlength=nb)
    psd = np.full(nb, np.nan)
    np.divide(psum, wsum, out=psd, where=wsum > 0)
    centres = np.sqrt(edges[:-1] * edges[1:]) if edges[0] > 0 else 0.5 * (edges[:-1] + edges[1:])
    return centres, psd


def _spectrum_band(shapes, pitches, cutoff_um, f_min, f_max, nyquist_fraction):
    lo = max(_MIN_CYCLES / (min(s) * p) for s, p in zip(shapes, pitches))
    if cutoff_um is not None:
        lo = max(lo, 1.0 / _pitch(cutoff_um, "cutoff_um"))
    if f_min is not None:
        lo = max(lo, float(f_min))
    if not 0 < nyquist_fraction <= 1:
        raise ValueError(f"nyquist_fraction must be in (0, 1], got {nyquist_fraction}")
    hi = nyquist_fraction * min(0.5 / p for p in pitches)
    if f_max is not None:
        hi = min(hi, float(f_max))
    if not lo < hi:
        raise ValueError(
            f"no common frequency band: from {lo:.4g} to {hi:.4g} cycles/um "
            "(maps too small for the cut-off, or pitches too different)"
        )
    return lo, hi


def spectrum_distance(
    out_hp: Any,
    ex_hp: Any,
    *,
    pixel_sizes: tuple[float, float],
    cutoff_um: float | None = None,
    f_min: float | None = None,
    f_max: float | None = None,
    nyquist_fraction: float = 0.8,
    n_bins: int = 16,
    amplitude_invariant: bool = False,
    return_details: bool = False,
) -> Any:
    """Distance between the radially averaged log power spectra of two high-pass bands.

    Parameters
    ----------
    out_hp, ex_hp : (H, W) arrays
        High-pass bands (micrometres) of the output and of the exemplar; shapes may differ.
    pixel_sizes : (float, float)
        Their pitches ``(output, exemplar)`` in micrometres.
    cutoff_um : float, optional
        The high-pass cut-off: frequencies below ``1 / cutoff_um`` are not compared.
    f_min, f_max : float, optional
        Further limits of the compared band, cycles/um.
    nyquist_fraction : float
        The band ends at this fraction of the lower of the two Nyquist frequencies (0.8: the
        top of the band is where resampling filters roll off, which is not texture).
    n_bins : int
        Log-spaced frequency bins over the band (equal weight per octave).
    amplitude_invariant : bool
        Subtract the mean log difference first: compares spectral shape only.
    return_details : bool
        Return a dict (``distance``, ``freqs``, ``log10_psd_out``, ``log10_psd_ex``,
        ``f_range``) instead of the number.

    Returns
    -------
    float
        ``D = sqrt(mean_k (log10 S_out(f_k) - log10 S_ex(f_k))^2)`` over the bins k with
        power in both. 0 for identical statistics; a band scaled by 2 gives log10 4 = 0.602;
        the goal for a good synthesis is D <= 0.10 (a 26 % RMS power, 12 % amplitude
        mismatch).

    Notes
    -----
    S is the PSD in physical units (``radial_power_spectrum``, Moisan's periodic component),
    so maps at different pitches compare directly over the frequencies both resolve: from
    max(1 / cutoff, 16 cycles across the smaller window) to ``nyquist_fraction`` x the lower
    Nyquist frequency. The estimate's own noise floor (two independent realizations of one
    stationary texture) is about 0.02 to 0.04 for 256 to 1024 pixel windows.

    References
    ----------
    SPEC section 8; Graham et al. 2013, section 6 (spectral comparison of synthesized and
    measured microstructure).

    Examples
    --------
    >>> import numpy as np
    >>> a = np.random.default_rng(1).standard_normal((128, 128))
    >>> round(spectrum_distance(a, 2 * a, pixel_sizes=(7.0, 7.0)), 3)
    0.602
    """
    a, b = _map(out_hp, "out_hp"), _map(ex_hp, "ex_hp")
    try:
        pa, pb = (float(v) for v in pixel_sizes)
    except (TypeError, ValueError):
        raise ValueError(
            f"pixel_sizes must be two pitches (output, exemplar), got {pixel_sizes!r}"
        ) from None
    pa, pb = _pitch(pa, "pixel_sizes[0]"), _pitch(pb, "pixel_sizes[1]")
    if int(n_bins) < 2:
        raise ValueError(f"n_bins must be >= 2, got {n_bins}")
    lo, hi = _spectrum_band((a.shape, b.shape), (pa, pb), cutoff_um, f_min, f_max, nyquist_fraction)
    edges = _log_edges(lo, hi, int(n_bins))
    f, sa = radial_power_spectrum(a, pixel_size_um=pa, bin_edges=edges)
    _, sb = radial_power_spectrum(b, pixel_size_um=pb, bin_edges=edges)
    ok = np.isfinite(sa) & np.isfinite(sb) & (sa > 0) & (sb > 0)
    if ok.sum() < 2:
        raise ValueError("fewer than two frequency bins hold power in both maps")
    la, lb = np.log10(sa[ok]), np.log10(sb[ok])
    d = la - lb
    if amplitude_invariant:
        d = d - d.mean()
    dist = float(np.sqrt(np.mean(d * d)))
    if not return_details:
        return dist
    return {
        "distance": dist,
        "freqs": f[ok],
        "log10_psd_out": la,
        "log10_psd_ex": lb,
        "f_range": (lo, hi),
    }
