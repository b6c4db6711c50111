"""Microstructure synthesis (SPEC section 6): constrained Image Analogies, NumPy and OpenCL.

Graham et al. 2013 (section 5) after Hertzmann et al. 2001; see ``analogies`` for the
formulation. Modules, lowest first (each imports only those before it):

- ``pyramid``: the level plan (pitches, windows, passes); ``params``: ``SynthesisParams`` and
  the shared constants; ``rng``: the counter-based hash; ``pca``: PCA-reduced neighbourhoods;
  the band filter and the resampler are ``services.bands`` and ``services.resampling``;
- ``guide``: the scan's band and its remapping to A's spectrum and histogram;
- ``exemplar``: the prepared exemplar (A', A, features, k-coherence sets), its persistence;
- ``passes``: what one correction pass does; ``cl``: the OpenCL solver, projection and vote
  (kernels in ``kernels/*.cl``, device from ``services.opencl``);
- ``target``: the scan's features per level; ``matching``: source maps and the NumPy
  correction pass; ``bandmatch``: variance matching of the output band;
- ``analogies``: levels, domains, backends, the seam vote, ``synthesize``;
- ``tiles``: tile plan, per-tile synthesis and streamed stitching for 16K maps;
- ``face``: the face workflow (inputs, plan, tiles, composition, finish, report);
- ``jobs``: the face cut into units of work for a queue.

This package exports the public names of the solver (``analogies`` and the modules below it).
"""

from services.synthesis.analogies import (
    SynthesisResult,
    band_vote,
    crop_coords,
    grow_box,
    level_domains,
    low_margin_px,
    make_solver,
    output_band,
    render_band,
    render_band_on,
    resolve_backend,
    scan_lowpass_up,
    solve_levels,
    synthesize,
)
from services.synthesis.bandmatch import (
    apply_subband_gains,
    band_gain,
    exemplar_subband_std,
    subband_cov,
    subband_gains,
    subband_stats,
    subband_std_of,
    subbands,
)
from services.synthesis.exemplar import (
    ExemplarLevel,
    ExemplarPyramid,
    load_pyramid,
    prepare_exemplar,
    save_pyramid,
)
from services.synthesis.guide import (
    GuideMap,
    fit_guide_filter,
    guide_edges,
    guide_filter,
    guide_noise_gain,
    scan_band,
)
from services.synthesis.matching import (
    OFFS5,
    OFFS8,
    NumpySolver,
    correct_subpass_numpy,
    init_coords,
    target_features,
    upsample_coords,
)
from services.synthesis.params import (
    BAND_MARGIN_PX,
    BAND_MATCHES,
    BAND_SIGMAS_PX,
    GUIDE_BINS,
    GUIDE_MARGIN_PX,
    GUIDE_MIN_SIGNAL,
    GUIDE_QUANTILES,
    GUIDE_REMAPS,
    GUIDE_SIGMAS_PX,
    SUBPASSES,
    SynthesisParams,
    with_params,
)
from services.synthesis.passes import PassConfig, pass_config
from services.synthesis.pyramid import LevelPlan, plan_levels
from services.synthesis.rng import hash_u32, pass_key
from services.synthesis.target import TargetLevel, b_crop_box, b_margin, params_pca, target_level

__all__ = [
    "BAND_MARGIN_PX",
    "BAND_MATCHES",
    "BAND_SIGMAS_PX",
    "GUIDE_BINS",
    "GUIDE_MARGIN_PX",
    "GUIDE_MIN_SIGNAL",
    "GUIDE_QUANTILES",
    "GUIDE_REMAPS",
    "GUIDE_SIGMAS_PX",
    "OFFS5",
    "OFFS8",
    "SUBPASSES",
    "ExemplarLevel",
    "ExemplarPyramid",
    "GuideMap",
    "LevelPlan",
    "NumpySolver",
    "PassConfig",
    "SynthesisParams",
    "SynthesisResult",
    "TargetLevel",
    "apply_subband_gains",
    "b_crop_box",
    "b_margin",
    "band_gain",
    "band_vote",
    "correct_subpass_numpy",
    "crop_coords",
    "exemplar_subband_std",
    "fit_guide_filter",
    "grow_box",
    "guide_edges",
    "guide_filter",
    "guide_noise_gain",
    "hash_u32",
    "init_coords",
    "level_domains",
    "load_pyramid",
    "low_margin_px",
    "make_solver",
    "output_band",
    "params_pca",
    "pass_config",
    "pass_key",
    "plan_levels",
    "prepare_exemplar",
    "render_band",
    "render_band_on",
    "resolve_backend",
    "save_pyramid",
    "scan_band",
    "scan_lowpass_up",
    "solve_levels",
    "subband_cov",
    "subband_gains",
    "subband_stats",
    "subband_std_of",
    "subbands",
    "synthesize",
    "target_features",
    "target_level",
    "upsample_coords",
    "with_params",
]
