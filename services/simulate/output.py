"""What a simulated session writes: frame EXRs, the ground truth maps, ``session.json``
(schema ``microgeo.capture/1``, SPEC section 4) and ``ground_truth/truth.json`` (schema
``microgeo.simulation-truth/1``).

Every EXR carries a fixed ``DateTime`` (OpenImageIO writes the wall clock otherwise), so the
same inputs and seed give byte-identical files, hence the same sha256 and object-store keys.
"""

from __future__ import annotations

import hashlib
import json
import re
from dataclasses import asdict
from pathlib import Path
from typing import Any

import numpy as np

from services import brdf
from services.files import atomic_write_text, sha256_file
from services.imageio import write_exr
from services.rigs import Rig
from services.simulate.camera import CameraModel
from services.simulate.frames import _POL_TAG, Condition
from services.simulate.scene import _Scene

__all__ = ["TRUTH_SCHEMA"]

TRUTH_SCHEMA = "microgeo.simulation-truth/1"
_EXR_EXTRA = {"DateTime": "1970:01:01 00:00:00"}
_NUMBER_LIST = re.compile(r"\[\s*([-+0-9.eE,\s]*?)\s*\]")
_GROUND_TRUTH_MAPS = {"height": "height.exr", "normals": "normals.exr",
                      "specular_albedo": "specular_albedo.exr", "diffuse_albedo": "diffuse_albedo.exr",
                      "single_scatter_albedo": "single_scatter_albedo.exr"}


def _write_frame(out: Path, pixels: np.ndarray, scene: _Scene, rig: Rig, cond: Condition, pol: str,
                 exposure_s: float) -> dict[str, Any]:
    """Write one frame's EXR; returns its ``session.json`` entry."""
    name = f"{cond.tag}_{_POL_TAG[pol]}.exr"
    path = write_exr(out / name, pixels, kind="image", pixel_size_um=scene.px,
                     source=f"microgeo simulate ({rig.id}, {cond.name}, {pol})", extra=_EXR_EXTRA)
    entry: dict[str, Any] = {"file": name, "condition": cond.name, "polarization": pol,
                             "sha256": sha256_file(path), "exposure_s": round(exposure_s, 9)}
    if cond.name == "point":
        entry["direction"] = [round(float(c), 6) for c in cond.direction]
    if cond.name == "olat":
        entry["light"] = cond.light
    return entry


def _write_ground_truth(gt_dir: Path, height: np.ndarray, scene: _Scene) -> None:
    """``height.exr`` (displacement), ``normals.exr`` and the three albedo maps."""
    for name, pixels, kind in (("height", height, "displacement"), ("normals", scene.n, "normal"),
                               ("specular_albedo", scene.rho_s, "specular_albedo"),
                               ("diffuse_albedo", scene.rho_d, "diffuse_albedo"),
                               ("single_scatter_albedo", scene.rho_ss, "single_scatter_albedo")):
        write_exr(gt_dir / f"{name}.exr", pixels, kind=kind, pixel_size_um=scene.px,
                  units="um" if kind == "displacement" else None, source="microgeo simulate (ground truth)",
                  extra=_EXR_EXTRA)


def _client_session_id(height: np.ndarray, rig: Rig, lobes, eta, noise, motion_px, seed, px, subject,
                       region_spec, complements, exposure) -> str:
    """``sim/<rig id>/<subject>/<region>/<digest of the inputs>``: the same inputs, the same id."""
    dig = hashlib.sha256()
    dig.update(np.ascontiguousarray(height).tobytes())
    dig.update(json.dumps([rig.to_dict(), lobes, eta, noise, motion_px, seed, px, subject,
                           region_spec, complements, exposure], sort_keys=True, default=str).encode())
    return f"sim/{rig.id}/{subject}/{region_spec}/{dig.hexdigest()[:16]}"


def _manifest(client_session_id: str, subject: str, region_spec: str, rig: Rig, scene: _Scene,
              frames: list[dict[str, Any]]) -> dict[str, Any]:
    h, w = scene.shape
    return {
        "schema": "microgeo.capture/1",
        "client_session_id": client_session_id,
        "subject": {"id": subject, "region": region_spec},
        "rig": rig.to_manifest(),
        "camera": {"pixel_size_um": scene.px, "width": int(w), "height": int(h),
                   "black_level": 0.0, "white_level": 1.0, "view": [0.0, 0.0, 1.0]},
        "frames": frames,
    }


def _truth(*, subject: str, region_spec: str, seed: int, scene: _Scene, rig: Rig, lobes, eta: float,
           flat_spec: float, camera: CameraModel, noise: str, exposure: str,
           exposures: dict[str, float], motion_px: float, motion: list[dict[str, Any]],
           height: np.ndarray) -> dict[str, Any]:
    h, w = scene.shape
    return {
        "schema": TRUTH_SCHEMA,
        "generator": "services.simulate",
        "subject": subject, "region": region_spec, "seed": int(seed),
        "pixel_size_um": scene.px, "width": int(w), "height": int(h),
        "rig": rig.to_dict(),
        "brdf": {"lobes": lobes, "eta": eta},
        "optics": {**asdict(scene.optics),
                   "single_scatter": "Lambertian on the surface normal, polarization preserving",
                   "subsurface": "Lambertian on the blurred normal, spread by the profile, times rho_d/pi on exit"},
        "fresnel_hemispherical_average": brdf.hemispherical_fresnel_average(eta, n=64),
        "specular_full_on_flat_sphere": flat_spec,
        "camera": {**asdict(camera), "noise": noise, "exposure": exposure, "exposure_s": exposures,
                   "black_level": 0.0, "white_level": 1.0,
                   "radiance_from_pixel": "radiance = pixel / (exposure_s * sensitivity)"},
        "motion": {"motion_px": float(motion_px),
                   "convention": "frame(x, y) = reference(x - dx, y - dy); x columns, y rows; "
                                 "the first frame is the reference",
                   "frames": motion},
        "maps": dict(_GROUND_TRUTH_MAPS),
        "statistics": {"height_rms_um": float(height.std()),
                       "rms_slope": float(np.sqrt(np.mean((scene.n[..., 0] ** 2 + scene.n[..., 1] ** 2)
                                                          / scene.n[..., 2] ** 2)))},
    }


def _json_text(data: Any) -> str:
    """Indented JSON with lists of numbers (vectors, offsets) kept on one line."""
    text = json.dumps(data, indent=2)
    return _NUMBER_LIST.sub(lambda m: "[" + ", ".join(p.strip() for p in m.group(1).split(",")) + "]"
                            if m.group(1).strip() else "[]", text) + "\n"


def _write_json(path: Path, data: Any) -> Path:
    return atomic_write_text(path, _json_text(data))
