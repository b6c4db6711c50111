"""Perspective integration: log-depth steps from normals and a pinhole K (Queau et al. 2018).

Queau, Durou & Aujol 2018, section 2.2: with u' = u - cx, v' = v - cy (pixels) and the normal
in the camera frame (x right, y down, z forward: ``n_cam = (nx, -ny, -nz)`` from the SPEC
frame),

    d log(depth) / du = -n1 / (u' n1 + v' n2 fx / fy + fx n3)
    d log(depth) / dv = -n2 / (u' n1 fy / fx + v' n2 + fy n3)

The denominators are fx (resp. fy) times ``n_cam . ray`` with ``ray = (u'/fx, v'/fy, 1)``,
which must be < 0 (the normal faces the camera along its ray) where used. The same
least-squares solver then integrates log depth, and the driver returns
``depth = exp(log depth - offset)``: depth along the optical axis (the camera's z), known up
to one scale factor and returned with geometric mean 1 over the domain (per connected part of
a mask), dimensionless; ``pixel_size_um`` plays no part.
"""

from __future__ import annotations

import numpy as np


def _check_intrinsics(intrinsics) -> np.ndarray | None:
    if intrinsics is None:
        return None
    K = np.asarray(intrinsics, dtype=np.float64)
    if K.shape != (3, 3) or not np.all(np.isfinite(K)):
        raise ValueError(f"intrinsics must be a finite 3x3 matrix, got shape {K.shape}")
    if not (K[0, 0] > 0 and K[1, 1] > 0):
        raise ValueError(f"intrinsics must have positive focal lengths, got fx={K[0, 0]}, fy={K[1, 1]}")
    if abs(K[0, 1]) > 1e-9 * K[0, 0] or np.any(np.abs(K[2] - (0, 0, 1)) > 1e-9):
        raise ValueError("intrinsics must be [[fx, 0, cx], [0, fy, cy], [0, 0, 1]] (no skew)")
    return K


def _perspective_steps(nx, ny, nz, used, K, y0, y1, x0, x1, dtype, name):
    """Per-pixel log-depth steps (a per column, b per row) of rows y0:y1, columns x0:x1.

    ``nx, ny, nz`` are SPEC-frame normals (zero outside ``used``), ``K`` a checked pinhole
    matrix; raises ``ValueError`` (naming ``name``) where a used normal faces away.
    """
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    u = (np.arange(x0, x1, dtype=dtype) - dtype.type(cx))[None, :]
    v = (np.arange(y0, y1, dtype=dtype) - dtype.type(cy))[:, None]
    # Camera frame (x right, y down, z forward): n_cam = (nx, -ny, -nz); n_cam . ray < 0.
    dot = u * (nx / fx) - v * (ny / fy) - nz
    bad = ~(dot < 0) if used is None else ~(dot < 0) & used
    if bad.any():
        raise ValueError(f"{name}: normals must face the camera (n . ray < 0) where used; "
                         f"{int(bad.sum())} pixels do not (rows {y0}..{y1 - 1})")
    if used is not None:
        dot = np.where(used, dot, -1)
    a = -nx / (fx * dot)
    b = ny / (fy * dot)  # -(n2 = -ny) / (fy n.ray)
    return a, b
