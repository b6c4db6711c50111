"""What ``microgeo bench measure`` and its queue variant (``_measure_queue``) share: the
full-size patch, the normals' error against a simulated session's ground truth, and fresh
interpreters measured by the kernel's accounting."""

from __future__ import annotations

import sys
import time
from pathlib import Path

import numpy as np

FULL_SIZE = (3430, 2290)  # the paper's patch: 24 mm x 16 mm at 7 um per pixel (width, height)
FULL_SIZE_GOALS = {"wall_s": 180.0, "peak_rss_gib": 4.0}
SLOPE_BINS = ((0, 10), (10, 20), (20, 30), (30, 90))


def _errors(session: Path, exemplar: Path) -> dict:
    from services.imageio import read_image
    from services.photometry import angular_error_deg

    gt = read_image(session / "ground_truth" / "normals.exr").pixels
    n = read_image(exemplar / "normals.exr").pixels
    err = angular_error_deg(n, gt)
    tilt = np.degrees(np.arccos(np.clip(gt[..., 2], -1, 1)))
    m = 8 if min(err.shape) > 32 else 2
    bins = {}
    for lo, hi in SLOPE_BINS:
        sel = (tilt >= lo) & (tilt < hi)
        bins[f"{lo}-{hi}"] = {"mean_deg": round(float(err[sel].mean()), 4) if sel.any() else None,
                              "fraction": round(float(sel.mean()), 4)}
    rs = read_image(session / "ground_truth" / "specular_albedo.exr").pixels
    es = read_image(exemplar / "specular_albedo.exr").pixels
    return {"mean_deg": round(float(err.mean()), 4), "median_deg": round(float(np.median(err)), 4),
            "interior_mean_deg": round(float(err[m:-m, m:-m].mean()), 4), "by_tilt_deg": bins,
            "specular_albedo_median_rel_err": round(float(np.median(es / np.maximum(rs, 1e-6) - 1)), 4)}


_CHILD = """
import json, sys, time
from services.measure import process_session
t0 = time.perf_counter()
process_session(sys.argv[1], sys.argv[2], progress=None)
print(json.dumps({"wall_s": time.perf_counter() - t0}))
"""

_SIM_CHILD = """
import sys
from services.simulate import simulate_session
from services.skin import generate_skin
w, h, rig, noise = int(sys.argv[2]), int(sys.argv[3]), sys.argv[4], sys.argv[5]
simulate_session(generate_skin((h, w), region="forehead", seed=7), rig=rig, out_dir=sys.argv[1],
                 noise=noise, seed=7, region="forehead")
"""


def _child(code: str, *argv: str) -> dict:
    """Run ``code`` in a fresh interpreter; its wall, CPU (user + system) and peak RSS from
    the kernel's accounting of that process (``wait4``)."""
    import os
    import subprocess

    t0 = time.perf_counter()
    proc = subprocess.Popen([sys.executable, "-c", code, *argv], stdout=subprocess.PIPE, text=True)
    _, status, usage = os.wait4(proc.pid, 0)
    out = proc.stdout.read() if proc.stdout else ""
    proc.returncode = os.waitstatus_to_exitcode(status)
    if proc.returncode != 0:
        raise RuntimeError(f"child failed with exit status {proc.returncode}")
    return {"wall_s": round(time.perf_counter() - t0, 2), "cpu_s": round(usage.ru_utime + usage.ru_stime, 2),
            "peak_rss_gib": round(usage.ru_maxrss * 1024 / 2**30, 3), "stdout": out}
