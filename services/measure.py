"""Measurement of a skin patch: a capture session folder in, an exemplar folder out.

:func:`process_session` runs the whole of SPEC section 5 on a session of section 4:

1. load and validate the session (:mod:`services.session`): manifest, files, hashes, sizes,
   saturated and black frames;
2. compensate subject motion (:mod:`services.motion`): every frame onto the full-on parallel
   frame;
3. specular normals, specular albedo and the single-scattering layer from the
   polarization-difference gradients (:mod:`services.photometry`, Ma et al. 2007 with a
   per-rig forward model); diffuse normals from the cross-polarized gradients (or robust
   photometric stereo for one-light-at-a-time sessions), diffuse albedo from the
   cross-polarized full-on frame;
4. the two-lobe Beckmann BRDF fitted to the point-lit polarization difference
   (:mod:`services.brdf_fit`), alternated with step 3 so that the normals' rig correction and
   the albedo's normalization use the fitted lobes;
5. displacement by integrating the specular normals (:func:`services.integrate.integrate_normals`):
   orthographic, or perspective when the manifest gives ``camera.intrinsics``
   (:func:`integrate_displacement`);
6. the exemplar folder: ``normals.exr``, ``diffuse_normals.exr``, ``displacement.exr``,
   ``specular_albedo.exr``, ``diffuse_albedo.exr``, ``single_scatter_albedo.exr``,
   ``brdf.json``, ``report.json`` and ``previews/``, written into a temporary folder beside
   the destination and renamed into place at the end, so a failure leaves nothing partial.

``docs/measurement.md`` describes the method, its accuracy and its choices.
"""

from __future__ import annotations

import json
import math
import os
import shutil
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

from services import brdf, brdf_fit, motion, photometry
from services.errors import InvalidInput
from services.files import sha256_file
from services.imageio import write_exr
from services.manifest import INTRINSICS_KEYS
from services.progress import Progress, scaled
from services.session import Session, load_session, require

REPORT_SCHEMA = "microgeo.exemplar-report/1"
EXEMPLAR_FILES = ("normals.exr", "diffuse_normals.exr", "displacement.exr", "specular_albedo.exr",
                  "diffuse_albedo.exr", "single_scatter_albedo.exr", "brdf.json", "report.json")
ANALYSER_TRANSMISSION = 0.5  # an ideal linear analyser passes half of depolarized light
MAX_SHIFT_PX = 8.0  # larger estimated shifts are registration failures, not subject motion
MIN_SHIFT_PX = 0.05  # smaller ones are below the registration's accuracy: frames stay as captured


class _Timer:
    def __init__(self) -> None:
        self.stages: dict[str, float] = {}

    def __call__(self, name: str):
        timer = self

        class _Stage:
            def __enter__(self):
                self.t0 = time.perf_counter()

            def __exit__(self, *exc):
                timer.stages[name] = round(timer.stages.get(name, 0.0) + time.perf_counter() - self.t0, 3)

        return _Stage()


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


def _grey(img: np.ndarray, weights: np.ndarray) -> np.ndarray:
    if img.ndim == 3:
        w = weights if img.shape[-1] == len(weights) else np.full(img.shape[-1], 1.0 / img.shape[-1])
        return (img @ w.astype(np.float32)).astype(np.float32)
    return img.astype(np.float32)


def _plan(sess: Session) -> dict[str, Any]:
    """Which estimator the session's frames allow; raise InvalidInput for what is missing."""
    pols = sess.polarizations
    if pols == {"none"}:
        raise InvalidInput(
            f"session {sess.root.name}: unpolarized frames (polarization 'none'): specular and "
            "subsurface reflection cannot be separated, so no exemplar can be measured; "
            "process-patch needs parallel and cross frames")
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
        if len(par) < 3:
            raise InvalidInput(f"session {sess.root.name}: missing condition: {len(par)} olat lights, at "
                               "least 3 needed")
        comps, mode = False, "olat"
    point = sess.frame("point", "parallel"), sess.frame("point", "cross")
    if (point[0] is None) != (point[1] is None):
        have = point[0] or point[1]
        raise InvalidInput(f"frame {have.file}: missing condition: the point flash needs both a parallel "
                           "and a cross frame")
    if point[0] is not None and point[1] is not None and point[0].direction != point[1].direction:
        raise InvalidInput(f"frame {point[1].file}: point direction differs from {point[0].file}'s")
    return {"mode": mode, "complements": comps, "point": point[0] is not None}


