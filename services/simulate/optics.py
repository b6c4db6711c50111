"""The specular BRDF as the simulation evaluates it, and its tables over the normal.

``_spec_cos`` is ``f_s(n, l, v) max(n.l, 0)`` of the two-lobe Beckmann Cook-Torrance BRDF of
``services.brdf`` (Fresnel eta 1.33), in float32 with the per-direction factors computed once.
Extended sources are integrated over their cap (equal-area Fibonacci samples), the continuous
LED sphere by Gauss-Laguerre quadrature in the Beckmann half vector (``u = tan^2 theta_h /
m^2``); both through tables over the normal's (nx, ny) (``_GRID`` x ``_GRID`` nodes for tilts
up to 75 degrees), filled lazily where the pixels' normals fall, cached per rig and BRDF.
"""

from __future__ import annotations

import math
from functools import lru_cache

import numpy as np

from services import brdf

__all__ = ["DEFAULT_LOBES"]

DEFAULT_LOBES: tuple[dict[str, float], ...] = tuple(dict(lobe) for lobe in brdf.DEFAULT_LOBES)
_VIEW = np.array([0.0, 0.0, 1.0])
# Table nodes per axis over the normal's (nx, ny); 97 left a 0.1 % interpolation error that
# moved the (nearly degenerate) cheek BRDF fit by 20 %.
_GRID = 193
_TILT_MAX = math.sin(math.radians(75.0))  # table range; steeper normals are clamped
_LAGUERRE_U, _LAGUERRE_PHI = 12, 24


def _lobes_key(lobes) -> tuple[tuple[float, float], ...]:
    return tuple((float(lobe["m"]), float(lobe["weight"])) for lobe in brdf.validate_lobes(list(lobes)))


