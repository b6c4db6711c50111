"""The BRDF rounds: rig calibration, specular normals and albedos, and the BRDF fit, alternated
(docs/measurement.md sections 3.2 and 4; the paper's two-lobe Beckmann fit, section 4).

The per-rig correction of the normals and the albedo's normalization use the lobes, and the fit
uses the normals: round 0 calibrates with the paper's forehead lobes and fits a single lobe;
rounds 1 to ``iterations`` calibrate with the latest lobes and fit two. Near-equal lobes are
weakly determined and the alternation can drift, so the round whose fit explains its data best
is kept and the normals are recomputed with its lobes. Motion compensation of the frames that
are registered to renderings of themselves happens inside the rounds (it needs the normals).
"""

from __future__ import annotations

from services import brdf_fit, photometry
from services.measure.images import gradient_images
from services.measure.layers import specular_layers
from services.measure.registration import register_by_rendering, register_point
from services.progress import Progress

__all__ = ["brdf_rounds", "calibrate", "fit_brdf", "specular_normals"]


def calibrate(m) -> None:
    """The rig's forward model with the current lobes (section 3.2)."""
    with m.timer("calibration"):
        m.cal = photometry.calibrate_rig(m.plan.lights, view=m.plan.view_vector, lobes=m.lobes, eta=m.plan.eta)


def specular_normals(m) -> None:
    """Specular normals, ``rho_s`` and ``rho_ss`` under the current calibration (section 3.3)."""
    with m.timer("specular"):
        m.layers = specular_layers(m, m.cal)


def fit_brdf(m, it: int) -> brdf_fit.BrdfFit | None:
    """Round ``it``'s fit (one lobe in round 0), or None when it failed (``m.fit_error``)."""
    with m.timer("brdf_fit"):
        if m.normal_noise is None:  # the normals' random error, for the errors-in-variables fit
            big_enough = min(m.layers.normals.shape[:2]) > 40
            m.normal_noise = brdf_fit.normal_noise_sigma(m.layers.normals) if big_enough else 0.0
        try:
            return brdf_fit.fit_brdf(
                m.s_point, m.layers.normals, m.layers.specular_albedo, light=m.sess.frame("point", "parallel").direction,
                view=m.plan.view_vector, irradiance=m.plan.flash_irradiance,
                single_scatter_albedo=m.layers.single_scatter_albedo, eta=m.plan.eta, mask=m.point_mask,
                albedo_response=m.response_curve, albedo_lobes=m.cal.lobes, single_lobe=(it == 0),
                normal_noise_rad=m.normal_noise)
        except ValueError as exc:
            m.fit_error = str(exc)
            return None


def brdf_rounds(m, progress: Progress) -> None:
    """Phase ``brdf``: the alternation, the choice of the best fit, the final normals."""
    plan = m.plan
    iterations = plan.iterations
    report = m.phases.report
    if plan.point:
        m.response_curve = photometry.specular_response_curve(plan.lights, view=plan.view_vector, eta=plan.eta)
    for it in range(plan.brdf_rounds):
        # Round 0 fits a single lobe to start the calibration from a lobe of about the right
        # width (the paper's forehead default sends narrower-lobed regions into a poor basin).
        base = 0.25 + 0.5 * it / (iterations + 1)
        report(base, f"normals and albedos (round {it + 1})")
        calibrate(m)
        specular_normals(m)
        if not plan.point:
            break
        if it == 0 and plan.compensate_motion:
            with m.timer("motion"):
                if plan.mode == "gradient" and not plan.complements:
                    register_by_rendering(m)
                    m.s_img, m.c_img, m.cross_full_rgb = gradient_images(m.sess, m.aligned, plan, m.weights)
                    m.layers = specular_layers(m, m.cal)
        if plan.compensate_motion:
            with m.timer("motion"):  # each round: the rendering uses the latest lobes
                m.s_point = register_point(m)
        report(base + 0.3 / (iterations + 1), f"fitting the BRDF (round {it + 1})")
        fit = fit_brdf(m, it)
        if fit is None:
            break
        m.history.append({"m1": round(fit.m1, 5), "m2": round(fit.m2, 5), "w": round(fit.w, 5),
                          "residual": round(fit.residual, 6), **({"single_lobe": True} if it == 0 else {})})
        if it > 0:
            m.fits.append(fit)
        lobes = m.lobes
        change = max(abs(fit.m1 - lobes[0]["m"]) / lobes[0]["m"], abs(fit.m2 - lobes[1]["m"]) / lobes[1]["m"],
                     abs(fit.w - lobes[0]["weight"]))
        m.lobes = fit.lobes
        if change < 0.003 and it > 1:
            break
    if m.fits:
        # Keep the fit that explains its data best; recompute the normals with its lobes.
        best_i = min(range(len(m.fits)), key=lambda i: m.fits[i].residual)
        m.fit = m.fits[best_i]
        m.history[best_i + 1]["chosen"] = True
        if m.lobes != m.fit.lobes or m.fit is m.fits[-1]:
            m.lobes = m.fit.lobes
            calibrate(m)
            specular_normals(m)
    if m.s_point is None:
        m.warnings.append("no point (flash) frames: brdf.json holds the default lobes, not a fit")
    elif not m.fits:
        m.warnings.append(f"BRDF fit failed ({m.fit_error}); brdf.json holds the default lobes")
