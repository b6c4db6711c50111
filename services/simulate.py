"""Physically based simulation of a polarized capture rig (SPEC sections 4, 5 and 9).

Renders every capture condition of a session (full-on, spherical gradients and their
complements, the point-light flash pair, one light at a time) of a skin patch given as a
height map, in parallel, cross or no polarization, through a camera model, and writes the
session folder (``session.json`` and one EXR per frame) with its ground truth. The project's
exemplars and the measurement's accuracy tests come from here.

Image formation per pixel (view v = +z, orthographic; SPEC section 2 frames):

- **specular** surface reflection, polarization preserving: ``rho_s f_s(n, l, v) (n.l)`` with
  ``f_s`` the two-lobe Beckmann Cook-Torrance BRDF of ``services.brdf`` (Fresnel eta 1.33) on
  the height map's normal ``n``;
- **single scattering**, polarization preserving and slowly varying: ``rho_ss / pi (n.l)``;
- **subsurface** reflection, depolarized: Lambertian irradiance on a blurred normal ``n_b``,
  spread by a per-channel sum of two Gaussians (red scatters furthest), times
  ``rho_d / pi`` on exit.

Parallel polarization sees ``specular + single scattering + subsurface / 2``, cross sees
``subsurface / 2``, no polarizers see everything. Extended illumination is integrated over
each source (a uniform cap of ``solid_angle_sr``) or, for a continuous LED sphere, over the
whole sphere by Gauss-Laguerre quadrature in the Beckmann half-vector; both through tables
over the normal that are built once per rig and BRDF and interpolated per pixel. Point sources
(the flash, OLAT point lights) are evaluated exactly per pixel.

Units: images are radiance for unit light radiance (extended sources, the continuous sphere)
or unit irradiance at normal incidence (point sources). A written frame holds
``radiance * exposure_s * sensitivity`` in full-scale units (black 0, white 1) with the
camera's noise; ``services.session`` divides by ``exposure_s``, so with the default
sensitivity of 1 a loaded frame is radiance again. ``docs/simulation.md`` has the details.

References
----------
.. [1] G. Graham et al., "Measurement-Based Synthesis of Facial Microgeometry", EG 2013.
.. [2] W.-C. Ma et al., "Rapid acquisition of specular and diffuse normal maps from polarized
       spherical gradient illumination", EGSR 2007 (gradient patterns, polarization).
.. [3] A. Ghosh et al., "Practical modeling and acquisition of layered facial reflectance",
       SIGGRAPH Asia 2008 (single scattering as a polarization-preserving term).
.. [4] H. W. Jensen et al., "A practical model for subsurface light transport", SIGGRAPH 2001;
       E. d'Eon et al., "Efficient rendering of human skin", EGSR 2007 (sum-of-Gaussians
       diffusion profiles, red widest).
.. [5] S. W. Hasinoff, "Photon, Poisson noise", Computer Vision: A Reference Guide, 2014
       (shot plus read noise model).
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import re
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import asdict, dataclass
from functools import lru_cache
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from services import brdf
from services.files import atomic_write_text, sha256_file
from services.imageio import write_exr
from services.rigs import Light, Rig, condition_weights, load_rig

__all__ = [
    "DEFAULT_LOBES",
    "TRUTH_SCHEMA",
    "CameraModel",
    "Condition",
    "ConditionImage",
    "SkinOptics",
    "apply_camera",
    "capture_sequence",
    "default_albedo_maps",
    "iter_conditions",
    "motion_offsets",
    "normals_from_height",
    "render_conditions",
    "simulate_session",
]

DEFAULT_LOBES: tuple[dict[str, float], ...] = tuple(dict(lobe) for lobe in brdf.DEFAULT_LOBES)
TRUTH_SCHEMA = "microgeo.simulation-truth/1"
_VIEW = np.array([0.0, 0.0, 1.0])
# Table nodes per axis over the normal's (nx, ny); 97 left a 0.1 % interpolation error that
# moved the (nearly degenerate) cheek BRDF fit by 20 %.
_GRID = 193
_TILT_MAX = math.sin(math.radians(75.0))  # table range; steeper normals are clamped
_LAGUERRE_U, _LAGUERRE_PHI = 12, 24
# A fixed EXR DateTime (OpenImageIO writes the wall clock otherwise), so that the same inputs
# give byte-identical files, hence the same sha256 and object-store keys.
_EXR_EXTRA = {"DateTime": "1970:01:01 00:00:00"}


# ------------------------------------------------------------------------------ models


@dataclass(frozen=True)
class CameraModel:
    """A well-exposed 14-bit raw camera, after black-level subtraction and scaling to full scale.

    ``full_well_e`` electrons reach the white level (1.0); photon shot noise is Poisson
    (Gaussian approximation, exact above ~20 e-), read noise Gaussian with ``read_noise_e``
    RMS, then quantization to ``bits`` bits and clipping at the white level. ``sensitivity``
    is full scale per unit radiance per second of exposure. The exposure puts the
    ``target_percentile`` of the brightest frame at ``target_level`` of full scale.
    ``averaged_shots`` raw shots are averaged per frame (noise variance / N), as a rig that
    fires each condition several times does.
    """

    full_well_e: float = 40000.0
    read_noise_e: float = 4.0
    bits: int = 14
    sensitivity: float = 1.0
    target_level: float = 0.8
    target_percentile: float = 99.9
    averaged_shots: int = 1


@dataclass(frozen=True)
class SkinOptics:
    """Scattering parameters (lengths in micrometres, per RGB channel where a tuple).

    The subsurface profile is ``w G(near) + (1 - w) G(far)``, Gaussians of standard deviation
    ``scatter_near_um`` and ``scatter_far_um`` with weight ``w = scatter_near_weight``;
    irradiance is taken on the normal blurred by ``normal_blur_um``; depolarized light passes
    a linear analyser with ``analyser_transmission`` (1/2).
    """

    normal_blur_um: float = 20.0
    scatter_near_um: tuple[float, float, float] = (60.0, 40.0, 25.0)
    scatter_far_um: tuple[float, float, float] = (500.0, 250.0, 120.0)
    scatter_near_weight: tuple[float, float, float] = (0.35, 0.5, 0.65)
    analyser_transmission: float = 0.5


@dataclass(frozen=True)
class Condition:
    """One illumination condition: ``name`` (SPEC section 4), and the ``light`` id (olat) or
    the ``direction`` (point)."""

    name: str
    light: int | None = None
    direction: tuple[float, float, float] | None = None

    @property
    def tag(self) -> str:
        """Short file-name tag: full_on, grad_x, grad_x_inv, point, olat_007."""
        if self.name.startswith("gradient_"):
            return "grad_" + self.name[len("gradient_"):]
        if self.name == "olat":
            return f"olat_{self.light:03d}"
        return self.name


_POL_TAG = {"parallel": "par", "cross": "cross", "none": "none"}


@dataclass
class ConditionImage:
    """Radiance components of one condition, (H, W, 3) float32 each.

    ``specular`` and ``single_scatter`` keep the light's polarization; ``diffuse`` is the
    depolarized subsurface radiance (both polarization states together).
    """

    condition: Condition
    specular: np.ndarray
    single_scatter: np.ndarray
    diffuse: np.ndarray
    analyser_transmission: float = 0.5

    def image(self, polarization: str) -> np.ndarray:
        """The radiance the camera sees through its analyser (or without one: ``none``)."""
        t = np.float32(self.analyser_transmission)
        if polarization == "parallel":
            return self.specular + self.single_scatter + t * self.diffuse
        if polarization == "cross":
            return t * self.diffuse
        if polarization == "none":
            return self.specular + self.single_scatter + self.diffuse
        raise ValueError(f"polarization must be parallel, cross or none, got {polarization!r}")


def capture_sequence(rig: Rig, *, complements: bool = True) -> list[tuple[Condition, str]]:
    """The frames a rig captures, in order, as (condition, polarization).

    dome12 and led-sphere: full-on, the three gradients and (``complements``, the default)
    their complements (Wilson et al. 2010), then the point flash; olat: one light at a time
    (and the flash where the rig has one). Each in parallel then cross, or ``none`` for an
    unpolarized rig.
    """
    pols = ("parallel", "cross") if rig.polarized else ("none",)
    conds: list[Condition] = []
    if rig.kind in ("dome12", "led-sphere"):
        conds += [Condition("full_on")] + [Condition(f"gradient_{k}") for k in "xyz"]
        if complements:
            conds += [Condition(f"gradient_{k}_inv") for k in "xyz"]
    else:
        conds += [Condition("olat", light=li.id) for li in rig.lights]
    if rig.point_light is not None:
        conds.append(Condition("point", direction=tuple(rig.point_light.direction)))
    return [(c, p) for c in conds for p in pols]


# -------------------------------------------------------------------------- geometry


def normals_from_height(height_um: np.ndarray, pixel_size_um: float) -> np.ndarray:
    """Unit normals (H, W, 3) float32 of a height map (SPEC section 2).

    ``dz/dx = -nx/nz`` and ``dz/dy = -ny/nz`` with x right, y up (towards row 0), both in
    micrometres; central differences inside, one-sided at the border.

    Examples
    --------
    >>> h = np.tile(np.arange(4.0), (4, 1))  # rises to the right by 1 um per 1 um pixel
    >>> np.round(normals_from_height(h, 1.0)[1, 1], 4)
    array([-0.7071,  0.    ,  0.7071], dtype=float32)
    """
    h = np.asarray(height_um, dtype=np.float32)
    d_row, d_col = np.gradient(h, float(pixel_size_um))
    n = np.empty(h.shape + (3,), np.float32)
    n[..., 0] = -d_col
    n[..., 1] = d_row  # dz/dy = -dz/drow, and ny = -dz/dy * nz
    n[..., 2] = 1.0
    n /= np.linalg.norm(n, axis=-1, keepdims=True)
    return n


def _blur(img: np.ndarray, sigma_px: float) -> np.ndarray:
    """Gaussian blur of (H, W) or (H, W, C) float32, reflecting at the border. Wide blurs run on a
    reduced copy (the result is smooth, so bilinear upsampling loses nothing visible)."""
    if sigma_px < 0.3:
        return img.copy()
    h, w = img.shape[:2]
    f = min(int(sigma_px // 3.0), max(min(h, w) // 8, 1))
    if f <= 1:
        return cv2.GaussianBlur(img, (0, 0), sigma_px, borderType=cv2.BORDER_REFLECT)
    small = cv2.resize(img, (max(1, round(w / f)), max(1, round(h / f))), interpolation=cv2.INTER_AREA)
    sx = sigma_px * small.shape[1] / w
    small = cv2.GaussianBlur(small, (0, 0), sx, borderType=cv2.BORDER_REFLECT)
    out = cv2.resize(small, (w, h), interpolation=cv2.INTER_LINEAR)
    return out.reshape(img.shape)


def _lowfreq(shape, scale_px: float, rng: np.random.Generator) -> np.ndarray:
    """Unit-RMS smooth noise of correlation length ``scale_px``, drawn coarse and upsampled."""
    h, w = shape
    step = max(1.0, scale_px / 4.0)
    ch, cw = max(24, math.ceil(h / step) + 4), max(24, math.ceil(w / step) + 4)
    coarse = cv2.GaussianBlur(rng.standard_normal((ch, cw)).astype(np.float32), (0, 0), scale_px / step,
                              borderType=cv2.BORDER_REFLECT)
    coarse -= np.float32(coarse.mean())
    coarse /= max(float(coarse.std()), 1e-12)
    if step == 1.0:
        return coarse[:h, :w].copy()
    return cv2.resize(coarse, (round(cw * step), round(ch * step)), interpolation=cv2.INTER_CUBIC)[:h, :w].copy()


def default_albedo_maps(
    height_um: np.ndarray, *, pixel_size_um: float = 7.0, seed: int | np.random.Generator | None = 0
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Spatially varying albedos that go with a skin height map.

    Returns
    -------
    specular_albedo : (H, W) float32, about 0.9 on the cell plateaus and down to ~0.5 in
        furrows and pores (less oil and more occlusion there), with slow variation.
    diffuse_albedo : (H, W, 3) float32 scene-linear RGB, about (0.60, 0.42, 0.33), with
        millimetre-scale blotches and slightly darker cavities.
    single_scatter_albedo : (H, W) float32, about 0.005, slowly varying: a quarter of the
        specular full-on reflectance at normal view (0.020 rho_s under a uniform sphere).
    """
    h = np.asarray(height_um, dtype=np.float32)
    if h.ndim != 2:
        raise ValueError(f"height_um must be 2-D, got shape {h.shape}")
    rng = seed if isinstance(seed, np.random.Generator) else np.random.default_rng(seed)
    px = float(pixel_size_um)
    cavity = np.clip((_blur(h, 50.0 / px) - h) / 3.0, 0.0, 1.0)
    slow = _lowfreq(h.shape, 1500.0 / px, rng)
    spec = np.clip(0.9 * (1.0 - 0.45 * cavity) * (1.0 + 0.06 * slow), 0.2, 1.0)
    base = np.array([0.60, 0.42, 0.33], np.float32)
    blotch = _lowfreq(h.shape, 800.0 / px, rng)
    tone = np.stack([1.0 + 0.05 * blotch, 1.0 + 0.08 * blotch, 1.0 + 0.09 * blotch], axis=-1)
    diffuse = np.clip(base * tone * (1.0 - 0.12 * cavity)[..., None], 0.02, 0.9)
    ss = np.clip(0.005 * (1.0 + 0.25 * _lowfreq(h.shape, 3000.0 / px, rng)), 0.0, 0.01)
    return spec.astype(np.float32), diffuse.astype(np.float32), ss.astype(np.float32)


