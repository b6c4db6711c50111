"""What one correction pass does, shared by the NumPy solver and the OpenCL kernels.

``pass_config`` gives a pass its jump-flood distance (coarsest level only, halving from pass to
pass; Lefebvre & Hoppe 2005), its PatchMatch random-search radius and samples (Barnes et al.
2009) and the coherence factor of Hertzmann et al. 2001's rule ``d_coh <= d_app (1 + 2^(l - L)
kappa)`` (section 3.2), with l = 1..L from the coarsest level.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from services.synthesis.exemplar import ExemplarPyramid

__all__ = ["PassConfig", "pass_config"]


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
        j0 = 1 << max(0, math.floor(math.log2(max(1, max(domain_shape) // 4))))
        jump = max(1, j0 >> pass_)
        rs_radius = max(he, we)
        rs_samples = max(1, math.ceil(math.log2(max(he, we))))
    else:
        jump = 1
        rs_samples = prm.random_samples
        rs_radius = 1 << (rs_samples + 1) if rs_samples else 0
    coh = 1.0 + 2.0 ** ((level + 1) - L) * prm.kappa
    return PassConfig(level, L, pass_, jump, coh, rs_radius, rs_samples, prm.seed, prm.k, prm.pca)
