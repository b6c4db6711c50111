"""Motion compensation of a session's frames onto the full-on parallel frame (docs/measurement.md
section 2; the registration itself is :mod:`services.motion`).

Cross-polarized frames and complementary parallel pairs are registered directly
(:func:`register_frames`); parallel gradient frames without complements and the flash frame,
whose lighting biases any registration to a differently lit frame, are registered later to
renderings of themselves from the current normals and albedos (:func:`register_by_rendering`,
:func:`register_point`). Shifts beyond :data:`MAX_SHIFT_PX` (or 5 % of the frame) are lost
tracking and are not applied; shifts below :data:`MIN_SHIFT_PX` are within the registration's
own error and are not applied either.
"""

from __future__ import annotations

import math

import numpy as np

from services import brdf, motion
from services.measure.images import grey
from services.measure.plan import MeasurementPlan
from services.progress import Progress
from services.session import Session

__all__ = ["MAX_SHIFT_PX", "MIN_SHIFT_PX", "compensate", "register_by_rendering", "register_frames",
           "register_point"]

MAX_SHIFT_PX = 8.0  # larger estimated shifts are registration failures, not subject motion
MIN_SHIFT_PX = 0.05  # smaller ones are below the registration's accuracy: frames stay as captured
RENDERED = "registered to a rendering of the frame"


def compensate(m, progress: Progress) -> None:
    """Phase ``motion``: register the frames; note each frame's shift and correlation."""
    with m.timer("motion"):
        rejected: list[str] = []
        m.aligned, regs = register_frames(m.sess, m.frames, m.plan, progress, rejected)
    for k in rejected:
        m.warnings.append(f"frame {k}: registration rejected (shift beyond {MAX_SHIFT_PX} px or 5% of the "
                          "frame); used as captured")
    m.motion_report = {
        "compensated": True,
        "model": "translation",
        "frames": {k: {"shift_px": [round(r.shift_px[0], 4), round(r.shift_px[1], 4)],
                       "correlation": None if not math.isfinite(r.correlation) else round(r.correlation, 4)}
                   for k, r in regs.items()},
    }
    shifts = [math.hypot(*r.shift_px) for r in regs.values()]
    m.motion_report["max_shift_px"] = round(max(shifts), 4)


def register_frames(sess: Session, frames: dict[str, np.ndarray], plan: MeasurementPlan, progress: Progress,
                    rejected: list[str]):
    """Frames aligned onto the reference and their registrations (``rejected``: lost tracking)."""
    ref = sess.frame("full_on", "parallel") if plan.mode == "gradient" else None
    if ref is None:
        ref = next(f for f in sess.frames if f.polarization == "parallel")
    cref = sess.frame("full_on", "cross")
    cross = {f.file for f in sess.frames if f.polarization == "cross"}
    pairs = []
    if plan.complements:
        pairs = [(sess.frame(f"gradient_{k}", "parallel").file, sess.frame(f"gradient_{k}_inv", "parallel").file)
                 for k in "xyz"]
    # Parallel gradient frames without complements are lit from one side, which biases any
    # registration to a differently lit frame: they start unmoved and are registered later
    # to renderings of themselves (register_by_rendering).
    later = set()
    if plan.mode == "gradient" and not plan.complements:
        later = {sess.frame(f"gradient_{k}", "parallel").file for k in "xyz"}
    if plan.point:
        later.add(sess.frame("point", "parallel").file)
    regs = motion.compensate_motion({k: v for k, v in frames.items() if k not in later}, reference=ref.file,
                                    cross_reference=cref.file if cref else None,
                                    cross=cross, pairs=pairs, progress=progress)
    for k in later:
        regs[k] = motion.Registration(np.eye(2, 3), float("nan"))
    limit = max(MAX_SHIFT_PX, 0.05 * max(sess.width, sess.height))
    regs = {k: _deadband(r) for k, r in regs.items()}
    for k, r in list(regs.items()):
        if math.hypot(*r.shift_px) > limit or not np.all(np.isfinite(r.warp)):
            # a registration that lost track (flat or very different frames): keep the frame
            regs[k] = motion.Registration(np.eye(2, 3), float("nan"))
            rejected.append(k)
    aligned = {k: (v if k == ref.file else motion.warp_to_reference(v, regs[k].warp)) for k, v in frames.items()}
    return aligned, regs


