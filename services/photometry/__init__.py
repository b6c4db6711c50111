"""Photometric normals and albedos: spherical gradient illumination and photometric stereo.

Two families of estimators, both in the camera frame of SPEC section 2 (+x right, +y up, +z
towards the camera; light and view vectors point away from the surface):

- **Polarized spherical gradient illumination** (Ma et al. 2007). Under the gradient pattern
  ``P_k(w) = (1 + w_k) / 2`` and the full-on pattern ``P_c(w) = 1``, a lobe symmetric about a
  direction ``d`` reflects ``I_k / I_c = (1 + d_k) / 2``, so ``d = normalize(2 I_k - I_c)``
  (or ``normalize(I_k - I_k_inv)`` with the complement patterns ``(1 - w_k) / 2``). For the
  polarization-difference (specular) images ``d`` is the reflection vector ``r`` and the normal
  is the half vector ``normalize(r + v)``; for the cross-polarized (diffuse, Lambertian) images
  ``d`` is the normal itself.
- **Calibrated photometric stereo** (Woodham 1980) for one-light-at-a-time stacks: per pixel
  least squares ``I_i = rho (n . l_i)``; and a robust variant that drops each pixel's darkest
  (attached and cast shadows) and brightest (specular highlights) observations first.

A rig with few finite lights does not produce the continuous gradients the first family
assumes, and even a continuous sphere biases the centroid of a Cook-Torrance lobe (Fresnel,
shadowing, the half-vector Jacobian). :func:`calibrate_rig` removes both by a per-rig forward
model: it renders, for a grid of normals, the images a surface with the nominal two-lobe BRDF
(or a Lambertian one) gives under the rig's actual lights (each light a uniform cap of its solid
angle, weighted ``(1 + w_i,k) / 2`` by its centre direction ``w_i`` as SPEC section 4 says),
applies the same estimator, and inverts the resulting map from estimated to true normal per
pixel by Newton's method on the table. The same tables give the full-on response of a unit
albedo, which normalizes the specular and diffuse albedos, and the Lambertian layer that
:func:`separate_specular` takes out of the polarization difference (skin's single
scattering keeps polarization). ``docs/measurement.md`` has the details.

Modules: ``stereo`` (photometric stereo, OLAT to gradients), ``gradients`` (gradient
estimators, channel weights, integrable projection), ``calibration`` (the rig's forward tables
and their inversion), ``layers`` (specular/single-scattering separation, albedos), ``cl``
(the layered Newton solve as an OpenCL kernel, ``kernels/layered_newton.cl``), ``_common`` (grey, unit vectors, angular error). Every name is importable from
``services.photometry``.

Dtype policy: float32 images give float32 maps; anything else computes in float64.

References
----------
.. [1] W.-C. Ma, T. Hawkins, P. Peers, C.-F. Chabert, M. Weiss and P. Debevec, "Rapid
       acquisition of specular and diffuse normal maps from polarized spherical gradient
       illumination", EGSR 2007 (eqs. 3-9: gradients, reflection vector, half vector).
.. [2] R. J. Woodham, "Photometric method for determining surface orientation from multiple
       images", Optical Engineering 19(1), 1980.
.. [3] B. Shi et al., "A Benchmark Dataset and Evaluation for Non-Lambertian and Uncalibrated
       Photometric Stereo", CVPR 2016 (DiLiGenT; the least-squares baseline).
"""

from __future__ import annotations

from services.photometry._common import LUMA, angular_error_deg, normalize, to_grey
from services.photometry.calibration import (
    BLOCK_PIXELS,
    RigCalibration,
    calibrate_rig,
    specular_full_response,
    specular_response_curve,
    white_radiance,
)
from services.photometry.gradients import (
    channel_weights,
    diffuse_normals,
    gradient_vectors,
    integrable_normals,
    specular_normals,
)
from services.photometry.layers import (
    SpecularLayers,
    diffuse_albedo,
    separate_specular,
    specular_albedo,
)
from services.photometry.stereo import (
    olat_to_gradients,
    photometric_stereo,
    robust_photometric_stereo,
)

__all__ = [
    "BLOCK_PIXELS",
    "LUMA",
    "RigCalibration",
    "SpecularLayers",
    "angular_error_deg",
    "calibrate_rig",
    "channel_weights",
    "diffuse_albedo",
    "diffuse_normals",
    "gradient_vectors",
    "integrable_normals",
    "normalize",
    "olat_to_gradients",
    "photometric_stereo",
    "robust_photometric_stereo",
    "separate_specular",
    "specular_albedo",
    "specular_full_response",
    "specular_normals",
    "specular_response_curve",
    "to_grey",
    "white_radiance",
]
