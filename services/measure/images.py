"""Grey images per condition: polarization difference (specular plus single scattering) and
cross-polarized (subsurface), with inverse-shot-noise channel weights (docs/measurement.md
section 3.1); OLAT stacks are turned into gradient conditions; the flash's difference image
and the mask of its clipped pixels for the BRDF fit (section 4).
"""

from __future__ import annotations

import math

import numpy as np

from services import photometry
from services.measure.frames import StreamedFrame, rows
from services.measure.plan import MeasurementPlan
from services.progress import Progress
from services.session import Session

__all__ = ["fit_mask", "gradient_images", "grey", "polarization_images"]


#: Image rows per block of :func:`grey` (its temporaries are one block of the colour frames).
GREY_BLOCK_ROWS = 64


def grey(img: np.ndarray, weights: np.ndarray, minus: np.ndarray | None = None) -> np.ndarray:
    """``img @ weights`` (float32) for a colour image, the image itself for a grey one;
    ``(img - minus) @ weights`` with ``minus``. Computed in blocks of
    :data:`GREY_BLOCK_ROWS` rows into the one output (each pixel's value is that of the
    whole-image expression: the difference and the weighted sum are per pixel)."""
    if img.ndim != 3:
        return (img if minus is None else img - minus).astype(np.float32)
    w = weights if img.shape[-1] == len(weights) else np.full(img.shape[-1], 1.0 / img.shape[-1])
    w = w.astype(np.float32)
    out = np.empty(img.shape[:2], np.float32)
    for r in range(0, img.shape[0], GREY_BLOCK_ROWS):
        part = img[r:r + GREY_BLOCK_ROWS] if minus is None else img[r:r + GREY_BLOCK_ROWS] - minus[r:r + GREY_BLOCK_ROWS]
        out[r:r + GREY_BLOCK_ROWS] = part @ w
    return out


def gradient_images(sess: Session, al: dict[str, np.ndarray], plan: MeasurementPlan, weights: np.ndarray):
    """Grey polarization-difference images (over the sphere's radiance ``plan.radiance``) and
    cross images per condition (gradient sessions: made per block of rows, the frames not held
    read and registered per block, :mod:`services.measure.frames`), or synthesized from OLAT
    frames (with complements); and the cross-polarized full-on RGB."""
    out_s: dict[str, np.ndarray] = {}
    out_c: dict[str, np.ndarray] = {}
    if plan.mode == "gradient":
        conds = ["full_on", "gradient_x", "gradient_y", "gradient_z"]
        if plan.complements:
            conds += [f"gradient_{k}_inv" for k in "xyz"]
        h, w = sess.height, sess.width
        step = max(plan.block_pixels(w) // w, 1)
        for c in conds:  # block by block: a streamed frame is read and registered per block
            par, cro = al[sess.frame(c, "parallel").file], al[sess.frame(c, "cross").file]
            out_s[c], out_c[c] = np.empty((h, w), np.float32), np.empty((h, w), np.float32)
            for y0 in range(0, h, step):
                p, q = rows(par, y0, min(y0 + step, h)), rows(cro, y0, min(y0 + step, h))
                out_s[c][y0:y0 + len(p)] = grey(p, weights, q)
                out_c[c][y0:y0 + len(q)] = grey(q, weights)
            for a in (par, cro):
                if isinstance(a, StreamedFrame):
                    a.close()
        cross_full_rgb = al[sess.frame("full_on", "cross").file]
    else:
        par = sess.olat_frames("parallel")
        lights = [f.light for f in par]
        cro = [sess.frame("olat", "cross", light=i) for i in lights]
        dirs = np.array([f.direction for f in par])
        s_stack = np.stack([grey(al[p.file], weights, al[c.file]) for p, c in zip(par, cro)])
        c_stack = np.stack([grey(al[c.file], weights) for c in cro])
        out_s = photometry.olat_to_gradients(s_stack, dirs)
        out_c = photometry.olat_to_gradients(c_stack, dirs)
        cross_full_rgb = np.sum([al[c.file] for c in cro], axis=0)
    if plan.radiance != 1.0:  # the polarization differences in the rig model's radiance units, once
        for img in out_s.values():
            img /= plan.radiance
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
    m.s_point = grey(al[point_par.file], m.weights, al[point_cross.file])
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
