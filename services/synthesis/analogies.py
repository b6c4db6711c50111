"""Constrained Image Analogies for skin microstructure: the NumPy reference (SPEC section 6).

The analogy is A : A' :: B : B' (Hertzmann et al. 2001) set up as in Graham et al. 2013:

- A' is the exemplar's microstructure displacement, high-passed at the cut-off ``cutoff_um``;
- A is A' blurred to the scan's resolution (resampled to the scan's pitch and back, through
  the very filters that bring the scan to each level, so A and B share their spectra);
- B is the scan's mesostructure, high-passed at the same cut-off, so its mid frequencies
  guide which exemplar pixels are placed where; before its features are taken the band is
  remapped to A's radial spectrum and histogram (``GuideMap``; Hertzmann et al.'s luminance
  remapping matches mean and variance only), since a real scan's band (8-bit quantization,
  on the Lee Perry-Smith map) is not A's kind of signal;
- B' = lowpass(B) + the synthesized band: the scan's low frequencies are kept as they are.

Synthesis is multiresolution, coarse to fine, each level at its own pitch (``pyramid``), with
windows growing from 5x5 to 13x13 and neighbourhoods reduced by PCA to ``n`` dimensions for an
``n x n`` window (``pca``). The energy at an output pixel q matched to exemplar pixel p is

    d(p, q) = alpha |N_A'(p) - N_B'(q)|^2 / v_A'  +  (1 - alpha) |N_A(p) - N_B(q)|^2 / v_A

(Gaussian-weighted windows, each term relative to the exemplar's own window variance v). The
output is a *source map* S (exemplar coordinates per output pixel) and B'(q) = A'(S(q)).

The search is the parallel form of Lefebvre & Hoppe 2005: the coarsest level starts from a
random map, finer levels from the coarser map upsampled (S(q) = 2 S(q / 2) + q mod 2); each
correction pass updates the pixels of one 2x2 colour class at a time (four sub-passes), every
pixel choosing among

- BestCoherenceMatch candidates (Ashikhmin 2001): S(q + d) - d for the 8 neighbours d, and at
  the coarsest level also at jump-flood distances that halve from pass to pass;
- BestApproximateMatch candidates: its current match, k-coherence candidates (Tong et al.
  2002) K_j(S(q + d)) - d of itself and its 4 neighbours, and PatchMatch random-search
  samples around its current match (Barnes et al. 2009);

and keeping the coherent winner when ``d_coh <= d_app (1 + 2^(l - L) kappa)`` (Hertzmann's
rule, l = 1..L from the coarsest level). Random numbers come from a counter-based hash of
(seed, level, pass, sub-pass, global pixel, sample), so results do not depend on thread count,
tiling or the backend; the OpenCL kernels (``cl``) run exactly this algorithm.

References
----------
Hertzmann, Jacobs, Oliver, Curless, Salesin 2001, "Image Analogies", SIGGRAPH, sections 3.1-3.2
(BestApproximateMatch, BestCoherenceMatch, the kappa rule). Graham et al. 2013, "Measurement-
Based Synthesis of Facial Microgeometry", Eurographics, section 5 (high-passed A, A', B;
alpha). Ashikhmin 2001, "Synthesizing natural textures". Lefebvre & Hoppe 2005, "Parallel
controllable texture synthesis". Barnes et al. 2009, "PatchMatch".
"""

from __future__ import annotations

import dataclasses
import functools
import json
import math
import os
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from services.synthesis import pca as _pca
from services.synthesis.pyramid import (
    LevelPlan,
    gaussian_lowpass,
    plan_levels,
    resample,
    sigma_for_cutoff,
    single_blas,
    source_span,
)

__all__ = [
    "ExemplarLevel",
    "ExemplarPyramid",
    "GuideMap",
    "NumpySolver",
    "SynthesisParams",
    "TargetLevel",
    "hash_u32",
    "init_coords",
    "level_domains",
    "load_pyramid",
    "pass_key",
    "prepare_exemplar",
    "save_pyramid",
    "solve_levels",
    "synthesize",
    "target_level",
    "upsample_coords",
]

OFFS8 = ((-1, -1), (-1, 0), (-1, 1), (0, -1), (0, 1), (1, -1), (1, 0), (1, 1))
OFFS5 = ((0, 0), (-1, 0), (0, -1), (0, 1), (1, 0))
SUBPASSES = ((0, 0), (1, 1), (0, 1), (1, 0))
_M32 = 0xFFFFFFFF
GUIDE_REMAPS = ("spectrum", "std")
# The guide's spectral remapping: a linear filter c0 + c1 G(0.6) + c2 G(1.2) (Gaussians of
# sigma in scan pixels) fitted to sqrt(S_A / S_B) over GUIDE_BINS log-spaced bins from 0.8 /
# cutoff to the scan's Nyquist frequency; then a histogram match on GUIDE_QUANTILES quantiles.
GUIDE_SIGMAS_PX = (0.6, 1.2)
GUIDE_BINS = 9
GUIDE_QUANTILES = 1001
GUIDE_MARGIN_PX = math.ceil(4.0 * max(GUIDE_SIGMAS_PX)) + 1
BAND_MATCHES = ("subbands", "std")
# Octave sub-bands of the output band (Gaussians of these sigmas in output pixels: 50 %
# transmission at periods of 4, 8 and 16 pixels) for the per-sub-band variance matching.
BAND_SIGMAS_PX = (0.75, 1.5, 3.0)
BAND_MARGIN_PX = math.ceil(4.0 * max(BAND_SIGMAS_PX)) + 1


