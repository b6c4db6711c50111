"""Measurement accuracy benchmarks (issue 3, item 7): ``microgeo bench measure [--quick] [--json]``.

- ``specular_normals``: simulated sessions (procedural forehead skin, the simulator's default
  albedo maps) through :func:`services.measure.process_session`; mean angular error of the
  written normals against the simulator's ground truth, per rig (``led-sphere``, ``dome12``),
  noise (``none``, ``realistic``) and slope bin (ground-truth tilt), with the per-pixel
  (not height-projected) normals beside them at realistic noise. Goals: led-sphere 0.5
  degrees noise-free and 1.5 at realistic noise, dome12 2 degrees; and, as a reference, dome12
  at realistic noise captured the first version's way (10 frames, no complements, one
  exposure for all frames).
- ``motion``: the same with subject motion between frames, compensated or not.
- ``brdf``: m1, m2, w recovered from sessions rendered with the paper's Table 1 values
  (goal: within 5 %), on the led-sphere noise-free, plus the dome12 and realistic noise.
- ``diligent_ball``: least-squares and robust photometric stereo on DiLiGenT's ball
  (``../shared/data``; goals: LS within 0.2 degrees of the published 4.10, robust at most 2.5).
- ``integration``: :mod:`microgeo.bench.integrate_bench` (diligent-normals depth errors, 16K
  time and memory, blend error).

``--full-size``: the full-size sessions only (``bench_full_size``); with ``--queue``, full-size
dome12 and LED sphere sessions at realistic noise through the queue instead (:mod:`microgeo.bench._measure_queue`).

``run(args)`` returns a dict and prints nothing on stdout (progress goes to stderr).
``args.quick``: 64 x 64 patches and fewer cases (a smoke run, not the goals).
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
import tempfile
import time
from dataclasses import asdict
from pathlib import Path

import numpy as np

from microgeo.bench._measure_common import (  # shared with _measure_queue
    _CHILD,
    _SIM_CHILD,
    FULL_SIZE,
    FULL_SIZE_GOALS,
    _child,
    _errors,
)

REPO = Path(__file__).resolve().parents[2]
DATA = REPO.parent / "shared" / "data"
BALL = DATA / "diligent" / "ballPNG"
TABLE1 = {"forehead": (0.150, 0.050, 0.88), "cheek": (0.150, 0.125, 0.60),
          "nose": (0.100, 0.075, 0.80), "chin": (0.125, 0.100, 0.90)}
GOALS = {"led-sphere/none": 0.5, "led-sphere/realistic": 1.5, "dome12/none": 2.0, "dome12/realistic": 2.0}




def add_arguments(parser: argparse.ArgumentParser) -> None:
    """``--full-size``: the production-size sessions only (issue 13); ``--quick`` and ``--out``
    come from ``microgeo bench``."""
    parser.add_argument("--full-size", action="store_true",
                        help="measure bench: full-size (3430 x 2290) dome12 and led-sphere sessions, clean and "
                             "at realistic noise: wall, CPU, peak RSS, per-stage times, normal and BRDF errors; "
                             "with --queue, full-size dome12 and led-sphere sessions at realistic noise pushed by "
                             "the capture agent's uploader through a private stack (measure, render and check jobs)")


def _log(msg: str) -> None:
    print(f"[measure bench] {msg}", file=sys.stderr, flush=True)


def _session(root: Path, rig: str, noise: str, size: int, *, region: str = "forehead", lobes=None,
             motion_px: float = 0.0, seed: int = 7, legacy: bool = False) -> Path:
    from services.simulate import simulate_session
    from services.skin import generate_skin

    tag = f"{rig}_{noise}_{size}_{region}_{motion_px}_{seed}" + ("_legacy" if legacy else "") + (
        "" if lobes is None else "_" + "_".join(f"{lb['m']}-{lb['weight']}" for lb in lobes))
    out = root / "sessions" / tag
    if not (out / "session.json").is_file():
        kw = {} if lobes is None else {"brdf_lobes": lobes}
        if legacy:  # the 10-frame sequence under one shared exposure (the first version's capture)
            kw.update(complements=False, exposure="shared")
        simulate_session(generate_skin(size, region=region, seed=seed), rig=rig, out_dir=out, noise=noise,
                         seed=seed, region=region, motion_px=motion_px, **kw)
    return out



def _measure(session: Path, work: Path, **kwargs) -> tuple[dict, Path]:
    from services.measure import process_session

    out = work / "exemplars" / session.name
    t0 = time.perf_counter()
    report = process_session(session, out, **kwargs)
    report["_wall_s"] = round(time.perf_counter() - t0, 2)
    return report, out


def bench_normals(work: Path, size: int, quick: bool) -> dict:
    from services.imageio import read_image

    table = {}
    for rig in ("led-sphere", "dome12"):
        for noise in ("none", "realistic"):
            key = f"{rig}/{noise}"
            _log(f"specular normals {key} {size}x{size}")
            s = _session(work, rig, noise, size)
            rep, ex = _measure(s, work, brdf_iterations=2 if quick else 3)
            row = _errors(s, ex)
            row["goal_deg"] = GOALS[key]
            row["meets_goal"] = row["mean_deg"] <= GOALS[key]
            row["process_s"] = rep["_wall_s"]
            ss_true = float(read_image(s / "ground_truth" / "single_scatter_albedo.exr").pixels.mean())
            row["single_scatter"] = {"model_estimate_mean": round(rep["single_scatter"]["model_estimate_mean"], 5),
                                     "truth_mean": round(ss_true, 5)}
            if noise == "realistic" and not quick:
                _, ex_raw = _measure(s, work / "raw", brdf_iterations=1, integrable=False)
                row["per_pixel_normals"] = {k: v for k, v in _errors(s, ex_raw).items() if k != "by_tilt_deg"}
            table[key] = row
    if not quick:  # reference: what the complements and per-condition exposure buy on dome12
        _log(f"specular normals dome12/realistic, 10 frames, shared exposure {size}x{size}")
        s = _session(work, "dome12", "realistic", size, legacy=True)
        rep, ex = _measure(s, work / "legacy", brdf_iterations=1)
        row = {k: v for k, v in _errors(s, ex).items() if k != "by_tilt_deg"}
        row["capture"] = "no complements, one exposure for all frames (reference, not a goal)"
        table["dome12/realistic/10-frame-shared-exposure"] = row
    return table


def bench_motion(work: Path, size: int, quick: bool) -> dict:
    out = {}
    motion_px = 0.5
    for rig in ("led-sphere",) if quick else ("led-sphere", "dome12"):
        s = _session(work, rig, "none", size, motion_px=motion_px, seed=11)
        row = {"motion_px_rms": motion_px}
        for comp in (True, False):
            _log(f"motion {rig} compensate={comp}")
            rep, ex = _measure(s, work / ("comp" if comp else "nocomp"), brdf_iterations=1,
                               compensate_motion=comp)
            row["compensated" if comp else "not_compensated"] = _errors(s, ex)["mean_deg"]
            if comp:
                truth = json.loads((s / "ground_truth" / "truth.json").read_text())["motion"]["frames"]
                offs = {f["file"]: np.array(f["offset_px"]) for f in truth}
                est = rep["motion"]["frames"]
                errs = [float(np.hypot(*(np.array(est[k]["shift_px"]) - offs[k]))) for k in est]
                row["shift_error_px"] = {"mean": round(float(np.mean(errs)), 4), "max": round(float(np.max(errs)), 4)}
        out[rig] = row
    return out


def bench_brdf(work: Path, size: int, quick: bool) -> dict:
    cases = [("led-sphere", "none", r) for r in TABLE1]
    if not quick:
        # at realistic noise: which regions' two lobes the data resolve (issue 13, item 6)
        cases += [("dome12", "none", "forehead")] + [(rig, "realistic", r) for rig in ("led-sphere", "dome12")
                                                     for r in TABLE1]
    else:
        cases = cases[:2]
    out = {}
    for rig, noise, region in cases:
        m1, m2, w = TABLE1[region]
        lobes = [{"m": m1, "weight": w}, {"m": m2, "weight": 1 - w}]
        _log(f"brdf {region} {rig}/{noise}")
        s = _session(work, rig, noise, size, region=region, lobes=lobes, seed=21)
        rep, _ = _measure(s, work / "brdf", brdf_iterations=2 if quick else 5)
        fl = rep["brdf"]["lobes"]
        got = (fl[0]["m"], fl[1]["m"], fl[0]["weight"])
        rel = [abs(g / t - 1) for g, t in zip(got, (m1, m2, w))]
        # The lobe shape itself: near-equal lobes (cheek) leave w weakly determined while the
        # distribution they describe is recovered closely.
        from services.brdf_fit import observed_mix

        theta = np.radians(np.linspace(0.0, 20.0, 81))
        d_err = np.abs(observed_mix(theta, *got) / observed_mix(theta, m1, m2, w) - 1)
        out[f"{region}/{rig}/{noise}"] = {
            "truth": {"m1": m1, "m2": m2, "w": w},
            "fitted": {"m1": round(got[0], 5), "m2": round(got[1], 5), "w": round(got[2], 5)},
            "rel_error": {"m1": round(rel[0], 4), "m2": round(rel[1], 4), "w": round(rel[2], 4)},
            "within_5_percent": max(rel) <= 0.05,
            "lobe_d_max_rel_error_0_20_deg": round(float(d_err.max()), 4),
            "residual": rep["brdf"]["residual"],
            "confidence_rel_sd": (rep["brdf"].get("confidence") or {}).get("relative"),
            # brdf_fit.lobe_resolution: two_lobes, ambiguous or one_lobe, with its reason
            "verdict": (rep["brdf"].get("resolution") or {}).get("verdict"),
            "verdict_reason": (rep["brdf"].get("resolution") or {}).get("reason"),
            "rounds": rep["brdf"]["iterations"],
        }
    return out


def bench_diligent() -> dict:
    if not BALL.is_dir():
        return {"skipped": f"real data not available: {BALL} is absent"}
    import cv2
    import scipy.io

    from services import photometry as P

    lights = np.loadtxt(BALL / "light_directions.txt")
    inten = np.loadtxt(BALL / "light_intensities.txt")
    names = (BALL / "filenames.txt").read_text().split()
    mask = cv2.imread(str(BALL / "mask.png"), cv2.IMREAD_UNCHANGED)
    mask = (mask[..., 0] if mask.ndim == 3 else mask) > 0
    gt = scipy.io.loadmat(str(BALL / "Normal_gt.mat"))["Normal_gt"]
    imgs = np.empty((len(names),) + mask.shape, np.float32)
    for i, name in enumerate(names):
        im = cv2.imread(str(BALL / name), cv2.IMREAD_UNCHANGED)[..., ::-1].astype(np.float32) / 65535.0
        imgs[i] = (im / inten[i].astype(np.float32)) @ P.LUMA.astype(np.float32)
    out = {"lights": len(names), "pixels": int(mask.sum()), "grey": "Rec. 601 luma of intensity-normalized RGB",
           "published_ls_deg": 4.10}
    t0 = time.perf_counter()
    n_ls, _ = P.photometric_stereo(imgs, lights, mask=mask)
    out["least_squares_deg"] = round(float(P.angular_error_deg(n_ls, gt, mask).mean()), 4)
    out["least_squares_s"] = round(time.perf_counter() - t0, 3)
    t0 = time.perf_counter()
    n_rb, _ = P.robust_photometric_stereo(imgs, lights, mask=mask)
    out["robust_deg"] = round(float(P.angular_error_deg(n_rb, gt, mask).mean()), 4)
    out["robust_s"] = round(time.perf_counter() - t0, 3)
    out["robust"] = "darkest 30 % and brightest 20 % of each pixel's observations left out"
    out["meets_goals"] = {"least_squares_within_0.2_of_4.10": abs(out["least_squares_deg"] - 4.10) <= 0.2,
                          "robust_at_most_2.5": out["robust_deg"] <= 2.5}
    return out


def bench_full_size(work: Path) -> dict:
    """Full-size sessions (issue 13): each simulated once (cached under ``work``), then
    measured in a fresh process; wall, CPU, peak RSS, ``report.json``'s stage times, the
    normals' error against the ground truth and the fitted lobes against the simulated ones."""
    w, h = FULL_SIZE
    out = {"size_px": [w, h], "goals": FULL_SIZE_GOALS}
    for rig in ("dome12", "led-sphere"):
        for noise in ("none", "realistic"):
            key = f"{rig}/{noise}"
            s = work / "sessions" / f"full_{rig}_{noise}"
            row: dict = {}
            if not (s / "session.json").is_file():
                _log(f"full size: simulating {key} {w}x{h}")
                sim = _child(_SIM_CHILD, str(s), str(w), str(h), rig, noise)
                row["simulate"] = {k: v for k, v in sim.items() if k != "stdout"}
            _log(f"full size: measuring {key}")
            ex = work / "exemplars" / f"full_{rig}_{noise}"
            try:
                res = _child(_CHILD, str(s), str(ex))
            except RuntimeError as exc:
                row["error"] = str(exc)
                out[key] = row
                continue
            report = json.loads((ex / "report.json").read_text())
            truth = json.loads((s / "ground_truth" / "truth.json").read_text())
            row.update({k: v for k, v in res.items() if k != "stdout"})
            row["stages_s"] = report.get("timings")
            row["normals"] = {k: v for k, v in _errors(s, ex).items() if k != "by_tilt_deg"}
            fl = report["brdf"]["lobes"]
            tl = truth.get("brdf", {}).get("lobes") or []
            row["brdf"] = {"fitted": [{"m": lb["m"], "weight": lb["weight"]} for lb in fl], "truth": tl}
            if len(tl) == 2:
                got, want = (fl[0]["m"], fl[1]["m"], fl[0]["weight"]), (tl[0]["m"], tl[1]["m"], tl[0]["weight"])
                row["brdf"]["rel_error"] = {k: round(abs(g / t - 1), 4) for k, g, t in zip(("m1", "m2", "w"), got, want)}
            row["meets_goals"] = {"wall": row["wall_s"] <= FULL_SIZE_GOALS["wall_s"],
                                  "peak_rss": row["peak_rss_gib"] <= FULL_SIZE_GOALS["peak_rss_gib"]}
            out[key] = row
            shutil.rmtree(ex, ignore_errors=True)
    return out


