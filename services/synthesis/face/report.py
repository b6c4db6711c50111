"""The report of a face synthesis: parameters, gains, the guide, and SPEC section 8 per region.

``face_report`` holds what the plan and the variance matching decided (per component: the
band gain, the per-sub-band gains, the guide's remapping) and the device's words
(``device_words``); ``region_reports`` measures each region on the largest square inside it
(``metrics.quality_report``, ``metrics.mesostructure_preservation``) and writes a
full-resolution preview of its microstructure band.
"""

from __future__ import annotations

import logging
import math
from pathlib import Path
from typing import Any

import numpy as np

from services import metrics, opencl
from services.bands import sigma_for_cutoff
from services.exr_tiles import read_region
from services.imageio import read_map
from services.preview import write_previews
from services.resampling import resample
from services.synthesis.cutoff import restore_pitch_um
from services.synthesis.params import BAND_SIGMAS_PX
from services.synthesis.texels import texel_exemplar

log = logging.getLogger(__name__)

__all__ = ["device_words", "face_report", "region_reports"]


def face_report(plan: dict) -> dict[str, Any]:
    """The report of a finished plan, without its region measures and timings."""
    rep: dict[str, Any] = {
        "schema": "microgeo.synthesis-report/1",
        "out_shape": list(plan["out_shape"]),
        "out_pixel_size_um": plan["out_pitch_um"],
        "meso_pixel_size_um": plan["meso_pitch_um"],
        "params": plan["params"],
        "cutoff_um": plan["cutoff_um"],
        # How the cut-off was chosen (``cutoff.CutoffChoice``): the scan's noise floor and
        # resolution, or "override" (``--cutoff-um``).
        "cutoff": plan.get("cutoff"),
        "backend": plan["backend"],
        "device": device_words(plan["backend"]),
        "exemplars": plan["exemplars"],
        "work_items": len(plan["items"]),
        "band_gains": {
            f"{c['region']}#{c['index']}": c.get("band_gain", 1.0) for c in plan["components"]
        },
        # Per octave sub-band (``SynthesisParams.band_match = "subbands"``): the gains
        # applied instead of ``band_gains`` (which is then the whole band's std ratio), for
        # sub-bands split by Gaussians of ``sigmas_px`` output pixels, finest first.
        "subband_gains": {
            f"{c['region']}#{c['index']}": c.get("subband_gains") for c in plan["components"]
        },
        "subband_sigmas_px": list(BAND_SIGMAS_PX),
        # The guide's remapping per component (``guide.GuideMap``): its equivalent gain
        # and the coefficients of its spectral filter (None: the std-only remapping).
        "guide_remap": {
            f"{c['region']}#{c['index']}": {
                "gain": c.get("guide_gain"),
                "filter": c.get("guide_filter"),
                "signal_gain": c.get("guide_signal_gain"),
            }
            for c in plan["components"]
        },
        "regions": {},
    }
    if plan.get("extra", {}).get("microgeo:attribution"):
        rep["attribution"] = plan["extra"]["microgeo:attribution"]
    return rep


def device_words(backend: str) -> str:
    """The device a backend ran on, in words."""
    if backend != "opencl":
        return "numpy (CPU)"
    return opencl.describe()


