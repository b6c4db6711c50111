"""Physically based simulation of a polarized capture rig (SPEC sections 4, 5 and 9).

Renders every capture condition of a session (full-on, spherical gradients and their
complements, the point-light flash pair, one light at a time) of a skin patch given as a
height map, in parallel, cross or no polarization, through a camera model, and writes the
session folder (``session.json`` and one EXR per frame) with its ground truth. The project's
exemplars and the measurement's accuracy tests come from here.

Image formation per pixel (view v = +z, orthographic; SPEC section 2 frames):

- **specular** surface reflection, polarization preserving: ``rho_s f_s(n, l, v) (n.l)`` with
  ``f_s`` the two-lobe Beckmann Cook-Torrance BRDF of ``services.brdf`` (Fresnel eta 1.33) on
  the height map's normal ``n``;
- **single scattering**, polarization preserving and slowly varying: ``rho_ss / pi (n.l)``;
- **subsurface** reflection, depolarized: Lambertian irradiance on a blurred normal ``n_b``,
  spread by a per-channel sum of two Gaussians (red scatters furthest), times
  ``rho_d / pi`` on exit.

Parallel polarization sees ``specular + single scattering + subsurface / 2``, cross sees
``subsurface / 2``, no polarizers see everything. Extended illumination is integrated over
each source (a uniform cap of ``solid_angle_sr``) or, for a continuous LED sphere, over the
whole sphere by Gauss-Laguerre quadrature in the Beckmann half-vector; both through tables
over the normal that are built once per rig and BRDF and interpolated per pixel. Point sources
(the flash, OLAT point lights) are evaluated exactly per pixel.

Units: images are radiance for unit light radiance (extended sources, the continuous sphere)
or unit irradiance at normal incidence (point sources). A written frame holds
``radiance * exposure_s * sensitivity`` in full-scale units (black 0, white 1) with the
camera's noise; ``services.session`` divides by ``exposure_s``, so with the default
sensitivity of 1 a loaded frame is radiance again. ``docs/simulation.md`` has the details.

Modules: ``optics`` (the BRDF and its tables over the normal), ``scene`` (normals from
``services.surfaces``, blurred normals, albedos, subsurface spread), ``frames`` (conditions,
their radiance), ``camera`` (exposure, noise), ``motion`` (subject translation), ``output``
(frame EXRs, ground truth, ``session.json``, ``truth.json``) and ``session``
(``simulate_session`` in named steps).

References
----------
.. [1] G. Graham et al., "Measurement-Based Synthesis of Facial Microgeometry", EG 2013.
.. [2] W.-C. Ma et al., "Rapid acquisition of specular and diffuse normal maps from polarized
       spherical gradient illumination", EGSR 2007 (gradient patterns, polarization).
.. [3] A. Ghosh et al., "Practical modeling and acquisition of layered facial reflectance",
       SIGGRAPH Asia 2008 (single scattering as a polarization-preserving term).
.. [4] H. W. Jensen et al., "A practical model for subsurface light transport", SIGGRAPH 2001;
       E. d'Eon et al., "Efficient rendering of human skin", EGSR 2007 (sum-of-Gaussians
       diffusion profiles, red widest).
.. [5] S. W. Hasinoff, "Photon, Poisson noise", Computer Vision: A Reference Guide, 2014
       (shot plus read noise model).
"""

from services.simulate.camera import CameraModel, apply_camera
from services.simulate.frames import (
    Condition,
    ConditionImage,
    capture_sequence,
    iter_conditions,
    render_conditions,
)
from services.simulate.motion import motion_offsets
from services.simulate.optics import DEFAULT_LOBES
from services.simulate.output import TRUTH_SCHEMA
from services.simulate.scene import SkinOptics, default_albedo_maps, normals_from_height
from services.simulate.session import (
    WHITE_STANDARD_REFLECTANCE,
    simulate_session,
    white_standard_record,
)

__all__ = [
    "DEFAULT_LOBES",
    "TRUTH_SCHEMA",
    "WHITE_STANDARD_REFLECTANCE",
    "CameraModel",
    "Condition",
    "ConditionImage",
    "SkinOptics",
    "apply_camera",
    "capture_sequence",
    "default_albedo_maps",
    "iter_conditions",
    "motion_offsets",
    "normals_from_height",
    "render_conditions",
    "simulate_session",
    "white_standard_record",
]
