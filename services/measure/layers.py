"""Normals and albedos from the grey images (docs/measurement.md section 3).

- :func:`specular_layers`: specular normals, ``rho_s`` and the single-scattering layer: the
  layered model of the polarization-difference gradients with the rig's forward model
  (sections 3.2-3.3; Ma et al. 2007, Ghosh et al. 2008), or robust photometric stereo on the
  OLAT differences (section 3.4);
- :func:`diffuse` (phase ``diffuse``): diffuse normals from the cross-polarized gradients or
  OLAT stack, and the diffuse albedo (section 3.5);
- :func:`integrable` (phase ``normals``): the written normals, projected onto a height
  field's normals unless raw normals were asked for (section 3.6);
- :func:`albedos` (phase ``albedos``): the specular albedo map, and the single-scattering map
  by SPEC section 5's rule or the layered model (section 3.5).
"""

from __future__ import annotations

import math

import numpy as np

from services import brdf_fit, photometry
from services.measure.images import grey
from services.measure.plan import ANALYSER_TRANSMISSION
from services.progress import Progress

__all__ = ["ANALYSER_TRANSMISSION", "albedos", "diffuse", "integrable", "specular_layers"]


def specular_layers(m, cal: photometry.RigCalibration, pixels: np.ndarray | None = None) -> photometry.SpecularLayers:
    """Specular normals and albedos of the current images under calibration ``cal``; only at
    the flat indices ``pixels`` if given (gradient sessions; the maps are then 1-D)."""
    if m.plan.mode == "olat":
        return _olat_layers(m, cal)
    s_img = m.s_img  # in the rig model's radiance units
    grads = [s_img[f"gradient_{k}"] for k in "xyz"]
    comps = [s_img[f"gradient_{k}_inv"] for k in "xyz"] if m.plan.complements else None
    return photometry.separate_specular(s_img["full_on"], grads, complements=comps, calibration=cal,
                                        smooth_sigma_px=m.plan.single_scatter_sigma_px, pixels=pixels)


def _olat_layers(m, cal) -> photometry.SpecularLayers:
    """Specular layers of a one-light-at-a-time session.

    A few point lights sample a narrow specular lobe too sparsely for gradient estimates, but
    the polarization-difference images hold the single-scattering layer too, which is
    Lambertian on the surface normal: robust photometric stereo on them, with each pixel's
    brightest observations (its specular highlights) and darkest (shadows) left out, gives the
    normal and ``rho_ss``; ``rho_s`` then follows from the synthesized full-on image.
    """
    sess, al, weights = m.sess, m.aligned, m.weights
    par = sess.olat_frames("parallel")
    cro = [sess.frame("olat", "cross", light=f.light) for f in par]
    stack = np.stack([grey(al[p.file], weights, al[c.file]) for p, c in zip(par, cro)])
    dirs = np.array([p.direction for p in par])
    irr = []
    for p in par:
        light = sess.light_by_id(p.light)
        scale = light.solid_angle_sr if light is not None and light.solid_angle_sr > 0 else 1.0
        irr.append(scale * float(photometry.LUMA @ np.asarray(p.intensity or (1.0, 1.0, 1.0))))
    n, rho = photometry.robust_photometric_stereo(stack, dirs, intensities=np.asarray(irr),
                                                  dark_fraction=0.1, bright_fraction=0.4)
    rho_ss = np.maximum(rho, 0.0) * math.pi  # I = rho_ss / pi (n.l) E
    full = stack.sum(axis=0)
    fs_c = cal.full_response(n, "specular")
    fd_c = cal.full_response(n, "diffuse")
    rho_s = (full - rho_ss * fd_c) / np.maximum(fs_c, 1e-12)
    return photometry.SpecularLayers(n.astype(np.float32), rho_s.astype(np.float32),
                                     rho_ss.astype(np.float32), 1)


def unpolarized_stereo(m) -> None:
    """Normals and diffuse albedo of an unpolarized OLAT session (docs/measurement.md 3.4).

    Robust photometric stereo (Woodham 1980, rank-trimmed) on the colour stack, each frame
    over its light's irradiance (a point source's, or an extended one's ``intensity *
    solid_angle_sr``): the normals from the luma, ``rho`` per channel with the normal fixed and
    the same observations kept; ``I = rho_d / pi (n.l) E``, so ``rho_d = pi rho``. The
    brightest 20 % of each pixel's observations (the specular highlights) and the darkest 30 %
    (shadows) are left out; what remains is mostly subsurface light, whose shading follows the
    surface blurred by the scattering, so these normals are the diffuse normals."""
    sess = m.sess
    frames = sess.olat_frames("none")
    stack = np.stack([m.aligned[f.file] for f in frames])
    irr = []
    for f in frames:
        light = sess.light_by_id(f.light)
        scale = light.solid_angle_sr if light is not None and light.solid_angle_sr > 0 else 1.0
        irr.append(scale * np.asarray(f.intensity or (1.0, 1.0, 1.0), np.float64)[: stack.shape[-1]])
    n, rho = photometry.robust_photometric_stereo(stack, np.array([f.direction for f in frames]),
                                                  intensities=np.asarray(irr))
    m.n_diff = n.astype(np.float32)
    m.rho_d = (np.float32(math.pi) * rho).astype(np.float32)
    m.weights = np.ones(1) if stack.ndim == 3 or stack.shape[-1] == 1 else np.asarray(photometry.LUMA)


