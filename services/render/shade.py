"""The NumPy shading of one tile: the reference the OpenCL kernel reproduces.

Per pixel, with ``n`` from the central-difference slopes, ``h = (l + v) / |l + v|``, ``E``
the irradiance factor (1 for a distant light, ``|P|^2 / r^2`` for a point light at P) and
``a(mu)`` the lobe's directional albedo (``services.render.lobes``):

- specular ``L_s = rho_s sum_k w_k D(n.h; m_k) F(v.h) G / (4 n.v) E``: the normalized Beckmann
  D (Walter et al. 2007, eq. 25), exact dielectric Fresnel (eq. 22), Cook-Torrance
  shadowing-masking (Cook and Torrance 1982, eq. 5);
- diffuse ``L_d = rho_d (1 - rho_s a(n_d.l)) (1 - rho_s a(n_d.v)) / (1 - rho_s abar)
  (n_d.l) E / pi`` on the diffuse normal (Kelemen and Szirmay-Kalos 2001);
- single scattering, the same coupled lobe on the specular normal with ``rho_ss``.

``_shade`` shades a tile on the chosen backend and box-averages it by ``factor``; NumPy works on
256^2 sub-blocks so that its ~70 float32 temporaries stay in cache.
"""

from __future__ import annotations

import math

import numpy as np

from services.render.cl import _shade_opencl
from services.render.lobes import _MAX_LOBES, _N_MU
from services.render.setup import _Block, _Setup, _sub_block
from services.surfaces import central_slopes

__all__: list[str] = []

_NUMPY_BLOCK = 256


def _lookup(tables: np.ndarray, idx: np.ndarray | None, mu: np.ndarray) -> np.ndarray:
    """Linear interpolation of the ``a(mu)`` tables (one per lobe set; per pixel via idx)."""
    x = np.clip(mu, 0.0, 1.0) * np.float32(_N_MU - 1)
    i = np.minimum(x.astype(np.int32), _N_MU - 2)
    t = x - i
    if idx is None:
        tab = tables[0]
        return tab[i] * (1 - t) + tab[i + 1] * t
    return tables[idx, i] * (1 - t) + tables[idx, i + 1] * t


def _light_geometry(setup: _Setup, b: _Block, h: int, w: int):
    """Direction to the light (lx, ly, lz) and the irradiance factor per pixel (or scalars)."""
    f32 = np.float32
    if setup.light_pos is None:
        lx, ly, lz = (f32(c) for c in setup.light_dir)
        return lx, ly, lz, f32(1.0)
    H, W = setup.shape
    halo = setup.halo
    px = ((np.arange(b.x0, b.x1, dtype=f32) + f32(0.5 - W / 2)) * f32(setup.dx))[None, :]
    py = ((f32(H / 2 - 0.5) - np.arange(b.y0, b.y1, dtype=f32)) * f32(setup.dx))[:, None]
    P = setup.light_pos.astype(f32)
    dxl, dyl = P[0] - px, P[1] - py
    dzl = P[2] - b.zpad[halo:halo + h, halo:halo + w]
    d2 = dxl * dxl + dyl * dyl + dzl * dzl
    rinv = 1.0 / np.sqrt(d2)
    # |P|^2 / r^2: unit irradiance at normal incidence at the map's centre
    return dxl * rinv, dyl * rinv, dzl * rinv, f32(float(setup.light_pos @ setup.light_pos)) / d2


