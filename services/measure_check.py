"""An exemplar checked against its photographs (Graham et al. 2013, Figs. 4 and 5).

:func:`check_exemplar` renders an exemplar folder's measured maps (specular and diffuse
normals, specular, single-scattering and diffuse albedos, ``brdf.json``) under every condition
its capture session holds, with the forward model the measurement inverted
(docs/measurement.md sections 3 and 4: the rig calibration of
:func:`services.photometry.calibrate_rig` for full-on and gradient patterns, the two-lobe
Beckmann BRDF of :mod:`services.brdf` for the flash), and reports the residual against each
frame beside the camera's noise level. ``docs/exemplar-check.md`` has the figures.
"""

from __future__ import annotations

import json
import math
import os
from pathlib import Path
from typing import Any

import numpy as np

from services import brdf, photometry, preview
from services.check_report import write_check_images
from services.imageio import read_image
from services.measure import plan_measurement
from services.measure.layers import ANALYSER_TRANSMISSION
from services.session import Session, load_session

__all__ = ["CHECK_MAX_PIXELS", "CHECK_SCHEMA", "check_exemplar", "check_window", "exemplar_gain", "frame_noise_variance",
           "render_frames", "rig_model"]

CHECK_SCHEMA = "microgeo.exemplar-check/1"
_MAPS = {"normals": 3, "diffuse_normals": 3, "specular_albedo": 1, "single_scatter_albedo": 1,
         "diffuse_albedo": 3}


CHECK_MAX_PIXELS = 1 << 20
"""A session larger than this is checked on a central window of about this many pixels: the
check is per pixel, and a full-size session (3430 x 2290, 16 frames) in float64 would need
some 18 GB."""


def check_window(height: int, width: int, max_pixels: int | None = CHECK_MAX_PIXELS) -> tuple[slice, slice]:
    """Rows and columns of the central window of at most ``max_pixels`` pixels (the frame's
    aspect) that :func:`check_exemplar` compares; the whole frame when it is small enough."""
    if max_pixels is None or height * width <= max_pixels:
        return slice(0, height), slice(0, width)
    s = math.sqrt(max_pixels / (height * width))
    wh, ww = max(int(height * s), 16), max(int(width * s), 16)
    y0, x0 = (height - wh) // 2, (width - ww) // 2
    return slice(y0, y0 + wh), slice(x0, x0 + ww)


def _read_maps(folder: Path, window: tuple[slice, slice] | None = None) -> dict[str, np.ndarray]:
    report = folder / "report.json"
    if report.is_file() and json.loads(report.read_text(encoding="utf-8")).get("not_measured"):
        raise ValueError(f"exemplar {folder}: measured from an unpolarized session (photometric stereo): no "
                         "specular layers to render; the check needs a polarized exemplar")
    maps = {}
    for name, ch in _MAPS.items():
        path = folder / f"{name}.exr"
        if not path.is_file():
            raise ValueError(f"exemplar {folder}: no {name}.exr")
        px = read_image(path).pixels
        px = np.asarray(px if window is None else px[window], np.float64)
        if ch == 1:
            maps[name] = px[..., 0] if px.ndim == 3 else px
        else:
            maps[name] = px[..., :3] if px.ndim == 3 else np.repeat(px[..., None], 3, axis=-1)
    for key in ("normals", "diffuse_normals"):
        n = maps[key]
        maps[key] = n / np.maximum(np.linalg.norm(n, axis=-1, keepdims=True), 1e-12)
    return maps


def _pattern(table: np.ndarray, condition: str) -> np.ndarray:
    """A calibration table's (full-on, gradient vector) as the radiance under ``condition``:
    ``F_c``, ``(F_c + F_g,k) / 2`` or, for the complement, ``(F_c - F_g,k) / 2``."""
    if condition == "full_on":
        return table[..., 0]
    k = "xyz".index(condition[len("gradient_")])
    sign = -1.0 if condition.endswith("_inv") else 1.0
    return 0.5 * (table[..., 0] + sign * table[..., 1 + k])


def exemplar_gain(exemplar_dir: str | os.PathLike) -> np.ndarray | None:
    """The camera gain an exemplar's albedos were divided by (``report.json``'s
    ``radiometry.gain``, docs/measurement.md section 3.5); None for albedos in camera values
    (``radiometry.units`` ``camera``, or a report from before the calibration: no
    ``radiometry``)."""
    path = Path(exemplar_dir) / "report.json"
    if not path.is_file():
        return None
    rad = json.loads(path.read_text(encoding="utf-8")).get("radiometry") or {}
    if rad.get("units") != "reflectance" or not rad.get("gain"):
        return None
    return np.asarray(rad["gain"], np.float64)


def _session_gain(sess: Session) -> np.ndarray | None:
    """The camera gain of the session's ``calibration.radiometric`` (None without one)."""
    plan = plan_measurement(sess, sc_constant="model", compensate_motion=False, brdf_iterations=1,
                            integrable=True, eta=brdf.DEFAULT_ETA, single_scatter_sigma_px=24.0)
    g = plan.radiometry.gain
    return None if g is None else np.asarray(g, np.float64)


