"""A procedural face mesostructure: the demo's bundled sample scan (SPEC sections 3, 6, 9).

A facial scan's mesostructure displacement (what a multi-view scan resolves: face-scale bumps,
creases, folds, large pores) with a region mask in the same texture space. The face is laid
out as a front-facing unwrap: forehead at the top, eyes at 40 % of the height, nose in the
middle, mouth at 75 %, chin at the bottom. The layout is in texture coordinates (it scales with
the image); widths of creases and pores are in micrometres (they scale with the pitch).

Region labels (SPEC section 3): 0 not synthesized (eyes, lips, outside the face), 1 forehead,
2 temples, 3 nose, 4 cheeks, 5 chin, 6 upper eyelids.
"""

from __future__ import annotations

import math

import cv2
import numpy as np

from services.checks import check_pitch

__all__ = ["generate_face_mesostructure"]

# Large pores visible at scan resolution: (pores per mm^2, diameter range um, depth range um).
_PORES = {1: (0.35, (150, 260), (12, 25)), 2: (0.12, (130, 200), (8, 15)),
          3: (1.2, (180, 320), (20, 45)), 4: (0.5, (160, 280), (15, 30)),
          5: (0.7, (160, 280), (15, 30)), 6: (0.1, (120, 180), (6, 10))}


def _ellipse(u, v, cu, cv, au, av, angle_deg=0.0):
    t = math.radians(angle_deg)
    du, dv = u - cu, v - cv
    a = (du * math.cos(t) + dv * math.sin(t)) / au
    b = (-du * math.sin(t) + dv * math.cos(t)) / av
    return a * a + b * b <= 1.0


def _uv(h: int, w: int) -> tuple[np.ndarray, np.ndarray]:
    """Texture coordinates of pixel centres: u as a row (1, W), v as a column (H, 1)."""
    u = ((np.arange(w, dtype=np.float32) + 0.5) / w)[None, :]
    v = ((np.arange(h, dtype=np.float32) + 0.5) / h)[:, None]
    return u, v


def _region_mask(h: int, w: int) -> np.ndarray:
    u, v = _uv(h, w)
    mask = np.zeros((h, w), np.uint8)
    face = _ellipse(u, v, 0.5, 0.5, 0.42, 0.48)
    # Painted from the lowest priority up.
    for cu in (0.30, 0.70):
        mask[_ellipse(u, v, cu, 0.57, 0.16, 0.15)] = 4  # cheeks
    mask[_ellipse(u, v, 0.5, 0.875, 0.15, 0.075)] = 5  # chin
    for cu in (0.135, 0.865):
        mask[_ellipse(u, v, cu, 0.33, 0.08, 0.12)] = 2  # temples
    mask[_ellipse(u, v, 0.5, 0.19, 0.31, 0.13) & (v < 0.31)] = 1  # forehead
    mask[_ellipse(u, v, 0.5, 0.53, 0.065, 0.17)] = 3  # nose
    for cu in (0.33, 0.67):
        mask[_ellipse(u, v, cu, 0.365, 0.09, 0.04)] = 6  # upper eyelids
        mask[_ellipse(u, v, cu, 0.405, 0.075, 0.028)] = 0  # the eye itself
    mask[_ellipse(u, v, 0.5, 0.755, 0.12, 0.04)] = 0  # lips
    mask[~face] = 0
    return mask


def _smooth_noise(shape, scale_px, rng):
    h, w = shape
    step = max(1.0, scale_px / 4.0)
    ch, cw = max(24, math.ceil(h / step) + 4), max(24, math.ceil(w / step) + 4)
    c = cv2.GaussianBlur(rng.standard_normal((ch, cw)).astype(np.float32), (0, 0), scale_px / step)
    c -= np.float32(c.mean())
    c /= max(float(c.std()), 1e-12)
    return cv2.resize(c, (round(cw * step), round(ch * step)), interpolation=cv2.INTER_CUBIC)[:h, :w]


