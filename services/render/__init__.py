"""Local shading of displacement maps: point-lit renders of patches and faces (issue 5).

A displacement map (float32 micrometres with its pixel pitch) is turned into normals at its
own resolution (SPEC section 2: ``dz/dx = -nx/nz``, ``dz/dy = -ny/nz``, +y towards row 0;
central differences, one-sided at the borders) and shaded with

- specular reflection, polarization preserving: ``rho_s`` times the two-lobe Beckmann
  Cook-Torrance BRDF of ``services.brdf`` (normalized D with m the RMS slope, exact dielectric
  Fresnel, Cook-Torrance shadowing-masking), per region where a region mask is given;
  ``rho_s = 1`` is a clean dielectric of index eta (the convention of ``services.simulate``);
- subsurface reflection, depolarized: a Lambertian lobe with the diffuse albedo on the
  diffuse normals (given, e.g. the scan's 4K normals, or the displacement's blurred by a
  Gaussian), coupled to the specular lobe so that it only receives what the specular lobe
  did not reflect (Kelemen and Szirmay-Kalos 2001);
- single scattering, polarization preserving: the same coupled Lambertian lobe on the
  specular normal with the single-scattering albedo.

The output is the reflected radiance for a light of unit irradiance at normal incidence,
linear HDR float32: ``parallel`` polarization (the default) sees specular + half the diffuse +
single scattering, ``cross`` half the diffuse, ``none`` everything. Lights: a distant light
by direction (default: a flash beside the camera, 8 degrees off the view) or a point light by
position (1/r^2 falloff). A light or view below the horizon (z <= 0) is a ValueError.

Energy: with ``a(mu)`` the specular lobe's directional albedo (tabulated once per lobe set),
light arriving at cosine ``mu_l`` is reflected as ``rho_s a(mu_l)`` (specular) plus
``(1 - rho_s a(mu_l)) (rho_d + rho_ss)`` (subsurface): never more than arrives for
``rho_s <= 1`` and ``rho_d + rho_ss <= 1`` (exactly when the diffuse normal is the specular
one; the test suite checks it by quadrature over views).

Large maps are shaded in tiles with a halo (the slope stencil and the diffuse blur see real
neighbours, so tiles have no seams) and averaged over ``factor x factor`` pixel blocks in
linear space (a box area filter) as they are made; memory stays bounded by the tile size.

Faces: ``services.render.face`` renders the scan's mesh with the synthesized maps in Mitsuba 3
(``render_face``, ``face_figures``: the paper's Figs. 8-10 and 12; docs/render.md). It is not
imported here: its figures use ``services.preview``, which uses this package.

Modules: ``lobes`` (lobe sets, the directional albedo table), ``geometry`` (vectors, normals;
slopes and border padding from ``services.surfaces``), ``inputs`` (maps read block by block),
``setup`` (options checked once, a tile's inputs), ``shade`` (the NumPy reference), ``cl``
(the same arithmetic in ``kernels/render.cl``, shading and averaging fused, on the device of
``services.opencl``), ``entry`` (``render``, ``render_downsampled``).

References
----------
.. [1] G. Graham et al., "Measurement-Based Synthesis of Facial Microgeometry", EG 2013.
.. [2] R. L. Cook and K. E. Torrance, "A Reflectance Model for Computer Graphics", ACM TOG
       1(1), 1982.
.. [3] B. Walter et al., "Microfacet Models for Refraction through Rough Surfaces", EGSR 2007.
.. [4] C. Kelemen and L. Szirmay-Kalos, "A Microfacet Based Coupled Specular-Matte BRDF Model
       with Importance Sampling", Eurographics 2001 short papers.
.. [5] A. Ghosh et al., "Practical Modeling and Acquisition of Layered Facial Reflectance",
       SIGGRAPH Asia 2008 (single scattering as a polarization-preserving term).
"""

from services.render.cl import opencl_available
from services.render.entry import render, render_downsampled
from services.render.geometry import normals_from_displacement
from services.render.lobes import _albedo_table, specular_directional_albedo  # noqa: F401
from services.render.setup import (
    DEFAULT_DIFFUSE_ALBEDO,
    DEFAULT_DIFFUSE_SIGMA_PX,
    DEFAULT_LIGHT,
    POLARIZATIONS,
)

__all__ = [
    "DEFAULT_DIFFUSE_ALBEDO",
    "DEFAULT_DIFFUSE_SIGMA_PX",
    "DEFAULT_LIGHT",
    "POLARIZATIONS",
    "normals_from_displacement",
    "opencl_available",
    "render",
    "render_downsampled",
    "specular_directional_albedo",
]