def rig_model(sess: Session, *, lobes, eta: float):
    """The session's measurement plan and rig calibration for :func:`render_frames` (the costly
    part of a render: compute once, pass as ``model=`` to every render of the same exemplar)."""
    plan = plan_measurement(sess, sc_constant="model", compensate_motion=False, brdf_iterations=1,
                            integrable=True, eta=eta, single_scatter_sigma_px=24.0)
    return plan, photometry.calibrate_rig(plan.lights, view=plan.view, lobes=lobes, eta=eta)


def render_frames(maps: dict[str, np.ndarray], sess: Session, *, lobes, eta: float,
                  weights: np.ndarray | None = None, gain: np.ndarray | None = None,
                  conditions: set[str] | None = None, model=None) -> dict[str, np.ndarray]:
    """Render an exemplar's maps under every frame of a gradient (or gradient + flash) session.

    Parameters
    ----------
    maps : ``normals``, ``diffuse_normals`` (H, W, 3), ``specular_albedo``,
        ``single_scatter_albedo`` (H, W), ``diffuse_albedo`` (H, W, 3).
    sess : the capture session (its rig, view and flash).
    lobes, eta : the specular BRDF (the exemplar's ``brdf.json``).
    weights : the channel weights of the session's grey images (``photometry.channel_weights``);
        they fix the colour of the specular layer, ``white / (white . weights)``.
    gain : the camera's gain per channel that the albedos were divided by (reflectance
        exemplars, :func:`exemplar_gain`); the renders are multiplied by it. None: the albedos
        are camera values already.
    conditions : render only the frames of these conditions (default all).
    model : :func:`rig_model` of the session with these lobes (default: computed here).

    Returns
    -------
    {frame file: (H, W, 3) float64 radiance in the frames' units}. OLAT frames are not
    rendered (the calibration holds gradient patterns only).

    Notes
    -----
    Per pattern P (docs/measurement.md sections 3.2 to 3.5): the polarization difference
    ``S_P = L (rho_s A_s,P(n) + rho_ss A_d,P(n))`` and the cross frame
    ``t L rho_d W A_d,P(n_d) / A_d,c(z)``, with ``A`` the rig calibration's tables, ``L`` the
    sphere's radiance, ``W`` a white diffuser's full-on radiance and ``t`` = 1/2; the flash
    ``S_p = E (rho_s f_s(n, l, v) (n.l) + rho_ss (n.l) / pi)`` and cross ``t E rho_d (n_d.l) / pi``.
    Parallel = S + cross. The cross full-on frame is what ``diffuse_albedo`` was divided from,
    so its residual is zero by construction. Cost: O(HW) per frame after the calibration.
    """
    plan, cal = model if model is not None else rig_model(sess, lobes=lobes, eta=eta)
    n, nd = maps["normals"], maps["diffuse_normals"]
    rho_s, rho_ss, rho_d = maps["specular_albedo"], maps["single_scatter_albedo"], maps["diffuse_albedo"]
    white = np.asarray(cal.white, np.float64)
    white = np.full(3, float(white.mean())) if white.size != 3 else white
    colour = _specular_colour(cal, weights, None)
    todo = [f for f in sess.frames
            if f.condition != "olat" and (conditions is None or f.condition in conditions)]
    if any(f.condition != "point" for f in todo):  # the rig's patterns (not the flash's)
        fs, fd = cal.forward(n, "specular"), cal.forward(n, "diffuse")
        fdd = cal.forward(nd, "diffuse")
        fd_z = float(cal.full_response(np.array([0.0, 0.0, 1.0]), "diffuse"))
    out: dict[str, np.ndarray] = {}
    for f in todo:
        if f.condition == "point":
            l = np.asarray(f.direction, np.float64)
            rgb = np.asarray(f.intensity or _flash_rgb(sess, plan.flash_irradiance), np.float64)
            nl = np.maximum(n @ l, 0.0)
            spec = rho_s * brdf.specular_two_lobe(n, l, plan.view_vector, lobes, eta=eta) * nl
            s_img = (spec + rho_ss * nl / math.pi)[..., None] * rgb
            cross = ANALYSER_TRANSMISSION * rho_d * (np.maximum(nd @ l, 0.0) / math.pi)[..., None] * rgb
        else:
            s_img = (plan.radiance * (rho_s * _pattern(fs, f.condition) + rho_ss * _pattern(fd, f.condition)))[
                ..., None] * colour
            cross = (plan.radiance * ANALYSER_TRANSMISSION * rho_d * white
                     * (_pattern(fdd, f.condition) / fd_z)[..., None])
        out[f.file] = cross + s_img if f.polarization == "parallel" else cross
        if gain is not None:
            out[f.file] = out[f.file] * np.asarray(gain, np.float64)[: out[f.file].shape[-1]]
    return out


def _flash_rgb(sess: Session, irradiance: float) -> tuple[float, float, float]:
    return (irradiance,) * 3


