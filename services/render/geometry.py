"""Geometry of the renderer: unit vectors (lights, views) and normals from a displacement.

Normals come from the displacement at its own resolution (SPEC section 2: ``dz/dx = -nx/nz``,
``dz/dy = -ny/nz``, +y towards row 0) by central differences, continued at the image's borders
by odd reflection (one-sided differences): ``services.surfaces`` with ``border="odd"``, whose
padding and slope stencil also serve the tiles (``pad_border``, ``central_slopes``).
"""

from __future__ import annotations

from typing import Any

import numpy as np

from services.checks import check_map, check_pitch
from services.surfaces import normals_from_height

__all__ = ["normals_from_displacement"]


def _unit3(vec: Any, name: str) -> np.ndarray:
    try:
        a = np.asarray(vec, dtype=np.float64).reshape(-1)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be three numbers (x, y, z), got {vec!r}") from None
    if a.shape != (3,) or not np.all(np.isfinite(a)):
        raise ValueError(f"{name} must be three finite numbers (x, y, z), got {vec!r}")
    norm = float(np.linalg.norm(a))
    if norm == 0:
        raise ValueError(f"{name} must not be the zero vector")
    return a / norm


def _check_displacement(z: Any) -> np.ndarray:
    """A (H, W) or (H, W, 1) height map as finite float32 (H, W)."""
    return check_map(z, "displacement_um", dtype=np.float32, min_size=1, squeeze_channel=True)


def normals_from_displacement(displacement_um: np.ndarray, *, pixel_size_um: float) -> np.ndarray:
    """Unit normals (H, W, 3) float32 from a displacement map's central-difference slopes.

    Parameters
    ----------
    displacement_um : (H, W) array, heights in micrometres (positive out of the skin).
    pixel_size_um : pixel pitch in micrometres.

    Returns
    -------
    (H, W, 3) float32 ``(-p, -q, 1) / sqrt(1 + p^2 + q^2)`` with ``p = dz/dx``, ``q = dz/dy``,
    +y towards row 0 (SPEC section 2); one-sided differences at the borders.

    Examples
    --------
    >>> z = np.tile(np.arange(4, dtype=np.float32), (3, 1))  # rises to the right
    >>> n = normals_from_displacement(z, pixel_size_um=1.0)[1, 1]
    >>> [round(float(c), 3) + 0.0 for c in n]
    [-0.707, 0.0, 0.707]
    """
    z = _check_displacement(displacement_um)
    dx = check_pitch(pixel_size_um)
    return normals_from_height(z, dx, border="odd")
