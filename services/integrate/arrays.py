"""In-memory entry points: a normal map or slopes (arrays) to a height map (SPEC sections 2, 5)."""

from __future__ import annotations

import numpy as np

from services.integrate.checks import (
    _check_mask,
    _check_pitch,
    _check_shape2,
    _check_tile,
    _float_array,
)
from services.integrate.driver import _run
from services.integrate.perspective import _check_intrinsics
from services.integrate.sources import _GradientSource, _NormalSource
from services.progress import Progress


def integrate_normals(
    normals: np.ndarray,
    *,
    pixel_size_um: float = 1.0,
    mask: np.ndarray | None = None,
    intrinsics: np.ndarray | None = None,
    progress: Progress | None = None,
    tile: int = 2048,
) -> np.ndarray:
    """Height from a normal map by multi-resolution least-squares integration.

    Parameters
    ----------
    normals : (H, W, 3) array
        Unit normals (nx, ny, nz) in the SPEC frame: +x right, +y up (towards row 0), +z
        towards the camera; nz > 0 where used. Need not be exactly unit length (only the
        ratios enter). float32 stays float32 on the fine level; the coarse level is float64.
    pixel_size_um : float
        Pixel pitch in micrometres (orthographic); the height comes out in micrometres.
    mask : (H, W) array, optional
        Nonzero where to integrate. Least squares over the edges between pixels inside it
        (natural boundary); each connected part has its own free constant. Pixels outside are
        0 in the result and may hold anything finite or not.
    intrinsics : (3, 3) array, optional
        Perspective camera K in pixels ([[fx, 0, cx], [0, fy, cy], [0, 0, 1]]): integrate
        log depth (Queau et al. 2018) and return depth, known up to scale, with geometric
        mean 1 over the domain; ``pixel_size_um`` is then unused.
    progress : callable(fraction, message), optional
    tile : int
        Side of the solve windows and the largest side of the coarse grid. Memory is
        O(tile**2) besides the input and the output.

    Returns
    -------
    (H, W) float32: height in micrometres with zero mean over the domain (orthographic), or
    relative depth (perspective); 0 outside ``mask``.

    Raises
    ------
    ValueError
        Bad shape or dtype, non-finite normals or nz <= 0 where used (the message names
        the parameter and the rows), a mask of another shape, a bad K or tile.

    Notes
    -----
    Least squares of Simchony et al. (1990), DCT-diagonalised (the Neumann counterpart of
    Frankot & Chellappa 1988), coarse level in float64 and fine windows blended (see the
    module docstring). Cost: O(N log tile) time, O(tile**2) working memory.

    References
    ----------
    Frankot & Chellappa 1988; Simchony, Chellappa & Shao 1990; Queau, Durou & Aujol 2018.

    Examples
    --------
    >>> import numpy as np
    >>> y, x = np.mgrid[0:64, 0:64] * 1.0
    >>> z = 0.01 * (x - 32) ** 2                        # a parabola along x, in um
    >>> n = np.dstack([-0.02 * (x - 32), 0 * x, 1 + 0 * x])
    >>> h = integrate_normals(n / np.linalg.norm(n, axis=2, keepdims=True))
    >>> bool(np.abs((h - h.mean()) - (z - z.mean())).max() < 0.01)
    True
    """
    arr = _float_array(normals, "normals")
    if arr.ndim != 3 or arr.shape[2] != 3:
        raise ValueError(f"normals must be (H, W, 3), got shape {arr.shape}")
    _check_shape2(arr.shape, "normals")
    msk = _check_mask(mask, arr.shape[:2])
    K = _check_intrinsics(intrinsics)
    pitch = _check_pitch(pixel_size_um)
    tile = _check_tile(tile)
    src = _NormalSource(lambda y0, y1, x0, x1: arr[y0:y1, x0:x1], arr.shape[:2], arr.dtype, msk,
                        pitch, K)
    out = np.empty(arr.shape[:2], np.float32)

    def sink(y0, rows):
        out[y0:y0 + rows.shape[0]] = rows

    _run(src, sink, tile, progress)
    return out


def integrate_gradients(
    p: np.ndarray,
    q: np.ndarray,
    *,
    pixel_size_um: float = 1.0,
    mask: np.ndarray | None = None,
    progress: Progress | None = None,
    tile: int = 2048,
) -> np.ndarray:
    """Height from surface slopes ``p = dz/dx`` and ``q = dz/dy`` (orthographic).

    Parameters
    ----------
    p, q : (H, W) arrays
        Slopes in the SPEC frame (x right, y up = towards row 0), dimensionless (um per um).
    pixel_size_um, mask, progress, tile
        As for :func:`integrate_normals`.

    Returns
    -------
    (H, W) float32 height in micrometres, zero mean over the domain, 0 outside ``mask``.

    Notes
    -----
    Same solver as :func:`integrate_normals` (Simchony et al. 1990; Queau et al. 2018);
    exact to rounding when (p, q) is the gradient of a smooth surface sampled finely enough
    for the fourth-order steps, and for any field whose steps are consistent.

    Examples
    --------
    >>> import numpy as np
    >>> y, x = np.mgrid[0:32, 0:48] * 1.0
    >>> h = integrate_gradients(np.full((32, 48), 0.5), np.zeros((32, 48)))
    >>> bool(np.allclose(np.diff(h, axis=1), 0.5, atol=1e-4))
    True
    """
    pa, qa = _float_array(p, "p"), _float_array(q, "q")
    if pa.ndim != 2:
        raise ValueError(f"p must be (H, W), got shape {pa.shape}")
    if qa.shape != pa.shape:
        raise ValueError(f"q must have the shape of p {pa.shape}, got {qa.shape}")
    _check_shape2(pa.shape, "p")
    msk = _check_mask(mask, pa.shape)
    pitch = _check_pitch(pixel_size_um)
    tile = _check_tile(tile)
    src = _GradientSource(pa, qa, msk, pitch)
    out = np.empty(pa.shape, np.float32)

    def sink(y0, rows):
        out[y0:y0 + rows.shape[0]] = rows

    _run(src, sink, tile, progress)
    return out
