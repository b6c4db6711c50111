"""``microgeo bench render``: a 16K face render downsampled to 4K, its time and peak memory.

Goals (issue 5): at most 60 s and 4 GiB on the 2-core reference machine. The inputs are made
once in the bench's folder (``--out`` or a temporary folder) and reused: a synthetic
16384 x 16384 float32 displacement (tiled EXR: mesostructure, pores and furrow-like ridges,
micro-noise; 20 um/px), a 16K half-float specular albedo, a 4K RGB diffuse albedo and a 4K
region mask with per-region lobes (the paper's Table 1). ``--quick`` uses 4K down to 1K.

Each run is a fresh child process (so its peak resident memory, ``ru_maxrss``, is the render's
own, with Python, NumPy, OpenImageIO and OpenCL loaded); the figures are the median over runs.
``cpu_s`` (user + system seconds of the child, all threads) and the load averages are reported
beside the wall time, which depends on whatever else shares the two cores.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

GOAL_S = 60.0
GOAL_GIB = 4.0
PITCH_UM = 20.0
REGION_BRDFS = {  # Graham et al. 2013, Table 1
    1: {"lobes": [{"m": 0.150, "weight": 0.88}, {"m": 0.050, "weight": 0.12}]},
    3: {"lobes": [{"m": 0.100, "weight": 0.80}, {"m": 0.075, "weight": 0.20}]},
    4: {"lobes": [{"m": 0.150, "weight": 0.60}, {"m": 0.125, "weight": 0.40}]},
    5: {"lobes": [{"m": 0.125, "weight": 0.90}, {"m": 0.100, "weight": 0.10}]},
}


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--render-runs", type=int, default=None,
                        help="render bench: runs to take the median of (default 1, quick 3)")
    parser.add_argument("--scale-claim", action="store_true",
                        help="render bench: Table 2's scale claim instead (services/render/scale_claim.py)")


def _log(msg: str) -> None:
    print(f"[bench render] {msg}", file=sys.stderr, flush=True)


def _make_inputs(folder: Path, size: int) -> dict[str, Path]:
    """Write the synthetic face maps once (band by band: bounded memory)."""
    import cv2

    from services.exr_tiles import TiledExrWriter
    from services.imageio import write_exr, write_mask_png

    folder.mkdir(parents=True, exist_ok=True)
    paths = {"displacement": folder / f"displacement_{size}.exr",
             "specular_albedo": folder / f"specular_albedo_{size}.exr",
             "diffuse_albedo": folder / f"diffuse_albedo_{size // 4}.exr",
             "region_mask": folder / f"region_mask_{size // 4}.png"}
    if all(p.exists() for p in paths.values()):
        return paths
    t0 = time.perf_counter()
    rng = np.random.default_rng(2013)
    small = size // 4
    # mesostructure and pore fields at a quarter of the resolution, upsampled per band
    meso = cv2.GaussianBlur(rng.standard_normal((small, small)).astype(np.float32), (0, 0), 24.0)
    meso *= 40.0 / max(float(meso.std()), 1e-6)
    pores = cv2.GaussianBlur(rng.standard_normal((small, small)).astype(np.float32), (0, 0), 1.2)
    pores = -np.maximum(pores / max(float(pores.std()), 1e-6) - 1.5, 0.0) * 12.0
    yy, xx = np.mgrid[0:small, 0:small].astype(np.float32)
    mask = np.zeros((small, small), np.uint8)
    cy, cx, r = small / 2, small / 2, small * 0.42
    inside = (yy - cy) ** 2 + (xx - cx) ** 2 < r * r
    mask[inside & (yy < small * 0.35)] = 1  # forehead
    mask[inside & (yy >= small * 0.35) & (np.abs(xx - cx) < small * 0.08)] = 3  # nose
    mask[inside & (yy >= small * 0.35) & (np.abs(xx - cx) >= small * 0.08) & (yy < small * 0.75)] = 4
    mask[inside & (yy >= small * 0.75)] = 5  # chin
    write_mask_png(paths["region_mask"], mask)
    tone = cv2.GaussianBlur(rng.standard_normal((small, small)).astype(np.float32), (0, 0), 40.0)
    tone /= max(float(tone.std()), 1e-6)
    diffuse = np.stack([0.60 + 0.03 * tone, 0.42 + 0.03 * tone, 0.33 + 0.03 * tone], axis=-1)
    write_exr(paths["diffuse_albedo"], diffuse, kind="diffuse_albedo", pixel_size_um=PITCH_UM * 4, half=True)
    band = 1024
    with TiledExrWriter(paths["displacement"].with_suffix(".part.exr"), size, size, 1, kind="displacement",
                        pixel_size_um=PITCH_UM, units="um") as wd, \
         TiledExrWriter(paths["specular_albedo"].with_suffix(".part.exr"), size, size, 1,
                        kind="specular_albedo", pixel_size_um=PITCH_UM, half=True) as ws:
        for y in range(0, size, band):
            rows = slice(y // 4, (y + band) // 4)
            m = cv2.resize(np.ascontiguousarray(meso[rows]), (size, band), interpolation=cv2.INTER_LINEAR)
            pr = cv2.resize(np.ascontiguousarray(pores[rows]), (size, band), interpolation=cv2.INTER_LINEAR)
            ridge = np.sin(np.arange(size, dtype=np.float32)[None, :] * 0.11
                            + np.arange(y, y + band, dtype=np.float32)[:, None] * 0.07) * 1.5
            micro = rng.standard_normal((band, size), dtype=np.float32) * 0.6
            z = m + pr + ridge + micro
            wd.write_block(y, 0, z)
            ws.write_block(y, 0, np.clip(0.9 + 0.05 * pr, 0.4, 1.0))
            _log(f"inputs: rows {y + band}/{size}")
    for key in ("displacement", "specular_albedo"):
        os.replace(paths[key].with_suffix(".part.exr"), paths[key])
    _log(f"inputs made in {time.perf_counter() - t0:.1f} s in {folder}")
    return paths


_CHILD = r"""
import json, resource, sys, time
t0 = time.perf_counter()
from services.render import render_downsampled
cfg = json.loads(sys.argv[1])
t1 = time.perf_counter()
img = render_downsampled(cfg["maps"], cfg["factor"], cfg["tile"], brdf=cfg["brdf"],
                         region_brdfs={int(k): v for k, v in cfg["region_brdfs"].items()},
                         polarization="parallel", backend=cfg["backend"])
