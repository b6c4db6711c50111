"""Spherical gradient illumination estimators (Ma et al. 2007, eqs. 3-9): gradient vectors
``2 I_k - I_c`` or ``I_k - I_k_inv``, specular normals (reflection vector, then the half
vector with the view), diffuse normals, per-channel weights, and the projection of a normal
field onto the nearest integrable one."""

from __future__ import annotations

from collections.abc import Sequence
from typing import TYPE_CHECKING

import numpy as np

from services.photometry._common import _EPS, _float_dtype, normalize

if TYPE_CHECKING:
    from services.photometry.calibration import RigCalibration


# ------------------------------------------------------------------ gradient illumination


def gradient_vectors(
    full: np.ndarray,
    gradients: Sequence[np.ndarray],
    *,
    complements: Sequence[np.ndarray] | None = None,
) -> np.ndarray:
    """Raw gradient vectors ``(2 I_k - I_c)`` or ``(I_k - I_k_inv)``, k = x, y, z.

    Parameters
    ----------
    full : (H, W) array
        Full-on image ``I_c``.
    gradients : three (H, W) arrays
        ``I_x, I_y, I_z``.
    complements : three (H, W) arrays, optional
        ``I_x_inv, ...``; used instead of ``2 I_k - I_c`` where given (better SNR: the
        difference of two images instead of three).

    Returns
    -------
    (H, W, 3) array, not normalized.

    References
    ----------
    .. [1] Ma et al. 2007, eqs. 4-6.
    """
    full = np.asarray(full)
    if len(gradients) != 3:
        raise ValueError(f"gradients must be three images (x, y, z), got {len(gradients)}")
    dtype = _float_dtype(full, *gradients)
    for g in gradients:
        if np.shape(g) != full.shape or full.ndim != 2:
            raise ValueError(f"gradient images must be (H, W) like full, got {np.shape(g)} and {full.shape}")
    if complements is not None:
        if len(complements) != 3:
            raise ValueError("complements must be three images (x, y, z)")
        comps = [np.asarray(g, dtype) - np.asarray(c, dtype) for g, c in zip(gradients, complements)]
    else:
        comps = [2 * np.asarray(g, dtype) - full.astype(dtype) for g in gradients]
    return np.stack(comps, axis=-1).astype(dtype)


def specular_normals(
    full: np.ndarray,
    gradients: Sequence[np.ndarray],
    *,
    complements: Sequence[np.ndarray] | None = None,
    view: Sequence[float] = (0.0, 0.0, 1.0),
    calibration: RigCalibration | None = None,
) -> np.ndarray:
    """Specular normals from polarization-difference gradient images (Ma et al. 2007).

    Parameters
    ----------
    full, gradients, complements
        Polarization-difference images ``S = parallel - cross`` (grey), as for
        :func:`gradient_vectors`.
    view : 3 floats
        Unit direction to the camera.
    calibration : RigCalibration, optional
        Per-rig correction from :func:`calibrate_rig`; without it the ideal continuous
        sphere is assumed.

    Returns
    -------
    (H, W, 3) array of unit normals.

    Notes
    -----
    ``r = normalize(2 S_x - S_c, 2 S_y - S_c, 2 S_z - S_c)``, ``n = normalize(r + v)``, then
    the calibration's inverse map; O(H W).

    References
    ----------
    .. [1] Ma et al. 2007, section 4 (eqs. 6-9).

    Examples
    --------
    >>> r = np.array([0.0, 0.6, 0.8]); S_c = np.ones((1, 1))
    >>> grads = [np.full((1, 1), (1 + c) / 2) for c in r]
    >>> np.round(specular_normals(S_c, grads)[0, 0], 3)
    array([0.   , 0.316, 0.949])
    """
    v = normalize(np.asarray(view, dtype=np.float64))
    g = gradient_vectors(full, gradients, complements=complements)
    r = normalize(g)
    n = normalize(r + v.astype(r.dtype))
    if calibration is not None:
        n = calibration.correct(n, "specular")
    return n


def diffuse_normals(
    full: np.ndarray,
    gradients: Sequence[np.ndarray],
    *,
    complements: Sequence[np.ndarray] | None = None,
    calibration: RigCalibration | None = None,
) -> np.ndarray:
    """Diffuse normals from cross-polarized (or unpolarized) gradient images.

    Notes
    -----
    For a Lambertian surface under the full sphere, ``I_k = rho (1/2 + n_k / 3)`` and
    ``I_c = rho``, so ``n = normalize(2 I_k - I_c)`` (Ma et al. 2007, eq. 3); for a rig with
    a few lights the calibration's inverse map removes the bias of the discrete weighting.

    Examples
    --------
    >>> n = np.array([0.6, 0.0, 0.8]); I_c = np.ones((1, 1))
    >>> grads = [np.full((1, 1), 0.5 + c / 3) for c in n]
    >>> np.round(diffuse_normals(I_c, grads)[0, 0], 3)
    array([0.6, 0. , 0.8])
    """
    n = normalize(gradient_vectors(full, gradients, complements=complements))
    if calibration is not None:
        n = calibration.correct(n, "diffuse")
    return n