def _dot3(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(N, 3) x (K, 3) -> (N, K) dot products, without BLAS (an inner size of 3 makes a
    threaded matmul slower than three broadcast multiply-adds)."""
    return a[:, :1] * b[:, 0] + a[:, 1:2] * b[:, 1] + a[:, 2:3] * b[:, 2]


def _spec_cos(n: np.ndarray, l: np.ndarray, lobes_key, eta: float, v: np.ndarray = _VIEW) -> np.ndarray:
    """``f_s(n, l, v) * max(n.l, 0)`` for normals (N, 3) against directions (K, 3): (N, K) float32.

    The same BRDF as :func:`services.brdf.specular_two_lobe` (which tests compare it with),
    evaluated in float32 with the per-direction factors (half vector, Fresnel) computed once.
    """
    l = np.asarray(l, np.float64).reshape(-1, 3)
    hv = l + v
    hv /= np.maximum(np.linalg.norm(hv, axis=1, keepdims=True), 1e-12)
    vh = np.clip(hv @ v, 1e-6, 1.0)
    fres = brdf.fresnel_dielectric(vh, eta).astype(np.float32)
    n32 = np.asarray(n, np.float32)
    nl = _dot3(n32, l.astype(np.float32))
    nh = _dot3(n32, hv.astype(np.float32))
    nv = np.maximum(n32 @ v.astype(np.float32), 1e-6)[:, None]
    ok = (nl > 0) & (nh > 0)
    nh = np.clip(nh, 1e-4, 1.0)
    nh2 = nh * nh
    tan2 = (1.0 - nh2) / nh2
    d = np.zeros_like(nh)
    for m, wt in lobes_key:
        if wt > 0:
            # Clamp the exponent: float32 denormals (exp below -87) are very slow to compute.
            arg = np.maximum(tan2 * np.float32(-1.0 / (m * m)), np.float32(-60.0))
            e = np.exp(arg)
            e[arg <= -60.0] = 0.0
            d += np.float32(wt / (math.pi * m * m)) * e
    d /= nh2 * nh2
    inv_vh = (1.0 / vh).astype(np.float32)[None, :]
    g = np.minimum(np.float32(1.0), 2.0 * nh * np.minimum(nv, np.maximum(nl, 0.0)) * inv_vh)
    d *= g
    d *= fres[None, :] / (4.0 * nv)
    d[~ok] = 0.0
    return d


def _grid_normals(size: int = _GRID) -> np.ndarray:
    """Unit normals at the table nodes, (size * size, 3), row j <-> ny, column i <-> nx."""
    axis = np.linspace(-_TILT_MAX, _TILT_MAX, size)
    nx, ny = np.meshgrid(axis, axis, indexing="xy")  # row j <-> ny = axis[j]
    r = np.sqrt(nx * nx + ny * ny)
    s = np.where(r > _TILT_MAX, _TILT_MAX / np.maximum(r, 1e-12), 1.0)
    nx, ny = nx * s, ny * s
    return np.stack([nx, ny, np.sqrt(np.maximum(1.0 - nx * nx - ny * ny, 0.0))], axis=-1).reshape(-1, 3)


_GRID_NORMALS = _grid_normals()


def _cap_samples(direction, solid_angle: float) -> tuple[np.ndarray, np.ndarray]:
    """Equal-area samples (Fibonacci spiral) of a uniform cap: directions (K, 3) and solid
    angles (K,) summing to ``solid_angle``; a point source is one sample of weight 1."""
    d = np.asarray(direction, np.float64)
    if solid_angle <= 0:
        return d[None, :], np.ones(1)
    # Sample spacing ~0.05 rad resolves the narrow lobe (m = 0.05 spans ~0.08 rad in l) to
    # about 1.5 % of the peak.
    k = int(np.clip(round(solid_angle / 0.05**2), 16, 400))
    cos_a = 1.0 - solid_angle / (2 * math.pi)
    j = np.arange(k) + 0.5
    cos_t = 1.0 - (1.0 - cos_a) * j / k
    sin_t = np.sqrt(np.maximum(0.0, 1.0 - cos_t * cos_t))
    phi = j * math.pi * (3.0 - math.sqrt(5.0))
    t1 = np.cross(d, [1.0, 0.0, 0.0] if abs(d[0]) < 0.9 else [0.0, 1.0, 0.0])
    t1 /= np.linalg.norm(t1)
    t2 = np.cross(d, t1)
    dirs = (sin_t * np.cos(phi))[:, None] * t1 + (sin_t * np.sin(phi))[:, None] * t2 + cos_t[:, None] * d
    return dirs, np.full(k, solid_angle / k)


class _NodeTable:
    """A table over the normal grid, filled lazily: only the nodes the pixels' normals fall
    between are computed (a skin patch's normals cover a fraction of the hemisphere, a flat
    test patch four nodes). ``fn(normals (M, 3)) -> (M, C)`` computes nodes."""

    def __init__(self, channels: int, fn):
        self.values = np.zeros((_GRID * _GRID, channels), np.float32)
        self.done = np.zeros(_GRID * _GRID, bool)
        self.fn = fn

    def ensure(self, nodes: np.ndarray) -> np.ndarray:
        todo = nodes[~self.done[nodes]]
        if todo.size:
            chunk = 4096
            for s in range(0, todo.size, chunk):
                idx = todo[s:s + chunk]
                self.values[idx] = self.fn(_GRID_NORMALS[idx])
            self.done[todo] = True
        return self.values.reshape(_GRID, _GRID, -1)


def _cap_spec(normals, lights_key, lobes_key, eta) -> np.ndarray:
    """Specular ``int f_s cos`` over each extended light's cap, per unit radiance: (M, L)."""
    out = np.zeros((len(normals), len(lights_key)), np.float32)
    m_max = max(m for m, wt in lobes_key if wt > 0)
    for i, (direction, sa) in enumerate(lights_key):
        dirs, wts = _cap_samples(direction, sa)
        # Only normals near the source's half vector see its specular reflection: beyond
        # the cap's half-vector radius plus 5 RMS slopes of the widest lobe, D < e^-25.
        hc = np.asarray(direction) + _VIEW
        hc /= np.linalg.norm(hc)
        cap = math.acos(max(-1.0, 1.0 - sa / (2 * math.pi)))
        reach = 0.5 * cap + math.atan(5.0 * m_max) + math.radians(2.0)
        near = np.nonzero(normals @ hc > math.cos(min(reach, math.pi)))[0]
        if near.size:
            out[near, i] = _spec_cos(normals[near], dirs, lobes_key, eta) @ wts.astype(np.float32)
    return out


def _cap_irradiance(normals, lights_key) -> np.ndarray:
    """Lambertian ``int max(n.l, 0)`` over each light's cap, per unit radiance: (M, L)."""
    out = np.zeros((len(normals), len(lights_key)), np.float32)
    n32 = normals.astype(np.float32)
    for i, (direction, sa) in enumerate(lights_key):
        dirs, wts = _cap_samples(direction, sa)
        out[:, i] = np.maximum(_dot3(n32, dirs.astype(np.float32)), 0.0) @ wts.astype(np.float32)
    return out


@lru_cache(maxsize=16)
def _light_tables(lights_key, lobes_key, eta: float) -> tuple[_NodeTable, _NodeTable]:
    """Per extended light and unit radiance, over the normal grid: specular reflectance and
    Lambertian irradiance (lazily filled (G, G, L) tables)."""
    return (_NodeTable(len(lights_key), lambda n: _cap_spec(n, lights_key, lobes_key, eta)),
            _NodeTable(len(lights_key), lambda n: _cap_irradiance(n, lights_key)))


def _sphere_moments(normals, lobes_key, eta) -> np.ndarray:
    """Continuous sphere of unit radiance: ``int f_s cos [1, l_x, l_y, l_z] d omega`` per
    normal (M, 4), by Gauss-Laguerre quadrature in u = tan^2(theta_h) / m^2.

    With that substitution ``D(h) (n.h) d omega_h = exp(-u) du dphi / (2 pi)``, so each lobe
    contributes ``w sum_ij (a_i / N_phi) F G (v.h) / ((n.v)(n.h)) [1, l]`` over the nodes u_i
    (weights a_i) and evenly spaced azimuths, with l the mirror of v about h.
    """
    v = _VIEW
    u, a = np.polynomial.laguerre.laggauss(_LAGUERRE_U)
    phi = (np.arange(_LAGUERRE_PHI) + 0.5) * (2 * math.pi / _LAGUERRE_PHI)
    t1 = np.cross(normals, [1.0, 0.0, 0.0])
    t1 /= np.linalg.norm(t1, axis=1, keepdims=True)
    t2 = np.cross(normals, t1)
    nv = np.maximum(normals @ v, 1e-6)
    out = np.zeros((len(normals), 4))
    ring = np.cos(phi)[None, :, None] * t1[:, None, :] + np.sin(phi)[None, :, None] * t2[:, None, :]
    for m, wt in lobes_key:
        if wt <= 0:
            continue
        theta = np.arctan(m * np.sqrt(u))
        ct, st = np.cos(theta), np.sin(theta)
        for i in range(len(u)):
            h = ct[i] * normals[:, None, :] + st[i] * ring  # (M, PHI, 3)
            vh = h[..., 2]  # v = +z
            l = 2.0 * vh[..., None] * h
            l[..., 2] -= 1.0
            nl = np.einsum("nk,npk->np", normals, l)
            ok = (nl > 0) & (vh > 0)
            g = brdf.shadowing_masking(nl, nv[:, None], ct[i], vh)
            f = brdf.fresnel_dielectric(np.clip(vh, 0.0, 1.0), eta)
            val = np.where(ok, wt * (a[i] / _LAGUERRE_PHI) * f * g * vh / (nv[:, None] * ct[i]), 0.0)
            out[:, 0] += val.sum(axis=1)
            out[:, 1:] += np.einsum("np,npk->nk", val, l)
    return out.astype(np.float32)


@lru_cache(maxsize=8)
def _sphere_table(lobes_key, eta: float) -> _NodeTable:
    """Lazily filled (G, G, 4) table of :func:`_sphere_moments`."""
    return _NodeTable(4, lambda n: _sphere_moments(n, lobes_key, eta))
