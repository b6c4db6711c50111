"""A full-size session through the queue (``microgeo bench measure --full-size --queue``; issue 13, item 3).

A session simulated by :func:`services.simulate.simulate_session` (in a fresh process, as
``bench_full_size`` does; cached under the bench folder) is put into a capture agent's spool
(its frames hard-linked, as ``agent capture`` leaves a finished session) and pushed by the
agent's own :class:`capture_agent.uploader.Uploader` (session create, tus uploads with
per-chunk SHA-256, commit, verify) to a private stack (``_stack.Stack``: Redis broker, SQLite,
local store, API, one worker at concurrency 1). The commit queues the measure job; the measure
job queues the exemplar's render and its check against the photographs. Figures: the push's
wall and MB/s, the measure job's queue wait and wall (the jobs' timestamps) with the
measurement's stage times (``report.json`` of the stored exemplar), the render's and check's
walls, the worker process tree's and the API's peak memory (``_proctree.TreeSampler``, one per
phase), the end-to-end time, and the exemplar's normal and BRDF errors against the simulator's
ground truth (its maps downloaded through the API, as ``bench_full_size`` compares them).

The full-size session is not captured through the simulated dome: ``SimulatedCamera`` renders
each frame whole, while ``simulate_session`` streams; the bytes pushed are those of the same
16-frame session the dome would spool.
"""

from __future__ import annotations

import json
import os
import shutil
import sys
import time
from pathlib import Path

from microgeo.bench._jobs import follow_up, span, stamp, wait_logged
from microgeo.bench._proctree import TreeSampler, tree_cpu_s


def _log(msg: str) -> None:
    print(f"[measure bench queue] {msg}", file=sys.stderr, flush=True)


def _link_or_copy(src: Path, dst: Path) -> None:
    try:
        os.link(src, dst)
    except OSError:
        shutil.copy2(src, dst)


def spool_session(spool, session: Path):
    """Put a finished session folder (``session.json`` and its frames) into ``spool`` as
    ``agent capture`` does (a locked partial folder renamed into ``sessions/``)."""
    manifest = json.loads((session / "session.json").read_text())
    local_id = "bench-" + session.name
    partial = spool.new_partial(local_id)
    try:
        for fr in manifest["frames"]:
            _link_or_copy(session / fr["file"], partial / fr["file"])
        shutil.copy2(session / "session.json", partial / "session.json")
        return spool.add_session(partial, local_id)
    except BaseException:
        spool.discard_partial(partial)
        raise


def _span(a: float | None, b: float | None) -> float | None:
    d = span(a, b)
    return None if d is None else round(d, 2)


def _job_times(job: dict) -> dict:
    created, started, finished = (stamp(job.get(k)) for k in ("created_at", "started_at", "finished_at"))
    return {"id": job["id"], "state": job["state"], "attempts": job.get("attempts"),
            "queue_wait_s": _span(created, started), "wall_s": _span(started, finished),
            "error": job.get("error") if job["state"] != "succeeded" else None}


def _mem(sampler: TreeSampler) -> dict:
    return {k: round(v, 3) if isinstance(v, float) else v for k, v in sampler.stop().items()}


def run_measure_queue(session: Path, work: Path, *, timeout_s: float = 3600) -> dict:
    """Push ``session`` (a simulated session folder with its ``ground_truth/``) through a private
    stack in ``work/workspace`` and follow its measure, render and check jobs to their end."""
    from microgeo.bench._stack import Stack

    manifest = json.loads((session / "session.json").read_text())
    frames_bytes = sum((session / fr["file"]).stat().st_size for fr in manifest["frames"])
    cam = manifest.get("camera") or {}
    res: dict = {"session": {"rig": (manifest.get("rig") or {}).get("id"), "frames": len(manifest["frames"]),
                             "width": cam.get("width"), "height": cam.get("height"),
                             "frames_mb": round(frames_bytes / 1e6, 1)},
                 "broker": "redis", "workers": 1, "concurrency": 1,
                 "pushed_by": "capture_agent.uploader.Uploader (simulated session put in the agent's spool)"}
    home = work / "workspace"
    shutil.rmtree(home, ignore_errors=True)
    shutil.rmtree(work / "agent", ignore_errors=True)
    _log(f"private stack in {home} (Redis, SQLite, local store; 1 worker, concurrency 1)")
    with Stack(home, redis=True, workers=1, concurrency=1) as stack:
        _drive(stack, session, manifest, frames_bytes, work, res, timeout_s)
    return res


