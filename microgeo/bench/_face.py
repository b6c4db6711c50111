"""The full-face benchmark's inputs and figures, shared by ``bench synthesis --full-face`` (in a
child process, ``synthesis``) and its runs through the queue and a cluster (``_face_queue``):
the Lee Perry-Smith mesostructure and mask with five procedural exemplars, and each region's
measures (SPEC section 8) from a face report.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

__all__ = ["FACE_REGIONS", "face_inputs", "region_figures"]

FACE_REGIONS = ("forehead", "temples", "nose", "cheeks", "chin")


def face_inputs(
    work_in: Path, quick: bool = False, size: int | None = None
) -> tuple[Path, Path, dict[str, Path], dict]:
    """The full-face inputs: the Lee Perry-Smith mesostructure and mask, and five procedural
    exemplar folders (2304x3456 at 7 um, seeds 100 + i, with a specular albedo).

    ``quick`` (a smoke run of the plumbing, not the goals): a 256^2 crop of the scan across
    several regions and 1024x1536 exemplars for the regions in it. ``size``: a crop of the scan
    (the one across the most regions) for a ``size``^2 output at scale 4, with exemplars only for
    the regions in it (full-size ones unless ``quick``)."""
    from services import scan
    from services.imageio import write_exr, write_mask_png
    from services.skin import generate_skin

    s = scan.load_lps_scan()
    disp, labels = s["displacement_um"], s["region_mask"]
    ex_shape = (1024, 1536) if quick else (2304, 3456)
    crop = size // 4 if size else (256 if quick else None)
    if crop:
        from microgeo.demo import _crop_origin

        y0, x0 = _crop_origin(labels, crop)
        disp = np.ascontiguousarray(disp[y0 : y0 + crop, x0 : x0 + crop])
        labels = np.ascontiguousarray(labels[y0 : y0 + crop, x0 : x0 + crop])
    present = {int(v) for v in np.unique(labels)}
    meso = write_exr(
        work_in / "meso.exr",
        disp,
        kind="displacement",
        pixel_size_um=s["pixel_size_um"],
        units="um",
        source=s["source"],
        extra=s["exr_extra"],
    )
    mask = write_mask_png(work_in / "mask.png", labels)
    exemplars = {}
    for i, region in enumerate(FACE_REGIONS):
        if crop and i + 1 not in present and not (region == "forehead" and 6 in present):
            continue
        ex = generate_skin(ex_shape, region=region, pixel_size_um=7.0, seed=100 + i)
        d = work_in / f"exemplar_{region}"
        write_exr(d / "displacement.exr", ex, kind="displacement", pixel_size_um=7.0, units="um")
        spec = (0.06 + 0.015 * np.tanh(ex / ex.std())).astype(np.float32)
        write_exr(
            d / "specular_albedo.exr", spec, kind="specular_albedo", pixel_size_um=7.0, half=True
        )
        exemplars[region] = d
    return meso, mask, exemplars, s


def region_figures(rep: dict) -> dict:
    """Each region's measures from a face report (``report.json``)."""
    regions = {}
    for name, q in rep["regions"].items():
        if "mesostructure" in q:
            regions[name] = {
                "lowpass_corr": q["mesostructure"]["corr"],
                "mid_band_corr": q["mesostructure_mid_band"]["corr"],
                "hp_std_ratio": q["microstructure"]["hp_std_ratio"],
                "spectrum_distance": q["microstructure"]["spectrum_distance"],
                "rms_slope_ratio": q["microstructure"]["rms_slope"]["ratio"],
                "goals": q["goals"],
            }
        else:
            regions[name] = q
    return regions