@dataclass(frozen=True)
class SynthesisParams:
    """Parameters of microstructure synthesis (SPEC section 6).

    alpha : weight of the A'/B' neighbourhood term; 1 - alpha weighs the A/B (mesostructure)
        term. 1.0 ignores the mesostructure constraint.
    kappa : coherence (Hertzmann's kappa).
    scale : output pitch = scan pitch / scale (4: a 4K scan gives a 16K map).
    cutoff_um : high-pass cut-off (ISO Gaussian, 50 % at this wavelength); default the larger
        of 4 scan pixels and 480 um.
    levels : pyramid levels; default from the cut-off (``pyramid.plan_levels``).
    window_coarsest, window_finest : window sides (5 and 13 in the paper).
    pca : reduce neighbourhoods by PCA (False: full windows, for comparison).
    pca_dims : dimensions kept; default n for an n x n window.
    passes : correction passes at the (coarsest, middle, finest) levels; the coarsest level
        starts from random coordinates and is cheap, so it gets many.
    k : k-coherence candidates per neighbour.
    random_samples : PatchMatch random-search samples per pixel below the coarsest level.
    seed : the random stream.
    guide_remap : how the scan's band is brought to the exemplar's statistics before its
        features are taken: ``"spectrum"`` (default) matches its radial spectrum and its
        histogram to A's (``GuideMap``); ``"std"`` only its standard deviation (Hertzmann et
        al.'s luminance remapping, ``ExemplarPyramid.guide_gain``).
    band_match : the variance matching of the output band: ``"subbands"`` (default) scales
        each octave sub-band (``BAND_SIGMAS_PX``) to the exemplar band's standard deviation in
        that sub-band (``subband_gains``), so the correction of parallel L2 synthesis' wash-out
        depends on frequency; ``"std"`` one gain for the whole band (``band_gain``).
    """

    alpha: float = 0.5
    kappa: float = 1.0
    scale: float = 4.0
    cutoff_um: float | None = None
    levels: int | None = None
    window_coarsest: int = 5
    window_finest: int = 13
    pca: bool = True
    pca_dims: int | None = None
    passes: tuple[int, int, int] = (16, 2, 1)
    k: int = 2
    random_samples: int = 3
    seed: int = 0
    kcoh_max_points: int = 8000
    guide_remap: str = "spectrum"
    band_match: str = "subbands"

    def __post_init__(self) -> None:
        if self.band_match not in BAND_MATCHES:
            raise ValueError(
                f"band_match must be one of {', '.join(BAND_MATCHES)}, got {self.band_match!r}"
            )
        if self.guide_remap not in GUIDE_REMAPS:
            raise ValueError(
                f"guide_remap must be one of {', '.join(GUIDE_REMAPS)}, got {self.guide_remap!r}"
            )
        if not 0.0 <= self.alpha <= 1.0:
            raise ValueError(f"alpha must be in [0, 1], got {self.alpha}")
        if not self.kappa >= 0:
            raise ValueError(f"kappa must be >= 0, got {self.kappa}")
        if not self.scale >= 1:
            raise ValueError(f"scale must be >= 1, got {self.scale}")
        if self.cutoff_um is not None and not self.cutoff_um > 0:
            raise ValueError(f"cutoff_um must be positive, got {self.cutoff_um}")
        if self.k < 0 or self.random_samples < 0 or min(self.passes) < 1:
            raise ValueError("k and random_samples must be >= 0 and passes >= 1")

    def cutoff_for(self, b_pitch_um: float) -> float:
        if self.cutoff_um is not None:
            return self.cutoff_um
        # At least 4 scan pixels (finer, a scan holds little but noise: 8-bit quantization is
        # most of the Lee Perry-Smith band above 4 texels) and at least 480 um (the scale of
        # skin furrow cells and pores, which the exemplar must supply).
        return max(4.0 * b_pitch_um, 480.0)

    def plan(self, b_pitch_um: float) -> LevelPlan:
        return plan_levels(
            b_pitch_um / self.scale,
            cutoff_um=self.cutoff_for(b_pitch_um),
            levels=self.levels,
            window_coarsest=self.window_coarsest,
            window_finest=self.window_finest,
            pca_dims=self.pca_dims,
            passes=tuple(self.passes),
        )


# --------------------------------------------------------------------------------------------
# Counter-based random numbers (identical in NumPy and in the kernels)


def _mix_int(x: int) -> int:
    x &= _M32
    x ^= x >> 16
    x = (x * 0x7FEB352D) & _M32
    x ^= x >> 15
    x = (x * 0x846CA68B) & _M32
    x ^= x >> 16
    return x


def pass_key(seed: int, level: int, pass_: int, sub: int, kind: int = 0) -> int:
    """The 32-bit key of one (seed, level, pass, sub-pass, kind) step."""
    h = _mix_int((seed & _M32) ^ 0x9E3779B9)
    return _mix_int(
        h ^ ((level & 0xFF) << 24 | (pass_ & 0xFFFF) << 8 | (sub & 0xF) << 4 | (kind & 0xF))
    )


def _mix(x: np.ndarray) -> np.ndarray:
    x = x ^ (x >> np.uint32(16))
    x = x * np.uint32(0x7FEB352D)
    x = x ^ (x >> np.uint32(15))
    x = x * np.uint32(0x846CA68B)
    return x ^ (x >> np.uint32(16))


def hash_u32(key: int, gy: np.ndarray, gx: np.ndarray, sample: int = 0) -> np.ndarray:
    """Hash of (key, global row, global column, sample) as uint32 (lowbias32 rounds)."""
    gy = np.asarray(gy).astype(np.uint32)
    gx = np.asarray(gx).astype(np.uint32)
    h = _mix(np.full(gy.shape, key, np.uint32) ^ gy)
    h = _mix(h ^ gx)
    return _mix(h + np.uint32(((sample + 1) * 0x9E3779B9) & _M32))


# --------------------------------------------------------------------------------------------
# Exemplar and target levels


def guide_edges(b_pitch_um: float, cutoff_um: float) -> np.ndarray:
    """Frequency bins (cycles/um) of the guide's spectral remapping: the scan's band."""
    return np.geomspace(0.8 / cutoff_um, 0.5 / b_pitch_um, GUIDE_BINS + 1)


@dataclass(eq=False)
class GuideMap:
    """How the scan's band becomes the guide B of the A/B term (the same for every tile).

    ``apply(band) = Q(c0 band + c1 G_0.6 band + c2 G_1.2 band)``: a short linear filter
    (Gaussians of ``GUIDE_SIGMAS_PX`` scan pixels) that gives the band A's radial spectrum,
    then ``Q``, the monotone map of the filtered band's quantiles over the region onto A's
    (histogram matching). It generalizes Hertzmann et al.'s luminance remapping (mean and
    standard deviation, section 3.4) to the spectrum and the histogram: on a real scan the
    band the guide comes from (4 to 2 scan pixels) has a different spectrum and a lighter-
    tailed histogram than A (the Lee Perry-Smith band is mostly 8-bit quantization terraces),
    and matching A's windows to such a guide selects against the exemplar's distinctive
    features (the nose's deep pores, the temples' cell scale) so the output loses them.
    """

    coef: tuple[float, ...]  # fitted over the band only; below 0.8 / cut-off it is not held
    qb: np.ndarray  # (GUIDE_QUANTILES,) quantiles of the filtered band over the region
    qa: np.ndarray  # (GUIDE_QUANTILES,) quantiles of A

    def filtered(self, band: np.ndarray) -> np.ndarray:
        b = np.asarray(band, dtype=np.float32)
        out = np.float32(self.coef[0]) * b
        for c, sg in zip(self.coef[1:], GUIDE_SIGMAS_PX, strict=True):
            if c != 0.0:
                out += np.float32(c) * gaussian_lowpass(b, sg)
        return out

    def apply(self, band: np.ndarray) -> np.ndarray:
        return np.interp(self.filtered(band), self.qb, self.qa).astype(np.float32)

    @property
    def gain(self) -> float:
        """An equivalent scalar gain for reports: A's spread over the filtered band's, between
        the 16th and 84th percentiles (one standard deviation either side for a Gaussian)."""
        n = len(self.qb) - 1
        i0, i1 = round(0.1587 * n), round(0.8413 * n)
        sb = float(self.qb[i1] - self.qb[i0])
        return float(self.qa[i1] - self.qa[i0]) / sb if sb > 0 else 1.0

    def arrays(self, prefix: str = "guide_") -> dict[str, np.ndarray]:
        return {
            f"{prefix}coef": np.asarray(self.coef, np.float64),
            f"{prefix}qb": np.asarray(self.qb, np.float64),
            f"{prefix}qa": np.asarray(self.qa, np.float64),
        }

    @classmethod
    def from_arrays(cls, z, prefix: str = "guide_") -> GuideMap | None:
        if f"{prefix}coef" not in z:
            return None
        return cls(
            tuple(float(v) for v in z[f"{prefix}coef"]),
            np.asarray(z[f"{prefix}qb"], np.float64),
            np.asarray(z[f"{prefix}qa"], np.float64),
        )