def diffuse(m, progress: Progress) -> None:
    """Phase ``diffuse``: diffuse normals and the diffuse albedo."""
    sess, plan, cal = m.sess, m.plan, m.cal
    with m.timer("diffuse"):
        if not plan.polarized:
            unpolarized_stereo(m)
            return
        if plan.mode == "olat":
            par = sess.olat_frames("parallel")
            cro = [sess.frame("olat", "cross", light=f.light) for f in par]
            c_stack = np.stack([grey(m.aligned[c.file], m.weights) for c in cro])
            inten = np.array([photometry.LUMA @ np.asarray(c.intensity or (1.0, 1.0, 1.0)) for c in cro])
            n_diff, _ = photometry.robust_photometric_stereo(
                c_stack, np.array([f.direction for f in cro]), intensities=inten)
        else:
            c_img = m.c_img
            d_comps = [c_img[f"gradient_{k}_inv"] for k in "xyz"] if plan.complements else None
            n_diff = photometry.diffuse_normals(c_img["full_on"], [c_img[f"gradient_{k}"] for k in "xyz"],
                                                complements=d_comps, calibration=cal)
        m.n_diff = n_diff
        cross = m.cross_full_rgb if plan.radiance == 1.0 else m.cross_full_rgb / plan.radiance  # x / 1 is x
        m.rho_d = photometry.diffuse_albedo(cross, n_diff, cal,
                                            transmission=ANALYSER_TRANSMISSION)


def integrable(m, progress: Progress) -> None:
    """Phase ``normals``: the normals to write (integrable projection unless raw ones were asked)."""
    # the specular normals; an unpolarized session has only photometric stereo's
    m.normals_raw = (m.layers.normals if m.plan.polarized else m.n_diff).astype(np.float32)
    with m.timer("integrable"):
        m.normals = photometry.integrable_normals(m.normals_raw) if m.plan.integrable else m.normals_raw


def _written_normals_albedo(m) -> np.ndarray:
    """``rho_s`` normalized with the normals the exemplar is written with.

    The layered separation (section 3.3) gives ``rho_s = (S_c - rho_ss A_d(n)) / A_s(n)`` at
    its per-pixel normal ``n``; ``normals.exr`` holds their integrable projection, which at
    steep tilts near the calibration's limit can differ by tens of degrees (0.13 to 0.55 % of a
    256^2 dome12 patch at realistic noise), and an albedo normalized at the other normal then
    does not go with the written one (docs/exemplar-check.md). The same expression at the
    written normal keeps ``specular_albedo.exr`` consistent with ``normals.exr``: a render of
    the two reproduces the full-on polarization difference. Per block of rows, per pixel."""
    cal, s_c, ss, n = m.cal, m.s_img["full_on"], m.layers.single_scatter_albedo, m.normals
    h, w = n.shape[:2]
    out = np.empty((h, w), np.float32)
    rows = max(int(cal.block_pixels) // max(w, 1), 1)
    for r in range(0, h, rows):
        nb = np.asarray(n[r:r + rows], np.float64)
        fs = cal.full_response(nb, "specular")
        fd = cal.full_response(nb, "diffuse")
        out[r:r + rows] = (np.asarray(s_c[r:r + rows], np.float64) - ss[r:r + rows] * fd) / np.maximum(fs, 1e-12)
    return out


def albedos(m, progress: Progress) -> None:
    """Phase ``albedos``: ``rho_s`` (clipped at 0) and the single-scattering map (SPEC section 5)."""
    plan, layers, cal = m.plan, m.layers, m.cal
    rho_s = _written_normals_albedo(m) if plan.mode == "gradient" and m.normals is not m.normals_raw \
        else layers.specular_albedo
    m.spec_alb = np.maximum(rho_s, 0.0).astype(np.float32)
    white = float(photometry.LUMA @ cal.white) if cal.white.size == 3 else float(np.mean(cal.white))
    m.r_pp = r_pp = m.s_img["full_on"] / max(white, 1e-12)
    if plan.sc_constant == "model":
        m.ss_map = layers.single_scatter_albedo.astype(np.float32)
        m.sc_used = "model"
        return
    m.ss_map, m.sc_used = brdf_fit.single_scatter_albedo(r_pp.astype(np.float32), constant=plan.sc_constant,
                                                         eta=plan.eta)
    clipped = float(np.mean(r_pp <= m.sc_used))
    if clipped > 0.5:
        m.warnings.append(
            f"single_scatter_albedo: the polarization-preserving reflectance is below the constant "
            f"{m.sc_used:.4f} on {100 * clipped:.0f}% of the patch (map clipped to 0); the layered model "
            f"estimates {float(layers.single_scatter_albedo.mean()):.4f} (use sc_constant='model')")