def _shade_numpy(setup: _Setup, b: _Block) -> np.ndarray:
    """Full-resolution radiance (h, w, C) of one block: the reference implementation."""
    f32 = np.float32
    halo = setup.halo
    p, q = central_slopes(b.zpad, halo, setup.dx)
    h, w = p.shape
    ninv = 1.0 / np.sqrt(1.0 + p * p + q * q)
    nx, ny, nz = -p * ninv, -q * ninv, ninv
    vx, vy, vz = (f32(c) for c in setup.view)
    lx, ly, lz, irr = _light_geometry(setup, b, h, w)
    hx, hy, hz = lx + vx, ly + vy, lz + vz
    hinv = 1.0 / np.sqrt(hx * hx + hy * hy + hz * hz)
    hx, hy, hz = hx * hinv, hy * hinv, hz * hinv
    vh = hx * vx + hy * vy + hz * vz
    nl = nx * lx + ny * ly + nz * lz
    nv = nx * vx + ny * vy + nz * vz
    nh = nx * hx + ny * hy + nz * hz

    params = setup.set_params
    per = params[0] if b.idx is None else params[b.idx]  # (S,) or (h, w, S)
    eta, abar = per[..., 0], per[..., 1]
    # Beckmann D (Walter et al. 2007, eq. 25), summed over the lobes
    c2 = np.maximum(nh * nh, f32(1e-12))
    tan2 = (1.0 - c2) / c2
    d = np.zeros_like(c2)
    for k in range(_MAX_LOBES):
        coef = per[..., 4 + 2 * k]
        if b.idx is None and coef == 0:
            continue
        d += coef * np.exp(-tan2 * per[..., 3 + 2 * k])
    d = np.where(nh > 0, d / (c2 * c2), f32(0))
    # exact dielectric Fresnel at v.h (Walter et al. 2007, eq. 22)
    ci = np.clip(vh, 0.0, 1.0)
    ct = np.sqrt(np.maximum(1.0 - (1.0 - ci * ci) / (eta * eta), 0.0))
    rs = (ci - eta * ct) / (ci + eta * ct)
    rp = (eta * ci - ct) / (eta * ci + ct)
    fres = 0.5 * (rs * rs + rp * rp)
    # Cook-Torrance shadowing-masking (eq. 5)
    vhs = np.maximum(vh, f32(1e-6))
    g = np.clip(np.minimum(2.0 * nh * nv / vhs, 2.0 * nh * nl / vhs), 0.0, 1.0)
    ok = (nl > 0) & (nv > 0)
    spec_geo = np.where(ok, d * fres * g / (4.0 * np.where(ok, nv, f32(1))), f32(0)) * irr
    # diffuse normals: given, or the blurred displacement's, or the specular ones
    if b.dn is not None:
        nrm = np.sqrt(np.sum(b.dn * b.dn, axis=-1))
        good = nrm > 0
        nrm = np.where(good, nrm, f32(1))
        dnx = np.where(good, b.dn[..., 0] / nrm, f32(0))
        dny = np.where(good, b.dn[..., 1] / nrm, f32(0))
        dnz = np.where(good, b.dn[..., 2] / nrm, f32(1))
    elif b.zblur is not None:
        pd, qd = central_slopes(b.zblur, halo, setup.dx)
        dinv = 1.0 / np.sqrt(1.0 + pd * pd + qd * qd)
        dnx, dny, dnz = -pd * dinv, -qd * dinv, dinv
    else:
        dnx, dny, dnz = nx, ny, nz
    mul = np.maximum(dnx * lx + dny * ly + dnz * lz, f32(0))
    muv = np.maximum(dnx * vx + dny * vy + dnz * vz, f32(0))
    diff_geo = mul * irr * f32(1 / math.pi)
    tabs = setup.tables
    a_dl, a_dv = _lookup(tabs, b.idx, mul), _lookup(tabs, b.idx, muv)
    if setup.has_ss:
        ss_geo = np.where(ok, nl, f32(0)) * irr * f32(1 / math.pi)
        a_sl, a_sv = _lookup(tabs, b.idx, np.maximum(nl, 0)), _lookup(tabs, b.idx, np.maximum(nv, 0))
    ks, kd, kss = (f32(k) for k in setup.pol_weights)
    out = np.empty((h, w, setup.channels), np.float32)
    for c in range(setup.channels):
        rho_s = b.spec[..., min(c, b.spec.shape[2] - 1)]
        rho_d = b.diff[..., min(c, b.diff.shape[2] - 1)]
        # Kelemen & Szirmay-Kalos 2001: the subsurface terms get what the specular lobe leaves
        tb = np.maximum(1.0 - rho_s * abar, f32(1e-6))
        t_dl = np.maximum(1.0 - rho_s * a_dl, f32(0))
        t_dv = np.maximum(1.0 - rho_s * a_dv, f32(0))
        acc = ks * rho_s * spec_geo + kd * rho_d * t_dl * t_dv / tb * diff_geo
        if setup.has_ss:
            rho_ss = b.ss[..., min(c, b.ss.shape[2] - 1)]
            t_sl = np.maximum(1.0 - rho_s * a_sl, f32(0))
            t_sv = np.maximum(1.0 - rho_s * a_sv, f32(0))
            acc = acc + kss * rho_ss * t_sl * t_sv / tb * ss_geo
        out[..., c] = acc
    return out


def _downsample(block: np.ndarray, factor: int) -> np.ndarray:
    """Box (area) average over factor x factor blocks, in linear space."""
    if factor == 1:
        return block
    h, w, c = block.shape
    return block.reshape(h // factor, factor, w // factor, factor, c).mean(axis=(1, 3), dtype=np.float32)


def _shade(setup: _Setup, b: _Block, factor: int) -> np.ndarray:
    if setup.backend == "opencl":
        return _shade_opencl(setup, b, factor)
    # NumPy: sub-blocks small enough that the ~70 temporaries stay in cache (2x faster than
    # whole 2048^2 tiles on the reference machine)
    h, w = b.y1 - b.y0, b.x1 - b.x0
    step = max(factor, _NUMPY_BLOCK // factor * factor)
    if h <= step and w <= step:
        return _downsample(_shade_numpy(setup, b), factor)
    out = np.empty((h // factor, w // factor, setup.channels), np.float32)
    for r in range(0, h, step):
        for c in range(0, w, step):
            r1, c1 = min(h, r + step), min(w, c + step)
            sub = _shade_numpy(setup, _sub_block(b, r, r1, c, c1, setup.halo))
            out[r // factor:r1 // factor, c // factor:c1 // factor] = _downsample(sub, factor)
    return out
