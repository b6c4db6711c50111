"""Scan ingestion on the real scan (issue 17, items 1 and 2): ``microgeo bench scan --json``.

Imports Lee Perry-Smith from its GLB, tangent-space normal map and 8-bit JPEG displacement
(``services.scan_mesh.import_scan``, read in place from ``../shared/data``) and reports:

- ``integration``: the band correlation of the displacement integrated from the tangent
  normals with the shipped displacement (the band both contain: a difference of Gaussians at
  0.75 and 8 normal-map texels, 2.9 to 37 texels of the 4K map) and the height scale fitted on
  it (micrometres per grey level; 24.0 from ``services.scan.calibrate_height_scale_um``).
- ``quantization``: the displacement's lattice step, noise and JPEG block ratio.
- ``axis_energy``: ``services.metrics.axis_energy`` per region before and after the
  reconstruction, on a 256^2 crop of the region's largest inscribed square upsampled 4x with
  bicubic interpolation (a 1024^2 crop at 16K, as issue 17 measured it; detail band sigma 16
  px there), in texture pixels and in surface metric (``aspect`` = median 3-D length of a
  texel along x over along y in the crop), the latter also split into its x and y parts (the
  forehead's horizontal wrinkles are real y-axis energy).
- ``mesostructure``: the reconstruction's agreement with the shipped displacement (low band
  below 16 texels, mid band 2 to 16 texels, inside the face regions).
- ``world_roundtrip``: the tangent normals taken to world space with the mesh's frames and
  imported again as a world-space map: the largest angular change (degrees).
- ``landmark_regions``: the region mask found from facial landmarks against the hand-made one
  (:func:`landmark_figures`).

Skipped, with the reason, where ``../shared/data/lee-perry-smith`` is absent.
"""

from __future__ import annotations

import argparse
import resource
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

CROP = 256  # 4K texels: 1024^2 at 16K