t2 = time.perf_counter()
ru = resource.getrusage(resource.RUSAGE_SELF)
print(json.dumps({"render_s": t2 - t1, "import_s": t1 - t0, "shape": list(img.shape),
                  "mean": float(img.mean()), "finite": bool((img == img).all()),
                  "cpu_s": ru.ru_utime + ru.ru_stime, "maxrss_kib": ru.ru_maxrss}))
"""


def _one_run(cfg: dict) -> dict:
    repo = Path(__file__).resolve().parents[2]
    env = dict(os.environ)
    env["PYTHONPATH"] = str(repo) + os.pathsep + env.get("PYTHONPATH", "")
    t0 = time.perf_counter()
    proc = subprocess.run([sys.executable, "-c", _CHILD, json.dumps(cfg)], check=False, capture_output=True,
                          text=True, env=env, cwd=repo)
    wall = time.perf_counter() - t0
    if proc.returncode != 0:
        raise RuntimeError(f"render child failed: {proc.stderr.strip()[-2000:]}")
    out = json.loads(proc.stdout.strip().splitlines()[-1])
    out["process_s"] = wall
    return out


def run(args: argparse.Namespace) -> dict:
    quick = bool(getattr(args, "quick", False))
    if getattr(args, "scale_claim", False):
        from services.render.scale_claim import scale_claim_regions

        return scale_claim_regions(size=256 if quick else 1024)
    size = 4096 if quick else 16384
    runs = getattr(args, "render_runs", None) or (3 if quick else 1)
    out_dir = getattr(args, "out", None)
    folder = Path(out_dir) / "render" if out_dir else Path(tempfile.gettempdir()) / "microgeo-bench-render"
    paths = _make_inputs(folder, size)
    from services.render import opencl_available

    backend = "opencl" if opencl_available() else "numpy"
    cfg = {"maps": {k: str(v) for k, v in paths.items()}, "factor": 4, "tile": 2048,
           "brdf": {"lobes": [{"m": 0.15, "weight": 0.88}, {"m": 0.05, "weight": 0.12}], "eta": 1.33},
           "region_brdfs": {str(k): v for k, v in REGION_BRDFS.items()}, "backend": backend}
    results = []
    load_before = os.getloadavg()[0]
    for i in range(runs):
        _log(f"run {i + 1}/{runs}: {size} -> {size // 4} ({backend})")
        results.append(_one_run(cfg))
        _log(f"run {i + 1}: {results[-1]['render_s']:.1f} s, {results[-1]['maxrss_kib'] / 2**20:.2f} GiB")
    render_s = statistics.median(r["render_s"] for r in results)
    peak_gib = statistics.median(r["maxrss_kib"] for r in results) / 2**20
    return {
        "size": f"{size}x{size} -> {size // 4}x{size // 4}",
        "inputs": "displacement float32 tiled + specular albedo half (full size), diffuse albedo RGB "
                  "and region mask (quarter size), 4 region BRDFs",
        "backend": backend,
        "runs": runs,
        "render_s": round(render_s, 2),
        "render_s_all": [round(r["render_s"], 2) for r in results],
        "process_s": round(statistics.median(r["process_s"] for r in results), 2),
        # CPU seconds of the render process (all threads): the figure that does not depend on
        # what else runs on the machine; load averages tell how shared the machine was
        "cpu_s": round(statistics.median(r["cpu_s"] for r in results), 1),
        "load_average_before_after": [round(load_before, 2), round(os.getloadavg()[0], 2)],
        "peak_rss_gib": round(peak_gib, 3),
        "megapixels_per_s": round(size * size / 1e6 / render_s, 1),
        "goal_s": GOAL_S,
        "goal_gib": GOAL_GIB,
        "meets_goals": None if quick else bool(render_s <= GOAL_S and peak_gib <= GOAL_GIB),
        "quick": quick,
        "inputs_folder": str(folder),
        "cpus": os.cpu_count(),
    }