def channel_weights(parallel: np.ndarray, cross: np.ndarray) -> np.ndarray:
    """Weights that combine the colour channels of polarization-difference images with the
    least noise: inverse shot-noise variance, ``w_c ~ 1 / mean(parallel_c + cross_c)``.

    The specular reflection has the light's colour (white) in every channel, while the noise
    of ``parallel - cross`` comes from the photons of both frames, mostly the subsurface
    light, which is reddest; weighting by 1 / variance instead of luma lowers the noise of
    the grey difference by about 15 % on skin. Returns (C,) weights summing to 1.
    """
    par, cr = np.asarray(parallel, np.float64), np.asarray(cross, np.float64)
    if par.ndim != 3 or par.shape != cr.shape:
        raise ValueError(f"parallel and cross must be (H, W, C) of one shape, got {par.shape} and {cr.shape}")
    var = np.maximum(np.mean(par + cr, axis=(0, 1)), _EPS)
    w = 1.0 / var
    return w / w.sum()


def integrable_normals(normals: np.ndarray) -> np.ndarray:
    """Project a normal map onto the normals of a height field (central differences).

    Parameters
    ----------
    normals : (H, W, 3) array with nz > 0.

    Returns
    -------
    (H, W, 3) unit normals whose slopes ``p = -nx/nz`` (along columns) and ``q = ny/nz``
    (down the rows) are the central differences of one height map ``z``.

    Notes
    -----
    Least squares ``min_z |D_x z - p|^2 + |D_y z - q|^2`` with ``D`` the central difference
    and mirror (half-sample symmetric) boundaries, diagonalized by DCT-II for ``z`` and
    DST-II for the slopes (the Frankot-Chellappa projection in the cosine basis). Measured
    normals are a gradient field plus noise; the projection removes the noise's curl part
    (about half its power) and the Nyquist component no height field has, and leaves a field
    that is a gradient, as the ground truth's central-difference normals are. O(HW log HW).

    References
    ----------
    .. [1] R. T. Frankot and R. Chellappa, "A method for enforcing integrability in shape
       from shading algorithms", IEEE PAMI 10(4), 1988.

    Examples
    --------
    >>> from services.photometry import angular_error_deg
    >>> rng = np.random.default_rng(0)
    >>> n = normalize(rng.normal(size=(16, 12, 3)) * [0.2, 0.2, 0] + [0, 0, 1])
    >>> once = integrable_normals(n)  # a projection: applying it again changes nothing
    >>> bool(angular_error_deg(integrable_normals(once), once).max() < 1e-4)
    True
    """
    from scipy import fft as sfft

    n = np.asarray(normals)
    if n.ndim != 3 or n.shape[-1] != 3:
        raise ValueError(f"normals must be (H, W, 3), got shape {n.shape}")
    dtype = _float_dtype(n)
    # Full-frame float64 arrays are freed as soon as they are used and the products formed in
    # place (the same operations per element, so the same values): the projection holds about
    # four of them at once instead of a dozen (1.25 GB less at 3430 x 2290).
    nz = np.maximum(n[..., 2].astype(np.float64), 1e-6)
    p = -n[..., 0] / nz  # dz / dcolumn
    q = n[..., 1] / nz  # dz / drow (rows go down, +y up)
    del nz
    h, w = p.shape
    # p: DST-II along columns (x), DCT-II along rows; q the other way round.
    pf = sfft.dct(sfft.dst(p, type=2, axis=1, norm="ortho"), type=2, axis=0, norm="ortho")
    del p
    # Frequencies 1..N-1 pair a DCT index k with the DST index k - 1.
    sx = np.zeros(w)
    sy = np.zeros(h)
    sx[1:] = -np.sin(np.pi * np.arange(1, w) / w)
    sy[1:] = -np.sin(np.pi * np.arange(1, h) / h)
    zf = np.zeros((h, w))  # sx pz + sy qz, then over den
    zf[:, 1:] = pf[:, :-1]
    del pf
    zf *= sx[None, :]
    qf = sfft.dst(sfft.dct(q, type=2, axis=1, norm="ortho"), type=2, axis=0, norm="ortho")
    del q
    qz = np.zeros((h, w))
    qz[1:, :] = qf[:-1, :]
    del qf
    qz *= sy[:, None]
    zf += qz
    del qz
    den = sx[None, :] ** 2 + sy[:, None] ** 2
    den[~(den > 0)] = 1.0
    zf /= den
    del den
    zf[0, 0] = 0.0
    pf2 = np.zeros((h, w))
    pf2[:, :-1] = zf[:, 1:] * sx[None, 1:]
    p2 = sfft.idst(sfft.idct(pf2, type=2, axis=0, norm="ortho"), type=2, axis=1, norm="ortho")
    del pf2
    qf2 = np.zeros((h, w))
    qf2[:-1, :] = zf[1:, :] * sy[1:, None]
    del zf
    q2 = sfft.idct(sfft.idst(qf2, type=2, axis=0, norm="ortho"), type=2, axis=1, norm="ortho")
    del qf2
    out = np.empty((h, w, 3), dtype)
    rows = max((1 << 18) // max(w, 1), 1)
    for r in range(0, h, rows):  # unit vectors per block of rows (per pixel: the same values)
        pr = p2[r:r + rows]
        out[r:r + rows] = normalize(np.stack([-pr, q2[r:r + rows], np.ones_like(pr)], axis=-1))
    return out