# ------------------------------------------------------------------ BRDF evaluation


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


# ---------------------------------------------------------------------------- scene


def _as_map(value, shape, channels: int, name: str) -> np.ndarray:
    arr = np.asarray(value, dtype=np.float32)
    target = shape if channels == 1 else shape + (channels,)
    if not np.all(np.isfinite(arr)) or (arr.size and float(arr.min()) < 0):
        raise ValueError(f"{name} must be finite and non-negative")
    if arr.ndim == 0:
        return np.full(target, float(arr), np.float32)
    if channels == 3 and arr.shape == (3,):
        return np.ascontiguousarray(np.broadcast_to(arr, target), dtype=np.float32)
    if channels == 3 and arr.shape == shape:
        return np.repeat(arr[..., None], 3, axis=-1)
    if channels == 1 and arr.shape == shape + (1,):
        arr = arr[..., 0]
    if arr.shape != target:
        raise ValueError(f"{name} must be a number or have shape {target}, got {arr.shape}")
    return np.ascontiguousarray(arr)


class _Scene:
    """Per-pixel geometry and albedos, with table coordinates for the normals."""

    def __init__(self, height, pixel_size_um, optics: SkinOptics, spec, diff, ss):
        self.shape = height.shape
        self.px = pixel_size_um
        self.optics = optics
        self.n = normals_from_height(height, pixel_size_um)
        nb = _blur(self.n, optics.normal_blur_um / pixel_size_um)
        nb /= np.maximum(np.linalg.norm(nb, axis=-1, keepdims=True), 1e-12)
        self.nb = nb
        self.rho_s, self.rho_d, self.rho_ss = spec, diff, ss
        self.map_n = self._coords(self.n)
        self.map_nb = self._coords(self.nb)
        self.nodes_n = self._nodes(self.map_n)
        self.nodes_nb = self._nodes(self.map_nb)
        self.nodes_any = np.union1d(self.nodes_n, self.nodes_nb)

    @staticmethod
    def _nodes(coords) -> np.ndarray:
        """Flat indices of the table nodes that bilinear lookups at ``coords`` touch."""
        ix = np.clip(np.floor(coords[0]).astype(np.int32), 0, _GRID - 2)
        iy = np.clip(np.floor(coords[1]).astype(np.int32), 0, _GRID - 2)
        cells = np.unique(iy.ravel() * _GRID + ix.ravel())
        return np.unique(np.concatenate([cells, cells + 1, cells + _GRID, cells + _GRID + 1]))

    @staticmethod
    def _coords(n):
        xy = n[..., :2].astype(np.float32)
        r = np.sqrt(np.sum(xy * xy, axis=-1, keepdims=True))
        xy = np.where(r > _TILT_MAX, xy * (_TILT_MAX / np.maximum(r, 1e-12)), xy)
        scale = np.float32((_GRID - 1) / (2 * _TILT_MAX))
        return (xy[..., 0] + _TILT_MAX) * scale, (xy[..., 1] + _TILT_MAX) * scale

    @staticmethod
    def lookup(table: np.ndarray, coords) -> np.ndarray:
        """Bilinear lookup of a (G, G) or (G, G, C) table at the pixels' normals."""
        out = cv2.remap(np.ascontiguousarray(table, dtype=np.float32), coords[0], coords[1],
                        interpolation=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
        return out if out.ndim == 3 or table.ndim == 2 else out[..., None]

    def subsurface(self, irradiance: np.ndarray) -> np.ndarray:
        """Spread irradiance (H, W, 3) by the diffusion profile, then apply rho_d / pi."""
        o = self.optics
        out = np.empty_like(irradiance)
        for c in range(3):
            e = np.ascontiguousarray(irradiance[..., c])
            wn = o.scatter_near_weight[c]
            out[..., c] = (wn * _blur(e, o.scatter_near_um[c] / self.px)
                           + (1.0 - wn) * _blur(e, o.scatter_far_um[c] / self.px))
        return out * self.rho_d * np.float32(1.0 / math.pi)


def _point_render(scene: _Scene, light: Light, lobes_key, eta):
    """Specular, single-scattering and diffuse-irradiance images of one point source."""
    rgb = np.asarray(light.intensity, np.float32)
    h, w = scene.shape
    l = np.asarray(light.direction, np.float64)
    spec = _spec_cos(scene.n.reshape(-1, 3), l[None, :], lobes_key, eta).reshape(h, w)
    cos_n = np.maximum(scene.n @ l.astype(np.float32), 0.0)
    cos_b = np.maximum(scene.nb @ l.astype(np.float32), 0.0)
    return ((spec * scene.rho_s)[..., None] * rgb, (cos_n * scene.rho_ss / np.float32(math.pi))[..., None] * rgb,
            cos_b[..., None] * rgb)


def _render_one(scene: _Scene, rig: Rig, cond: Condition, lobes_key, eta) -> ConditionImage:
    inv_pi = np.float32(1.0 / math.pi)
    if cond.name == "point":
        if cond.direction is None:
            raise ValueError("a point condition needs a direction")
        inten = rig.point_light.intensity if rig.point_light is not None else (1.0, 1.0, 1.0)
        spec, ss, e_b = _point_render(scene, Light(-1, tuple(cond.direction), 0.0, tuple(inten)), lobes_key, eta)
    elif cond.name == "olat" and rig.light(cond.light).is_point:
        spec, ss, e_b = _point_render(scene, rig.light(cond.light), lobes_key, eta)
    elif rig.continuous and not rig.lights:
        if cond.name == "olat":
            raise ValueError("a continuous led-sphere has no single lights")
        mom = _sphere_table(lobes_key, eta).ensure(scene.nodes_n)
        rad = np.float32(rig.radiance)
        if cond.name == "full_on":
            tab, e_b, e_n = mom[..., 0], np.full(scene.shape, math.pi, np.float32), None
        else:
            k = "xyz".index(cond.name[9])
            sgn = -1.0 if cond.name.endswith("_inv") else 1.0
            tab = 0.5 * (mom[..., 0] + sgn * mom[..., 1 + k])
            e_b = np.float32(math.pi) * (0.5 + np.float32(sgn / 3.0) * scene.nb[..., k])
            e_n = np.float32(math.pi) * (0.5 + np.float32(sgn / 3.0) * scene.n[..., k])
        if e_n is None:
            e_n = e_b
        spec_g = scene.lookup(tab, scene.map_n)
        spec = np.repeat((spec_g * scene.rho_s * rad)[..., None], 3, axis=-1)
        ss = np.repeat((e_n * scene.rho_ss * inv_pi * rad)[..., None], 3, axis=-1)
        e_b = np.repeat((e_b * rad)[..., None], 3, axis=-1).astype(np.float32)
    else:
        ext = [li for li in rig.lights if not li.is_point]
        if cond.name == "olat":
            weights = {cond.light: 1.0}
        else:
            cw = condition_weights(rig.directions, cond.name)
            weights = {li.id: float(c) for li, c in zip(rig.lights, cw)}
        key = tuple((tuple(li.direction), li.solid_angle_sr) for li in ext)
        tables = _light_tables(key, lobes_key, eta)
        t_spec = tables[0].ensure(scene.nodes_n)
        t_diff = tables[1].ensure(scene.nodes_any)
        mix = np.zeros((len(ext), 3), np.float32)  # per light: weight x RGB radiance
        for i, li in enumerate(ext):
            mix[i] = weights.get(li.id, 0.0) * np.asarray(li.intensity, np.float32)
        tab_s = t_spec @ mix
        tab_d = t_diff @ mix
        point = [li for li in rig.lights if li.is_point and weights.get(li.id, 0.0)]
        spec = scene.lookup(tab_s, scene.map_n) * scene.rho_s[..., None]
        ss = scene.lookup(tab_d, scene.map_n) * (scene.rho_ss * inv_pi)[..., None]
        e_b = scene.lookup(tab_d, scene.map_nb)
        for li in point:  # point lights inside a gradient pattern (an olat rig's gradients)
            s2, ss2, e2 = _point_render(scene, li, lobes_key, eta)
            c = np.float32(weights[li.id])
            spec, ss, e_b = spec + c * s2, ss + c * ss2, e_b + c * e2
    diffuse = scene.subsurface(np.ascontiguousarray(e_b, dtype=np.float32))
    return ConditionImage(cond, spec.astype(np.float32), ss.astype(np.float32), diffuse.astype(np.float32),
                          scene.optics.analyser_transmission)


def _prepare(height_um, pixel_size_um, brdf_lobes, eta, specular_albedo, diffuse_albedo,
             single_scatter_albedo, optics, seed):
    h = np.asarray(height_um)
    if h.ndim != 2 or min(h.shape) < 2:
        raise ValueError(f"height_um must be a 2-D map of at least 2 x 2 pixels, got shape {h.shape}")
    if not np.all(np.isfinite(h)):
        raise ValueError("height_um contains NaN or Inf")
    h = h.astype(np.float32)
    if not (isinstance(pixel_size_um, (int, float)) and math.isfinite(pixel_size_um) and pixel_size_um > 0):
        raise ValueError(f"pixel_size_um must be a positive number, got {pixel_size_um!r}")
    lobes_key = _lobes_key(brdf_lobes)
    eta = float(eta)
    if not (math.isfinite(eta) and eta > 1.0):
        raise ValueError(f"eta must be a finite number > 1, got {eta}")
    optics = optics or SkinOptics()
    rng = seed if isinstance(seed, np.random.Generator) else np.random.default_rng(seed)
    if specular_albedo is None or diffuse_albedo is None or single_scatter_albedo is None:
        d_s, d_d, d_ss = default_albedo_maps(h, pixel_size_um=pixel_size_um, seed=rng)
    spec = _as_map(d_s if specular_albedo is None else specular_albedo, h.shape, 1, "specular_albedo")
    diff = _as_map(d_d if diffuse_albedo is None else diffuse_albedo, h.shape, 3, "diffuse_albedo")
    ss = _as_map(d_ss if single_scatter_albedo is None else single_scatter_albedo, h.shape, 1,
                 "single_scatter_albedo")
    return _Scene(h, float(pixel_size_um), optics, spec, diff, ss), lobes_key, eta


def iter_conditions(
    height_um: np.ndarray,
    *,
    rig: str | os.PathLike | Rig,
    conditions: Sequence[Condition] | None = None,
    pixel_size_um: float = 7.0,
    brdf_lobes: Sequence[Mapping[str, float]] = DEFAULT_LOBES,
    eta: float = brdf.DEFAULT_ETA,
    specular_albedo: np.ndarray | float | None = None,
    diffuse_albedo: np.ndarray | Sequence[float] | float | None = None,
    single_scatter_albedo: np.ndarray | float | None = None,
    optics: SkinOptics | None = None,
    seed: int | np.random.Generator | None = 0,
) -> Iterator[ConditionImage]:
    """Like :func:`render_conditions`, one condition at a time (for large patches)."""
    rig = load_rig(rig)
    scene, lobes_key, eta = _prepare(height_um, pixel_size_um, brdf_lobes, eta, specular_albedo,
                                     diffuse_albedo, single_scatter_albedo, optics, seed)
    if conditions is None:
        seen, conditions = set(), []
        for c, _ in capture_sequence(rig):
            if c not in seen:
                seen.add(c)
                conditions.append(c)
    for cond in conditions:
        yield _render_one(scene, rig, cond, lobes_key, eta)


def render_conditions(
    height_um: np.ndarray,
    *,
    rig: str | os.PathLike | Rig,
    conditions: Sequence[Condition] | None = None,
    pixel_size_um: float = 7.0,
    brdf_lobes: Sequence[Mapping[str, float]] = DEFAULT_LOBES,
    eta: float = brdf.DEFAULT_ETA,
    specular_albedo: np.ndarray | float | None = None,
    diffuse_albedo: np.ndarray | Sequence[float] | float | None = None,
    single_scatter_albedo: np.ndarray | float | None = None,
    optics: SkinOptics | None = None,
    seed: int | np.random.Generator | None = 0,
) -> list[ConditionImage]:
    """Noise-free radiance of a height map under each of a rig's conditions.

    Parameters
    ----------
    height_um : (H, W) heights in micrometres (positive out of the skin).
    rig : a Rig, a bundled rig name or a rig file.
    conditions : which conditions (default: every condition of :func:`capture_sequence`).
    pixel_size_um : the height map's pitch.
    brdf_lobes, eta : the two-lobe Beckmann BRDF and its Fresnel index.
    specular_albedo, diffuse_albedo, single_scatter_albedo : maps ((H, W), (H, W, 3), (H, W))
        or constants; None: :func:`default_albedo_maps` (seeded by ``seed``).
    optics : subsurface scattering parameters.

    Returns
    -------
    list of ConditionImage, with (H, W, 3) float32 radiance components; ``.image(pol)`` gives
    what the camera sees through a parallel or cross analyser (or ``none``).

    Notes
    -----
    Extended sources and the continuous sphere go through tables over the normal (97 x 97 over
    |n_xy| <= sin 75 deg, built once per rig and BRDF, about 0.5 s), interpolated bilinearly per
    pixel; point sources are exact per pixel. Cost per condition O(HW).

    Examples
    --------
    >>> imgs = render_conditions(np.zeros((8, 8)), rig="led-sphere", specular_albedo=1.0,
    ...                          diffuse_albedo=0.5, single_scatter_albedo=0.0)
    >>> round(float(imgs[0].image("cross")[4, 4, 0]), 3)  # rho_d / 2 under the full sphere
    0.25
    """
    return list(iter_conditions(
        height_um, rig=rig, conditions=conditions, pixel_size_um=pixel_size_um, brdf_lobes=brdf_lobes,
        eta=eta, specular_albedo=specular_albedo, diffuse_albedo=diffuse_albedo,
        single_scatter_albedo=single_scatter_albedo, optics=optics, seed=seed))


# ---------------------------------------------------------------------------- camera


def motion_offsets(n_frames: int, motion_px: float, rng: np.random.Generator) -> np.ndarray:
    """Per-frame subject translation (N, 2) in pixels (dx right, dy down the rows).

    The first frame is the reference (0, 0); each other frame is displaced by an independent
    Gaussian draw of RMS length ``motion_px`` (``motion_px / sqrt 2`` per axis).
    """
    if not (math.isfinite(motion_px) and motion_px >= 0):
        raise ValueError(f"motion_px must be a non-negative number, got {motion_px!r}")
    off = rng.normal(0.0, motion_px / math.sqrt(2.0), size=(n_frames, 2)) if motion_px > 0 else np.zeros((n_frames, 2))
    if n_frames:
        off[0] = 0.0
    return off


def _shift(img: np.ndarray, dx: float, dy: float) -> np.ndarray:
    if dx == 0 and dy == 0:
        return img
    m = np.array([[1.0, 0.0, dx], [0.0, 1.0, dy]])
    out = cv2.warpAffine(img, m, (img.shape[1], img.shape[0]), flags=cv2.INTER_LANCZOS4,
                         borderMode=cv2.BORDER_REFLECT_101)
    return np.maximum(out.reshape(img.shape), 0.0)


def apply_camera(radiance: np.ndarray, *, exposure_s: float, camera: CameraModel = CameraModel(),
                 noise: str = "realistic", rng: np.random.Generator | None = None) -> np.ndarray:
    """Pixel values (full scale, black 0, white 1) of a radiance image.

    ``signal = radiance * exposure_s * sensitivity``. ``noise="realistic"``: electrons
    ``e = signal * full_well``, plus shot noise ``sqrt(e) N(0, 1)`` and read noise
    ``read_noise_e N(0, 1)``, quantized to ``2^bits - 1`` levels and clipped at the white level
    (not at black: a raw file keeps the noise below its black level). ``noise="none"``: the
    ideal linear signal, unquantized and unclipped.
    """
    signal = np.asarray(radiance, np.float32) * np.float32(exposure_s * camera.sensitivity)
    if noise == "none":
        return signal.astype(np.float32)
    if noise != "realistic":
        raise ValueError(f"noise must be 'realistic' or 'none', got {noise!r}")
    if rng is None:
        raise ValueError("apply_camera with realistic noise needs rng")
    shots = int(camera.averaged_shots)
    if shots < 1:
        raise ValueError(f"camera.averaged_shots must be >= 1, got {camera.averaged_shots}")
    fw = np.float32(camera.full_well_e)
    e = np.maximum(signal, 0.0) * fw
    scale = np.float32(1.0 / math.sqrt(shots))
    e = e + np.sqrt(e) * scale * rng.standard_normal(e.shape, dtype=np.float32)
    e += np.float32(camera.read_noise_e) * scale * rng.standard_normal(e.shape, dtype=np.float32)
    levels = np.float32((2 ** int(camera.bits) - 1) * shots)  # the mean of N shots of whole DN
    out = np.round(e / fw * levels) / levels
    return np.minimum(out, np.float32(1.0)).astype(np.float32)


# ---------------------------------------------------------------------------- session


def _region_name(region: str) -> str:
    from services.manifest import normalize_region

    return normalize_region(region)


def simulate_session(
    height_um: np.ndarray,
    *,
    rig: str | os.PathLike | Rig,
    out_dir: str | os.PathLike,
    pixel_size_um: float = 7.0,
    subject: str = "S1",
    region: str = "forehead",
    brdf_lobes: Sequence[Mapping[str, float]] = DEFAULT_LOBES,
    eta: float = brdf.DEFAULT_ETA,
    specular_albedo: np.ndarray | float | None = None,
    diffuse_albedo: np.ndarray | Sequence[float] | float | None = None,
    single_scatter_albedo: np.ndarray | float | None = None,
    optics: SkinOptics | None = None,
    camera: CameraModel | None = None,
    noise: str = "realistic",
    motion_px: float = 0.0,
    seed: int = 0,
    client_session_id: str | None = None,
    complements: bool = True,
    exposure: str = "per_condition",
    progress=None,
) -> Path:
    """Simulate a capture session of a skin patch and write it with its ground truth.

    Parameters
    ----------
    height_um : (H, W) heights in micrometres.
    rig : Rig, bundled rig name (dome12, led-sphere) or rig file.
    out_dir : the session folder (created; files in it are overwritten).
    pixel_size_um : the patch's pitch, which is also the camera's pixel pitch on the skin.
    subject, region : written to ``session.json`` (the region is normalized to its SPEC name).
    brdf_lobes, eta, specular_albedo, diffuse_albedo, single_scatter_albedo, optics : as in
        :func:`render_conditions`.
    camera : the camera model (default :class:`CameraModel`).
    noise : ``realistic`` (shot, read and quantization noise) or ``none``.
    motion_px : RMS subject translation of each frame against the first, in pixels.
    seed : seeds the default albedo maps, the motion and the noise.
    client_session_id : default ``sim/<rig id>/<subject>/<region>/<digest of the inputs>``.
    complements : gradient rigs also capture the complement gradients (default; see
        :func:`capture_sequence`).
    exposure : ``per_condition`` (default): each condition exposed so the ``target_percentile``
        of its parallel (or unpolarized) frame sits at ``target_level`` of full scale, as a
        rig that meters each pattern does; ``shared``: one exposure for every frame, metered
        on the brightest (parallel full-on) frame.
    progress : ``progress(fraction, message)`` callback.

    Returns
    -------
    Path of ``session.json``. Beside it: one EXR per frame (``<tag>_<par|cross|none>.exr``),
    and ``ground_truth/`` with ``height.exr``, ``normals.exr``, ``specular_albedo.exr``,
    ``diffuse_albedo.exr``, ``single_scatter_albedo.exr`` and ``truth.json`` (BRDF, optics,
    camera, exposure, motion offsets).

    Notes
    -----
    Each frame's ``exposure_s`` is in the manifest (per condition by default; see
    ``exposure``). Frame k shows the subject translated by ``offset_px[k]``: its pixel
    (x, y) holds the reference frame's (x - dx, y - dy), x along columns, y down the rows.
    The ground truth is in the reference (first) frame's position.
    """
    rig = load_rig(rig)
    camera = camera or CameraModel()
    if noise not in ("realistic", "none"):
        raise ValueError(f"noise must be 'realistic' or 'none', got {noise!r}")
    if exposure not in ("per_condition", "shared"):
        raise ValueError(f"exposure must be 'per_condition' or 'shared', got {exposure!r}")
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)):
        raise ValueError(f"seed must be an integer, got {seed!r}")  # noqa: TRY004 (bad input: ValueError)
    report = progress or (lambda f, m="": None)
    region_spec = _region_name(region)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    gt_dir = out / "ground_truth"
    gt_dir.mkdir(exist_ok=True)
    ss = np.random.SeedSequence(int(seed))
    rng_albedo, rng_motion, rng_noise = (np.random.default_rng(s) for s in ss.spawn(3))

    report(0.0, "preparing the scene")
    scene, lobes_key, eta = _prepare(height_um, pixel_size_um, brdf_lobes, eta, specular_albedo,
                                     diffuse_albedo, single_scatter_albedo, optics, rng_albedo)
    h, w = scene.shape
    sequence = capture_sequence(rig, complements=complements)
    conds: list[Condition] = []
    for c, _ in sequence:
        if c not in conds:
            conds.append(c)
    offsets = motion_offsets(len(sequence), float(motion_px), rng_motion)

    # Exposure. "per_condition": each condition metered on its brighter (parallel, or
    # unpolarized) frame, both polarizations of a condition taking that exposure; "shared":
    # one exposure from the brightest frame (full-on through the parallel analyser), and an
    # OLAT rig without full-on renders twice (once for the statistics).
    bright_pol = "parallel" if rig.polarized else "none"

    def meter(img: np.ndarray) -> float:
        return float(np.percentile(img.max(axis=-1), camera.target_percentile))

    cache: dict[Condition, ConditionImage] = {}
    base = 0.0
    exposure_s = 0.0
    if exposure == "shared":
        if any(c.name == "full_on" for c in conds):
            first = _render_one(scene, rig, conds[0], lobes_key, eta)
            cache[conds[0]] = first
            peak = meter(first.image(bright_pol))
        else:
            peak = 0.0
            for i, c in enumerate(conds):
                peak = max(peak, meter(_render_one(scene, rig, c, lobes_key, eta).image(bright_pol)))
                report(0.4 * (i + 1) / len(conds), f"metering {c.tag}")
            base = 0.4
        if not peak > 0:
            raise ValueError("the simulated frames are black (no light reaches the camera)")
        exposure_s = camera.target_level / (peak * camera.sensitivity)

    frames, motion, exposures = [], [], {}
    for ci, cond in enumerate(conds):
        rendered = cache.pop(cond, None) or _render_one(scene, rig, cond, lobes_key, eta)
        if exposure == "per_condition":
            peak = meter(rendered.image(bright_pol))
            if peak > 0:
                exposure_s = camera.target_level / (peak * camera.sensitivity)
            elif not exposure_s > 0:  # a black first condition: nothing to meter yet
                raise ValueError(f"the simulated {cond.tag} frame is black (no light reaches the camera)")
        exposures[cond.tag] = exposure_s
        for c2, pol in sequence:
            if c2 != cond:
                continue
            idx = sequence.index((c2, pol))
            dx, dy = (float(x) for x in offsets[idx])
            radiance = _shift(rendered.image(pol), dx, dy)
            pixels = apply_camera(radiance, exposure_s=exposure_s, camera=camera, noise=noise, rng=rng_noise)
            name = f"{cond.tag}_{_POL_TAG[pol]}.exr"
            path = write_exr(out / name, pixels, kind="image", pixel_size_um=scene.px,
                             source=f"microgeo simulate ({rig.id}, {cond.name}, {pol})", extra=_EXR_EXTRA)
            entry: dict[str, Any] = {"file": name, "condition": cond.name, "polarization": pol,
                                     "sha256": sha256_file(path), "exposure_s": round(exposure_s, 9)}
            if cond.name == "point":
                entry["direction"] = [round(float(c), 6) for c in cond.direction]
            if cond.name == "olat":
                entry["light"] = cond.light
            frames.append((idx, entry))
            motion.append((idx, {"file": name, "offset_px": [round(dx, 6), round(dy, 6)]}))
        report(base + (1.0 - base) * 0.9 * (ci + 1) / len(conds), f"rendered {cond.tag}")
    frames = [e for _, e in sorted(frames, key=lambda t: t[0])]
    motion = [e for _, e in sorted(motion, key=lambda t: t[0])]

    report(0.92, "writing the ground truth")
    height = np.asarray(height_um, np.float32)
    for name, pixels, kind in (("height", height, "displacement"), ("normals", scene.n, "normal"),
                               ("specular_albedo", scene.rho_s, "specular_albedo"),
                               ("diffuse_albedo", scene.rho_d, "diffuse_albedo"),
                               ("single_scatter_albedo", scene.rho_ss, "single_scatter_albedo")):
        write_exr(gt_dir / f"{name}.exr", pixels, kind=kind, pixel_size_um=scene.px,
                  units="um" if kind == "displacement" else None, source="microgeo simulate (ground truth)",
                  extra=_EXR_EXTRA)

    lobes = [{"m": m, "weight": wt} for m, wt in lobes_key]
    if client_session_id is None:
        dig = hashlib.sha256()
        dig.update(np.ascontiguousarray(height).tobytes())
        dig.update(json.dumps([rig.to_dict(), lobes, eta, noise, motion_px, seed, scene.px, subject,
                               region_spec, complements, exposure], sort_keys=True, default=str).encode())
        client_session_id = f"sim/{rig.id}/{subject}/{region_spec}/{dig.hexdigest()[:16]}"
    manifest = {
        "schema": "microgeo.capture/1",
        "client_session_id": client_session_id,
        "subject": {"id": subject, "region": region_spec},
        "rig": rig.to_manifest(),
        "camera": {"pixel_size_um": scene.px, "width": int(w), "height": int(h),
                   "black_level": 0.0, "white_level": 1.0, "view": [0.0, 0.0, 1.0]},
        "frames": frames,
    }
    centre = np.array([(_GRID // 2) * _GRID + _GRID // 2])
    flat_spec = float(_sphere_table(lobes_key, eta).ensure(centre)[_GRID // 2, _GRID // 2, 0])
    truth = {
        "schema": TRUTH_SCHEMA,
        "generator": "services.simulate",
        "subject": subject, "region": region_spec, "seed": int(seed),
        "pixel_size_um": scene.px, "width": int(w), "height": int(h),
        "rig": rig.to_dict(),
        "brdf": {"lobes": lobes, "eta": eta},
        "optics": {**asdict(scene.optics),
                   "single_scatter": "Lambertian on the surface normal, polarization preserving",
                   "subsurface": "Lambertian on the blurred normal, spread by the profile, times rho_d/pi on exit"},
        "fresnel_hemispherical_average": brdf.hemispherical_fresnel_average(eta, n=64),
        "specular_full_on_flat_sphere": flat_spec,
        "camera": {**asdict(camera), "noise": noise, "exposure": exposure, "exposure_s": exposures,
                   "black_level": 0.0, "white_level": 1.0,
                   "radiance_from_pixel": "radiance = pixel / (exposure_s * sensitivity)"},
        "motion": {"motion_px": float(motion_px),
                   "convention": "frame(x, y) = reference(x - dx, y - dy); x columns, y rows; "
                                 "the first frame is the reference",
                   "frames": motion},
        "maps": {"height": "height.exr", "normals": "normals.exr", "specular_albedo": "specular_albedo.exr",
                 "diffuse_albedo": "diffuse_albedo.exr", "single_scatter_albedo": "single_scatter_albedo.exr"},
        "statistics": {"height_rms_um": float(height.std()),
                       "rms_slope": float(np.sqrt(np.mean((scene.n[..., 0] ** 2 + scene.n[..., 1] ** 2)
                                                          / scene.n[..., 2] ** 2)))},
    }
    _write_json(gt_dir / "truth.json", truth)
    path = _write_json(out / "session.json", manifest)
    report(1.0, "done")
    return path


_NUMBER_LIST = re.compile(r"\[\s*([-+0-9.eE,\s]*?)\s*\]")


def _json_text(data: Any) -> str:
    """Indented JSON with lists of numbers (vectors, offsets) kept on one line."""
    text = json.dumps(data, indent=2)
    return _NUMBER_LIST.sub(lambda m: "[" + ", ".join(p.strip() for p in m.group(1).split(",")) + "]"
                            if m.group(1).strip() else "[]", text) + "\n"


def _write_json(path: Path, data: Any) -> Path:
    return atomic_write_text(path, _json_text(data))
