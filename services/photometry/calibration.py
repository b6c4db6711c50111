"""Per-rig forward model of the gradient estimators (:func:`calibrate_rig`): tables over a
grid of normals of what a two-lobe Beckmann (or Lambertian) surface gives under the rig's
actual lights (finite caps, SPEC section 4 weights), their inversion by Newton's method, and
the full-on responses that normalize the albedos."""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from scipy.interpolate import RectBivariateSpline

from services import brdf
from services.photometry._common import (
    _EPS,
    LUMA,
    normalize,
)

# ----------------------------------------------------------------------- rig calibration

#: Pixels per block of the per-pixel stages (lookups, Newton): bounds their temporaries
#: (about 200 bytes per pixel); results do not depend on it.
BLOCK_PIXELS = 1 << 18


def pixel_blocks(count: int, block: int):
    """Slices of ``range(count)`` of at most ``block`` items."""
    block = max(int(block), 1)
    for start in range(0, int(count), block):
        yield slice(start, min(start + block, int(count)))



@dataclass
class RigCalibration:
    """Forward tables of a rig (see :func:`calibrate_rig`).

    ``axis`` gives the true normals' nx (columns) and ny (rows) on a regular square grid;
    ``tables[model]`` (G, G, 4) holds, for a unit albedo with that normal, the full-on
    radiance ``F_c`` and the gradient vector ``F_g = 2 F_k - F_c`` (k = x, y, z) per unit
    light intensity; ``model`` is ``"specular"`` (the two-lobe Beckmann BRDF with ``lobes``
    and ``eta``) or ``"diffuse"`` (Lambertian). ``white`` is the full-on radiance of a white
    Lambertian diffuser facing the camera, per RGB channel.
    """

    kind: str
    view: np.ndarray
    axis: np.ndarray
    tables: dict[str, np.ndarray]
    white: np.ndarray
    lobes: list[dict[str, float]]
    eta: float
    max_tilt_deg: float
    block_pixels: int = BLOCK_PIXELS
    _cache: dict[str, Any] = field(default_factory=dict, repr=False)

    def estimate(self, model: str) -> np.ndarray:
        """(G, G, 3): the normal the uncorrected estimator returns for each table normal."""
        key = f"est:{model}"
        if key not in self._cache:
            g = normalize(self.tables[model][..., 1:])
            self._cache[key] = normalize(g + self.view) if model == "specular" else g
        return self._cache[key]

    def valid_tilt_deg(self, model: str) -> float:
        """Largest tilt below which the forward map is one-to-one (its Jacobian positive):
        the range over which :meth:`correct` inverts it."""
        key = f"tilt:{model}"
        if key not in self._cache:
            _, jac = self._inverse_tables(model)
            det = jac[..., 0, 0] * jac[..., 1, 1] - jac[..., 0, 1] * jac[..., 1, 0]
            nx, ny = np.meshgrid(self.axis, self.axis, indexing="xy")
            tilt = np.degrees(np.arcsin(np.minimum(np.hypot(nx, ny), 1.0)))
            bad = (det <= 0) & (tilt <= self.max_tilt_deg)
            step = math.degrees(self.axis[1] - self.axis[0])
            limit = float(tilt[bad].min()) - 2 * step if np.any(bad) else self.max_tilt_deg
            self._cache[key] = max(limit, 0.0)
        return self._cache[key]

    def _inverse_tables(self, model: str) -> tuple[np.ndarray, np.ndarray]:
        key = f"inv:{model}"
        if key not in self._cache:
            est = self.estimate(model)[..., :2]
            step = self.axis[1] - self.axis[0]
            jac = np.stack([np.gradient(est, step, axis=1), np.gradient(est, step, axis=0)], -1)
            self._cache[key] = (est, jac)  # jac[..., i, j] = d est_i / d n_j (j: x, y)
        return self._cache[key]

    def _lookup(self, table: np.ndarray, xy: np.ndarray) -> np.ndarray:
        """Bilinear lookup of a (G, G, ...) table at (P, 2) normal components -> (P, ...);
        positions beyond the tabulated disc are clamped radially onto its edge."""
        lim = self.axis[-1]
        r = np.hypot(xy[:, 0], xy[:, 1])
        xy = xy * np.minimum(1.0, lim / np.maximum(r, _EPS))[:, None]
        n = len(self.axis)
        step = self.axis[1] - self.axis[0]
        fx = np.clip((xy[:, 0] - self.axis[0]) / step, 0.0, n - 1.000001)
        fy = np.clip((xy[:, 1] - self.axis[0]) / step, 0.0, n - 1.000001)
        ix, iy = fx.astype(np.intp), fy.astype(np.intp)
        tx, ty = (fx - ix)[:, None], (fy - iy)[:, None]
        flat = table.reshape(n * n, -1)
        i = iy * n + ix
        v00, v01 = np.take(flat, i, axis=0), np.take(flat, i + 1, axis=0)
        v10, v11 = np.take(flat, i + n, axis=0), np.take(flat, i + n + 1, axis=0)
        out = (v00 + (v01 - v00) * tx) * (1 - ty) + (v10 + (v11 - v10) * tx) * ty
        return out.reshape((len(xy),) + table.shape[2:])

    def _coefficients(self, key: str, table: np.ndarray) -> np.ndarray:
        """(4 C, G G): per cell (by its lower corner) the bilinear coefficients of a (G, G, C)
        table, ``v = c0 + tx c1 + ty c2 + tx ty c3``; built once per calibration, so a lookup
        is one gather of 4 C rows."""
        ck = f"coef:{key}"
        if ck not in self._cache:
            t = np.asarray(table, dtype=np.float64)
            g = t.shape[0]
            t = t.reshape(g, g, -1)
            c = np.zeros((g, g, 4, t.shape[-1]))
            v00, v01, v10, v11 = t[:-1, :-1], t[:-1, 1:], t[1:, :-1], t[1:, 1:]
            c[:-1, :-1, 0], c[:-1, :-1, 1], c[:-1, :-1, 2] = v00, v01 - v00, v10 - v00
            c[:-1, :-1, 3] = v11 - v01 - v10 + v00
            self._cache[ck] = np.ascontiguousarray(c.reshape(g * g, -1).T)
        return self._cache[ck]

    def _cells(self, x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Cell index and position within the cell of normal components (P,), (P,); positions
        beyond the tabulated disc are clamped radially onto its edge (as :meth:`_lookup`)."""
        lim = self.axis[-1]
        s = np.minimum(1.0, lim / np.maximum(np.hypot(x, y), _EPS))
        n = len(self.axis)
        step = self.axis[1] - self.axis[0]
        fx = np.clip((x * s - self.axis[0]) / step, 0.0, n - 1.000001)
        fy = np.clip((y * s - self.axis[0]) / step, 0.0, n - 1.000001)
        ix, iy = fx.astype(np.intp), fy.astype(np.intp)
        return iy * n + ix, fx - ix, fy - iy

    def _interp(self, key: str, table: np.ndarray, x: np.ndarray, y: np.ndarray, *,
                derivatives: bool = False):
        """Bilinear values (C, P) of ``table`` at normal components ``x``, ``y`` (P,); with
        ``derivatives`` also their exact derivatives by nx and ny (the bilinear patch's)."""
        coef = self._coefficients(key, table)
        c = coef.shape[0] // 4
        idx, tx, ty = self._cells(x, y)
        t = np.take(coef, idx, axis=1)
        c0, c1, c2, c3 = t[:c], t[c:2 * c], t[2 * c:3 * c], t[3 * c:]
        val = c0 + tx * c1 + ty * (c2 + tx * c3)
        if not derivatives:
            return val
        step = self.axis[1] - self.axis[0]
        return val, (c1 + ty * c3) / step, (c2 + tx * c3) / step

    def jacobian(self, model: str) -> np.ndarray:
        """(G, G, 4, 2): derivatives of ``tables[model]`` by the normal's nx and ny."""
        key = f"jac:{model}"
        if key not in self._cache:
            t = self.tables[model]
            step = self.axis[1] - self.axis[0]
            self._cache[key] = np.stack([np.gradient(t, step, axis=1), np.gradient(t, step, axis=0)], -1)
        return self._cache[key]

    def forward(self, normals: np.ndarray, model: str) -> np.ndarray:
        """``(..., 4)``: full-on radiance and gradient vector of a unit albedo with ``normals``
        (bilinear in the table; tilts beyond the table are clamped to its edge)."""
        n = np.asarray(normals).reshape(-1, 3)
        out = np.empty((len(n), 4))
        for sl in pixel_blocks(len(n), self.block_pixels):
            nb = n[sl].astype(np.float64)
            out[sl] = self._interp(model, self.tables[model], nb[:, 0], nb[:, 1]).T
        return out.reshape(np.shape(normals)[:-1] + (4,))

    def full_response(self, normals: np.ndarray, model: str) -> np.ndarray:
        """Full-on radiance of a unit albedo with the given normals."""
        n = np.asarray(normals).reshape(-1, 3)
        out = np.empty(len(n))
        for sl in pixel_blocks(len(n), self.block_pixels):
            nb = n[sl].astype(np.float64)
            out[sl] = self._interp(f"full:{model}", self.tables[model][..., :1], nb[:, 0], nb[:, 1])[0]
        return out.reshape(np.shape(normals)[:-1])

    def correct(self, normals: np.ndarray, model: str, *, iterations: int = 12) -> np.ndarray:
        """Map estimator normals to true normals by inverting the forward table.

        Per pixel, Newton's method on the bilinearly interpolated table of estimates (with the
        bilinear patch's own derivatives), started at the estimate itself and kept within
        :meth:`valid_tilt_deg`; each pixel stops when its step is below 1e-9, so its result
        depends on its own value only, whatever the block (``block_pixels``); pixels
        estimated beyond that range keep the raw estimate. Cost O(H W) lookups of a
        2-channel table per iteration.
        """
        n = np.asarray(normals)
        flat = n.reshape(-1, 3)
        out = np.empty(flat.shape, dtype=n.dtype)
        for sl in pixel_blocks(len(flat), self.block_pixels):
            out[sl] = self._correct_block(flat[sl].astype(np.float64), model, int(iterations))
        return out.reshape(n.shape)

    def _correct_block(self, flat: np.ndarray, model: str, iterations: int) -> np.ndarray:
        est, _ = self._inverse_tables(model)
        lim = math.sin(math.radians(self.valid_tilt_deg(model)))
        inside = np.flatnonzero(np.hypot(flat[:, 0], flat[:, 1]) <= lim)
        tx_, ty_ = flat[inside, 0], flat[inside, 1]
        x, y = tx_.copy(), ty_.copy()
        act = np.arange(len(inside))
        for _ in range(iterations):
            if act.size == 0:
                break
            xa, ya = x[act], y[act]
            f, fx, fy = self._interp(f"est:{model}", est, xa, ya, derivatives=True)
            r0, r1 = tx_[act] - f[0], ty_[act] - f[1]
            det = fx[0] * fy[1] - fy[0] * fx[1]  # d est_i / d n_j: fx[i] = d est_i / d nx
            det = np.where(np.abs(det) < 1e-6, 1e-6, det)
            d0 = (fy[1] * r0 - fy[0] * r1) / det
            d1 = (fx[0] * r1 - fx[1] * r0) / det
            size = np.hypot(d0, d1)
            k = np.minimum(1.0, 0.05 / np.maximum(size, _EPS))
            xa = xa + d0 * k
            ya = ya + d1 * k
            kr = np.minimum(1.0, lim / np.maximum(np.hypot(xa, ya), _EPS))
            x[act], y[act] = xa * kr, ya * kr
            act = act[size >= 1e-9]
        out = flat.copy()
        r2 = np.minimum(x * x + y * y, 1.0 - 1e-9)
        out[inside, 0], out[inside, 1], out[inside, 2] = x, y, np.sqrt(1.0 - r2)
        return normalize(out)


def _cap_samples(direction: np.ndarray, solid_angle: float, count: int) -> tuple[np.ndarray, np.ndarray]:
    """Deterministic, equal-area samples of a spherical cap (Fibonacci spiral)."""
    d = normalize(np.asarray(direction, dtype=np.float64))
    if solid_angle <= 0 or count <= 1:
        return d[None, :], np.ones(1)
    cos_a = 1.0 - solid_angle / (2 * math.pi)
    j = np.arange(count) + 0.5
    cos_t = 1.0 - (1.0 - cos_a) * j / count
    sin_t = np.sqrt(np.maximum(0.0, 1.0 - cos_t**2))
    phi = j * math.pi * (3.0 - math.sqrt(5.0))
    local = np.stack([sin_t * np.cos(phi), sin_t * np.sin(phi), cos_t], axis=-1)
    t1 = np.cross(d, [1.0, 0, 0] if abs(d[0]) < 0.9 else [0, 1.0, 0])
    t1 /= np.linalg.norm(t1)
    t2 = np.cross(d, t1)
    world = local[:, :1] * t1 + local[:, 1:2] * t2 + local[:, 2:] * d
    return world, np.full(count, 1.0 / count)


def _rig_samples(lights: Sequence[Any], samples_per_light: int):
    """Sample directions, irradiance weights (luma) and per-sample pattern weights."""
    dirs, irr, pattern, rgb = [], [], [], []
    for light in lights:
        d = np.asarray(_get(light, "direction"), dtype=np.float64)
        sa = float(_get(light, "solid_angle_sr", 0.0))
        inten = np.asarray(_get(light, "intensity", (1.0, 1.0, 1.0)), dtype=np.float64).reshape(-1)
        if inten.size == 1:
            inten = np.repeat(inten, 3)
        s, w = _cap_samples(d, sa, samples_per_light)
        scale = sa if sa > 0 else 1.0  # an area source's intensity is radiance
        centre = normalize(d)
        dirs.append(s)
        irr.append(w * scale * float(LUMA @ inten))
        rgb.append(np.outer(w * scale, inten))
        pattern.append(np.repeat(0.5 * (1.0 + centre)[None, :], len(s), axis=0))
    return np.concatenate(dirs), np.concatenate(irr), np.concatenate(pattern), np.concatenate(rgb)


def _white_of_samples(samples) -> np.ndarray:
    """RGB full-on radiance of a white Lambertian diffuser facing +z from ``_rig_samples``."""
    return (np.maximum(samples[0] @ np.array([0.0, 0.0, 1.0]), 0.0) / math.pi) @ samples[3]


def white_radiance(lights: Sequence[Any] | None, *, radiance: float = 1.0,
                   samples_per_light: int = 300) -> np.ndarray:
    """RGB full-on radiance of a white (reflectance 1) Lambertian diffuser facing the camera
    (+z) under a rig's lights, in the lights' units: ``sum_i int_cap_i L_i (n.w) / pi dw``
    (each light a uniform cap of its solid angle, as :func:`calibrate_rig` samples it; a point
    source ``E_i (n.w_i) / pi``); ``radiance`` for the continuous sphere (``lights`` None or
    empty). The same value as ``calibrate_rig(lights).white``: what the radiometric calibration
    divides a white standard's camera value by (docs/measurement.md section 3.5).
    """
    if lights is None or len(lights) == 0:
        return np.full(3, float(radiance))
    return _white_of_samples(_rig_samples(lights, samples_per_light))


def _get(obj: Any, key: str, default: Any = None) -> Any:
    if isinstance(obj, Mapping):
        return obj.get(key, default)
    return getattr(obj, key, default)


def _lobe_cos(model, normals, dirs, view, lobes, eta) -> np.ndarray:
    """BRDF times cosine for (N, 3) normals against (M, 3) light directions -> (N, M).

    The same Cook-Torrance terms as :func:`services.brdf.specular_two_lobe`, arranged so that
    everything depending on the light alone (half vector, Fresnel) is computed once per light
    sample: with a fixed view the half vector does not depend on the normal.
    """
    nl = normals @ dirs.T
    if model == "diffuse":
        return np.maximum(nl, 0.0) / math.pi
    h = normalize(dirs + view)
    vh = np.maximum(h @ view, _EPS)
    fres = brdf.fresnel_dielectric(vh, eta)
    nh = normals @ h.T
    nv = (normals @ view)[:, None]
    ok = (nl > 0) & (nv > 0) & (nh > 0)
    nh_c = np.where(ok, nh, 1.0)
    c2 = nh_c * nh_c
    tan2 = (1.0 - c2) / c2
    d = np.zeros_like(nl)
    for lobe in lobes:
        m2 = lobe["m"] ** 2
        d += (lobe["weight"] / (math.pi * m2)) * np.exp(-tan2 / m2)
    d /= c2 * c2
    g = np.minimum(1.0, 2.0 * nh_c * np.minimum(nv, np.maximum(nl, 0.0)) / vh)
    return np.where(ok, d * fres * g / (4.0 * np.where(ok, nv, 1.0)), 0.0)


def _discrete_forward(model, normals, view, lobes, eta, samples, chunk=512):
    dirs, irr, pattern, _ = samples
    basis = _discrete_basis(model, normals, view, eta, samples)
    if basis is not None:
        if model == "diffuse":
            return basis.copy()
        tan2, common = basis
        d = np.zeros_like(tan2)
        for lobe in lobes:
            m2 = lobe["m"] ** 2
            d += (lobe["weight"] / (math.pi * m2)) * np.exp(-tan2 / m2)
        f = d * common
        out = np.empty((len(normals), 4))
        out[:, 0] = f.sum(axis=1)
        out[:, 1:] = f @ pattern
        return out
    out = np.zeros((len(normals), 4))
    for s in range(0, len(normals), chunk):
        f = _lobe_cos(model, normals[s : s + chunk], dirs, view, lobes, eta) * irr[None]
        out[s : s + chunk, 0] = f.sum(axis=1)
        out[s : s + chunk, 1:] = f @ pattern
    return out


_BASIS_CACHE: dict[tuple, Any] = {}
_BASIS_MAX_ENTRIES = 24_000_000  # normals x light samples kept (two float64 arrays: 384 MB)


def _discrete_basis(model, normals, view, eta, samples):
    """What a discrete rig's forward tables share across lobes, computed once per rig,
    view, index and grid (the BRDF rounds recalibrate the same rig with new lobes): the
    diffuse forward table, or for the specular model ``tan^2 theta_h`` and the lobe-free
    factor ``F G / (4 n.v cos^4 theta_h)`` times each sample's irradiance, per (normal,
    sample). None where that would exceed ``_BASIS_MAX_ENTRIES``."""
    dirs, irr, pattern, _ = samples
    if len(normals) * len(dirs) > _BASIS_MAX_ENTRIES:
        return None
    import hashlib

    h = hashlib.sha1()
    for arr in (normals, view, dirs, irr, pattern):
        h.update(np.ascontiguousarray(arr, dtype=np.float64).tobytes())
    key = (model, float(eta), h.hexdigest())
    if key not in _BASIS_CACHE:
        if len(_BASIS_CACHE) >= 4:  # two rigs: diffuse and specular each
            _BASIS_CACHE.pop(next(iter(_BASIS_CACHE)))
        if model == "diffuse":
            f = _lobe_cos(model, normals, dirs, view, (), eta) * irr[None]
            out = np.empty((len(normals), 4))
            out[:, 0] = f.sum(axis=1)
            out[:, 1:] = f @ pattern
            _BASIS_CACHE[key] = out
        else:
            nl = normals @ dirs.T
            hv = normalize(dirs + view)
            vh = np.maximum(hv @ view, _EPS)
            fres = brdf.fresnel_dielectric(vh, eta)
            nh = normals @ hv.T
            nv = (normals @ view)[:, None]
            ok = (nl > 0) & (nv > 0) & (nh > 0)
            nh_c = np.where(ok, nh, 1.0)
            c2 = nh_c * nh_c
            tan2 = (1.0 - c2) / c2
            g = np.minimum(1.0, 2.0 * nh_c * np.minimum(nv, np.maximum(nl, 0.0)) / vh)
            common = np.where(ok, fres * g / (4.0 * np.where(ok, nv, 1.0) * c2 * c2), 0.0) * irr[None]
            _BASIS_CACHE[key] = (tan2, common)
    return _BASIS_CACHE[key]


def _sphere_forward(model, normals, view, lobes, eta, n_u=24, n_phi=48):
    """Continuous unit-radiance sphere: full-on and gradient radiances per normal.

    Specular: integrate over the half vector around n per lobe with Gauss-Laguerre nodes in
    u = tan^2(theta_h) / m^2 (the Beckmann factor exp(-u) is the weight) and uniform azimuth:
    L = sum_k w_k int exp(-u) / (2 pi cos theta_h) F G (v.h) / (n.v) P(l) du dphi.
    Diffuse: closed form, I_c = 1, I_k = 1/2 + n_k / 3.
    """
    if model == "diffuse":
        out = np.empty((len(normals), 4))
        out[:, 0] = 1.0
        out[:, 1:] = 0.5 + normals / 3.0
        return out
    u, wu = np.polynomial.laguerre.laggauss(n_u)
    phi = (np.arange(n_phi) + 0.5) * (2 * math.pi / n_phi)
    t1 = normalize(np.cross(normals, [1.0, 0.0, 0.0]))
    t1 = np.where(np.abs(normals[:, :1]) > 0.9, normalize(np.cross(normals, [0.0, 1.0, 0.0])), t1)
    t2 = np.cross(normals, t1)
    out = np.zeros((len(normals), 4))
    nv = np.maximum(normals @ view, _EPS)
    for lobe in lobes:
        m, wk = lobe["m"], lobe["weight"]
        if wk <= 0:
            continue
        theta = np.arctan(m * np.sqrt(u))
        ct, st = np.cos(theta), np.sin(theta)
        # h: (N, U, PHI, 3)
        h = (ct[None, :, None, None] * normals[:, None, None, :]
             + st[None, :, None, None] * (np.cos(phi)[None, None, :, None] * t1[:, None, None, :]
                                          + np.sin(phi)[None, None, :, None] * t2[:, None, None, :]))
        vh = np.sum(h * view, axis=-1)
        l = 2 * vh[..., None] * h - view
        nl = np.sum(normals[:, None, None, :] * l, axis=-1)
        nh = ct[None, :, None]
        g = brdf.shadowing_masking(nl, nv[:, None, None], nh, vh)
        f = brdf.fresnel_dielectric(np.clip(vh, 0, 1), eta)
        ok = (nl > 0) & (vh > 0)
        integrand = np.where(ok, f * g * vh / (nv[:, None, None] * ct[None, :, None]), 0.0)
        weight = wk * integrand * (wu[None, :, None] / n_phi)
        out[:, 0] += weight.sum(axis=(1, 2))
        out[:, 1:] += np.einsum("nup,nupk->nk", weight, 0.5 * (1.0 + l))
    return out


def calibrate_rig(
    lights: Sequence[Any] | None = None,
    *,
    view: Sequence[float] = (0.0, 0.0, 1.0),
    lobes: Sequence[Mapping[str, float]] = brdf.DEFAULT_LOBES,
    eta: float = brdf.DEFAULT_ETA,
    max_tilt_deg: float = 55.0,
    grid: int = 41,
    refine: int = 4,
    samples_per_light: int = 300,
    block_pixels: int = BLOCK_PIXELS,
) -> RigCalibration:
    """Per-rig forward model for gradient-illumination normals and albedos.

    Parameters
    ----------
    lights : sequence of lights, optional
        Each with ``direction`` (unit, surface to light), ``solid_angle_sr`` (0: a point
        source) and ``intensity`` (RGB radiance of the source; a point source's irradiance),
        as :class:`services.session.Light` or dicts. None: the continuous sphere of unit
        radiance (a ``led-sphere`` without a light list, SPEC section 4).
    view : 3 floats
        Unit direction to the camera.
    lobes, eta
        Nominal specular BRDF for the specular tables (the paper's forehead values by
        default; :func:`services.measure.process_session` refits and recalibrates).
    max_tilt_deg : float
        Largest normal tilt tabulated.
    grid : int
        Normals rendered per axis over nx, ny in [-sin(max_tilt), sin(max_tilt)].
    refine : int
        The rendered table is refined ``refine`` times per axis by bicubic splines.
    samples_per_light : int
        Equal-area samples per finite source.
    block_pixels : int
        Pixels per block of the per-pixel lookups and Newton solves that use the calibration
        (bounds their memory; the results do not depend on it).

    Returns
    -------
    RigCalibration

    Notes
    -----
    For each tabulated normal the full-on and gradient radiances of a unit-albedo surface are
    computed: for finite lights as sums over cap samples of each source (the gradient weight of
    a light is ``(1 + w_i,k) / 2`` of its centre direction, as the dome dims whole lights); for
    the continuous sphere by Gauss-Laguerre quadrature over the half vector. The Ma estimator
    is applied to those radiances and the map from estimated to true normal is inverted by
    Delaunay-linear interpolation. Cost: O(grid^2 x lights x samples_per_light), about a second.

    Examples
    --------
    >>> from services.photometry import angular_error_deg
    >>> cal = calibrate_rig(grid=9)
    >>> n = np.array([[[0.2, 0.1, math.sqrt(0.95)]]])
    >>> bool(angular_error_deg(cal.correct(n, "diffuse"), n).max() < 0.01)
    True
    """
    lobes = brdf.validate_lobes(list(lobes))
    v = normalize(np.asarray(view, dtype=np.float64))
    if not 0 < max_tilt_deg < 89:
        raise ValueError(f"max_tilt_deg must be in (0, 89), got {max_tilt_deg}")
    if grid < 5:
        raise ValueError(f"grid must be >= 5, got {grid}")
    if refine < 1:
        raise ValueError(f"refine must be >= 1, got {refine}")
    lim = math.sin(math.radians(max_tilt_deg))
    axis = np.linspace(-lim, lim, int(grid))
    nx, ny = np.meshgrid(axis, axis, indexing="xy")
    r = np.sqrt(nx**2 + ny**2)
    scale = np.where(r > lim, lim / np.maximum(r, _EPS), 1.0)
    nx, ny = nx * scale, ny * scale
    normals = np.stack([nx, ny, np.sqrt(1 - nx**2 - ny**2)], axis=-1).reshape(-1, 3)
    if lights is None or len(lights) == 0:
        kind, white = "sphere", np.ones(3)
        fwd = {m: _sphere_forward(m, normals, v, lobes, eta) for m in ("specular", "diffuse")}
    else:
        kind = "discrete"
        samples = _rig_samples(lights, samples_per_light)
        fwd = {m: _discrete_forward(m, normals, v, lobes, eta, samples) for m in ("specular", "diffuse")}
        white = _white_of_samples(samples)
    fine_axis = np.linspace(-lim, lim, (int(grid) - 1) * int(refine) + 1)
    tables = {}
    for m, out in fwd.items():
        # The radiances are smooth in the normal: refine the table by bicubic splines before
        # the inversion, which is where interpolation errors would be amplified.
        out = np.concatenate([out[:, :1], 2 * out[:, 1:] - out[:, :1]], axis=1)
        tables[m] = np.stack([RectBivariateSpline(axis, axis, out[:, j].reshape(grid, grid), kx=3, ky=3)(
            fine_axis, fine_axis) for j in range(4)], axis=-1)
    return RigCalibration(kind=kind, view=v, axis=fine_axis, tables=tables,
                          white=np.asarray(white, dtype=np.float64), lobes=lobes, eta=float(eta),
                          max_tilt_deg=float(max_tilt_deg), block_pixels=max(int(block_pixels), 1))


def specular_full_response(
    lights: Sequence[Any] | None,
    lobes: Sequence[Mapping[str, float]],
    *,
    normal: Sequence[float] = (0.0, 0.0, 1.0),
    view: Sequence[float] = (0.0, 0.0, 1.0),
    eta: float = brdf.DEFAULT_ETA,
    samples_per_light: int = 300,
) -> float:
    """Full-on radiance of a unit specular albedo with one normal under a rig's lights
    (None: the continuous unit sphere), for ``lobes``: the normalization of the specular
    albedo as a function of the BRDF (see :func:`specular_response_curve` for many calls)."""
    lobes = brdf.validate_lobes(list(lobes))
    n = normalize(np.asarray(normal, dtype=np.float64))[None, :]
    v = normalize(np.asarray(view, dtype=np.float64))
    if lights is None or len(lights) == 0:
        return float(_sphere_forward("specular", n, v, lobes, eta)[0, 0])
    samples = _rig_samples(lights, samples_per_light)
    return float(_discrete_forward("specular", n, v, lobes, eta, samples)[0, 0])


def specular_response_curve(
    lights: Sequence[Any] | None,
    *,
    normal: Sequence[float] = (0.0, 0.0, 1.0),
    view: Sequence[float] = (0.0, 0.0, 1.0),
    eta: float = brdf.DEFAULT_ETA,
    m_range: tuple[float, float] = (0.008, 0.8),
    nodes: int = 96,
):
    """A fast ``lobes -> specular_full_response(lights, lobes, ...)``.

    The response is linear in the lobe weights, ``sum_k w_k R(m_k)``; ``R`` of a single lobe
    is tabulated once over log-spaced RMS slopes and interpolated by cubic splines in log m
    (relative error below 1e-5 over ``m_range``).
    """
    from scipy.interpolate import CubicSpline

    ms = np.geomspace(m_range[0], m_range[1], int(nodes))
    n = normalize(np.asarray(normal, dtype=np.float64))[None, :]
    v = normalize(np.asarray(view, dtype=np.float64))
    if lights is None or len(lights) == 0:
        vals = [float(_sphere_forward("specular", n, v, [{"m": float(m), "weight": 1.0}], eta)[0, 0]) for m in ms]
    else:
        samples = _rig_samples(lights, 300)
        vals = [float(_discrete_forward("specular", n, v, [{"m": float(m), "weight": 1.0}], eta, samples)[0, 0])
                for m in ms]
    spline = CubicSpline(np.log(ms), np.asarray(vals))

    def response(lobes: Sequence[Mapping[str, float]]) -> float:
        return float(sum(float(lb["weight"]) * float(spline(math.log(float(lb["m"])))) for lb in lobes))

    return response
