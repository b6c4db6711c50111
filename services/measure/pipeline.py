"""``process_session``: a capture session folder in, an exemplar folder out (SPEC section 5).

The session is read and validated and the :class:`~services.measure.plan.MeasurementPlan`
decided (phase ``load``, before anything is written); then :data:`PHASES` run in order over
one :class:`~services.measure.state.Measurement`, under one
:class:`~services.measure.phases.PhaseProgress` that reports each phase's start and times the
named stages of ``report.json``'s ``timings``.
"""

from __future__ import annotations

import os
import shutil
from pathlib import Path
from typing import Any

import numpy as np

from services import brdf
from services.errors import InvalidInput
from services.measure.displacement import integrate
from services.measure.frames import read_frames
from services.measure.images import polarization_images
from services.measure.layers import albedos, diffuse, integrable
from services.measure.output import (
    build_report,
    commit,
    temporary_folder,
    write_exemplar,
    write_json,
)
from services.measure.phases import Phase, PhaseProgress
from services.measure.plan import UNPOLARIZED_NOTE, MeasurementPlan, check_options, plan_measurement
from services.measure.registration import compensate
from services.measure.rounds import brdf_rounds
from services.measure.state import Measurement
from services.progress import Progress
from services.session import Session, load_session

__all__ = ["PHASES", "UNCALIBRATED_NOTE", "load", "process_session"]

UNCALIBRATED_NOTE = ("no radiometric calibration (session.json has no calibration.radiometric): the albedo "
                     "maps are camera values, not reflectance (radiometry.units 'camera')")

#: The phases after ``load``, in order: (name, share of the progress bar, message, function).
PHASES = (
    Phase("motion", 0.05, 0.25, "compensating motion", compensate, applies=lambda plan: plan.compensate_motion),
    Phase("images", 0.25, 0.25, None, polarization_images, applies=lambda plan: plan.polarized),
    # "normals and albedos", "fitting the BRDF" per round
    Phase("brdf", 0.25, 0.78, None, brdf_rounds, applies=lambda plan: plan.polarized),
    Phase("diffuse", 0.78, 0.82, "diffuse normals and albedo", diffuse),  # unpolarized: photometric stereo
    Phase("normals", 0.78, 0.82, None, integrable),
    Phase("integrate", 0.82, 0.9, "integrating the displacement", integrate),
    Phase("albedos", 0.9, 0.9, None, albedos, applies=lambda plan: plan.polarized),
    Phase("write", 0.9, 1.0, "writing the exemplar", write_exemplar),
)


def load(session_dir: str | os.PathLike, phases: PhaseProgress, *, check_hashes: bool,
         **options: Any) -> tuple[Session, MeasurementPlan, dict]:
    """Phase ``load``: read and validate the session (:func:`services.session.load_session`),
    decide the plan, and read and check every frame (:func:`services.measure.frames.read_frames`:
    the frames held and those streamed); InvalidInput names what is wrong or missing."""
    phases.report(0.0, "reading the session")
    with phases.timer("load"):
        sess = load_session(session_dir, check_hashes=check_hashes, read_pixels=False)
        try:
            plan = plan_measurement(sess, **options)
        except InvalidInput:  # a frame's own problem is named first (the frames are checked first)
            for f in sess.frames:
                sess.pixels(f)
                sess.release(only={f.file})
            raise
        if plan.radiometry.gain is not None:  # camera values -> the rig model's radiance units
            sess.apply_gain(np.asarray(plan.radiometry.gain))
        frames = read_frames(sess, plan)  # every frame checked; some held, the others streamed
    return sess, plan, frames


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
    block_rows: int | None = None,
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
    block_rows : int, optional
        Image rows per block of the per-pixel stages (the layered model's Newton solves, the
        per-rig correction, the table lookups); default about ``photometry.BLOCK_PIXELS``
        pixels. Bounds their memory; the outputs are bit for bit the same for any value.

    Returns
    -------
    dict: the report written as ``report.json``.

    Raises
    ------
    InvalidInput
        A bad session (the message names the frame or field and the problem); nothing is
        left in ``out_dir``.
    """
    phases = PhaseProgress(progress)
    check_options(sc_constant, brdf_iterations, block_rows=block_rows)
    out_dir = Path(out_dir)
    sess, plan, frames = load(session_dir, phases, check_hashes=check_hashes, sc_constant=sc_constant,
                      compensate_motion=compensate_motion, brdf_iterations=brdf_iterations,
                      integrable=integrable, eta=eta, single_scatter_sigma_px=single_scatter_sigma_px,
                      block_rows=block_rows)
    tmp = temporary_folder(out_dir)
    try:
        warnings = [plan.motion_note] if plan.motion_note else []
        if plan.radiometry.units == "camera":
            warnings.append(UNCALIBRATED_NOTE)
        if not plan.polarized:
            warnings.append(UNPOLARIZED_NOTE)
        m = Measurement(sess=sess, plan=plan, tmp=tmp, phases=phases, frames=frames, aligned=frames,
                        warnings=warnings)
        phases.run(PHASES, m, plan)
        report = build_report(m)
        report["timings"] = phases.timings()  # seconds
        write_json(tmp / "report.json", report)
        commit(tmp, out_dir)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    phases.report(1.0, "done")
    return report
