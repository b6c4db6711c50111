"""The polarization-difference image as specular reflection plus a polarization-preserving
Lambertian single-scattering layer (Ghosh et al. 2008): :func:`separate_specular`, and the
specular and diffuse albedos (Ma et al. 2007, section 4)."""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from services.opencl import resolve_backend
from services.photometry._common import _EPS, LUMA, _float_dtype, normalize
from services.photometry.calibration import RigCalibration, pixel_blocks
from services.photometry.gradients import gradient_vectors


@dataclass
class SpecularLayers:
    """Result of :func:`separate_specular`: unit ``normals`` (H, W, 3), the specular albedo
    ``rho_s`` and the polarization-preserving single-scattering albedo ``rho_ss`` (H, W), and
    how many fixed-point ``iterations`` ran."""

    normals: np.ndarray
    specular_albedo: np.ndarray
    single_scatter_albedo: np.ndarray
    iterations: int


def _newton_table(cal: RigCalibration) -> np.ndarray:
    """(G, G, 6): the specular and diffuse gradient tables ``F_s,g``, ``F_d,g`` side by side
    (built once per calibration)."""
    if "newton" not in cal._cache:
        cal._cache["newton"] = np.ascontiguousarray(np.concatenate(
            [cal.tables["specular"][..., 1:], cal.tables["diffuse"][..., 1:]], axis=-1))
    return cal._cache["newton"]


def _layered_newton(cal: RigCalibration, g: np.ndarray, b: np.ndarray, n0: np.ndarray,
                    iterations: int = 10, backend: str = "auto") -> tuple[np.ndarray, np.ndarray]:
    """:func:`_layered_newton_block` over blocks of ``cal.block_pixels`` pixels; with
    ``backend`` ``opencl`` (``auto``: where the process's device has double precision) the
    same solve per pixel in the kernel of :mod:`services.photometry.cl`."""
    if resolve_backend(backend, fp64=True) == "opencl":
        from services.photometry import cl

        return cl.layered_newton(cal, _newton_table(cal), g, b, n0, iterations)
    n = np.empty((len(g), 3))
    a = np.empty(len(g))
    for sl in pixel_blocks(len(g), cal.block_pixels):
        n[sl], a[sl] = _layered_newton_block(cal, g[sl], b[sl], n0[sl], iterations)
    return n, a