def _camera_model(sess: Session) -> dict[str, Any] | None:
    """The noise model: the simulator's ``ground_truth/truth.json`` camera, else
    ``full_well_e`` / ``read_noise_e`` (and ``bits``) in ``session.json``'s camera block (an
    extension: SPEC section 4 has no noise fields), else None."""
    truth = sess.root / "ground_truth" / "truth.json"
    if truth.is_file():
        cam = json.loads(truth.read_text(encoding="utf-8")).get("camera") or {}
        if "full_well_e" in cam:
            return {"source": "ground_truth/truth.json", "noise": cam.get("noise", "realistic"),
                    "full_well_e": float(cam["full_well_e"]), "read_noise_e": float(cam.get("read_noise_e", 0.0)),
                    "bits": int(cam.get("bits", 14)), "averaged_shots": int(cam.get("averaged_shots", 1))}
    cam = sess.manifest.get("camera") or {}
    if "full_well_e" in cam:
        return {"source": "session.json camera", "noise": "realistic", "full_well_e": float(cam["full_well_e"]),
                "read_noise_e": float(cam.get("read_noise_e", 0.0)), "bits": int(cam.get("bits", 14)),
                "averaged_shots": int(cam.get("averaged_shots", 1))}
    return None


def frame_noise_variance(pixels: np.ndarray, *, exposure_s: float, full_well_e: float, read_noise_e: float,
                         bits: int = 14, averaged_shots: int = 1) -> np.ndarray:
    """Per-pixel noise variance of a loaded frame (full scale per second, as
    :func:`services.session.load_session` returns it) under a shot + read + quantization model
    (Hasinoff 2014; ``services.simulate.camera``): in electrons ``(e + r^2) / N`` with
    ``e = x t FW``, plus ``q^2 / 12`` of the ``(2^bits - 1) N`` levels, over ``t^2``."""
    fs = np.maximum(np.asarray(pixels, np.float64) * exposure_s, 0.0)  # fraction of full scale
    shots = max(int(averaged_shots), 1)
    var_fs = (fs * full_well_e + read_noise_e**2) / shots / full_well_e**2
    var_fs += (1.0 / ((2**int(bits) - 1) * shots)) ** 2 / 12.0
    return var_fs / exposure_s**2


def _carried_variance(sess: Session, rendered: dict[str, np.ndarray], var: dict[str, np.ndarray],
                      weights: np.ndarray | None = None) -> dict[Any, np.ndarray]:
    """Variance the albedos carry into each render from the full-on pair they were divided from.

    First order: a render is its polarization difference, which scales with ``rho_s`` and
    ``rho_ss``, plus its cross frame, which scales with ``rho_d`` (``a_C = C_k / C_c`` per
    channel, ``rho_d`` per channel from ``C_c``). The specular layers' albedos are grey: they
    were divided from the grey full-on difference ``g = w . S_c`` (``w`` the channel weights,
    ``S_c = P_c - C_c``), so a difference carries ``alpha^2 var(g)`` with ``alpha = S_k / g``
    per channel and ``var(g) = sum w^2 (var(P_c) + var(C_c))``, a cross frame ``a_C^2 var(C_c)``,
    and a parallel frame both with their covariance ``-2 alpha a_C w var(C_c)`` (``g`` holds
    ``-C_c``). The full-on frames themselves get none (their residual is what the albedos left,
    not noise)."""
    pc, cc = sess.frame("full_on", "parallel").file, sess.frame("full_on", "cross").file
    w = np.full(3, 1.0 / 3.0) if weights is None else np.asarray(weights, np.float64)
    g = (rendered[pc] - rendered[cc]) @ w
    g = np.where(np.abs(g) > 1e-30, g, 1e-30)[..., None]
    var_g = ((var[pc] + var[cc]) @ (w * w))[..., None]
    c_c = rendered[cc]
    out: dict[Any, np.ndarray] = {}
    for f in sess.frames:
        if f.file not in rendered or f.condition == "full_on":
            continue
        cross = sess.frame(f.condition, "cross", light=f.light)
        if cross is None or cross.file not in rendered:
            continue
        a_c = rendered[cross.file] / np.maximum(c_c, 1e-30)
        if f.polarization == "cross":
            out[f.file] = var[f.file] + a_c**2 * var[cc]
            continue
        alpha = (rendered[f.file] - rendered[cross.file]) / g
        out[f.file] = (var[f.file] + alpha**2 * var_g + a_c**2 * var[cc]
                       - 2.0 * alpha * a_c * w * var[cc])
        out[("S", f.condition)] = var[f.file] + var[cross.file] + alpha**2 * var_g
    return out


#: Conditions whose frames the normals were not estimated from: their renders carry the
#: normals' own noise (:func:`_normal_carried_variance`).
UNFITTED_CONDITIONS = ("point",)


def written_normal_noise(exemplar_dir: Path) -> dict[str, Any] | None:
    """The random error per axis of ``normals.exr``: the measurement's estimate for the raw
    per-pixel normals (``brdf.json`` ``normal_noise_deg``, :func:`services.brdf_fit.normal_noise_sigma`)
    over sqrt 2 when the written normals are their integrable projection (``report.json``
    ``normals.integrable_projection``, the default when the report is absent), which removes
    the noise's curl half (Helmholtz); None without an estimate."""
    path = exemplar_dir / "brdf.json"
    raw = json.loads(path.read_text(encoding="utf-8")).get("normal_noise_deg") if path.is_file() else None
    if not raw:
        return None
    integrable = _written_integrable(exemplar_dir)
    sigma = float(raw) / (math.sqrt(2.0) if integrable else 1.0)
    return {"raw_deg": float(raw), "integrable_projection": integrable, "written_deg": sigma}


