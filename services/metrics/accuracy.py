"""Measurement accuracy: angular error of normals, height RMSE, relative parameter error
(SPEC section 8)."""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np

from services.metrics._common import _map, _mask, _sel

__all__ = [
    "angular_error_deg",
    "height_rmse",
    "mean_angular_error_deg",
    "relative_parameter_error",
]


def _normals(n: Any, name: str) -> np.ndarray:
    a = np.asarray(n, dtype=np.float64)
    if a.ndim < 1 or a.shape[-1] != 3:
        raise ValueError(f"{name} must have 3 components on its last axis, got shape {a.shape}")
    return a


def angular_error_deg(n_est: Any, n_gt: Any, mask: Any = None) -> np.ndarray:
    """Per-pixel angle in degrees between two normal fields (..., 3); normalized first.

    ``angle = atan2(|a x b|, a . b)`` (accurate near 0 and 180 degrees); NaN where either
    vector is zero or not finite. With ``mask`` (a boolean array of the fields' leading shape)
    only the masked pixels' angles are returned, as a 1-D array.
    """
    a, b = _normals(n_est, "n_est"), _normals(n_gt, "n_gt")
    if a.shape != b.shape:
        raise ValueError(f"n_est and n_gt must have the same shape, got {a.shape} and {b.shape}")
    na = np.linalg.norm(a, axis=-1)
    nb = np.linalg.norm(b, axis=-1)
    ok = np.isfinite(na) & np.isfinite(nb) & (na > 0) & (nb > 0)
    with np.errstate(invalid="ignore", divide="ignore"):
        ua = a / na[..., None]
        ub = b / nb[..., None]
        ang = np.degrees(
            np.arctan2(np.linalg.norm(np.cross(ua, ub), axis=-1), np.sum(ua * ub, axis=-1))
        )
    ang = np.where(ok, ang, np.nan)
    return ang if mask is None else ang[np.asarray(mask, dtype=bool)]


def mean_angular_error_deg(n_est: Any, n_gt: Any, mask: Any = None) -> float:
    """Mean angular error of normals in degrees (SPEC section 8).

    Parameters
    ----------
    n_est, n_gt : (..., 3) arrays
        Estimated and ground-truth normals (need not be unit length).
    mask : (...) bool array, optional
        Pixels evaluated. Without it, pixels where either normal is zero or not finite (the
        background of DiLiGenT's ground truth) are left out; with it, every masked pixel
        must hold two valid normals.

    Returns
    -------
    float
        ``mean(atan2(|n_e x n_g|, n_e . n_g))`` in degrees.

    Examples
    --------
    >>> import numpy as np
    >>> t = np.radians(10.0)
    >>> round(mean_angular_error_deg([[0, 0, 1.0]], [[np.sin(t), 0, np.cos(t)]]), 6)
    10.0
    """
    ang = angular_error_deg(n_est, n_gt)
    valid = np.isfinite(ang)
    if mask is None:
        if not valid.any():
            raise ValueError("no pixel holds two valid normals")
        return float(ang[valid].mean())
    m = _mask(mask, ang.shape)
    bad = int((m & ~valid).sum())
    if bad:
        raise ValueError(f"{bad} masked pixels hold a zero or non-finite normal")
    return float(ang[m].mean())


def height_rmse(h_est: Any, h_gt: Any, *, mask: Any = None, remove_mean: bool = True) -> float:
    """RMSE between two height maps (same units), after removing the mean offset.

    Integrated heights are defined up to a constant, so by default the mean difference over
    the mask is removed: ``sqrt(mean((d - mean d)^2))`` with ``d = h_est - h_gt``.
    """
    a, b = _map(h_est, "h_est"), _map(h_gt, "h_gt")
    if a.shape != b.shape:
        raise ValueError(f"h_est and h_gt must have the same shape, got {a.shape} and {b.shape}")
    d = _sel(a - b, _mask(mask, a.shape))
    if remove_mean:
        d = d - d.mean()
    return float(np.sqrt(np.mean(d * d)))


def relative_parameter_error(estimate: Any, truth: Any) -> Any:
    """Relative error ``|estimate - truth| / |truth|`` of parameters (e.g. BRDF lobes).

    Scalars give a float, arrays an array of the same shape, mappings (and lists of them,
    such as ``brdf.json`` lobes) a structure of the same keys.

    Examples
    --------
    >>> err = relative_parameter_error({"m": 0.165, "weight": 0.88}, {"m": 0.15, "weight": 0.88})
    >>> {k: round(v, 6) for k, v in err.items()}
    {'m': 0.1, 'weight': 0.0}
    """
    if isinstance(truth, Mapping):
        if not isinstance(estimate, Mapping):
            raise TypeError("estimate must be a mapping like truth")
        missing = set(truth) - set(estimate)
        if missing:
            raise ValueError(f"estimate lacks parameters {sorted(missing)}")
        return {k: relative_parameter_error(estimate[k], truth[k]) for k in truth}
    if isinstance(truth, (list, tuple)) and truth and isinstance(truth[0], Mapping):
        if not isinstance(estimate, (list, tuple)) or len(estimate) != len(truth):
            raise ValueError("estimate must be a list of the same length as truth")
        return [relative_parameter_error(e, t) for e, t in zip(estimate, truth)]
    e = np.asarray(estimate, dtype=np.float64)
    t = np.asarray(truth, dtype=np.float64)
    if np.any(t == 0):
        raise ValueError("truth has a zero parameter: the relative error is undefined")
    r = np.abs(e - t) / np.abs(t)
    return float(r) if r.ndim == 0 else r