def _layered_newton_block(cal: RigCalibration, g: np.ndarray, b: np.ndarray, n0: np.ndarray,
                          iterations: int = 10) -> tuple[np.ndarray, np.ndarray]:
    """Solve ``a F_s,g(n) + b F_d,g(n) = g`` for (nx, ny, a) per pixel by damped Newton.

    g (P, 3), b (P,), n0 (P, 3) -> n (P, 3), a (P,). The tables are bilinear and the Jacobian
    is the bilinear patch's own; steps in n are limited to 0.05 and n kept inside the table.
    Each pixel stops when its step in n is below 1e-8, so its result depends on its own data
    only (the same for any block of pixels). The 3 x 3 systems are solved by Cramer's rule
    on per-component arrays (0 where singular). Cost: one 6-channel lookup per pixel and
    iteration, 3 to 5 iterations from a warm start.
    """
    key = "newton"
    table = _newton_table(cal)
    lim = math.sin(math.radians(cal.max_tilt_deg)) * 0.999
    x = n0[:, 0].astype(np.float64)
    y = n0[:, 1].astype(np.float64)
    g = np.asarray(g, dtype=np.float64)
    g0, g1, g2 = g[:, 0], g[:, 1], g[:, 2]
    b = np.asarray(b, dtype=np.float64)
    t = cal._interp(key, table, x, y)
    a = np.sqrt((g0 - b * t[3]) ** 2 + (g1 - b * t[4]) ** 2 + (g2 - b * t[5]) ** 2) / np.maximum(
        np.sqrt(t[0] ** 2 + t[1] ** 2 + t[2] ** 2), _EPS)
    act = np.arange(len(x))
    for _ in range(int(iterations)):
        if act.size == 0:
            break
        xa, ya, aa, ba = x[act], y[act], a[act], b[act]
        t, tx, ty = cal._interp(key, table, xa, ya, derivatives=True)
        # residual r = a F_s,g + b F_d,g - g; Jacobian columns: d/dnx, d/dny, d/da
        r = aa * t[0:3] + ba * t[3:6]
        r[0] -= g0[act]
        r[1] -= g1[act]
        r[2] -= g2[act]
        u = aa * tx[0:3] + ba * tx[3:6]
        v = aa * ty[0:3] + ba * ty[3:6]
        s = t[0:3]
        vxs = np.stack([v[1] * s[2] - v[2] * s[1], v[2] * s[0] - v[0] * s[2], v[0] * s[1] - v[1] * s[0]])
        det = u[0] * vxs[0] + u[1] * vxs[1] + u[2] * vxs[2]
        ok = np.abs(det) > 1e-300
        det = np.where(ok, det, 1.0)
        rxs = np.stack([r[1] * s[2] - r[2] * s[1], r[2] * s[0] - r[0] * s[2], r[0] * s[1] - r[1] * s[0]])
        # step = J^-1 (-r): Cramer with columns (u, v, s)
        d0 = -(r[0] * vxs[0] + r[1] * vxs[1] + r[2] * vxs[2]) / det
        d1 = -(u[0] * rxs[0] + u[1] * rxs[1] + u[2] * rxs[2]) / det
        vxr = np.stack([v[1] * r[2] - v[2] * r[1], v[2] * r[0] - v[0] * r[2], v[0] * r[1] - v[1] * r[0]])
        d2 = -(u[0] * vxr[0] + u[1] * vxr[1] + u[2] * vxr[2]) / det
        good = ok & np.isfinite(d0) & np.isfinite(d1) & np.isfinite(d2)
        d0, d1, d2 = np.where(good, d0, 0.0), np.where(good, d1, 0.0), np.where(good, d2, 0.0)
        size = np.hypot(d0, d1)
        k = np.minimum(1.0, 0.05 / np.maximum(size, _EPS))
        xa = xa + d0 * k
        ya = ya + d1 * k
        a[act] = aa + d2 * k
        kr = np.minimum(1.0, lim / np.maximum(np.hypot(xa, ya), _EPS))
        x[act], y[act] = xa * kr, ya * kr
        act = act[size >= 1e-8]
    n = np.empty((len(x), 3))
    n[:, 0], n[:, 1] = x, y
    n[:, 2] = np.sqrt(np.maximum(1.0 - x * x - y * y, 1e-12))
    return n, a


