"""Height statistics of a band: the standard deviation ratio, the RMS slope and the ISO
25178-2 areal parameters (Sq, Sdq, Ssk, Sku, Sal, Str)."""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import scipy.fft
import scipy.ndimage as ndi

from services.metrics._common import _map, _mask, _pitch, _sel

__all__ = ["band_std_ratio", "rms_slope", "surface_stats"]


def band_std_ratio(out_hp: Any, ex_hp: Any, *, mask: Any = None) -> float:
    """``std(out_hp) / std(ex_hp)`` (goal 0.9 to 1.1 at the same pitch); mask on ``out_hp``."""
    a, b = _map(out_hp, "out_hp"), _map(ex_hp, "ex_hp")
    m = _mask(mask, a.shape)
    sb = float(np.std(b))
    return float(np.std(_sel(a, m))) / sb if sb > 0 else float("nan")


def rms_slope(h: Any, *, pixel_size_um: float) -> float:
    """RMS surface slope ``sqrt(mean |grad h|^2)`` in um/um (ISO 25178-2 Sdq).

    Notes
    -----
    Forward differences, each direction averaged over its own differences:
    ``Sdq = sqrt(mean((dh/dx)^2) + mean((dh/dy)^2))`` with ``dh/dx = (h[:, j+1] - h[:, j]) / p``.
    The RMS slope sets the width of the specular lobe (Beckmann m is the RMS slope of the
    facets). It depends on the pitch: compare maps at the same pitch.

    Examples
    --------
    >>> import numpy as np
    >>> x = np.arange(64) * 1.0
    >>> round(rms_slope(np.tile(0.5 * x, (4, 1)), pixel_size_um=1.0), 3)
    0.5
    """
    a = _map(h, "h")
    p = _pitch(pixel_size_um, "pixel_size_um")
    dx = np.diff(a, axis=1) / p
    dy = np.diff(a, axis=0) / p
    return float(np.sqrt(np.mean(dx * dx) + np.mean(dy * dy)))


def _acf(z: np.ndarray) -> np.ndarray:
    """Unbiased linear autocorrelation, lags -(n-1)..(n-1), zero lag at the centre."""
    ny, nx = z.shape
    sy, sx = (
        scipy.fft.next_fast_len(2 * ny - 1, real=True),
        scipy.fft.next_fast_len(2 * nx - 1, real=True),
    )
    f = scipy.fft.rfft2(z, s=(sy, sx))
    raw = scipy.fft.irfft2(f.real**2 + f.imag**2, s=(sy, sx))
    raw = np.roll(raw, (ny - 1, nx - 1), axis=(0, 1))[: 2 * ny - 1, : 2 * nx - 1]
    ly = ny - np.abs(np.arange(-(ny - 1), ny))
    lx = nx - np.abs(np.arange(-(nx - 1), nx))
    return raw / np.outer(ly, lx)


def _decay_lengths(acf: np.ndarray, s: float, n_angles: int = 360) -> tuple[float, float, bool]:
    """Shortest and longest lag (pixels) at which the ACF first falls below s ACF(0)."""
    cy, cx = (acf.shape[0] - 1) // 2, (acf.shape[1] - 1) // 2
    thr = s * acf[cy, cx]
    theta = np.arange(n_angles) * (math.pi / n_angles)  # the ACF is point-symmetric
    rmax = float(min(cy, cx))
    r = np.arange(0.0, rmax + 1e-9, 0.25)
    yy = cy - np.sin(theta)[:, None] * r[None, :]
    xx = cx + np.cos(theta)[:, None] * r[None, :]
    v = ndi.map_coordinates(acf, [yy.ravel(), xx.ravel()], order=1).reshape(yy.shape)
    below = v < thr
    crossed = below.any(axis=1)
    first = np.argmax(below, axis=1)
    lengths = np.full(n_angles, np.nan)
    i = np.nonzero(crossed)[0]
    j = first[i]
    v0, v1 = v[i, j - 1], v[i, j]
    t = (v0 - thr) / np.where(v0 != v1, v0 - v1, 1.0)
    lengths[i] = r[j - 1] + t * (r[j] - r[j - 1])
    if not crossed.any():
        return float("nan"), float("nan"), False
    return float(np.nanmin(lengths)), float(np.nanmax(lengths)), bool(crossed.all())