def _out_paths(out_dir: Path) -> Path:
    """Check the destination; return a fresh temporary folder beside it."""
    if out_dir.exists():
        if not out_dir.is_dir():
            raise InvalidInput(f"{out_dir}: exists and is not a folder")
        content = [p.name for p in out_dir.iterdir()]
        if content and not (out_dir / "report.json").is_file():
            raise InvalidInput(f"{out_dir}: exists and is not an exemplar folder (no report.json); "
                               "refusing to replace it")
    out_dir.parent.mkdir(parents=True, exist_ok=True)
    return Path(tempfile.mkdtemp(prefix=f".{out_dir.name}.", suffix=".partial", dir=out_dir.parent))


def _commit(tmp: Path, out_dir: Path) -> None:
    """Put ``tmp`` at ``out_dir``; an existing exemplar there is replaced."""
    if out_dir.exists():
        old = Path(tempfile.mkdtemp(prefix=f".{out_dir.name}.", suffix=".old", dir=out_dir.parent))
        old.rmdir()
        os.replace(out_dir, old)
        try:
            os.replace(tmp, out_dir)
        except BaseException:
            os.replace(old, out_dir)
            raise
        shutil.rmtree(old, ignore_errors=True)
    else:
        os.replace(tmp, out_dir)


def _register(sess: Session, frames: dict[str, np.ndarray], plan: dict, progress: Progress,
              rejected: list[str]):
    ref = sess.frame("full_on", "parallel") if plan["mode"] == "gradient" else None
    if ref is None:
        ref = next(f for f in sess.frames if f.polarization == "parallel")
    cref = sess.frame("full_on", "cross")
    cross = {f.file for f in sess.frames if f.polarization == "cross"}
    pairs = []
    if plan["complements"]:
        pairs = [(sess.frame(f"gradient_{k}", "parallel").file, sess.frame(f"gradient_{k}_inv", "parallel").file)
                 for k in "xyz"]
    # Parallel gradient frames without complements are lit from one side, which biases any
    # registration to a differently lit frame: they start unmoved and are registered later
    # to renderings of themselves (_register_by_rendering).
    later = set()
    if plan["mode"] == "gradient" and not plan["complements"]:
        later = {sess.frame(f"gradient_{k}", "parallel").file for k in "xyz"}
    if plan["point"]:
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


def _register_by_rendering(sess, frames, al, layers, cal, weights, motion_report, radiance):
    """Register each parallel gradient frame (no complements) to its rendering: the
    specular and single-scattering layers under that pattern from the current estimate plus
    the (already registered) cross-polarized frame of the same condition."""
    fs = cal.forward(layers.normals, "specular")
    fd = cal.forward(layers.normals, "diffuse")
    for k, axis in enumerate("xyz"):
        par = sess.frame(f"gradient_{axis}", "parallel")
        cro = sess.frame(f"gradient_{axis}", "cross")
        pattern_s = 0.5 * (fs[..., 0] + fs[..., 1 + k])
        pattern_d = 0.5 * (fd[..., 0] + fd[..., 1 + k])
        pred_s = radiance * (layers.specular_albedo * pattern_s + layers.single_scatter_albedo * pattern_d)
        pred = (pred_s + _grey(al[cro.file], weights)).astype(np.float32)
        reg = _deadband(motion.register(_grey(frames[par.file], weights), pred))
        al[par.file] = motion.warp_to_reference(frames[par.file], reg.warp)
        _note_registration(motion_report, par.file, reg, "registered to a rendering of the frame")


def _register_point(sess, frames, al, layers, lobes, point_frame, view, flash, eta, weights, motion_report):
    """Register the flash's parallel frame to a rendering of it from the current normals and
    albedos: the flash sits to one side of the camera, and its highlights shift the
    frame's apparent position by a pixel or more against any differently lit frame."""
    n = layers.normals.astype(np.float64)
    lv = np.asarray(point_frame.direction, dtype=np.float64)
    nl = np.maximum(n @ lv, 0.0)
    spec = brdf.specular_two_lobe(n, lv, view, lobes, eta=eta) * nl
    pred_s = flash * (layers.specular_albedo * spec + layers.single_scatter_albedo * nl / math.pi)
    cross_key = sess.frame("point", "cross").file
    cross = _grey(al[cross_key], weights)
    pred = (pred_s + cross).astype(np.float32)
    raw = _grey(frames[point_frame.file], weights)
    reg = _deadband(motion.register(raw, pred))
    aligned = motion.warp_to_reference(frames[point_frame.file], reg.warp)
    al[point_frame.file] = aligned
    _note_registration(motion_report, point_frame.file, reg, "registered to a rendering of the frame")
    return _grey(aligned - al[cross_key], weights)


