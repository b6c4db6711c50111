"""Motion compensation of a session's frames onto the full-on parallel frame (docs/measurement.md
section 2; the estimators are :mod:`services.motion`).

Every frame is compared with what the reference predicts for it under its own condition, and
moved only on strong evidence (:func:`services.motion.estimate_shift`'s gates):

- the cross-polarized full-on frame against the reference (the same lighting), in the channel
  combination without the surface reflection (:func:`services.motion.specular_free`); every
  other cross-polarized frame against the cross-polarized full-on frame under the frame's
  lighting, the shifts composed (:func:`register_frames`);
- complementary parallel pairs against the reference through the sum of their light;
- parallel gradient frames without complements and the flash frame, whose lighting no smooth
  factor predicts: in colour, against their own condition's cross-polarized frame without the
  surface reflection (phase ``motion``); grey frames later, against renderings of themselves
  from the current normals and albedos (:func:`register_by_rendering`, :func:`register_point`).

A frame whose shift cannot be estimated reliably keeps shift 0 and gets a warning; a shift
below the estimate's noise (or :data:`MIN_SHIFT_PX`) is none; shifts beyond
:data:`MAX_SHIFT_PX` pixels (or the plan's ``max_shift_px``) are refused whatever the frame
size.
"""

from __future__ import annotations

import math

import numpy as np

from services import brdf, motion
from services.measure.frames import StreamedFrame
from services.measure.images import fit_mask, grey
from services.measure.plan import MeasurementPlan
from services.progress import Progress
from services.session import Session

__all__ = ["CONSISTENCY_PX", "MAX_SHIFT_PX", "MIN_CORRELATION", "MIN_SHIFT_PX", "NOISE_FACTOR", "compensate",
           "register_by_rendering", "register_frames", "register_point"]

MAX_SHIFT_PX = motion.MAX_SHIFT_PX  # larger estimated shifts are registration failures, not subject motion
MIN_SHIFT_PX = motion.MIN_SHIFT_PX  # smaller ones are below the registration's accuracy: frames stay as captured
MIN_CORRELATION = motion.MIN_CORRELATION  # a frame must correlate this well with its prediction
NOISE_FACTOR = motion.NOISE_FACTOR  # shifts below this many standard errors are none
CONSISTENCY_PX = motion.CONSISTENCY_PX  # windows and pyramid levels must agree within this
RENDERED = "registered to a rendering of the frame"
NO_RENDERING = ("no like-with-like reference: a parallel gradient frame without its complement is registered "
                "to a rendering of itself, which needs the flash pair's BRDF rounds")


def thresholds(plan: MeasurementPlan) -> motion.Thresholds:
    """The gates for a plan (its ``max_shift_px``, the module's other thresholds)."""
    return motion.Thresholds(max_shift_px=plan.max_shift_px)


def compensate(m, progress: Progress) -> None:
    """Phase ``motion``: register the frames; note each frame's shift, correlation and status."""
    th = thresholds(m.plan)
    with m.timer("motion"):
        m.aligned, regs = register_frames(m.sess, m.frames, m.plan, progress, th, keep_captured=False)
    m.motion_report = {
        "compensated": True,
        "model": "translation",
        "thresholds": th.to_dict(),
        "frames": {k: _entry(r) for k, r in regs.items()},
    }
    _update_max(m.motion_report)
    for k, r in regs.items():
        _warn(m, k, r)


