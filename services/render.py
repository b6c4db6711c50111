"""Local shading of displacement maps: point-lit renders of patches and faces (issue 5).

A displacement map (float32 micrometres with its pixel pitch) is turned into normals at its
own resolution (SPEC section 2: ``dz/dx = -nx/nz``, ``dz/dy = -ny/nz``, +y towards row 0;
central differences, one-sided at the borders) and shaded with

- specular reflection, polarization preserving: ``rho_s`` times the two-lobe Beckmann
  Cook-Torrance BRDF of ``services.brdf`` (normalized D with m the RMS slope, exact dielectric
  Fresnel, Cook-Torrance shadowing-masking), per region where a region mask is given;
  ``rho_s = 1`` is a clean dielectric of index eta (the convention of ``services.simulate``);
- subsurface reflection, depolarized: a Lambertian lobe with the diffuse albedo on the
  diffuse normals (given, e.g. the scan's 4K normals, or the displacement's blurred by a
  Gaussian), coupled to the specular lobe so that it only receives what the specular lobe
  did not reflect (Kelemen and Szirmay-Kalos 2001);
- single scattering, polarization preserving: the same coupled Lambertian lobe on the
  specular normal with the single-scattering albedo.

The output is the reflected radiance for a light of unit irradiance at normal incidence,
linear HDR float32: ``parallel`` polarization (the default) sees specular + half the diffuse +
single scattering, ``cross`` half the diffuse, ``none`` everything. Lights: a distant light
by direction (default: a flash beside the camera, 8 degrees off the view) or a point light by
position (1/r^2 falloff). A light or view below the horizon (z <= 0) is a ValueError.

Energy: with ``a(mu)`` the specular lobe's directional albedo (tabulated once per lobe set),
light arriving at cosine ``mu_l`` is reflected as ``rho_s a(mu_l)`` (specular) plus
``(1 - rho_s a(mu_l)) (rho_d + rho_ss)`` (subsurface): never more than arrives for
``rho_s <= 1`` and ``rho_d + rho_ss <= 1`` (exactly when the diffuse normal is the specular
one; the test suite checks it by quadrature over views).

Large maps are shaded in tiles with a halo (the slope stencil and the diffuse blur see real
neighbours, so tiles have no seams) and averaged over ``factor x factor`` pixel blocks in
linear space (a box area filter) as they are made; memory stays bounded by the tile size.
NumPy is the reference; ``render.cl`` runs the same arithmetic in one OpenCL kernel per tile
(shading and averaging fused), on the device chosen by ``services.synthesis.cl``.

References
----------
.. [1] G. Graham et al., "Measurement-Based Synthesis of Facial Microgeometry", EG 2013.
.. [2] R. L. Cook and K. E. Torrance, "A Reflectance Model for Computer Graphics", ACM TOG
       1(1), 1982.
.. [3] B. Walter et al., "Microfacet Models for Refraction through Rough Surfaces", EGSR 2007.
.. [4] C. Kelemen and L. Szirmay-Kalos, "A Microfacet Based Coupled Specular-Matte BRDF Model
       with Importance Sampling", Eurographics 2001 short papers.
.. [5] A. Ghosh et al., "Practical Modeling and Acquisition of Layered Facial Reflectance",
       SIGGRAPH Asia 2008 (single scattering as a polarization-preserving term).
"""

from __future__ import annotations

import math
import os
import threading
from collections import deque
from collections.abc import Mapping
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from functools import cached_property, lru_cache
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from services.brdf import (
    DEFAULT_LOBES,
    fresnel_dielectric,
    load_brdf,
    shadowing_masking,
    validate_lobes,
)
from services.progress import Progress, noop

__all__ = [
    "DEFAULT_DIFFUSE_ALBEDO",
    "DEFAULT_LIGHT",
    "POLARIZATIONS",
    "normals_from_displacement",
    "opencl_available",
    "render",
    "render_downsampled",
    "specular_directional_albedo",
]

POLARIZATIONS = ("parallel", "cross", "none")
# A flash beside the camera: 0.1 of the working distance to the side and above (8.0 degrees).
DEFAULT_LIGHT = tuple(float(c) for c in np.array([0.1, 0.1, 1.0]) / math.sqrt(1.02))
DEFAULT_DIFFUSE_ALBEDO = 0.5
DEFAULT_DIFFUSE_SIGMA_PX = 2.0
_N_MU = 129
_MAX_LOBES = 4
_OPENCL_MIN_PIXELS = 1 << 20
_NUMPY_BLOCK = 256


