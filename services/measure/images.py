"""Grey images per condition: polarization difference (specular plus single scattering) and
cross-polarized (subsurface), with inverse-shot-noise channel weights (docs/measurement.md
section 3.1); OLAT stacks are turned into gradient conditions; the flash's difference image
and the mask of its clipped pixels for the BRDF fit (section 4).
"""

from __future__ import annotations

import math

import numpy as np

from services import photometry
from services.measure.plan import MeasurementPlan
from services.progress import Progress
from services.session import Session

__all__ = ["fit_mask", "gradient_images", "grey", "polarization_images"]


def grey(img: np.ndarray, weights: np.ndarray) -> np.ndarray:
    """``img @ weights`` (float32) for a colour image, the image itself for a grey one."""
    if img.ndim == 3:
        w = weights if img.shape[-1] == len(weights) else np.full(img.shape[-1], 1.0 / img.shape[-1])
        return (img @ w.astype(np.float32)).astype(np.float32)
    return img.astype(np.float32)


def gradient_images(sess: Session, al: dict[str, np.ndarray], plan: MeasurementPlan, weights: np.ndarray):
    """Grey polarization-difference and cross images per condition (gradient sessions), or
    synthesized from OLAT frames (with complements); and the cross-polarized full-on RGB."""
    out_s: dict[str, np.ndarray] = {}
    out_c: dict[str, np.ndarray] = {}
    if plan.mode == "gradient":
        conds = ["full_on", "gradient_x", "gradient_y", "gradient_z"]
        if plan.complements:
            conds += [f"gradient_{k}_inv" for k in "xyz"]
        for c in conds:
            par, cro = al[sess.frame(c, "parallel").file], al[sess.frame(c, "cross").file]
            out_s[c] = grey(par - cro, weights)
            out_c[c] = grey(cro, weights)
        cross_full_rgb = al[sess.frame("full_on", "cross").file]
    else:
        par = sess.olat_frames("parallel")
        lights = [f.light for f in par]
        cro = [sess.frame("olat", "cross", light=i) for i in lights]
        dirs = np.array([f.direction for f in par])
        s_stack = np.stack([grey(al[p.file] - al[c.file], weights) for p, c in zip(par, cro)])
        c_stack = np.stack([grey(al[c.file], weights) for c in cro])
        out_s = photometry.olat_to_gradients(s_stack, dirs)
        out_c = photometry.olat_to_gradients(c_stack, dirs)
        cross_full_rgb = np.sum([al[c.file] for c in cro], axis=0)
    return out_s, out_c, cross_full_rgb


def polarization_images(m, progress: Progress) -> None:
    """Phase ``images``: channel weights from the reference pair, the grey images per
    condition, the flash's difference image and the mask of its clipped pixels."""
    sess, plan, al = m.sess, m.plan, m.aligned
    if plan.mode == "gradient":
        ref, cref = sess.frame("full_on", "parallel"), sess.frame("full_on", "cross")
    else:
        ref = sess.olat_frames("parallel")[0]
        cref = sess.frame("olat", "cross", light=ref.light)
    par_ref, cross_ref = al[ref.file], al[cref.file]
    if par_ref.ndim == 3 and par_ref.shape[-1] > 1:
        m.weights = photometry.channel_weights(par_ref, cross_ref)
    else:
        m.weights = np.ones(1)
    m.s_img, m.c_img, m.cross_full_rgb = gradient_images(sess, al, plan, m.weights)
    if not plan.point:
        return
    point_par, point_cross = sess.frame("point", "parallel"), sess.frame("point", "cross")
    m.s_point = grey(al[point_par.file] - al[point_cross.file], m.weights)
    fit_mask(m)


def fit_mask(m) -> None:
    """The pixels the BRDF fit may use (``m.point_mask``): not clipped at the white level in the
    flash frames (nor beside them, by the largest applied shift), and not within the largest
    applied shift (plus the interpolation's reach) of the border, where a shifted frame holds
    mirrored content. Recomputed when the flash frame is registered; one warning about the
    clipped pixels."""
    sess = m.sess
    point_par, point_cross = sess.frame("point", "parallel"), sess.frame("point", "cross")
    shift = float(m.motion_report.get("max_shift_px", 0.0) or 0.0)
    h, w = sess.height, sess.width
    bad = np.zeros((h, w), bool)
    clipped = [sess.saturated[f.file] for f in (point_par, point_cross) if f.file in sess.saturated]
    if clipped:
        import cv2

        grow = 2 * (math.ceil(shift) + 1) + 1
        bad = cv2.dilate(np.any(clipped, axis=0).astype(np.uint8), np.ones((grow, grow), np.uint8)) > 0
        note = "(or beside them) left out of the BRDF fit"
        m.warnings[:] = [x for x in m.warnings if not (x.startswith("point frames:") and note in x)]
        m.warnings.append(f"point frames: {100 * float(bad.mean()):.2f}% of pixels clipped at the white level {note}")
    if shift > 0:
        b = math.ceil(shift) + 4  # Lanczos-4 reads 4 pixels beyond the sample
        if 2 * b < min(h, w):
            edge = np.ones((h, w), bool)
            edge[b:h - b, b:w - b] = False
            bad = bad | edge
    m.point_mask = ~bad if bad.any() else None
