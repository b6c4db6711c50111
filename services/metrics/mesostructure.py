"""Mesostructure preservation: the output's low-pass band against the scan's (Graham et al.
2013, section 5: B's low frequencies are kept; SPEC section 8)."""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from services.metrics._common import _map, _mask, _pitch, _sel
from services.metrics.bands import lowpass
from services.metrics.resample import _check_extent, _resample

__all__ = ["correlation", "mesostructure_preservation"]


def correlation(a: Any, b: Any, *, mask: Any = None) -> float:
    """Pearson correlation of two maps of the same shape (over ``mask`` where given).

    ``corr = sum((a - mean a)(b - mean b)) / sqrt(sum (a - mean a)^2 sum (b - mean b)^2)``;
    NaN where either is constant.
    """
    x, y = _map(a, "a"), _map(b, "b")
    if x.shape != y.shape:
        raise ValueError(f"a and b must have the same shape, got {x.shape} and {y.shape}")
    m = _mask(mask, x.shape)
    x, y = _sel(x, m), _sel(y, m)
    x, y = x - x.mean(), y - y.mean()
    den = math.sqrt(float(x @ x) * float(y @ y))
    return float(x @ y) / den if den > 0 else float("nan")


def mesostructure_preservation(
    output: Any,
    meso_b: Any,
    *,
    out_pixel_size_um: float,
    meso_pixel_size_um: float,
    cutoff_um: float,
    mask: Any = None,
    grid: str = "output",
) -> dict[str, float]:
    """How well the output keeps the scan's mesostructure: its low-pass band against B's.

    Parameters
    ----------
    output : (H, W) array
        Synthesized displacement B' in micrometres.
    meso_b : (h, w) array
        The scan's mesostructure B in micrometres, covering the same area as ``output``.
    out_pixel_size_um, meso_pixel_size_um : float
        Pitches of ``output`` and ``meso_b``.
    cutoff_um : float
        Cut-off of the low-pass band compared (see ``lowpass``).
    mask : (H, W) bool array, optional
        Pixels compared, on the grid chosen by ``grid`` (``output``'s or ``meso_b``'s shape).
    grid : {"output", "meso"}
        ``"output"``: B upsampled (Keys cubic) to the output grid, as in the definition.
        ``"meso"``: the output downsampled (Gaussian, sigma half a scan pixel) to B's grid:
        nearly the same numbers for cut-offs of a few scan pixels or more, 1/scale^2 of the
        memory (use it for 16K outputs).

    Returns
    -------
    dict
        ``rmse_um``, ``band_std_um`` (std of B's low band), ``rmse_rel`` = rmse_um /
        band_std_um (0 is perfect), ``rmse_rel_floor`` (the rmse_rel of an output that is
        exactly ``lowpass(B)``: what keeping B's low band by construction leaves, since
        ``L(L(B)) != L(B)`` in the transition band), ``corr`` (Pearson, goal >= 0.99),
        ``cutoff_um``, ``grid``.

    Notes
    -----
    With L the low-pass at ``cutoff_um`` and U the resampling to the compared grid:
    ``rmse_rel = sqrt(mean((L(B') - L(U B))^2)) / std(L(U B))`` and ``corr = pearson(L(B'),
    L(U B))``. Cost: two Gaussian filters and one resampling on the compared grid.

    References
    ----------
    Graham et al. 2013, section 5 (B's low frequencies are kept); SPEC section 8.
    """
    p_out = _pitch(out_pixel_size_um, "out_pixel_size_um")
    p_b = _pitch(meso_pixel_size_um, "meso_pixel_size_um")
    out = np.asarray(output)
    b = _map(meso_b, "meso_b")
    if out.ndim != 2:
        raise ValueError(f"output must be a 2-D (H, W) map, got shape {out.shape}")
    if not np.all(np.isfinite(out)):
        raise ValueError("output contains NaN or Inf")
    _check_extent(out.shape, p_out, b.shape, p_b, "output and meso_b")
    if grid == "output":
        a = np.asarray(out, dtype=np.float64)
        ref = _resample(b, p_b, p_out, a.shape) if (b.shape != a.shape or p_b != p_out) else b
        pitch = p_out
    elif grid == "meso":
        a = _resample(out, p_out, p_b, b.shape) if (b.shape != out.shape or p_b != p_out) else out
        a = np.asarray(a, dtype=np.float64)
        ref = b
        pitch = p_b
    else:
        raise ValueError(f"grid must be 'output' or 'meso', got {grid!r}")
    m = _mask(mask, a.shape)
    la = lowpass(a, pixel_size_um=pitch, cutoff_um=cutoff_um)
    lb = lowpass(ref, pixel_size_um=pitch, cutoff_um=cutoff_um)
    d = _sel(la - lb, m)
    rmse = float(np.sqrt(np.mean(d * d)))
    std_b = float(np.std(_sel(lb, m)))
    # An output built as L(B) + band has L(B') = L(L(B)) + L(band): even with no band its
    # low-pass differs from L(B) by L(1 - L)(B), in the transition band. That is the floor.
    f = _sel(lowpass(lb, pixel_size_um=pitch, cutoff_um=cutoff_um) - lb, m)
    floor = float(np.sqrt(np.mean(f * f)))
    return {
        "cutoff_um": float(cutoff_um),
        "grid": grid,
        "rmse_um": rmse,
        "band_std_um": std_b,
        "rmse_rel": rmse / std_b if std_b > 0 else float("nan"),
        "rmse_rel_floor": floor / std_b if std_b > 0 else float("nan"),
        "corr": correlation(la, lb, mask=m),
    }
