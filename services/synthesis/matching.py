"""Source maps and the correction pass, the NumPy reference of the OpenCL kernels.

The search is the parallel form of Lefebvre & Hoppe 2005: a random map at the coarsest level
(``init_coords``), ``S(q) = 2 S(q / 2) + q mod 2`` below it (``upsample_coords``); each pass
corrects the four 2x2 colour classes in turn (``SUBPASSES``), every pixel choosing between
BestCoherenceMatch candidates (Ashikhmin 2001; jump-flood distances at the coarsest level)
and BestApproximateMatch candidates (its match, k-coherence candidates of Tong et al. 2002,
PatchMatch random search of Barnes et al. 2009), and keeping the coherent winner when
``d_coh <= d_app (1 + 2^(l - L) kappa)`` (Hertzmann et al. 2001, section 3.2, ``passes``).
"""

from __future__ import annotations

import weakref

import cv2
import numpy as np

from services.synthesis.exemplar import ExemplarLevel, ExemplarPyramid
from services.synthesis.params import SUBPASSES
from services.synthesis.passes import PassConfig, pass_config
from services.synthesis.rng import hash_u32, pass_key
from services.synthesis.target import TargetLevel

__all__ = [
    "OFFS5",
    "OFFS8",
    "NumpySolver",
    "clamp_valid",
    "correct_subpass_numpy",
    "histogram_bins",
    "histogram_penalty",
    "init_coords",
    "level_penalty",
    "occurrence_penalty",
    "target_features",
    "upsample_coords",
    "usage_counts",
]

OFFS8 = ((-1, -1), (-1, 0), (-1, 1), (0, -1), (0, 1), (1, -1), (1, 0), (1, 1))
OFFS5 = ((0, 0), (-1, 0), (0, -1), (0, 1), (1, 0))


# --------------------------------------------------------------------------------------------
# Source maps


def clamp_valid(s: np.ndarray, lev: ExemplarLevel) -> np.ndarray:
    """Source coordinates (..., 2) clamped to the level's valid area (r from every edge)."""
    he, we = lev.shape
    r = lev.r
    out = np.empty_like(s)
    out[..., 0] = np.clip(s[..., 0], r, he - 1 - r)
    out[..., 1] = np.clip(s[..., 1], r, we - 1 - r)
    return out


def init_coords(
    lev: ExemplarLevel, origin: tuple[int, int], shape: tuple[int, int], *, seed: int, level: int
) -> np.ndarray:
    """Random source map of the coarsest level (counter-based: tile-independent)."""
    gy, gx = np.meshgrid(
        np.arange(shape[0]) + origin[0], np.arange(shape[1]) + origin[1], indexing="ij"
    )
    key = pass_key(seed, level, 0xFFFF, 0, 1)
    he, we = lev.shape
    r = lev.r
    s = np.empty(shape + (2,), np.int32)
    s[..., 0] = r + (hash_u32(key, gy, gx, 0) % np.uint32(he - 2 * r)).astype(np.int32)
    s[..., 1] = r + (hash_u32(key, gy, gx, 1) % np.uint32(we - 2 * r)).astype(np.int32)
    return s


def upsample_coords(
    coarse: np.ndarray,
    coarse_origin: tuple[int, int],
    origin: tuple[int, int],
    shape: tuple[int, int],
    lev: ExemplarLevel,
) -> np.ndarray:
    """S_l(q) = 2 S_{l-1}(q // 2) + q mod 2, clamped to the valid exemplar area of level l."""
    gy = np.arange(shape[0]) + origin[0]
    gx = np.arange(shape[1]) + origin[1]
    py, px = gy // 2 - coarse_origin[0], gx // 2 - coarse_origin[1]
    if py.min() < 0 or px.min() < 0 or py.max() >= coarse.shape[0] or px.max() >= coarse.shape[1]:
        raise ValueError("coarser source map does not cover the parents of this domain")
    s = 2 * coarse[py[:, None], px[None, :]]
    s[..., 0] += (gy % 2)[:, None]
    s[..., 1] += (gx % 2)[None, :]
    return clamp_valid(s.astype(np.int32), lev)


# --------------------------------------------------------------------------------------------
# The occurrence penalty


