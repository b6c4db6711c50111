"""Axis-aligned gradient energy of a height map's detail band (issue 17, item 2).

Quantization terraces of an 8-bit map and the 8 x 8 blocks of a JPEG source leave steps
along the pixel grid: the gradient of the detail band then points along x or y far more often
than on skin, whose detail is isotropic. ``axis_energy`` is the fraction of the detail band's
gradient energy whose direction lies within ``tolerance_deg`` of the x or y axis. An isotropic
surface gives ``4 * 2 * tolerance_deg / 360`` (0.111 at 5 degrees).

The filters are this module's own (SciPy Gaussians), like the rest of ``services.metrics``.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from scipy import ndimage as ndi

from services.metrics._common import _map, _mask

__all__ = ["ISOTROPIC_AXIS_ENERGY", "axis_energy", "isotropic_axis_energy"]


def isotropic_axis_energy(tolerance_deg: float = 5.0) -> float:
    """The value of ``axis_energy`` for an isotropic surface: ``8 * tolerance_deg / 360``."""
    return 8.0 * float(tolerance_deg) / 360.0


ISOTROPIC_AXIS_ENERGY = isotropic_axis_energy(5.0)


def axis_energy(
    height: Any,
    *,
    detail_sigma_px: float = 8.0,
    gradient_sigma_px: float = 1.0,
    tolerance_deg: float = 5.0,
    aspect: float = 1.0,
    axis: str = "both",
    mask: Any = None,
) -> float:
    """Fraction of the detail band's gradient energy within ``tolerance_deg`` of an axis.

    Parameters
    ----------
    height : (H, W) array
        A height map (any units: the measure is a ratio).
    detail_sigma_px : float
        The detail band is ``height - G(height, detail_sigma_px)`` (Gaussian high-pass).
    gradient_sigma_px : float
        Gradients are Gaussian derivatives at this scale (an isotropic filter: it adds no
        preferred direction of its own; 1 pixel keeps the steps of a terrace sharp).
    tolerance_deg : float
        Half-width of the angular window around each of the four axis directions (0..45).
    aspect : float
        Surface length of a pixel step along x over that along y. A scan's texture space is
        not isotropic (the Lee Perry-Smith cheek's texels are about 1.5 times longer along x
        than along y on the face), so an isotropic skin surface has anisotropic gradients in
        texture space; ``aspect`` measures them per unit of surface length instead
        (``g_x / aspect``). 1 measures in pixels.
    axis : {"both", "x", "y"}
        Count the gradients near both axes, or only those along x (edges running down the
        columns: JPEG block borders, terraces' vertical runs) or only along y (horizontal edges,
        also the forehead's horizontal wrinkles). "x" and "y" add up to "both"; each is half
        the isotropic value on isotropic detail.
    mask : (H, W) bool, optional
        Pixels that count (gradients are computed on the whole map first).

    Returns
    -------
    float
        ``sum |g|^2 [angle(g) within tolerance of 0, 90, 180 or 270 deg] / sum |g|^2``;
        ``isotropic_axis_energy(tolerance_deg)`` (0.111 at 5 degrees) for isotropic detail,
        1 for a map of axis-aligned steps only.

    Notes
    -----
    O(H W) with separable Gaussians (reflecting borders). Issue 17 measured 0.322 on a cheek
    crop of the Lee Perry-Smith scan upsampled to 16K, 0.101 on the cheek exemplar; the goal
    for a reconstructed mesostructure is at most 0.122 (1.1 x isotropic).

    Examples
    --------
    >>> y, x = np.mgrid[0:64, 0:64]
    >>> round(axis_energy(np.floor(x / 5.0)), 3)  # vertical terraces only
    1.0
    """
    h = _map(height, "height")
    for name, v in (("detail_sigma_px", detail_sigma_px), ("gradient_sigma_px", gradient_sigma_px)):
        if not (np.isfinite(v) and v > 0):
            raise ValueError(f"{name} must be a positive number of pixels, got {v!r}")
    if not (np.isfinite(tolerance_deg) and 0 < tolerance_deg < 45):
        raise ValueError(f"tolerance_deg must be in (0, 45), got {tolerance_deg!r}")
    m = _mask(mask, h.shape)
    band = h - ndi.gaussian_filter(h, float(detail_sigma_px), mode="reflect")
    s = float(gradient_sigma_px)
    if not (np.isfinite(aspect) and aspect > 0):
        raise ValueError(f"aspect must be a positive number, got {aspect!r}")
    gx = ndi.gaussian_filter(band, s, order=(0, 1), mode="reflect") / float(aspect)
    gy = ndi.gaussian_filter(band, s, order=(1, 0), mode="reflect")
    e = gx * gx + gy * gy
    # Angle folded into [0, 45]: the distance of the direction to the nearest axis.
    a = np.degrees(np.arctan2(np.abs(gy), np.abs(gx)))
    if axis == "both":
        near = np.minimum(a, 90.0 - a) <= float(tolerance_deg)
    elif axis == "x":
        near = a <= float(tolerance_deg)
    elif axis == "y":
        near = a >= 90.0 - float(tolerance_deg)
    else:
        raise ValueError(f"axis must be 'both', 'x' or 'y', got {axis!r}")
    if m is not None:
        e, near = e[m], near[m]
    total = float(e.sum())
    if total <= 0:
        raise ValueError("height has no detail: the detail band's gradient is zero")
    return float(e[near].sum() / total)