def run(args: argparse.Namespace) -> dict:
    from services.simulate import CameraModel

    if getattr(args, "full_size", False):
        import os

        out_dir = getattr(args, "out", None)
        work = Path(out_dir) / "measure" if out_dir else Path(tempfile.mkdtemp(prefix="measure-bench-"))
        work.mkdir(parents=True, exist_ok=True)
        try:
            if getattr(args, "queue", False):  # --queue: the flag the synthesis bench registers
                from microgeo.bench._measure_queue import bench_full_size_queue

                return {"full_size_queue": bench_full_size_queue(work), "cores": os.cpu_count()}
            return {"full_size": bench_full_size(work), "cores": os.cpu_count()}
        finally:
            if not out_dir:
                shutil.rmtree(work, ignore_errors=True)
    quick = bool(getattr(args, "quick", False))
    size = 64 if quick else 160
    result: dict = {
        "quick": quick,
        "patch_px": size,
        "pixel_size_um": 7.0,
        "noise_model": {**asdict(CameraModel()),
                        "description": "realistic: Poisson shot noise of full_well_e electrons at the white "
                        "level, Gaussian read noise read_noise_e RMS, 14-bit quantization, clipping at "
                        "white; one shot per frame; each condition's exposure puts the 99.9th "
                        "percentile of its parallel frame at 80 % of full scale (both polarizations "
                        "share it); gradient rigs capture the complements (16 frames)"},
    }
    out_dir = getattr(args, "out", None)
    keep = out_dir is not None
    work = Path(out_dir) / "measure" if keep else Path(tempfile.mkdtemp(prefix="measure-bench-"))
    work.mkdir(parents=True, exist_ok=True)
    try:
        t0 = time.perf_counter()
        result["diligent_ball"] = bench_diligent()
        result["specular_normals"] = bench_normals(work, size, quick)
        result["motion"] = bench_motion(work, 64 if quick else 128, quick)
        result["brdf"] = bench_brdf(work, size, quick)
        result["measure_wall_s"] = round(time.perf_counter() - t0, 1)
        _log("integration")
        try:
            from microgeo.bench import integrate_bench

            result["integration"] = integrate_bench.run(args)
        except ModuleNotFoundError as exc:
            result["integration"] = {"skipped": f"integration benchmark not available: {exc}"}
    finally:
        if not keep:
            shutil.rmtree(work, ignore_errors=True)
    normals = result["specular_normals"]
    brdf_rows = result["brdf"]
    result["summary"] = {
        "specular_normals_mean_deg": {k: v["mean_deg"] for k, v in normals.items()},
        "specular_normals_goals_met": {k: v["meets_goal"] for k, v in normals.items() if "meets_goal" in v},
        "brdf_within_5_percent": {k: v["within_5_percent"] for k, v in brdf_rows.items()},
        "diligent": result["diligent_ball"].get("meets_goals", result["diligent_ball"].get("skipped")),
    }
    return result
