"""What one measurement carries from phase to phase (:class:`Measurement`).

Filled in order by the phases of :mod:`services.measure.pipeline`: the frames (as captured,
then registered), the grey polarization-difference images, the rig calibration and the
specular layers of the current BRDF round, the fit, the diffuse normals and albedo, the
written normals and displacement, the single-scattering map, and what the report needs.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from services import brdf, brdf_fit, photometry
from services.measure.phases import PhaseProgress
from services.measure.plan import MeasurementPlan
from services.session import Session

__all__ = ["Measurement"]


@dataclass
class Measurement:
    sess: Session
    plan: MeasurementPlan
    tmp: Path  #: the temporary exemplar folder (renamed into place at the end)
    phases: PhaseProgress
    warnings: list[str] = field(default_factory=list)
    # frames: {file: float32 pixels} as captured (after phase motion only those still to be
    # registered or not moved: a moved frame's captured copy is dropped), and aligned onto
    # the reference
    frames: dict[str, np.ndarray] = field(default_factory=dict)
    aligned: dict[str, np.ndarray] = field(default_factory=dict)
    motion_report: dict[str, Any] = field(default_factory=lambda: {"compensated": False})
    # grey images (section 3.1): channel weights, polarization difference (over the sphere's
    # radiance: the rig model's units) and cross per condition
    weights: np.ndarray | None = None
    s_img: dict[str, np.ndarray] = field(default_factory=dict)
    c_img: dict[str, np.ndarray] = field(default_factory=dict)
    cross_full_rgb: np.ndarray | None = None
    s_point: np.ndarray | None = None  #: the flash's polarization difference (grey)
    point_mask: np.ndarray | None = None  #: pixels the BRDF fit may use (not clipped)
    # the BRDF rounds (sections 3.2-3.3 and 4)
    lobes: list[dict[str, float]] = field(default_factory=lambda: [dict(lobe) for lobe in brdf.DEFAULT_LOBES])
    cal: photometry.RigCalibration | None = None
    layers: photometry.SpecularLayers | None = None
    layer_pixels: np.ndarray | None = None  #: flat indices ``layers`` holds (None: the whole image)
    fit_pixels: np.ndarray | None = None  #: flat indices the BRDF fit uses (None: the whole image)
    response_curve: Any = None
    normal_noise: float | None = None
    fit: brdf_fit.BrdfFit | None = None
    fits: list[brdf_fit.BrdfFit] = field(default_factory=list)
    history: list[dict[str, Any]] = field(default_factory=list)
    fit_error: str | None = None
    # diffuse (section 3.4-3.5), normals and displacement (section 3.6), albedos (section 3.5)
    n_diff: np.ndarray | None = None
    rho_d: np.ndarray | None = None
    normals_raw: np.ndarray | None = None
    normals: np.ndarray | None = None
    disp: np.ndarray | None = None
    camera_model: dict[str, Any] | None = None
    spec_alb: np.ndarray | None = None
    ss_map: np.ndarray | None = None
    sc_used: float | str | None = None
    r_pp: np.ndarray | None = None  #: polarization-preserving full-on reflectance
    brdf_doc: dict[str, Any] | None = None

    @property
    def timer(self):
        return self.phases.timer

    @property
    def inputs_sha256(self) -> dict[str, str | None]:
        return {f.file: f.sha256 for f in self.sess.frames}