def _increasing(q: np.ndarray) -> np.ndarray:
    """Quantiles made strictly increasing (``np.interp`` needs it; ties come from flat maps)."""
    q = np.maximum.accumulate(np.asarray(q, np.float64))
    span = max(float(q[-1] - q[0]), 1e-6)
    return q + np.arange(q.size) * (span * 1e-9)


def fit_guide_filter(s_b: np.ndarray, s_a: np.ndarray, f: np.ndarray, b_pitch_um: float):
    """Coefficients of ``c0 + c1 G_0.6(f) + c2 G_1.2(f)`` closest (least squares over the bins)
    to ``sqrt(S_A / S_B)``; ``(1, 0, 0)`` where too few bins hold power or the fit is not
    positive over the band."""
    ok = np.isfinite(s_b) & np.isfinite(s_a) & (s_b > 0) & (s_a > 0)
    if ok.sum() < 4:
        return (1.0, 0.0, 0.0)
    h = np.sqrt(s_a[ok] / s_b[ok])
    h = h / h.mean()
    fp = f[ok] * b_pitch_um
    g = np.stack(
        [np.ones_like(fp)] + [np.exp(-2.0 * np.pi**2 * sg**2 * fp**2) for sg in GUIDE_SIGMAS_PX],
        axis=1,
    )
    coef, *_ = np.linalg.lstsq(g, h, rcond=None)
    dense = np.linspace(fp.min(), 0.5, 64)
    gd = np.stack(
        [np.ones_like(dense)]
        + [np.exp(-2.0 * np.pi**2 * sg**2 * dense**2) for sg in GUIDE_SIGMAS_PX],
        axis=1,
    )
    if not np.all(np.isfinite(coef)) or np.min(gd @ coef) <= 0.1 * h.min():
        return (1.0, 0.0, 0.0)
    return tuple(float(c) for c in coef)


@dataclass(eq=False)
class ExemplarLevel:
    """One level of an exemplar: its band, features and k-coherence sets."""

    pitch_um: float
    n: int
    ex: np.ndarray  # (He, We) float32, A' at this pitch
    exa: np.ndarray  # (He, We) float32, A (A' blurred to the scan's resolution)
    basis_p: _pca.Basis  # A'/B' term
    basis_a: _pca.Basis | None  # A/B term (None when alpha == 1)
    fex: np.ndarray  # (He, We, D) float16 features [A' term, A term]
    kset: np.ndarray  # (He, We, k, 2) int32

    @property
    def r(self) -> int:
        return self.n // 2

    @property
    def shape(self) -> tuple[int, int]:
        return self.ex.shape

    @property
    def dp(self) -> int:
        return self.basis_p.dims

    @property
    def da(self) -> int:
        return 0 if self.basis_a is None else self.basis_a.dims


@dataclass
class ExemplarPyramid:
    """An exemplar prepared for one scan pitch and one set of parameters."""

    pitch_um: float  # the exemplar's own pitch
    shape: tuple[int, int]  # its own shape
    b_pitch_um: float
    cutoff_um: float
    plan: LevelPlan
    params: SynthesisParams
    levels: list[ExemplarLevel]
    hp_std: float  # std of A' (high-passed) at the output pitch
    a_std: float = 1.0  # std of A at the scan's pitch (the guide's reference amplitude)
    albedo: np.ndarray | None = None  # specular albedo at the output pitch (He, We) or (He, We, C)
    band_full: np.ndarray | None = field(default=None, repr=False)  # A' at the output pitch
    a_quantiles: np.ndarray | None = field(default=None, repr=False)  # A's, GUIDE_QUANTILES
    a_psd: np.ndarray | None = field(default=None, repr=False)  # A's radial PSD, guide_edges

    def guide_map(self, meso_b: np.ndarray, mask: np.ndarray | None = None) -> GuideMap:
        """The guide remapping of ``SynthesisParams.guide_remap = "spectrum"`` for the scan
        (or a crop) ``meso_b`` over ``mask`` (its pixels of the region): the filter fitted on
        the largest square inside the region, the quantiles over all of it."""
        from services import metrics

        band = scan_band(meso_b, self.b_pitch_um, self.cutoff_um)
        sel = np.asarray(mask, bool) if mask is not None and np.any(mask) else None
        coef = (1.0, 0.0, 0.0)
        if self.a_psd is not None:
            try:
                r, c, hh, ww = metrics.inscribed_window(
                    sel if sel is not None else np.ones(band.shape, bool)
                )
            except ValueError:
                hh = 0
            if hh >= 24:
                edges = guide_edges(self.b_pitch_um, self.cutoff_um)
                f, s_b = metrics.radial_power_spectrum(
                    band[r : r + hh, c : c + ww], pixel_size_um=self.b_pitch_um, bin_edges=edges
                )
                coef = fit_guide_filter(s_b, np.asarray(self.a_psd), f, self.b_pitch_um)
        g = GuideMap(coef, np.zeros(2), np.zeros(2))
        fb = g.filtered(band)
        vals = fb[sel] if sel is not None else fb.ravel()
        qs = np.linspace(0.0, 1.0, GUIDE_QUANTILES)
        qb = _increasing(np.quantile(vals.astype(np.float64), qs))
        if self.a_quantiles is not None:
            qa = np.asarray(self.a_quantiles, np.float64)
        else:  # an exemplar prepared without them: the standard deviation only
            sd = float(np.std(vals))
            qa = (qb - float(np.mean(vals))) * (self.a_std / sd if sd > 1e-12 else 1.0)
        return GuideMap(coef, qb, _increasing(qa))

    def guide(self, meso_b: np.ndarray, mask: np.ndarray | None = None):
        """``(gain, guide map or None)`` for the scan over ``mask``, as ``params.guide_remap``
        asks."""
        if self.params.guide_remap == "spectrum":
            g = self.guide_map(meso_b, mask)
            return g.gain, g
        return self.guide_gain(meso_b, mask), None

    def guide_gain(self, meso_b: np.ndarray, mask: np.ndarray | None = None) -> float:
        """Gain that brings the scan's band to the exemplar's amplitude (Hertzmann et al.'s
        luminance remapping, section 3.4, applied to B instead of A): std(A) / std(B band)
        over ``mask`` (scan pixels of the region)."""
        band = scan_band(meso_b, self.b_pitch_um, self.cutoff_um)
        sel = band[mask] if mask is not None and np.any(mask) else band
        sd = float(np.std(sel))
        return self.a_std / sd if sd > 1e-12 and self.a_std > 0 else 1.0

    @property
    def out_pitch_um(self) -> float:
        return self.plan.pitches_um[-1]