def _olat_layers(sess: Session, al: dict, weights: np.ndarray, cal) -> photometry.SpecularLayers:
    """Specular layers of a one-light-at-a-time session.

    A few point lights sample a narrow specular lobe too sparsely for gradient estimates, but
    the polarization-difference images hold the single-scattering layer too, which is
    Lambertian on the surface normal: robust photometric stereo on them, with each pixel's
    brightest observations (its specular highlights) and darkest (shadows) left out, gives the
    normal and ``rho_ss``; ``rho_s`` then follows from the synthesized full-on image.
    """
    par = sess.olat_frames("parallel")
    cro = [sess.frame("olat", "cross", light=f.light) for f in par]
    stack = np.stack([_grey(al[p.file] - al[c.file], weights) for p, c in zip(par, cro)])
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


def _session_lights(sess: Session):
    return None if (sess.rig_kind == "led-sphere" and not sess.lights) else sess.lights


def process_session(
    session_dir: str | os.PathLike,
    out_dir: str | os.PathLike,
    *,
    progress: Progress | None = None,
    sc_constant: float | str | None = "model",
    compensate_motion: bool = True,
    brdf_iterations: int = 4,
    integrable: bool = True,
    eta: float = brdf.DEFAULT_ETA,
    single_scatter_sigma_px: float = 24.0,
    check_hashes: bool = True,
) -> dict[str, Any]:
    """Measure a capture session into an exemplar folder (SPEC section 5).

    Parameters
    ----------
    session_dir : path
        Folder with ``session.json`` and its frames.
    out_dir : path
        The exemplar folder to write. An existing exemplar folder there (one with a
        ``report.json``) is replaced at the end; any other non-empty folder is refused.
    progress : callable(fraction, message), optional
    sc_constant : float, "model" (default) or None
        What ``single_scatter_albedo.exr`` subtracts from the polarization-preserving full-on
        reflectance (SPEC section 5). The default is ``"model"``: SPEC's constant is the
        cosine-weighted hemispherical average, but towards a camera on the normal the specular
        part of the full-on reflectance is about F(0) = 0.02, so subtracting 0.066 leaves
        zero almost everywhere. None: the cosine-weighted hemispherical Fresnel average
        for ``eta`` (0.066 at 1.33); a number: that constant; ``"model"``: write instead the
        single-scattering albedo the layered gradient model separates (see
        :func:`services.photometry.separate_specular`). The value used is recorded in
        ``brdf.json`` and ``report.json``.
    compensate_motion : bool
        Register every frame to the full-on parallel frame first.
    brdf_iterations : int
        Rounds of (rig calibration with the current lobes, normals and albedos, BRDF fit).
    integrable : bool
        Write the specular normals projected onto a height field's normals
        (:func:`services.photometry.integrable_normals`): removes the noise that no surface
        has; False writes the per-pixel estimate.
    eta : float
        Relative index of refraction of the skin's surface (Fresnel).
    single_scatter_sigma_px : float
        Spatial pooling of the single-scattering estimate.
    check_hashes : bool
        Check each frame's SHA-256 against the manifest.

    Returns
    -------
    dict: the report written as ``report.json``.

    Raises
    ------
    InvalidInput
        A bad session (the message names the frame or field and the problem); nothing is
        left in ``out_dir``.
    """
    t_start = time.perf_counter()
    report_progress = progress or (lambda f, m="": None)
    if isinstance(sc_constant, str) and sc_constant != "model":
        raise ValueError(f"sc_constant must be a number, 'model' or None, got {sc_constant!r}")
    if not isinstance(sc_constant, (str, type(None))) and not (
        isinstance(sc_constant, (int, float)) and math.isfinite(sc_constant) and sc_constant >= 0
    ):
        raise ValueError(f"sc_constant must be a finite number >= 0, 'model' or None, got {sc_constant!r}")
    if brdf_iterations < 1:
        raise ValueError(f"brdf_iterations must be >= 1, got {brdf_iterations}")
    timer = _Timer()
    out_dir = Path(out_dir)
    report_progress(0.0, "reading the session")
    with timer("load"):
        sess = load_session(session_dir, check_hashes=check_hashes)
        plan = _plan(sess)
    tmp = _out_paths(out_dir)
    try:
        report = _measure(sess, plan, tmp, timer, report_progress, sc_constant=sc_constant,
                          compensate=compensate_motion, iterations=int(brdf_iterations),
                          integrable=integrable, eta=float(eta), ss_sigma=float(single_scatter_sigma_px))
        report["timings"] = {**timer.stages, "total": round(time.perf_counter() - t_start, 3)}  # seconds
        _write_json(tmp / "report.json", report)
        _commit(tmp, out_dir)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    report_progress(1.0, "done")
    return report


