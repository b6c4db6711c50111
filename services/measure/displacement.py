"""Displacement from the written normals (docs/measurement.md section 3.6): orthographic, or
perspective when the manifest gives ``camera.intrinsics``, with :func:`services.integrate.integrate_normals`.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from services.errors import InvalidInput
from services.progress import Progress
from services.session import Session

__all__ = ["DISPLACEMENT_MEANING", "integrate", "integrate_displacement", "working_distance_um"]

DISPLACEMENT_MEANING = {
    "orthographic": "height along the camera's +z (towards the camera), zero mean; x, y at pixel_size_um",
    "perspective": "height along the optical axis (+z towards the camera) = working_distance_um * "
                   "(mean(d) - d), d the relative depth of the perspective integration; zero mean",
}


def integrate(m, progress: Progress) -> None:
    """Phase ``integrate``: the displacement map and the camera model of the report."""
    with m.timer("integrate"):
        m.disp, m.camera_model = integrate_displacement(m.sess, m.normals, progress)
    if m.plan.unused_intrinsics:
        m.warnings.append(f"camera.intrinsics: {', '.join(m.plan.unused_intrinsics)} not used "
                          "(only the pinhole fx, fy, cx, cy)")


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
