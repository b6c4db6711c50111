"""The target B: the scan's high-passed band and its A/B features at one level over a domain.

B is the scan's mesostructure high-passed at the cut-off (``guide.scan_band``; Graham et al.
2013, section 5), remapped by the guide (``guide``), resampled to the level's pitch in global
pixel coordinates (``services.resampling``) and projected on the A basis: the A/B term of the
distance ``d(p, q)`` (Hertzmann et al. 2001, section 3.1). ``b_margin`` / ``b_crop_box``: the
scan crop a tile needs so its features equal the whole scan's.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from services.bands import sigma_for_cutoff
from services.resampling import resample, source_span
from services.synthesis import cl
from services.synthesis import pca as _pca
from services.synthesis.exemplar import ExemplarPyramid
from services.synthesis.guide import GuideMap, scan_band
from services.synthesis.params import GUIDE_MARGIN_PX

__all__ = ["TargetLevel", "b_crop_box", "b_margin", "params_pca", "target_level"]


@dataclass
class TargetLevel:
    """The scan at one level over a domain: its A/B features (and band, for no-PCA)."""

    origin: tuple[int, int]  # global (row, col) at this level
    shape: tuple[int, int]
    fb: np.ndarray  # (h, w, da) float32
    band: np.ndarray  # (h, w) float32, B high-passed at this level's pitch
    fb_padded: np.ndarray | None = None  # the same in the kernels' layout, when made on the device


def b_margin(b_pitch_um: float, cutoff_um: float) -> int:
    """Scan pixels a crop needs around its use so its low-pass equals the whole scan's."""
    # The cut-off's filter and the guide's remapping filter (GUIDE_SIGMAS_PX) after it.
    return math.ceil(4.0 * sigma_for_cutoff(cutoff_um, b_pitch_um)) + 1 + GUIDE_MARGIN_PX


def b_crop_box(
    box_level: tuple[int, int, int, int],
    level_pitch: float,
    b_pitch_um: float,
    b_shape: tuple[int, int],
    cutoff_um: float,
    extra: int = 0,
) -> tuple[int, int, int, int]:
    """The scan crop (rows, cols, at the scan's pitch) that ``target_level`` needs for a box."""
    y0, y1, x0, x1 = box_level
    m = b_margin(b_pitch_um, cutoff_um)
    sy = source_span(y0 - extra, y1 - y0 + 2 * extra, level_pitch, b_pitch_um, b_shape[0])
    sx = source_span(x0 - extra, x1 - x0 + 2 * extra, level_pitch, b_pitch_um, b_shape[1])
    return (
        max(0, sy[0] - m),
        min(b_shape[0], sy[1] + m),
        max(0, sx[0] - m),
        min(b_shape[1], sx[1] + m),
    )


def target_level(
    meso_b: np.ndarray,
    b_pitch_um: float,
    pyr: ExemplarPyramid,
    level: int,
    box: tuple[int, int, int, int],
    *,
    b_origin: tuple[int, int] = (0, 0),
    b_full_shape: tuple[int, int] | None = None,
    gain: float = 1.0,
    guide: GuideMap | None = None,
    backend: str = "numpy",
) -> TargetLevel:
    """Features of the scan over ``box`` (global rows y0:y1, cols x0:x1 at ``level``).

    ``meso_b`` may be a crop of the whole scan (top-left at ``b_origin``, whole shape
    ``b_full_shape``); it must hold ``b_crop_box(...)`` for exact results. ``gain`` scales
    the scan's band before its features are taken (``ExemplarPyramid.guide_gain``); ``guide``,
    when given, remaps it instead (``GuideMap``, ``ExemplarPyramid.guide_map``).
    """
    lev = pyr.levels[level]
    full = b_full_shape or np.shape(meso_b)
    r = lev.r
    y0, y1, x0, x1 = box
    band_crop = scan_band(meso_b, b_pitch_um, pyr.cutoff_um)
    band_crop = guide.apply(band_crop) if guide is not None else band_crop * np.float32(gain)
    big = resample(
        band_crop,
        src_pitch=b_pitch_um,
        dst_pitch=lev.pitch_um,
        dst_box=(y0 - r, y1 + r, x0 - r, x1 + r),
        src_origin=b_origin,
        src_shape=full,
    )
    band = big[r : -r or None, r : -r or None] if r else big
    padded = None
    if lev.basis_a is None:
        fb = np.zeros((y1 - y0, x1 - x0, 0), np.float32)
    elif backend == "opencl" and params_pca(pyr):
        padded = cl.project_target(lev, big)
        fb = padded[..., : lev.da]
    else:
        fb = np.ascontiguousarray(
            _pca.project(big, lev.basis_a)[r : big.shape[0] - r, r : big.shape[1] - r]
        )
    return TargetLevel((y0, x0), (y1 - y0, x1 - x0), fb, np.ascontiguousarray(band), padded)


def params_pca(pyr: ExemplarPyramid) -> bool:
    return bool(pyr.params.pca)
