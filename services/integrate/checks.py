"""Argument checks of the entry points: each refusal is a ``ValueError`` naming the parameter.

Dtype policy (:func:`_float_array`): float32 stays float32 (the fine windows are then solved
in float32), anything else real becomes float64. Masks may be boolean or numeric (nonzero
inside), (H, W) or (H, W, 1/3/4), and must select at least one pixel.
"""

from __future__ import annotations

import numpy as np

from services.checks import check_pitch

_MIN_TILE = 64


def _check_pitch(pixel_size_um: float) -> float:
    return check_pitch(pixel_size_um)  # the project's one pitch check


def _check_tile(tile: int) -> int:
    if isinstance(tile, bool) or not isinstance(tile, (int, np.integer)) or tile < _MIN_TILE:
        raise ValueError(f"tile must be an integer >= {_MIN_TILE}, got {tile!r}")
    return int(tile)


def _float_array(x, name: str) -> np.ndarray:
    arr = np.asarray(x)
    if arr.dtype.kind not in "fiu" or arr.dtype.kind == "f" and arr.dtype.itemsize > 8:
        raise ValueError(f"{name} must be a real float array, got dtype {arr.dtype}")
    # Dtype policy: float32 stays float32, everything else becomes float64.
    return arr if arr.dtype == np.float32 else arr.astype(np.float64, copy=False)


def _check_mask(mask, shape: tuple[int, int]) -> np.ndarray | None:
    if mask is None:
        return None
    m = np.asarray(mask)
    if m.ndim == 3 and m.shape[2] in (1, 3, 4):
        m = m[:, :, 0]
    if m.shape != tuple(shape):
        raise ValueError(f"mask must have shape {tuple(shape)}, got {np.shape(mask)}")
    if m.dtype.kind not in "biuf":
        raise ValueError(f"mask must be boolean or numeric, got dtype {m.dtype}")
    m = m != 0
    if not m.any():
        raise ValueError("mask selects no pixel")
    return m


def _check_shape2(shape, name: str) -> None:
    if len(shape) < 2 or shape[0] < 2 or shape[1] < 2:
        raise ValueError(f"{name} must be at least 2x2 pixels, got shape {tuple(shape)}")