def _write_json(path: Path, data: Any) -> None:
    path.write_text(json.dumps(data, indent=2, allow_nan=False) + "\n", encoding="utf-8")


def _stats(values: np.ndarray) -> dict[str, float]:
    v = np.asarray(values, dtype=np.float64).ravel()
    return {"mean": float(v.mean()), "median": float(np.median(v)), "p90": float(np.percentile(v, 90)),
            "p99": float(np.percentile(v, 99)), "max": float(v.max())}


def _tilt_deg(n: np.ndarray) -> np.ndarray:
    return np.degrees(np.arccos(np.clip(n[..., 2], -1.0, 1.0)))


def _gradient_images(sess: Session, al: dict[str, np.ndarray], plan: dict, weights: np.ndarray):
    """Grey polarization-difference and cross images per condition (gradient sessions), or
    synthesized from OLAT frames."""
    out_s: dict[str, np.ndarray] = {}
    out_c: dict[str, np.ndarray] = {}
    if plan["mode"] == "gradient":
        conds = ["full_on", "gradient_x", "gradient_y", "gradient_z"]
        if plan["complements"]:
            conds += [f"gradient_{k}_inv" for k in "xyz"]
        for c in conds:
            par, cro = al[sess.frame(c, "parallel").file], al[sess.frame(c, "cross").file]
            out_s[c] = _grey(par - cro, weights)
            out_c[c] = _grey(cro, weights)
        cross_full_rgb = al[sess.frame("full_on", "cross").file]
    else:
        par = sess.olat_frames("parallel")
        lights = [f.light for f in par]
        cro = [sess.frame("olat", "cross", light=i) for i in lights]
        dirs = np.array([f.direction for f in par])
        s_stack = np.stack([_grey(al[p.file] - al[c.file], weights) for p, c in zip(par, cro)])
        c_stack = np.stack([_grey(al[c.file], weights) for c in cro])
        out_s = photometry.olat_to_gradients(s_stack, dirs)
        out_c = photometry.olat_to_gradients(c_stack, dirs)
        plan["complements"] = True
        cross_full_rgb = np.sum([al[c.file] for c in cro], axis=0)
    return out_s, out_c, cross_full_rgb


