"""``simulate_session``: a whole simulated capture session written as a session folder.

Named steps over one ``_Session`` state: ``_begin`` (options, folders, the three random streams
of ``SeedSequence(seed).spawn(3)``: albedos, motion, noise; the scene; the capture sequence and
the motion offsets), ``_meter_shared`` (one exposure for the session, when asked),
``_capture`` (per condition: render, meter, then each polarization shifted, through the camera,
written), and ``_finish`` (ground truth, ``session.json``, ``truth.json``).
"""

from __future__ import annotations

import math
import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from services import brdf
from services.manifest import normalize_region
from services.progress import Progress, noop
from services.rigs import Rig, load_rig
from services.simulate.camera import CameraModel, _exposure_for, _meter, apply_camera
from services.simulate.frames import Condition, ConditionImage, _render_one, capture_sequence
from services.simulate.motion import _shift, motion_offsets
from services.simulate.optics import _GRID, DEFAULT_LOBES, _sphere_table
from services.simulate.output import (
    _client_session_id,
    _manifest,
    _truth,
    _write_frame,
    _write_ground_truth,
    _write_json,
)
from services.simulate.scene import SkinOptics, _prepare, _Scene

__all__ = ["WHITE_STANDARD_REFLECTANCE", "simulate_session", "white_standard_record"]

#: A Spectralon-like diffuse white standard (docs/simulation.md)
WHITE_STANDARD_REFLECTANCE = 0.99


@dataclass
class _Session:
    """What the steps of one ``simulate_session`` share."""

    rig: Rig
    camera: CameraModel
    noise: str
    exposure: str
    region_spec: str
    out: Path
    gt_dir: Path
    report: Progress
    scene: _Scene
    lobes_key: tuple[tuple[float, float], ...]
    eta: float
    sequence: list[tuple[Condition, str]]
    conds: list[Condition]
    offsets: np.ndarray
    rng_noise: np.random.Generator
    cache: dict[Condition, ConditionImage] = field(default_factory=dict)
    base: float = 0.0  # progress fraction spent metering
    exposure_s: float = 0.0
    frames: list[tuple[int, dict[str, Any]]] = field(default_factory=list)
    motion: list[tuple[int, dict[str, Any]]] = field(default_factory=list)
    exposures: dict[str, float] = field(default_factory=dict)
    calibration: dict[str, Any] | None = None  #: ``session.json``'s ``calibration`` block

    @property
    def bright_pol(self) -> str:
        """The polarization a condition is metered on: parallel (or unpolarized)."""
        return "parallel" if self.rig.polarized else "none"

    def render(self, cond: Condition) -> ConditionImage:
        return _render_one(self.scene, self.rig, cond, self.lobes_key, self.eta)


def simulate_session(
    height_um: np.ndarray,
    *,
    rig: str | os.PathLike | Rig,
    out_dir: str | os.PathLike,
    pixel_size_um: float = 7.0,
    subject: str = "S1",
    region: str = "forehead",
    brdf_lobes: Sequence[Mapping[str, float]] = DEFAULT_LOBES,
    eta: float = brdf.DEFAULT_ETA,
    specular_albedo: np.ndarray | float | None = None,
    diffuse_albedo: np.ndarray | Sequence[float] | float | None = None,
    single_scatter_albedo: np.ndarray | float | None = None,
    optics: SkinOptics | None = None,
    camera: CameraModel | None = None,
    noise: str = "realistic",
    motion_px: float = 0.0,
    seed: int = 0,
    client_session_id: str | None = None,
    complements: bool = True,
    exposure: str = "per_condition",
    white_standard: float | None = WHITE_STANDARD_REFLECTANCE,
    progress=None,
) -> Path:
    """Simulate a capture session of a skin patch and write it with its ground truth.

    Parameters
    ----------
    height_um : (H, W) heights in micrometres.
    rig : Rig, bundled rig name (dome12, led-sphere) or rig file.
    out_dir : the session folder (created; files in it are overwritten).
    pixel_size_um : the patch's pitch, which is also the camera's pixel pitch on the skin.
    subject, region : written to ``session.json`` (the region is normalized to its SPEC name).
    brdf_lobes, eta, specular_albedo, diffuse_albedo, single_scatter_albedo, optics : as in
        :func:`render_conditions`.
    camera : the camera model (default :class:`CameraModel`).
    noise : ``realistic`` (shot, read and quantization noise) or ``none``.
    motion_px : RMS subject translation of each frame against the first, in pixels.
    seed : seeds the default albedo maps, the motion and the noise.
    client_session_id : default ``sim/<rig id>/<subject>/<region>/<digest of the inputs>``.
    complements : gradient rigs also capture the complement gradients (default; see
        :func:`capture_sequence`).
    exposure : ``per_condition`` (default): each condition exposed so the ``target_percentile``
        of its parallel (or unpolarized) frame sits at ``target_level`` of full scale, as a
        rig that meters each pattern does; ``shared``: one exposure for every frame, metered
        on the brightest (parallel full-on) frame.
    white_standard : the reflectance of the diffuse white standard whose full-on frame the
        simulated studio captures for the radiometric calibration (default 0.99, a Spectralon
        tile): ``session.json``'s ``calibration.radiometric`` (see :func:`white_standard_record`),
        which makes the measured albedos reflectance; None writes no calibration (the
        measurement then keeps camera values).
    progress : ``progress(fraction, message)`` callback.

    Returns
    -------
    Path of ``session.json``. Beside it: one EXR per frame (``<tag>_<par|cross|none>.exr``),
    and ``ground_truth/`` with ``height.exr``, ``normals.exr``, ``specular_albedo.exr``,
    ``diffuse_albedo.exr``, ``single_scatter_albedo.exr`` and ``truth.json`` (BRDF, optics,
    camera, exposure, motion offsets).

    Notes
    -----
    Each frame's ``exposure_s`` is in the manifest (per condition by default; see
    ``exposure``). Frame k shows the subject translated by ``offset_px[k]``: its pixel
    (x, y) holds the reference frame's (x - dx, y - dy), x along columns, y down the rows.
    The ground truth is in the reference (first) frame's position.
    """
    st = _begin(height_um, rig=rig, out_dir=out_dir, pixel_size_um=pixel_size_um, brdf_lobes=brdf_lobes,
                eta=eta, specular_albedo=specular_albedo, diffuse_albedo=diffuse_albedo,
                single_scatter_albedo=single_scatter_albedo, optics=optics, camera=camera, noise=noise,
                motion_px=motion_px, seed=seed, complements=complements, exposure=exposure,
                progress=progress, region=region)
    if st.exposure == "shared":
        _meter_shared(st)
    if white_standard is not None:
        st.calibration = {"radiometric": white_standard_record(st.rig, st.camera, white_standard,
                                                               optics=st.scene.optics)}
    _capture(st)
    return _finish(st, height_um, subject=subject, motion_px=motion_px,
                   seed=seed, complements=complements, client_session_id=client_session_id)