def register_frames(sess: Session, frames: dict[str, np.ndarray], plan: MeasurementPlan, progress: Progress,
                    th: motion.Thresholds | None = None, *, keep_captured: bool = True):
    """Frames aligned onto the reference and their registrations (gated; see the module).

    ``frames`` holds arrays or, for the frames not held (:mod:`services.measure.frames`),
    their :class:`~services.measure.frames.StreamedFrame`: registered from its motion
    summary, aligned as a streamed frame with its registration's shift.

    ``keep_captured=False``: a frame that is moved and not left for a later registration
    (status ``pending``) is dropped from ``frames`` and from the session's cache as soon as
    its aligned copy exists, so a session with subject motion holds one copy of each frame,
    not two (1.5 GB at full size)."""
    th = th or thresholds(plan)
    ref = sess.frame("full_on", "parallel") if plan.mode == "gradient" else None
    if ref is None:
        ref = next(f for f in sess.frames if f.polarization == "parallel")
    cref = sess.frame("full_on", "cross")
    cross = {f.file for f in sess.frames if f.polarization == "cross"}
    pairs = []
    if plan.complements and plan.mode == "gradient":
        pairs = [(sess.frame(f"gradient_{k}", "parallel").file, sess.frame(f"gradient_{k}_inv", "parallel").file)
                 for k in "xyz"]
    # Parallel gradient frames without complements and the flash frame are lit in a way no
    # smooth factor predicts: in colour, against their own condition's cross-polarized frame
    # without the surface reflection; grey frames later, against renderings of themselves.
    first = next(v for v in frames.values() if isinstance(v, np.ndarray))  # the full-on pair is held
    colour = first.ndim == 3 and first.shape[-1] >= 3
    own = []
    if plan.mode == "gradient" and not plan.complements:
        own += [f"gradient_{k}" for k in "xyz"]
    if plan.point:
        own.append("point")
    same, later, unregistered = {}, set(), set()
    for cond in own:
        par, cro = sess.frame(cond, "parallel").file, sess.frame(cond, "cross").file
        if colour:
            same[par] = cro
        elif cond == "point" or plan.point:
            later.add(par)
        else:
            unregistered.add(par)
    regs = motion.compensate_motion({k: v for k, v in frames.items() if k not in unregistered},
                                    reference=ref.file, cross_reference=cref.file if cref else None,
                                    cross=cross, pairs=pairs, same_condition=same, skip=later, thresholds=th,
                                    progress=progress)
    for k in unregistered | {k for k, r in regs.items() if r.status == "pending" and not plan.point}:
        regs[k] = motion.Registration(np.eye(2, 3), float("nan"), status="refused", reason=NO_RENDERING)
    regs = {k: regs[k] for k in frames if k in regs}  # the session's order
    aligned = {}
    for k in list(frames):
        if isinstance(frames[k], StreamedFrame):  # its shift is applied block by block when read
            aligned[k] = frames[k].aligned(regs[k].warp)
        else:
            aligned[k] = motion.warp_to_reference(frames[k], regs[k].warp)
        if not keep_captured and aligned[k] is not frames[k] and regs[k].status != "pending":
            del frames[k]
            sess.release(only={k})
    return aligned, regs


def _round(v, nd: int = 4):
    return None if v is None or not math.isfinite(v) else round(float(v), nd)


def _entry(reg: motion.Registration, method: str | None = None) -> dict:
    """A frame's line in ``report.json``'s ``motion.frames``."""
    out = {"shift_px": [round(reg.shift_px[0], 4), round(reg.shift_px[1], 4)],
           "correlation": _round(reg.correlation),
           "status": reg.status}
    if reg.estimate_px is not None:
        out["estimate_px"] = [round(reg.estimate_px[0], 4), round(reg.estimate_px[1], 4)]
    if reg.sigma_px is not None:
        out["sigma_px"] = _round(reg.sigma_px, 5)
    if reg.windows is not None:
        out["windows"] = reg.windows
    if method or reg.method:
        out["method"] = method or reg.method
    if reg.reason:
        out["reason"] = reg.reason
    for k, v in reg.details.items():
        out[k] = v
    return out


def _update_max(motion_report: dict) -> None:
    frames = motion_report.get("frames") or {}
    motion_report["max_shift_px"] = round(max((math.hypot(*v["shift_px"]) for v in frames.values()), default=0.0), 4)
    motion_report["applied"] = sorted(k for k, v in frames.items() if v["status"] == "applied")
    motion_report["refused"] = sorted(k for k, v in frames.items() if v["status"] == "refused")


def _warn(m, key: str, reg: motion.Registration) -> None:
    """One warning per refused frame (the flash frame is registered again each BRDF round: its
    latest registration decides)."""
    head = f"frame {key}: motion not estimated reliably"
    m.warnings[:] = [w for w in m.warnings if not w.startswith(head)]
    if reg.status == "refused":
        m.warnings.append(f"{head} ({reg.reason}); used as captured (shift 0)")


def _note_registration(m, key: str, reg: motion.Registration, method: str) -> None:
    if m.motion_report.get("frames") is None:
        return
    m.motion_report["frames"][key] = _entry(reg, method)
    _update_max(m.motion_report)
    _warn(m, key, reg)


def _pending(m, key: str) -> bool:
    entry = (m.motion_report.get("frames") or {}).get(key)
    return entry is not None and entry["status"] == "pending"


def register_by_rendering(m) -> None:
    """Register each parallel gradient frame (no complements) still pending (grey sessions) to
    its rendering: the specular and single-scattering layers under that pattern from the
    current estimate and the (already registered) cross-polarized frame of the same condition,
    as components whose weights are fitted to the frame
    (:class:`services.motion.ArrayPrediction`)."""
    sess, frames, al, layers, cal = m.sess, m.frames, m.aligned, m.layers, m.cal
    if not any(_pending(m, sess.frame(f"gradient_{k}", "parallel").file) for k in "xyz"):
        return
    th = thresholds(m.plan)
    fs = cal.forward(layers.normals, "specular")
    fd = cal.forward(layers.normals, "diffuse")
    for k, axis in enumerate("xyz"):
        par = sess.frame(f"gradient_{axis}", "parallel")
        cro = sess.frame(f"gradient_{axis}", "cross")
        if not _pending(m, par.file):
            continue
        spec = m.plan.radiance * layers.specular_albedo * 0.5 * (fs[..., 0] + fs[..., 1 + k])
        single = m.plan.radiance * layers.single_scatter_albedo * 0.5 * (fd[..., 0] + fd[..., 1 + k])
        pred = motion.ArrayPrediction(spec, single, grey(al[cro.file], m.weights))
        reg = motion.estimate_shift(grey(frames[par.file], m.weights), pred, thresholds=th, method=RENDERED)
        al[par.file] = motion.warp_to_reference(frames[par.file], reg.warp)
        _note_registration(m, par.file, reg, RENDERED)