def _measure(sess: Session, plan: dict, tmp: Path, timer: _Timer, progress: Progress, *, sc_constant,
             compensate: bool, iterations: int, integrable: bool, eta: float, ss_sigma: float) -> dict:
    frames = {f.file: sess.pixels(f) for f in sess.frames}
    warnings: list[str] = []
    motion_report: dict[str, Any] = {"compensated": False}
    if compensate and plan["mode"] == "olat":
        warnings.append("motion compensation skipped: one-light-at-a-time frames share too little "
                        "appearance to register reliably")
        compensate = False
    if compensate and len(frames) > 1:
        progress(0.05, "compensating motion")
        with timer("motion"):
            rejected: list[str] = []
            al, regs = _register(sess, frames, plan, scaled(progress, 0.05, 0.25), rejected)
        for k in rejected:
            warnings.append(f"frame {k}: registration rejected (shift beyond {MAX_SHIFT_PX} px or 5% of the "
                            "frame); used as captured")
        motion_report = {
            "compensated": True,
            "model": "translation",
            "frames": {k: {"shift_px": [round(r.shift_px[0], 4), round(r.shift_px[1], 4)],
                           "correlation": None if not math.isfinite(r.correlation) else round(r.correlation, 4)}
                       for k, r in regs.items()},
        }
        shifts = [math.hypot(*r.shift_px) for r in regs.values()]
        motion_report["max_shift_px"] = round(max(shifts), 4)
    else:
        al = frames
    ref = sess.frame("full_on", "parallel") if plan["mode"] == "gradient" else sess.olat_frames("parallel")[0]
    cref = sess.frame("full_on", "cross") if plan["mode"] == "gradient" else sess.frame(
        "olat", "cross", light=ref.light)
    par_ref, cross_ref = al[ref.file], al[cref.file]
    if par_ref.ndim == 3 and par_ref.shape[-1] > 1:
        weights = photometry.channel_weights(par_ref, cross_ref)
    else:
        weights = np.ones(1)
    s_img, c_img, cross_full_rgb = _gradient_images(sess, al, plan, weights)
    lights = _session_lights(sess)
    bundled = _bundled_rig(sess)
    radiance = float(bundled.radiance) if (bundled is not None and lights is None) else 1.0
    comps = [s_img[f"gradient_{k}_inv"] for k in "xyz"] if plan["complements"] else None
    grads = [s_img[f"gradient_{k}"] for k in "xyz"]
    point_frame = sess.frame("point", "parallel") if plan["point"] else None
    s_point = None
    flash = 1.0
    if point_frame is not None:
        s_point = _grey(al[point_frame.file] - al[sess.frame("point", "cross").file], weights)
        if point_frame.intensity is not None:
            flash = float(photometry.LUMA @ np.asarray(point_frame.intensity))
        elif bundled is not None and bundled.point_light is not None:
            flash = float(photometry.LUMA @ np.asarray(bundled.point_light.intensity))
    view = np.asarray(sess.view)
    point_mask = None
    if point_frame is not None:
        clipped = [sess.saturated[f.file] for f in (point_frame, sess.frame("point", "cross"))
                   if f.file in sess.saturated]
        if clipped:
            import cv2

            bad = np.any(clipped, axis=0).astype(np.uint8)
            grow = 2 * (math.ceil(motion_report.get("max_shift_px", 0.0)) + 1) + 1
            bad = cv2.dilate(bad, np.ones((grow, grow), np.uint8)) > 0
            point_mask = ~bad
            warnings.append(f"point frames: {100 * float(bad.mean()):.2f}% of pixels clipped at the white level "
                            "(or beside them) left out of the BRDF fit")

    def specular(cal: photometry.RigCalibration) -> photometry.SpecularLayers:
        if plan["mode"] == "olat":
            return _olat_layers(sess, al, weights, cal)
        return photometry.separate_specular(
            s_img["full_on"] / radiance, [g / radiance for g in grads],
            complements=None if comps is None else [c / radiance for c in comps],
            calibration=cal, smooth_sigma_px=ss_sigma)

    lobes = [dict(lobe) for lobe in brdf.DEFAULT_LOBES]
    response_curve = photometry.specular_response_curve(lights, view=view, eta=eta) if s_point is not None else None
    fit = None
    history = []
    fit_error = None
    fits: list[brdf_fit.BrdfFit] = []
    normal_noise: float | None = None
    for it in range(iterations + (1 if s_point is not None else 0)):
        # Round 0 fits a single lobe to start the calibration from a lobe of about the right
        # width (the paper's forehead default sends narrower-lobed regions into a poor basin).
        base = 0.25 + 0.5 * it / (iterations + 1)
        progress(base, f"normals and albedos (round {it + 1})")
        with timer("calibration"):
            cal = photometry.calibrate_rig(lights, view=view, lobes=lobes, eta=eta)
        with timer("specular"):
            layers = specular(cal)
        if s_point is None:
            break
        if it == 0 and compensate and len(frames) > 1:
            with timer("motion"):
                if plan["mode"] == "gradient" and not plan["complements"]:
                    _register_by_rendering(sess, frames, al, layers, cal, weights, motion_report, radiance)
                    s_img, c_img, cross_full_rgb = _gradient_images(sess, al, plan, weights)
                    grads = [s_img[f"gradient_{k}"] for k in "xyz"]
                    layers = specular(cal)
        if compensate and len(frames) > 1:
            with timer("motion"):  # each round: the rendering uses the latest lobes
                s_point = _register_point(sess, frames, al, layers, lobes, point_frame, view, flash, eta,
                                          weights, motion_report)
        progress(base + 0.3 / (iterations + 1), f"fitting the BRDF (round {it + 1})")
        with timer("brdf_fit"):
            if normal_noise is None:  # the normals' random error, for the errors-in-variables fit
                big_enough = min(layers.normals.shape[:2]) > 40
                normal_noise = brdf_fit.normal_noise_sigma(layers.normals) if big_enough else 0.0
            try:
                fit = brdf_fit.fit_brdf(
                    s_point, layers.normals, layers.specular_albedo, light=point_frame.direction, view=view,
                    irradiance=flash, single_scatter_albedo=layers.single_scatter_albedo, eta=eta,
                    mask=point_mask,
                    albedo_response=response_curve,
                    albedo_lobes=cal.lobes, single_lobe=(it == 0), normal_noise_rad=normal_noise)
            except ValueError as exc:
                fit_error = str(exc)
                break
        history.append({"m1": round(fit.m1, 5), "m2": round(fit.m2, 5), "w": round(fit.w, 5),
                        "residual": round(fit.residual, 6), **({"single_lobe": True} if it == 0 else {})})
        if it > 0:
            fits.append(fit)
        change = max(abs(fit.m1 - lobes[0]["m"]) / lobes[0]["m"], abs(fit.m2 - lobes[1]["m"]) / lobes[1]["m"],
                     abs(fit.w - lobes[0]["weight"]))
        lobes = fit.lobes
        if change < 0.003 and it > 1:
            break
    if not fits:
        fit = None
    else:
        # The rounds alternate calibration and fit; near-equal lobes are weakly determined and
        # the alternation can drift. Keep the fit that explains its data best.
        best_i = min(range(len(fits)), key=lambda i: fits[i].residual)
        fit = fits[best_i]
        history[best_i + 1]["chosen"] = True
        if lobes != fit.lobes or fit is fits[-1]:
            lobes = fit.lobes
            with timer("calibration"):
                cal = photometry.calibrate_rig(lights, view=view, lobes=lobes, eta=eta)
            with timer("specular"):
                layers = specular(cal)
    if s_point is None:
        warnings.append("no point (flash) frames: brdf.json holds the default lobes, not a fit")
    elif not fits:
        warnings.append(f"BRDF fit failed ({fit_error}); brdf.json holds the default lobes")

    progress(0.78, "diffuse normals and albedo")
    with timer("diffuse"):
        if plan["mode"] == "olat":
            par = sess.olat_frames("parallel")
            cro = [sess.frame("olat", "cross", light=f.light) for f in par]
            c_stack = np.stack([_grey(al[c.file], weights) for c in cro])
            inten = np.array([photometry.LUMA @ np.asarray(c.intensity or (1.0, 1.0, 1.0)) for c in cro])
            n_diff, _ = photometry.robust_photometric_stereo(
                c_stack, np.array([f.direction for f in cro]), intensities=inten)
        else:
            d_comps = [c_img[f"gradient_{k}_inv"] for k in "xyz"] if plan["complements"] else None
            n_diff = photometry.diffuse_normals(c_img["full_on"], [c_img[f"gradient_{k}"] for k in "xyz"],
                                                complements=d_comps, calibration=cal)
        rho_d = photometry.diffuse_albedo(cross_full_rgb / radiance, n_diff, cal,
                                          transmission=ANALYSER_TRANSMISSION)
    normals_raw = layers.normals.astype(np.float32)
    with timer("integrable"):
        normals = photometry.integrable_normals(normals_raw) if integrable else normals_raw
    progress(0.82, "integrating the displacement")
    with timer("integrate"):
        disp, camera_model = integrate_displacement(sess, normals, scaled(progress, 0.82, 0.9))
    extra = sorted(set(sess.manifest["camera"].get("intrinsics") or {}) - set(INTRINSICS_KEYS))
    if extra:
        warnings.append(f"camera.intrinsics: {', '.join(extra)} not used (only the pinhole fx, fy, cx, cy)")
    white = float(photometry.LUMA @ cal.white) if cal.white.size == 3 else float(np.mean(cal.white))
    r_pp = s_img["full_on"] / radiance / max(white, 1e-12)
    if sc_constant == "model":
        ss_map = layers.single_scatter_albedo.astype(np.float32)
        sc_used: float | str = "model"
    else:
        ss_map, sc_used = brdf_fit.single_scatter_albedo(r_pp.astype(np.float32), constant=sc_constant, eta=eta)
        clipped = float(np.mean(r_pp <= sc_used))
        if clipped > 0.5:
            warnings.append(
                f"single_scatter_albedo: the polarization-preserving reflectance is below the constant "
                f"{sc_used:.4f} on {100 * clipped:.0f}% of the patch (map clipped to 0); the layered model "
                f"estimates {float(layers.single_scatter_albedo.mean()):.4f} (use sc_constant='model')")

    progress(0.9, "writing the exemplar")
    with timer("write"):
        inputs = {f.file: f.sha256 for f in sess.frames}
        source = json.dumps({"generator": "microgeo.measure", "session": sess.manifest.get("client_session_id"),
                             "rig": sess.rig_id, "inputs_sha256": inputs}, separators=(",", ":"))
        px = sess.pixel_size_um
        spec_alb = np.maximum(layers.specular_albedo, 0.0).astype(np.float32)
        maps = {
            "normals.exr": (normals, "normal", None),
            "diffuse_normals.exr": (n_diff.astype(np.float32), "normal", None),
            "displacement.exr": (disp.astype(np.float32), "displacement", "um"),
            "specular_albedo.exr": (spec_alb, "specular_albedo", "reflectance"),
            "diffuse_albedo.exr": (np.maximum(rho_d, 0.0).astype(np.float32), "diffuse_albedo", "reflectance"),
            "single_scatter_albedo.exr": (ss_map.astype(np.float32), "single_scatter_albedo", "reflectance"),
        }
        for name, (pixels, kind, units) in maps.items():
            write_exr(tmp / name, pixels, kind=kind, pixel_size_um=px, units=units, source=source)
        used_lobes = fit.lobes if fit is not None else [dict(lobe) for lobe in brdf.DEFAULT_LOBES]
        brdf_doc: dict[str, Any] = {
            "lobes": [{"m": round(lb["m"], 6), "weight": round(lb["weight"], 6)} for lb in used_lobes],
            "eta": eta,
            "residual": None if fit is None else round(fit.residual, 6),
            "fitted": fit is not None,
            "single_scatter_constant": sc_used,
            "tabulated": brdf.tabulate_lobe(used_lobes, n_theta=90),
        }
        if fit is not None:
            brdf_doc["confidence"] = {"sigma": {k: round(v, 6) for k, v in fit.sigma.items()},
                                      "relative": {k: round(v, 5) for k, v in fit.confidence().items()}}
            brdf_doc["measured"] = fit.table
            brdf_doc["pixels"] = fit.n_pixels
            brdf_doc["theta_h_max_deg"] = fit.theta_max_deg
            brdf_doc["single_scatter_scale"] = round(fit.single_scatter_scale, 5)
            brdf_doc["normal_noise_deg"] = round(math.degrees(normal_noise or 0.0), 4)
            brdf_doc["posterior_spread_deg"] = round(math.degrees(fit.normal_sigma_rad), 4)
            brdf_doc["iterations"] = history
            if fit.notes:
                brdf_doc["notes"] = fit.notes
        brdf.load_brdf(brdf_doc)  # the same validation readers apply
        _write_json(tmp / "brdf.json", brdf_doc)
        _write_previews(tmp / "previews", maps)
    tilt = _tilt_deg(normals)
    report: dict[str, Any] = {
        "schema": REPORT_SCHEMA,
        "session": {"client_session_id": sess.manifest.get("client_session_id"),
                    "subject": sess.manifest.get("subject"), "rig": {"id": sess.rig_id, "kind": sess.rig_kind},
                    "mode": plan["mode"], "complements": plan["complements"], "frames": len(sess.frames),
                    "session_json_sha256": sha256_file(sess.root / "session.json")},
        "inputs_sha256": inputs,
        "pixel_size_um": px,
        "width": sess.width,
        "height": sess.height,
        "channel_weights": [round(float(w), 5) for w in weights],
        "saturated_fraction": {k: round(float(v.mean()), 5) for k, v in sess.saturated.items()},
        "motion": motion_report,
        "normals": {
            "integrable_projection": integrable,
            "tilt_deg": _stats(tilt),
            "rms_slope": float(np.sqrt(np.mean((normals[..., 0] ** 2 + normals[..., 1] ** 2)
                                               / np.maximum(normals[..., 2], 1e-6) ** 2))),
            "raw_vs_integrable_deg": _stats(photometry.angular_error_deg(normals_raw, normals)),
            "specular_vs_diffuse_deg": _stats(photometry.angular_error_deg(normals, n_diff)),
            "beyond_calibrated_tilt": float(np.mean(_tilt_deg(normals_raw) > cal.valid_tilt_deg("specular"))),
        },
        "camera": camera_model,
        "displacement": {"units": "um", "meaning": DISPLACEMENT_MEANING[camera_model["model"]],
                         "rms": float(np.std(disp)), "min": float(disp.min()), "max": float(disp.max())},
        "specular_albedo": _stats(spec_alb),
        "diffuse_albedo_mean_rgb": [float(v) for v in np.mean(rho_d.reshape(-1, rho_d.shape[-1]) if rho_d.ndim == 3
                                                              else rho_d.reshape(-1, 1), axis=0)],
        "single_scatter": {"constant": sc_used, "eta": eta,
                           "hemispherical_fresnel_average": brdf.hemispherical_fresnel_average(eta),
                           "map_mean": float(ss_map.mean()),
                           "model_estimate_mean": float(layers.single_scatter_albedo.mean()),
                           "polarization_preserving_reflectance_mean": float(r_pp.mean())},
        "brdf": {"fitted": fit is not None, "lobes": brdf_doc["lobes"], "residual": brdf_doc["residual"],
                 "confidence": brdf_doc.get("confidence"), "iterations": history,
                 "flash_irradiance": flash if s_point is not None else None,
                 "normal_noise_deg": brdf_doc.get("normal_noise_deg")},
        "calibration": {"kind": cal.kind, "valid_tilt_deg": round(cal.valid_tilt_deg("specular"), 2),
                        "white": [float(v) for v in cal.white], "sphere_radiance": radiance},
        "warnings": warnings,
    }
    return report