def _grooves(shape, curves, sigma_px: float) -> np.ndarray:
    """Gaussian-profile grooves along polylines: each curve is (points (N, 2) in pixels (x,
    row), depth um); depth tapers to zero at both ends. Returns negative heights."""
    h, w = shape
    line = np.zeros((h, w), np.float32)
    for pts, depth in curves:
        pts = np.asarray(pts, np.float64)
        seg = np.diff(pts, axis=0)
        length = np.hypot(seg[:, 0], seg[:, 1])
        total = float(length.sum())
        if total <= 0:
            continue
        n = max(int(total / 0.25), 2)
        s = np.linspace(0.0, total, n)
        cum = np.concatenate([[0.0], np.cumsum(length)])
        x = np.interp(s, cum, pts[:, 0])
        y = np.interp(s, cum, pts[:, 1])
        weight = depth * np.clip(np.sin(np.pi * s / total), 0.0, 1.0) ** 0.6 * (total / n) * math.sqrt(2 * math.pi) * sigma_px
        x0, y0 = np.floor(x - 0.5), np.floor(y - 0.5)
        fx, fy = x - 0.5 - x0, y - 0.5 - y0
        for dx, dy, wt in ((0, 0, (1 - fx) * (1 - fy)), (1, 0, fx * (1 - fy)), (0, 1, (1 - fx) * fy), (1, 1, fx * fy)):
            xi, yi = (x0 + dx).astype(np.int64), (y0 + dy).astype(np.int64)
            ok = (xi >= 0) & (xi < w) & (yi >= 0) & (yi < h)
            np.add.at(line, (yi[ok], xi[ok]), (weight * wt)[ok].astype(np.float32))
    return -cv2.GaussianBlur(line, (0, 0), max(sigma_px, 0.6))


def _bump(u, v, cu, cv, su, sv, amp):
    # Separable: u is a row (1, W), v a column (H, 1); one full-size pass.
    return (amp * np.exp(-0.5 * ((v - cv) / sv) ** 2)) * np.exp(-0.5 * ((u - cu) / su) ** 2)


