"""``microgeo bench render``: a 16K face render downsampled to 4K, its time and peak memory.

Goals (issue 5): at most 60 s and 4 GiB on the 2-core reference machine. The inputs are made
once in the bench's folder (``--out`` or a temporary folder) and reused: a synthetic
16384 x 16384 float32 displacement (tiled EXR: mesostructure, pores and furrow-like ridges,
micro-noise; 20 um/px), a 16K half-float specular albedo, a 4K RGB diffuse albedo and a 4K
region mask with per-region lobes (the paper's Table 1). ``--quick`` uses 4K down to 1K.

``--face`` instead renders the Lee Perry-Smith head with Mitsuba 3 (``services/render/face.py``)
at 4K from a synthesis output folder's 16K maps (``--face-maps DIR``: ``normals.exr`` and
``specular_albedo.exr``, e.g. ``microgeo synthesize --out DIR`` on the scan), the scan's 4K
mesostructure normals and 1K colour map for the diffuse pass, Table 1's lobes per region.
Goal (issue 17): at most 5 minutes and 6 GiB on 2 cores; the samples per pixel and the variant
are reported. By default 16 samples per pixel in one call, jittered on a 4 x 4 grid of each 4K
pixel: the paper's 16K render box-filtered to 4K, one sample per 16K pixel; the diffuse pass
(coupled to the specular lobe) at 1. ``--quick``: 512^2 from the scan's 4K maps alone (no 16K
folder needed).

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
    parser.add_argument("--face", action="store_true",
                        help="render bench: the Lee Perry-Smith head with Mitsuba 3 at 4K from 16K maps")
    parser.add_argument("--face-maps", default=None,
                        help="render bench --face: a synthesis output folder (normals.exr, specular_albedo.exr)")
    parser.add_argument("--face-width", type=int, default=4096, help="render bench --face: image side")
    parser.add_argument("--face-spp", type=int, default=16,
                        help="render bench --face: samples per pixel of the specular pass (16 in one "
                        "call: a 4 x 4 jittered grid per pixel, the 16K render box-filtered to 4K)")
    parser.add_argument("--face-spp-per-pass", type=int, default=16,
                        help="render bench --face: samples per Mitsuba call (a square count is "
                        "stratified on a grid)")
    parser.add_argument("--face-diffuse-spp", type=int, default=1,
                        help="render bench --face: samples per pixel of the diffuse pass")
    parser.add_argument("--face-variant", choices=("auto", "scalar_rgb", "llvm_ad_rgb"), default="auto",
                        help="render bench --face: Mitsuba variant (auto: llvm_ad_rgb where an LLVM 16+ "
                        "compiles the face's BSDF, services/render/llvm.py; else scalar_rgb)")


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


_FACE_CHILD = r"""
import json, os, sys, time
t0 = time.perf_counter()
import numpy as np
from services import imageio, scan
from services.render import normals_from_displacement
from services.render.face import render_face, compose
cfg = json.loads(sys.argv[1])
s = scan.load_lps_scan()
meso_n = normals_from_displacement(s["displacement_um"], pixel_size_um=s["pixel_size_um"])
col = imageio.read_image(cfg["colour"]).pixels[..., :3]
col = imageio.srgb_decode(col) if cfg["colour"].endswith(".jpg") else col
t1 = time.perf_counter()
p = render_face(cfg["mesh"], normals=cfg.get("normals") or meso_n,
                specular_albedo=cfg.get("specular_albedo") or 0.8, region_mask=s["region_mask"],
                region_brdfs={int(k): v for k, v in cfg["region_brdfs"].items()},
                diffuse_albedo=col, diffuse_normals=meso_n, uv_origin="top", width=cfg["width"],
                spp=cfg["spp"], spp_per_pass=cfg["spp_per_pass"], diffuse_spp=cfg["diffuse_spp"],
                threads=cfg["threads"], variant=cfg["variant"],
                workdir=cfg["workdir"])
t2 = time.perf_counter()
img = compose(p, "parallel")
imageio.write_exr(cfg["out"] + ".exr", img, kind="render", pixel_size_um=None, half=True)
from services.preview import tone_map
imageio.write_png(cfg["out"] + ".png", tone_map(img))
ru = os.times()
hwm = next(int(l.split()[1]) for l in open("/proc/self/status") if l.startswith("VmHWM"))
print(json.dumps({"render_s": t2 - t1, "setup_s": t1 - t0, "seconds": p.meta["seconds"],
                  "variant": p.meta["variant"], "spp": p.meta["spp"], "diffuse_spp": p.meta["diffuse_spp"],
                  "spp_per_call": p.meta["spp_per_call"],
                  "sampler": p.meta["sampler"], "coupling": p.meta["coupling"],
                  "shape": list(img.shape), "mean": float(img.mean()), "finite": bool(np.isfinite(img).all()),
                  "cpu_s": ru.user + ru.system, "maxrss_kib": hwm}))
