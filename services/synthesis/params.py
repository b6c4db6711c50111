"""Parameters of constrained Image Analogies and the constants the modules share.

``SynthesisParams`` holds the choices of SPEC section 6: alpha, the weight of the A'/B'
neighbourhood term against the A/B (mesostructure) term (Graham et al. 2013, section 5), and
kappa, the coherence of Hertzmann et al. 2001's rule ``d_coh <= d_app (1 + 2^(l - L) kappa)``
(section 3.2); the output scale and high-pass cut-off, the level plan (``pyramid``), windows
of 5x5 to 13x13, PCA, passes, k-coherence and random search. The constants: ``SUBPASSES``,
the order of the four 2x2 colour classes of a correction pass (Lefebvre & Hoppe 2005),
``GUIDE_*``, the guide's spectral and histogram remapping (``guide``), and ``BAND_*``, the
octave sub-bands of the output's variance matching (``bandmatch``).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, fields, replace
from typing import Any

from services.synthesis.pyramid import LevelPlan, plan_levels

SUBPASSES = ((0, 0), (1, 1), (0, 1), (1, 0))
GUIDE_REMAPS = ("spectrum", "std")
# The guide's spectral remapping: a linear filter c0 + c1 G(0.6) + c2 G(1.2) (Gaussians of
# sigma in scan pixels) fitted to sqrt(S_A / S_B) over GUIDE_BINS log-spaced bins from 0.8 /
# cutoff to the scan's Nyquist frequency; then a histogram match on GUIDE_QUANTILES quantiles.
GUIDE_SIGMAS_PX = (0.6, 1.2)
GUIDE_BINS = 9
GUIDE_QUANTILES = 1001
# The guide's signal gain (``GuideMap.signal_gain``) counts at least this share of the band
# as signal: below it signal and noise are alike in size, and the white-noise model of a
# coarse quantization (terraces) overstates the noise (docs/synthesis.md, "The guide's signal").
GUIDE_MIN_SIGNAL = 0.5
GUIDE_MARGIN_PX = math.ceil(4.0 * max(GUIDE_SIGMAS_PX)) + 1
BAND_MATCHES = ("subbands", "std")
VOTES = ("mean", "variance")
BAND_SPLITS = ("restore", "iso")
BELOW_CUTOFF = ("source", "copy")
# Octave sub-bands of the output band (Gaussians of these sigmas in output pixels: 50 %
# transmission at periods of 4, 8 and 16 pixels) for the per-sub-band variance matching.
BAND_SIGMAS_PX = (0.75, 1.5, 3.0)
BAND_MARGIN_PX = math.ceil(4.0 * max(BAND_SIGMAS_PX)) + 1


@dataclass(frozen=True)
class SynthesisParams:
    """Parameters of microstructure synthesis (SPEC section 6).

    alpha : weight of the A'/B' neighbourhood term; 1 - alpha weighs the A/B (mesostructure)
        term. 1.0 ignores the mesostructure constraint.
    kappa : coherence (Hertzmann's kappa); 2 by default (SPEC and the paper: 1), with the
        finest window below the settings of session 15, and the target and the vote those of
        session 18, that keep the band's octaves within 0.9 to 1.1 of the exemplar's before any
        gain on the benchmark's cases and the 16K face (docs/synthesis.md, "The matching's
        defaults, session 15" and "session 18").
    scale : output pitch = scan pitch / scale (4: a 4K scan gives a 16K map).
    cutoff_floor_um : the shortest wavelength the scan holds (a reconstruction from a coarser
        normal map: that map's Nyquist wavelength, scan meta ``resolution_um``); a cut-off chosen
        from the scan is at least this (``cutoff.choose_cutoff``). None: no floor.
    cutoff_um : high-pass cut-off (ISO Gaussian, 50 % at this wavelength); default the larger
        of 4 scan pixels and 480 um.
    levels : pyramid levels; default from the cut-off (``pyramid.plan_levels``).
    window_coarsest, window_finest : window sides (5 and 13 in the paper and SPEC; 5 and 9 by
        default: 9 x 9 windows at the finest level lose less of the band's middle octaves, the
        Lee Perry-Smith nose crop's gains 1.13 / 1.15 -> 1.10 / 1.11 at the former settings,
        and cost about half the finest level's work).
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
    guide_signal : with ``guide_remap="spectrum"``, the remapped guide is scaled by ``k =
        f^(-guide_signal / 2)``, ``f`` the share of the filtered band's variance that is not the
        scan's noise floor, at least ``GUIDE_MIN_SIGNAL`` (``GuideMap.signal_gain``,
        ``ExemplarPyramid.guide_signal_gain``): the remapping gives signal plus noise A's
        amplitude, so the signal alone keeps ``sqrt(f)`` of it and the A/B term picks exemplar
        windows that much shallower. 1 would undo that in full, but on the Lee Perry-Smith map
        (8-bit terraces, whose noise the white model overstates) every region's coarsest octave
        but the nose's then overshoots; 0.5 (default since session 18: k 1.08 to 1.19 there)
        keeps every octave of the 16K face within 0.93 to 1.09 (with the histogram term of
        sessions 15 to 17 it took the nose's coarsest 1.13 -> 1.07; docs/synthesis.md "The
        guide's signal"); 0 turns it off. A scan without a noise floor (not quantized, no
        flattening) gets ``k = 1`` whatever the value.
    band_match : the variance matching of the output band: ``"subbands"`` (default) scales
        each octave sub-band (``BAND_SIGMAS_PX``) to the exemplar band's standard deviation in
        that sub-band (``subband_gains``), so the correction of parallel L2 synthesis' wash-out
        depends on frequency; ``"std"`` one gain for the whole band (``band_gain``).
    occurrence : weight of the occurrence penalty in the matching energy
        (``matching.occurrence_penalty``; Kaspar et al. 2015): a candidate whose window is
        used more than a uniform use of the exemplar pays ``occurrence * (u / u_mean - 1)``;
        0 turns it off.
    histogram : weight of the histogram term in the matching energy
        (``matching.histogram_penalty``; Kaspar et al. 2015): a candidate whose A' value falls
        in a bin the output already over-represents pays ``histogram * (h_out / h_A' - 1)``
        (bins of the local detail energy, ``matching.histogram_bins``); 0 (default since session
        18; 1 from session 9 to 17) turns it off: the variance-matched target (at 5) and the
        vote (at 0.7) keep the band's amplitude instead, and the term's effect on the finest
        octave depends on the texture (0.90 to 1.14 on the fine-scan shapes; docs/synthesis.md
        "The matching's defaults, session 18").
    vote : how the output band's seam vote blends the patches that meet at a pixel
        (``analogies.render_band``): ``"mean"`` their weighted mean, ``"variance"`` (default)
        the variance-preserving blend of Heitz & Neyret 2018 (eq. 3), to ``vote_exponent``.
    vote_exponent : with ``vote="variance"``, the power of the blend's denominator
        (``sqrt(sum_ij w_i w_j [p_i = p_j])^e``): 1 Heitz & Neyret's blend (the seam keeps the
        band's variance and its steps' excess power near Nyquist), 0 the mean; 0.7 (default
        since session 18; 0.6 from session 15, 0.5 before) between them (docs/synthesis.md,
        "The seam vote").
    band_split_k : the exemplar band's filter ``(1 - G^k)^(1/k)`` against B's low-pass ``G``
        (``services.bands.complement_highpass``): 1 (default) the amplitude complement (the
        ISO high-pass), 2 the power complement; see docs/synthesis.md for the measured trade
        (more of the band's power near the cut-off, more leakage into the band B keeps).
    band_split : ``"restore"`` (default): below the cut-off the split is ``band_split_k``'s,
        above it the exemplar's band also carries the power that B's low band lacks there
        (B's recording modelled as the cut-off rule models it, a Gaussian of sigma half a scan
        pixel; ``services.bands.split_transfer``), so the output keeps the exemplar's
        amplitude just above the cut-off; ``"iso"`` the split alone (Graham et al. 2013; the
        default before 2026-12-17, session 10).
    target_match : the variance-matched target (after Kaspar et al. 2015's histogram matching
        of the output before each search step): the B' window every pixel is matched against
        is scaled by ``g^target_match``, ``g`` the exemplar level's std over the std of the
        exemplar values the current map places (``analogies.target_gain``), so the A' term
        asks for the exemplar's amplitude instead of the washed-out patchwork's; 5 (default
        since session 18, without the histogram term; 3.5 from session 15 with kappa 2, 2 from
        session 11, docs/synthesis.md "The variance-matched target"); 0 turns it off (the
        former matching).
    below_cutoff : where the output band's part below the cut-off comes from: ``"source"``
        (default since session 12) the exemplar band's own low-pass at each pixel's source,
        voted as the band is (``analogies.output_band``), so the patchwork's pieces do not add
        their local means there (the leakage: the Lee Perry-Smith temples' coarsest sub-band
        at 1.28 of the exemplar's); ``"copy"`` the patchwork as copied (before session 12).
    leakage_cutoffs : with ``below_cutoff="source"``, the sources' low-pass part is
        high-passed at this many cut-offs (``analogies.output_band``): its pieces put 1.2 to
        1.5 times the exemplar band's power at 1.5 to 3 cut-offs (the leakage), where the
        cut-off's high-pass leaves the band little; 3 by default (session 17), 0 keeps it
        (sessions 12 to 16).
    """

    alpha: float = 0.5
    kappa: float = 2.0
    scale: float = 4.0
    cutoff_um: float | None = None
    cutoff_floor_um: float | None = None
    levels: int | None = None
    window_coarsest: int = 5
    window_finest: int = 9
    pca: bool = True
    pca_dims: int | None = None
    passes: tuple[int, int, int] = (16, 2, 1)
    k: int = 2
    random_samples: int = 3
    seed: int = 0
    kcoh_max_points: int = 8000
    guide_remap: str = "spectrum"
    guide_signal: float = 0.5
    band_match: str = "subbands"
    occurrence: float = 0.0
    histogram: float = 0.0
    vote: str = "variance"
    vote_exponent: float = 0.7
    band_split_k: float = 1.0
    band_split: str = "restore"
    target_match: float = 5.0
    below_cutoff: str = "source"
    leakage_cutoffs: float = 3.0

    def __post_init__(self) -> None:
        if self.band_match not in BAND_MATCHES:
            raise ValueError(
                f"band_match must be one of {', '.join(BAND_MATCHES)}, got {self.band_match!r}"
            )
        if self.vote not in VOTES:
            raise ValueError(f"vote must be one of {', '.join(VOTES)}, got {self.vote!r}")
        if not 0.0 <= self.vote_exponent <= 1.0:
            raise ValueError(f"vote_exponent must be within [0, 1], got {self.vote_exponent!r}")
        if not 0.0 <= self.guide_signal <= 1.0:
            raise ValueError(f"guide_signal must be within [0, 1], got {self.guide_signal!r}")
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
        if self.cutoff_floor_um is not None and not self.cutoff_floor_um > 0:
            raise ValueError(f"cutoff_floor_um must be positive, got {self.cutoff_floor_um}")
        if self.band_split not in BAND_SPLITS:
            raise ValueError(
                f"band_split must be one of {', '.join(BAND_SPLITS)}, got {self.band_split!r}"
            )
        if self.below_cutoff not in BELOW_CUTOFF:
            raise ValueError(
                f"below_cutoff must be one of {', '.join(BELOW_CUTOFF)}, got {self.below_cutoff!r}"
            )
        if not (self.leakage_cutoffs == 0 or self.leakage_cutoffs >= 1):
            raise ValueError(
                f"leakage_cutoffs must be 0 (off) or at least 1, got {self.leakage_cutoffs!r}"
            )
        if not self.band_split_k > 0:
            raise ValueError(f"band_split_k must be positive, got {self.band_split_k}")
        if not self.occurrence >= 0:
            raise ValueError(f"occurrence must be >= 0, got {self.occurrence}")
        if not self.target_match >= 0:
            raise ValueError(f"target_match must be >= 0, got {self.target_match}")
        if not self.histogram >= 0:
            raise ValueError(f"histogram must be >= 0, got {self.histogram}")
        if self.k < 0 or self.random_samples < 0 or min(self.passes) < 1:
            raise ValueError("k and random_samples must be >= 0 and passes >= 1")

    @classmethod
    def from_mapping(cls, mapping: Mapping[str, Any] | None) -> SynthesisParams:
        """Parameters from a job's or request's parameter dict: its keys that are fields of
        ``SynthesisParams`` and whose values are not None (other keys, such as ``tile``, are
        ignored); the fields it leaves out keep their defaults."""
        names = {f.name for f in fields(cls)}
        return cls(**{k: v for k, v in (mapping or {}).items() if k in names and v is not None})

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


def with_params(pyr_params: SynthesisParams, **changes) -> SynthesisParams:
    return replace(pyr_params, **changes)
