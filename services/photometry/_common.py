"""Shared helpers of :mod:`services.photometry`: grey conversion (Rec. 601 luma), unit
vectors, angular error, the dtype policy (float32 in, float32 out; else float64)."""

from __future__ import annotations

import numpy as np

from services.metrics.accuracy import angular_error_deg as _metric_angle

LUMA = np.array([0.2989, 0.5870, 0.1140])  # Rec. 601, as MATLAB's rgb2gray
_EPS = 1e-12


# ----------------------------------------------------------------------------- helpers


def _float_dtype(*arrays: np.ndarray) -> type:
    return np.float32 if all(np.asarray(a).dtype == np.float32 for a in arrays) else np.float64


def to_grey(image: np.ndarray) -> np.ndarray:
    """Collapse a trailing RGB axis with Rec. 601 luma weights (no-op on single channel).

    ``(..., H, W, 3) -> (..., H, W)``; a trailing axis of 1 is squeezed. Linear data stay
    linear (the weights are applied to linear values, as DiLiGenT's evaluation does).
    """
    a = np.asarray(image)
    if a.ndim >= 3 and a.shape[-1] == 3:
        return (a @ LUMA.astype(a.dtype if a.dtype == np.float32 else np.float64)).astype(
            _float_dtype(a)
        )
    if a.ndim >= 3 and a.shape[-1] == 1:
        return a[..., 0]
    return a


def normalize(v: np.ndarray, axis: int = -1) -> np.ndarray:
    """Unit vectors along ``axis``; zero vectors become (0, 0, 1)."""
    v = np.asarray(v)
    n = np.linalg.norm(v, axis=axis, keepdims=True)
    out = v / np.maximum(n, _EPS)
    bad = (n[..., 0] if axis in (-1, v.ndim - 1) else np.squeeze(n, axis)) < _EPS
    if np.any(bad):
        out[bad] = np.array([0.0, 0.0, 1.0], dtype=out.dtype)
    return out


def angular_error_deg(a: np.ndarray, b: np.ndarray, mask: np.ndarray | None = None) -> np.ndarray:
    """Angle in degrees between two normal maps (H, W, 3); only ``mask`` pixels if given.

    The photometry's convention for zero vectors (``normalize``: they count as +z) applied to
    both maps, then the one angle formula of the project (``services.metrics.angular_error_deg``,
    atan2 of the cross and dot products, accurate near 0 degrees).
    """
    a = normalize(np.asarray(a, dtype=np.float64))
    b = normalize(np.asarray(b, dtype=np.float64))
    if a.shape != b.shape:
        raise ValueError(f"a and b must have the same shape, got {a.shape} and {b.shape}")
    return _metric_angle(a, b, mask)