def _crop_measures(h, frames, mask, label, *, factor: int = 4) -> dict[str, float]:
    import cv2

    from services.metrics.axis_energy import axis_energy
    from services.metrics.report import inscribed_window

    r0, c0, hh, ww = inscribed_window(mask == label)
    side = min(CROP, hh)
    cr, cc = r0 + hh // 2, c0 + ww // 2
    sl = (slice(cr - side // 2, cr + side // 2), slice(cc - side // 2, cc + side // 2))
    f = h.shape[0] // frames.step_um_x.shape[0]  # the frames are at the normal map's size
    sl1 = tuple(slice(v.start // f, -(-v.stop // f)) for v in sl)
    sx, sy = frames.step_um_x[sl1], frames.step_um_y[sl1]
    ok = (sx > 0) & (sy > 0)
    aspect = float(np.median(sx[ok] / sy[ok])) if ok.any() else 1.0
    up = cv2.resize(np.ascontiguousarray(h[sl], np.float64), (side * factor, side * factor),
                    interpolation=cv2.INTER_CUBIC)
    return {
        "texture": axis_energy(up, detail_sigma_px=16.0),
        "surface": axis_energy(up, detail_sigma_px=16.0, aspect=aspect),
        "surface_x": axis_energy(up, detail_sigma_px=16.0, aspect=aspect, axis="x"),
        "surface_y": axis_energy(up, detail_sigma_px=16.0, aspect=aspect, axis="y"),
        "aspect": aspect,
        "crop": [int(cr - side // 2), int(cc - side // 2), int(side)],
    }


def lps_figures(*, crossover_px: float = 48.0, regions: tuple[int, ...] = (1, 2, 3, 4, 5),
                roundtrip: bool = True, landmark_regions: bool = True) -> dict[str, Any]:
    """All figures of this benchmark (the module docstring); raises ``InvalidInput`` without
    the data."""
    import cv2

    from services import scan as lps
    from services import scan_mesh, tangent
    from services.regions import LABEL_REGIONS

    d = lps.require_lps_data_dir()
    unit_um = lps._DEFAULT_CM_PER_UNIT * 1e4
    t0 = time.perf_counter()
    r = scan_mesh.import_scan(
        d / lps.MESH_FILE, d / lps.NORMAL_FILE, normal_space="tangent",
        displacement_path=d / lps.DISPLACEMENT_FILE, uv_origin="top", unit_um=unit_um,
        crossover_px=crossover_px,
    )
    wall = time.perf_counter() - t0
    frames = r["frames"]
    mask = lps.region_mask(r["displacement_um"].shape)
    before, after = r["displacement_um"], r["mesostructure_um"]
    axis = {}
    for label in regions:
        axis[LABEL_REGIONS[label]] = {
            "before": _crop_measures(before, frames, mask, label),
            "after": _crop_measures(after, frames, mask, label),
        }
    # The bands inside the face regions' bounding box (with a margin for the filters).
    rows, cols = np.nonzero(mask)
    box = (slice(max(rows.min() - 64, 0), rows.max() + 65),
           slice(max(cols.min() - 64, 0), cols.max() + 65))
    sel = mask[box] > 0

    def blur(x, s):
        return cv2.GaussianBlur(x, (0, 0), s, borderType=cv2.BORDER_REFLECT)

    a64, b64 = before[box].astype(np.float64), after[box].astype(np.float64)
    lo_a, lo_b = blur(a64, 16), blur(b64, 16)
    mid_a, mid_b = blur(a64, 2) - lo_a, blur(b64, 2) - lo_b
    meso = {
        "low_corr": float(np.corrcoef(lo_a[sel], lo_b[sel])[0, 1]),
        "low_rmse_um": float(np.sqrt(np.mean((lo_a - lo_b)[sel] ** 2))),
        "mid_corr": float(np.corrcoef(mid_a[sel], mid_b[sel])[0, 1]),
        "mid_std_um": [float(mid_a[sel].std()), float(mid_b[sel].std())],
        "crossover_px": float(crossover_px),
    }
    out: dict[str, Any] = {
        "wall_s_import": wall,
        "timings_s": r["timings_s"],
        "pixel_size_um": {"normals": r["pixel_size_um"],
                          "displacement": r["displacement_pixel_size_um"]},
        "integration": r["agreement"],
        "net_slope_removed": r["net_slope_removed"],
        "normal_green": r["normal_green"],
        "height_scale_um": r["height_scale_um"],
        "quantization": r["quantization"],
        "axis_energy": axis,
        "mesostructure": meso,
    }
    if roundtrip:
        from services.imageio import write_exr

        world = tangent.tangent_to_world(r["tangent_normals"], frames)
        world[~frames.mask] = (0.0, 0.0, 1.0)
        with tempfile.TemporaryDirectory() as tmp:
            p = write_exr(Path(tmp) / "world.exr", world, kind="normal",
                          pixel_size_um=r["pixel_size_um"])
            r2 = scan_mesh.import_scan(d / lps.MESH_FILE, p, normal_space="world",
                                       uv_origin="top", unit_um=unit_um)
        dots = np.clip((r2["tangent_normals"] * r["tangent_normals"]).sum(2), -1, 1)
        err = np.degrees(np.arccos(dots))[frames.mask]
        out["world_roundtrip"] = {"max_deg": float(err.max()), "p99_deg": float(np.percentile(err, 99))}
    if landmark_regions:
        out["landmark_regions"] = landmark_figures(d, r["displacement_um"].shape)
    out["peak_rss_gb"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1e6
    return out


def landmark_figures(d: Path, shape: tuple[int, int]) -> dict[str, Any]:
    """Region masks from facial landmarks (issue 17, item 3; ``services.landmarks``) on the
    scan's mesh and colour map, against the hand-made mask (``services/data/lps_regions.json``)
    at the displacement's size: per-region IoU and recall, the labelled agreement, the model's
    face score and the stage times. Skipped, with the reason, where the model is not installed."""
    import cv2

    from services import landmarks
    from services import scan as lps
    from services.scan_mesh import load_mesh

    if not landmarks.default_model_path().is_file():
        return {"skipped": f"no face-landmark model at {landmarks.default_model_path()} (make setup installs it)"}
    t0 = time.perf_counter()
    mesh = load_mesh(d / lps.MESH_FILE)
    albedo = cv2.imread(str(d / lps.COLOUR_FILE))[..., ::-1].copy()
    labels, report, _, _ = landmarks.landmark_region_mask(mesh, albedo, shape, uv_origin="top")
    agree = landmarks.region_agreement(labels, lps.region_mask(shape))
    return {"size": list(shape), "wall_s": time.perf_counter() - t0, "face_score": report["face_score"],
            "landmarks_on_mesh": report["landmarks_on_mesh"], "view": report["view"],
            "frontal": report["frontal"], "front": report["front"],
            "timings_s": report.get("timings_s"), "agreement_with_hand_mask": agree}


def run(args: argparse.Namespace) -> dict:
    from services import scan as lps

    if lps.lps_data_dir() is None:
        return {"skipped": "../shared/data/lee-perry-smith is absent (set MICROGEO_SHARED_DATA)"}
    quick = bool(getattr(args, "quick", False))
    return lps_figures(regions=(4,) if quick else (1, 2, 3, 4, 5), roundtrip=not quick, landmark_regions=not quick)