def surface_stats(
    h: Any, *, pixel_size_um: float, s: float = 0.2, max_acf_size: int = 1024
) -> dict[str, float]:
    """ISO 25178-2 areal parameters of a height map: Sq, Sdq, Ssk, Sku, Sal, Str.

    Parameters
    ----------
    h : (H, W) array
        Height map in micrometres; only its mean is removed (form removal, if any, is the
        caller's: pass a high-pass band).
    pixel_size_um : float
        Pixel pitch.
    s : float
        Autocorrelation threshold for Sal and Str (0.2 in the standard).
    max_acf_size : int
        Sal and Str are computed on the central crop of at most this many pixels a side
        (the autocorrelation costs an FFT of twice the size).

    Returns
    -------
    dict
        ``Sq`` (um), ``Sdq`` (um/um, = ``rms_slope``), ``Ssk``, ``Sku``, ``Sal`` (um),
        ``Str`` (0..1, 1 = isotropic); Sal and Str are NaN where the autocorrelation does not
        fall below ``s`` within the field in some direction (the field is too small).

    Notes
    -----
    With z = h - mean h: ``Sq = sqrt(mean z^2)``, ``Ssk = mean z^3 / Sq^3``,
    ``Sku = mean z^4 / Sq^4``, ``Sdq`` as in ``rms_slope``. The autocorrelation is the
    unbiased linear estimate ``R(t) = sum z(x) z(x + t) / (overlap count)`` (zero-padded
    FFT); along 360 directions the lag where R first falls below ``s R(0)`` is found
    (bilinear samples every 1/4 pixel); ``Sal`` is the shortest such lag, ``Str`` the
    shortest over the longest. These follow surfalize (https://github.com/fredericjs/surfalize)
    and agree with it to within a few per cent (tests/test_metrics.py).

    References
    ----------
    ISO 25178-2:2012, sections 4.1.2-4.1.4 (Sq, Ssk, Sku), 4.2.1-4.2.2 (Sal, Str), 4.3.2 (Sdq).

    Examples
    --------
    >>> import numpy as np
    >>> x = np.arange(200) * 2.0
    >>> st = surface_stats(np.tile(3.0 * np.sin(2 * np.pi * x / 40.0), (16, 1)), pixel_size_um=2.0)
    >>> round(st["Sq"], 3)
    2.121
    """
    a = _map(h, "h")
    p = _pitch(pixel_size_um, "pixel_size_um")
    if not 0 < s < 1:
        raise ValueError(f"s must be in (0, 1), got {s}")
    z = a - a.mean()
    sq = float(np.sqrt(np.mean(z * z)))
    if sq > 0:
        z2 = z * z
        ssk = float(np.mean(z2 * z) / sq**3)
        sku = float(np.mean(z2 * z2) / sq**4)
    else:
        ssk = sku = float("nan")
    out = {"Sq": sq, "Sdq": rms_slope(a, pixel_size_um=p), "Ssk": ssk, "Sku": sku}
    n = int(max_acf_size)
    if n < 16:
        raise ValueError(f"max_acf_size must be >= 16, got {max_acf_size}")
    y0, x0 = max(0, (a.shape[0] - n) // 2), max(0, (a.shape[1] - n) // 2)
    crop = z[y0 : y0 + n, x0 : x0 + n]
    crop = crop - crop.mean()
    if sq > 0:
        shortest, longest, defined = _decay_lengths(_acf(crop), s)
    else:
        shortest, longest, defined = float("nan"), float("nan"), False
    out["Sal"] = shortest * p
    out["Str"] = shortest / longest if defined and longest > 0 else float("nan")
    return out
