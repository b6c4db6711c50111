"""What the exemplar check (:mod:`services.measure_check`) hands on: a per-condition verdict
against the camera noise, and photograph / render / difference images per frame.

The check renders an exemplar's measured maps under every condition of its session and
compares them with the frames (Graham et al. 2013, Figs. 4 and 5; docs/exemplar-check.md).
:func:`summarize_check` turns its report into what the API and the dashboard show: per
condition, each frame's and the polarization difference's residual over the camera noise, and
whether that is within the noise. :func:`write_check_images` writes the three images the
dashboard shows side by side.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import numpy as np

from services import preview
from services.imageio import write_png

__all__ = ["IMAGES", "SUMMARY_SCHEMA", "WITHIN_NOISE", "no_photographs", "summarize_check",
           "write_check_images"]

SUMMARY_SCHEMA = "microgeo.exemplar-check-summary/1"

#: A residual is within the camera noise when its RMS is at most this many times the RMS
#: expected from noise alone (``ratio_to_expected``: the frame's own noise plus what the
#: albedos carry from the full-on pair, and for the flash what the normals' own noise carries;
#: ``ratio_to_noise`` for the full-on frames, which carry nothing). An exact exemplar gives 1;
#: the fitted normals' noise raises the gradient frames by up to about 20 %
#: (docs/exemplar-check.md: 0.96 to 1.20 on the LED sphere), which this bound admits. It is a
#: coarse test: every specular normal tilted by 3 degrees lifts the x gradients' parallel
#: frames only to 1.27 and 1.35 (256^2 LED sphere) and the flash's to 1.86 (0.98 exact); a
#: tilt shows first in ``mean_over_standard_error``.
WITHIN_NOISE = 1.25

#: The images of one frame, in the order they are shown: the photograph, the render at the
#: photograph's exposure, and render minus photograph in grey at +-4 noise RMS.
IMAGES = ("photograph", "render", "difference")

_FIELDS = ("rms", "relative_rms", "mean", "mean_over_standard_error", "noise_rms", "ratio_to_noise",
           "expected_rms", "ratio_to_expected", "normal_carried_rms", "normal_fit_variance_share",
           "ratio_to_expected_without_normals",
           "outlier_fraction", "rms_without_outliers")


def write_check_images(out_dir: str | os.PathLike, stem: str, photograph: np.ndarray, render: np.ndarray, *,
                       scale: float, max_side: int = preview.THUMBNAIL_PX) -> dict[str, str]:
    """Write ``<stem>/photograph.png``, ``<stem>/render.png`` and ``<stem>/difference.png``.

    Parameters
    ----------
    out_dir : folder (created).
    stem : the frame's name without extension (a sub-folder of ``out_dir``).
    photograph, render : (H, W, 3) linear radiance in the same units.
    scale : the residual that maps to full black / white in the difference image is
        ``4 * scale`` (the frame's noise RMS, or its residual RMS without a noise model).
    max_side : longest side of each image (area-reduced, linear).

    Returns
    -------
    {``photograph`` | ``render`` | ``difference``: path relative to ``out_dir``}.

    Notes
    -----
    Photograph and render share one exposure, the photograph's (its 99.5th luminance
    percentile at white), so equal radiance is equal grey. The difference is per channel,
    ``0.5 + (render - photograph) / (8 scale)`` clipped to [0, 1]: mid grey is no residual.
    """
    photo = np.asarray(photograph, np.float32)
    rend = np.asarray(render, np.float32)
    if photo.shape != rend.shape or photo.ndim != 3:
        raise ValueError(f"photograph and render must be (H, W, 3) of one shape, got {photo.shape} and {rend.shape}")
    if not (np.isfinite(scale) and scale > 0):
        raise ValueError(f"scale must be a positive number, got {scale}")
    if not stem or any(c in stem for c in "/\\") or stem.startswith("."):
        raise ValueError(f"stem must be a plain file name, got {stem!r}")
    p_small = preview.reduce(photo, max_side)
    r_small = preview.reduce(rend, max_side)
    exposure = preview.auto_exposure(p_small)
    diff = preview.reduce((rend - photo) / np.float32(8.0 * scale), max_side)
    images = {
        "photograph": preview.tone_map(p_small, kind="render", exposure=exposure),
        "render": preview.tone_map(r_small, kind="render", exposure=exposure),
        "difference": np.clip(0.5 + diff, 0.0, 1.0),
    }
    out: dict[str, str] = {}
    for name in IMAGES:
        rel = f"{stem}/{name}.png"
        write_png(Path(out_dir) / rel, images[name])
        out[name] = rel
    return out


def _judge(entry: dict[str, Any], bound: float) -> dict[str, Any]:
    row = {k: entry.get(k) for k in _FIELDS if k in entry}
    ratio = entry.get("ratio_to_expected")
    if ratio is None:
        ratio = entry.get("ratio_to_noise")
    row["ratio"] = ratio
    row["within_noise"] = None if ratio is None else bool(ratio <= bound)
    if "previews" in entry:
        row["previews"] = dict(entry["previews"])
    return row


def summarize_check(report: dict[str, Any], *, bound: float = WITHIN_NOISE) -> dict[str, Any]:
    """Per condition of a check report (:func:`services.measure_check.check_exemplar`): its
    frames and its polarization difference, each with its residual and whether it is within
    the camera noise.

    Returns
    -------
    dict (schema ``microgeo.exemplar-check-summary/1``): ``verdict`` (``within_noise`` when
    every judged residual is at most ``bound`` times its expected RMS, ``outside_noise``
    otherwise, ``no_noise_model`` when the session declares no camera noise), ``outside`` (the
    conditions with a residual beyond the bound), ``within_noise_bound``, ``camera_noise``,
    ``units``, ``conditions`` (in the session's order: ``condition``, ``within_noise``,
    ``frames`` [one row per frame: ``file``, ``polarization``, the residual figures, ``ratio``
    (``ratio_to_expected``, else ``ratio_to_noise``), ``within_noise``, ``previews``] and
    ``polarization_difference`` (the same for parallel minus cross)), ``skipped``.
    """
    if not (np.isfinite(bound) and bound > 0):
        raise ValueError(f"bound must be a positive number, got {bound}")
    conditions: dict[str, dict[str, Any]] = {}
    for e in report.get("frames", []):
        c = conditions.setdefault(e["condition"], {"condition": e["condition"], "frames": [],
                                                   "polarization_difference": None})
        c["frames"].append({"file": e["file"], "polarization": e["polarization"], **_judge(e, bound)})
    for e in report.get("differences", []):
        c = conditions.setdefault(e["condition"], {"condition": e["condition"], "frames": [],
                                                   "polarization_difference": None})
        c["polarization_difference"] = {"parallel": e["parallel"], "cross": e["cross"], **_judge(e, bound)}
    outside, judged = [], False
    for c in conditions.values():
        rows = [*c["frames"], *([c["polarization_difference"]] if c["polarization_difference"] else [])]
        verdicts = [r["within_noise"] for r in rows if r["within_noise"] is not None]
        c["within_noise"] = all(verdicts) if verdicts else None
        judged = judged or bool(verdicts)
        if verdicts and not all(verdicts):
            outside.append(c["condition"])
    verdict = "no_noise_model" if not judged else ("outside_noise" if outside else "within_noise")
    return {"schema": SUMMARY_SCHEMA, "verdict": verdict, "outside": outside, "within_noise_bound": bound,
            "camera_noise": report.get("camera_noise"), "units": report.get("units"),
            "conditions": list(conditions.values()), "skipped": list(report.get("skipped", []))}


def no_photographs(reason: str) -> dict[str, Any]:
    """The summary of an exemplar that has no photographs to be checked against (imported
    without a capture session, or its session deleted): not a failure."""
    return {"schema": SUMMARY_SCHEMA, "verdict": "no_photographs", "reason": reason, "outside": [],
            "within_noise_bound": WITHIN_NOISE, "camera_noise": None, "units": None, "conditions": [],
            "skipped": []}