class FlashPrediction(motion.Prediction):
    """The flash's parallel frame, rendered only where the estimator looks: its specular
    reflection under the current lobes and under :data:`BASIS_LOBES` (so a poor lobe estimate,
    as round 0's single lobe, does not bias the registration towards the flash), the single
    scattering, and the registered cross-polarized flash frame; the estimator fits their
    non-negative weights to the frame."""

    BASIS_LOBES = (0.05, 0.1, 0.2)

    def __init__(self, normals, specular_albedo, single_scatter_albedo, cross, *, light, view, lobes, eta,
                 irradiance):
        self.n = np.asarray(normals, np.float32)
        self.rho_s = np.asarray(specular_albedo, np.float32)
        self.rho_ss = np.asarray(single_scatter_albedo, np.float32)
        self.cross = np.asarray(cross, np.float32)
        self.shape = self.n.shape[:2]
        self.light = np.asarray(light, np.float64)
        self.view = np.asarray(view, np.float64)
        self.lobes = [dict(lb) for lb in lobes]
        self.eta = eta
        self.irradiance = float(irradiance)

    def _render(self, n, rho_s, rho_ss, cross) -> np.ndarray:
        n = np.asarray(n, np.float64)
        n = n / np.maximum(np.linalg.norm(n, axis=-1, keepdims=True), 1e-12)
        nl = np.maximum(n @ self.light, 0.0)
        e = self.irradiance
        comps = [e * rho_s * brdf.specular_two_lobe(n, self.light, self.view, self.lobes, eta=self.eta) * nl]
        comps += [e * rho_s * brdf.specular_two_lobe(n, self.light, self.view, [{"m": b, "weight": 1.0}],
                                                     eta=self.eta) * nl for b in self.BASIS_LOBES]
        comps += [e * rho_ss * nl / math.pi, np.asarray(cross, np.float64)]
        return np.stack(comps).astype(np.float64)

    def region(self, y0, y1, x0, x1):
        c = motion.crop_region
        n = np.stack([c(self.n[..., i], y0, y1, x0, x1) for i in range(3)], -1)
        return self._render(n, c(self.rho_s, y0, y1, x0, x1), c(self.rho_ss, y0, y1, x0, x1),
                            c(self.cross, y0, y1, x0, x1))

    def reduced(self, f):
        r = motion.block_mean
        n = np.stack([r(self.n[..., i], f) for i in range(3)], -1)
        return self._render(n, r(self.rho_s, f), r(self.rho_ss, f), r(self.cross, f))


def flash_rendered(m) -> bool:
    """Whether :func:`register_point` registers the flash to a rendering (it needs the whole
    image's layers then): a grey session, or the flash not registered in colour."""
    point_frame = m.sess.frame("point", "parallel")
    if point_frame is None:
        return False
    entry = (m.motion_report.get("frames") or {}).get(point_frame.file, {})
    return _pending(m, point_frame.file) or entry.get("method") == RENDERED


def register_point(m) -> np.ndarray:
    """Register the flash's parallel frame to a rendering of it from the current normals and
    albedos (the flash sits to one side of the camera, and its highlights shift the frame's
    apparent position by a pixel or more against any differently lit frame;
    :class:`FlashPrediction`); return the flash's grey polarization difference."""
    sess, al, layers, weights = m.sess, m.aligned, m.layers, m.weights
    point_frame = sess.frame("point", "parallel")
    cross_key = sess.frame("point", "cross").file
    if not (_pending(m, point_frame.file) or (m.motion_report.get("frames") or {}).get(point_frame.file, {}).get(
            "method") == RENDERED):
        return grey(al[point_frame.file], weights, al[cross_key])  # registered in colour (phase motion)
    pred = FlashPrediction(layers.normals, layers.specular_albedo, layers.single_scatter_albedo,
                           grey(al[cross_key], weights), light=point_frame.direction, view=m.plan.view_vector,
                           lobes=m.lobes, eta=m.plan.eta, irradiance=m.plan.flash_irradiance)
    raw = grey(m.frames[point_frame.file], weights)
    reg = motion.estimate_shift(raw, pred, thresholds=thresholds(m.plan), method=RENDERED)
    aligned = motion.warp_to_reference(m.frames[point_frame.file], reg.warp)
    al[point_frame.file] = aligned
    _note_registration(m, point_frame.file, reg, RENDERED)
    fit_mask(m)  # the border a shift filled with mirrored content stays out of the BRDF fit
    return grey(aligned, weights, al[cross_key])
