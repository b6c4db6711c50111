"""A scan's mesostructure without its source's artefacts (issue 17, item 2).

A scan's displacement stored as an 8-bit JPEG (the Lee Perry-Smith one: about 24 um a grey
level) carries quantization terraces and 8 x 8 JPEG blocks; shaded at 16K they show as
axis-aligned steps. The scan's normal map records the same surface's slopes with its own,
independent errors. ``fuse_normals`` keeps the displacement's low frequencies and takes the
high frequencies from the normals, the way Nehab et al. 2005 combine measured positions and
normals: one linear least-squares problem whose solution follows the positions where they are
reliable (long wavelengths) and the normals' slopes where they are (short ones).

- ``estimate_quantization``: the lattice step of a map's values, the RMS noise it implies,
  and the strength of 8 x 8 block edges (a JPEG source).
- ``fuse_normals``: the fused mesostructure (screened Poisson solve, DCT-II, Neumann border).

References
----------
.. [1] D. Nehab, S. Rusinkiewicz, J. Davis, R. Ramamoorthi, "Efficiently Combining Positions
       and Normals for Precise 3D Geometry", ACM SIGGRAPH 2005, section 3 (eq. 5-7: position
       error weighted by lambda, normal error as the gradient residual).
.. [2] T. Simchony, R. Chellappa, M. Shao, "Direct analytical methods for solving Poisson
       equations in computer vision problems", IEEE PAMI 12(5), 1990 (the DCT solve).
.. [3] G. Graham et al., "Measurement-Based Synthesis of Facial Microgeometry", Eurographics
       2013, section 4 (the scan's mesostructure from its normals).
"""

from __future__ import annotations

import math
from typing import Any

import cv2
import numpy as np
from scipy import fft

__all__ = ["block_edge_ratio", "estimate_quantization", "fuse_normals", "screened_poisson"]


def block_edge_ratio(values: np.ndarray, *, block: int = 8) -> float:
    """Mean absolute step across ``block``-pixel block borders over the mean step elsewhere.

    1 for a map without a block grid; a JPEG source's 8 x 8 DCT blocks raise it (steps at
    columns and rows ``k * block - 1 -> k * block``).
    """
    v = np.asarray(values, np.float64)
    dx = np.abs(np.diff(v, axis=1))
    dy = np.abs(np.diff(v, axis=0))
    on_x = (np.arange(dx.shape[1]) % block) == block - 1
    on_y = (np.arange(dy.shape[0]) % block) == block - 1
    on = dx[:, on_x].sum() + dy[on_y].sum()
    n_on = dx[:, on_x].size + dy[on_y].size
    off = dx[:, ~on_x].sum() + dy[~on_y].sum()
    n_off = dx[:, ~on_x].size + dy[~on_y].size
    if off <= 0:
        return float("nan")
    return float((on / n_on) / (off / n_off))


def estimate_quantization(values: np.ndarray, *, jpeg: bool = False) -> dict[str, Any]:
    """The quantization of a map's values (in the file's own units, e.g. grey levels).

    Parameters
    ----------
    values : (H, W) array
        The map as read (grey levels for an integer file).
    jpeg : whether the file is a JPEG (its block grid is then measured and reported).

    Returns
    -------
    dict
        ``quantized`` (the values lie on a lattice), ``step`` (the lattice step; the smallest
        positive difference between distinct values otherwise), ``levels`` (distinct values),
        ``noise_rms`` (``step / sqrt(12)``, uniform rounding error), ``block_ratio``
        (``block_edge_ratio``), ``jpeg_blocks`` (``block_ratio > 1.05``), ``jpeg``.

    Notes
    -----
    Lattice: all values within 1e-3 step of ``v_min + k step`` with ``step`` the greatest
    common divisor of the differences between distinct values (exact integers) or the
    smallest of them (float files); a lattice has at most 65536 steps over the range.
    O(N log N).
    """
    v = np.asarray(values)
    if v.ndim != 2:
        raise ValueError(f"values must be 2-D, got shape {v.shape}")
    u = np.unique(v[np.isfinite(v)])
    if u.size < 2:
        raise ValueError("values are constant: nothing to quantize")
    d = np.diff(u.astype(np.float64))
    integral = np.all(np.abs(u - np.rint(u)) < 1e-6)
    if integral:
        step = float(np.gcd.reduce(np.rint(d).astype(np.int64)))
    else:
        step = float(d.min())
    k = (u.astype(np.float64) - float(u[0])) / step
    quantized = bool(
        u.size <= 65536 and k[-1] <= 65536 and np.all(np.abs(k - np.rint(k)) < 1e-3)
    )
    ratio = block_edge_ratio(v)
    return {
        "quantized": quantized,
        "step": step,
        "levels": int(u.size),
        "noise_rms": step / math.sqrt(12.0),
        "block_ratio": ratio,
        "jpeg_blocks": bool(jpeg and ratio > 1.05),
        "jpeg": bool(jpeg),
    }