def separate_specular(
    full: np.ndarray,
    gradients: Sequence[np.ndarray],
    *,
    complements: Sequence[np.ndarray] | None = None,
    calibration: RigCalibration,
    single_scatter: bool = True,
    smooth_sigma_px: float = 24.0,
    candidates: int = 25,
    max_samples: int = 40000,
    pixels: np.ndarray | None = None,
    backend: str = "auto",
) -> SpecularLayers:
    """Specular normals and albedo with the single-scattering layer taken out.

    Parameters
    ----------
    full, gradients, complements
        Polarization-difference images (grey), as for :func:`specular_normals`.
    calibration : RigCalibration
        The rig's forward tables.
    single_scatter : bool
        Model the polarization-preserving single scattering; False gives Ma et al. with the
        per-rig correction only.
    smooth_sigma_px : float
        Gaussian standard deviation (pixels) over which the evidence for the
        single-scattering albedo is pooled: it varies slowly, a per-pixel estimate is noisy.
    candidates : int
        Trial single-scattering albedos (between 0 and the largest the images allow).
    max_samples : int
        The trials run on a regular subset of about this many pixels.
    pixels : 1-D int array, optional
        Flat indices of the pixels to solve (the single-scattering layer is still estimated
        from the whole image); the layers' maps are then (P,) and (P, 3) in that order. Each
        pixel's result is the same as in the whole-image solve.
    backend : str
        Where the per-pixel Newton solve runs: ``numpy``, ``opencl`` (the process's device,
        double precision) or ``auto`` (OpenCL where the device has double precision). Both
        give the same values to about 1e-11 relative.

    Returns
    -------
    SpecularLayers

    Notes
    -----
    The polarization-difference image holds the specular reflection and, as skin's shallow
    single scattering also keeps the polarization, a Lambertian layer on the same normal
    (Ghosh et al. 2008): ``[S_c, g] = rho_s F_s(n) + rho_ss F_d(n)`` with the calibration's
    tables (``g`` the gradient vector). Left in, the layer pulls the reflection vector
    towards the normal and under-estimates tilts (2 degrees mean error on a simulated
    forehead patch). For a known ``b = rho_ss`` the three gradient equations
    ``a F_s,g(n) + b F_d,g(n) = g`` give ``n`` and ``a = rho_s`` (Newton per pixel); the
    full-on equation is left as evidence: ``m(b) = S_c - a_b F_s,c(n_b) - b F_d,c(n_b)``
    (it works because a specular lobe has ``|F_s,g| ~ F_s,c`` and a Lambertian layer
    ``|F_d,g| = 2/3 F_d,c``). ``m`` is computed for ``candidates`` trial values of ``b`` on a
    pixel subset, pooled with a Gaussian of ``smooth_sigma_px``, and its zero crossing gives
    ``rho_ss``; the normal and ``rho_s`` then follow per pixel. Cost
    O(candidates x max_samples + H W) table lookups.

    References
    ----------
    .. [1] Ma et al. 2007, section 4; A. Ghosh et al., "Practical modeling and acquisition of
       layered facial reflectance", SIGGRAPH Asia 2008 (single scattering keeps polarization).
    """
    import cv2

    v = calibration.view
    full = np.asarray(full)
    h, w = full.shape
    comps = None if complements is None else list(complements)

    def grads(sel) -> tuple[np.ndarray, np.ndarray]:
        """Gradient vectors (P, 3) and full-on values (P,) of the pixels ``sel`` selects from
        each image (a slice pair or a flat index array): all per pixel, so the same values
        as for the whole image."""
        pick = (lambda a: np.asarray(a)[sel]) if isinstance(sel, tuple) else (
            lambda a: np.asarray(a).reshape(-1)[sel][None])
        gv = gradient_vectors(pick(full), [pick(a) for a in gradients],
                              complements=None if comps is None else [pick(a) for a in comps])
        return gv.astype(np.float64).reshape(-1, 3), pick(full).astype(np.float64).reshape(-1)

    def start(gv: np.ndarray) -> np.ndarray:  # the corrected Ma estimate, per pixel
        return calibration.correct(normalize(normalize(gv) + v), "specular").reshape(-1, 3)

    backend = resolve_backend(backend, fp64=True)
    rho_ss = np.zeros((h, w))
    if single_scatter:
        stride = max(1, math.ceil(math.sqrt(h * w / max(int(max_samples), 1))))
        gs, cs = grads((slice(None, None, stride), slice(None, None, stride)))
        shape = np.asarray(full)[::stride, ::stride].shape
        ns = start(gs)
        fd_c = np.maximum(calibration.full_response(ns, "diffuse"), _EPS)
        b_hi = float(np.percentile(np.maximum(cs, 0.0) / fd_c, 99.0))
        trials = np.linspace(0.0, max(b_hi, _EPS), int(candidates))
        sigma = max(float(smooth_sigma_px) / stride, 0.0)
        pooled, n_b = [], ns
        for b in trials:
            n_b, a_b = _layered_newton(calibration, gs, np.full(len(gs), b), n_b, backend=backend)
            m = cs - a_b * calibration.full_response(n_b, "specular") - b * calibration.full_response(
                n_b, "diffuse")
            m = m.reshape(shape)
            if sigma > 0:
                m = cv2.GaussianBlur(m, (0, 0), sigma, borderType=cv2.BORDER_REFLECT)
            pooled.append(m)
        mm = np.stack(pooled)  # (J, h', w'): decreasing in b where the model holds
        neg = mm < 0
        first = np.where(neg.any(0), neg.argmax(0), len(trials) - 1)
        j1 = np.clip(first, 1, len(trials) - 1)
        m0 = np.take_along_axis(mm, (j1 - 1)[None], 0)[0]
        m1 = np.take_along_axis(mm, j1[None], 0)[0]
        frac = np.clip(m0 / np.where(np.abs(m0 - m1) > _EPS, m0 - m1, _EPS), 0.0, 1.0)
        b_coarse = trials[j1 - 1] + frac * (trials[j1] - trials[j1 - 1])
        b_coarse = np.where(first == 0, 0.0, b_coarse)  # evidence for no single scattering
        rho_ss = cv2.resize(b_coarse.astype(np.float64), (w, h), interpolation=cv2.INTER_LINEAR)
        if stride > 1:
            rho_ss = cv2.GaussianBlur(rho_ss, (0, 0), float(stride), borderType=cv2.BORDER_REFLECT)
        rho_ss = np.maximum(rho_ss, 0.0)
    dtype = _float_dtype(full)
    count = h * w if pixels is None else len(pixels)
    n_out = np.empty((count, 3), dtype)
    s_out = np.empty(count, dtype)
    b_out = np.empty(count, dtype)
    if pixels is None:  # blocks of whole rows
        rows = max(int(calibration.block_pixels) // max(w, 1), 1)
        blocks = [(r * w, min(r + rows, h) * w, (slice(r, min(r + rows, h)), slice(None)))
                  for r in range(0, h, rows)]
        flat_ss = rho_ss.reshape(-1)
    else:
        pixels = np.asarray(pixels, dtype=np.intp)
        blocks = [(sl.start, sl.stop, pixels[sl]) for sl in pixel_blocks(count, calibration.block_pixels)]
        flat_ss = rho_ss.reshape(-1)[pixels]
    for i0, i1, sel in blocks:
        gb, cb = grads(sel)
        bb = flat_ss[i0:i1]
        nb, _ = _layered_newton(calibration, gb, bb, start(gb), backend=backend)
        fs_c = calibration.full_response(nb, "specular")
        fd_c = calibration.full_response(nb, "diffuse")
        n_out[i0:i1], s_out[i0:i1], b_out[i0:i1] = nb, (cb - bb * fd_c) / np.maximum(fs_c, _EPS), bb
    shape3 = (h, w) if pixels is None else (count,)
    return SpecularLayers(n_out.reshape(shape3 + (3,)), s_out.reshape(shape3), b_out.reshape(shape3), 1)


def specular_albedo(
    full: np.ndarray, normals: np.ndarray, calibration: RigCalibration
) -> np.ndarray:
    """Specular albedo ``rho_s`` (the scale of :func:`services.brdf.specular_two_lobe`).

    ``rho_s = S_c / A_s(n)`` with ``S_c`` the polarization-difference full-on image (grey) and
    ``A_s(n)`` the rig's full-on radiance of a unit ``rho_s`` surface with the calibration's
    lobes; so a render with the same lobes under the same light reproduces the measurement.
    """
    full = np.asarray(full)
    resp = calibration.full_response(normals, "specular")
    return (full / np.maximum(resp, _EPS)).astype(_float_dtype(full))


def diffuse_albedo(
    full: np.ndarray, normals: np.ndarray, calibration: RigCalibration, *, transmission: float = 1.0
) -> np.ndarray:
    """Diffuse albedo per channel from the cross-polarized full-on image.

    ``rho_d = I_c / (t W A_d(n) / A_d(z))``: the image over the radiance ``W`` of a white
    Lambertian diffuser facing the camera (per channel), the Lambertian full-on response at the
    diffuse normal relative to that at +z (1 under the full sphere), and the analyser's
    transmission ``t`` of depolarized light.
    """
    full = np.asarray(full)
    normals = np.asarray(normals)
    face = max(float(calibration.full_response(np.array([0.0, 0.0, 1.0]), "diffuse")), _EPS)
    colour = full.ndim == 3
    if colour:
        white = calibration.white[: full.shape[-1]] if full.shape[-1] == 3 else np.full(
            full.shape[-1], float(LUMA @ calibration.white))
    else:
        white = float(LUMA @ calibration.white)
    dtype = _float_dtype(full)
    if full.ndim < 2 or normals.shape[:2] != full.shape[:2]:  # not an image: in one piece
        denom = np.maximum(calibration.full_response(normals, "diffuse") / face * transmission, _EPS)
        return (full / ((denom[..., None] if colour else denom) * white)).astype(dtype)
    # per block of rows (every step is per pixel: the values of the whole-image expression)
    out = np.empty(full.shape, dtype)
    rows = max(int(calibration.block_pixels) // max(full.shape[1], 1), 1)
    for r in range(0, full.shape[0], rows):
        rel = calibration.full_response(normals[r:r + rows], "diffuse") / face
        denom = np.maximum(rel * transmission, _EPS)
        out[r:r + rows] = full[r:r + rows] / ((denom[..., None] if colour else denom) * white)
    return out