def usage_counts(s: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    """How many output pixels of the map ``s`` (h, w, 2) use each exemplar pixel, (He, We)."""
    he, we = shape
    idx = s[..., 0].astype(np.int64).ravel() * we + s[..., 1].ravel()
    return np.bincount(idx, minlength=he * we).reshape(he, we).astype(np.float32)


def occurrence_penalty(
    counts: np.ndarray, lev: ExemplarLevel, n_out: int, weight: float
) -> np.ndarray:
    """The occurrence penalty of a level's exemplar pixels, (He, We) float32.

    ``pen(p) = weight * max(0, u(p) / u_mean - 1)``: ``u`` the usage counts averaged over the
    n x n window around p (a candidate is penalized when the patch it would copy is already
    used more than a uniform use of the exemplar's valid area, ``u_mean = n_out / valid``).
    Added to the distance of every candidate, it keeps parallel L2 matching from piling onto
    the exemplar's flattest windows, so the output keeps the exemplar's histogram: the
    occurrence-weighted matching of Kaspar et al. 2015 (section 4.2), the soft form of
    Jamriska et al. 2015's uniformity constraint.
    """
    he, we = lev.shape
    r = lev.r
    valid = max(1, (he - 2 * r) * (we - 2 * r))
    mean = max(float(n_out) / valid, 1e-12)
    u = cv2.blur(
        np.ascontiguousarray(counts, np.float32), (lev.n, lev.n), borderType=cv2.BORDER_CONSTANT
    )
    return (np.float32(weight) * np.maximum(u / np.float32(mean) - 1.0, 0.0)).astype(np.float32)


def upsample_counts(counts: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    """Usage at a level from the coarser level's: ``S_l = 2 S_{l-1} + d`` gives each child
    ``2P + d`` its parent's count (clipped to the level's exemplar, as ``upsample_coords``)."""
    up = np.repeat(np.repeat(counts, 2, axis=0), 2, axis=1)
    out = np.zeros(shape, np.float32)
    h, w = min(shape[0], up.shape[0]), min(shape[1], up.shape[1])
    out[:h, :w] = up[:h, :w]
    return out


# --------------------------------------------------------------------------------------------
# The histogram term


HIST_BINS = 32
# The histogram term's variable: the local energy of a level's own finest octave,
# ``G_s (A' - G_s A')^2`` (Gaussians of sigma HIST_SIGMA_PX level pixels).
HIST_SIGMA_PX = 1.0

_bins_cache: dict[tuple[int, int], np.ndarray] = {}


def histogram_bins(lev: ExemplarLevel, bins: int = HIST_BINS) -> np.ndarray:
    """Each exemplar pixel's bin (He, We) int32 for the histogram term.

    The variable is the local energy of the level's finest octave, ``e = G (A' - G A')^2``
    (what a level adds to the coarser one: the detail parallel L2 matching washes out when it
    prefers flat windows); ``bins`` equal-count bins of ``e`` over the valid area, so the
    exemplar's own histogram is flat (``1 / bins`` a bin). Cached per level.
    """
    key = (id(lev.ex), int(bins))
    got = _bins_cache.get(key)
    if got is not None:
        return got
    x = np.ascontiguousarray(lev.ex, np.float32)
    s = HIST_SIGMA_PX
    d = x - cv2.GaussianBlur(x, (0, 0), s, borderType=cv2.BORDER_REFLECT)
    e = cv2.GaussianBlur(d * d, (0, 0), s, borderType=cv2.BORDER_REFLECT)
    r = lev.r
    v = e[r : lev.shape[0] - r, r : lev.shape[1] - r]
    edges = np.quantile(v, np.arange(1, bins) / bins).astype(np.float32)
    out = np.searchsorted(edges, e, side="right").astype(np.int32)
    _bins_cache[key] = out
    weakref.finalize(lev.ex, _bins_cache.pop, key, None)
    return out


def histogram_penalty(
    counts: np.ndarray, lev: ExemplarLevel, weight: float, bins: int = HIST_BINS
) -> np.ndarray:
    """The histogram term of a level's exemplar pixels, (He, We) float32.

    ``pen(p) = weight * max(0, h_out(b(p)) / h_A'(b(p)) - 1)``: ``h_out`` the histogram of
    the pixels the source map places (``counts``: how often each exemplar pixel is used),
    ``h_A'`` the exemplar's own over its valid area, ``b(p)`` the bin of p's local detail
    energy (``histogram_bins``). A candidate whose bin is already over-represented in the
    output pays for it, so matching fills the histogram's deficit (the textured windows:
    parallel L2 matching prefers the exemplar's flat ones) instead of a gain scaling the band
    afterwards: the histogram-preserving search of Kaspar et al. 2015 (section 4.3), per level
    inside the matching energy, in the form of the occurrence penalty.
    """
    b = histogram_bins(lev, bins)
    r = lev.r
    h_ex = np.bincount(
        b[r : lev.shape[0] - r, r : lev.shape[1] - r].ravel(), minlength=bins
    ).astype(np.float64)
    h_out = np.bincount(b.ravel(), weights=np.asarray(counts, np.float64).ravel(), minlength=bins)
    tot = h_out.sum()
    if tot <= 0:
        return np.zeros(lev.shape, np.float32)
    ratio = (h_out / tot) / np.maximum(h_ex / h_ex.sum(), 1e-12)
    per_bin = (weight * np.maximum(ratio - 1.0, 0.0)).astype(np.float32)
    return per_bin[b]


def level_penalty(
    counts: np.ndarray, lev: ExemplarLevel, n_out: int, *, occurrence: float, histogram: float
) -> np.ndarray | None:
    """The matching energy's usage terms for one level: the occurrence penalty plus the
    histogram term (None when both weights are 0)."""
    pen = None
    if occurrence > 0:
        pen = occurrence_penalty(counts, lev, n_out, occurrence)
    if histogram > 0:
        h = histogram_penalty(counts, lev, histogram)
        pen = h if pen is None else pen + h
    return pen


# --------------------------------------------------------------------------------------------
# The correction pass (NumPy reference)


class NumpySolver:
    """One level of synthesis on the CPU with NumPy: the reference for the OpenCL kernels.

    Parameters
    ----------
    pyr : the prepared exemplar.
    level : level index (0 = coarsest).
    target : the scan's features over the domain.
    coords : (h, w, 2) int32 initial source map (rows, cols at this level).
    """

    chunk = 32768

    def __init__(
        self, pyr: ExemplarPyramid, level: int, target: TargetLevel, coords: np.ndarray
    ) -> None:
        self.pyr, self.level, self.target = pyr, level, target
        self.lev = pyr.levels[level]
        self.s = np.ascontiguousarray(coords, dtype=np.int32)
        if self.s.shape != target.shape + (2,):
            raise ValueError(f"coords {self.s.shape} do not match the domain {target.shape}")
        self.pen = None
        self.tgain = 1.0

    def set_target_gain(self, g: float) -> None:
        """The factor of the B' window's features (``SynthesisParams.target_match``)."""
        self.tgain = float(g)

    def set_penalty(self, pen: np.ndarray | None) -> None:
        """The occurrence penalty per exemplar pixel of this level (None: off)."""
        self.pen = None if pen is None else np.ascontiguousarray(pen, np.float32)

    def run_pass(self, pass_: int) -> None:
        cfg = pass_config(self.pyr, self.level, pass_, self.target.shape)
        for sub, (cy, cx) in enumerate(SUBPASSES):
            self.s = correct_subpass_numpy(
                self.s,
                self.lev,
                self.target,
                cfg,
                sub,
                cy,
                cx,
                chunk=self.chunk,
                pen=self.pen,
                tgain=self.tgain,
            )

    def coords(self) -> np.ndarray:
        return self.s


def _class_pixels(shape, origin, cy, cx):
    y0 = (cy - origin[0]) % 2
    x0 = (cx - origin[1]) % 2
    ys = np.arange(y0, shape[0], 2)
    xs = np.arange(x0, shape[1], 2)
    qy, qx = np.meshgrid(ys, xs, indexing="ij")
    return qy.ravel(), qx.ravel()


def target_features(
    s: np.ndarray, lev: ExemplarLevel, qy: np.ndarray, qx: np.ndarray
) -> np.ndarray:
    """F_B'(q) (N, dp): the current B' window around each q projected on the A' basis."""
    h, w = s.shape[:2]
    n, r = lev.n, lev.r
    filt = lev.basis_p.filters.reshape(n * n, -1)
    vals = np.empty((qy.size, n * n), np.float32)
    i = 0
    for dy in range(-r, r + 1):
        yy = np.clip(qy + dy, 0, h - 1)
        for dx in range(-r, r + 1):
            xx = np.clip(qx + dx, 0, w - 1)
            sv = s[yy, xx]
            vals[:, i] = lev.ex[sv[:, 0], sv[:, 1]]
            i += 1
    if lev.basis_p.dims == n * n and np.count_nonzero(filt - np.diag(np.diag(filt))) == 0:
        return vals * np.diag(filt)[None, :]
    return vals @ filt


def _candidates(s, lev, cfg: PassConfig, qy, qx, gy, gx, key):
    """Candidate coordinates (N, C, 2) and the number of coherent ones (first columns)."""
    h, w = s.shape[:2]
    cands = []
    jumps = [1] if cfg.jump <= 1 else [1, cfg.jump]
    for j in jumps:
        for dy, dx in OFFS8:
            sv = s[np.clip(qy + j * dy, 0, h - 1), np.clip(qx + j * dx, 0, w - 1)]
            cands.append(sv - np.array([j * dy, j * dx], np.int32))
    n_coh = len(cands)
    cur = s[qy, qx]
    cands.append(cur)
    for dy, dx in OFFS5:
        sv = s[np.clip(qy + dy, 0, h - 1), np.clip(qx + dx, 0, w - 1)]
        ks = lev.kset[sv[:, 0], sv[:, 1]]  # (N, k, 2)
        for j in range(cfg.k):
            cands.append(ks[:, j] - np.array([dy, dx], np.int32))
    for i in range(cfg.rs_samples):
        rad = max(1, cfg.rs_radius >> i)
        hv = hash_u32(key, gy, gx, i)
        m = np.uint32(2 * rad + 1)
        oy = ((hv & np.uint32(0xFFFF)) % m).astype(np.int32) - rad
        ox = ((hv >> np.uint32(16)) % m).astype(np.int32) - rad
        cands.append(cur + np.stack([oy, ox], 1))
    c = np.stack(cands, axis=1)
    return clamp_valid(c, lev), n_coh


def correct_subpass_numpy(
    s: np.ndarray,
    lev: ExemplarLevel,
    target: TargetLevel,
    cfg: PassConfig,
    sub: int,
    cy: int,
    cx: int,
    *,
    chunk: int = 32768,
    pen: np.ndarray | None = None,
    tgain: float = 1.0,
) -> np.ndarray:
    """One sub-pass: pixels of colour (cy, cx) (global parity) pick their best candidate.

    ``pen`` (He, We): the occurrence penalty added to each candidate's distance. ``tgain``:
    the factor of the B' window's features (the variance-matched target).

    Reads ``s`` and returns a new map (pixels of other colours unchanged), so the result does
    not depend on the order pixels are visited in.
    """
    out = s.copy()
    qy_all, qx_all = _class_pixels(s.shape[:2], target.origin, cy, cx)
    key = pass_key(cfg.seed, cfg.level, cfg.pass_, sub)
    fex = lev.fex
    for a in range(0, qy_all.size, chunk):
        qy, qx = qy_all[a : a + chunk], qx_all[a : a + chunk]
        gy, gx = qy + target.origin[0], qx + target.origin[1]
        fq = target_features(s, lev, qy, qx)
        if tgain != 1.0:
            fq = fq * np.float32(tgain)
        if lev.da:
            fq = np.concatenate([fq, target.fb[qy, qx]], axis=1)
        cand, n_coh = _candidates(s, lev, cfg, qy, qx, gy, gx, key)
        f = fex[cand[..., 0], cand[..., 1]].astype(np.float32)  # (N, C, D)
        d = f - fq[:, None, :]
        dist = np.einsum("ncd,ncd->nc", d, d)
        if pen is not None:
            dist = dist + pen[cand[..., 0], cand[..., 1]]
        ic = np.argmin(dist[:, :n_coh], axis=1)
        ia = n_coh + np.argmin(dist[:, n_coh:], axis=1)
        rows = np.arange(qy.size)
        dc, da = dist[rows, ic], dist[rows, ia]
        use_coh = dc <= da * np.float32(cfg.coh_factor)
        pick = np.where(use_coh, ic, ia)
        out[qy, qx] = cand[rows, pick]
    return out
