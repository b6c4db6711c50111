"""The simulated scene: a height map's normals (``services.surfaces``, numpy.gradient's
one-sided borders), their blurred copy for the subsurface irradiance, the albedo maps, and
the per-pixel table coordinates of both normals.

Subsurface light is spread by a per-channel sum of two Gaussians, red widest (Jensen et al.
2001; d'Eon et al. 2007), and leaves with ``rho_d / pi``. Default albedos
(``default_albedo_maps``) follow the height map: less specular and slightly darker in furrows
and pores.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

from services.checks import check_map, check_pitch
from services.simulate.optics import _GRID, _TILT_MAX, _lobes_key
from services.surfaces import normals_from_height

__all__ = ["SkinOptics", "default_albedo_maps", "normals_from_height"]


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



def _prepare(height_um, pixel_size_um, brdf_lobes, eta, specular_albedo, diffuse_albedo,
             single_scatter_albedo, optics, seed):
    """The scene of a height map and its albedos (defaults drawn from ``seed``), the BRDF's
    lobe key and eta, all checked."""
    h = check_map(height_um, "height_um", dtype=np.float32, min_size=2)
    pixel_size_um = check_pitch(pixel_size_um)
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
    return _Scene(h, pixel_size_um, optics, spec, diff, ss), lobes_key, eta