def white_standard_record(rig: str | os.PathLike | Rig, camera: CameraModel | None = None,
                          reflectance: float = WHITE_STANDARD_REFLECTANCE, *,
                          optics: SkinOptics | None = None) -> dict[str, Any]:
    """``calibration.radiometric`` of a simulated session: the camera value of a flat diffuse
    white standard of ``reflectance`` facing the camera under the rig's full-on pattern.

    Rendered by the simulator itself (a flat Lambertian patch, no specular or single
    scattering, through the cross analyser, or none on an unpolarized rig) and noise-free, as
    a studio averages the tile's pixels; exposed so the value sits at the camera's
    ``target_level``. What the measurement divides the frames by follows from it
    (``services.measure.plan.radiometry``), so a simulated session measures in reflectance.
    """
    rig = load_rig(rig)
    camera = camera or CameraModel()
    r = float(reflectance)
    if not (math.isfinite(r) and 0 < r <= 1):
        raise ValueError(f"white_standard must be a reflectance in (0, 1], got {reflectance!r}")
    scene, lobes_key, eta = _prepare(np.zeros((8, 8), np.float32), 7.0, DEFAULT_LOBES, brdf.DEFAULT_ETA, 0.0,
                                     r, 0.0, optics, 0)
    pol = "cross" if rig.polarized else "none"
    img = _render_one(scene, rig, Condition("full_on"), lobes_key, eta).image(pol)
    radiance = img.reshape(-1, 3).astype(np.float64).mean(axis=0)
    if not np.all(radiance > 0):
        raise ValueError(f"rig {rig.id}: the full-on pattern leaves a white standard black")
    exposure_s = camera.target_level / (float(radiance.max()) * camera.sensitivity)
    value = radiance * exposure_s * camera.sensitivity
    return {"reflectance": r, "value": [round(float(v), 9) for v in value], "exposure_s": float(f"{exposure_s:.9g}"),
            "polarization": pol, "condition": "full_on"}


def _begin(height_um, *, rig, out_dir, pixel_size_um, brdf_lobes, eta, specular_albedo, diffuse_albedo,
           single_scatter_albedo, optics, camera, noise, motion_px, seed, complements, exposure,
           progress, region) -> _Session:
    """Check the options, make the folders, draw the scene; the capture sequence and motion."""
    rig = load_rig(rig)
    camera = camera or CameraModel()
    if noise not in ("realistic", "none"):
        raise ValueError(f"noise must be 'realistic' or 'none', got {noise!r}")
    if exposure not in ("per_condition", "shared"):
        raise ValueError(f"exposure must be 'per_condition' or 'shared', got {exposure!r}")
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)):
        raise ValueError(f"seed must be an integer, got {seed!r}")  # noqa: TRY004 (bad input: ValueError)
    report = progress or noop
    region_spec = normalize_region(region)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    gt_dir = out / "ground_truth"
    gt_dir.mkdir(exist_ok=True)
    ss = np.random.SeedSequence(int(seed))
    rng_albedo, rng_motion, rng_noise = (np.random.default_rng(s) for s in ss.spawn(3))

    report(0.0, "preparing the scene")
    scene, lobes_key, eta = _prepare(height_um, pixel_size_um, brdf_lobes, eta, specular_albedo,
                                     diffuse_albedo, single_scatter_albedo, optics, rng_albedo)
    sequence = capture_sequence(rig, complements=complements)
    conds: list[Condition] = []
    for c, _ in sequence:
        if c not in conds:
            conds.append(c)
    offsets = motion_offsets(len(sequence), float(motion_px), rng_motion)
    return _Session(rig, camera, noise, exposure, region_spec, out, gt_dir, report, scene, lobes_key,
                    eta, sequence, conds, offsets, rng_noise)