def _written_integrable(exemplar_dir: Path) -> bool:
    """Whether ``normals.exr`` is the integrable projection (``report.json``; default yes)."""
    rpath = exemplar_dir / "report.json"
    if not rpath.is_file():
        return True
    return bool((json.loads(rpath.read_text(encoding="utf-8")).get("normals") or {}).get("integrable_projection", True))


def _normal_carried_variance(maps: dict[str, np.ndarray], sess: Session, rendered: dict[str, np.ndarray],
                             sigma_rad: float, **render_kw: Any) -> dict[Any, np.ndarray]:
    """Variance the normals' random error (``sigma_rad`` per axis, isotropic Gaussian) carries
    into the renders of ``UNFITTED_CONDITIONS``: ``E[(L(n + d) - L(n))^2]`` by 3-point
    Gauss-Hermite quadrature per tangent axis (nodes ``+-sqrt(3) sigma``, weight 1/6 each; exact
    to fifth order, so the narrow lobe's curvature counts), the two axes added. Per parallel
    frame and per condition's polarization difference (key ``("S", condition)``); the cross
    frames use the diffuse normals and carry none."""
    n = maps["normals"]
    out: dict[Any, np.ndarray] = {}
    for ax in (0, 1):
        e = np.zeros(3)
        e[ax] = 1.0
        t = e - n * (n @ e)[..., None]
        t /= np.maximum(np.linalg.norm(t, axis=-1, keepdims=True), 1e-12)
        for sign in (1.0, -1.0):
            nn = n + sign * math.sqrt(3.0) * sigma_rad * t
            moved = render_frames({**maps, "normals": nn / np.linalg.norm(nn, axis=-1, keepdims=True)},
                                  sess, conditions=set(UNFITTED_CONDITIONS), **render_kw)
            for f in sess.frames:
                if f.file not in moved or f.polarization != "parallel":
                    continue
                d = (moved[f.file] - rendered[f.file]) ** 2 / 6.0
                out[f.file] = out.get(f.file, 0.0) + d
                # the cross frame does not move: S moves as the parallel frame does
                out[("S", f.condition)] = out.get(("S", f.condition), 0.0) + d
    return out


#: The normals' step of the specular solve (``photometry.layers._layered_newton_block``), in
#: the components ``nx, ny`` of the normal, for the renders' derivatives.
_TILT_STEP = 0.005


def _tilted(n: np.ndarray, ax: int, h: float) -> np.ndarray:
    """``n`` with component ``ax`` (0: x, 1: y) moved by ``h`` and z recomputed (the solve's
    parameters ``nx, ny``)."""
    m = np.array(n, np.float64, copy=True)
    m[..., ax] += h
    m[..., 2] = np.sqrt(np.maximum(1.0 - m[..., 0] ** 2 - m[..., 1] ** 2, 1e-12))
    return m


def _specular_colour(cal, weights: np.ndarray | None, gain: np.ndarray | None) -> np.ndarray:
    """The specular layer's colour in the frames' units: ``W / (W . w)`` times the camera gain
    (``W`` the white diffuser's radiance, ``w`` the channel weights), so its grey is the gain's."""
    white = np.asarray(cal.white, np.float64)
    white = np.full(3, float(white.mean())) if white.size != 3 else white
    w = np.full(3, 1.0 / 3.0) if weights is None else np.asarray(weights, np.float64)
    colour = white / max(float(white @ w), 1e-12)
    return colour if gain is None else colour * np.asarray(gain, np.float64)[:3]


#: Pixels per block of :func:`_fitted_normal_variance` (its temporaries are some 40 values a
#: pixel, so a block stays near 20 MB whatever the window).
_FIT_BLOCK_PIXELS = 1 << 16


def _responses(model, n: np.ndarray, rho_s: np.ndarray, rho_ss: np.ndarray, conditions: list[str]):
    """The polarization difference per unit ``rho_s`` and the whole one (scalar, before the
    specular colour) at normals ``n`` under ``conditions``: (..., len(conditions)) each."""
    plan, cal = model
    fs, fd = cal.forward(n, "specular"), cal.forward(n, "diffuse")
    a_s = plan.radiance * np.stack([_pattern(fs, c) for c in conditions], -1)
    a_d = plan.radiance * np.stack([_pattern(fd, c) for c in conditions], -1)
    return a_s, rho_s[..., None] * a_s + rho_ss[..., None] * a_d


