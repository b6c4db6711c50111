"""The exemplar folder (SPEC section 5; docs/measurement.md section 5): the maps, ``brdf.json``,
``previews/`` and ``report.json``, written into a temporary folder beside the destination and
renamed into place at the end, so a failure leaves nothing partial.
"""

from __future__ import annotations

import json
import math
import os
import shutil
import tempfile
from pathlib import Path
from typing import Any

import numpy as np

from services import brdf, photometry
from services.errors import InvalidInput
from services.files import sha256_file
from services.imageio import write_exr
from services.measure.displacement import DISPLACEMENT_MEANING
from services.progress import Progress

__all__ = ["EXEMPLAR_FILES", "NOT_MEASURED_UNPOLARIZED", "REPORT_SCHEMA", "UNPOLARIZED_EXEMPLAR_FILES", "build_report", "commit", "temporary_folder", "write_exemplar",
           "write_json"]

REPORT_SCHEMA = "microgeo.exemplar-report/1"
EXEMPLAR_FILES = ("normals.exr", "diffuse_normals.exr", "displacement.exr", "specular_albedo.exr",
                  "diffuse_albedo.exr", "single_scatter_albedo.exr", "brdf.json", "report.json")
#: What an unpolarized (photometric stereo) exemplar holds: no specular or single-scattering
#: albedo; its ``brdf.json`` is the placeholder of :func:`write_exemplar` (``"measured": false``).
UNPOLARIZED_EXEMPLAR_FILES = tuple(f for f in EXEMPLAR_FILES
                                   if f not in ("specular_albedo.exr", "single_scatter_albedo.exr"))
#: The maps an unpolarized session cannot give (report.json's ``not_measured``).
NOT_MEASURED_UNPOLARIZED = ("specular_albedo", "single_scatter_albedo", "brdf")


def temporary_folder(out_dir: Path) -> Path:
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


def commit(tmp: Path, out_dir: Path) -> None:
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


def write_json(path: Path, data: Any) -> None:
    path.write_text(json.dumps(data, indent=2, allow_nan=False) + "\n", encoding="utf-8")


def write_exemplar(m, progress: Progress) -> None:
    """Phase ``write``: the six maps, ``brdf.json`` and the previews into ``m.tmp``."""
    sess, fit = m.sess, m.fit
    with m.timer("write"):
        source = json.dumps({"generator": "microgeo.measure", "session": sess.manifest.get("client_session_id"),
                             "rig": sess.rig_id, "inputs_sha256": m.inputs_sha256}, separators=(",", ":"))
        px = sess.pixel_size_um
        units = m.plan.radiometry.units  # "reflectance", or "camera" without a calibration
        maps = {
            "normals.exr": (m.normals, "normal", None),
            "diffuse_normals.exr": (m.n_diff.astype(np.float32), "normal", None),
            "displacement.exr": (m.disp.astype(np.float32), "displacement", "um"),
            "diffuse_albedo.exr": (np.maximum(m.rho_d, 0.0).astype(np.float32), "diffuse_albedo", units),
        }
        if m.plan.polarized:  # an unpolarized session has no specular layers (docs/measurement.md 5)
            maps["specular_albedo.exr"] = (m.spec_alb, "specular_albedo", units)
            maps["single_scatter_albedo.exr"] = (m.ss_map.astype(np.float32), "single_scatter_albedo", units)
        for name, (pixels, kind, units) in maps.items():
            write_exr(m.tmp / name, pixels, kind=kind, pixel_size_um=px, units=units, source=source)
        used_lobes = fit.lobes if fit is not None else [dict(lobe) for lobe in brdf.DEFAULT_LOBES]
        doc: dict[str, Any] = {
            "lobes": [{"m": round(lb["m"], 6), "weight": round(lb["weight"], 6)} for lb in used_lobes],
            "eta": m.plan.eta,
            "residual": None if fit is None else round(fit.residual, 6),
            "fitted": fit is not None,
            "single_scatter_constant": m.sc_used,
            "radiometry": m.plan.radiometry.record(),
            "tabulated": brdf.tabulate_lobe(used_lobes, n_theta=90),
        }
        if not m.plan.polarized:
            from services.measure.plan import UNPOLARIZED_NOTE

            doc["measured"] = False
            doc["reason"] = UNPOLARIZED_NOTE
        if fit is not None:
            doc["confidence"] = {"sigma": {k: round(v, 6) for k, v in fit.sigma.items()},
                                 "relative": {k: round(v, 5) for k, v in fit.confidence().items()}}
            doc["measured"] = fit.table
            doc["pixels"] = fit.n_pixels
            doc["theta_h_max_deg"] = fit.theta_max_deg
            doc["single_scatter_scale"] = round(fit.single_scatter_scale, 5)
            doc["normal_noise_deg"] = round(math.degrees(m.normal_noise or 0.0), 4)
            doc["posterior_spread_deg"] = round(math.degrees(fit.normal_sigma_rad), 4)
            doc["iterations"] = m.history
            if fit.resolution is not None:  # whether the data resolve two lobes (brdf_fit.lobe_resolution)
                doc["resolution"] = fit.resolution
            if fit.notes:
                doc["notes"] = fit.notes
        brdf.load_brdf(doc)  # the same validation readers apply
        write_json(m.tmp / "brdf.json", doc)
        m.brdf_doc = doc
        _write_previews(m.tmp / "previews", maps)


