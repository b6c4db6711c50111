"""Ebsynth as a baseline for issue 14's fine-scan case (``bench synthesis --ebsynth PATH``).

Ebsynth (Jamriska et al. 2015, "LazyFluids"; the guided PatchMatch of Fiser et al. 2016's
StyLit) is the peer a studio would try for guided texture synthesis. It is not a package, so
the bench runs an executable the user built (``build-linux-cpu_only.sh`` of
github.com/jamriska/ebsynth) in the paper's high-pass setup (Graham et al. 2013, section 5):

- style A' = the exemplar's band at the synthesis' cut-off, the band microgeo synthesizes:
  ``A' - G A'``, with the power B's recording lacks above the cut-off restored where microgeo
  restores it (``recording_pitch_um``; ``services.bands.split_transfer``);
- guide A -> B: the exemplar as the scan sees it (Gaussian-downsampled to the scan's pitch and
  cubic-upsampled back, ``services.resampling``) and the scan upsampled to the output's pitch,
  each high-passed at the same cut-off;
- output: the scan's low band ``G B`` plus Ebsynth's synthesized band, the same split as
  microgeo's.

The three images go through Ebsynth's 8-bit PNG interface with one shared scale (4.5 standard
deviations of the exemplar's band over 127 grey levels: its quantization is 1 % of that band's
standard deviation). Ebsynth has no pitch change, so the exemplar must be at the output's pitch.
"""

from __future__ import annotations

import os
import resource
import shutil
import subprocess
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np

from services.bands import complement_highpass, gaussian_lowpass, sigma_for_cutoff
from services.resampling import resample

__all__ = ["EBSYNTH_LEVELS", "decode_band", "encode_band", "find_ebsynth", "run_baseline"]

EBSYNTH_LEVELS = 4.5 / 127.0  # the 8-bit scale in standard deviations of the exemplar's band


def find_ebsynth(path: str | os.PathLike) -> Path:
    """The Ebsynth executable at ``path`` (or on PATH); ValueError naming what is wrong."""
    p = Path(path)
    if not p.exists():
        found = shutil.which(str(path))
        if found is None:
            raise ValueError(
                f"--ebsynth: no executable at {path!s} (build it with "
                "build-linux-cpu_only.sh of github.com/jamriska/ebsynth)"
            )
        p = Path(found)
    if not p.is_file() or not os.access(p, os.X_OK):
        raise ValueError(f"--ebsynth: {p} is not an executable file")
    return p


def encode_band(band: np.ndarray, scale: float) -> np.ndarray:
    """A band (um) as 8-bit grey levels around 128, ``scale`` um per level (clipped)."""
    return np.clip(np.rint(128.0 + np.asarray(band, np.float64) / scale), 0, 255).astype(np.uint8)


def decode_band(levels: np.ndarray, scale: float) -> np.ndarray:
    """The inverse of :func:`encode_band` (float32 um)."""
    return ((np.asarray(levels, np.float32) - 128.0) * scale).astype(np.float32)


def _child_cpu() -> float:
    r = resource.getrusage(resource.RUSAGE_CHILDREN)
    return r.ru_utime + r.ru_stime


def run_baseline(
    exemplar: np.ndarray,
    meso_b: np.ndarray,
    *,
    exemplar_pitch_um: float,
    b_pitch_um: float,
    cutoff_um: float,
    executable: str | os.PathLike,
    options: tuple[str, ...] = (),
    recording_pitch_um: float | None = None,
) -> tuple[np.ndarray, dict]:
    """Ebsynth's output map (um, at the exemplar's pitch, covering ``meso_b``) and its timing.

    ``recording_pitch_um``: the style band with the power restored above the cut-off for that
    recording, as microgeo's synthesis made its band (``ExemplarPyramid.restore_pitch_um``).
    Returns ``(displacement, info)``; ``info`` has ``wall_s``, ``cpu_s`` (Ebsynth's process),
    ``options``, ``scale_um_per_level``, ``cutoff_um`` and ``recording_pitch_um``.
    """
    exe = find_ebsynth(executable)
    ex = np.asarray(exemplar, np.float32)
    b = np.asarray(meso_b, np.float32)
    if ex.ndim != 2 or b.ndim != 2:
        raise ValueError("exemplar and meso_b must be 2-D maps")
    po = float(exemplar_pitch_um)
    shape = (round(b.shape[0] * b_pitch_um / po), round(b.shape[1] * b_pitch_um / po))
    up = resample(b, src_pitch=b_pitch_um, dst_pitch=po, dst_box=(0, shape[0], 0, shape[1]))
    ex_shape = (int(ex.shape[0] * po / b_pitch_um), int(ex.shape[1] * po / b_pitch_um))
    a_scan = resample(
        ex, src_pitch=po, dst_pitch=b_pitch_um, dst_box=(0, ex_shape[0], 0, ex_shape[1])
    )
    a_up = resample(
        a_scan, src_pitch=b_pitch_um, dst_pitch=po, dst_box=(0, ex.shape[0], 0, ex.shape[1])
    )
    s = sigma_for_cutoff(cutoff_um, po)
    rec = None if recording_pitch_um is None else 0.5 * float(recording_pitch_um) / po
    style = complement_highpass(ex, s, 1.0, rec)
    guide_a = a_up - gaussian_lowpass(a_up, s)
    low_b = gaussian_lowpass(up, s)
    guide_b = up - low_b
    scale = EBSYNTH_LEVELS * float(style.std())
    with tempfile.TemporaryDirectory(prefix="microgeo-ebsynth-") as d:
        files = {"style": style, "source": guide_a, "target": guide_b}
        for name, img in files.items():
            if not cv2.imwrite(f"{d}/{name}.png", encode_band(img, scale)):
                raise RuntimeError(f"could not write {name}.png for Ebsynth")
        cmd = [
            str(exe),
            "-style",
            f"{d}/style.png",
            "-guide",
            f"{d}/source.png",
            f"{d}/target.png",
            *options,
            "-output",
            f"{d}/out.png",
        ]
        t0, c0 = time.perf_counter(), _child_cpu()
        done = subprocess.run(cmd, check=False, capture_output=True, text=True)
        t1, c1 = time.perf_counter(), _child_cpu()
        if done.returncode != 0:
            raise RuntimeError(
                f"Ebsynth failed ({done.returncode}): {done.stdout[-400:]}{done.stderr[-400:]}"
            )
        out = cv2.imread(f"{d}/out.png", cv2.IMREAD_GRAYSCALE)
    if out is None or out.shape != guide_b.shape:
        raise RuntimeError("Ebsynth wrote no output of the target's size")
    info = {
        "wall_s": t1 - t0,
        "cpu_s": c1 - c0,
        "options": list(options),
        "scale_um_per_level": scale,
        "cutoff_um": float(cutoff_um),
        "recording_pitch_um": recording_pitch_um,
    }
    return low_b + decode_band(out, scale), info