def _fitted_normal_variance(maps: dict[str, np.ndarray], sess: Session, var: dict[str, np.ndarray],
                            weights: np.ndarray | None, *, model, gain: np.ndarray | None,
                            integrable: bool) -> dict[Any, np.ndarray]:
    """The change of the expected residual variance of the frames the specular normals were
    fitted to, from the normals' own error (first order).

    The specular solve (docs/measurement.md section 3.3) takes ``(nx, ny, a)`` per pixel from
    the three grey polarization differences ``D_k = S_k - S_k,inv`` (``2 S_k - S_c`` without
    complements), ``rho_ss`` held, so its error is ``M e_D`` with ``M`` the first two rows of
    the solve's Jacobian inverse ``[dD/dnx, dD/dny, F_s,D]^-1`` (central differences of the
    rig's tables at ``+-_TILT_STEP``); the integrable projection keeps half of it (its
    per-pixel gain is 1/2 on white noise, and the kept covariance the direction average of
    ``P Sigma P``), and ``specular_albedo`` is renormalized at the written normal (the full-on
    difference is kept). A frame's residual ``G dn_w - e_f`` then has the variance
    ``var(e_f) + G Sigma_w G^T - 2 p G M cov(e_D, e_f)``: the second term what the normals'
    error adds, the third what the fit absorbed of this frame's own noise (``p`` = 1/2 with the
    projection, 1 without). Returns that change per parallel frame and per condition's
    polarization difference (key ``("S", condition)``) of the gradient conditions, (H, W, 3);
    empty where the session lacks the three gradients or the full-on pair. Per block of
    pixels; cost about five lookups of the rig's tables a pixel.
    """
    present = {f.condition for f in sess.frames if f.file in var}
    grads = [f"gradient_{a}" for a in "xyz"]
    comps = [f"{g}_inv" for g in grads]
    if not set(grads) <= present or "full_on" not in present:
        return {}
    use_inv = set(comps) <= present
    fitted = ["full_on", *grads, *(comps if use_inv else [])]
    par, cro = {}, {}
    for c in fitted:
        fp, fc = sess.frame(c, "parallel"), sess.frame(c, "cross")
        if fp is None or fc is None or fp.file not in var or fc.file not in var:
            return {}
        par[c], cro[c] = fp.file, fc.file
    cal = model[1]
    w = np.full(3, 1.0 / 3.0) if weights is None else np.asarray(weights, np.float64)
    kc = _specular_colour(cal, weights, gain)  # S (rgb) = S (scalar) * kc
    q = float(kc @ w)  # grey of a scalar S
    a_mat = np.zeros((3, len(fitted)))  # D = A S over the fitted conditions
    for k in range(3):
        if use_inv:
            a_mat[k, fitted.index(grads[k])], a_mat[k, fitted.index(comps[k])] = 1.0, -1.0
        else:
            a_mat[k, fitted.index(grads[k])], a_mat[k, 0] = 2.0, -1.0
    p = 0.5 if integrable else 1.0
    h, wd = maps["normals"].shape[:2]
    out = {key: np.empty((h, wd, 3), np.float32) for c in fitted[1:] for key in (par[c], ("S", c))}
    rows = max(_FIT_BLOCK_PIXELS // max(wd, 1), 1)
    for r in range(0, h, rows):
        sl = slice(r, min(r + rows, h))
        # per block: only the block is converted to float64
        n = np.asarray(maps["normals"][sl], np.float64)
        rho_s = np.asarray(maps["specular_albedo"][sl], np.float64)
        rho_ss = np.asarray(maps["single_scatter_albedo"][sl], np.float64)

        f_s, _ = _responses(model, n, rho_s, rho_ss, fitted)  # (b, W, nf): per unit rho_s
        d_s = []  # dS/dnx, dS/dny at rho_s held, (b, W, nf)
        for ax in (0, 1):
            _, hi = _responses(model, _tilted(n, ax, _TILT_STEP), rho_s, rho_ss, fitted)
            _, lo = _responses(model, _tilted(n, ax, -_TILT_STEP), rho_s, rho_ss, fitted)
            d_s.append((hi - lo) / (2.0 * _TILT_STEP))
        d_s = np.stack(d_s, -2)  # (b, W, 2, nf)
        jac = q * np.concatenate([d_s @ a_mat.T, ((rho_s[..., None] * f_s) @ a_mat.T)[..., None, :]], -2)
        jac = np.swapaxes(jac, -1, -2)  # (b, W, 3 equations, 3 unknowns)
        det = np.linalg.det(jac)
        ok = np.abs(det) > 1e-12 * np.max(np.abs(jac), axis=(-1, -2)) ** 3
        jac[~ok] = np.eye(3)
        m_rows = np.linalg.inv(jac)[..., :2, :]  # (b, W, 2, 3): normal error per unit grey D
        m_rows[~ok] = 0.0
        vg = np.stack([(var[par[c]][sl] + var[cro[c]][sl]) @ (w * w) for c in fitted], -1)
        sig = np.einsum("...ke,...e,...le->...kl", m_rows @ a_mat, vg, m_rows @ a_mat)
        if integrable:
            a_, b_, c_ = sig[..., 0, 0], sig[..., 1, 1], sig[..., 0, 1]
            sig = np.stack([np.stack([(3 * a_ + b_) / 8, c_ / 4], -1),
                            np.stack([c_ / 4, (a_ + 3 * b_) / 8], -1)], -2)
        ratio = f_s / np.where(np.abs(f_s[..., :1]) > 1e-30, f_s[..., :1], 1e-30)
        g_all = d_s - ratio[..., None, :] * d_s[..., 0:1]  # (b, W, 2, nf), rho_s renormalized
        for i, c in enumerate(fitted):
            if i == 0:
                continue
            g = g_all[..., i]  # (b, W, 2) scalar dS_c/dn
            added = np.einsum("...i,...ij,...j->...", g, sig, g)[..., None] * kc**2
            u = np.einsum("...i,...ik,k->...", g, m_rows, a_mat[:, i])[..., None]  # G M A[:, c] (scalar)
            for key, v in ((par[c], var[par[c]][sl]), (("S", c), var[par[c]][sl] + var[cro[c]][sl])):
                out[key][sl] = added - 2.0 * p * u * kc * w * v
    return out


def _stats(resid: np.ndarray, photo: np.ndarray, var: np.ndarray | None, mask: np.ndarray,
           expected: np.ndarray | None = None) -> dict[str, Any]:
    r = resid[mask]
    rms = float(np.sqrt(np.mean(r**2)))
    sig = float(np.sqrt(np.mean(photo[mask] ** 2)))
    mean = float(np.mean(r))
    out = {"rms": rms, "relative_rms": rms / max(sig, 1e-30), "mean": mean,
           # the mean in standard errors (pixels taken as independent): a tilt or scale error
           # of the whole exemplar shows here first
           "mean_over_standard_error": mean / max(rms / math.sqrt(max(r.size, 1)), 1e-300),
           "signal_rms": sig}
    if var is not None:
        noise = float(np.sqrt(np.mean(var[mask])))
        out["noise_rms"] = noise
        out["ratio_to_noise"] = rms / noise if noise > 0 else None
    if expected is not None:
        exp = float(np.sqrt(np.mean(expected[mask])))
        out["expected_rms"] = exp
        out["ratio_to_expected"] = rms / exp if exp > 0 else None
    per_pixel = expected if expected is not None else var
    if per_pixel is not None:
        # pixels beyond 5 sigma of their own predicted noise: not noise (a pixel whose albedo
        # and normal disagree, say), and what is left without them
        out_px = np.abs(resid) > 5.0 * np.sqrt(np.maximum(per_pixel, 1e-300))
        out_px = np.any(np.where(mask, out_px, False), axis=-1) if out_px.ndim == 3 else out_px & mask
        keep = mask & ~(out_px[..., None] if mask.ndim == 3 else out_px)
        out["outlier_fraction"] = float(out_px.sum() / max(np.any(mask, axis=-1).sum() if mask.ndim == 3
                                                             else mask.sum(), 1))
        out["rms_without_outliers"] = float(np.sqrt(np.mean(resid[keep] ** 2))) if keep.any() else None
    return out


def check_exemplar(exemplar_dir: str | os.PathLike, session_dir: str | os.PathLike, *,
                   out_dir: str | os.PathLike | None = None, border_px: int = 2,
                   maps: dict[str, np.ndarray] | None = None, previews: str = "panel",
                   max_pixels: int | None = CHECK_MAX_PIXELS) -> dict[str, Any]:
    """Re-render an exemplar under its session's conditions and compare with the frames.

    Parameters
    ----------
    exemplar_dir : exemplar folder (SPEC section 5) measured from ``session_dir``.
    session_dir : the capture session (SPEC section 4).
    out_dir : if given, ``check.json`` and per frame ``<frame>.png`` (photograph | render |
        difference at +-4 noise RMS, or +-4 residual RMS without a noise model).
    border_px : pixels at each border left out of the statistics (the integrable projection's
        border, docs/measurement.md section 3.6).
    maps : replaces the folder's maps (tests: a spoiled exemplar).
    previews : ``"panel"``: one ``<frame>.png`` contact sheet per frame; ``"separate"``:
        ``<stem>/photograph.png``, ``render.png``, ``difference.png`` per frame and per
        condition's polarization difference (stem ``<condition>_polarization_difference``),
        named in each entry's ``previews`` (:func:`services.check_report.write_check_images`).
    max_pixels : a larger session is compared on its central window of about this many
        pixels (:func:`check_window`; recorded as ``window``), each frame cropped as it is read,
        so the check's memory does not grow with the frame size. None: the whole frame.

    Returns
    -------
    dict (schema ``microgeo.exemplar-check/1``): per frame (``frames``) and per condition's
    polarization difference (``differences``) ``rms``, ``relative_rms`` (over the frame's RMS),
    ``mean`` (and ``mean_over_standard_error``), ``noise_rms`` and ``ratio_to_noise`` where a noise model exists (the camera's
    declared or simulated noise, the variance predicted from each frame's own pixels),
    ``expected_rms`` and ``ratio_to_expected`` (that noise plus what the albedos carry from the
    full-on pair, :func:`_carried_variance`, plus, for the flash, which the normals were not
    estimated from, what their own noise carries, :func:`_normal_carried_variance`, with
    ``normal_carried_rms`` and ``ratio_to_expected_without_normals`` beside it; the estimate
    used is ``normal_noise``, :func:`written_normal_noise`), ``outlier_fraction`` (pixels beyond 5 sigma) and
    ``rms_without_outliers``, all in the frames' units (full scale per second); the noise
    model; the lobes.

    Notes
    -----
    Frames are compared as captured (no motion compensation): a moved session's residual
    includes its motion. Pixels clipped at the white level are left out. With an exact model and
    exact maps the residual's RMS equals the noise RMS; the measured maps absorb part of the
    noise (they are fitted to these frames), so a consistent exemplar has ratios near or below 1.

    References
    ----------
    G. Graham et al., "Measurement-Based Synthesis of Facial Microgeometry", EG 2013, Figs. 4, 5.
    """
    if previews not in ("panel", "separate"):
        raise ValueError(f"previews must be 'panel' or 'separate', got {previews!r}")
    ex, root = Path(exemplar_dir), Path(session_dir)
    sess = load_session(root)
    win = check_window(sess.height, sess.width, max_pixels)
    if maps is not None:
        maps = {k: np.asarray(v)[win] for k, v in maps.items()}
    else:
        maps = _read_maps(ex, win)
    b = brdf.load_brdf(ex / "brdf.json")
    lobes, eta = b["lobes"], float(b.get("eta", brdf.DEFAULT_ETA))
    h, w = win[0].stop - win[0].start, win[1].stop - win[1].start
    if maps["normals"].shape[:2] != (h, w):
        raise ValueError(f"exemplar {ex}: maps are {maps['normals'].shape[:2]}, the session's frames "
                         f"{(sess.height, sess.width)}")
    frames = {}
    for f in sess.frames:  # cropped as read: only the window stays in memory
        frames[f.file] = sess.pixels(f)[win][..., :3].astype(np.float64)
        sess.release()
    saturated = {k: v[win] for k, v in sess.saturated.items()}
    ref_p, ref_c = sess.frame("full_on", "parallel"), sess.frame("full_on", "cross")
    weights = photometry.channel_weights(frames[ref_p.file], frames[ref_c.file]) if ref_p and ref_c else None
    # the gain the exemplar's albedos were divided by: its report's, else (a folder fetched
    # without report.json) the one its session's white standard gives, which is the same
    gain = exemplar_gain(ex) if (ex / "report.json").is_file() else _session_gain(sess)
    model = rig_model(sess, lobes=lobes, eta=eta)
    rendered = render_frames(maps, sess, lobes=lobes, eta=eta, weights=weights, gain=gain, model=model)
    cam = _camera_model(sess)
    base = np.zeros((h, w), bool)
    bp = max(int(border_px), 0)
    base[bp:h - bp, bp:w - bp] = True
    report: dict[str, Any] = {"schema": CHECK_SCHEMA, "exemplar": str(ex), "session": str(root),
                              "rig": {"id": sess.rig_id, "kind": sess.rig_kind}, "lobes": lobes, "eta": eta,
                              "camera_noise": cam, "border_px": bp, "units": "full scale per second",
                              "albedo_gain": None if gain is None else [float(g) for g in gain],
                              "window": None if (h, w) == (sess.height, sess.width) else
                              {"x0": win[1].start, "y0": win[0].start, "width": w, "height": h},
                              "frames": [], "differences": [], "skipped": []}
    noisy = cam is not None and cam.get("noise") != "none"
    var: dict[str, np.ndarray] = {}
    if noisy:
        for f in sess.frames:
            var[f.file] = frame_noise_variance(frames[f.file], exposure_s=f.exposure_s, full_well_e=cam["full_well_e"],
                                               read_noise_e=cam["read_noise_e"], bits=cam["bits"],
                                               averaged_shots=cam["averaged_shots"])
    carried = _carried_variance(sess, rendered, var, weights) if noisy and ref_p and ref_c else {}
    noise_n = written_normal_noise(ex)
    report["normal_noise"] = noise_n
    carried_n: dict[Any, np.ndarray] = {}
    if noisy and noise_n and any(f.condition in UNFITTED_CONDITIONS for f in sess.frames):
        carried_n = _normal_carried_variance(maps, sess, rendered, math.radians(noise_n["written_deg"]),
                                             lobes=lobes, eta=eta, weights=weights, gain=gain, model=model)
    fit_n = _fitted_normal_variance(maps, sess, var, weights, model=model, gain=gain,
                                    integrable=_written_integrable(ex)) if noisy else {}
    for f in sess.frames:
        if f.file not in rendered:
            report["skipped"].append({"file": f.file, "reason": "olat frames are not rendered"})
            continue
        mask = base & ~saturated.get(f.file, np.zeros((h, w), bool))
        m3 = np.repeat(mask[..., None], 3, axis=-1)
        resid = rendered[f.file] - frames[f.file]
        entry = {"file": f.file, "condition": f.condition, "polarization": f.polarization}
        entry.update(_stats(resid, frames[f.file], var.get(f.file), m3,
                            _with_normals(carried.get(f.file), carried_n.get(f.file), fit_n.get(f.file))))
        _normal_fields(entry, resid, m3, carried.get(f.file), carried_n.get(f.file), fit_n.get(f.file))
        report["frames"].append(entry)
        if out_dir is not None and previews == "panel":
            _write_panel(Path(out_dir) / f"{Path(f.file).stem}.png", frames[f.file], rendered[f.file],
                         entry.get("noise_rms") or entry["rms"])
        elif out_dir is not None:
            entry["previews"] = write_check_images(out_dir, Path(f.file).stem, frames[f.file], rendered[f.file],
                                                   scale=_image_scale(entry))
    for f in sess.frames:
        c = sess.frame(f.condition, "cross", light=f.light) if f.polarization == "parallel" else None
        if c is None or f.file not in rendered:
            continue
        mask = base & ~saturated.get(f.file, np.zeros((h, w), bool)) & ~saturated.get(
            c.file, np.zeros((h, w), bool))
        m3 = np.repeat(mask[..., None], 3, axis=-1)
        photo = frames[f.file] - frames[c.file]
        resid = (rendered[f.file] - rendered[c.file]) - photo
        v = var[f.file] + var[c.file] if noisy else None
        entry = {"condition": f.condition, "parallel": f.file, "cross": c.file}
        key = ("S", f.condition)
        entry.update(_stats(resid, photo, v, m3, _with_normals(carried.get(key), carried_n.get(key), fit_n.get(key))))
        _normal_fields(entry, resid, m3, carried.get(key), carried_n.get(key), fit_n.get(key))
        if out_dir is not None and previews == "separate":
            entry["previews"] = write_check_images(out_dir, f"{f.condition}_polarization_difference", photo,
                                                   rendered[f.file] - rendered[c.file], scale=_image_scale(entry))
        report["differences"].append(entry)
    ratios = [e["ratio_to_noise"] for e in report["frames"] if e.get("ratio_to_noise") is not None]
    report["max_ratio_to_noise"] = max(ratios) if ratios else None
    report["max_relative_rms"] = max(e["relative_rms"] for e in report["frames"]) if report["frames"] else None
    if out_dir is not None:
        out = Path(out_dir)
        out.mkdir(parents=True, exist_ok=True)
        (out / "check.json").write_text(json.dumps(report, indent=2) + "\n", encoding="utf-8")
    return report


def _with_normals(expected: np.ndarray | None, normal_var: np.ndarray | None,
                  fit_var: np.ndarray | None = None) -> np.ndarray | None:
    """The expected variance with the normals' share: carried (the flash) or, for the fitted
    frames, the first-order change (:func:`_fitted_normal_variance`), floored at a tenth of the
    rest (the change is a first-order estimate; the true variance is positive)."""
    if expected is None:
        return None
    if normal_var is not None:
        expected = expected + normal_var
    if fit_var is not None:
        expected = np.maximum(expected + fit_var, 0.1 * expected)
    return expected


def _normal_fields(entry: dict[str, Any], resid: np.ndarray, mask: np.ndarray,
                   expected: np.ndarray | None, normal_var: np.ndarray | None,
                   fit_var: np.ndarray | None = None) -> None:
    """An entry's share of the normals' error and its ratio without it: ``normal_carried_rms``
    for the flash, ``normal_fit_variance_share`` (the change over the rest of the expected
    variance; negative where the fit absorbed more of the frame's noise than the normals' error
    adds) for the fitted frames."""
    if expected is None or (normal_var is None and fit_var is None):
        return
    if normal_var is not None:
        entry["normal_carried_rms"] = float(np.sqrt(np.mean(normal_var[mask])))
    mean_exp = float(np.mean(expected[mask]))
    if fit_var is not None and mean_exp > 0:
        entry["normal_fit_variance_share"] = float(np.mean(fit_var[mask])) / mean_exp
    exp = math.sqrt(mean_exp) if mean_exp > 0 else 0.0
    entry["ratio_to_expected_without_normals"] = entry["rms"] / exp if exp > 0 else None


def _image_scale(entry: dict[str, Any]) -> float:
    """The residual shown at +-1/4 of the difference image's range: the noise RMS, else the
    residual's RMS (no noise model), else 1 (an exact reproduction)."""
    return entry.get("noise_rms") or entry["rms"] or 1.0


def _write_panel(path: Path, photo: np.ndarray, render: np.ndarray, scale: float) -> None:
    """photograph | render (one exposure) | difference mapped to grey +- 4 ``scale``."""
    path.parent.mkdir(parents=True, exist_ok=True)
    import cv2

    height = max(min(photo.shape[0], preview.THUMBNAIL_PX), 256)
    left = preview.comparison_strip([("photograph", photo.astype(np.float32)),
                                     ("render", render.astype(np.float32))], height=height)
    d = np.clip((render - photo) / (4.0 * max(scale, 1e-30)), -1.0, 1.0).astype(np.float32)
    width = max(1, round(d.shape[1] * height / d.shape[0]))
    d = cv2.resize(d, (width, height), interpolation=cv2.INTER_AREA if d.shape[0] > height else cv2.INTER_NEAREST)
    right = preview.comparison_strip([("render - photo, +-4 sigma", d)], kind="normal", height=height)
    gap = np.zeros((left.shape[0], 4, 3), np.float32)
    from services.imageio import write_png

    write_png(path, np.concatenate([left, gap, right], axis=1))