def _report_head(m) -> dict[str, Any]:
    """The fields every ``report.json`` starts with."""
    sess = m.sess
    return {"schema": REPORT_SCHEMA, "session": _session_record(m), "inputs_sha256": m.inputs_sha256,
            "pixel_size_um": sess.pixel_size_um, "width": sess.width, "height": sess.height}


def build_report(m) -> dict[str, Any]:
    """``report.json`` (``microgeo.exemplar-report/1``) without its ``timings``."""
    if not m.plan.polarized:
        return _unpolarized_report(m)
    sess, plan, normals, cal, fit = m.sess, m.plan, m.normals, m.cal, m.fit
    doc, rho_d, disp, layers = m.brdf_doc, m.rho_d, m.disp, m.layers
    tilt = _tilt_deg(normals)
    return {
        **_report_head(m),
        "channel_weights": [round(float(w), 5) for w in m.weights],
        "saturated_fraction": {k: round(float(v.mean()), 5) for k, v in sess.saturated.items()},
        "motion": m.motion_report,
        "normals": {
            "integrable_projection": plan.integrable,
            "tilt_deg": _stats(tilt),
            "rms_slope": float(np.sqrt(np.mean((normals[..., 0] ** 2 + normals[..., 1] ** 2)
                                               / np.maximum(normals[..., 2], 1e-6) ** 2))),
            "raw_vs_integrable_deg": _stats(_angles_deg(m.normals_raw, normals)),
            "specular_vs_diffuse_deg": _stats(_angles_deg(normals, m.n_diff)),
            "beyond_calibrated_tilt": float(np.mean(_tilt_deg(m.normals_raw) > cal.valid_tilt_deg("specular"))),
        },
        "camera": m.camera_model,
        "displacement": {"units": "um", "meaning": DISPLACEMENT_MEANING[m.camera_model["model"]],
                         "rms": float(np.std(disp)), "min": float(disp.min()), "max": float(disp.max())},
        "radiometry": plan.radiometry.record(),
        "specular_albedo": _stats(m.spec_alb),
        "diffuse_albedo_mean_rgb": [float(v) for v in np.mean(rho_d.reshape(-1, rho_d.shape[-1]) if rho_d.ndim == 3
                                                              else rho_d.reshape(-1, 1), axis=0)],
        "single_scatter": {"constant": m.sc_used, "eta": plan.eta,
                           "hemispherical_fresnel_average": brdf.hemispherical_fresnel_average(plan.eta),
                           "map_mean": float(m.ss_map.mean()),
                           "model_estimate_mean": float(layers.single_scatter_albedo.mean()),
                           "polarization_preserving_reflectance_mean": float(m.r_pp.mean())},
        "brdf": {"fitted": fit is not None, "lobes": doc["lobes"], "residual": doc["residual"],
                 "confidence": doc.get("confidence"), "resolution": doc.get("resolution"),
                 "iterations": m.history,
                 "flash_irradiance": plan.flash_irradiance if m.s_point is not None else None,
                 "normal_noise_deg": doc.get("normal_noise_deg")},
        "calibration": {"kind": cal.kind, "valid_tilt_deg": round(cal.valid_tilt_deg("specular"), 2),
                        "white": [float(v) for v in cal.white], "sphere_radiance": plan.radiance},
        "warnings": m.warnings,
    }