# --------------------------------------------------------------------------- lobe sets
@lru_cache(maxsize=64)
def _albedo_table(lobes: tuple[tuple[float, float], ...], eta: float) -> tuple[np.ndarray, float]:
    """Directional albedo ``a(mu)`` of the specular lobe (albedo 1) on ``_N_MU`` nodes of mu.

    By reciprocity ``a(mu)`` is both the specular flux for light at cosine ``mu`` and the
    specular reflectance seen from ``mu`` under uniform light. Returns ``(a, abar)`` with
    ``abar = 2 int a(mu) mu d mu``. Quadrature over the half vector, ``tan(theta_h) = m s``
    with s in [0, 6] (96 Gauss-Legendre nodes) and 96 azimuths, per lobe.
    """
    mu = np.linspace(0.0, 1.0, _N_MU)
    a_tab = np.zeros(_N_MU)
    s, ws = np.polynomial.legendre.leggauss(96)
    s, ws = 3.0 * (s + 1.0), 3.0 * ws  # exp(-36) beyond s = 6 is negligible
    nphi = 96
    phi = (np.arange(nphi) + 0.5) * (2 * math.pi / nphi)
    for m, w in lobes:
        if w <= 0:
            continue
        theta = np.arctan(m * s)
        dtheta = m / (1.0 + (m * s) ** 2) * ws
        th, ph = np.meshgrid(theta, phi, indexing="ij")
        dw = (np.sin(th) * dtheta[:, None]) * (2 * math.pi / nphi)
        h = np.stack([np.sin(th) * np.cos(ph), np.sin(th) * np.sin(ph), np.cos(th)], -1)
        cos_t = np.cos(th)
        d = np.exp(-np.tan(th) ** 2 / (m * m)) / (math.pi * m * m * cos_t**4)
        for i, c in enumerate(mu):
            if c <= 0:
                continue
            v = np.array([math.sqrt(max(0.0, 1 - c * c)), 0.0, c])
            vh = h @ v
            nl = (2.0 * vh[..., None] * h - v)[..., 2]
            ok = (vh > 0) & (nl > 0)
            g = shadowing_masking(nl, c, cos_t, vh)
            # a = int f_s (n.l) d omega_l = int D F G (v.h) / (n.v) d omega_h
            a_tab[i] += w * np.sum(np.where(ok, d * g * fresnel_dielectric(vh, eta) * vh / c * dw, 0.0))
    a_tab[0] = a_tab[1]  # the mu -> 0 limit; weighted by mu = 0 wherever it is used
    xq, wq = np.polynomial.legendre.leggauss(64)
    muq = 0.5 * (xq + 1.0)
    abar = float(np.sum(wq * np.interp(muq, mu, a_tab) * muq))
    a_tab.setflags(write=False)
    return a_tab, abar


def specular_directional_albedo(mu: Any, lobes=DEFAULT_LOBES, *, eta: float = 1.33) -> np.ndarray:
    """Directional albedo of the specular lobe, ``a(mu) = int f_s (n.l) d omega_l``.

    Parameters
    ----------
    mu : array_like
        Cosine of the view (or, by reciprocity, light) angle to the normal.
    lobes, eta : the lobe set (``services.brdf``).

    Returns
    -------
    ndarray, float64: the fraction of the incident flux the specular lobe reflects for a
    specular albedo of 1 (0.020 at normal incidence for eta 1.33, rising towards grazing).

    Notes
    -----
    Tabulated once per lobe set by quadrature over the half vector (96 x 96 nodes per lobe,
    129 values of mu), then interpolated linearly. The renderer's diffuse and single
    scattering terms receive ``1 - rho_s a`` of the light (Kelemen and Szirmay-Kalos 2001).

    Examples
    --------
    >>> round(float(specular_directional_albedo(1.0)), 3)
    0.02
    """
    lobes = validate_lobes(lobes)
    a, _ = _albedo_table(tuple((lb["m"], lb["weight"]) for lb in lobes), float(eta))
    return np.interp(np.clip(np.asarray(mu, np.float64), 0, 1), np.linspace(0.0, 1.0, _N_MU), a)


@dataclass(frozen=True)
class _LobeSet:
    ms: tuple[float, ...]
    ws: tuple[float, ...]
    eta: float
    a_tab: np.ndarray
    abar: float


def _lobe_set(brdf: Any, where: str) -> _LobeSet:
    try:
        b = load_brdf(brdf)
    except ValueError as exc:
        if isinstance(brdf, Mapping) and where != "brdf":
            raise ValueError(f"{where}: {exc}") from None
        raise
    if len(b["lobes"]) > _MAX_LOBES:
        raise ValueError(f"{where}: at most {_MAX_LOBES} lobes are rendered, got {len(b['lobes'])}")
    key = tuple((lb["m"], lb["weight"]) for lb in b["lobes"])
    a, abar = _albedo_table(key, b["eta"])
    return _LobeSet(tuple(k[0] for k in key), tuple(k[1] for k in key), b["eta"], a, abar)


# --------------------------------------------------------------------------- geometry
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


def _slopes(zpad: np.ndarray, halo: int, dx: float) -> tuple[np.ndarray, np.ndarray]:
    """Central-difference slopes (dz/dx, dz/dy) of the interior of a block with a halo."""
    h, w = zpad.shape[0] - 2 * halo, zpad.shape[1] - 2 * halo
    r0, c0 = halo, halo
    inv = np.float32(0.5 / dx)
    p = (zpad[r0:r0 + h, c0 + 1:c0 + w + 1] - zpad[r0:r0 + h, c0 - 1:c0 + w - 1]) * inv
    # +y is image up (towards row 0): dz/dy = (z[row - 1] - z[row + 1]) / (2 dx)
    q = (zpad[r0 - 1:r0 + h - 1, c0:c0 + w] - zpad[r0 + 1:r0 + h + 1, c0:c0 + w]) * inv
    return p, q


def _pad_odd(block: np.ndarray, pads: tuple[int, int, int, int]) -> np.ndarray:
    """Pad at the image's true borders by odd reflection about the edge pixel.

    ``2 z[0] - z[k]`` continues the surface linearly, so the central difference at the edge is
    the one-sided difference and a blur keeps the edge's slope.
    """
    top, bottom, left, right = pads
    if not any(pads):
        return block
    if min(block.shape) < 2:
        return np.pad(block, ((top, bottom), (left, right)), mode="edge")
    return np.pad(block, ((top, bottom), (left, right)), mode="reflect", reflect_type="odd")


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
    dx = _check_pitch(pixel_size_um)
    p, q = _slopes(_pad_odd(z, (1, 1, 1, 1)), 1, dx)
    return _normals(p, q)


def _normals(p: np.ndarray, q: np.ndarray) -> np.ndarray:
    inv = 1.0 / np.sqrt(1.0 + p * p + q * q)
    return np.stack([-p * inv, -q * inv, inv], axis=-1).astype(np.float32, copy=False)


