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

import numpy as np

from services import brdf_fit, photometry
from services.measure.images import gradient_images
from services.measure.layers import specular_layers
from services.measure.registration import flash_rendered, register_by_rendering, register_point
from services.progress import Progress

__all__ = ["brdf_rounds", "calibrate", "fit_brdf", "specular_normals"]


def calibrate(m) -> None:
    """The rig's forward model with the current lobes (section 3.2)."""
    with m.timer("calibration"):
        m.cal = photometry.calibrate_rig(m.plan.lights, view=m.plan.view_vector, lobes=m.lobes, eta=m.plan.eta,
                                         block_pixels=m.plan.block_pixels(m.sess.width))


#: Above this many pixels the intermediate BRDF rounds solve the specular layers only on a
#: fixed random subset of this many (the fit bins at most ``max_pixels`` = 250 000 of them).
FIT_SUBSET_PIXELS = 500_000


def specular_normals(m, pixels=None) -> None:
    """Specular normals, ``rho_s`` and ``rho_ss`` under the current calibration (section 3.3),
    on the whole image or on the flat indices ``pixels`` (``m.layer_pixels``)."""
    with m.timer("specular"):
        m.layers = specular_layers(m, m.cal, pixels)
        m.layer_pixels = pixels


def fit_subset(m):
    """The flat indices the BRDF fit bins (None: the whole image): a fixed random subset of
    :data:`FIT_SUBSET_PIXELS` on large gradient sessions with a flash, where the fit's own
    subset is a small part of the image; the whole image where a rendering needs the full
    maps (grey sessions, or no complements: registration by rendering) or the session is
    small."""
    h, w, plan = m.sess.height, m.sess.width, m.plan
    if (plan.mode != "gradient" or not plan.point or h * w <= FIT_SUBSET_PIXELS
            or (plan.compensate_motion and (not plan.complements or flash_rendered(m)))):
        return None
    return np.sort(np.random.default_rng(0).choice(h * w, FIT_SUBSET_PIXELS, replace=False))


#: Above this many pixels the normals' noise is estimated on a central crop of this many.
NOISE_CROP_PIXELS = 2_000_000


def _noise_crop(h: int, w: int) -> tuple[slice, slice]:
    """The central crop of about :data:`NOISE_CROP_PIXELS` on which
    :func:`brdf_fit.normal_noise_sigma` estimates the normals' noise (the estimate is a mean
    over the patch; the crop bounds the integrable projection's memory)."""
    if h * w <= NOISE_CROP_PIXELS:
        return slice(0, h), slice(0, w)
    scale = (NOISE_CROP_PIXELS / (h * w)) ** 0.5
    ch, cw = min(max(int(h * scale), 64), h), min(max(int(w * scale), 64), w)
    y0, x0 = (h - ch) // 2, (w - cw) // 2
    return slice(y0, y0 + ch), slice(x0, x0 + cw)


def _crop_indices(h: int, w: int) -> np.ndarray:
    rows, cols = _noise_crop(h, w)
    return (np.arange(rows.start, rows.stop)[:, None] * w + np.arange(cols.start, cols.stop)).reshape(-1)


def round0_pixels(m):
    """What round 0 solves: the fit's subset and the noise crop (None: the whole image)."""
    if m.fit_pixels is None:
        return None
    h, w = m.sess.height, m.sess.width
    rows, cols = _noise_crop(h, w)
    if (rows.stop - rows.start) * (cols.stop - cols.start) >= h * w:
        return None
    return np.union1d(m.fit_pixels, _crop_indices(h, w))


def _on(a, pixels):
    """``a`` (H, W[, C]) at the flat indices ``pixels`` as a (1, P[, C]) image (None: ``a``)."""
    if a is None or pixels is None:
        return a
    a = np.asarray(a)
    return a.reshape((-1,) + a.shape[2:])[pixels][None]


def _layer(m, a, pixels):
    """A layer map ``a`` of ``m.layers`` at the flat indices ``pixels`` (a (1, P[, C]) image;
    None: the map as it is, which then covers the whole image)."""
    if pixels is None:
        return a
    if m.layer_pixels is None:
        return _on(a, pixels)
    return np.asarray(a)[np.searchsorted(m.layer_pixels, pixels)][None]


def fit_brdf(m, it: int) -> brdf_fit.BrdfFit | None:
    """Round ``it``'s fit (one lobe in round 0), or None when it failed (``m.fit_error``). On
    large sessions the fit sees the pixels of :func:`fit_subset` only."""
    with m.timer("brdf_fit"):
        lay, h, w = m.layers, m.sess.height, m.sess.width
        if m.normal_noise is None:  # the normals' random error, for the errors-in-variables fit
            rows, cols = _noise_crop(h, w)
            if m.layer_pixels is None:
                crop = lay.normals[rows, cols]
            else:
                crop = _layer(m, lay.normals, _crop_indices(h, w))[0].reshape(
                    rows.stop - rows.start, cols.stop - cols.start, 3)
            m.normal_noise = brdf_fit.normal_noise_sigma(crop) if min(crop.shape[:2]) > 40 else 0.0
        px = m.fit_pixels
        normals, rho_s, rho_ss = (_layer(m, a, px) for a in (lay.normals, lay.specular_albedo,
                                                             lay.single_scatter_albedo))
        try:
            return brdf_fit.fit_brdf(
                _on(m.s_point, px), normals, rho_s, light=m.sess.frame("point", "parallel").direction,
                view=m.plan.view_vector, irradiance=m.plan.flash_irradiance,
                single_scatter_albedo=rho_ss, eta=m.plan.eta, mask=_on(m.point_mask, px),
                albedo_response=m.response_curve, albedo_lobes=m.cal.lobes, single_lobe=(it == 0),
                normal_noise_rad=m.normal_noise)
        except ValueError as exc:
            m.fit_error = str(exc)
            return None


def release_frames(m) -> None:
    """Drop the colour frames the rest of the measurement does not read (the grey images of
    phase ``images`` hold what it needs): all but the cross-polarized full-on frame (the
    diffuse albedo) and the flash pair, in gradient sessions whose frames are not registered
    to renderings in the rounds. At full size this frees some 1.3 GB."""
    plan, sess = m.plan, m.sess
    if plan.mode != "gradient" or (plan.compensate_motion and (not plan.complements or flash_rendered(m))):
        return
    keep = {sess.frame("full_on", "cross").file}
    if plan.point:
        keep |= {sess.frame("point", "parallel").file, sess.frame("point", "cross").file}
    for d in (m.frames, m.aligned):
        for name in [k for k in d if k not in keep]:
            del d[name]
    sess.release(keep)


def brdf_rounds(m, progress: Progress) -> None:
    """Phase ``brdf``: the alternation, the choice of the best fit, the final normals."""
    plan = m.plan
    release_frames(m)
    m.fit_pixels = fit_subset(m)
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
        specular_normals(m, round0_pixels(m) if it == 0 else m.fit_pixels)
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
                          "residual": round(fit.residual, 6), **({"single_lobe": True} if it == 0 else {}),
                          **({"two_lobes_resolved": fit.resolution["resolved"]} if fit.resolution else {})})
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
    if m.layer_pixels is not None:  # the loop ended on a subset round: the whole image
        specular_normals(m)
    if m.s_point is None:
        m.warnings.append("no point (flash) frames: brdf.json holds the default lobes, not a fit")
    elif not m.fits:
        m.warnings.append(f"BRDF fit failed ({m.fit_error}); brdf.json holds the default lobes")
