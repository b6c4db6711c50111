"""``microgeo bench synthesis``: SPEC section 8's measures and the speed of microstructure synthesis.

Sections (each a dict in the result):

- ``fine_scan``: issue 14's case: a 512^2 cheek exemplar at 7 um onto a 512^2 scan at 28 um
  whose finest band is real skin structure (another procedural cheek at 7 um, Gaussian-
  downsampled), 4x to 2048^2 at 7 um, alpha 0.5, seed 1 (``--quick``: 128^2 scan). The four
  measures of ``services.metrics.scan_band_measures`` (low and mid band correlation with the
  scan, high band std and log-spectrum distance against the exemplar), wall and CPU time per
  stage (medians of 3 runs after the first, ``first_run`` that one; ``--quick``: 1), the cut-off, the gains; the four measures against alpha (0, 0.25, 0.5, 0.75, 1); the
  former cut-off (480 um); the matching energy's histogram term on, with the target and the
  vote of sessions 15 to 17 (``histogram_term``: ``HISTOGRAM_TERM``, off since session 18), the
  seam vote's mean and full variance-preserving blend (``vote_mean``, ``vote_exponent_1``),
  ``band_split_k`` 1.25, the ISO split without the power restored above the cut-off
  (``band_split_iso``, the default before session 10), the variance-matched target off
  (``target_match_0``) and the band below the cut-off as the patchwork copies it
  (``below_cutoff_copy``, the default before session 12), its leakage beyond three cut-offs
  kept (``leakage_kept``, the default before session 17), and the matching's settings before
  session 15 (``former_matching``: ``FORMER_MATCHING``). The procedural case also with
  ``band_split_iso``. With
  ``--ebsynth PATH``, Ebsynth on the same inputs as a baseline (``ebsynth``: the four
  measures, its wall and CPU time; ``microgeo.bench._ebsynth``).
- ``procedural``: a procedural cheek exemplar (services.skin, 7 um/px, 24 x 16 mm) onto a scan
  band made from another procedural patch (60 um/px), 2048^2 output at 15 um/px (``--quick``:
  512^2). Quality (``services.metrics.quality_report`` on the central 1024^2), time,
  throughput (megapixels of finished output per second, exemplar preparation included) and
  the speed-up over the Ebsynth figure of the issue (about 160 s per 2048^2 here).
- ``alpha``: the same with alpha = 1.0 (the mesostructure constraint off): mesostructure
  preservation at the cut-off and in the mid band (3 scan pixels) against alpha = 0.5.
- ``pca``: PCA against full windows on a 512^2 output (time and quality; the paper: 3x).
- ``backends``: NumPy reference against OpenCL on a small case (agreement and time).
- ``real_scan``: the Lee Perry-Smith mesostructure (services.scan, 144.7 um/px) as B, a
  512^2 crop of a cheek, with a procedural cheek exemplar: 2048^2 at 36 um/px.
- ``full_face`` (``--full-face`` only, long): the whole Lee Perry-Smith map with five
  procedural exemplars to 16K through ``synthesize_face``, in a child process (its peak
  resident memory is its own), with per-stage times and each region's measures, each region's
  exemplar on the texels' aspect the scan's mesh gives (``lps_texel_aspect``, as an import of
  the GLB records it). Goals: 20 minutes, 6 GiB. ``--queue``: through a private stack instead (``full_face_queue``);
  ``--workers N[,N...]``: through a cluster of N worker machines per N (``full_face_cluster``);
  ``--size S``: an S^2 crop instead of the whole face.
- ``face_reconstructed`` (``--only face-reconstructed`` only, long): the import path on the whole
  face: the Lee Perry-Smith GLB, normal map and 8-bit displacement reconstructed
  (``scan_mesh.import_scan``), then ``synthesize_face`` as ``POST /v1/synthesis`` runs it on such
  a scan (cut-off at least the reconstruction's resolution, alpha 1.0): each region's figures,
  sub-band gains and issue 17's axis-aligned energy (``_region_axis_energy``, goal 0.122) in
  texture pixels and per surface length, also split into the scan's part and the synthesized
  part, beside each region's exemplar laid on the same texels (``_exemplar_axis_energy``) and
  the output's ratio to it (``axis_energy_vs_exemplar``).

Nothing is printed on stdout; progress goes to stderr.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from microgeo.bench._face import FACE_REGIONS, face_inputs, region_figures

EBSYNTH_S_PER_2048 = 160.0
FULL_FACE_GOAL_S = 20 * 60.0
FULL_FACE_GOAL_GIB = 6.0
PARTS = ("fine-scan", "procedural", "backends", "real-scan", "full-face", "face-reconstructed")
AXIS_ENERGY_GOAL = 0.122  # issue 17: 1.1 x an isotropic surface's 0.111
THROUGHPUT_GOAL_MPX_S = 0.3
# The matching's settings before session 15 (kappa 1, 13 x 13 finest windows, the variance-
# matched target at 2, the seam vote at 0.5), reported beside the defaults that replaced them.
FORMER_MATCHING = {
    "kappa": 1.0,
    "window_finest": 13,
    "target_match": 2.0,
    "vote_exponent": 0.5,
    "histogram": 1.0,
}
# The matching of sessions 15 to 17: the histogram term on, the target at 3.5, the vote at 0.6.
HISTOGRAM_TERM = {"histogram": 1.0, "target_match": 3.5, "vote_exponent": 0.6}


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--full-face",
        action="store_true",
        help="synthesis bench: also run the full 16K face (five regions; long)",
    )
    parser.add_argument(
        "--queue",
        action="store_true",
        help="synthesis bench: run --full-face through the queue (private Redis, API, worker)",
    )
    parser.add_argument(
        "--queue-concurrency",
        type=int,
        default=1,
        help="synthesis bench: worker processes for --queue (default 1: PoCL uses every core)",
    )
    parser.add_argument(
        "--workers",
        type=_worker_counts,
        default=None,
        metavar="N[,N...]",
        help="synthesis bench: run the face through a cluster of N worker machines on one host "
        "(PostgreSQL, Redis, S3; bench/_cluster.py), once per N on a fresh cluster, e.g. 1,2,3; "
        "implies --full-face --queue and runs only the face unless --only names other parts",
    )
    parser.add_argument(
        "--size",
        type=int,
        default=None,
        help="synthesis bench: --queue output side in pixels (a crop of the scan of size/4 across "
        "the most regions, e.g. 2048); default the whole 16K face",
    )
    parser.add_argument(
        "--ebsynth",
        default=None,
        metavar="PATH",
        help="synthesis bench: an Ebsynth executable (github.com/jamriska/ebsynth, CPU build) to "
        "run on the fine-scan case as a baseline in the paper's high-pass setup",
    )
    parser.add_argument(
        "--only",
        default=None,
        help="synthesis bench: comma-separated parts to run (fine-scan, procedural, backends, "
        "real-scan, full-face); default all",
    )


def _worker_counts(text: str) -> list[int]:
    try:
        counts = [int(v) for v in text.split(",") if v.strip()]
    except ValueError:
        counts = []
    if not counts or min(counts) < 1:
        raise argparse.ArgumentTypeError(
            f"--workers: positive integers, e.g. 3 or 1,2,3 (not {text!r})"
        )
    return counts


def _log(msg: str) -> None:
    print(f"[bench synthesis] {msg}", file=sys.stderr, flush=True)


def _cpu() -> float:
    r = resource.getrusage(resource.RUSAGE_SELF)
    return r.ru_utime + r.ru_stime


def _round(obj, nd=4):
    if isinstance(obj, float):
        return round(obj, nd)
    if isinstance(obj, dict):
        return {k: _round(v, nd) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_round(v, nd) for v in obj]
    return obj


def _scan_band(n: int, pitch: float, seed: int, region: str = "cheek") -> np.ndarray:
    from services.skin import generate_skin
    from services.synthesis.pyramid import resample

    big = generate_skin(
        (int(n * pitch / 7.0) + 16,) * 2, region=region, pixel_size_um=7.0, seed=seed
    )
    return resample(big, src_pitch=7.0, dst_pitch=pitch, dst_box=(0, n, 0, n))


def _quality(res, b, ex, pyr, *, b_pitch, ex_pitch, eval_side=1024):
    """SPEC section 8's measures of a synthesis of ``b`` from ``ex`` prepared as ``pyr`` (its
    cut-off and band split), on the central ``eval_side`` square."""
    from services import metrics

    out = res.displacement
    h, w = out.shape
    side = min(eval_side, h, w)
    win = ((h - side) // 2, (w - side) // 2, side, side)
    q = metrics.quality_report(
        out,
        b,
        ex,
        out_pixel_size_um=res.pitch_um,
        meso_pixel_size_um=b_pitch,
        exemplar_pixel_size_um=ex_pitch,
        cutoff_um=pyr.cutoff_um,
        band_split_k=pyr.params.band_split_k,
        restore_pitch_um=pyr.restore_pitch_um,
        source_map=res.coords,
        source_order="rc",
        eval_window=win,
    )
    mid = metrics.mesostructure_preservation(
        out, b, out_pixel_size_um=res.pitch_um, meso_pixel_size_um=b_pitch, cutoff_um=3.0 * b_pitch
    )
    mi = q["microstructure"]
    return {
        "lowpass_corr": q["mesostructure"]["corr"],
        "mesostructure_rmse_rel": q["mesostructure"]["rmse_rel"],
        "mesostructure_rmse_rel_floor": q["mesostructure"]["rmse_rel_floor"],
        "mid_band_corr": mid["corr"],
        "mid_band_rmse_rel": mid["rmse_rel"],
        "hp_std_ratio": mi["hp_std_ratio"],
        "spectrum_distance": mi["spectrum_distance"],
        "spectrum_shape_distance": mi["spectrum_shape_distance"],
        "rms_slope_ratio": mi["rms_slope"]["ratio"],
        "patch_reuse": q.get("patch_reuse"),
        "surface_stats": q["surface_stats"],
        "goals": q["goals"],
    }


def _run_one(b, b_pitch, ex, ex_pitch, params, backend="auto"):
    from services.synthesis.analogies import prepare_exemplar, synthesize

    t0, c0 = time.perf_counter(), _cpu()
    pyr = prepare_exemplar(ex, ex_pitch, b_pitch_um=b_pitch, params=params, meso_b=b)
    t1 = time.perf_counter()
    res = synthesize(b, b_pitch, pyr, backend=backend)
    t2, c2 = time.perf_counter(), _cpu()
    mpx = res.displacement.size / 1e6
    return (
        pyr,
        res,
        {
            "prepare_s": t1 - t0,
            "synthesize_s": t2 - t1,
            "total_s": t2 - t0,
            "cpu_s": c2 - c0,
            "output_px": list(res.displacement.shape),
            "throughput_mpx_s": mpx / (t2 - t0),
            "throughput_synthesis_only_mpx_s": mpx / (t2 - t1),
            "band_gain": res.band_gain,
            "subband_gains": list(res.subband_gains) if res.subband_gains else None,
            "levels": pyr.plan.n_levels,
            "windows": list(pyr.plan.windows),
            "pitches_um": list(pyr.plan.pitches_um),
        },
    )


FINE_EX_PITCH = 7.0
FINE_B_PITCH = 28.0


def fine_scan_inputs(
    n: int = 512, n_ex: int = 512, *, region: str = "cheek", seeds: tuple[int, int] = (11, 12)
) -> tuple[np.ndarray, np.ndarray]:
    """Issue 14's inputs: a cheek exemplar (``n_ex``^2 at 7 um, seed 11) and a scan (``n``^2 at
    28 um): another cheek (seed 12) made at 7 um and brought to 28 um by the synthesis'
    Gaussian downsampling, so its finest band (down to 2 scan pixels) is skin structure, not
    noise. Float32, no quantization. ``region`` and ``seeds`` (exemplar, scan) give the same
    shape for the other procedural regions."""
    from services.skin import generate_skin
    from services.synthesis.pyramid import resample

    ex = generate_skin((n_ex, n_ex), region=region, pixel_size_um=FINE_EX_PITCH, seed=seeds[0])
    r = int(FINE_B_PITCH / FINE_EX_PITCH)
    big = generate_skin((r * n + 16,) * 2, region=region, pixel_size_um=FINE_EX_PITCH,
                        seed=seeds[1])
    b = resample(big, src_pitch=FINE_EX_PITCH, dst_pitch=FINE_B_PITCH, dst_box=(0, n, 0, n))
    return ex, np.ascontiguousarray(b, dtype=np.float32)


def _fine_one(b, ex, params, backend="auto") -> tuple[dict, object]:
    from services import metrics
    from services.synthesis.analogies import synthesize

    t0, c0 = time.perf_counter(), _cpu()
    res = synthesize(b, FINE_B_PITCH, ex, FINE_EX_PITCH, params=params, backend=backend)
    t1, c1 = time.perf_counter(), _cpu()
    m = metrics.scan_band_measures(
        res.displacement,
        b,
        ex,
        out_pixel_size_um=res.pitch_um,
        meso_pixel_size_um=FINE_B_PITCH,
        exemplar_pixel_size_um=FINE_EX_PITCH,
    )
    return {
        **m,
        "wall_s": t1 - t0,
        "cpu_s": c1 - c0,
        "stages_s": dict(res.timings_s),
        "output_px": list(res.displacement.shape),
        "cutoff_um": res.cutoff_um,
        "cutoff": res.cutoff,
        "band_gain": res.band_gain,
        "subband_gains": list(res.subband_gains) if res.subband_gains else None,
        "measures_s": time.perf_counter() - t1,
    }, res


def _ebsynth_baseline(b, ex, cutoff: dict, executable: str, wall_s: float) -> dict:
    """Ebsynth on the case (``_ebsynth.run_baseline``) with the four measures and its time,
    styled with the band microgeo synthesized (its cut-off ``cutoff``, ``CutoffChoice``'s
    dict, and split)."""
    from microgeo.bench._ebsynth import run_baseline
    from services import metrics
    from services.synthesis.cutoff import restore_pitch_um
    from services.synthesis.params import SynthesisParams

    cutoff_um = float(cutoff["cutoff_um"])
    rec = restore_pitch_um(SynthesisParams().band_split, cutoff, FINE_B_PITCH)

    _log(f"fine scan: Ebsynth baseline ({executable}), cut-off {cutoff_um:.0f} um")
    out, info = run_baseline(
        ex,
        b,
        exemplar_pitch_um=FINE_EX_PITCH,
        b_pitch_um=FINE_B_PITCH,
        cutoff_um=cutoff_um,
        executable=executable,
        recording_pitch_um=rec,
    )
    m = metrics.scan_band_measures(
        out,
        b,
        ex,
        out_pixel_size_um=FINE_EX_PITCH,
        meso_pixel_size_um=FINE_B_PITCH,
        exemplar_pixel_size_um=FINE_EX_PITCH,
    )
    res = {**m, **info, "speedup_microgeo_wall": info["wall_s"] / wall_s}
    _log(
        "fine scan Ebsynth: low {:.4f} mid {:.3f} high std {:.3f} spectrum {:.3f}, {:.1f} s wall,"
        " {:.1f} s CPU".format(
            m["low_corr"],
            m["mid_corr"],
            m["high_std_ratio"],
            m["spectrum_distance"],
            info["wall_s"],
            info["cpu_s"],
        )
    )
    return res


def _fine_scan(quick: bool, ebsynth: str | None = None) -> dict:
    from services.synthesis.analogies import SynthesisParams

    n = 128 if quick else 512
    _log(f"fine scan: exemplar 512^2 @ 7 um, scan {n}^2 @ 28 um -> {4 * n}^2 @ 7 um")
    ex, b = fine_scan_inputs(n)
    main, _ = _fine_one(b, ex, SynthesisParams(alpha=0.5, seed=1))
    # Time: the median of further runs of the same synthesis. The process's first one also
    # pays for its first use of the device and its buffers (session 17, this VM: 10.5 s
    # against 6.3 s for the next ones), which a worker pays once.
    first = {k: main[k] for k in ("wall_s", "cpu_s", "stages_s")}
    reps = [_fine_one(b, ex, SynthesisParams(alpha=0.5, seed=1))[0] for _ in range(1 if quick else 3)]
    for k in ("wall_s", "cpu_s"):
        main[k] = float(np.median([r[k] for r in reps]))
    main["stages_s"] = {
        k: float(np.median([r["stages_s"][k] for r in reps])) for k in reps[0]["stages_s"]
    }
    main["first_run"] = first
    main["timed_runs"] = len(reps)
    _log(
        "fine scan: low {:.4f} mid {:.3f} high std {:.3f} spectrum {:.3f}, gains {}, {:.1f} s wall,"
        " {:.1f} s CPU".format(
            main["low_corr"],
            main["mid_corr"],
            main["high_std_ratio"],
            main["spectrum_distance"],
            " / ".join(f"{g:.2f}" for g in main["subband_gains"] or ()),
            main["wall_s"],
            main["cpu_s"],
        )
    )
    if ebsynth:
        main["ebsynth"] = _ebsynth_baseline(b, ex, main["cutoff"], ebsynth, main["wall_s"])
    keys = ("low_corr", "mid_corr", "high_std_ratio", "spectrum_distance")
    curve = {}
    for a in (0.0, 0.25, 0.75, 1.0):
        r, _ = _fine_one(b, ex, SynthesisParams(alpha=a, seed=1))
        curve[str(a)] = {k: r[k] for k in keys}
    curve["0.5"] = {k: main[k] for k in keys}
    main["alpha_curve"] = {k: curve[k] for k in sorted(curve, key=float)}
    # The former cut-off rule (max(4 scan px, 480 um)): the figures before issue 14.
    r, _ = _fine_one(b, ex, SynthesisParams(alpha=0.5, seed=1, cutoff_um=480.0))
    main["former_cutoff_480um"] = {
        k: r[k] for k in (*keys, "wall_s", "cpu_s", "band_gain", "subband_gains")
    }
    # The matching energy's histogram term on with the target and the vote of sessions 15 to
    # 17 (HISTOGRAM_TERM; off by default since session 18); the variance-matched target off;
    # the seam vote's mean (the default before 2026-12-17) and full variance-preserving blend
    # against the default's exponent (0.7); towards the power
    # complement (band_split_k); the split without the power restored above the cut-off
    # (band_split="iso"); the band below the cut-off as the patchwork copies it (session 12's
    # default takes it from the sources); that part's leakage beyond three cut-offs kept (the
    # default before session 17); the matching's settings before session 15 (FORMER_MATCHING).
    for name, kw in (
        ("histogram_term", HISTOGRAM_TERM),
        ("target_match_0", {"target_match": 0.0}),
        ("vote_mean", {"vote": "mean"}),
        ("vote_exponent_1", {"vote_exponent": 1.0}),
        ("band_split_k_1.25", {"band_split_k": 1.25}),
        ("band_split_iso", {"band_split": "iso"}),
        ("below_cutoff_copy", {"below_cutoff": "copy"}),
        ("leakage_kept", {"leakage_cutoffs": 0.0}),
        ("former_matching", FORMER_MATCHING),
    ):
        r, _ = _fine_one(b, ex, SynthesisParams(alpha=0.5, seed=1, **kw))
        main[name] = {
            k: r[k]
            for k in (*keys, "goals", "wall_s", "cpu_s", "stages_s", "band_gain", "subband_gains")
        }
        _log(f"fine scan {name}: " + ", ".join(f"{k} {r[k]:.4f}" for k in keys))
    main["scan_px"] = n
    main["exemplar_px"] = 512
    return main


def _procedural(quick: bool) -> dict:
    from services.skin import generate_skin
    from services.synthesis.analogies import SynthesisParams

    n = 128 if quick else 512
    ex_shape = (1024, 1536) if quick else (2304, 3456)
    _log(
        f"procedural: exemplar {ex_shape[1]}x{ex_shape[0]} @ 7 um, scan {n}^2 @ 60 um -> {4 * n}^2"
    )
    ex = generate_skin(ex_shape, region="cheek", pixel_size_um=7.0, seed=3)
    b = _scan_band(n, 60.0, seed=4)
    out = {}
    pyr, res, timing = _run_one(b, 60.0, ex, 7.0, SynthesisParams())
    qual = _quality(res, b, ex, pyr, b_pitch=60.0, ex_pitch=7.0)
    t2048 = timing["total_s"] * (2048 * 2048) / res.displacement.size
    out["procedural"] = {
        **timing,
        **qual,
        "cutoff_um": pyr.cutoff_um,
        "seconds_per_2048sq": t2048,
        "ebsynth_s_per_2048sq": EBSYNTH_S_PER_2048,
        "speedup_vs_ebsynth": EBSYNTH_S_PER_2048 / t2048,
        "throughput_goal_met": timing["throughput_mpx_s"] >= THROUGHPUT_GOAL_MPX_S,
    }
    _log(f"procedural: {timing['total_s']:.1f} s, {timing['throughput_mpx_s']:.2f} MPx/s")
    # The ISO split alone (the default before session 10): the power restored above the
    # cut-off against its leakage into the band B keeps (the low-pass correlation there).
    pyr_k, res_k, timing_k = _run_one(b, 60.0, ex, 7.0, SynthesisParams(band_split="iso"))
    qk = _quality(res_k, b, ex, pyr_k, b_pitch=60.0, ex_pitch=7.0)
    out["procedural"]["band_split_iso"] = {
        k: qk[k]
        for k in (
            "lowpass_corr",
            "mid_band_corr",
            "mid_band_rmse_rel",
            "hp_std_ratio",
            "spectrum_distance",
            "goals",
        )
    } | {"subband_gains": list(res_k.subband_gains or ()), "total_s": timing_k["total_s"]}
    pyr1, res1, timing1 = _run_one(b, 60.0, ex, 7.0, SynthesisParams(alpha=1.0))
    q1 = _quality(res1, b, ex, pyr1, b_pitch=60.0, ex_pitch=7.0)
    out["alpha"] = {
        "alpha_0.5": {
            k: qual[k]
            for k in (
                "lowpass_corr",
                "mesostructure_rmse_rel",
                "mid_band_corr",
                "mid_band_rmse_rel",
            )
        },
        "alpha_1.0": {
            k: q1[k]
            for k in (
                "lowpass_corr",
                "mesostructure_rmse_rel",
                "mid_band_corr",
                "mid_band_rmse_rel",
                "hp_std_ratio",
                "spectrum_distance",
            )
        },
        "alpha_1_worse": bool(
            q1["mid_band_rmse_rel"] > 1.1 * qual["mid_band_rmse_rel"]
            and q1["mesostructure_rmse_rel"] > qual["mesostructure_rmse_rel"]
        ),
        "time_s": timing1["total_s"],
    }
    # PCA against full windows (smaller: the full windows are n^2-dimensional).
    m = 64 if quick else 128
    exs = ex[: ex_shape[0] // 2, : ex_shape[1] // 2]
    bs = b[:m, :m]
    _log("pca vs full windows")
    pyr_p, res_p, tp = _run_one(bs, 60.0, exs, 7.0, SynthesisParams())
    pyr_f, res_f, tf = _run_one(bs, 60.0, exs, 7.0, SynthesisParams(pca=False))
    qp = _quality(res_p, bs, exs, pyr_p, b_pitch=60.0, ex_pitch=7.0, eval_side=4 * m)
    qf = _quality(res_f, bs, exs, pyr_f, b_pitch=60.0, ex_pitch=7.0, eval_side=4 * m)
    keys = (
        "lowpass_corr",
        "mid_band_rmse_rel",
        "hp_std_ratio",
        "spectrum_distance",
        "rms_slope_ratio",
    )
    out["pca"] = {
        "output_px": tp["output_px"],
        "pca": {
            "prepare_s": tp["prepare_s"],
            "synthesize_s": tp["synthesize_s"],
            **{k: qp[k] for k in keys},
            "explained": [lev.basis_p.explained for lev in pyr_p.levels],
        },
        "full_windows": {
            "prepare_s": tf["prepare_s"],
            "synthesize_s": tf["synthesize_s"],
            **{k: qf[k] for k in keys},
        },
        "speedup_synthesis": tf["synthesize_s"] / tp["synthesize_s"],
        "speedup_total": tf["total_s"] / tp["total_s"],
    }
    return out


def _backends() -> dict:
    from services import opencl
    from services.skin import generate_skin
    from services.synthesis.analogies import SynthesisParams, prepare_exemplar, synthesize

    if not opencl.available():
        return {"skipped": f"no OpenCL device ({opencl.describe()})"}
    ex = generate_skin((640, 896), region="nose", pixel_size_um=7.0, seed=5)
    b = _scan_band(64, 60.0, seed=6, region="nose")
    pyr = prepare_exemplar(ex, 7.0, b_pitch_um=60.0, params=SynthesisParams())
    t = time.perf_counter()
    a = synthesize(b, 60.0, pyr, backend="numpy")
    tn = time.perf_counter() - t
    t = time.perf_counter()
    c = synthesize(b, 60.0, pyr, backend="opencl")
    tc = time.perf_counter() - t
    return {
        "device": opencl.describe(),
        "output_px": list(a.displacement.shape),
        "numpy_s": tn,
        "opencl_s": tc,
        "source_map_agreement": float(np.mean(np.all(a.coords == c.coords, axis=2))),
        "band_max_abs_diff_um": float(np.abs(a.band - c.band).max()),
    }


def _real_scan(quick: bool) -> dict:
    from services import metrics, scan
    from services.skin import generate_skin
    from services.synthesis.analogies import SynthesisParams

    if scan.lps_data_dir() is None:
        return {"skipped": "../shared/data/lee-perry-smith is absent"}
    s = scan.load_lps_scan()
    pitch = s["pixel_size_um"]
    n = 128 if quick else 512
    r, c, hh, ww = metrics.inscribed_window(s["region_mask"], label=4)
    side = min(hh, ww)
    y0, x0 = r + (hh - min(n, side)) // 2, c + (ww - min(n, side)) // 2
    n = min(n, side)
    b = np.ascontiguousarray(s["displacement_um"][y0 : y0 + n, x0 : x0 + n])
    ex_shape = (1024, 1536) if quick else (2304, 3456)
    ex = generate_skin(ex_shape, region="cheek", pixel_size_um=7.0, seed=7)
    _log(f"real scan: cheek crop {n}^2 at {pitch:.1f} um -> {4 * n}^2 at {pitch / 4:.1f} um")
    pyr, res, timing = _run_one(b, pitch, ex, 7.0, SynthesisParams())
    qual = _quality(res, b, ex, pyr, b_pitch=pitch, ex_pitch=7.0)
    return {
        "crop": [int(y0), int(x0), n, n],
        "scan_pixel_size_um": pitch,
        "height_scale_um": s["height_scale_um"],
        **timing,
        **qual,
        "cutoff_um": pyr.cutoff_um,
        "attribution": s["attribution"],
    }


def _full_face(
    out_dir: Path, child: str = "--child-full-face", result: str = "full_face_result.json"
) -> dict:
    """Run the full face in a child process; its figures and peak memory."""
    res_file = out_dir / result
    cmd = [sys.executable, "-m", "microgeo.bench.synthesis", child, str(out_dir)]
    t = time.perf_counter()
    proc = subprocess.run(cmd, stdout=subprocess.DEVNULL, stderr=None, check=False)
    wall = time.perf_counter() - t
    peak_kib = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss
    if proc.returncode != 0 or not res_file.exists():
        return {"error": f"child exited with {proc.returncode}", "wall_s": wall}
    res = json.loads(res_file.read_text())
    res["child_wall_s"] = wall
    res["peak_rss_gib"] = peak_kib / 2**20
    res["goals"] = {
        "time": res["synthesis_s"] <= FULL_FACE_GOAL_S,
        "memory": res["peak_rss_gib"] <= FULL_FACE_GOAL_GIB,
    }
    return res


def _axis_measures(crop: np.ndarray, aspect: float) -> dict[str, float]:
    """``axis_energy`` (detail band sigma 16 px) of ``crop`` in texture pixels and per surface
    length on texels of ``aspect``."""
    from services.metrics.axis_energy import axis_energy

    return {
        "texture": axis_energy(crop, detail_sigma_px=16.0),
        "surface": axis_energy(crop, detail_sigma_px=16.0, aspect=aspect),
        "aspect": aspect,
    }


def _region_axis_energy(
    out_map: Path,
    labels: np.ndarray,
    scale: int,
    aspect: dict[str, float] | None = None,
    *,
    scan: tuple[np.ndarray, float, float] | None = None,
) -> dict[str, dict]:
    """Issue 17's measure on the 16K output: ``axis_energy`` (detail band sigma 16 px) of a
    1024^2 crop at the centre of each region's largest inscribed square, in texture pixels
    (``texture``, the issue's figure) and per unit of surface length (``surface``: the
    region's texel ``aspect``, as ``bench scan`` measures the scan). The synthesis lays the skin
    on the texels' aspect (``synthesis.texels``), so isotropic skin reads 0.111 per surface
    length but more in texture pixels (a Gaussian isotropic field 0.125 at aspect 1.34, 0.155 at
    1.69); an axis-aligned step stays axis-aligned in both.

    ``scan``: ``(B, its pitch, the cut-off)``: the crop is also split into what came from the
    scan (``scan_part``: B's low band at the output pitch, as the synthesis adds it) and what
    the synthesis made (``synthesized_part``: the rest), each measured the same way: the
    source's artefacts live in the first, the exemplar's own orientation in the second."""
    from services.imageio import read_image
    from services.metrics.report import inscribed_window
    from services.regions import LABEL_REGIONS
    from services.synthesis.analogies import scan_lowpass_up

    h = read_image(out_map, kind="displacement", channels=1).pixels
    h = h[..., 0] if h.ndim == 3 else h
    out = {}
    for label, name in LABEL_REGIONS.items():
        if name not in FACE_REGIONS or not np.any(labels == label):
            continue
        r0, c0, hh, ww = inscribed_window(labels == label)
        cr, cc = scale * (r0 + hh // 2), scale * (c0 + ww // 2)
        side = min(1024, scale * min(hh, ww))
        box = (cr - side // 2, cr + side // 2, cc - side // 2, cc + side // 2)
        crop = np.asarray(h[box[0] : box[1], box[2] : box[3]], np.float64)
        a = float((aspect or {}).get(name, 1.0))
        out[name] = _axis_measures(crop, a)
        if scan is not None:
            b, b_pitch, cutoff = scan
            low = scan_lowpass_up(b, b_pitch, cutoff, b_pitch / scale, box).astype(np.float64)
            out[name]["scan_part"] = _axis_measures(low, a)
            out[name]["synthesized_part"] = _axis_measures(crop - low, a)
    return out


def _exemplar_axis_energy(
    exemplars: dict[str, Path], aspect: dict[str, float], pitch_um: float
) -> dict[str, dict[str, float]]:
    """The same measure on each region's exemplar as the synthesis reads it: resampled to the
    output's pitch (``services.resampling``) and laid on the region's texels
    (``texel_exemplar``); its centre square, up to 1024^2 (``whole``: the whole exemplar). The
    reference the output's skin can reach (the exemplar's own anisotropy included)."""
    from services.imageio import read_image
    from services.resampling import resample
    from services.synthesis.texels import texel_exemplar

    out = {}
    for name, folder in exemplars.items():
        img = read_image(Path(folder) / "displacement.exr", kind="displacement", channels=1)
        ex = img.pixels[..., 0] if img.pixels.ndim == 3 else img.pixels
        ex = resample(ex, src_pitch=img.pixel_size_um or 7.0, dst_pitch=pitch_um)
        a = float(aspect.get(name, 1.0))
        ex, _ = texel_exemplar(ex, None, a)
        side = min(1024, *ex.shape)
        r0, c0 = (ex.shape[0] - side) // 2, (ex.shape[1] - side) // 2
        out[name] = _axis_measures(np.asarray(ex[r0 : r0 + side, c0 : c0 + side], np.float64), a)
        whole = _axis_measures(np.asarray(ex, np.float64), a)
        out[name]["whole"] = {k: whole[k] for k in ("texture", "surface")}
    return out


def _child_face_reconstructed(out_dir: str) -> None:
    """The import path on the whole face: the Lee Perry-Smith GLB + normal map + 8-bit
    displacement reconstructed (``scan_mesh.import_scan``), then ``synthesize_face`` as
    ``POST /v1/synthesis`` runs it on such a scan (the cut-off at least the reconstruction's
    resolution, alpha 1.0), with each region's figures and axis energy."""
    from services import scan as lps
    from services import scan_mesh
    from services.imageio import write_exr
    from services.synthesis.face import synthesize_face

    out = Path(out_dir)
    t0 = time.perf_counter()
    _, mask, exemplars, s = face_inputs(out / "inputs")
    d = lps.require_lps_data_dir()
    r = scan_mesh.import_scan(
        d / lps.MESH_FILE,
        d / lps.NORMAL_FILE,
        normal_space="tangent",
        displacement_path=d / lps.DISPLACEMENT_FILE,
        uv_origin="top",
        unit_um=lps._DEFAULT_CM_PER_UNIT * 1e4,
    )
    rec = r["reconstruction"]
    meso = write_exr(
        out / "inputs" / "meso_reconstructed.exr",
        r["mesostructure_um"],
        kind="displacement",
        pixel_size_um=s["pixel_size_um"],
        units="um",
        source="scan_mesh.import_scan",
    )
    t_inputs = time.perf_counter() - t0

    def progress(f, m):
        if f >= 1.0 or int(f * 20) != int(progress.last * 20):
            _log(f"face from the reconstruction {f * 100:5.1f}% {m}")
        progress.last = f

    progress.last = 0.0
    aspect = lps_texel_aspect(s["region_mask"])
    t1 = time.perf_counter()
    rep = synthesize_face(
        meso,
        mask,
        exemplars,
        out_dir=out / "face",
        progress=progress,
        extra=s["exr_extra"],
        texel_aspect=aspect,
        alpha=1.0,
        cutoff_floor_um=rec["resolution_um"],
    )
    t_syn = time.perf_counter() - t1
    axis = _region_axis_energy(
        out / "face" / "displacement.exr",
        s["region_mask"],
        4,
        aspect,
        scan=(r["mesostructure_um"], s["pixel_size_um"], rep["cutoff_um"]),
    )
    ex_axis = _exemplar_axis_energy(exemplars, aspect, rep["out_pixel_size_um"])
    result = {
        "reconstruction": rec,
        "inputs_s": t_inputs,
        "synthesis_s": t_syn,
        "cutoff_um": rep["cutoff_um"],
        "cutoff": {k: v for k, v in (rep.get("cutoff") or {}).items() if k != "bands"},
        "alpha": rep["params"].get("alpha"),
        "regions": region_figures(rep),
        "subband_gains": rep.get("subband_gains"),
        "texel_aspect": aspect,
        "axis_energy": axis,
        "exemplar_axis_energy": ex_axis,
        "axis_energy_goal": AXIS_ENERGY_GOAL,
        "axis_energy_vs_exemplar": {
            k: v["texture"] / ex_axis[k]["whole"]["texture"]
            for k, v in axis.items()
            if k in ex_axis
        },
        "axis_energy_within": {
            k: {m: v[m] <= AXIS_ENERGY_GOAL for m in ("texture", "surface")}
            for k, v in axis.items()
        },
    }
    (out / "face_reconstructed_result.json").write_text(json.dumps(result, indent=1))


def lps_texel_aspect(region_mask) -> dict[str, float]:
    """The Lee Perry-Smith texels' aspect per region from its mesh (what an import of the GLB
    records, ``scan_mesh.region_texel_aspect``), at the 1K normal map's texels."""
    from services import scan as lps
    from services import scan_mesh, tangent

    m = scan_mesh._flip_uv(scan_mesh.load_mesh(lps.require_lps_data_dir() / lps.MESH_FILE), "top")
    fr = tangent.rasterize_frames(
        m["positions"], m["texcoords"], m["normals"], m["indices"], (1024, 1024)
    )
    return scan_mesh.region_texel_aspect(fr, region_mask)


def _child_full_face(out_dir: str) -> None:
    from services.synthesis.face import synthesize_face

    out = Path(out_dir)
    t0 = time.perf_counter()
    meso, mask, exemplars, s = face_inputs(out / "inputs")
    t_inputs = time.perf_counter() - t0
    marks = []

    def progress(f, m):
        if not marks or m.split()[0] != marks[-1][1].split()[0] or f >= 1.0:
            marks.append((round(time.perf_counter() - t1, 1), m, round(f, 3)))
            _log(f"full face {f * 100:5.1f}% {m}")

    aspect = lps_texel_aspect(s["region_mask"])
    t1 = time.perf_counter()
    rep = synthesize_face(
        meso,
        mask,
        exemplars,
        out_dir=out / "face",
        progress=progress,
        extra=s["exr_extra"],
        texel_aspect=aspect,
    )
    t_syn = time.perf_counter() - t1
    sizes = {p.name: p.stat().st_size for p in (out / "face").glob("*.exr")}
    result = {
        "out_shape": rep["out_shape"],
        "out_pixel_size_um": rep["out_pixel_size_um"],
        "inputs_s": t_inputs,
        "synthesis_s": t_syn,
        "stages_s": rep["timings_s"],
        "cutoff_um": rep["cutoff_um"],
        "cutoff": {k: v for k, v in (rep.get("cutoff") or {}).items() if k != "bands"},
        "work_items": rep["work_items"],
        "regions": region_figures(rep),
        "band_split_k": rep["params"].get("band_split_k"),
        "texel_aspect": aspect,
        "subband_gains": rep.get("subband_gains"),
        "band_gains": rep.get("band_gains"),
        "guide_remap": rep.get("guide_remap"),  # per component: gain, filter, signal_gain
        "file_bytes": sizes,
        "device": rep["device"],
        "progress_marks": marks[-40:],
    }
    (out / "full_face_result.json").write_text(json.dumps(result, indent=1))


def run(args: argparse.Namespace) -> dict:
    quick = bool(getattr(args, "quick", False))
    t0 = time.perf_counter()
    res: dict = {"quick": quick}
    try:
        from services import opencl

        res["device"] = opencl.describe()
    except Exception as exc:  # noqa: BLE001
        res["device"] = f"none ({exc})"
    res["load_avg_start"] = list(os.getloadavg())
    if getattr(args, "ebsynth", None):
        from microgeo.bench._ebsynth import find_ebsynth

        args.ebsynth = str(find_ebsynth(args.ebsynth))  # before any long part
    parts = set(PARTS)
    workers = getattr(args, "workers", None)
    if workers:  # a cluster run: the face only, through the queue
        args.full_face, args.queue = True, True
        parts = set()
    if getattr(args, "only", None):
        parts = {p.strip() for p in args.only.split(",") if p.strip()}
        unknown = sorted(parts - set(PARTS))
        if unknown:
            raise ValueError(f"--only: unknown part(s) {unknown}; known: {', '.join(PARTS)}")
        if "full-face" in parts:
            args.full_face = True
    if "fine-scan" in parts:
        res["fine_scan"] = _fine_scan(quick, getattr(args, "ebsynth", None))
    if "procedural" in parts:
        res.update(_procedural(quick))
    if "backends" in parts:
        res["backends"] = _backends()
    if "real-scan" in parts:
        res["real_scan"] = _real_scan(quick)
    if getattr(args, "only", None) and "face-reconstructed" in parts:  # long: only when named
        with tempfile.TemporaryDirectory(prefix="microgeo-bench-face-rec-") as tmp:
            res["face_reconstructed"] = _full_face(
                Path(tmp), "--child-face-reconstructed", "face_reconstructed_result.json"
            )
    if getattr(args, "full_face", False):
        out = (
            Path(args.out)
            if getattr(args, "out", None)
            else Path(tempfile.mkdtemp(prefix="microgeo-bench-face-"))
        )
        out.mkdir(parents=True, exist_ok=True)
        key = "full_face_queue" if getattr(args, "queue", False) else "full_face"
        if workers:
            key = "full_face_cluster"
        try:
            if workers:
                from microgeo.bench._face_queue import run_face_cluster

                res[key] = run_face_cluster(
                    out,
                    workers=workers,
                    concurrency=int(getattr(args, "queue_concurrency", 1) or 1),
                    size=getattr(args, "size", None),
                    quick=quick,
                )
            elif getattr(args, "queue", False):
                from microgeo.bench._face_queue import run_face_queue

                res[key] = run_face_queue(
                    out,
                    concurrency=int(getattr(args, "queue_concurrency", 1) or 1),
                    goal_s=FULL_FACE_GOAL_S,
                    goal_gib=FULL_FACE_GOAL_GIB,
                    quick=quick,
                    size=getattr(args, "size", None),
                )
            else:
                res[key] = _full_face(out)
        finally:
            if getattr(args, "out", None):
                res.setdefault(key, {})["out_dir"] = str(out)
            else:  # GBs of 16K maps (and for --queue the workspace) in a temporary folder
                import shutil

                shutil.rmtree(out, ignore_errors=True)
    res["load_avg_end"] = list(os.getloadavg())
    res["wall_s"] = time.perf_counter() - t0
    return _round(res)


if __name__ == "__main__":
    if len(sys.argv) == 3 and sys.argv[1] == "--child-full-face":
        _child_full_face(sys.argv[2])
    elif len(sys.argv) == 3 and sys.argv[1] == "--child-face-reconstructed":
        _child_face_reconstructed(sys.argv[2])
    else:
        print(
            "usage: python -m microgeo.bench.synthesis --child-full-face|--child-face-reconstructed"
            " OUT_DIR",
            file=sys.stderr,
        )
        sys.exit(2)
