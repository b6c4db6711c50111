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

Modules
-------
``params`` (``SynthesisParams``, the shared constants), ``rng`` (the counter-based hash),
``guide`` (the guide's remapping), ``exemplar`` (the prepared exemplar, its persistence),
``target`` (the scan's features), ``passes`` (what one correction pass does), ``matching``
(source maps, the NumPy correction pass), ``bandmatch`` (variance matching of the output band),
``cl`` (the OpenCL twin of the solver); the filters and resampling are ``services.bands`` and
``services.resampling``. This module holds the driver: levels and domains, the backend, the
seam vote and ``synthesize``. The package (``services.synthesis``) exports the public names of
them all.
"""

from __future__ import annotations

import math
import time
import weakref
from dataclasses import dataclass, field

import numpy as np

from services.bands import gaussian_lowpass, sigma_for_cutoff
from services.opencl import resolve_backend
from services.resampling import resample
from services.synthesis import cl
from services.synthesis.bandmatch import (
    apply_subband_gains,
    band_gain,
    exemplar_subband_std,
    subband_gains,
    subband_stats,
)
from services.synthesis.exemplar import ExemplarPyramid, prepare_exemplar
from services.synthesis.guide import GuideMap
from services.synthesis.matching import (
    NumpySolver,
    clamp_valid,
    init_coords,
    level_penalty,
    upsample_coords,
    upsample_counts,
    usage_counts,
)
from services.synthesis.params import SynthesisParams
from services.synthesis.pyramid import LevelPlan, with_single_blas
from services.synthesis.target import target_level

__all__ = [
    "SynthesisResult",
    "band_vote",
    "crop_coords",
    "grow_box",
    "level_domains",
    "low_margin_px",
    "make_solver",
    "output_band",
    "render_band",
    "render_band_on",
    "resolve_backend",
    "scan_lowpass_up",
    "solve_levels",
    "synthesize",
]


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
        halo = math.ceil(halo_scale * 4 * plan.passes[l] * max(plan.windows[l] // 2, 1))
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
    return cl.ClSolver(pyr, level, target, coords)


@with_single_blas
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
    timings: dict | None = None,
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
    timings : a dict to add ``level<l>_target_s`` and ``level<l>_solve_s`` to (seconds).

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
        t0 = time.perf_counter()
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
        t1 = time.perf_counter()
        solver = make_solver(backend, pyr, l, tgt, s0)
        prm = pyr.params
        terms = {"occurrence": prm.occurrence, "histogram": prm.histogram}
        usage = prm.occurrence > 0 or prm.histogram > 0
        n_out = shape[0] * shape[1]
        if usage and s is not None:
            # Below the coarsest level: the usage of the whole coarser map (the same for
            # every tile), as this level's initial map inherits it.
            solver.set_penalty(_inherited_penalty(s, pyr, l, terms))
        tmatch = prm.target_match
        if tmatch > 0 and s is not None:
            # The same rule: from the whole coarser map, so every tile gets the same factor.
            solver.set_target_gain(_inherited_target_gain(s, pyr, l, tmatch))
        for p in range(pyr.plan.passes[l]):
            # The levels above the finest are solved whole (the coarsest from random
            # coordinates, the others over a component's box in ``tiles.solve_coarse``): their
            # usage is recounted before every pass. The finest level is solved per tile; it
            # keeps the usage it inherits, so tiles stay exact.
            # The variance-matched target's factor follows the same rule.
            if (usage or tmatch > 0) and (s is None or (p > 0 and l < L - 1)):
                cur = solver.coords() if p else s0  # one read-back of the map for both
                if usage:
                    cnt = usage_counts(cur, pyr.levels[l].shape)
                    solver.set_penalty(level_penalty(cnt, pyr.levels[l], n_out, **terms))
                if tmatch > 0:
                    solver.set_target_gain(target_gain(pyr.levels[l], cur, tmatch))
            solver.run_pass(p)
            done += shape[0] * shape[1] * pyr.plan.windows[l] ** 2
            if progress is not None:
                progress(done / total, f"level {l + 1}/{L} pass {p + 1}/{pyr.plan.passes[l]}")
        s, origin = solver.coords(), (dom[0], dom[2])
        if timings is not None:
            timings[f"level{l}_target_s"] = t1 - t0
            timings[f"level{l}_solve_s"] = time.perf_counter() - t1
    return s, origin


def target_gain(lev, coords: np.ndarray, power: float) -> float:
    """The variance-matched target's factor at a level: ``(std A'_l / std A'_l(S))^power``,
    the exemplar level's std over its valid area against the std of the values the map
    ``coords`` (h, w, 2) places (large maps read on a regular subsample, so the factor is a
    function of the map alone), limited to [0.5, 2]. Parallel L2 matching against the
    patchwork's own washed-out windows keeps washing it out; a target scaled back to the
    exemplar's amplitude asks for textured windows (after Kaspar et al. 2015, section 4.3:
    the output's histogram matched to the exemplar's before each search step)."""
    r = lev.r
    ex = lev.ex
    ref = float(ex[r : ex.shape[0] - r, r : ex.shape[1] - r].std())
    c = np.asarray(coords)
    step = max(1, int(math.sqrt(c.shape[0] * c.shape[1] / 1e6)))
    c = c[::step, ::step]
    got = float(ex[c[..., 0], c[..., 1]].std())
    if got <= 1e-12 or ref <= 1e-12:
        return 1.0
    return float(np.clip((ref / got) ** power, 0.5, 2.0))


def _inherited_target_gain(s: np.ndarray, pyr: ExemplarPyramid, l: int, power: float) -> float:
    """``target_gain`` of level ``l`` from the whole coarser map ``s``: its children
    ``2 S + d`` (d in {0, 1}^2) clamped to the level's valid area."""
    lev = pyr.levels[l]

    def compute() -> float:
        step = max(1, int(math.sqrt(s.shape[0] * s.shape[1] / 2.5e5)))
        sub = s[::step, ::step].astype(np.int32)
        kids = [2 * sub + np.array([dy, dx], np.int32) for dy in (0, 1) for dx in (0, 1)]
        kids = np.concatenate([k.reshape(-1, 1, 2) for k in kids], axis=1)
        return target_gain(lev, clamp_valid(kids, lev), power)

    return _once_per_map(_inherited_gain, s, (id(s), id(lev.ex), l, float(power)), compute)


def _once_per_map(cache: dict, s: np.ndarray, key: tuple, compute):
    """``compute()`` once per coarser map ``s`` and key: the tiles of one component come one
    after another, so each cache holds one entry, dropped with the map."""
    got = cache.get(key)
    if got is None:
        got = compute()
        cache.clear()
        cache[key] = got
        weakref.finalize(s, cache.pop, key, None)
    return got


_inherited_gain: dict[tuple, float] = {}
_inherited: dict[tuple, np.ndarray] = {}


def _inherited_penalty(s: np.ndarray, pyr: ExemplarPyramid, l: int, terms: dict) -> np.ndarray:
    """The usage terms of level ``l`` from the whole coarser map ``s`` (every tile of a
    component gets the same coarse map: computed once per map, level and weights)."""

    def compute() -> np.ndarray:
        cnt = upsample_counts(usage_counts(s, pyr.levels[l - 1].shape), pyr.levels[l].shape)
        return level_penalty(cnt, pyr.levels[l], 4 * s.shape[0] * s.shape[1], **terms)

    key = (id(s), id(pyr.levels[l].ex), l, tuple(sorted(terms.items())))
    return _once_per_map(_inherited, s, key, compute)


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
    cutoff_um: float | None = None  # the high-pass cut-off used
    cutoff: dict | None = None  # how it was chosen (``cutoff.CutoffChoice.as_dict``)
    timings_s: dict = field(default_factory=dict)  # per stage, seconds


def render_band(
    coords: np.ndarray,
    origin: tuple[int, int],
    box: tuple[int, int, int, int],
    values: np.ndarray,
    *,
    sigma: float = 1.0,
    preserve_variance: bool = False,
    mean: float = 0.0,
    exponent: float = 1.0,
) -> np.ndarray:
    """B' over ``box`` from a source map: each pixel the Gaussian-weighted (3x3) vote of its
    neighbours' patches, ``sum_d w(d) A'(S(q + d) - d) / sum w``.

    Inside a coherent patch every vote is the same pixel, so the copy stays verbatim; on a seam
    between two patches the votes of both cross-fade over a pixel or two, which removes the
    steps a seam would leave (their excess power near Nyquist). This is the voting of
    Wexler et al. 2007 / Kwatra et al. 2005 restricted to 3x3. ``coords`` covers a domain
    (global ``origin``) that holds ``box`` plus one pixel where the image allows; ``sigma=0``
    gives the plain copy ``A'(S(q))``.

    ``preserve_variance``: the variance-preserving blend of Heitz & Neyret 2018 (section 3,
    eq. 3) instead of the mean: ``mean + sum_i w_i (v_i - mean) / sqrt(sum_ij w_i w_j [p_i =
    p_j])`` with ``w`` normalized to a sum of 1 and ``p_i`` the exemplar pixel of vote i, so
    votes from one patch count as one: inside a patch the result is the copy, on a seam of
    independent patches the blend keeps their variance where the mean halves it (a seam
    pixel of two patches is ``(a + b) / sqrt 2``, not ``(a + b) / 2``). ``mean`` is the band's.
    ``exponent``: the denominator's power (``SynthesisParams.vote_exponent``): 1 the blend
    above, 0 the mean, 0.5 (the synthesis' default) their geometric mean on independent votes.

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
    wts, srcs = [], []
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
            if preserve_variance:
                wts.append(wt)
                srcs.append(cy.astype(np.int64) * we + cx)
    if not preserve_variance:
        return (acc / wsum).astype(np.float32)
    wn = np.array(wts) / wsum
    den = np.zeros((h, w), np.float64)
    for i in range(len(srcs)):
        for j in range(len(srcs)):
            den += wn[i] * wn[j] * (srcs[i] == srcs[j])
    den = den ** (0.5 * exponent)
    if acc.ndim == 3:
        den = den[..., None]
    return (mean + (acc / wsum - mean) / den).astype(np.float32)


def band_vote(pyr: ExemplarPyramid) -> dict:
    """``render_band``'s blend for the output band of ``pyr`` (``SynthesisParams.vote``): the
    keyword arguments, with the band's mean over the finest level's valid area."""
    if pyr.params.vote != "variance":
        return {}
    fin = pyr.levels[-1]
    r = fin.r
    return {
        "preserve_variance": True,
        "mean": float(fin.ex[r : fin.shape[0] - r, r : fin.shape[1] - r].mean()),
        "exponent": float(pyr.params.vote_exponent),
    }


def render_band_on(backend: str):
    """``render_band`` of a backend (the OpenCL one sums in float32)."""
    if backend == "opencl":
        return cl.render_band
    return render_band


def grow_box(
    box: tuple[int, int, int, int], m: int, shape: tuple[int, int]
) -> tuple[int, int, int, int]:
    """``box`` (y0, y1, x0, x1) grown by ``m`` pixels on every side, clipped to ``shape``."""
    return (
        max(0, box[0] - m),
        min(shape[0], box[1] + m),
        max(0, box[2] - m),
        min(shape[1], box[3] + m),
    )


def low_margin_px(pyr: ExemplarPyramid) -> int:
    """Pixels beyond a box that ``output_band`` reads (the support of the cut-off's Gaussian,
    or of the leakage's at ``leakage_cutoffs`` cut-offs), 0 with ``below_cutoff="copy"``: a
    tile solves its box grown by this much."""
    if pyr.params.below_cutoff != "source":
        return 0
    reach = max(1.0, pyr.params.leakage_cutoffs) * pyr.cutoff_um
    return max(1, math.ceil(4.0 * sigma_for_cutoff(reach, pyr.out_pitch_um)))


def output_band(
    coords: np.ndarray,
    origin: tuple[int, int],
    box: tuple[int, int, int, int],
    pyr: ExemplarPyramid,
    image_shape: tuple[int, int],
    *,
    backend: str = "auto",
    vote_sigma: float = 1.0,
) -> np.ndarray:
    """The synthesized band B' over ``box``, before variance matching.

    ``render_band`` of the finest exemplar level through the source map; with
    ``params.below_cutoff == "source"`` its part below the cut-off is then taken from the
    sources instead of the patchwork: ``B' = (1 - G) * V(A') + V(G * A')`` (``G`` the cut-off's
    Gaussian, ``V`` the seam vote). A patchwork of pieces cut from a high-passed exemplar
    carries each piece's local mean, which adds power at wavelengths longer than the pieces,
    under the cut-off, where the band holds little (the Lee Perry-Smith temples: the coarsest
    sub-band at 1.28 of the exemplar's); inside one coherent patch the two forms agree, and the
    exemplar's own low-pass at the sources keeps its share there. That part is then high-passed
    at ``params.leakage_cutoffs`` cut-offs (the Gaussian's 50 % there): the sources' low-pass,
    cut into pieces of about 10 pixels, still varies from piece to piece, 1.2 to 1.5 times the
    exemplar band's power at 1.5 to 3 cut-offs (0.92 to 1.08 high-passed; the fine-scan
    shape's nose: the coarsest sub-band's gain 0.885 -> 0.963). ``coords`` (global
    ``origin``) must be exact over ``box`` grown by ``low_margin_px(pyr)`` (clipped to
    ``image_shape``) plus the vote's pixel; the result is exact over ``box``.
    """
    fin = pyr.levels[-1]
    render = render_band_on(resolve_backend(backend))
    vote = band_vote(pyr)
    m = low_margin_px(pyr)
    if m == 0:
        return render(coords, origin, box, fin.ex, sigma=vote_sigma, **vote)
    grown = grow_box(box, m, image_shape)
    sg = sigma_for_cutoff(pyr.cutoff_um, pyr.out_pitch_um)
    band = render(coords, origin, grown, fin.ex, sigma=vote_sigma, **vote)
    low_ex, low_mean = pyr.finest_lowpass()
    if vote:  # the blend's mean is the low-passed band's own
        vote["mean"] = low_mean
    low = render(coords, origin, grown, low_ex, sigma=vote_sigma, **vote)
    if pyr.params.leakage_cutoffs > 0:
        low = low - gaussian_lowpass(
            low, sigma_for_cutoff(pyr.params.leakage_cutoffs * pyr.cutoff_um, pyr.out_pitch_um)
        )
    out = band - gaussian_lowpass(band, sg) + low
    return np.ascontiguousarray(crop_coords(out, (grown[0], grown[2]), box), np.float32)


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
    params: SynthesisParams = SynthesisParams(),  # noqa: B008 (a frozen dataclass)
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
    >>> res.displacement.shape  # doctest: +SKIP
    (4 * H, 4 * W)
    """
    b = np.asarray(meso_b, dtype=np.float32)
    if b.ndim != 2 or not np.all(np.isfinite(b)):
        raise ValueError("meso_b must be a finite (H, W) map")
    tm: dict = {}
    t = time.perf_counter()
    pyr = (
        exemplar
        if isinstance(exemplar, ExemplarPyramid)
        else prepare_exemplar(
            exemplar,
            exemplar_pitch_um,
            b_pitch_um=b_pitch_um,
            params=params,
            specular_albedo=specular_albedo,
            meso_b=b,
        )
    )
    tm["prepare_s"] = time.perf_counter() - t
    out_shape = (
        round(b.shape[0] * pyr.params.scale),
        round(b.shape[1] * pyr.params.scale),
    )
    box = (0, out_shape[0], 0, out_shape[1])
    t = time.perf_counter()
    gain, guide = pyr.guide(b) if normalize_guide else (1.0, None)
    tm["guide_s"] = time.perf_counter() - t
    s, origin = solve_levels(
        b,
        pyr,
        box,
        out_shape,
        backend=backend,
        progress=progress,
        gain=gain,
        guide=guide,
        timings=tm,
    )
    t = time.perf_counter()
    coords = crop_coords(s, origin, box)
    render = render_band_on(resolve_backend(backend))
    band = output_band(s, origin, box, pyr, out_shape, backend=backend, vote_sigma=vote_sigma)
    tm["vote_s"] = time.perf_counter() - t
    t = time.perf_counter()
    g = band_gain(band, pyr) if match_std else 1.0
    sg = None
    if match_std and pyr.params.band_match == "subbands":
        sg = subband_gains(subband_stats(band), exemplar_subband_std(pyr), pyr.hp_std)
        band = apply_subband_gains(band, sg)
    else:
        band *= np.float32(g)
    tm["gains_s"] = time.perf_counter() - t
    t = time.perf_counter()
    low = scan_lowpass_up(b, b_pitch_um, pyr.cutoff_um, pyr.out_pitch_um, box)
    tm["lowpass_s"] = time.perf_counter() - t
    alb = render(s, origin, box, pyr.albedo, sigma=vote_sigma) if pyr.albedo is not None else None
    return SynthesisResult(
        band,
        np.ascontiguousarray(coords),
        low + band,
        alb,
        pyr.out_pitch_um,
        g,
        sg,
        pyr.cutoff_um,
        pyr.cutoff_choice,
        tm,
    )
