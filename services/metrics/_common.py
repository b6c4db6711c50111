"""Shared helpers of ``services.metrics``: the argument checks (``services.checks``, float64
maps), pixel selection and JSON-ready numbers."""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any

import numpy as np

from services.checks import check_map, check_mask, check_pitch

__all__: list[str] = []


def _map(h: Any, name: str) -> np.ndarray:
    """A 2-D, finite map of at least 2 x 2 pixels, as float64."""
    return check_map(h, name, dtype=np.float64, min_size=2)


def _pitch(p: Any, name: str) -> float:
    """A positive, finite length in micrometres (a pitch or a cut-off)."""
    return check_pitch(p, name)


def _mask(mask: Any, shape: tuple[int, ...], name: str = "mask") -> np.ndarray | None:
    return check_mask(mask, shape, name)


def _sel(a: np.ndarray, m: np.ndarray | None) -> np.ndarray:
    return a.ravel() if m is None else a[m]


def _json(x: Any) -> Any:
    """Plain Python numbers for json.dumps; NaN and Inf become None."""
    if isinstance(x, Mapping):
        return {str(k): _json(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_json(v) for v in x]
    if isinstance(x, (bool, np.bool_)):
        return bool(x)
    if isinstance(x, (int, np.integer)):
        return int(x)
    if isinstance(x, (float, np.floating)):
        return float(x) if math.isfinite(x) else None
    return x
