"""Measurement of a skin patch: a capture session folder in, an exemplar folder out.

:func:`process_session` runs the whole of SPEC section 5 on a session of section 4, as named
phases (:data:`services.measure.pipeline.PHASES`) over one state object:

1. ``load``: read and validate the session (:mod:`services.session`: manifest, files, hashes,
   sizes, saturated and black frames) and decide the :class:`MeasurementPlan` (``plan``);
2. ``motion``: compensate subject motion, every frame onto the full-on parallel frame
   (``registration``, over :mod:`services.motion`);
3. ``images``: grey polarization-difference and cross images per condition (``images``);
4. ``brdf``: rounds of rig calibration, specular normals, specular albedo and the
   single-scattering layer from the polarization-difference gradients (Ma et al. 2007 with a
   per-rig forward model; ``layers``), and the two-lobe Beckmann BRDF fitted to the point-lit
   polarization difference (:mod:`services.brdf_fit`, paper section 4), alternated so that the
   normals' rig correction and the albedo's normalization use the fitted lobes (``rounds``);
5. ``diffuse``: diffuse normals from the cross-polarized gradients (or robust photometric
   stereo for one-light-at-a-time sessions) and the diffuse albedo; ``normals``: the
   integrable projection of the specular normals (``layers``);
6. ``integrate``: displacement by integrating the normals
   (:func:`services.integrate.integrate_normals`): orthographic, or perspective when the
   manifest gives ``camera.intrinsics`` (:func:`integrate_displacement`; ``displacement``);
7. ``albedos``: the specular and single-scattering albedo maps (``layers``);
8. ``write``: the exemplar folder: ``normals.exr``, ``diffuse_normals.exr``,
   ``displacement.exr``, ``specular_albedo.exr``, ``diffuse_albedo.exr``,
   ``single_scatter_albedo.exr``, ``brdf.json``, ``report.json`` and ``previews/``, written into
   a temporary folder beside the destination and renamed into place at the end, so a failure
   leaves nothing partial (``output``).

An unpolarized session (every frame ``none``: a PTM-style OLAT dome) skips phases 3, 4 and 7:
robust photometric stereo gives the normals and the diffuse albedo, and the exemplar holds
:data:`UNPOLARIZED_EXEMPLAR_FILES` (no specular or single-scattering albedo; ``brdf.json`` a
placeholder with ``"measured": false``). Albedos are in reflectance units when the session
carries its white standard (``calibration.radiometric``), else camera values
(``report.json``'s ``radiometry``).

``docs/measurement.md`` describes the method, its accuracy and its choices.
"""

from __future__ import annotations

from services.measure.displacement import (
    DISPLACEMENT_MEANING,
    integrate_displacement,
    working_distance_um,
)
from services.measure.layers import ANALYSER_TRANSMISSION
from services.measure.output import (
    EXEMPLAR_FILES,
    NOT_MEASURED_UNPOLARIZED,
    REPORT_SCHEMA,
    UNPOLARIZED_EXEMPLAR_FILES,
)
from services.measure.pipeline import PHASES, process_session
from services.measure.plan import MeasurementPlan, plan_measurement
from services.measure.registration import (
    CONSISTENCY_PX,
    MAX_SHIFT_PX,
    MIN_CORRELATION,
    MIN_SHIFT_PX,
    NOISE_FACTOR,
)

__all__ = [
    "ANALYSER_TRANSMISSION",
    "CONSISTENCY_PX",
    "DISPLACEMENT_MEANING",
    "EXEMPLAR_FILES",
    "MAX_SHIFT_PX",
    "MIN_CORRELATION",
    "MIN_SHIFT_PX",
    "NOISE_FACTOR",
    "NOT_MEASURED_UNPOLARIZED",
    "PHASES",
    "REPORT_SCHEMA",
    "UNPOLARIZED_EXEMPLAR_FILES",
    "MeasurementPlan",
    "integrate_displacement",
    "plan_measurement",
    "process_session",
    "working_distance_um",
]
