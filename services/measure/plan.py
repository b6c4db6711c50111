"""The measurement plan: what a session allows and what was asked, decided before any pixel work.

:func:`plan_measurement` picks the estimator the frames allow (SPEC section 4's conditions):
polarized gradient illumination (``full_on`` and ``gradient_x/y/z``, parallel and cross, with
or without the complements ``gradient_k_inv``; Ma et al. 2007) or one light at a time (at least
three OLAT lights, each parallel and cross), and the optional point flash for the BRDF fit
(paper section 4). What is missing is an :class:`~services.errors.InvalidInput` naming it. The
plan also fixes the rig's forward model (its lights, the sphere's radiance, the flash's
irradiance), motion compensation on or off, the BRDF rounds, the camera model and the
radiometric calibration (:class:`Radiometry`: the camera's gain from the session's white
standard, which puts the albedos in reflectance units; docs/measurement.md section 3.5).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from services import motion, photometry
from services.errors import InvalidInput
from services.manifest import INTRINSICS_KEYS
from services.session import Light, Session, require

__all__ = ["ANALYSER_TRANSMISSION", "MIN_OLAT_LIGHTS", "UNPOLARIZED_NOTE", "MeasurementPlan", "Radiometry",
           "check_options", "plan_measurement", "radiometry"]

#: The fewest lights an OLAT session may have (photometric stereo solves three unknowns).
MIN_OLAT_LIGHTS = 3
#: Why an unpolarized session's exemplar has no specular layers (report.json, brdf.json).
UNPOLARIZED_NOTE = ("unpolarized session (polarization 'none'): specular and subsurface reflection cannot "
                    "be separated, so there is no specular albedo, no single-scattering albedo and no BRDF "
                    "fit; normals, displacement and diffuse albedo come from robust photometric stereo on the "
                    "unpolarized stack (they follow the subsurface-blurred shading, not the specular surface)")

OLAT_MOTION_NOTE = ("motion compensation skipped: one-light-at-a-time frames share too little "
                    "appearance to register reliably")


#: Light that an ideal linear analyser passes of depolarized light (a white standard's, the
#: subsurface light).
ANALYSER_TRANSMISSION = 0.5


@dataclass(frozen=True)
class Radiometry:
    """What the measured albedos are in: ``units`` ``"reflectance"`` (the session's white
    standard gave the camera's ``gain``; frames are divided by it) or ``"camera"`` (no
    calibration: gain 1, albedos are camera values relative to the rig's nominal light
    intensities). ``white_model`` is the model's full-on radiance of a unit white diffuser
    (:func:`services.photometry.white_radiance`), ``transmission`` the analyser's share of the
    standard's depolarized light."""

    units: str
    gain: tuple[float, ...] | None = None
    standard: dict[str, Any] | None = None
    white_model: tuple[float, float, float] | None = None
    transmission: float | None = None

    def record(self) -> dict[str, Any]:
        """``report.json``'s and ``brdf.json``'s ``radiometry``: the units and the calibration used."""
        if self.units == "camera":
            return {"units": "camera", "calibration": None,
                    "meaning": "no calibration.radiometric in session.json: albedos are camera values "
                               "(full scale per second) over the rig's nominal light intensities, not "
                               "reflectance"}
        return {"units": "reflectance", "calibration": self.standard,
                "gain": [round(g, 9) for g in self.gain],
                "white_model_radiance": [round(w, 9) for w in self.white_model],
                "analyser_transmission": self.transmission,
                "meaning": "gain = (white standard value / exposure_s) / (reflectance x analyser "
                           "transmission x white_model_radiance); frames are divided by it: diffuse albedo "
                           "is a fraction in 0..1, specular albedo the scale on the dielectric Fresnel "
                           "reflectance (1 = a clean skin surface)"}


def radiometry(sess: Session, lights: Sequence[Light] | None, radiance: float) -> Radiometry:
    """The camera's gain from the session's white standard (``calibration.radiometric``).

    The standard, Lambertian of reflectance ``r`` and facing the camera, shows under the full-on
    pattern the model radiance ``r t W`` (``W`` the full-on radiance of a unit white diffuser in
    the rig's light units, ``t`` the analyser's transmission of its depolarized light, 1/2; 1
    unpolarized), so ``gain = (value / exposure_s) / (r t W)`` per channel. Without a standard
    the gain is 1 and the units ``camera``.
    """
    std = sess.radiometric
    if std is None:
        return Radiometry("camera")
    white = photometry.white_radiance(lights, radiance=radiance)
    t = 1.0 if std.polarization == "none" else ANALYSER_TRANSMISSION
    denom = np.asarray(std.reflectance) * t * white
    if not np.all(denom > 0):
        raise InvalidInput(f"session {sess.root.name}: calibration.radiometric: the rig's lights give no "
                           "light on a white standard facing the camera (full-on radiance "
                           f"{[round(float(w), 6) for w in white]})")
    gain = std.level_per_s() / denom
    return Radiometry("reflectance", tuple(float(g) for g in gain), std.to_dict(),
                      tuple(float(w) for w in white), t)