def _drive(stack, session: Path, manifest: dict, frames_bytes: int, work: Path, res: dict,
           timeout_s: float) -> None:
    from capture_agent.config import AgentSettings
    from capture_agent.spool import Spool
    from capture_agent.uploader import Uploader
    from microgeo.client import Client

    home = stack.home
    worker_pid, api_pid = stack.procs[-1].pid, stack.procs[-2].pid
    staff = Client(stack.url, stack.token("staff"), timeout=600)
    settings = AgentSettings(api_url=stack.url, token=stack.token("capture"), home=work / "agent",
                             timeout_s=600)
    settings.home.mkdir(parents=True, exist_ok=True)
    with Spool(settings.home) as spool:
        s = spool_session(spool, session)
        _log(f"pushing {len(manifest['frames'])} frames, {frames_bytes / 1e6:.0f} MB (tus, "
             f"{settings.chunk_bytes >> 20} MiB chunks)")
        cpu_idle = tree_cpu_s(worker_pid)
        t_push = time.time()
        up_sampler = TreeSampler(api_pid)  # the API receives the bytes
        up_sampler.start()
        with Uploader(settings, spool) as up:
            pushed = up.push_session(s.local_id)
        t_pushed = time.time()
        up_mem = _mem(up_sampler)
    push_s = t_pushed - t_push
    res["push"] = {"wall_s": round(push_s, 2), "mb_per_s": round(frames_bytes / 1e6 / push_s, 1),
                   "state": pushed.state.value, "error": pushed.error, "api_memory": up_mem,
                   "includes": f"session create, {len(manifest['frames'])} tus uploads (per-chunk and whole-file SHA-256), "
                               "commit, verify"}
    _log(f"pushed in {push_s:.1f} s ({frames_bytes / 1e6 / push_s:.1f} MB/s): {pushed.state.value}")
    if pushed.error or not pushed.job_id:
        res["error"] = f"push did not finish: {pushed.error}"
        return
    m_sampler = TreeSampler(worker_pid)
    m_sampler.start()
    measure = wait_logged(staff, pushed.job_id, timeout_s=timeout_s, label="measure", t0=t_push, log=_log)
    cpu_measured = tree_cpu_s(worker_pid)
    res["measure_job"] = _job_times(measure)
    res["measure_job"]["memory"] = _mem(m_sampler)
    # the worker tree's CPU from the push's start (it idles during the push) to the poll that saw
    # the measure job end (the render it queued may have run up to a second of it)
    res["measure_job"]["worker_cpu_s"] = round(cpu_measured - cpu_idle, 2)
    if measure["state"] != "succeeded":
        res["error"] = f"measure job {measure['state']}: {measure.get('error')}"
        res["worker_log_tail"] = (home / "worker0.log").read_text(errors="replace")[-2000:]
        return
    exemplar_id = measure["result"]["exemplar_id"]
    ex = staff.exemplar(exemplar_id)
    res["exemplar"] = {"id": exemplar_id, "width": ex["width"], "height": ex["height"],
                       "pixel_size_um": ex["pixel_size_um"], "maps": sorted(ex["maps"])}
    res["measure_job"]["stages_s"] = (ex.get("report") or {}).get("timings")
    res["measure_job"]["log_tail"] = staff.job_logs(measure["id"], tail=5)[-1200:]
    r_sampler = TreeSampler(worker_pid)
    r_sampler.start()
    after = {}
    for kind in ("render", "exemplar_check"):
        job = follow_up(staff, kind, "exemplar_id", exemplar_id, timeout_s=120)
        if job is None:
            after[kind] = {"state": "not queued"}
            continue
        job = wait_logged(staff, job["id"], timeout_s=timeout_s, label=kind, t0=t_push, log=_log)
        after[kind] = _job_times(job)
    t_end = time.time()
    mem_after = _mem(r_sampler)
    res["render_and_check_worker_cpu_s"] = round(tree_cpu_s(worker_pid) - cpu_measured, 2)
    res["render_job"] = after["render"]
    res["check_job"] = after["exemplar_check"]
    res["render_and_check_memory"] = mem_after
    render_end = None
    if "id" in res["render_job"]:
        render_end = stamp(staff.job(res["render_job"]["id"]).get("finished_at"))
    res["end_to_end_s"] = {"push_start_to_exemplar": _span(t_push, stamp(measure.get("finished_at"))),
                           "push_start_to_render_done": _span(t_push, render_end),
                           "push_start_to_all_done": _span(t_push, t_end)}
    res["errors"] = _exemplar_errors(staff, ex, session, work / "exemplar")


