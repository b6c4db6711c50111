"""The scale claim of Graham et al. 2013, Table 2: microgeometry seen at a coarser pitch looks
like a wider specular lobe.

:func:`scale_claim` renders a microgeometry height map at the 16K-equivalent pitch with the
micro-scale lobes (point light beside the camera, specular only), views it 4x coarser (the
box average of :func:`services.render.render_downsampled`: the 4K view), and fits Beckmann
lobes to both appearances with :func:`services.brdf_fit.fit_brdf` on each scale's own normals.
``docs/render.md`` (section "The scale claim") has the figures.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import Any

import cv2
import numpy as np

from services import brdf_fit, preview
from services.render import DEFAULT_LIGHT, normals_from_displacement, render, render_downsampled

__all__ = ["FOREHEAD_LOBES", "PITCH_16K_UM", "TABLE1_LOBES", "scale_claim", "scale_claim_regions"]

FOREHEAD_LOBES = ({"m": 0.15, "weight": 0.88}, {"m": 0.05, "weight": 0.12})  # Table 1, forehead
PITCH_16K_UM = 20.0  # the 16K face of `microgeo bench render`
TABLE1_LOBES = {  # Graham et al. 2013, Table 1 (micro-scale lobes per region)
    "forehead": FOREHEAD_LOBES,
    "nose": ({"m": 0.100, "weight": 0.80}, {"m": 0.075, "weight": 0.20}),
    "cheek": ({"m": 0.150, "weight": 0.60}, {"m": 0.125, "weight": 0.40}),
    "chin": ({"m": 0.125, "weight": 0.90}, {"m": 0.100, "weight": 0.10}),
}


def _fit(image: np.ndarray, normals: np.ndarray, light, eta: float) -> dict[str, Any]:
    ones = np.ones(image.shape[:2])
    one = brdf_fit.fit_brdf(image, normals, ones, light=light, eta=eta, single_lobe=True)
    two = brdf_fit.fit_brdf(image, normals, ones, light=light, eta=eta)
    return {"single_lobe": {"m": round(float(one.m1), 5), "residual": float(one.residual)},
            "two_lobe": {"lobes": [{"m": round(float(two.m1), 5), "weight": round(float(two.w), 4)},
                                   {"m": round(float(two.m2), 5), "weight": round(1.0 - float(two.w), 4)}],
                         "residual": float(two.residual)}}


def scale_claim(
    height_um: np.ndarray | None = None,
    *,
    pixel_size_um: float = PITCH_16K_UM,
    factor: int = 4,
    lobes: Sequence[Mapping[str, float]] = FOREHEAD_LOBES,
    eta: float = 1.33,
    light: Sequence[float] = tuple(DEFAULT_LIGHT),
    size: int = 1024,
    region: str = "forehead",
    seed: int = 0,
) -> dict[str, Any]:
    """Fit single Beckmann lobes to a microgeometry patch's appearance at two pitches.

    Parameters
    ----------
    height_um : (H, W) heights at ``pixel_size_um`` (H, W multiples of ``factor``); None: a
        procedural ``region`` patch of ``size``^2 (``services.skin.generate_skin``, ``seed``).
    pixel_size_um : the fine (16K-equivalent) pitch.
    factor : the coarse view's reduction (4: 16K to 4K).
    lobes, eta : the micro-scale BRDF the fine render uses.
    light : direction of the distant flash (default 8 degrees off the lens).

    Returns
    -------
    dict: ``micro_lobes``; ``fine`` and ``coarse`` fits (``single_lobe`` m and a ``two_lobe``
    fit, each with its residual), fitted on each scale's own normals (the coarse one from the
    box-averaged heights); ``rms_slope`` at both pitches; ``predicted_coarse_lobes``
    (``m' = sqrt(m^2 + s^2)``, ``s^2`` the RMS slope the coarse view loses:
    ``services.preview.meso_scale_lobes``); ``widening`` (coarse over fine single-lobe m) and
    ``trend_holds`` (the coarse lobe wider, Table 2's trend).

    Notes
    -----
    The fine render is the renderer's specular term only (``rho_s`` 1, no diffuse or single
    scattering), so the fits see the lobe alone; the coarse image is the fine render's box
    average (the energy of sub-pixel highlights kept), compared with the coarse normals'
    half-angles. Cost: two renders of H W pixels and four fits, about 2 s at 1024^2.

    References
    ----------
    G. Graham et al., "Measurement-Based Synthesis of Facial Microgeometry", EG 2013, Table 2
    and section 6 (16K rendered and filtered to 4K).

    Examples
    --------
    >>> r = scale_claim(size=128)
    >>> r["trend_holds"]
    True
    """
    if int(factor) < 2:
        raise ValueError(f"factor must be an integer >= 2, got {factor!r}")
    factor = int(factor)
    if height_um is None:
        from services.skin import generate_skin

        height_um = generate_skin((int(size), int(size)), region=region, pixel_size_um=pixel_size_um, seed=seed)
    h = np.asarray(height_um, np.float32)
    if h.ndim != 2 or h.shape[0] % factor or h.shape[1] % factor or min(h.shape) < 8 * factor:
        raise ValueError(f"height_um must be 2-D with sides multiples of {factor} and >= {8 * factor}, "
                         f"got {h.shape}")
    brdf = {"lobes": [dict(lb) for lb in lobes], "eta": float(eta)}
    kw = {"pixel_size_um": float(pixel_size_um), "brdf": brdf, "light": tuple(light), "specular_albedo": 1.0,
          "diffuse_albedo": 0.0, "single_scatter_albedo": 0.0, "backend": "numpy"}
    fine = render(h, **kw)
    coarse = render_downsampled(h, factor=factor, **kw)
    h_c = cv2.resize(h, (h.shape[1] // factor, h.shape[0] // factor), interpolation=cv2.INTER_AREA)
    n_f = normals_from_displacement(h, pixel_size_um=pixel_size_um)
    n_c = normals_from_displacement(h_c, pixel_size_um=pixel_size_um * factor)
    l = np.asarray(light, np.float64) / np.linalg.norm(light)
    fit_f, fit_c = _fit(fine, n_f, l, eta), _fit(coarse, n_c, l, eta)
    s_f = preview.rms_slope(h, pixel_size_um=pixel_size_um)
    s_c = preview.rms_slope(h_c, pixel_size_um=pixel_size_um * factor)
    lost = math.sqrt(max(s_f**2 - s_c**2, 0.0))
    widening = fit_c["single_lobe"]["m"] / fit_f["single_lobe"]["m"]
    return {
        "micro_lobes": brdf["lobes"],
        "fine": {"pixel_size_um": float(pixel_size_um), "shape": list(h.shape), **fit_f},
        "coarse": {"pixel_size_um": float(pixel_size_um) * factor, "shape": list(h_c.shape), **fit_c},
        "rms_slope": {"fine": round(s_f, 5), "coarse": round(s_c, 5), "lost": round(lost, 5)},
        "predicted_coarse_lobes": [{"m": round(lb["m"], 5), "weight": lb["weight"]}
                                   for lb in preview.meso_scale_lobes(brdf["lobes"], lost)],
        "widening": round(widening, 4),
        "trend_holds": bool(widening > 1.0),
        "paper_trend": "Table 2: meso-scale (4K) lobes wider than micro-scale (16K) lobes",
    }


def scale_claim_regions(*, size: int = 1024, seed: int = 0, **kwargs: Any) -> dict[str, Any]:
    """:func:`scale_claim` for each region of Table 1 (its procedural patch and its lobes): the
    micro-scale single-lobe fit beside the 4K view's, per region, as Table 2 lists them."""
    rows = {}
    for region, lobes in TABLE1_LOBES.items():
        r = scale_claim(size=size, region=region, lobes=lobes, seed=seed, **kwargs)
        rows[region] = {"micro_lobes": r["micro_lobes"], "micro_single_m": r["fine"]["single_lobe"]["m"],
                        "view_4k_single_m": r["coarse"]["single_lobe"]["m"], "widening": r["widening"],
                        "rms_slope": r["rms_slope"], "predicted_coarse_lobes": r["predicted_coarse_lobes"],
                        "fine_two_lobe": r["fine"]["two_lobe"]["lobes"], "trend_holds": r["trend_holds"]}
    return {"size": size, "pixel_size_um": kwargs.get("pixel_size_um", PITCH_16K_UM),
            "factor": kwargs.get("factor", 4), "regions": rows,
            "trend_holds": all(v["trend_holds"] for v in rows.values()),
            "paper_trend": "Table 2: meso-scale (4K) lobes wider than micro-scale (16K) lobes"}