def generate_face_mesostructure(
    shape: int | tuple[int, int] = (1024, 1024),
    *,
    pixel_size_um: float = 60.0,
    seed: int | np.random.Generator | None = 0,
) -> tuple[np.ndarray, np.ndarray]:
    """A face-like mesostructure displacement map and its region mask.

    Parameters
    ----------
    shape : (height, width) of the texture in pixels (or one int), at least 64 x 64.
    pixel_size_um : the scan's texture pitch in micrometres (sets crease and pore widths).
    seed : int seed or ``numpy.random.Generator``.

    Returns
    -------
    displacement_um : (H, W) float32 micrometres, positive out of the skin, zero mean over the face.
    region_mask : (H, W) uint8 labels of SPEC section 3.

    Notes
    -----
    Sum of face-scale bumps (brow ridge, cheekbones, nose bridge, chin; ~ +-300 um), smooth
    noise (~40 um RMS), forehead horizontal creases (~120 um deep), glabella frown lines,
    crow's feet fanning from the outer eye corners, nasolabial folds (~350 um deep, mm wide)
    and large pores (150-320 um wide, 10-45 um deep, densest on the nose). Cost O(HW).

    Examples
    --------
    >>> d, m = generate_face_mesostructure((128, 128))
    >>> d.dtype, m.dtype, int(m.max())
    (dtype('float32'), dtype('uint8'), 6)
    """
    if isinstance(shape, (int, np.integer)):
        shape = (int(shape), int(shape))
    try:
        h, w = (int(s) for s in shape)
    except (TypeError, ValueError):
        raise ValueError(f"shape must be (height, width), got {shape!r}") from None
    if h < 64 or w < 64 or h * w > 16384 * 16384:
        raise ValueError(f"shape must be between 64 x 64 and 16384 x 16384 pixels, got {(h, w)}")
    check_pitch(pixel_size_um)
    rng = seed if isinstance(seed, np.random.Generator) else np.random.default_rng(seed)
    px = float(pixel_size_um)
    mask = _region_mask(h, w)
    u, v = _uv(h, w)

    # Face-scale shape left over after the base mesh: bumps and smooth noise.
    d = np.zeros((h, w), np.float32)
    d += _bump(u, v, 0.5, 0.305, 0.22, 0.025, 180.0)  # brow ridge
    for cu in (0.28, 0.72):
        d += _bump(u, v, cu, 0.49, 0.07, 0.05, 150.0)  # cheekbones
        d += _bump(u, v, cu + (0.06 if cu < 0.5 else -0.06), 0.70, 0.05, 0.05, -120.0)  # cheek hollows
    d += _bump(u, v, 0.5, 0.45, 0.02, 0.10, 120.0)  # nose bridge
    d += _bump(u, v, 0.5, 0.62, 0.04, 0.025, 150.0)  # nose tip
    d += _bump(u, v, 0.5, 0.89, 0.07, 0.04, 140.0)  # chin
    d += _bump(u, v, 0.5, 0.82, 0.08, 0.015, -90.0)  # mentolabial sulcus
    d += _bump(u, v, 0.5, 0.74, 0.08, 0.012, 160.0)  # upper lip
    d += _bump(u, v, 0.5, 0.772, 0.07, 0.012, 180.0)  # lower lip
    for cu in (0.33, 0.67):
        d += _bump(u, v, cu, 0.405, 0.05, 0.022, 220.0)  # eyeballs under the lids
        d += _bump(u, v, cu, 0.45, 0.06, 0.012, -80.0)  # lower lid crease
    d += 40.0 * _smooth_noise((h, w), 0.04 * min(h, w), rng)
    d += 12.0 * _smooth_noise((h, w), 0.008 * min(h, w), rng)

    def P(uv):  # texture (u, v) to pixel (x, row)
        uv = np.asarray(uv, np.float64)
        return np.stack([uv[:, 0] * w, uv[:, 1] * h], axis=1)

    # Forehead horizontal creases: gently arched, slightly wavy.
    curves = []
    t = np.linspace(0.0, 1.0, 60)
    for k, vv in enumerate((0.135, 0.175, 0.215, 0.255)):
        half = 0.17 + 0.02 * rng.uniform(-1, 1) - 0.01 * k
        uu = 0.5 + (t - 0.5) * 2 * half
        arch = 0.02 * ((uu - 0.5) / half) ** 2
        wave = 0.004 * np.sin(2 * np.pi * (uu * rng.uniform(2.0, 3.5) + rng.uniform()))
        curves.append((P(np.stack([uu, vv + arch + wave], 1)), 120.0 * rng.uniform(0.7, 1.2)))
    d += _grooves((h, w), curves, 250.0 / px)
    # Glabella frown lines.
    curves = [(P([[cu, 0.275], [cu + 0.004 * sgn, 0.335]]), 90.0) for cu, sgn in ((0.475, -1), (0.525, 1))]
    d += _grooves((h, w), curves, 180.0 / px)
    # Crow's feet: fans from the outer eye corners.
    curves = []
    for cu, sgn in ((0.245, -1.0), (0.755, 1.0)):
        for ang in np.linspace(-40.0, 35.0, 6) + rng.uniform(-4, 4, 6):
            a = math.radians(ang)
            r0, r1 = 0.015, 0.015 + rng.uniform(0.05, 0.085)
            rr = np.linspace(r0, r1, 20)
            bend = 0.15 * math.radians(ang) * (rr - r0) / (r1 - r0)
            pts = np.stack([cu + sgn * rr * np.cos(a + bend), 0.41 - rr * np.sin(a + bend) * (w / h)], 1)
            curves.append((P(pts), 70.0 * rng.uniform(0.7, 1.3)))
    d += _grooves((h, w), curves, 140.0 / px)
    # Nasolabial folds: from the nose wings to past the mouth corners, bowed outwards, with the
    # cheek bulging over the fold.
    curves, bulge = [], []
    t = np.linspace(0.0, 1.0, 40)
    for sgn in (-1.0, 1.0):
        uu = 0.5 + sgn * (0.085 + 0.05 * t + 0.025 * np.sin(np.pi * t))
        vv = 0.60 + 0.20 * t
        curves.append((P(np.stack([uu, vv], 1)), 350.0))
        bulge.append((P(np.stack([uu + sgn * 0.02, vv - 0.005], 1)), -160.0))
    d += _grooves((h, w), curves, 900.0 / px)
    d += _grooves((h, w), bulge, 1400.0 / px)
    # The line between the lips.
    t = np.linspace(0.0, 1.0, 40)
    mouth = np.stack([0.5 + 0.1 * (t - 0.5) * 2, 0.756 + 0.006 * np.cos(np.pi * (t - 0.5) * 2)], 1)
    d += _grooves((h, w), [(P(mouth), 250.0)], 400.0 / px)

    # Large pores, by region density.
    area_mm2 = (px * 1e-3) ** 2
    delta_sigma = {}
    for label, (dens, (dmin, dmax), (zmin, zmax)) in _PORES.items():
        ys, xs = np.nonzero(mask == label)
        if ys.size == 0:
            continue
        n = int(rng.poisson(dens * ys.size * area_mm2))
        if n == 0:
            continue
        pick = rng.integers(0, ys.size, n)
        x = xs[pick] + rng.uniform(0, 1, n)
        y = ys[pick] + rng.uniform(0, 1, n)
        q = rng.uniform(0, 1, n)
        diam = dmin + (dmax - dmin) * q
        depth = zmin + (zmax - zmin) * q
        sig = np.maximum(diam / 4.0 / px, 0.6)
        for b, s in enumerate(np.unique(np.round(sig, 1))):
            sel = np.round(sig, 1) == s
            img = delta_sigma.setdefault(float(s), np.zeros((h, w), np.float32))
            np.add.at(img, (np.minimum(y[sel].astype(np.int64), h - 1), np.minimum(x[sel].astype(np.int64), w - 1)),
                      (depth[sel] * 2 * np.pi * s * s).astype(np.float32))
    for s, img in delta_sigma.items():
        d -= cv2.GaussianBlur(img, (0, 0), s)

    d += 3.0 * _smooth_noise((h, w), 1.0, rng)  # scanner-level fine detail
    face = mask > 0
    d -= np.float32(d[face].mean() if face.any() else d.mean())
    return d.astype(np.float32), mask
