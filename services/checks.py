"""Argument checks shared by the science modules: each refusal is a ``ValueError`` naming the
argument (in the spirit of scikit-image's ``_shared/utils.py``).

- ``check_pitch``: a pixel pitch (or any length) in micrometres, positive and finite, optionally
  inside a plausible range.
- ``check_map``: a 2-D map (optionally (H, W, 1) squeezed), of a minimum size, finite, as a
  given float dtype.
- ``check_mask``: a boolean selection of a map's pixels that selects something.
- ``float_array`` / ``float_dtype``: the dtype policy of the modules that keep float32:
  float32 stays float32, any other real input becomes float64.

Lengths are micrometres everywhere (SPEC section 2; ``pixel_size_um`` is the *pitch* of
docs/architecture.md).
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

__all__ = ["check_map", "check_mask", "check_pitch", "float_array", "float_dtype"]


def check_pitch(
    value: Any, name: str = "pixel_size_um", *, range_um: tuple[float, float] | None = None
) -> float:
    """``value`` as a float: a positive, finite length in micrometres.

    Numbers are accepted (Python and NumPy scalars, 0-d arrays); strings and booleans are not. ``range_um=(lo, hi)``
    also refuses values outside ``[lo, hi]`` (an implausible pitch for a scan or an exemplar).

    Examples
    --------
    >>> check_pitch(7)
    7.0
    >>> check_pitch(0.0)
    Traceback (most recent call last):
    ...
    ValueError: pixel_size_um must be a positive, finite length in micrometres, got 0.0
    """
    try:
        if isinstance(value, (str, bytes, bool)):  # "7" or True is a caller's bug, not a pitch
            raise TypeError
        v = float(value)
    except (TypeError, ValueError):
        raise ValueError(
            f"{name} must be a positive, finite length in micrometres, got {value!r}"
        ) from None
    if not (math.isfinite(v) and v > 0):
        raise ValueError(f"{name} must be a positive, finite length in micrometres, got {value!r}")
    if range_um is not None:
        lo, hi = range_um
        if not lo <= v <= hi:
            raise ValueError(f"implausible {name} {v:g} um/px (expected {lo:g} to {hi:g})")
    return v


def check_map(
    a: Any,
    name: str,
    *,
    dtype: Any = np.float64,
    min_size: int = 2,
    squeeze_channel: bool = False,
) -> np.ndarray:
    """A 2-D, finite map of at least ``min_size`` pixels a side, as ``dtype``.

    ``dtype=None`` applies the dtype policy of ``float_array`` instead of converting.
    ``squeeze_channel`` accepts (H, W, 1) as (H, W).
    """
    arr = float_array(a, name) if dtype is None else np.asarray(a, dtype=dtype)
    if squeeze_channel and arr.ndim == 3 and arr.shape[2] == 1:
        arr = arr[:, :, 0]
    if arr.ndim != 2:
        raise ValueError(f"{name} must be a 2-D (H, W) map, got shape {arr.shape}")
    if min(arr.shape) < min_size:
        raise ValueError(f"{name} must be at least {min_size}x{min_size}, got shape {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} contains NaN or Inf")
    return arr


def check_mask(mask: Any, shape: tuple[int, ...], name: str = "mask") -> np.ndarray | None:
    """``mask`` (None passes) as a boolean array of exactly ``shape`` selecting >= 1 pixel."""
    if mask is None:
        return None
    m = np.asarray(mask)
    if m.shape != tuple(shape):
        raise ValueError(f"{name} must have shape {tuple(shape)}, got {m.shape}")
    m = m.astype(bool)
    if not m.any():
        raise ValueError(f"{name} selects no pixel")
    return m


def float_dtype(*arrays: Any) -> type:
    """float32 when every array is float32, else float64 (the dtype policy)."""
    return np.float32 if all(np.asarray(a).dtype == np.float32 for a in arrays) else np.float64


def float_array(x: Any, name: str) -> np.ndarray:
    """A real array under the dtype policy: float32 stays float32, any other real dtype
    (integers, float16, float64) becomes float64; booleans, complex and objects are refused."""
    arr = np.asarray(x)
    if arr.dtype.kind not in "fiu" or (arr.dtype.kind == "f" and arr.dtype.itemsize > 8):
        raise ValueError(f"{name} must be a real float array, got dtype {arr.dtype}")
    return arr if arr.dtype == np.float32 else arr.astype(np.float64, copy=False)