def _exemplar_level_shape(
    shape: tuple[int, int], pitch: float, level_pitch: float
) -> tuple[int, int]:
    f = pitch / level_pitch
    return max(1, int(shape[0] * f)), max(1, int(shape[1] * f))


def _blas1(fn):
    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        with single_blas():
            return fn(*args, **kwargs)

    return wrapper


@_blas1
def prepare_exemplar(
    displacement: np.ndarray,
    pitch_um: float,
    *,
    b_pitch_um: float,
    params: SynthesisParams,
    specular_albedo: np.ndarray | None = None,
) -> ExemplarPyramid:
    """Resample an exemplar to every level's pitch and compute its features.

    Parameters
    ----------
    displacement : (H, W) exemplar displacement in micrometres (A' before filtering).
    pitch_um : the exemplar's pixel pitch (about 7 um).
    b_pitch_um : the scan's pitch; fixes the output pitch (``b_pitch_um / scale``), the
        resolution A is blurred to, and the default cut-off.
    specular_albedo : optional map borrowed through the source map (same shape as
        ``displacement``, (H, W) or (H, W, C)).

    Notes
    -----
    Cost: per level, ``2 n`` 2-D filterings of the exemplar at that pitch, an eigensolve of an
    ``n^2 x n^2`` covariance, and a k-d tree over at most ``params.kcoh_max_points`` features.
    """
    a1 = np.asarray(displacement)
    if a1.ndim != 2:
        raise ValueError(f"displacement must be (H, W), got shape {a1.shape}")
    if not np.all(np.isfinite(a1)):
        raise ValueError("displacement contains NaN or Inf")
    if not (pitch_um > 0 and b_pitch_um > 0):
        raise ValueError(f"pitches must be positive, got {pitch_um}, {b_pitch_um}")
    a1 = a1.astype(np.float32, copy=False)
    plan = params.plan(b_pitch_um)
    cutoff = params.cutoff_for(b_pitch_um)
    hp = a1 - gaussian_lowpass(a1, sigma_for_cutoff(cutoff, pitch_um))
    # A: the exemplar band as the scan would have recorded it (at the scan's pitch).
    a_at_b = resample(hp, src_pitch=pitch_um, dst_pitch=b_pitch_um)
    levels: list[ExemplarLevel] = []
    alpha = params.alpha
    for li, (p, n, d) in enumerate(zip(plan.pitches_um, plan.windows, plan.dims, strict=True)):
        he, we = _exemplar_level_shape(a1.shape, pitch_um, p)
        if he <= 2 * (n // 2) + 2 or we <= 2 * (n // 2) + 2:
            raise ValueError(
                f"exemplar {a1.shape[1]}x{a1.shape[0]} px at {pitch_um} um is {we}x{he} px at level "
                f"{li} ({p:g} um/px): smaller than its {n}x{n} window"
            )
        ex = resample(hp, src_pitch=pitch_um, dst_pitch=p)
        exa = resample(
            a_at_b,
            src_pitch=b_pitch_um,
            dst_pitch=p,
            dst_box=(0, he, 0, we),
            src_shape=a_at_b.shape,
        )
        make = (
            _pca.pca_basis
            if params.pca
            else (lambda img, n_, d_, weight: _pca.identity_basis(img, n_, weight=weight))
        )
        bp = make(ex, n, d, weight=alpha) if params.pca else make(ex, n, d, alpha)
        ba = None
        if alpha < 1.0:
            ba = make(exa, n, d, weight=1.0 - alpha) if params.pca else make(exa, n, d, 1.0 - alpha)
        feats = [_pca.project(ex, bp)] + ([_pca.project(exa, ba)] if ba is not None else [])
        # Features are stored as half floats: one cache line per candidate in the kernels.
        fex = np.ascontiguousarray(np.concatenate(feats, axis=2).astype(np.float16))
        r = n // 2
        valid = (he - 2 * r) * (we - 2 * r)
        if params.k == 0:
            kset = np.zeros((he, we, 0, 2), np.int32)
        elif levels and valid > params.kcoh_max_points:
            kset = _pca.upsample_kset(levels[-1].kset, (he, we), r)
        else:
            kf = (
                fex[..., : bp.dims]
                if params.pca
                else _pca.project(ex, _pca.pca_basis(ex, n, min(d, 8)))
            )
            kset = _pca.k_coherence(
                kf, params.k, radius=r, exclude=max(2, n // 4), max_points=params.kcoh_max_points
            )
        levels.append(ExemplarLevel(p, n, ex, exa, bp, ba, fex, kset))
    albedo = None
    if specular_albedo is not None:
        sa = np.asarray(specular_albedo, dtype=np.float32)
        if sa.shape[:2] != a1.shape:
            raise ValueError(f"specular_albedo {sa.shape[:2]} must match displacement {a1.shape}")
        he, we = levels[-1].shape
        chans = [sa] if sa.ndim == 2 else [sa[:, :, c] for c in range(sa.shape[2])]
        res = [
            resample(c, src_pitch=pitch_um, dst_pitch=plan.pitches_um[-1], dst_box=(0, he, 0, we))
            for c in chans
        ]
        albedo = res[0] if sa.ndim == 2 else np.stack(res, axis=2)
    fin = levels[-1]
    r = fin.r
    hp_std = float(fin.ex[r:-r, r:-r].std())
    m = max(1, min(a_at_b.shape) // 16)
    a_in = a_at_b[m:-m, m:-m] if min(a_at_b.shape) > 2 * m else a_at_b
    a_std = float(a_in.std())
    a_q = np.quantile(a_in.astype(np.float64), np.linspace(0.0, 1.0, GUIDE_QUANTILES))
    a_psd = None
    if min(a_in.shape) >= 8:
        from services import metrics

        _, a_psd = metrics.radial_power_spectrum(
            a_in, pixel_size_um=b_pitch_um, bin_edges=guide_edges(b_pitch_um, cutoff)
        )
    return ExemplarPyramid(
        pitch_um,
        a1.shape,
        b_pitch_um,
        cutoff,
        plan,
        params,
        levels,
        hp_std,
        a_std,
        albedo,
        fin.ex,
        a_q,
        a_psd,
    )


@dataclass
class TargetLevel:
    """The scan at one level over a domain: its A/B features (and band, for no-PCA)."""

    origin: tuple[int, int]  # global (row, col) at this level
    shape: tuple[int, int]
    fb: np.ndarray  # (h, w, da) float32
    band: np.ndarray  # (h, w) float32, B high-passed at this level's pitch
    fb_padded: np.ndarray | None = None  # the same in the kernels' layout, when made on the device


def scan_band(
    meso_b: np.ndarray,
    b_pitch_um: float,
    cutoff_um: float,
    *,
    b_origin: tuple[int, int] = (0, 0),
    b_full_shape: tuple[int, int] | None = None,
) -> np.ndarray:
    """The scan's high-pass band B - lowpass(B) at its own pitch (float32)."""
    b = np.asarray(meso_b, dtype=np.float32)
    return b - gaussian_lowpass(b, sigma_for_cutoff(cutoff_um, b_pitch_um))


def b_margin(b_pitch_um: float, cutoff_um: float) -> int:
    """Scan pixels a crop needs around its use so its low-pass equals the whole scan's."""
    # The cut-off's filter and the guide's remapping filter (GUIDE_SIGMAS_PX) after it.
    return int(math.ceil(4.0 * sigma_for_cutoff(cutoff_um, b_pitch_um))) + 1 + GUIDE_MARGIN_PX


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
        from services.synthesis import cl

        padded = cl.project_target(lev, big)
        fb = padded[..., : lev.da]
    else:
        fb = np.ascontiguousarray(
            _pca.project(big, lev.basis_a)[r : big.shape[0] - r, r : big.shape[1] - r]
        )
    return TargetLevel((y0, x0), (y1 - y0, x1 - x0), fb, np.ascontiguousarray(band), padded)


def params_pca(pyr: ExemplarPyramid) -> bool:
    return bool(pyr.params.pca)


# --------------------------------------------------------------------------------------------
# Source maps


def _clamp_valid(s: np.ndarray, lev: ExemplarLevel) -> np.ndarray:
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
    return _clamp_valid(s.astype(np.int32), lev)


# --------------------------------------------------------------------------------------------
# The correction pass (NumPy reference)


@dataclass
class PassConfig:
    """What one correction pass of one level does (shared by both backends)."""

    level: int
    n_levels: int
    pass_: int
    jump: int
    coh_factor: float
    rs_radius: int
    rs_samples: int
    seed: int
    k: int
    pca: bool


def pass_config(
    pyr: ExemplarPyramid, level: int, pass_: int, domain_shape: tuple[int, int]
) -> PassConfig:
    """Jump-flood distance, random-search radius and coherence factor of one pass."""
    prm = pyr.params
    lev = pyr.levels[level]
    L = pyr.plan.n_levels
    he, we = lev.shape
    if level == 0:
        j0 = 1 << max(0, int(math.floor(math.log2(max(1, max(domain_shape) // 4)))))
        jump = max(1, j0 >> pass_)
        rs_radius = max(he, we)
        rs_samples = max(1, int(math.ceil(math.log2(max(he, we)))))
    else:
        jump = 1
        rs_samples = prm.random_samples
        rs_radius = 1 << (rs_samples + 1) if rs_samples else 0
    coh = 1.0 + 2.0 ** ((level + 1) - L) * prm.kappa
    return PassConfig(level, L, pass_, jump, coh, rs_radius, rs_samples, prm.seed, prm.k, prm.pca)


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

    def run_pass(self, pass_: int) -> None:
        cfg = pass_config(self.pyr, self.level, pass_, self.target.shape)
        for sub, (cy, cx) in enumerate(SUBPASSES):
            self.s = correct_subpass_numpy(
                self.s, self.lev, self.target, cfg, sub, cy, cx, chunk=self.chunk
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
    return _clamp_valid(c, lev), n_coh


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
) -> np.ndarray:
    """One sub-pass: pixels of colour (cy, cx) (global parity) pick their best candidate.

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
        if lev.da:
            fq = np.concatenate([fq, target.fb[qy, qx]], axis=1)
        cand, n_coh = _candidates(s, lev, cfg, qy, qx, gy, gx, key)
        f = fex[cand[..., 0], cand[..., 1]].astype(np.float32)  # (N, C, D)
        d = f - fq[:, None, :]
        dist = np.einsum("ncd,ncd->nc", d, d)
        ic = np.argmin(dist[:, :n_coh], axis=1)
        ia = n_coh + np.argmin(dist[:, n_coh:], axis=1)
        rows = np.arange(qy.size)
        dc, da = dist[rows, ic], dist[rows, ia]
        use_coh = dc <= da * np.float32(cfg.coh_factor)
        pick = np.where(use_coh, ic, ia)
        out[qy, qx] = cand[rows, pick]
    return out


# --------------------------------------------------------------------------------------------
# Levels, domains, the whole synthesis


def level_domains(
    box: tuple[int, int, int, int],
    out_shape: tuple[int, int],
    plan: LevelPlan,
    first: int,
    last: int,
    *,
    halo_scale: float = 1.0,
) -> list[tuple[int, int, int, int]]:
    """Domains (global boxes per level ``first..last``) so that ``box`` at ``last`` is exact.

    A sub-pass reads windows of radius r and neighbours at distance 1, so errors from a
    domain's edge creep inwards by at most ``max(r, 1)`` pixels per sub-pass: each level's
    domain is the area the next level needs plus ``4 passes r`` pixels (``halo_scale`` scales
    it), clipped to the level's image.
    """
    L = plan.n_levels
    doms: dict[int, tuple[int, int, int, int]] = {}
    need = box
    for l in range(last, first - 1, -1):
        f = 2 ** (L - 1 - l)
        hl, wl = -(-out_shape[0] // f), -(-out_shape[1] // f)
        halo = int(math.ceil(halo_scale * 4 * plan.passes[l] * max(plan.windows[l] // 2, 1)))
        y0, y1, x0, x1 = need
        dom = (max(0, y0 - halo), min(hl, y1 + halo), max(0, x0 - halo), min(wl, x1 + halo))
        doms[l] = dom
        need = (dom[0] // 2, -(-dom[1] // 2), dom[2] // 2, -(-dom[3] // 2))
    return [doms[l] for l in range(first, last + 1)]


def _level_box(box_out, out_shape, L, l):
    f = 2 ** (L - 1 - l)
    y0, y1, x0, x1 = box_out
    return (y0 // f, -(-y1 // f), x0 // f, -(-x1 // f)), (
        -(-out_shape[0] // f),
        -(-out_shape[1] // f),
    )


def make_solver(backend, pyr, level, target, coords):
    if backend == "numpy":
        return NumpySolver(pyr, level, target, coords)
    from services.synthesis import cl

    return cl.ClSolver(pyr, level, target, coords)


@_blas1
def solve_levels(
    meso_b: np.ndarray,
    pyr: ExemplarPyramid,
    box_out: tuple[int, int, int, int],
    out_shape: tuple[int, int],
    *,
    first: int = 0,
    last: int | None = None,
    coarse: tuple[np.ndarray, tuple[int, int]] | None = None,
    b_origin: tuple[int, int] = (0, 0),
    b_full_shape: tuple[int, int] | None = None,
    backend: str = "auto",
    progress=None,
    halo_scale: float = 1.0,
    gain: float = 1.0,
    guide: GuideMap | None = None,
) -> tuple[np.ndarray, tuple[int, int]]:
    """Synthesize levels ``first..last`` so the source map over ``box_out`` is exact.

    Parameters
    ----------
    meso_b : the scan (or a crop of it at ``b_origin`` of the whole ``b_full_shape``).
    box_out : (y0, y1, x0, x1) at the *output* resolution; ``out_shape`` the output's shape.
    coarse : (source map, origin) of level ``first - 1`` when ``first > 0``.
    halo_scale : scales the halo of every level's domain (1: exact over ``box_out``).
    gain : the guide's gain (``ExemplarPyramid.guide_gain``); the same for every tile.
    guide : the guide's remapping (``ExemplarPyramid.guide_map``), instead of ``gain``.

    Returns
    -------
    (coords, origin): the source map of level ``last`` over its whole domain (the box at that
    level plus its halo), and the domain's global origin.
    """
    L = pyr.plan.n_levels
    last = L - 1 if last is None else last
    backend = resolve_backend(backend)
    lbox = _level_box(box_out, out_shape, L, last)[0]
    doms = level_domains(lbox, out_shape, pyr.plan, first, last, halo_scale=halo_scale)
    full_b = b_full_shape or meso_b.shape
    s, origin = coarse if coarse is not None else (None, None)
    total = sum(
        pyr.plan.passes[l]
        * (doms[i][1] - doms[i][0])
        * (doms[i][3] - doms[i][2])
        * pyr.plan.windows[l] ** 2
        for i, l in enumerate(range(first, last + 1))
    )
    done = 0.0
    for i, l in enumerate(range(first, last + 1)):
        dom = doms[i]
        tgt = target_level(
            meso_b,
            pyr.b_pitch_um,
            pyr,
            l,
            dom,
            b_origin=b_origin,
            b_full_shape=full_b,
            gain=gain,
            guide=guide,
            backend=backend,
        )
        shape = tgt.shape
        if s is None:
            if l != 0:
                raise ValueError(
                    "levels above the coarsest need the coarser source map (coarse=...)"
                )
            s0 = init_coords(pyr.levels[0], (dom[0], dom[2]), shape, seed=pyr.params.seed, level=0)
        else:
            s0 = upsample_coords(s, origin, (dom[0], dom[2]), shape, pyr.levels[l])
        solver = make_solver(backend, pyr, l, tgt, s0)
        for p in range(pyr.plan.passes[l]):
            solver.run_pass(p)
            done += shape[0] * shape[1] * pyr.plan.windows[l] ** 2
            if progress is not None:
                progress(done / total, f"level {l + 1}/{L} pass {p + 1}/{pyr.plan.passes[l]}")
        s, origin = solver.coords(), (dom[0], dom[2])
    return s, origin


def resolve_backend(backend: str) -> str:
    """``auto``: OpenCL where a device exists, else NumPy."""
    if backend not in ("auto", "numpy", "opencl"):
        raise ValueError(f"backend must be auto, numpy or opencl, got {backend!r}")
    if backend == "auto":
        from services.synthesis import cl

        return "opencl" if cl.available() else "numpy"
    return backend


@dataclass
class SynthesisResult:
    """The synthesized band over a box, with the source map into the exemplar."""

    band: np.ndarray  # (h, w) float32 um: the synthesized high-pass (voted, variance-matched)
    coords: np.ndarray  # (h, w, 2) int32 source map at the output pitch
    displacement: np.ndarray | None  # lowpass(B) + band, when computed
    albedo: np.ndarray | None
    pitch_um: float
    band_gain: float = 1.0  # the variance-matching gain (the whole band's std ratio)
    subband_gains: tuple[float, ...] | None = None  # per sub-band, when those were applied


def render_band(
    coords: np.ndarray,
    origin: tuple[int, int],
    box: tuple[int, int, int, int],
    values: np.ndarray,
    *,
    sigma: float = 1.0,
) -> np.ndarray:
    """B' over ``box`` from a source map: each pixel the Gaussian-weighted (3x3) vote of its
    neighbours' patches, ``sum_d w(d) A'(S(q + d) - d) / sum w``.

    Inside a coherent patch every vote is the same pixel, so the copy stays verbatim; on a seam
    between two patches the votes of both cross-fade over a pixel or two, which removes the
    steps a seam would leave (their excess power near Nyquist). This is the voting of
    Wexler et al. 2007 / Kwatra et al. 2005 restricted to 3x3. ``coords`` covers a domain
    (global ``origin``) that holds ``box`` plus one pixel where the image allows; ``sigma=0``
    gives the plain copy ``A'(S(q))``.

    ``values`` is (He, We) or (He, We, C) (the band, or a specular albedo).
    """
    he, we = values.shape[:2]
    y0, y1, x0, x1 = box
    h, w = y1 - y0, x1 - x0
    oy, ox = y0 - origin[0], x0 - origin[1]
    dh, dw = coords.shape[:2]
    if sigma <= 0:
        c = coords[oy : oy + h, ox : ox + w]
        return values[c[..., 0], c[..., 1]].astype(np.float32)
    acc = np.zeros((h, w) + values.shape[2:], np.float64)
    wsum = 0.0
    ys, xs = np.arange(h) + oy, np.arange(w) + ox
    for dy in (-1, 0, 1):
        yy = np.clip(ys + dy, 0, dh - 1)
        for dx in (-1, 0, 1):
            xx = np.clip(xs + dx, 0, dw - 1)
            wt = math.exp(-(dy * dy + dx * dx) / (2.0 * sigma * sigma))
            c = coords[yy[:, None], xx[None, :]]
            # Where the domain's edge clamps the neighbour, its patch is the pixel's own.
            ry = (yy - ys)[:, None]
            rx = (xx - xs)[None, :]
            cy = np.clip(c[..., 0] - ry, 0, he - 1)
            cx = np.clip(c[..., 1] - rx, 0, we - 1)
            acc += wt * values[cy, cx]
            wsum += wt
    return (acc / wsum).astype(np.float32)


def render_band_on(backend: str):
    """``render_band`` of a backend (the OpenCL one sums in float32)."""
    if backend == "opencl":
        from services.synthesis import cl

        return cl.render_band
    return render_band


def crop_coords(
    s: np.ndarray, origin: tuple[int, int], box: tuple[int, int, int, int]
) -> np.ndarray:
    y0, y1, x0, x1 = box
    return s[y0 - origin[0] : y1 - origin[0], x0 - origin[1] : x1 - origin[1]]


def scan_lowpass_up(
    meso_b: np.ndarray,
    b_pitch_um: float,
    cutoff_um: float,
    out_pitch_um: float,
    box: tuple[int, int, int, int],
    *,
    b_origin=(0, 0),
    b_full_shape=None,
) -> np.ndarray:
    """lowpass(B) resampled (bicubic) to the output pitch over ``box``."""
    b = np.asarray(meso_b, dtype=np.float32)
    low = gaussian_lowpass(b, sigma_for_cutoff(cutoff_um, b_pitch_um))
    return resample(
        low,
        src_pitch=b_pitch_um,
        dst_pitch=out_pitch_um,
        dst_box=box,
        src_origin=b_origin,
        src_shape=b_full_shape or b.shape,
    )


def synthesize(
    meso_b: np.ndarray,
    b_pitch_um: float,
    exemplar: np.ndarray | ExemplarPyramid,
    exemplar_pitch_um: float | None = None,
    *,
    params: SynthesisParams = SynthesisParams(),
    backend: str = "auto",
    specular_albedo: np.ndarray | None = None,
    normalize_guide: bool = True,
    match_std: bool = True,
    vote_sigma: float = 1.0,
    progress=None,
) -> SynthesisResult:
    """Synthesize microstructure over a whole (small) scan: B' = lowpass(B) + A'(S).

    Parameters
    ----------
    meso_b : (H, W) scan mesostructure displacement in micrometres.
    b_pitch_um : its pixel pitch.
    exemplar : (h, w) exemplar displacement (um) or an already prepared ``ExemplarPyramid``.
    exemplar_pitch_um : the exemplar's pitch (for an array).
    normalize_guide : bring the scan's band to the exemplar's statistics for matching
        (``ExemplarPyramid.guide``: spectrum and histogram, or the standard deviation only,
        as ``params.guide_remap`` says), so the output keeps the exemplar's statistics.
    match_std : scale the synthesized band so its standard deviation is the exemplar's band's
        (variance matching, as the histogram matching of Kaspar et al. 2015): parallel L2
        correction favours the exemplar's shallower parts, which costs 10 to 20 % of the
        band's amplitude otherwise. With ``params.band_match = "subbands"`` (default) each
        octave sub-band gets its own gain (``subband_gains``), since the loss depends on
        frequency.
    vote_sigma : the seam vote of ``render_band`` (0: plain copies).

    Returns
    -------
    ``SynthesisResult`` at ``(H * scale, W * scale)``.

    Examples
    --------
    >>> res = synthesize(b, 60.0, a_prime, 7.0, params=SynthesisParams(scale=4))  # doctest: +SKIP
    >>> res.displacement.shape
    (4 * H, 4 * W)
    """
    b = np.asarray(meso_b, dtype=np.float32)
    if b.ndim != 2 or not np.all(np.isfinite(b)):
        raise ValueError("meso_b must be a finite (H, W) map")
    pyr = (
        exemplar
        if isinstance(exemplar, ExemplarPyramid)
        else prepare_exemplar(
            exemplar,
            exemplar_pitch_um,
            b_pitch_um=b_pitch_um,
            params=params,
            specular_albedo=specular_albedo,
        )
    )
    out_shape = (
        int(round(b.shape[0] * pyr.params.scale)),
        int(round(b.shape[1] * pyr.params.scale)),
    )
    box = (0, out_shape[0], 0, out_shape[1])
    gain, guide = pyr.guide(b) if normalize_guide else (1.0, None)
    s, origin = solve_levels(
        b, pyr, box, out_shape, backend=backend, progress=progress, gain=gain, guide=guide
    )
    coords = crop_coords(s, origin, box)
    fin = pyr.levels[-1]
    render = render_band_on(resolve_backend(backend))
    band = render(s, origin, box, fin.ex, sigma=vote_sigma)
    g = band_gain(band, pyr) if match_std else 1.0
    sg = None
    if match_std and pyr.params.band_match == "subbands":
        sg = subband_gains(subband_stats(band), exemplar_subband_std(pyr), pyr.hp_std)
        band = apply_subband_gains(band, sg)
    else:
        band *= np.float32(g)
    low = scan_lowpass_up(b, b_pitch_um, pyr.cutoff_um, pyr.out_pitch_um, box)
    alb = render(s, origin, box, pyr.albedo, sigma=vote_sigma) if pyr.albedo is not None else None
    return SynthesisResult(
        band, np.ascontiguousarray(coords), low + band, alb, pyr.out_pitch_um, g, sg
    )


def band_gain(band: np.ndarray, pyr: ExemplarPyramid, *, std: float | None = None) -> float:
    """Variance matching: the exemplar band's std over the synthesized band's (``std`` when
    given), limited to [0.5, 2] so a degenerate tile cannot blow up."""
    sd = float(np.std(band)) if std is None else float(std)
    if sd <= 1e-12:
        return 1.0
    return float(np.clip(pyr.hp_std / sd, 0.5, 2.0))


def subbands(band: np.ndarray, sigmas=BAND_SIGMAS_PX) -> list[np.ndarray]:
    """The band split into octave sub-bands, finest first: ``band - G_s0 band``,
    ``G_s0 band - G_s1 band``, ..., ``G_sK band`` (Gaussians of ``sigmas`` pixels, mirrored
    borders); they sum to the band."""
    b = np.asarray(band, dtype=np.float32)
    lows = [gaussian_lowpass(b, sg) for sg in sigmas]
    out = [b - lows[0]]
    out += [lows[i] - lows[i + 1] for i in range(len(lows) - 1)]
    out.append(lows[-1])
    return out


def subband_stats(band: np.ndarray, weight: np.ndarray | None = None, *, core=None) -> np.ndarray:
    """Weighted sums of the sub-bands (``subbands``) of ``band`` over ``core`` (y0, y1, x0, x1
    inside ``band``; the sub-bands are taken over all of ``band``, so a core
    ``BAND_MARGIN_PX`` inside its edges sees no border): a (K, K + 2) array whose row k holds
    the weights' sum, the sum of w b_k and the sums of w b_k b_l (l = 0..K-1). Sums of tiles
    add up to the whole region's."""
    subs = subbands(band)
    if core is not None:
        y0, y1, x0, x1 = core
        subs = [sb[y0:y1, x0:x1] for sb in subs]
    k = len(subs)
    v = np.stack([sb.ravel() for sb in subs]).astype(np.float64)
    w = np.ones(v.shape[1]) if weight is None else np.asarray(weight, np.float64).ravel()
    wv = v * w
    out = np.empty((k, k + 2))
    out[:, 0] = w.sum()
    out[:, 1] = wv.sum(axis=1)
    out[:, 2:] = wv @ v.T
    return out


def subband_cov(stats: np.ndarray) -> np.ndarray:
    """The sub-bands' (K, K) covariance from ``subband_stats`` sums."""
    st = np.asarray(stats, np.float64)
    n = max(float(st[0, 0]), 1e-300)
    m = st[:, 1] / n
    return st[:, 2:] / n - np.outer(m, m)


def subband_std_of(stats: np.ndarray) -> np.ndarray:
    return np.sqrt(np.maximum(np.diag(subband_cov(stats)), 0.0))


def exemplar_subband_std(pyr: ExemplarPyramid) -> np.ndarray:
    """The exemplar band's (A' at the output pitch) standard deviation in each sub-band, over
    its interior (as ``hp_std``)."""
    ex = pyr.levels[-1].ex
    r = pyr.levels[-1].r
    m = r + BAND_MARGIN_PX
    if min(ex.shape) <= 2 * m + 8:
        m = r
    subs = subbands(ex)
    return np.array([float(sb[m:-m, m:-m].std()) for sb in subs])


def subband_gains(stats: np.ndarray, ex_std, total_std: float) -> tuple[float, ...]:
    """Per-sub-band variance matching from the output band's ``subband_stats``: the
    exemplar's std over the output's in each sub-band (``ex_std``, 1 where the output has
    none), then one common factor so the whole band's std is ``total_std`` (the sub-bands
    overlap in frequency, so matching each alone leaves the total a few per cent off); each
    limited to [0.5, 2]."""
    cov = subband_cov(stats)
    so = np.sqrt(np.maximum(np.diag(cov), 0.0))
    se = np.asarray(ex_std, float)
    g = np.array([se[k] / so[k] if so[k] > 1e-12 else 1.0 for k in range(len(so))])
    g = np.clip(g, 0.5, 2.0)
    var = float(g @ cov @ g)
    if var > 1e-24 and total_std > 0:
        g = g * (total_std / math.sqrt(var))
    return tuple(float(v) for v in np.clip(g, 0.5, 2.0))


def apply_subband_gains(band: np.ndarray, gains, sigmas=BAND_SIGMAS_PX) -> np.ndarray:
    """``sum_k g_k subband_k(band)``, as the filter ``g_0 band + sum_k (g_{k+1} - g_k) G_sk
    band``; a pixel reads at most ``BAND_MARGIN_PX - 1`` pixels around it."""
    b = np.asarray(band, dtype=np.float32)
    g = [float(v) for v in gains]
    if len(g) != len(sigmas) + 1:
        raise ValueError(f"{len(sigmas) + 1} sub-band gains expected, got {len(g)}")
    out = np.float32(g[0]) * b
    for k, sg in enumerate(sigmas):
        c = g[k + 1] - g[k]
        if c != 0.0:
            out += np.float32(c) * gaussian_lowpass(b, sg)
    return out


def with_params(pyr_params: SynthesisParams, **changes) -> SynthesisParams:
    return replace(pyr_params, **changes)


# --------------------------------------------------------------------------------------------
# Persistence (a prepared exemplar is shared by the tile tasks of a job)


def save_pyramid(pyr: ExemplarPyramid, path: str | os.PathLike) -> Path:
    """Write a prepared exemplar as one ``.npz`` (atomically), for tile tasks to load."""

    arrays: dict[str, np.ndarray] = {}
    for i, lev in enumerate(pyr.levels):
        arrays[f"l{i}_ex"], arrays[f"l{i}_exa"] = lev.ex, lev.exa
        arrays[f"l{i}_fex"], arrays[f"l{i}_kset"] = lev.fex, lev.kset
        arrays[f"l{i}_bp"] = lev.basis_p.filters
        if lev.basis_a is not None:
            arrays[f"l{i}_ba"] = lev.basis_a.filters
    if pyr.albedo is not None:
        arrays["albedo"] = pyr.albedo
    if pyr.a_quantiles is not None:
        arrays["a_quantiles"] = np.asarray(pyr.a_quantiles, np.float64)
    if pyr.a_psd is not None:
        arrays["a_psd"] = np.asarray(pyr.a_psd, np.float64)
    meta = {
        "pitch_um": pyr.pitch_um,
        "shape": list(pyr.shape),
        "b_pitch_um": pyr.b_pitch_um,
        "cutoff_um": pyr.cutoff_um,
        "hp_std": pyr.hp_std,
        "a_std": pyr.a_std,
        "plan": dataclasses.asdict(pyr.plan),
        "params": dataclasses.asdict(pyr.params),
        "levels": [
            {
                "pitch_um": lev.pitch_um,
                "n": lev.n,
                "p": [lev.basis_p.explained, lev.basis_p.total_variance],
                "a": None
                if lev.basis_a is None
                else [lev.basis_a.explained, lev.basis_a.total_variance],
            }
            for lev in pyr.levels
        ],
    }
    arrays["meta"] = np.frombuffer(json.dumps(meta).encode(), np.uint8)
    from services.storage import atomic_savez

    return atomic_savez(path, **arrays)


def load_pyramid(path: str | os.PathLike) -> ExemplarPyramid:
    """Read a prepared exemplar written by ``save_pyramid``."""

    with np.load(path) as z:
        meta = json.loads(bytes(z["meta"]).decode())
        plan = LevelPlan(**{k: tuple(v) for k, v in meta["plan"].items()})
        prm = dict(meta["params"])
        prm["passes"] = tuple(prm["passes"])
        params = SynthesisParams(**prm)
        levels = []
        for i, lm in enumerate(meta["levels"]):
            bp = _pca.Basis(z[f"l{i}_bp"], *lm["p"])
            ba = _pca.Basis(z[f"l{i}_ba"], *lm["a"]) if lm["a"] is not None else None
            levels.append(
                ExemplarLevel(
                    lm["pitch_um"],
                    lm["n"],
                    z[f"l{i}_ex"],
                    z[f"l{i}_exa"],
                    bp,
                    ba,
                    z[f"l{i}_fex"],
                    z[f"l{i}_kset"],
                )
            )
        albedo = z["albedo"] if "albedo" in z.files else None
        a_q = z["a_quantiles"] if "a_quantiles" in z.files else None
        a_psd = z["a_psd"] if "a_psd" in z.files else None
    return ExemplarPyramid(
        meta["pitch_um"],
        tuple(meta["shape"]),
        meta["b_pitch_um"],
        meta["cutoff_um"],
        plan,
        params,
        levels,
        meta["hp_std"],
        meta.get("a_std", 1.0),
        albedo,
        levels[-1].ex,
        a_q,
        a_psd,
    )