def _check_displacement(z: Any) -> np.ndarray:
    z = np.asarray(z)
    if z.ndim == 3 and z.shape[2] == 1:
        z = z[:, :, 0]
    if z.ndim != 2 or min(z.shape) < 1:
        raise ValueError(f"displacement_um must be a 2-D (H, W) height map, got shape {z.shape}")
    z = z.astype(np.float32, copy=False)
    if not np.all(np.isfinite(z)):
        raise ValueError("displacement_um contains NaN or Inf")
    return z


def _check_pitch(pixel_size_um: Any) -> float:
    try:
        dx = float(pixel_size_um)
    except (TypeError, ValueError):
        raise ValueError(f"pixel_size_um must be a positive number, got {pixel_size_um!r}") from None
    if not (math.isfinite(dx) and dx > 0):
        raise ValueError(f"pixel_size_um must be a positive number, got {pixel_size_um!r}")
    return dx


# --------------------------------------------------------------------------- sources
class _Map:
    """An auxiliary map at the displacement's size or an integer fraction of it.

    Full-size maps may be files (read window by window); reduced ones are held whole and
    upsampled per block (bilinear, pixel centres aligned; nearest for labels).
    """

    def __init__(self, name: str, data: Any, full: tuple[int, int], *, channels: tuple[int, ...],
                 nearest: bool = False, kind: str | None = None) -> None:
        self.name, self.nearest = name, nearest
        self.path: Path | None = None
        if isinstance(data, (str, os.PathLike)):
            from services.exr_tiles import image_info

            self.path = Path(data)
            if not self.path.exists():
                raise ValueError(f"{name}: {self.path}: no such file")
            info = image_info(self.path)
            shape, nch = (info["height"], info["width"]), info["nchannels"]
            if kind and info["kind"] and info["kind"] != kind:
                raise ValueError(f"{name}: {self.path} is a {info['kind']} map, expected {kind}")
        else:
            if hasattr(data, "pixels"):
                data = data.pixels
            arr = np.asarray(data, dtype=np.float32)
            if arr.ndim == 2:
                arr = arr[:, :, None]
            if arr.ndim != 3:
                raise ValueError(f"{name} must be (H, W) or (H, W, C), got shape {np.shape(data)}")
            self.arr = arr
            shape, nch = arr.shape[:2], arr.shape[2]
        if nch not in channels:
            raise ValueError(f"{name} has {nch} channels, expected {' or '.join(map(str, channels))}")
        self.nch = nch
        fh, fw = full
        sy, sx = fh / shape[0], fw / shape[1]
        if not (sy == sx and sy >= 1 and sy == int(sy)):
            raise ValueError(
                f"{name} is {shape[0]}x{shape[1]}, the displacement {fh}x{fw}: sizes must match "
                f"or differ by one integer factor")
        self.s = int(sy)
        self.shape = shape
        if self.path is not None and nearest and self.path.suffix.lower() != ".exr":
            from services.imageio import read_mask_png  # 8-bit label image (SPEC section 3)

            self.arr = read_mask_png(self.path).astype(np.float32)[:, :, None]
            self.path = None
        elif self.path is not None and self.s > 1:  # reduced maps are small: hold them whole
            from services.imageio import read_image

            img = read_image(self.path)
            self.arr = img.pixels[:, :, None] if img.pixels.ndim == 2 else img.pixels
            self.path = None
        if self.path is None and not np.all(np.isfinite(self.arr)):
            raise ValueError(f"{name} contains NaN or Inf")

    def block(self, y0: int, y1: int, x0: int, x1: int) -> np.ndarray:
        """Rows y0:y1, columns x0:x1 of the map at the displacement's resolution, (h, w, C)."""
        s = self.s
        if s == 1:
            if self.path is not None:
                from services.exr_tiles import read_region

                out = read_region(self.path, y0, y1, x0, x1)
                out = out[:, :, None] if out.ndim == 2 else out
                if not np.all(np.isfinite(out)):
                    raise ValueError(f"{self.name}: {self.path} contains NaN or Inf")
                return out
            return self.arr[y0:y1, x0:x1]
        if self.nearest:
            src = self.arr[y0 // s:(y1 - 1) // s + 1, x0 // s:(x1 - 1) // s + 1]
            up = np.repeat(np.repeat(src, s, axis=0), s, axis=1)
            return up[y0 - (y0 // s) * s:y1 - (y0 // s) * s, x0 - (x0 // s) * s:x1 - (x0 // s) * s]
        h, w = self.shape
        sy0, sx0 = max(0, y0 // s - 1), max(0, x0 // s - 1)
        sy1, sx1 = min(h, (y1 - 1) // s + 2), min(w, (x1 - 1) // s + 2)
        src = np.ascontiguousarray(self.arr[sy0:sy1, sx0:sx1])
        up = cv2.resize(src, ((sx1 - sx0) * s, (sy1 - sy0) * s), interpolation=cv2.INTER_LINEAR)
        up = up[:, :, None] if up.ndim == 2 else up
        return up[y0 - sy0 * s:y1 - sy0 * s, x0 - sx0 * s:x1 - sx0 * s]


class _Displacement:
    def __init__(self, data: Any, pixel_size_um: float | None) -> None:
        self.path: Path | None = None
        pitch = None
        if isinstance(data, (str, os.PathLike)):
            from services.exr_tiles import image_info

            self.path = Path(data)
            if not self.path.exists():
                raise ValueError(f"displacement: {self.path}: no such file")
            info = image_info(self.path)
            if info["kind"] not in (None, "displacement"):
                raise ValueError(f"{self.path} is a {info['kind']} map, expected displacement")
            if info["nchannels"] != 1:
                raise ValueError(f"{self.path} has {info['nchannels']} channels, a displacement has 1")
            self.shape = (info["height"], info["width"])
            pitch = info["pixel_size_um"]
        else:
            if hasattr(data, "pixels"):
                pitch = data.pixel_size_um
                data = data.pixels
            self.arr = _check_displacement(data)
            self.shape = self.arr.shape
        if pixel_size_um is not None:
            pitch = pixel_size_um
        if pitch is None:
            raise ValueError("pixel_size_um is required: the displacement map carries no pixel pitch")
        self.dx = _check_pitch(pitch)

    def block(self, y0: int, y1: int, x0: int, x1: int, halo: int) -> np.ndarray:
        """Rows y0:y1, columns x0:x1 with ``halo`` pixels around (odd reflection at borders)."""
        h, w = self.shape
        ry0, ry1, rx0, rx1 = max(0, y0 - halo), min(h, y1 + halo), max(0, x0 - halo), min(w, x1 + halo)
        if self.path is not None:
            from services.exr_tiles import read_region

            z = read_region(self.path, ry0, ry1, rx0, rx1, channels=0)
            if not np.all(np.isfinite(z)):
                raise ValueError(f"{self.path}: displacement contains NaN or Inf")
        else:
            z = self.arr[ry0:ry1, rx0:rx1]
        pads = (ry0 - (y0 - halo), (y1 + halo) - ry1, rx0 - (x0 - halo), (x1 + halo) - rx1)
        return _pad_odd(np.ascontiguousarray(z, dtype=np.float32), pads)


def _albedo(name: str, value: Any, full: tuple[int, int], default: float, kind: str) -> Any:
    """A scalar albedo stays a float; a map becomes a ``_Map``."""
    if value is None:
        return float(default)
    if isinstance(value, (int, float, np.floating)) and not isinstance(value, bool):
        if not (math.isfinite(float(value)) and float(value) >= 0):
            raise ValueError(f"{name} must be a finite number >= 0, got {value}")
        return float(value)
    return _Map(name, value, full, channels=(1, 3), kind=kind)


# --------------------------------------------------------------------------- shading
# (specular, diffuse, single scattering) weights per polarization (analyser relative to the
# light's polarizer): the depolarized subsurface light is halved by any analyser.
_POL_WEIGHTS = {"parallel": (1.0, 0.5, 1.0), "cross": (0.0, 0.5, 0.0), "none": (1.0, 1.0, 1.0)}
_SET_STRIDE = 3 + 2 * _MAX_LOBES  # eta, abar, F for a distant light, (1/m^2, w/(pi m^2)) per lobe


@dataclass
class _Setup:
    shape: tuple[int, int]
    dx: float
    light_dir: np.ndarray | None
    light_pos: np.ndarray | None
    view: np.ndarray
    polarization: str
    sigma: float
    sets: list[_LobeSet]  # index 0: the default brdf, then one per region label given
    label_index: np.ndarray | None  # label 0..255 -> index into sets
    spec: Any  # float or _Map
    diff: Any
    ss: Any
    dnormals: _Map | None
    labels: _Map | None
    channels: int
    backend: str = "numpy"

    @property
    def halo(self) -> int:
        blur = self.dnormals is None and self.sigma > 0
        return 1 + (math.ceil(4.0 * self.sigma) if blur else 0)

    @cached_property
    def set_params(self) -> np.ndarray:
        rows = np.zeros((len(self.sets), _SET_STRIDE), np.float32)
        hdir = self.half_vector
        for i, s in enumerate(self.sets):
            rows[i, 0], rows[i, 1] = s.eta, s.abar
            if hdir is not None:
                rows[i, 2] = fresnel_dielectric(float(hdir @ self.view), s.eta)
            for k, (m, w) in enumerate(zip(s.ms, s.ws)):
                rows[i, 3 + 2 * k] = 1.0 / (m * m)
                rows[i, 4 + 2 * k] = w / (math.pi * m * m)
        return rows

    @property
    def half_vector(self) -> np.ndarray | None:
        """The uniform half vector of a distant light and the orthographic view."""
        if self.light_dir is None:
            return None
        h = self.light_dir + self.view
        return h / np.linalg.norm(h)

    @property
    def has_ss(self) -> bool:
        if _POL_WEIGHTS[self.polarization][2] == 0:
            return False
        return isinstance(self.ss, _Map) or self.ss != 0.0

    @cached_property
    def tables(self) -> np.ndarray:
        return np.stack([s.a_tab for s in self.sets]).astype(np.float32)


@dataclass
class _Block:
    """The inputs of one tile at the full resolution."""

    y0: int
    y1: int
    x0: int
    x1: int
    zpad: np.ndarray  # (h + 2 halo, w + 2 halo) heights
    zblur: np.ndarray | None  # the same, blurred, for the default diffuse normals
    dn: np.ndarray | None  # (h, w, 3) given diffuse normals
    idx: np.ndarray | None  # (h, w) uint8 lobe-set index
    spec: np.ndarray  # (h, w, C) or (1, 1, C)
    diff: np.ndarray
    ss: np.ndarray


def _value_block(value: Any, box: tuple[int, int, int, int]) -> np.ndarray:
    if isinstance(value, _Map):
        return np.ascontiguousarray(value.block(*box), dtype=np.float32)
    return np.full((1, 1, 1), value, np.float32)


def _prepare(setup: _Setup, disp: _Displacement, box: tuple[int, int, int, int]) -> _Block:
    y0, y1, x0, x1 = box
    halo = setup.halo
    zpad = disp.block(y0, y1, x0, x1, halo)
    zblur = dn = idx = None
    if setup.dnormals is not None:
        dn = np.ascontiguousarray(setup.dnormals.block(*box), dtype=np.float32)
    elif setup.sigma > 0:
        r = halo - 1
        zblur = cv2.GaussianBlur(zpad, (2 * r + 1, 2 * r + 1), setup.sigma,
                                 borderType=cv2.BORDER_REPLICATE)
    if setup.labels is not None:
        lab = setup.labels.block(*box)[:, :, 0]
        idx = setup.label_index[np.clip(np.rint(lab), 0, 255).astype(np.int32)].astype(np.uint8)
    return _Block(y0, y1, x0, x1, zpad, zblur, dn, idx, _value_block(setup.spec, box),
                  _value_block(setup.diff, box), _value_block(setup.ss, box))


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
    p, q = _slopes(b.zpad, halo, setup.dx)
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
        pd, qd = _slopes(b.zblur, halo, setup.dx)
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
    ks, kd, kss = (f32(k) for k in _POL_WEIGHTS[setup.polarization])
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


# --------------------------------------------------------------------------- OpenCL
_CL_SOURCE = Path(__file__).with_name("render.cl")
_cl_lock = threading.Lock()
_cl_programs: dict[int, Any] = {}


def opencl_available() -> bool:
    """True where the OpenCL device of ``services.opencl`` can be opened."""
    try:
        _cl_program()
        return True
    except Exception:  # noqa: BLE001 - any failure means: use numpy
        return False


def _cl_program(config: tuple[tuple[str, int], ...] = ()):
    """(context, queue, kernel) for one configuration, built once per context."""
    from services.opencl import get_context  # the one place that picks the device

    ctx, queue, _ = get_context()
    key = (id(ctx), config)
    with _cl_lock:
        kernel = _cl_programs.get(key)
        if kernel is None:
            import pyopencl as cl

            defines = {"N_MU": _N_MU, "MAX_LOBES": _MAX_LOBES, "SET_STRIDE": _SET_STRIDE, "NLOBES": 2,
                       "NCH": 1, "FACTOR": 1, "DMODE": 2, "LIGHT_POS": 0, "HAS_IDX": 0, "HAS_SS": 1,
                       **dict(config)}
            # fast-relaxed-math: 30 % less time on PoCL; agreement with NumPy stays ~1e-6 (tested)
            opts = [f"-D{k}={int(v)}" for k, v in sorted(defines.items())] + ["-cl-fast-relaxed-math"]
            prg = cl.Program(ctx, _CL_SOURCE.read_text()).build(options=opts)
            kernel = _cl_programs[key] = cl.Kernel(prg, "shade")
    return ctx, queue, kernel  # set_args and enqueue under _cl_lock


def _shade_opencl(setup: _Setup, b: _Block, factor: int) -> np.ndarray:
    """The same shading as ``_shade_numpy`` followed by ``_downsample``, as one kernel."""
    import pyopencl as cl

    halo = setup.halo
    h, w = b.y1 - b.y0, b.x1 - b.x0
    oh, ow, nch = h // factor, w // factor, setup.channels
    dmode = 1 if b.dn is not None else (0 if b.zblur is not None else 2)
    config = (("NLOBES", max(len(s.ms) for s in setup.sets)), ("NCH", nch), ("FACTOR", factor),
              ("DMODE", dmode), ("LIGHT_POS", int(setup.light_pos is not None)),
              ("HAS_IDX", int(b.idx is not None)), ("HAS_SS", int(setup.has_ss)))
    ctx, queue, kernel = _cl_program(config)
    mf = cl.mem_flags
    ro = mf.READ_ONLY | mf.COPY_HOST_PTR

    def buf(a):
        return cl.Buffer(ctx, ro, hostbuf=np.ascontiguousarray(a))

    dummy = np.zeros(1, np.float32)
    maps = []
    for m in (b.spec, b.diff, b.ss):
        px = 0 if m.shape[:2] == (1, 1) else m.shape[2]
        maps += [buf(m), np.int32(px), np.int32(m.shape[2])]
    H, W = setup.shape
    dx = setup.dx
    if setup.light_pos is None:
        light = np.array([*setup.light_dir, 0.0], np.float32)
        irr_scale = 1.0
    else:
        light = np.array([*setup.light_pos, 0.0], np.float32)
        irr_scale = float(setup.light_pos @ setup.light_pos)
    view = np.array([*setup.view, 0.0], np.float32)
    hv = setup.half_vector
    hdir = np.zeros(4, np.float32) if hv is None else np.array([*hv, hv @ setup.view], np.float32)
    ks, kd, kss = _POL_WEIGHTS[setup.polarization]
    out = np.empty((oh, ow, nch), np.float32)
    with _cl_lock:
        out_buf = cl.Buffer(ctx, mf.WRITE_ONLY, out.nbytes)
        args = (
            buf(b.zpad), buf(b.zblur if b.zblur is not None else dummy),
            buf(b.dn if b.dn is not None else dummy),
            buf(b.idx if b.idx is not None else np.zeros(1, np.uint8)),
            np.int32(w), np.int32(h), np.int32(w + 2 * halo), np.int32(halo), np.float32(0.5 / dx),
            buf(setup.set_params), buf(setup.tables),
            *maps,
            light, hdir, np.float32(irr_scale),
            np.float32(dx), np.float32((b.x0 + 0.5 - W / 2) * dx), np.float32((H / 2 - 0.5 - b.y0) * dx),
            view, np.float32(ks), np.float32(kd), np.float32(kss), out_buf,
        )
        kernel.set_args(*args)  # ``args`` keeps the buffers alive until the copy has finished
        cl.enqueue_nd_range_kernel(queue, kernel, (ow, oh), None)
        cl.enqueue_copy(queue, out, out_buf, is_blocking=True)
        del args
    return out


def _sub_block(b: _Block, r0: int, r1: int, c0: int, c1: int, halo: int) -> _Block:
    """Rows r0:r1, columns c0:c1 (relative to ``b``) of a prepared block, as views."""
    def part(a):
        return a if a.shape[:2] == (1, 1) else a[r0:r1, c0:c1]

    return _Block(
        b.y0 + r0, b.y0 + r1, b.x0 + c0, b.x0 + c1,
        b.zpad[r0:r1 + 2 * halo, c0:c1 + 2 * halo],
        None if b.zblur is None else b.zblur[r0:r1 + 2 * halo, c0:c1 + 2 * halo],
        None if b.dn is None else b.dn[r0:r1, c0:c1],
        None if b.idx is None else b.idx[r0:r1, c0:c1],
        part(b.spec), part(b.diff), part(b.ss))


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


# --------------------------------------------------------------------------- entry points
def _setup(disp: _Displacement, *, brdf, light, light_position_um, view, specular_albedo,
           diffuse_albedo, single_scatter_albedo, diffuse_normals, polarization, region_mask,
           region_brdfs, diffuse_sigma_px, backend) -> _Setup:
    full = disp.shape
    if polarization not in POLARIZATIONS:
        raise ValueError(f"polarization must be one of {POLARIZATIONS}, got {polarization!r}")
    v = _unit3(view, "view")
    if v[2] <= 0:
        raise ValueError(f"view {tuple(view)} is below the horizon (z must be > 0)")
    light_dir = light_pos = None
    if light_position_um is not None:
        light_pos = np.asarray(light_position_um, dtype=np.float64).reshape(-1)
        if light_pos.shape != (3,) or not np.all(np.isfinite(light_pos)):
            raise ValueError(f"light_position_um must be three finite numbers, got {light_position_um!r}")
        if light_pos[2] <= 0:
            raise ValueError(f"light position {tuple(light_pos)} is below the horizon (z must be > 0)")
    else:
        light_dir = _unit3(DEFAULT_LIGHT if light is None else light, "light")
        if light_dir[2] <= 0:
            raise ValueError(f"light {tuple(np.ravel(light))} is below the horizon (z must be > 0)")
    try:
        sigma = float(diffuse_sigma_px)
    except (TypeError, ValueError):
        raise ValueError(f"diffuse_sigma_px must be a number >= 0, got {diffuse_sigma_px!r}") from None
    if not (math.isfinite(sigma) and 0 <= sigma <= 64):
        raise ValueError(f"diffuse_sigma_px must be a number in [0, 64], got {diffuse_sigma_px!r}")
    if brdf is None:
        raise ValueError("brdf is required (a brdf.json path or its dict)")
    sets = [_lobe_set(brdf, "brdf")]
    labels = label_index = None
    if region_mask is not None:
        labels = _Map("region_mask", region_mask, full, channels=(1,), nearest=True, kind="mask")
        label_index = np.zeros(256, np.int32)
        for lab, b in (region_brdfs or {}).items():
            try:
                lab_i = int(lab)
            except (TypeError, ValueError):
                raise ValueError(f"region_brdfs keys must be labels 0..255, got {lab!r}") from None
            if not 0 <= lab_i <= 255:
                raise ValueError(f"region_brdfs keys must be labels 0..255, got {lab!r}")
            sets.append(_lobe_set(b, f"region_brdfs[{lab_i}]"))
            label_index[lab_i] = len(sets) - 1
        if len(sets) > 255:
            raise ValueError("at most 254 region BRDFs")
    elif region_brdfs:
        raise ValueError("region_brdfs needs a region_mask")
    spec = _albedo("specular_albedo", specular_albedo, full, 1.0, "specular_albedo")
    diff = _albedo("diffuse_albedo", diffuse_albedo, full, DEFAULT_DIFFUSE_ALBEDO, "diffuse_albedo")
    ss = _albedo("single_scatter_albedo", single_scatter_albedo, full, 0.0, "single_scatter_albedo")
    dn = None
    if diffuse_normals is not None:
        dn = _Map("diffuse_normals", diffuse_normals, full, channels=(3,), kind="normal")
    channels = max([m.nch for m in (spec, diff, ss) if isinstance(m, _Map)] + [1])
    if backend not in ("auto", "numpy", "opencl"):
        raise ValueError(f"backend must be 'auto', 'numpy' or 'opencl', got {backend!r}")
    if backend == "auto":
        big = full[0] * full[1] >= _OPENCL_MIN_PIXELS
        backend = "opencl" if big and opencl_available() else "numpy"
    elif backend == "opencl" and not opencl_available():
        raise ValueError("backend='opencl' but no OpenCL device can be opened")
    return _Setup(full, disp.dx, light_dir, light_pos, v, polarization, sigma, sets, label_index,
                  spec, diff, ss, dn, labels, channels, backend)


def _run(setup: _Setup, disp: _Displacement, factor: int, tile: int, progress: Progress | None,
         workers: int | None) -> np.ndarray:
    H, W = setup.shape
    if H % factor or W % factor:
        raise ValueError(f"the displacement's {H}x{W} pixels are not a whole number of "
                         f"{factor}x{factor} blocks (factor={factor})")
    tile = max(factor, tile // factor * factor)
    out = np.empty((H // factor, W // factor, setup.channels), np.float32)
    boxes = [(y, min(H, y + tile), x, min(W, x + tile)) for y in range(0, H, tile) for x in range(0, W, tile)]
    progress = progress or noop
    workers = max(1, int(workers or min(2, os.cpu_count() or 1)))

    def one(box):
        y0, y1, x0, x1 = box
        out[y0 // factor:y1 // factor, x0 // factor:x1 // factor] = _shade(setup, _prepare(setup, disp, box), factor)

    if workers == 1 or len(boxes) == 1:
        for i, box in enumerate(boxes):
            one(box)
            progress((i + 1) / len(boxes), f"tile {i + 1}/{len(boxes)}")
        return out
    # a bounded pipeline: at most ``workers`` tiles in memory at once
    pending: deque = deque()
    done = 0
    with ThreadPoolExecutor(workers) as ex:
        for box in boxes:
            pending.append(ex.submit(one, box))
            if len(pending) >= workers:
                pending.popleft().result()
                done += 1
                progress(done / len(boxes), f"tile {done}/{len(boxes)}")
        while pending:
            pending.popleft().result()
            done += 1
            progress(done / len(boxes), f"tile {done}/{len(boxes)}")
    return out


_OPTIONS_DOC = """
    brdf : dict or path
        ``brdf.json`` (``services.brdf.load_brdf``): the lobes and eta used where no region
        BRDF applies. Required.
    light : (x, y, z), optional
        Direction towards a distant light (normalized here); default ``DEFAULT_LIGHT``, a
        flash beside the camera (8 degrees off the view). ``z <= 0`` is a ValueError.
    light_position_um : (x, y, z), optional
        A point light at this position instead (micrometres; origin at the map's centre on
        the zero height; +x right, +y up). Irradiance falls off as 1/r^2, normalized to 1 at
        normal incidence at the origin.
    view : (x, y, z)
        Orthographic view direction (default (0, 0, 1)).
    specular_albedo, diffuse_albedo, single_scatter_albedo : float or map, optional
        Maps (arrays, ``Image``s or EXR paths), 1 or 3 channels, at the displacement's size
        or an integer fraction of it (then upsampled bilinearly). ``specular_albedo``
        multiplies the Cook-Torrance lobe (1: a clean dielectric of index eta, the
        convention of ``services.simulate``). Defaults: 1.0, 0.5 grey, 0.0.
    diffuse_normals : (h, w, 3) map, optional
        Normals for the diffuse term (e.g. the scan's 4K normals), at the displacement's
        size or an integer fraction of it; default: those of the displacement blurred by a
        Gaussian of ``diffuse_sigma_px``.
    polarization : {"parallel", "cross", "none"}
        ``parallel``: specular + diffuse / 2 + single scattering; ``cross``: diffuse / 2;
        ``none``: everything.
    region_mask : (h, w) label map, optional, and region_brdfs : {label: brdf}, optional
        Per-region lobes (labels of SPEC section 3; a PNG, an EXR or an array at the
        displacement's size or an integer fraction of it, upsampled by nearest neighbour);
        labels without an entry use ``brdf``.
    diffuse_sigma_px : float
        Gaussian blur of the displacement for the default diffuse normals (pixels; 0: the
        specular normals).
    backend : {"auto", "numpy", "opencl"}
        ``auto``: OpenCL (the device of ``services.synthesis.cl``) for maps of 1 Mpx and
        more where a device opens, else NumPy (the reference).
    workers : int, optional
        Threads preparing and shading tiles (default: up to 2).
    progress : callable(fraction, message), optional
"""


def render(
    displacement_um: Any,
    *,
    pixel_size_um: float | None = None,
    brdf: Any = None,
    light: Any = DEFAULT_LIGHT,
    light_position_um: Any = None,
    view: Any = (0.0, 0.0, 1.0),
    specular_albedo: Any = None,
    diffuse_albedo: Any = None,
    single_scatter_albedo: Any = None,
    diffuse_normals: Any = None,
    polarization: str = "parallel",
    region_mask: Any = None,
    region_brdfs: Mapping[int, Any] | None = None,
    diffuse_sigma_px: float = DEFAULT_DIFFUSE_SIGMA_PX,
    backend: str = "auto",
    tile: int = 1024,
    workers: int | None = None,
    progress: Progress | None = None,
) -> np.ndarray:
    """Point-lit render of a displacement map at its own resolution.

    Parameters
    ----------
    displacement_um : (H, W) array, ``Image`` or EXR path
        Heights in micrometres.
    pixel_size_um : float
        Pixel pitch (required unless the map carries it).
{options}    tile : int
        Tile side in pixels (bounds the temporary memory, about 200 bytes per tile pixel).

    Returns
    -------
    (H, W) float32 for one-channel albedos, else (H, W, 3): linear HDR reflected radiance for
    a light of unit irradiance at normal incidence.

    Notes
    -----
    Per pixel, with ``n`` from the central-difference slopes, ``h = (l + v) / |l + v|``, ``E``
    the irradiance factor (1 for a distant light) and ``a(mu)`` the lobe's directional albedo:

    - specular ``L_s = rho_s sum_k w_k D(n.h; m_k) F(v.h) G / (4 n.v) E`` (Cook and Torrance
      1982 with the normalized Beckmann D of Walter et al. 2007);
    - diffuse ``L_d = rho_d (1 - rho_s a(n_d.l)) (1 - rho_s a(n_d.v)) / (1 - rho_s abar)
      (n_d.l) E / pi`` on the diffuse normal n_d (Kelemen and Szirmay-Kalos 2001);
    - single scattering, the same coupled Lambertian lobe on the specular normal with
      ``rho_ss`` (polarization preserving, as in ``services.simulate``).

    The reflected flux is ``rho_s a(mu_l) + (1 - rho_s a(mu_l)) (rho_d + rho_ss)``: never
    more than arrives for ``rho_s <= 1`` and ``rho_d + rho_ss <= 1`` (with n_d = n). About 70
    float32 operations per pixel.

    Examples
    --------
    >>> z = np.zeros((8, 8), np.float32)
    >>> img = render(z, pixel_size_um=7.0, brdf={{"lobes": [{{"m": 0.15, "weight": 1.0}}]}},
    ...              light=(0, 0, 1), diffuse_albedo=0.0)
    >>> img.shape, img.dtype, round(float(img[4, 4]), 4)  # D(0) F(1) / 4
    ((8, 8), dtype('float32'), 0.0709)
    """
    disp = _Displacement(displacement_um, pixel_size_um)
    setup = _setup(disp, brdf=brdf, light=light, light_position_um=light_position_um, view=view,
                   specular_albedo=specular_albedo, diffuse_albedo=diffuse_albedo,
                   single_scatter_albedo=single_scatter_albedo, diffuse_normals=diffuse_normals,
                   polarization=polarization, region_mask=region_mask, region_brdfs=region_brdfs,
                   diffuse_sigma_px=diffuse_sigma_px, backend=backend)
    out = _run(setup, disp, 1, _tile(tile), progress, workers)
    return out[:, :, 0] if out.shape[2] == 1 else out


def render_downsampled(
    path_or_arrays: Any,
    factor: int = 4,
    tile: int = 2048,
    *,
    pixel_size_um: float | None = None,
    brdf: Any = None,
    light: Any = DEFAULT_LIGHT,
    light_position_um: Any = None,
    view: Any = (0.0, 0.0, 1.0),
    specular_albedo: Any = None,
    diffuse_albedo: Any = None,
    single_scatter_albedo: Any = None,
    diffuse_normals: Any = None,
    polarization: str = "parallel",
    region_mask: Any = None,
    region_brdfs: Mapping[int, Any] | None = None,
    diffuse_sigma_px: float = DEFAULT_DIFFUSE_SIGMA_PX,
    backend: str = "auto",
    workers: int | None = None,
    progress: Progress | None = None,
) -> np.ndarray:
    """Render at the displacement's resolution (e.g. 16K) and area-average down by ``factor``.

    Parameters
    ----------
    path_or_arrays : EXR path, ``Image``, (H, W) array, or a dict
        The displacement; a dict holds ``displacement`` and optionally ``specular_albedo``,
        ``diffuse_albedo``, ``single_scatter_albedo``, ``diffuse_normals``, ``region_mask``
        (paths or arrays), which take the place of the keyword arguments of the same names.
    factor : int
        Downsampling factor (4: 16K to 4K); H and W must be multiples of it.
    tile : int
        Tile side at the full resolution (rounded down to a multiple of ``factor``). Files are
        read tile by tile with a halo (``services.exr_tiles.read_region``: OpenImageIO
        ``read_tiles`` / ``read_scanlines`` of a window), so the full-resolution maps are
        never held whole.
{options}
    Returns
    -------
    (H / factor, W / factor[, 3]) float32 linear radiance: the mean of the full-resolution
    radiance over each factor x factor block (a box area filter in linear space, so the
    highlights of sub-pixel microgeometry keep their energy).

    Notes
    -----
    Tiles share only a halo of ``1 + ceil(4 sigma)`` pixels, read again per tile (the slope
    stencil and the diffuse blur see real neighbours, so there are no seams); the result
    equals a full-resolution render averaged afterwards, to float32 rounding. Peak memory:
    the output, the reduced auxiliary maps (held whole) and about 200 bytes per tile pixel
    per worker (NumPy) or 40 (OpenCL).
    """
    if isinstance(path_or_arrays, Mapping):
        maps = dict(path_or_arrays)
        if "displacement" not in maps:
            raise ValueError("path_or_arrays: a dict needs a 'displacement' entry")
        disp_src = maps.pop("displacement")
        allowed = {"specular_albedo", "diffuse_albedo", "single_scatter_albedo", "diffuse_normals",
                   "region_mask"}
        unknown = set(maps) - allowed
        if unknown:
            raise ValueError(f"path_or_arrays: unknown maps {sorted(unknown)}; allowed {sorted(allowed)}")
        specular_albedo = maps.get("specular_albedo", specular_albedo)
        diffuse_albedo = maps.get("diffuse_albedo", diffuse_albedo)
        single_scatter_albedo = maps.get("single_scatter_albedo", single_scatter_albedo)
        diffuse_normals = maps.get("diffuse_normals", diffuse_normals)
        region_mask = maps.get("region_mask", region_mask)
    else:
        disp_src = path_or_arrays
    if isinstance(factor, bool) or not isinstance(factor, (int, np.integer)) or factor < 1:
        raise ValueError(f"factor must be a positive integer, got {factor!r}")
    disp = _Displacement(disp_src, pixel_size_um)
    setup = _setup(disp, brdf=brdf, light=light, light_position_um=light_position_um, view=view,
                   specular_albedo=specular_albedo, diffuse_albedo=diffuse_albedo,
                   single_scatter_albedo=single_scatter_albedo, diffuse_normals=diffuse_normals,
                   polarization=polarization, region_mask=region_mask, region_brdfs=region_brdfs,
                   diffuse_sigma_px=diffuse_sigma_px, backend=backend)
    out = _run(setup, disp, int(factor), _tile(tile), progress, workers)
    return out[:, :, 0] if out.shape[2] == 1 else out


def _tile(tile: Any) -> int:
    if isinstance(tile, bool) or not isinstance(tile, (int, np.integer)) or tile < 16:
        raise ValueError(f"tile must be an integer of at least 16 pixels, got {tile!r}")
    return int(tile)


render.__doc__ = render.__doc__.format(options=_OPTIONS_DOC.lstrip("\n"))
render_downsampled.__doc__ = render_downsampled.__doc__.format(options=_OPTIONS_DOC.strip("\n"))