def _deadband(reg: motion.Registration) -> motion.Registration:
    """Shifts below MIN_SHIFT_PX are within the registration's own error (about 0.02 px on
    simulated frames): resampling a frame for them would only add that error."""
    if math.hypot(*reg.shift_px) < MIN_SHIFT_PX and np.allclose(reg.warp[:, :2], np.eye(2), atol=1e-9):
        return motion.Registration(np.eye(2, 3), reg.correlation)
    return reg


def _note_registration(motion_report: dict, key: str, reg, method: str) -> None:
    if motion_report.get("frames") is None:
        return
    motion_report["frames"][key] = {
        "shift_px": [round(reg.shift_px[0], 4), round(reg.shift_px[1], 4)],
        "correlation": None if not math.isfinite(reg.correlation) else round(reg.correlation, 4),
        "method": method}
    motion_report["max_shift_px"] = round(max(math.hypot(*v["shift_px"]) for v in motion_report["frames"].values()), 4)


def register_by_rendering(m) -> None:
    """Register each parallel gradient frame (no complements) to its rendering: the
    specular and single-scattering layers under that pattern from the current estimate plus
    the (already registered) cross-polarized frame of the same condition."""
    sess, frames, al, layers, cal = m.sess, m.frames, m.aligned, m.layers, m.cal
    fs = cal.forward(layers.normals, "specular")
    fd = cal.forward(layers.normals, "diffuse")
    for k, axis in enumerate("xyz"):
        par = sess.frame(f"gradient_{axis}", "parallel")
        cro = sess.frame(f"gradient_{axis}", "cross")
        pattern_s = 0.5 * (fs[..., 0] + fs[..., 1 + k])
        pattern_d = 0.5 * (fd[..., 0] + fd[..., 1 + k])
        pred_s = m.plan.radiance * (layers.specular_albedo * pattern_s + layers.single_scatter_albedo * pattern_d)
        pred = (pred_s + grey(al[cro.file], m.weights)).astype(np.float32)
        reg = _deadband(motion.register(grey(frames[par.file], m.weights), pred))
        al[par.file] = motion.warp_to_reference(frames[par.file], reg.warp)
        _note_registration(m.motion_report, par.file, reg, RENDERED)


def register_point(m) -> np.ndarray:
    """Register the flash's parallel frame to a rendering of it from the current normals and
    albedos (the flash sits to one side of the camera, and its highlights shift the frame's
    apparent position by a pixel or more against any differently lit frame); return the
    flash's grey polarization difference."""
    sess, al, layers, weights = m.sess, m.aligned, m.layers, m.weights
    point_frame = sess.frame("point", "parallel")
    n = layers.normals.astype(np.float64)
    lv = np.asarray(point_frame.direction, dtype=np.float64)
    nl = np.maximum(n @ lv, 0.0)
    spec = brdf.specular_two_lobe(n, lv, m.plan.view_vector, m.lobes, eta=m.plan.eta) * nl
    pred_s = m.plan.flash_irradiance * (layers.specular_albedo * spec + layers.single_scatter_albedo * nl / math.pi)
    cross_key = sess.frame("point", "cross").file
    cross = grey(al[cross_key], weights)
    pred = (pred_s + cross).astype(np.float32)
    raw = grey(m.frames[point_frame.file], weights)
    reg = _deadband(motion.register(raw, pred))
    aligned = motion.warp_to_reference(m.frames[point_frame.file], reg.warp)
    al[point_frame.file] = aligned
    _note_registration(m.motion_report, point_frame.file, reg, RENDERED)
    return grey(aligned - al[cross_key], weights)