def region_reports(work: Path, plan: dict, out: Path, max_side: int = 1024) -> dict[str, Any]:
    """SPEC section 8 measures per region, on the largest square inside each region."""
    scale = plan["params"]["scale"]
    pb, po = plan["meso_pitch_um"], plan["out_pitch_um"]
    meso = np.load(work / "meso.npy", mmap_mode="r")
    out_shape = plan["out_shape"]
    reports: dict[str, Any] = {}
    by_region: dict[str, list] = {}
    for c in plan["components"]:
        by_region.setdefault(c["region"], []).append(c)
    for region, comps in by_region.items():
        c = max(comps, key=lambda c: c["area_px"])
        y0, _y1, x0, _x1 = c["b_box"]
        wgt = np.load(work / f"weight_{c['index']}.npy")
        try:
            r, cc, hh, ww = metrics.inscribed_window(wgt >= 0.999)
        except ValueError:  # no pixel of it clear of the seams: say so, do not leave it out
            reports[region] = {"exemplar": c["exemplar"],
                               "skipped": "no part of the region is clear of its seams "
                                          "(weight 1) for the measures"}
            continue
        side_b = min(hh, ww, int(max_side // scale))
        if side_b * scale < 64:
            reports[region] = {"exemplar": c["exemplar"],
                               "skipped": f"region too small for the measures ({side_b} scan px)"}
            continue
        r += (hh - side_b) // 2
        cc += (ww - side_b) // 2
        by0, bx0 = y0 + r, x0 + cc
        # The measures low-pass the scan window they are given: give them a margin of the
        # filter's support so that the band they compare is the one the synthesis used.
        m = math.ceil(4 * sigma_for_cutoff(plan["cutoff_um"], pb)) + 2
        ya, xa = max(0, by0 - m), max(0, bx0 - m)
        yb = min(meso.shape[0], by0 + side_b + m)
        xb = min(meso.shape[1], bx0 + side_b + m)
        oya, oxa = int(ya * scale), int(xa * scale)
        oyb, oxb = min(out_shape[0], int(yb * scale)), min(out_shape[1], int(xb * scale))
        outp = read_region(out / "displacement.exr", oya, oyb, oxa, oxb)
        srcm = read_region(out / "source_map.exr", oya, oyb, oxa, oxb)
        bwin = np.asarray(meso[ya:yb, xa:xb], dtype=np.float64)
        n_out = int(side_b * scale)
        oy0, ox0 = int(by0 * scale) - oya, int(bx0 * scale) - oxa
        win = (oy0, ox0, min(n_out, outp.shape[0] - oy0), min(n_out, outp.shape[1] - ox0))
        inner = np.zeros(outp.shape, bool)
        inner[win[0] : win[0] + win[2], win[1] : win[1] + win[3]] = True
        ex_info = plan["exemplars"][c["exemplar"]]
        ex = read_map(
            work / ex_info["displacement"], "displacement"
        ).pixels  # relative: see jobs.prepare
        # compared with the exemplar as it was synthesized: on the region's texels (texels.py)
        ex, _ = texel_exemplar(ex, None, ex_info.get("texel_aspect", 1.0))
        try:
            q = metrics.quality_report(
                outp,
                bwin,
                ex,
                out_pixel_size_um=po,
                meso_pixel_size_um=pb,
                exemplar_pixel_size_um=ex_info["pitch_um"],
                cutoff_um=plan["cutoff_um"],
                band_split_k=plan["params"].get("band_split_k", 1.0),
                restore_pitch_um=restore_pitch_um(
                    plan["params"].get("band_split", "iso"), plan.get("cutoff"), pb
                ),
                source_map=srcm,
                source_pixel_size_um=ex_info["pitch_um"],
                source_order="xy",
                mask=inner,
                eval_window=win,
            )
            mid = metrics.mesostructure_preservation(
                outp,
                bwin,
                out_pixel_size_um=po,
                meso_pixel_size_um=pb,
                cutoff_um=3.0 * pb,
                mask=inner,
            )
            q["mesostructure_mid_band"] = mid
        except ValueError as exc:
            q = {"error": str(exc)}
        oy0, ox0, oy1, ox1 = (
            oya + win[0],
            oxa + win[1],
            oya + win[0] + win[2],
            oxa + win[1] + win[3],
        )
        q["window_out"] = [oy0, ox0, oy1 - oy0, ox1 - ox0]
        q["exemplar"] = c["exemplar"]
        reports[region] = q
        # A full-resolution look at the microstructure: the window's band (output - low band).
        try:
            lb = metrics.lowpass(bwin, pixel_size_um=pb, cutoff_um=plan["cutoff_um"])
            lo = resample(
                lb, src_pitch=pb, dst_pitch=po, dst_box=(0, outp.shape[0], 0, outp.shape[1])
            )
            band = (outp - lo)[win[0] : win[0] + win[2], win[1] : win[1] + win[3]]
            write_previews(
                {f"detail_{region}": band.astype(np.float32)},
                out / "previews",
                kinds={f"detail_{region}": "displacement"},
                thumbnail_px=max(16, max(band.shape)),
                view_px=None,
            )
            q["preview"] = f"previews/detail_{region}.png"
        except Exception as exc:  # noqa: BLE001 - a preview never fails the job
            log.warning("detail preview of %s failed: %s", region, exc)
    return reports