@dataclass(frozen=True)
class MeasurementPlan:
    """Everything :func:`services.measure.process_session` decides before measuring."""

    #: "gradient", "olat" (polarized) or "unpolarized_olat" (photometric stereo only)
    mode: str
    #: The gradient images include complements: captured (gradient sessions), or synthesized
    #: from the OLAT frames (always, in OLAT sessions).
    complements: bool
    point: bool  #: a point (flash) pair is present: the BRDF is fitted
    compensate_motion: bool  #: register the frames (asked, more than one frame, not OLAT)
    motion_note: str | None  #: why motion compensation was asked for but skipped
    iterations: int  #: BRDF rounds after the single-lobe round 0
    integrable: bool  #: write the integrable projection of the specular normals
    eta: float
    sc_constant: float | str | None
    single_scatter_sigma_px: float
    lights: Sequence[Light] | None  #: the rig's lights; None: the continuous LED sphere
    radiance: float  #: the continuous sphere's radiance (the bundled rig's), else 1
    flash_irradiance: float  #: the flash's irradiance (frame, else bundled rig, else 1)
    view: tuple[float, float, float]
    unused_intrinsics: tuple[str, ...]  #: keys of ``camera.intrinsics`` beyond fx, fy, cx, cy
    #: motion compensation refuses estimated shifts beyond this many pixels (any frame size)
    max_shift_px: float = motion.MAX_SHIFT_PX
    #: image rows per block of the per-pixel stages (None: ``photometry.BLOCK_PIXELS`` pixels);
    #: bounds their memory, the outputs do not depend on it
    block_rows: int | None = None
    #: the albedos' units and the camera's gain (``calibration.radiometric``)
    radiometry: Radiometry = Radiometry("camera")

    def block_pixels(self, width: int) -> int:
        """Pixels per block of the per-pixel stages for frames ``width`` pixels wide."""
        if self.block_rows is None:
            return max(photometry.BLOCK_PIXELS // max(int(width), 1), 1) * max(int(width), 1)
        return int(self.block_rows) * max(int(width), 1)

    @property
    def polarized(self) -> bool:
        """Parallel and cross frames: the specular layers and the BRDF can be measured."""
        return self.mode != "unpolarized_olat"

    @property
    def brdf_rounds(self) -> int:
        """Rounds of (calibration, normals and albedos, BRDF fit): round 0 plus ``iterations``."""
        return self.iterations + (1 if self.point else 0)

    @property
    def view_vector(self) -> np.ndarray:
        return np.asarray(self.view)


def check_options(sc_constant: float | str | None, brdf_iterations: int, max_shift_px: float | None = None,
                  block_rows: int | None = None) -> None:
    """Refuse bad options (``ValueError``) before the session is read."""
    if block_rows is not None and (isinstance(block_rows, bool) or not isinstance(block_rows, int) or block_rows < 1):
        raise ValueError(f"block_rows must be an integer >= 1 or None, got {block_rows!r}")
    if max_shift_px is not None and (isinstance(max_shift_px, bool) or not isinstance(max_shift_px, (int, float))
                                     or not (math.isfinite(max_shift_px) and max_shift_px > 0)):
        raise ValueError(f"max_shift_px must be a finite number > 0, got {max_shift_px!r}")
    if isinstance(sc_constant, str) and sc_constant != "model":
        raise ValueError(f"sc_constant must be a number, 'model' or None, got {sc_constant!r}")
    if not isinstance(sc_constant, (str, type(None))) and not (
        isinstance(sc_constant, (int, float)) and math.isfinite(sc_constant) and sc_constant >= 0
    ):
        raise ValueError(f"sc_constant must be a finite number >= 0, 'model' or None, got {sc_constant!r}")
    if brdf_iterations < 1:
        raise ValueError(f"brdf_iterations must be >= 1, got {brdf_iterations}")


def plan_measurement(sess: Session, *, sc_constant: float | str | None, compensate_motion: bool,
                     brdf_iterations: int, integrable: bool, eta: float,
                     single_scatter_sigma_px: float, max_shift_px: float | None = None,
                     block_rows: int | None = None) -> MeasurementPlan:
    """The plan for ``sess``; raise InvalidInput for what the session lacks. ``max_shift_px``:
    the motion limit in pixels (default :data:`services.motion.MAX_SHIFT_PX`)."""
    check_options(sc_constant, brdf_iterations, max_shift_px, block_rows)
    frames = _frames(sess)
    olat = frames["mode"] in ("olat", "unpolarized_olat")
    lights = None if (sess.rig_kind == "led-sphere" and not sess.lights) else sess.lights
    bundled = _bundled_rig(sess)
    radiance = float(bundled.radiance) if (bundled is not None and lights is None) else 1.0
    flash = 1.0
    point_frame = sess.frame("point", "parallel") if frames["point"] else None
    if point_frame is not None:
        if point_frame.intensity is not None:
            flash = float(photometry.LUMA @ np.asarray(point_frame.intensity))
        elif bundled is not None and bundled.point_light is not None:
            flash = float(photometry.LUMA @ np.asarray(bundled.point_light.intensity))
    extra = sorted(set(sess.manifest["camera"].get("intrinsics") or {}) - set(INTRINSICS_KEYS))
    return MeasurementPlan(
        mode=frames["mode"], complements=frames["complements"] or olat, point=frames["point"],
        compensate_motion=bool(compensate_motion) and not olat and len({f.file for f in sess.frames}) > 1,
        motion_note=OLAT_MOTION_NOTE if (compensate_motion and olat) else None,
        iterations=int(brdf_iterations), integrable=integrable, eta=float(eta), sc_constant=sc_constant,
        single_scatter_sigma_px=float(single_scatter_sigma_px), lights=lights, radiance=radiance,
        flash_irradiance=flash, view=sess.view, unused_intrinsics=tuple(extra),
        max_shift_px=float(motion.MAX_SHIFT_PX if max_shift_px is None else max_shift_px), block_rows=block_rows,
        radiometry=radiometry(sess, lights, radiance))


def _bundled_rig(sess: Session):
    """The bundled rig file with the session's rig id, for the flash irradiance and the
    sphere's radiance (which ``session.json`` does not carry)."""
    from services import rigs

    for name in rigs.BUNDLED:
        try:
            rig = rigs.load_rig(name)
        except ValueError:
            continue
        if rig.id == sess.rig_id and rig.kind == sess.rig_kind:
            return rig
    return None


def _unpolarized_frames(sess: Session) -> dict[str, Any]:
    """An unpolarized session (every frame ``none``): one light at a time, at least
    :data:`MIN_OLAT_LIGHTS` lights, measured by robust photometric stereo."""
    olat = [f for f in sess.frames if f.condition == "olat"]
    other = sorted({f.condition for f in sess.frames if f.condition not in ("olat", "point")})
    if other or not olat:
        raise InvalidInput(
            f"session {sess.root.name}: unpolarized frames (polarization 'none') under "
            f"{', '.join(other) or 'no olat light'}: without polarization only one-light-at-a-time "
            "(olat) sessions are measured, by photometric stereo; gradient illumination needs "
            "parallel and cross frames")
    lights = {f.light for f in olat}
    if len(lights) < MIN_OLAT_LIGHTS:
        raise InvalidInput(f"session {sess.root.name}: missing condition: {len(lights)} olat lights, at "
                           f"least {MIN_OLAT_LIGHTS} needed")
    return {"mode": "unpolarized_olat", "complements": False, "point": False}


def _frames(sess: Session) -> dict[str, Any]:
    """Which estimator the session's frames allow; raise InvalidInput for what is missing."""
    pols = sess.polarizations
    if pols == {"none"}:
        return _unpolarized_frames(sess)
    for f in sess.frames:
        if f.polarization == "none":
            raise InvalidInput(f"frame {f.file}: polarization 'none' in a polarized session")
    has_grad = any(f.condition.startswith("gradient_") or f.condition == "full_on" for f in sess.frames)
    olat = [f for f in sess.frames if f.condition == "olat"]
    if has_grad or not olat:
        needed = [(c, p) for c in ("full_on", "gradient_x", "gradient_y", "gradient_z")
                  for p in ("parallel", "cross")]
        require(sess, needed)
        comps = all(sess.frame(f"gradient_{k}_inv", p) is not None for k in "xyz" for p in ("parallel", "cross"))
        partial = any(sess.frame(f"gradient_{k}_inv", p) is not None for k in "xyz" for p in ("parallel", "cross"))
        if partial and not comps:
            missing = [f"gradient_{k}_inv/{p}" for k in "xyz" for p in ("parallel", "cross")
                       if sess.frame(f"gradient_{k}_inv", p) is None]
            raise InvalidInput(f"session {sess.root.name}: missing condition: complement gradients are "
                               f"incomplete (no {', '.join(missing)})")
        mode = "gradient"
    else:
        par = {f.light for f in olat if f.polarization == "parallel"}
        cro = {f.light for f in olat if f.polarization == "cross"}
        if par != cro:
            odd = sorted(par ^ cro, key=str)
            raise InvalidInput(f"session {sess.root.name}: missing condition: olat light(s) {odd} have a "
                               "parallel or a cross frame but not both")
        if len(par) < MIN_OLAT_LIGHTS:
            raise InvalidInput(f"session {sess.root.name}: missing condition: {len(par)} olat lights, at "
                               f"least {MIN_OLAT_LIGHTS} needed")
        comps, mode = False, "olat"
    point = sess.frame("point", "parallel"), sess.frame("point", "cross")
    if (point[0] is None) != (point[1] is None):
        have = point[0] or point[1]
        raise InvalidInput(f"frame {have.file}: missing condition: the point flash needs both a parallel "
                           "and a cross frame")
    if point[0] is not None and point[1] is not None and point[0].direction != point[1].direction:
        raise InvalidInput(f"frame {point[1].file}: point direction differs from {point[0].file}'s")
    return {"mode": mode, "complements": comps, "point": point[0] is not None}