def _exemplar_errors(api, ex: dict, session: Path, dest: Path) -> dict:
    """The stored exemplar's normals and lobes against the simulator's ground truth."""
    from microgeo.bench._measure_common import _errors

    shutil.rmtree(dest, ignore_errors=True)
    dest.mkdir(parents=True)
    for name in ("normals.exr", "specular_albedo.exr"):
        aid = ex["maps"].get(name) or ex["maps"].get(name.rpartition(".")[0])
        if aid is None:
            return {"error": f"the exemplar has no {name} map (maps: {sorted(ex['maps'])})"}
        api.download_artifact(api.artifact(aid), dest / name)
    out = {"normals": {k: v for k, v in _errors(session, dest).items() if k != "by_tilt_deg"}}
    truth = json.loads((session / "ground_truth" / "truth.json").read_text())
    fl = (ex.get("brdf") or {}).get("lobes") or []
    tl = truth.get("brdf", {}).get("lobes") or []
    out["brdf"] = {"fitted": [{"m": lb["m"], "weight": lb["weight"]} for lb in fl], "truth": tl}
    if len(tl) == 2 and len(fl) == 2:
        got, want = (fl[0]["m"], fl[1]["m"], fl[0]["weight"]), (tl[0]["m"], tl[1]["m"], tl[0]["weight"])
        out["brdf"]["rel_error"] = {k: round(abs(g / t - 1), 4) for k, g, t in zip(("m1", "m2", "w"), got, want)}
    shutil.rmtree(dest, ignore_errors=True)
    return out


def bench_full_size_queue(work: Path, *, size: tuple[int, int] | None = None,
                          cases: tuple[tuple[str, str], ...] = (("dome12", "realistic"), ("led-sphere", "realistic")),
                          timeout_s: float = 3600) -> dict:
    """Each (rig, noise) case simulated once at ``size`` (default the paper's 3430 x 2290; the
    session cached under ``work/sessions`` where ``bench_full_size`` keeps it) and pushed
    through a fresh private stack (:func:`run_measure_queue`); the load average around each."""
    from microgeo.bench._measure_common import _SIM_CHILD, FULL_SIZE, _child

    w, h = size or FULL_SIZE
    out: dict = {"size_px": [w, h]}
    for rig, noise in cases:
        tag = f"full_{rig}_{noise}" if (w, h) == FULL_SIZE else f"{w}x{h}_{rig}_{noise}"
        s = work / "sessions" / tag
        row: dict = {}
        if not (s / "session.json").is_file():
            _log(f"simulating {rig}/{noise} {w}x{h}")
            sim = _child(_SIM_CHILD, str(s), str(w), str(h), rig, noise)
            row["simulate"] = {k: v for k, v in sim.items() if k != "stdout"}
        row["load_average_before"] = [round(x, 2) for x in os.getloadavg()]
        row.update(run_measure_queue(s, work / "queue" / tag, timeout_s=timeout_s))
        row["load_average_after"] = [round(x, 2) for x in os.getloadavg()]
        out[f"{rig}/{noise}"] = row
    return out