DISPLACEMENT_MEANING = {
    "orthographic": "height along the camera's +z (towards the camera), zero mean; x, y at pixel_size_um",
    "perspective": "height along the optical axis (+z towards the camera) = working_distance_um * "
                   "(mean(d) - d), d the relative depth of the perspective integration; zero mean",
}


def working_distance_um(pixel_size_um: float, intrinsics: dict[str, float]) -> float:
    """The distance along the optical axis at which one pixel spans ``pixel_size_um``.

    A pinhole's pixel spans ``Z / fx`` (``Z / fy`` along y) at depth Z, so the manifest's
    pitch fixes the scale the perspective integration leaves free:
    ``Z0 = pixel_size_um * sqrt(fx fy)`` (the geometric mean of the two focal lengths, exact
    for square pixels), in micrometres.
    """
    return float(pixel_size_um) * math.sqrt(float(intrinsics["fx"]) * float(intrinsics["fy"]))


def integrate_displacement(sess: Session, normals: np.ndarray,
                           progress: Progress | None = None) -> tuple[np.ndarray, dict[str, Any]]:
    """Displacement (float32 um, zero mean, positive towards the camera) and the camera model.

    Orthographic (no ``camera.intrinsics``): ``integrate_normals(normals,
    pixel_size_um=pitch)``, the SPEC's height in micrometres. Perspective:
    ``d = integrate_normals(normals, intrinsics=K)`` is depth along the optical axis known up
    to scale (geometric mean 1); the pitch gives the scale (:func:`working_distance_um`
    ``Z0``), and the displacement is the height towards the camera,
    ``Z0 * (mean(d) - d)`` (float64, then float32). The map stays on the frames' pixel grid,
    whose pitch is ``pixel_size_um`` at depth Z0.

    Raises
    ------
    InvalidInput
        Perspective only: normals that face away from the camera along their rays under K
        (a K that does not belong to these frames, typically), naming ``camera.intrinsics``.
    """
    from services.integrate import integrate_normals

    K = sess.camera_matrix()
    if K is None:
        disp = integrate_normals(normals.astype(np.float32), pixel_size_um=sess.pixel_size_um,
                                 progress=progress)
        return disp, {"model": "orthographic", "view": list(sess.view), "pixel_size_um": sess.pixel_size_um}
    try:
        depth = integrate_normals(normals.astype(np.float32), intrinsics=K, progress=progress)
    except ValueError as exc:
        raise InvalidInput(f"session.json: camera.intrinsics: the measured normals do not face the camera "
                           f"along their rays under this K ({exc})") from None
    z0 = working_distance_um(sess.pixel_size_um, sess.intrinsics)
    d = depth.astype(np.float64)
    disp = (z0 * (d.mean() - d)).astype(np.float32)
    return disp, {"model": "perspective", "intrinsics": dict(sess.intrinsics), "K": K.tolist(),
                  "working_distance_um": z0, "pixel_size_um": sess.pixel_size_um, "view": list(sess.view)}



def _write_previews(folder: Path, maps: dict[str, tuple[np.ndarray, str, str | None]]) -> None:
    kinds = {"normal": "normal", "displacement": "displacement", "specular_albedo": "albedo",
             "diffuse_albedo": "albedo", "single_scatter_albedo": "albedo"}
    try:
        from services.preview import write_previews
    except ImportError:  # the preview module is optional: plain PNGs
        write_previews = None
    if write_previews is not None:
        write_previews({name: px for name, (px, _, _) in maps.items()}, folder,
                       kinds={name: kinds[k] for name, (_, k, _) in maps.items()}, view_px=None)
        return
    from services.imageio import srgb_encode, write_png

    for name, (px, kind, _) in maps.items():
        stem = name[: -len(".exr")]
        if kind == "normal":
            img = (px + 1.0) / 2.0
        elif kind == "displacement":
            lo, hi = np.percentile(px, [0.5, 99.5])
            img = (px - lo) / max(hi - lo, 1e-12)
        else:
            img = srgb_encode(px / max(float(np.percentile(px, 99.5)), 1e-12))
        write_png(folder / f"{stem}.png", img)
