"""One render's configuration and its tiles' inputs.

``_setup`` checks every option once (polarization, light and view above the horizon, the
diffuse blur, the lobe sets per region label, the albedo and normal maps, the backend) into a
``_Setup``; ``_prepare`` reads one tile's inputs (heights with their halo, the blurred heights
for the default diffuse normals, lobe-set indices, albedo blocks) into a ``_Block``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import cached_property
from typing import Any

import cv2
import numpy as np

from services.brdf import fresnel_dielectric
from services.render.cl import opencl_available
from services.render.geometry import _unit3
from services.render.inputs import Displacement, _albedo, _Map
from services.render.lobes import _SET_STRIDE, _lobe_set, _LobeSet

__all__ = ["DEFAULT_DIFFUSE_ALBEDO", "DEFAULT_DIFFUSE_SIGMA_PX", "DEFAULT_LIGHT", "POLARIZATIONS"]

POLARIZATIONS = ("parallel", "cross", "none")
# A flash beside the camera: 0.1 of the working distance to the side and above (8.0 degrees).
DEFAULT_LIGHT = tuple(float(c) for c in np.array([0.1, 0.1, 1.0]) / math.sqrt(1.02))
DEFAULT_DIFFUSE_ALBEDO = 0.5
DEFAULT_DIFFUSE_SIGMA_PX = 2.0
_OPENCL_MIN_PIXELS = 1 << 20
# (specular, diffuse, single scattering) weights per polarization (analyser relative to the
# light's polarizer): the depolarized subsurface light is halved by any analyser.
_POL_WEIGHTS = {"parallel": (1.0, 0.5, 1.0), "cross": (0.0, 0.5, 0.0), "none": (1.0, 1.0, 1.0)}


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

    @property
    def pol_weights(self) -> tuple[float, float, float]:
        """(specular, diffuse, single scattering) weights of the polarization."""
        return _POL_WEIGHTS[self.polarization]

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
        if self.pol_weights[2] == 0:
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


def _prepare(setup: _Setup, disp: Displacement, box: tuple[int, int, int, int]) -> _Block:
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


def _setup(disp: Displacement, *, brdf, light, light_position_um, view, specular_albedo,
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