"""

FACE_GOAL_S = 300.0
FACE_GOAL_GIB = 6.0


def _face_run(args: argparse.Namespace) -> dict:
    """The Mitsuba 3 face render (module docstring), in a fresh child process."""
    from services.scan import require_lps_data_dir

    lps = require_lps_data_dir(None)
    quick = bool(getattr(args, "quick", False))
    maps = getattr(args, "face_maps", None)
    width = 512 if quick else int(args.face_width)
    cfg: dict = {"mesh": str(Path(lps) / "LeePerrySmith.glb"),
                 "colour": str(Path(lps) / "Map-COL.jpg"), "width": width,
                 "spp": int(args.face_spp), "diffuse_spp": int(args.face_diffuse_spp), "threads": 2,
                 "spp_per_pass": int(getattr(args, "face_spp_per_pass", 16)),
                 "variant": str(getattr(args, "face_variant", "auto")),
                 "region_brdfs": {str(k): v for k, v in REGION_BRDFS.items()}}
    if maps and not quick:
        folder = Path(maps)
        for name in ("normals.exr", "specular_albedo.exr"):
            if not (folder / name).is_file():
                raise SystemExit(f"bench render --face: {folder / name}: no such file (a synthesis output folder)")
        cfg["normals"] = str(folder / "normals.exr")
        cfg["specular_albedo"] = str(folder / "specular_albedo.exr")
    elif not quick:
        raise SystemExit("bench render --face: --face-maps DIR (a synthesis output folder with the 16K "
                         "normals.exr and specular_albedo.exr) is needed; --quick renders the scan's 4K maps")
    from services.exr_tiles import image_info

    maps_size = image_info(cfg["normals"])["width"] if "normals" in cfg else 4096
    out_dir = Path(getattr(args, "out", None) or tempfile.mkdtemp(prefix="microgeo-bench-face-"))
    out_dir.mkdir(parents=True, exist_ok=True)
    cfg["workdir"] = str(out_dir / "textures")
    cfg["out"] = str(out_dir / f"face_{width}")
    repo = Path(__file__).resolve().parents[2]
    env = dict(os.environ)
    env["PYTHONPATH"] = str(repo) + os.pathsep + env.get("PYTHONPATH", "")
    load_before = os.getloadavg()
    _log(f"face: {maps_size} maps -> {width}x{width}, {cfg['spp']} spp (diffuse {cfg['diffuse_spp']})")
    t0 = time.perf_counter()
    proc = subprocess.run([sys.executable, "-c", _FACE_CHILD, json.dumps(cfg)], check=False,
                          capture_output=True, text=True, env=env, cwd=repo)
    wall = time.perf_counter() - t0
    if proc.returncode != 0:
        raise RuntimeError(f"face render child failed: {proc.stderr.strip()[-2000:]}")
    r = json.loads(proc.stdout.strip().splitlines()[-1])
    peak = r["maxrss_kib"] / 2**20
    return {
        "what": "Lee Perry-Smith head, Mitsuba 3, parallel polarized (specular + diffuse / 2, "
                "rendered as separate passes)",
        "maps": f"{maps_size}^2 normals + specular albedo" + ("" if "normals" in cfg else " (the scan's own)"),
        "size": f"{width}x{width}",
        "variant": r["variant"], "spp": r["spp"], "diffuse_spp": r["diffuse_spp"],
        "spp_per_pass": cfg["spp_per_pass"], "spp_per_call": r["spp_per_call"], "sampler": r["sampler"],
        "diffuse_coupling": r["coupling"],
        "integrator": "direct, one light sample; point light 8 degrees above the lens",
        "threads": cfg["threads"],
        "render_s": round(r["render_s"], 1), "setup_s": round(r["setup_s"], 1),
        "pass_s": r["seconds"], "process_s": round(wall, 1), "cpu_s": round(r["cpu_s"], 1),
        "peak_rss_gib": round(peak, 3),
        "load_average_before": [round(x, 2) for x in load_before],
        "load_average_after": [round(x, 2) for x in os.getloadavg()],
        "goal_s": FACE_GOAL_S, "goal_gib": FACE_GOAL_GIB,
        "meets_goals": None if quick else bool(wall <= FACE_GOAL_S and peak <= FACE_GOAL_GIB),
        "image": cfg["out"] + ".png", "quick": quick, "cpus": os.cpu_count(),
    }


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
    if getattr(args, "face", False):
        return _face_run(args)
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
