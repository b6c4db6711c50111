"""Procedural skin microstructure: height maps of facial skin patches (SPEC sections 2, 9).

No public skin microstructure exemplars exist at hand, so the project makes its own. A patch is
the sum of five layers, each with per-region statistics (``REGION_PARAMS``):

- a polygonal furrow network: the edges of a jittered Voronoi tessellation become grooves,
  with a primary network (cells of a few hundred micrometres) subdivided by a shallower
  secondary one; cells are stretched along the region's dominant wrinkle direction;
- fine wrinkles: long thin grooves at the zero crossings of band-limited, oriented noise;
- pores: small round depressions (tens to a couple of hundred micrometres wide);
- fine isotropic roughness;
- a slow undulation (what is left of the mesostructure at patch scale).

Heights are float32 micrometres, positive out of the skin, row 0 at the top (SPEC section 2).
All lengths are in micrometres, so the same region gives the same surface at any pitch.
The statistics are plausible values for adult facial skin (furrow cells 150-600 um, furrow
depths of a few um to ~10 um, pores 60-220 um wide), not measurements of one subject.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np
from scipy import fft as sfft

from services.checks import check_pitch

__all__ = ["REGION_ALIASES", "REGION_PARAMS", "SkinParams", "canonical_region", "generate_skin"]


@dataclass(frozen=True)
class SkinParams:
    """Statistics of one facial region's microstructure (all lengths in micrometres).

    Attributes
    ----------
    cell_size_um : mean diameter of the primary furrow cells.
    furrow_depth_um, furrow_width_um : depth and Gaussian half-width of the primary grooves.
    secondary_cell_size_um, secondary_depth_um : the finer network subdividing the cells.
    anisotropy : length-to-width ratio of the cells along ``wrinkle_angle_deg`` (1: isotropic).
    wrinkle_angle_deg : dominant direction of the fine wrinkles, degrees counter-clockwise from
        image +x (with +y up, SPEC section 2).
    wrinkle_depth_um, wrinkle_spacing_um, wrinkle_spread_deg : fine wrinkle depth, spacing
        across the lines and angular spread of their directions.
    pore_density_per_mm2 : pores per square millimetre.
    pore_diameter_um, pore_depth_um : (min, max) ranges; deeper pores are wider.
    roughness_um, roughness_scale_um : RMS and correlation length of the fine roughness.
    undulation_um, undulation_scale_um : RMS and correlation length of the slow undulation.
    """

    cell_size_um: float
    furrow_depth_um: float
    furrow_width_um: float
    secondary_cell_size_um: float
    secondary_depth_um: float
    anisotropy: float
    wrinkle_angle_deg: float
    wrinkle_depth_um: float
    wrinkle_spacing_um: float
    wrinkle_spread_deg: float
    pore_density_per_mm2: float
    pore_diameter_um: tuple[float, float]
    pore_depth_um: tuple[float, float]
    roughness_um: float = 0.4
    roughness_scale_um: float = 14.0
    undulation_um: float = 2.0
    undulation_scale_um: float = 1500.0


# Forehead: horizontal lines, medium pores. Temple: fine, shallow, sparse small pores, crow's
# feet direction. Cheek: large cells, diagonal lines, many medium pores. Nose: small cells,
# dense large deep pores, little wrinkling. Chin: medium, near-vertical, dense pores.
REGION_PARAMS: dict[str, SkinParams] = {
    "forehead": SkinParams(
        cell_size_um=380.0, furrow_depth_um=6.0, furrow_width_um=11.0,
        secondary_cell_size_um=170.0, secondary_depth_um=2.2, anisotropy=1.7,
        wrinkle_angle_deg=0.0, wrinkle_depth_um=3.0, wrinkle_spacing_um=130.0,
        wrinkle_spread_deg=10.0, pore_density_per_mm2=0.6,
        pore_diameter_um=(70.0, 150.0), pore_depth_um=(5.0, 12.0)),
    "temple": SkinParams(
        cell_size_um=280.0, furrow_depth_um=4.0, furrow_width_um=9.0,
        secondary_cell_size_um=140.0, secondary_depth_um=1.5, anisotropy=1.5,
        wrinkle_angle_deg=25.0, wrinkle_depth_um=2.5, wrinkle_spacing_um=100.0,
        wrinkle_spread_deg=14.0, pore_density_per_mm2=0.25,
        pore_diameter_um=(60.0, 110.0), pore_depth_um=(3.0, 7.0), roughness_um=0.3),
    "cheek": SkinParams(
        cell_size_um=520.0, furrow_depth_um=7.5, furrow_width_um=13.0,
        secondary_cell_size_um=220.0, secondary_depth_um=2.8, anisotropy=1.3,
        wrinkle_angle_deg=-35.0, wrinkle_depth_um=2.0, wrinkle_spacing_um=160.0,
        wrinkle_spread_deg=18.0, pore_density_per_mm2=0.9,
        pore_diameter_um=(90.0, 180.0), pore_depth_um=(7.0, 16.0)),
    "nose": SkinParams(
        cell_size_um=240.0, furrow_depth_um=3.5, furrow_width_um=9.0,
        secondary_cell_size_um=120.0, secondary_depth_um=1.2, anisotropy=1.1,
        wrinkle_angle_deg=90.0, wrinkle_depth_um=0.8, wrinkle_spacing_um=120.0,
        wrinkle_spread_deg=30.0, pore_density_per_mm2=2.2,
        pore_diameter_um=(110.0, 220.0), pore_depth_um=(12.0, 26.0), roughness_um=0.35),
    "chin": SkinParams(
        cell_size_um=420.0, furrow_depth_um=6.5, furrow_width_um=12.0,
        secondary_cell_size_um=190.0, secondary_depth_um=2.4, anisotropy=1.25,
        wrinkle_angle_deg=80.0, wrinkle_depth_um=1.8, wrinkle_spacing_um=140.0,
        wrinkle_spread_deg=20.0, pore_density_per_mm2=1.3,
        pore_diameter_um=(90.0, 170.0), pore_depth_um=(9.0, 18.0)),
}

# Names used elsewhere (region mask labels of SPEC section 3, plurals) mapped onto the five
# generated regions; upper eyelids are synthesized from the forehead exemplar, as in the paper.
REGION_ALIASES: dict[str, str] = {
    "temples": "temple", "cheeks": "cheek", "eyelid": "forehead", "eyelids": "forehead",
    "upper_eyelid": "forehead", "upper_eyelids": "forehead",
}


def canonical_region(region: str) -> str:
    """The ``REGION_PARAMS`` key for a region name (plurals and eyelids accepted)."""
    if not isinstance(region, str):
        raise ValueError(f"region must be a string, got {type(region).__name__}")  # noqa: TRY004
    key = region.strip().lower()
    key = REGION_ALIASES.get(key, key)
    if key not in REGION_PARAMS:
        known = ", ".join(sorted(set(REGION_PARAMS) | set(REGION_ALIASES)))
        raise ValueError(f"region must be one of {known}; got {region!r}")
    return key


def _check_shape(shape) -> tuple[int, int]:
    if isinstance(shape, (int, np.integer)):
        shape = (int(shape), int(shape))
    try:
        h, w = (int(s) for s in shape)
    except (TypeError, ValueError):
        raise ValueError(f"shape must be (height, width), got {shape!r}") from None
    if h < 2 or w < 2:
        raise ValueError(f"shape must be at least 2 x 2 pixels, got {(h, w)}")
    if h * w > 16384 * 16384:
        raise ValueError(f"shape {(h, w)} is too large (at most 16384 x 16384 pixels)")
    return h, w


def _lowfreq_noise(shape, scale_px: float, rng: np.random.Generator) -> np.ndarray:
    """Unit-RMS Gaussian-correlated noise with correlation length ``scale_px``, made coarse and
    upsampled (cheap for large scales)."""
    h, w = shape
    step = max(1.0, scale_px / 4.0)
    # At least 24 coarse cells (6 correlation lengths), so the field is normalized as a large
    # one would be: a patch smaller than the correlation length sees a gentle slope, not a
    # unit-RMS field.
    ch, cw = max(24, math.ceil(h / step) + 3), max(24, math.ceil(w / step) + 3)
    coarse = rng.standard_normal((ch, cw)).astype(np.float32)
    coarse = cv2.GaussianBlur(coarse, (0, 0), sigmaX=scale_px / step, borderType=cv2.BORDER_REFLECT_101)
    coarse -= np.float32(coarse.mean())
    coarse /= max(float(coarse.std()), 1e-12)
    if step == 1.0:
        return coarse[:h, :w].copy()
    out = cv2.resize(coarse, (round(cw * step), round(ch * step)), interpolation=cv2.INTER_CUBIC)
    return out[:h, :w].copy()


def _spectral_noise(shape, rng: np.random.Generator, transfer) -> np.ndarray:
    """White noise filtered in the Fourier domain by ``transfer(fy, fx)`` (cycles/px), unit RMS."""
    h, w = shape
    white = rng.standard_normal((h, w)).astype(np.float32)
    spec = sfft.rfft2(white, workers=-1)
    fy = sfft.fftfreq(h).astype(np.float32)[:, None]
    fx = sfft.rfftfreq(w).astype(np.float32)[None, :]
    spec *= transfer(fy, fx)
    out = sfft.irfft2(spec, s=(h, w), workers=-1).astype(np.float32)
    out /= max(float(out.std()), 1e-12)
    return out


def _voronoi_edge_distance(shape, cell_px: float, anisotropy: float, angle_deg: float,
                           rng: np.random.Generator) -> np.ndarray:
    """Distance in output pixels to the nearest edge of a jittered Voronoi tessellation whose
    cells (mean diameter ``cell_px``) are stretched by ``anisotropy`` along ``angle_deg``.

    The tessellation is built in an isotropic "cell space" (OpenCV's labelled distance
    transform gives each pixel its nearest seed; label changes are the edges) and warped onto
    the output grid by an area-preserving stretch and rotation.
    """
    h, w = shape
    a = math.sqrt(max(anisotropy, 1.0))
    # Image angle with y up: a direction at +angle points to decreasing rows.
    t = math.radians(angle_deg)
    c, s = math.cos(t), math.sin(t)
    # Output pixel (x, y_rows) -> cell space: rotate onto (along, across), compress along.
    along = np.array([c, -s])
    across = np.array([s, c])
    m0 = np.stack([along / a, across * a])  # 2x2, cell = m @ (p - centre)
    corners = np.array([[0, 0], [w, 0], [0, h], [w, h]], dtype=np.float64) - [w / 2, h / 2]
    # Cell space is isotropic, so any rotation of it will do: take the one whose bounding box
    # of the output rectangle is smallest (the distance transforms dominate the cost).
    best = None
    for phi in np.linspace(0.0, np.pi, 37)[:-1]:
        rot = np.array([[math.cos(phi), -math.sin(phi)], [math.sin(phi), math.cos(phi)]])
        cc = corners @ (rot @ m0).T
        ext = cc.max(axis=0) - cc.min(axis=0)
        if best is None or ext[0] * ext[1] < best[0]:
            best = (ext[0] * ext[1], rot @ m0, cc)
    _, m, cc = best
    margin = 1.5 * cell_px
    lo = cc.min(axis=0) - margin
    hi = cc.max(axis=0) + margin
    cw, ch = math.ceil(hi[0] - lo[0]), math.ceil(hi[1] - lo[1])
    # Jittered grid of seeds (near-regular, as skin cells are).
    nx, ny = math.ceil(cw / cell_px) + 1, math.ceil(ch / cell_px) + 1
    gx, gy = np.meshgrid(np.arange(nx), np.arange(ny))
    jit = rng.uniform(-0.45, 0.45, size=(2, ny, nx))
    sx = np.clip(((gx + 0.5 + jit[0]) * cell_px).astype(np.int64), 0, cw - 1).ravel()
    sy = np.clip(((gy + 0.5 + jit[1]) * cell_px).astype(np.int64), 0, ch - 1).ravel()
    src = np.full((ch, cw), 255, np.uint8)
    src[sy, sx] = 0
    _, labels = cv2.distanceTransformWithLabels(src, cv2.DIST_L2, 5, labelType=cv2.DIST_LABEL_CCOMP)
    edge = np.zeros((ch, cw), np.uint8)
    edge[:, 1:] |= (labels[:, 1:] != labels[:, :-1]).astype(np.uint8)
    edge[1:, :] |= (labels[1:, :] != labels[:-1, :]).astype(np.uint8)
    dist = cv2.distanceTransform((1 - edge) * 255, cv2.DIST_L2, cv2.DIST_MASK_PRECISE)
    # Edges sit between pixels: half a pixel closer than measured.
    dist = np.maximum(dist - 0.5, 0.0)
    # Affine map dst -> src for warpAffine(WARP_INVERSE_MAP): q = m @ (p - centre) - lo.
    offset = -m @ np.array([w / 2, h / 2]) - lo
    mat = np.hstack([m, offset[:, None]]).astype(np.float64)
    out = cv2.warpAffine(dist, mat, (w, h), flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
                         borderMode=cv2.BORDER_REPLICATE)
    return out


def _pores(shape, p: SkinParams, pixel_size_um: float, rng: np.random.Generator) -> np.ndarray:
    """Sum of round funnel-shaped depressions (negative heights).

    Profile z(r) = -depth * exp(-3 (2 r / D)^3): flat-bottomed with steep walls, 5 % of its
    depth at the rim r = D / 2. Each pore is added over its own bounding box.
    """
    h, w = shape
    area_mm2 = h * w * (pixel_size_um * 1e-3) ** 2
    n = int(rng.poisson(p.pore_density_per_mm2 * area_mm2))
    out = np.zeros((h, w), np.float32)
    if n == 0:
        return out
    u = rng.uniform(0.0, 1.0, n)
    dmin, dmax = p.pore_diameter_um
    diam = dmin * (dmax / dmin) ** u  # log-uniform sizes
    zmin, zmax = p.pore_depth_um
    depth = (zmin + (zmax - zmin) * u) * rng.uniform(0.8, 1.2, n)  # deeper pores are wider
    ecc = rng.uniform(1.0, 1.3, n)  # slightly elliptical openings
    ori = rng.uniform(0.0, np.pi, n)
    x = rng.uniform(0.0, w, n)
    y = rng.uniform(0.0, h, n)
    for i in range(n):
        rad = 0.5 * diam[i] / pixel_size_um  # rim radius in pixels
        reach = math.ceil(1.3 * rad * ecc[i]) + 1
        x0, x1 = max(int(x[i]) - reach, 0), min(int(x[i]) + reach + 1, w)
        y0, y1 = max(int(y[i]) - reach, 0), min(int(y[i]) + reach + 1, h)
        if x0 >= x1 or y0 >= y1:
            continue
        yy, xx = np.mgrid[y0:y1, x0:x1].astype(np.float32)
        dx, dy = xx + 0.5 - x[i], yy + 0.5 - y[i]
        c, s = math.cos(ori[i]), math.sin(ori[i])
        a, b = (dx * c + dy * s) / ecc[i], -dx * s + dy * c
        t = np.sqrt(a * a + b * b) / max(rad, 0.5)
        out[y0:y1, x0:x1] -= np.float32(depth[i]) * np.exp(-3.0 * t * t * t)
    return out


def generate_skin(
    shape: int | tuple[int, int],
    *,
    region: str,
    pixel_size_um: float = 7.0,
    seed: int | np.random.Generator | None = 0,
    params: SkinParams | None = None,
) -> np.ndarray:
    """A procedural skin microstructure height map.

    Parameters
    ----------
    shape : (height, width) in pixels, or one int for a square patch.
    region : forehead, temple, cheek, nose, chin (plurals and eyelid accepted; eyelids use the
        forehead statistics).
    pixel_size_um : pixel pitch in micrometres (default 7, as the paper's exemplars).
    seed : int seed or a ``numpy.random.Generator``; the same seed gives the same patch.
    params : override the region's ``SkinParams``.

    Returns
    -------
    (H, W) float32 heights in micrometres, positive out of the skin, zero mean.

    Notes
    -----
    h = -D1 g(d1/w1) m(x) - D2 g(d2/w2) - Dw exp(-(n/0.35)^2) + pores + roughness + undulation,
    where d1, d2 are distances to the primary and secondary Voronoi edges, g(t) = exp(-t^2/2),
    m a slow depth modulation in [0.4, 1.6], and n unit-RMS oriented band-limited noise whose
    zero crossings are the fine wrinkles. Cost: a few FFTs and distance transforms, O(HW log HW);
    about 1-2 s for 2048 x 2048 on one core.

    References
    ----------
    Graham et al., "Measurement-Based Synthesis of Facial Microgeometry", EG 2013 (sec. 3, the
    furrow and pore structure seen in measured patches).

    Examples
    --------
    >>> h = generate_skin((64, 64), region="nose", seed=1)
    >>> h.shape, h.dtype
    ((64, 64), dtype('float32'))
    """
    h, w = _check_shape(shape)
    check_pitch(pixel_size_um)
    p = params if params is not None else REGION_PARAMS[canonical_region(region)]
    rng = seed if isinstance(seed, np.random.Generator) else np.random.default_rng(seed)
    px = float(pixel_size_um)

    # Polygonal furrow network, primary and secondary.
    d1 = _voronoi_edge_distance((h, w), p.cell_size_um / px, p.anisotropy, p.wrinkle_angle_deg, rng)
    d1 *= px
    mod = np.clip(1.0 + 0.35 * _lowfreq_noise((h, w), 1.5 * p.cell_size_um / px, rng), 0.4, 1.6)
    height = -p.furrow_depth_um * mod * np.exp(-0.5 * (d1 / p.furrow_width_um) ** 2)
    del d1
    d2 = _voronoi_edge_distance((h, w), p.secondary_cell_size_um / px, max(1.0, 0.8 * p.anisotropy),
                                p.wrinkle_angle_deg, rng) * px
    mod2 = np.clip(1.0 + 0.5 * _lowfreq_noise((h, w), p.secondary_cell_size_um / px, rng), 0.0, 2.0)
    height -= p.secondary_depth_um * mod2 * np.exp(-0.5 * (d2 / (0.7 * p.furrow_width_um)) ** 2)
    del d2, mod, mod2

    # Fine wrinkles: zero crossings of noise whose wave vectors lie across the wrinkle lines.
    if p.wrinkle_depth_um > 0:
        f0 = px / p.wrinkle_spacing_um  # cycles per pixel across the lines
        # Wave vector direction (fx, fy) in FFT axes (x right, y = rows down).
        t = math.radians(p.wrinkle_angle_deg + 90.0)
        kx, ky = math.cos(t), -math.sin(t)
        spread = math.radians(max(p.wrinkle_spread_deg, 1.0))

        def transfer(fy, fx):
            f = np.sqrt(fx * fx + fy * fy) + 1e-9
            cosang = np.abs(fx * kx + fy * ky) / f
            ang = np.arccos(np.clip(cosang, 0.0, 1.0))
            radial = np.exp(-0.5 * ((f - f0) / (0.35 * f0)) ** 2)
            return (radial * np.exp(-0.5 * (ang / spread) ** 2)).astype(np.float32)

        n = _spectral_noise((h, w), rng, transfer)
        amp = np.clip(1.0 + 0.5 * _lowfreq_noise((h, w), 3.0 * p.wrinkle_spacing_um / px, rng), 0.0, 2.0)
        height -= p.wrinkle_depth_um * amp * np.exp(-((n / 0.35) ** 2))
        del n, amp

    height += _pores((h, w), p, px, rng)

    if p.roughness_um > 0:
        rs = max(p.roughness_scale_um / px, 0.5)
        rough = rng.standard_normal((h, w)).astype(np.float32)
        rough = cv2.GaussianBlur(rough, (0, 0), sigmaX=rs, borderType=cv2.BORDER_REFLECT)
        rough *= p.roughness_um / max(float(rough.std()), 1e-12)
        height += rough
        del rough
    if p.undulation_um > 0:
        height += p.undulation_um * _lowfreq_noise((h, w), p.undulation_scale_um / px, rng)

    height = height.astype(np.float32, copy=False)
    height -= np.float32(height.mean())
    return height