def _session_record(m) -> dict[str, Any]:
    sess, plan = m.sess, m.plan
    return {"client_session_id": sess.manifest.get("client_session_id"),
            "subject": sess.manifest.get("subject"), "rig": {"id": sess.rig_id, "kind": sess.rig_kind},
            "mode": plan.mode, "complements": plan.complements, "frames": len(sess.frames),
            "session_json_sha256": sha256_file(sess.root / "session.json")}


def _unpolarized_report(m) -> dict[str, Any]:
    """``report.json`` of an unpolarized (photometric stereo) exemplar: what was measured,
    and ``not_measured`` with the reason."""
    from services.measure.plan import UNPOLARIZED_NOTE

    sess, plan, normals, rho_d, disp = m.sess, m.plan, m.normals, m.rho_d, m.disp
    return {
        **_report_head(m),
        "saturated_fraction": {k: round(float(v.mean()), 5) for k, v in sess.saturated.items()},
        "motion": m.motion_report,
        "method": "robust photometric stereo (Woodham 1980; each pixel's darkest 30 % and brightest 20 % "
                  "of observations left out) on the unpolarized OLAT stack",
        "not_measured": list(NOT_MEASURED_UNPOLARIZED),
        "not_measured_reason": UNPOLARIZED_NOTE,
        "files": list(UNPOLARIZED_EXEMPLAR_FILES),
        "normals": {
            "source": "photometric stereo (diffuse normals)",
            "integrable_projection": plan.integrable,
            "tilt_deg": _stats(_tilt_deg(normals)),
            "rms_slope": float(np.sqrt(np.mean((normals[..., 0] ** 2 + normals[..., 1] ** 2)
                                               / np.maximum(normals[..., 2], 1e-6) ** 2))),
            "raw_vs_integrable_deg": _stats(_angles_deg(m.normals_raw, normals)),
        },
        "camera": m.camera_model,
        "displacement": {"units": "um", "meaning": DISPLACEMENT_MEANING[m.camera_model["model"]],
                         "rms": float(np.std(disp)), "min": float(disp.min()), "max": float(disp.max())},
        "radiometry": plan.radiometry.record(),
        "specular_albedo": None,
        "diffuse_albedo_mean_rgb": [float(v) for v in np.mean(rho_d.reshape(-1, rho_d.shape[-1]) if rho_d.ndim == 3
                                                              else rho_d.reshape(-1, 1), axis=0)],
        "single_scatter": None,
        "brdf": {"fitted": False, "measured": False, "lobes": m.brdf_doc["lobes"],
                 "reason": "no polarization: the specular lobe cannot be separated from the subsurface light"},
        "calibration": {"kind": "photometric stereo (no gradient forward model)",
                        "lights": len(sess.olat_frames("none"))},
        "warnings": m.warnings,
    }


def _stats(values: np.ndarray) -> dict[str, float]:
    """Mean, median, 90th and 99th percentile and maximum: the order statistics partition one
    float64 copy in place (the same values as from separate copies; one copy of the frame)."""
    v = np.array(values, dtype=np.float64).ravel()
    mean, top = float(v.mean()), float(v.max())
    median = float(np.median(v, overwrite_input=True))
    p90 = float(np.percentile(v, 90, overwrite_input=True))
    p99 = float(np.percentile(v, 99, overwrite_input=True))
    return {"mean": mean, "median": median, "p90": p90, "p99": p99, "max": top}


#: Image rows per block of the report's per-pixel maps (angles between normal maps).
REPORT_BLOCK_ROWS = 64


def _angles_deg(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """:func:`services.photometry.angular_error_deg` of two normal maps, per block of rows
    (per pixel: the same values; its float64 temporaries are one block)."""
    if a.ndim != 3 or a.shape != b.shape:
        return photometry.angular_error_deg(a, b)
    parts = [photometry.angular_error_deg(a[r:r + REPORT_BLOCK_ROWS], b[r:r + REPORT_BLOCK_ROWS])
             for r in range(0, a.shape[0], REPORT_BLOCK_ROWS)]
    return np.concatenate(parts, axis=0)


def _tilt_deg(n: np.ndarray) -> np.ndarray:
    return np.degrees(np.arccos(np.clip(n[..., 2], -1.0, 1.0)))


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