def screened_poisson(
    target: np.ndarray, gx: np.ndarray, gy: np.ndarray, *, lam: float
) -> np.ndarray:
    """``argmin_h lam |h - target|^2 + |D_x h - gx|^2 + |D_y h - gy|^2`` on a rectangle.

    ``gx`` (H, W-1) are the wanted steps ``h[:, j+1] - h[:, j]``, ``gy`` (H-1, W) the steps
    ``h[i+1] - h[i]``. The normal equations ``(lam I + D^T D) h = lam target + D^T g`` are
    diagonal in the DCT-II basis (the Neumann Laplacian; Simchony et al. 1990): two
    transforms, O(N log N), float64.
    """
    t = np.asarray(target, np.float64)
    hh, ww = t.shape
    rhs = lam * t
    # D^T g: each edge adds its step to the far pixel and subtracts it from the near one.
    rhs[:, 1:] += gx
    rhs[:, :-1] -= gx
    rhs[1:] += gy
    rhs[:-1] -= gy
    ky = 4.0 * np.sin(np.pi * np.arange(hh) / (2.0 * hh)) ** 2
    kx = 4.0 * np.sin(np.pi * np.arange(ww) / (2.0 * ww)) ** 2
    c = fft.dctn(rhs, type=2, norm="ortho", workers=2)
    c /= lam + ky[:, None] + kx[None, :]
    return fft.idctn(c, type=2, norm="ortho", workers=2)


def fuse_normals(
    displacement_um: np.ndarray,
    tangent_normals: np.ndarray,
    frames,
    *,
    pixel_size_um: float,
    crossover_px: float = 16.0,
    erode_px: int = 2,
) -> np.ndarray:
    """Mesostructure from a quantized displacement and the scan's normal map (Nehab 2005).

    Parameters
    ----------
    displacement_um : (H, W) float
        The displacement in micrometres (quantized, possibly JPEG).
    tangent_normals : (h, w, 3) float
        Tangent-space normals (SPEC frame) of the same texture, at any size (the
        Lee Perry-Smith normal map is 1024^2 against a 4096^2 displacement).
    frames : ``services.tangent.TextureFrames`` at the normals' size (texel step lengths, mask).
    pixel_size_um : the displacement's pitch (recorded only; steps come from the mesh).
    crossover_px : wavelength, in displacement pixels, where both sources weigh the same:
        ``lam = (2 pi / crossover_px)^2``.
    erode_px : normals within this many (normal-map) texels of a UV island's border are not
        used (their triangle is uncertain; the displacement's own steps stand in).

    Returns
    -------
    (H, W) float32
        The fused height in micrometres, with the displacement's mean.

    Notes
    -----
    Nehab et al.'s energy ``lam |h - d|^2 + |grad h - g|^2`` (their eq. 5-7, on a regular grid
    with orthographic steps): at spatial frequency w the solution is ``(lam d + w^2 G)/(lam +
    w^2)`` with G the normals' integral, so d wins below the crossover and the normals above
    it. The normals' steps per displacement texel are ``s l / f`` (slope ``s = -n_xy / n_z``,
    ``l`` the 3-D length of a normal-map texel, f the size ratio), upsampled with Lanczos-4
    interpolation (sharper than bicubic: less of the source grid shows at 16K); where no normal is usable, the displacement's own step is the target (the
    result then follows d there). One screened Poisson solve (``screened_poisson``).
    """
    d = np.asarray(displacement_um, np.float64)
    n = np.asarray(tangent_normals, np.float64)
    hh, ww = d.shape
    h_n, w_n = n.shape[:2]
    fy, fx = hh / h_n, ww / w_n
    mask = frames.mask & (n[..., 2] > 0.05)
    if erode_px > 0:
        k = np.ones((2 * erode_px + 1, 2 * erode_px + 1), np.uint8)
        mask = cv2.erode(mask.astype(np.uint8), k).astype(bool)
    nz = np.where(mask, n[..., 2], 1.0)
    ex = np.where(mask, -n[..., 0] / nz * frames.step_um_x, 0.0) / fx  # per displacement texel
    ey = np.where(mask, -n[..., 1] / nz * frames.step_um_y, 0.0) / fy
    if (h_n, w_n) != (hh, ww):
        ex = cv2.resize(ex, (ww, hh), interpolation=cv2.INTER_LANCZOS4)
        ey = cv2.resize(ey, (ww, hh), interpolation=cv2.INTER_LANCZOS4)
        valid = cv2.resize(mask.astype(np.float32), (ww, hh), interpolation=cv2.INTER_LINEAR)
        valid = valid > 0.999
    else:
        valid = mask
    dx, dy = np.diff(d, axis=1), np.diff(d, axis=0)
    ok_x = valid[:, 1:] & valid[:, :-1]
    ok_y = valid[1:] & valid[:-1]
    gx = np.where(ok_x, 0.5 * (ex[:, 1:] + ex[:, :-1]), dx)
    # +y is towards row 0: one row down, the height changes by minus the y step.
    gy = np.where(ok_y, -0.5 * (ey[1:] + ey[:-1]), dy)
    lam = (2.0 * math.pi / float(crossover_px)) ** 2
    h = screened_poisson(d, gx, gy, lam=lam)
    h += d.mean() - h.mean()
    return h.astype(np.float32)