def _meter_shared(st: _Session) -> None:
    """One exposure for the whole session, from the brightest frame (full-on through the
    parallel analyser, kept for the capture); an OLAT rig without full-on renders every
    condition once more to meter it."""
    if any(c.name == "full_on" for c in st.conds):
        first = st.render(st.conds[0])
        st.cache[st.conds[0]] = first
        peak = _meter(first.image(st.bright_pol), st.camera)
    else:
        peak = 0.0
        for i, c in enumerate(st.conds):
            peak = max(peak, _meter(st.render(c).image(st.bright_pol), st.camera))
            st.report(0.4 * (i + 1) / len(st.conds), f"metering {c.tag}")
        st.base = 0.4
    if not peak > 0:
        raise ValueError("the simulated frames are black (no light reaches the camera)")
    st.exposure_s = _exposure_for(peak, st.camera)


def _capture(st: _Session) -> None:
    """Each condition: rendered once, metered (``per_condition``), then each of its
    polarizations shifted by the frame's motion, through the camera and written."""
    for ci, cond in enumerate(st.conds):
        rendered = st.cache.pop(cond, None) or st.render(cond)
        if st.exposure == "per_condition":
            peak = _meter(rendered.image(st.bright_pol), st.camera)
            if peak > 0:
                st.exposure_s = _exposure_for(peak, st.camera)
            elif not st.exposure_s > 0:  # a black first condition: nothing to meter yet
                raise ValueError(f"the simulated {cond.tag} frame is black (no light reaches the camera)")
        st.exposures[cond.tag] = st.exposure_s
        for c2, pol in st.sequence:
            if c2 != cond:
                continue
            idx = st.sequence.index((c2, pol))
            dx, dy = (float(x) for x in st.offsets[idx])
            radiance = _shift(rendered.image(pol), dx, dy)
            pixels = apply_camera(radiance, exposure_s=st.exposure_s, camera=st.camera, noise=st.noise,
                                  rng=st.rng_noise)
            entry = _write_frame(st.out, pixels, st.scene, st.rig, cond, pol, st.exposure_s)
            st.frames.append((idx, entry))
            st.motion.append((idx, {"file": entry["file"], "offset_px": [round(dx, 6), round(dy, 6)]}))
        st.report(st.base + (1.0 - st.base) * 0.9 * (ci + 1) / len(st.conds), f"rendered {cond.tag}")


def _finish(st: _Session, height_um, *, subject, motion_px, seed, complements,
            client_session_id) -> Path:
    """Ground truth maps, ``session.json`` and ``ground_truth/truth.json``."""
    region_spec = st.region_spec
    frames = [e for _, e in sorted(st.frames, key=lambda t: t[0])]
    motion = [e for _, e in sorted(st.motion, key=lambda t: t[0])]
    st.report(0.92, "writing the ground truth")
    height = np.asarray(height_um, np.float32)
    _write_ground_truth(st.gt_dir, height, st.scene)
    lobes = [{"m": m, "weight": wt} for m, wt in st.lobes_key]
    if client_session_id is None:
        client_session_id = _client_session_id(height, st.rig, lobes, st.eta, st.noise, motion_px, seed,
                                               st.scene.px, subject, region_spec, complements,
                                               st.exposure)
    manifest = _manifest(client_session_id, subject, region_spec, st.rig, st.scene, frames)
    if st.calibration is not None:
        manifest["calibration"] = st.calibration
    centre = np.array([(_GRID // 2) * _GRID + _GRID // 2])
    flat_spec = float(_sphere_table(st.lobes_key, st.eta).ensure(centre)[_GRID // 2, _GRID // 2, 0])
    truth = _truth(subject=subject, region_spec=region_spec, seed=seed, scene=st.scene, rig=st.rig,
                   lobes=lobes, eta=st.eta, flat_spec=flat_spec, camera=st.camera, noise=st.noise,
                   exposure=st.exposure, exposures=st.exposures, motion_px=motion_px, motion=motion,
                   height=height)
    _write_json(st.gt_dir / "truth.json", truth)
    path = _write_json(st.out / "session.json", manifest)
    st.report(1.0, "done")
    return path
