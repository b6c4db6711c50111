"""The full 16K face through the queue (``microgeo bench synthesis --full-face --queue``).

A private stack (``_stack.Stack``: Redis broker, SQLite, local store, API, one worker) in a
folder of its own; the five procedural exemplars of the command-line run imported with
``microgeo exemplar import``; the Lee Perry-Smith scan uploaded through ``POST /v1/scans``; one
``POST /v1/synthesis`` with the command line's parameters; then the job polled to the end of its
stitch and of the render that follows. Figures: wall time from submit, per-stage times from the
jobs' timestamps, tile count and durations, the worker process tree's peak memory (sampled from
/proc), and each region's measures from the stored report.

``run_face_cluster`` (``--workers N[,N...]``): the same input through a fresh ``_cluster.Cluster``
per N (PostgreSQL, Redis, S3, N isolated worker machines); per N the wall time from submit to
stitched and each machine's tile figures (``cluster_figures``): its first tile against the median
tile of the planner's machine, and against the same tile warm there (``tile_time_model``). Each
worker machine has its own kernel caches (``Cluster(own_caches=True)``), as a new machine has.
"""

from __future__ import annotations

import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from microgeo.bench._face import face_inputs, region_figures
from microgeo.bench._jobs import follow_up, span, stamp, wait_logged
from microgeo.bench._proctree import TreeSampler
from microgeo.client import Client


def _log(msg: str) -> None:
    print(f"[bench synthesis] {msg}", file=sys.stderr, flush=True)


class _Api(Client):
    """``microgeo.client.Client`` with a long timeout (the API shares 2 cores with the worker),
    plain ``get``/``post`` and a job's children."""

    def __init__(self, url: str, token: str):
        super().__init__(url, token, timeout=600)

    def get(self, path: str, **kw) -> dict:
        return self._json("GET", path, **kw)

    def post(self, path: str, **kw) -> dict:
        return self._json("POST", path, **kw)

    def children(self, parent: str) -> list[dict]:
        items, cursor = [], None
        while True:
            params = {"parent": parent, "limit": 200}
            if cursor:
                params["cursor"] = cursor
            page = self.get("/v1/jobs", params=params)
            items += page["items"]
            cursor = page.get("next_cursor")
            if not cursor:
                return items


def _import_exemplars(
    env: dict[str, str], exemplars: dict[str, Path]
) -> tuple[dict[str, str], float]:
    t0 = time.perf_counter()
    ids = {}
    for region, folder in exemplars.items():
        r = subprocess.run(
            [
                sys.executable,
                "-m",
                "microgeo.cli",
                "exemplar",
                "import",
                str(folder),
                "--region",
                region,
                "--subject",
                "PROCEDURAL",
            ],
            env=env,
            capture_output=True,
            text=True,
            check=False,
        )
        if r.returncode != 0:
            raise RuntimeError(f"exemplar import {region}: {r.stderr.strip()[-500:]}")
        ids[region] = r.stdout.strip().splitlines()[-1]
    return ids, time.perf_counter() - t0


def _submit(
    api: _Api, meso: Path, mask: Path, ex_ids: dict[str, str], res: dict
) -> tuple[str, float]:
    """Upload the scan and submit its synthesis (the command line's parameters); the job id and
    the submit time. Fills ``res["upload_s"]`` and ``res["scan"]``."""
    t = time.perf_counter()
    with open(meso, "rb") as fd, open(mask, "rb") as fm:
        scan = api.post(
            "/v1/scans",
            files={
                "displacement": ("meso.exr", fd, "image/x-exr"),
                "mask": ("mask.png", fm, "image/png"),
            },
            data={"name": "Lee Perry-Smith (bench)", "subject_id": "LPS"},
        )
    res["upload_s"] = time.perf_counter() - t
    res["scan"] = {
        "id": scan["id"],
        "width": scan.get("width"),
        "height": scan.get("height"),
        "pixel_size_um": scan.get("pixel_size_um"),
    }
    body = {
        "scan_id": scan["id"],
        "exemplars": ex_ids,
        "alpha": 0.5,
        "kappa": 1.0,
        "seed": 0,
        "scale": 4,
    }
    t_submit = time.time()
    job_id = api.post("/v1/synthesis", json=body)["id"]
    _log(f"queue: submitted synthesis {job_id}")
    return job_id, t_submit


class _StopOnSignal:
    """SIGTERM (and SIGINT, which a shell ignores in background jobs) raise KeyboardInterrupt
    inside the block, so that the private stack's ``__exit__`` runs however the bench ends."""

    def __enter__(self):
        self.prev = {sig: signal.getsignal(sig) for sig in (signal.SIGTERM, signal.SIGINT)}
        for sig in self.prev:
            signal.signal(sig, self._stop)

    @staticmethod
    def _stop(signum, frame):
        raise KeyboardInterrupt(f"signal {signum}")

    def __exit__(self, *exc):
        for sig, handler in self.prev.items():
            signal.signal(sig, handler)


def run_face_queue(
    out: Path,
    *,
    concurrency: int = 1,
    goal_s: float,
    goal_gib: float,
    timeout_s: float = 3600,
    quick: bool = False,
    size: int | None = None,
) -> dict:
    """The full face (or a ``size``^2 crop) through a private stack in ``out`` (its workspace is
    ``out/workspace``)."""
    t0 = time.perf_counter()
    meso, mask, exemplars, _ = face_inputs(out / "inputs", quick=quick, size=size)
    res: dict = {
        "quick": quick,
        "size": size,
        "inputs_s": time.perf_counter() - t0,
        "concurrency": concurrency,
        "broker": "redis",
    }
    home = out / "workspace"
    with _StopOnSignal():
        return _run_stack(
            out,
            home,
            res,
            meso,
            mask,
            exemplars,
            concurrency=concurrency,
            goal_s=goal_s,
            goal_gib=goal_gib,
            timeout_s=timeout_s,
        )


def _run_stack(out, home, res, meso, mask, exemplars, *, concurrency, goal_s, goal_gib, timeout_s):
    from microgeo.bench._stack import Stack

    _log(
        f"queue: private stack in {home} (Redis, SQLite, local store; 1 worker, concurrency {concurrency})"
    )
    with Stack(
        home, redis=True, workers=1, concurrency=concurrency, queues="synthesis,render"
    ) as stack:
        worker_proc = stack.procs[-1]
        api_proc = stack.procs[-2]
        sampler = TreeSampler(worker_proc.pid)
        api_sampler = TreeSampler(api_proc.pid, interval_s=2.0)
        sampler.start()
        api_sampler.start()
        try:
            api = _Api(stack.url, stack.token("staff"))
            ex_ids, res["import_s"] = _import_exemplars(stack.env, exemplars)
            _log(f"queue: imported {len(ex_ids)} exemplars in {res['import_s']:.1f} s")
            job_id, t_submit = _submit(api, meso, mask, ex_ids, res)
            job = wait_logged(api, job_id, timeout_s=timeout_s, label="synthesis", t0=t_submit, log=_log)
            t_stitched = time.time()
            res["state"] = job["state"]
            if job["state"] != "succeeded":
                res["error"] = job.get("error") or job.get("message")
            kids = api.children(job_id)
            # The stitch ends its parent from inside its own body and is itself marked finished
            # a moment later: wait for every child's end before reading their times.
            t = time.time()
            while (job["state"] == "succeeded" and any(k.get("finished_at") is None for k in kids)
                   and time.time() - t < 60):
                time.sleep(0.5)
                kids = api.children(job_id)
            tiles = [k for k in kids if k["kind"] == "synthesis_tile"]
            stitch = [k for k in kids if k["kind"] == "synthesis_stitch"]
            render = None
            if job["state"] == "succeeded":
                render = follow_up(api, "render", "job_id", job_id, timeout_s=120)
                if render is not None:
                    render = wait_logged(
                        api, render["id"], timeout_s=timeout_s, label="render", t0=t_submit, log=_log
                    )
            t_end = time.time()
        finally:
            mem = sampler.stop()
            api_mem = api_sampler.stop()
        res["memory"] = mem
        res["api_memory"] = api_mem
        res["worker_log_tail"] = (
            (home / "worker0.log").read_text(errors="replace")[-1500:]
            if res.get("state") != "succeeded"
            else None
        )
    p_created, p_started, p_finished = (
        stamp(job.get(k)) for k in ("created_at", "started_at", "finished_at")
    )
    tile_created = [stamp(k["created_at"]) for k in tiles]
    tile_start = [stamp(k["started_at"]) for k in tiles if k.get("started_at")]
    tile_end = [stamp(k["finished_at"]) for k in tiles if k.get("finished_at")]
    tile_dur = sorted(
        span(stamp(k.get("started_at")), stamp(k.get("finished_at")))
        for k in tiles
        if k.get("started_at") and k.get("finished_at")
    )
    st = stitch[0] if stitch else {}
    stages = {
        "queue_wait_s": span(p_created, p_started),
        "plan_coarse_s": span(p_started, min(tile_created) if tile_created else None),
        "tiles_s": span(
            min(tile_start) if tile_start else None, max(tile_end) if tile_end else None
        ),
        "stitch_s": span(stamp(st.get("started_at")), stamp(st.get("finished_at"))),
        "last_tile_to_stitch_start_s": span(
            max(tile_end) if tile_end else None, stamp(st.get("started_at"))
        ),
    }
    if render:
        stages["render_s"] = span(stamp(render.get("started_at")), stamp(render.get("finished_at")))
        stages["stitch_end_to_render_start_s"] = span(
            stamp(st.get("finished_at")), stamp(render.get("started_at"))
        )
    res["stages_s"] = stages
    res["tiles"] = {
        "count": len(tiles),
        "succeeded": sum(1 for k in tiles if k["state"] == "succeeded"),
        "attempts_max": max((k.get("attempts") or 0 for k in tiles), default=0),
        "duration_mean_s": sum(tile_dur) / len(tile_dur) if tile_dur else None,
        "duration_median_s": tile_dur[len(tile_dur) // 2] if tile_dur else None,
        "duration_max_s": tile_dur[-1] if tile_dur else None,
        "duration_sum_s": sum(tile_dur) if tile_dur else None,
    }
    res["wall_submit_to_stitch_done_s"] = span(t_submit, p_finished) or (t_stitched - t_submit)
    res["wall_submit_to_render_done_s"] = (
        span(t_submit, stamp(render.get("finished_at"))) if render else None
    )
    res["render_state"] = render["state"] if render else None
    res["wall_submit_to_all_done_s"] = t_end - t_submit
    report = (job.get("result") or {}).get("report") or {}
    if report:
        res["out_shape"] = report.get("out_shape")
        res["out_pixel_size_um"] = report.get("out_pixel_size_um")
        res["device"] = report.get("device")
        res["report_stages_s"] = report.get("timings_s")
        res["work_items"] = report.get("work_items")
        res["regions"] = region_figures(report)
    store = home / "store"
    res["store_bytes"] = (
        sum(p.stat().st_size for p in store.rglob("*") if p.is_file()) if store.exists() else 0
    )
    res["goals"] = {
        "time": res["state"] == "succeeded" and res["wall_submit_to_stitch_done_s"] <= goal_s,
        "memory": mem["peak_tree_rss_gib"] <= goal_gib,
    }
    return res


# --------------------------------------------------------------------------------------------
# The face through a cluster of worker machines (``--workers N[,N...]``)


def _median(values: list[float]) -> float | None:
    v = sorted(values)
    if not v:
        return None
    m = len(v) // 2
    return v[m] if len(v) % 2 else (v[m - 1] + v[m]) / 2


def _machine(job: dict, seen_workers: list[str], pid_machine: dict[int, str]) -> str | None:
    """``result["machine"]``, else the machine whose process had the job (``job.worker``,
    "host:pid", or the first such value seen while polling)."""
    m = (job.get("result") or {}).get("machine")
    if m:
        return m
    for w in [job.get("worker") or "", *seen_workers]:
        pid = w.rpartition(":")[2]
        if pid.isdigit() and int(pid) in pid_machine:
            return pid_machine[int(pid)]
    return None


def tile_time_model(rows: list[tuple[float, float]]) -> tuple[float, float] | None:
    """``(a, b)`` of ``seconds = a + b * pixels`` fitted to warm tiles' ``(pixels, seconds)``
    by non-negative least squares (a: what every tile costs, b: its solve per output pixel);
    None with fewer than two tiles of different sizes. A face's tiles differ a hundredfold in
    the pixels they solve (a region's edge clips them), so a median tile is no yardstick for a
    particular one."""
    from scipy.optimize import nnls

    if len(rows) < 2 or len({px for px, _ in rows}) < 2:
        return None
    px = np.array([r[0] for r in rows], float)
    t = np.array([r[1] for r in rows], float)
    scale = px.max()
    (a, b), _ = nnls(np.stack([np.ones_like(px), px / scale], axis=1), t)
    return float(a), float(b / scale)


def cluster_figures(
    parent: dict, tiles: list[dict], *, seen_workers: list[str], pid_machine: dict[int, str]
) -> dict:
    """Per-machine tile figures and the first-tile ratios of a synthesis job and its tiles.

    ``first_tile_ratio``: the largest first tile of a machine over the planner's median tile
    (issue 11's goal as worded). ``first_tile_ratio_same_work``: the largest first tile over what
    the same tile costs warm on the planner's machine, from ``tile_time_model`` fitted to the
    planner's tiles but its first (each tile's ``pixels`` from its job result): the overhead a
    new machine adds (fetch, imports, kernel builds), without the first tile's own size."""
    planner = _machine(parent, seen_workers, pid_machine)
    if planner is None and len(set(pid_machine.values())) == 1:
        planner = next(iter(pid_machine.values()))
    per: dict[str, list[tuple[float, float, float | None, int | None]]] = {}
    for k in tiles:
        start, end = stamp(k.get("started_at")), stamp(k.get("finished_at"))
        if start is None or end is None:
            continue
        m = _machine(k, [], pid_machine) or "unknown"
        res = k.get("result") or {}
        per.setdefault(m, []).append((start, end - start, res.get("fetch_s"), res.get("pixels")))
    machines = {}
    for m, rows in sorted(per.items()):
        rows.sort()
        fetch = [r[2] for r in rows if r[2] is not None]
        machines[m] = {
            "tiles": len(rows),
            "first_tile_s": rows[0][1],
            "first_tile_pixels": rows[0][3],
            "first_fetch_s": rows[0][2],
            "median_tile_s": _median([r[1] for r in rows]),
            "fetch_s": sum(fetch) if fetch else None,
        }
    basis = "planner"
    ref = _median([r[1] for r in per.get(planner, [])]) if planner else None
    warm = sorted(per.get(planner, []))[1:] if planner else []
    if ref is None:  # the planner's machine ran no tile: every machine's tiles but its first
        basis = "all_but_first_tiles"
        warm = [r for rows in per.values() for r in sorted(rows)[1:]]
        ref = _median([r[1] for r in warm])
    ratio = max((v["first_tile_s"] / ref for v in machines.values()), default=None) if ref else None
    model = tile_time_model([(r[3], r[1]) for r in warm if r[3]])
    same = None
    if model is not None:
        a, b = model
        for v in machines.values():
            px = v["first_tile_pixels"]
            if px:
                v["first_tile_warm_s"] = a + b * px
                v["first_tile_ratio_same_work"] = v["first_tile_s"] / v["first_tile_warm_s"]
        same = max((v["first_tile_ratio_same_work"] for v in machines.values()
                    if "first_tile_ratio_same_work" in v), default=None)
    return {
        "tiles": len(tiles),
        "planner_machine": planner,
        "planner_median_tile_s": ref,
        "planner_median_basis": basis,
        "tile_model_s": None if model is None else {"per_tile": model[0], "per_mpx": model[1] * 1e6},
        "machines": machines,
        "first_tile_ratio": ratio,
        "first_tile_ratio_same_work": same,
        "goals": {
            "first_tile_ratio": ratio is not None and ratio <= 2.0,
            "first_tile_ratio_same_work": same is not None and same <= 2.0,
        },
    }


def _cluster_run(
    base: Path, n: int, meso, mask, exemplars, *, concurrency: int, timeout_s: float
) -> dict:
    from microgeo.bench._cluster import Cluster, group_alive

    res: dict = {"workers": n}
    t0 = time.perf_counter()
    _log(
        f"cluster: {n} worker machine(s) in {base} (PostgreSQL, Redis, S3; concurrency {concurrency})"
    )
    with Cluster(base, n, concurrency=concurrency, queues="synthesis,render", own_caches=True) as cluster:
        res["isolated"] = cluster.isolated
        res["start_s"] = time.perf_counter() - t0
        _log(f"cluster: started in {res['start_s']:.1f} s (isolated: {cluster.isolated})")
        api = _Api(cluster.url, cluster.token("staff"))
        ex_ids, res["import_s"] = _import_exemplars(cluster.env("api"), exemplars)
        _log(f"cluster: imported {len(ex_ids)} exemplars in {res['import_s']:.1f} s")
        job_id, t_submit = _submit(api, meso, mask, ex_ids, res)
        seen: list[str] = []
        job = wait_logged(
            api, job_id, timeout_s=timeout_s, label=f"synthesis N={n}", t0=t_submit, log=_log, seen=seen
        )
        t_stitched = time.time()
        pid_machine = {
            pid: m for m in cluster.machines() for pid in group_alive(cluster.procs[m].pid)
        }
        kids = api.children(job_id)
        res["state"] = job["state"]
        if job["state"] != "succeeded":
            res["error"] = job.get("error") or job.get("message")
            failed = [k for k in kids if k["state"] == "failed"]
            if failed:
                res["first_failed_child"] = {
                    "kind": failed[0]["kind"],
                    "error": failed[0].get("error"),
                }
            res["worker_log_tails"] = {
                m: cluster.worker_log(i)[-1500:] for i, m in enumerate(cluster.machines(), 1)
            }
    res["submit_to_stitched_s"] = span(t_submit, stamp(job.get("finished_at"))) or (
        t_stitched - t_submit
    )
    tiles = [k for k in kids if k["kind"] == "synthesis_tile"]
    res.update(cluster_figures(job, tiles, seen_workers=seen, pid_machine=pid_machine))
    _log(
        f"cluster N={n}: {res['state']} in {res['submit_to_stitched_s']:.1f} s, {res['tiles']} tiles, "
        f"planner {res['planner_machine']}, first-tile ratio {res['first_tile_ratio']} "
        f"(same work: {res['first_tile_ratio_same_work']})"
    )
    return res


def run_face_cluster(
    out: Path,
    *,
    workers: list[int],
    concurrency: int = 1,
    size: int | None = None,
    quick: bool = False,
    timeout_s: float = 3600,
) -> dict:
    """The face (or a ``size``^2 crop) once per N in ``workers``, each on a fresh ``Cluster`` of N
    worker machines in ``out/cluster-<N>``; the inputs are made once."""
    t0 = time.perf_counter()
    meso, mask, exemplars, _ = face_inputs(out / "inputs", quick=quick, size=size)
    res: dict = {
        "quick": quick,
        "size": size,
        "concurrency": concurrency,
        "inputs_s": time.perf_counter() - t0,
    }
    runs = res["runs"] = {}
    with _StopOnSignal():
        for n in workers:
            try:
                runs[str(n)] = _cluster_run(
                    out / f"cluster-{n}",
                    n,
                    meso,
                    mask,
                    exemplars,
                    concurrency=concurrency,
                    timeout_s=timeout_s,
                )
            except Exception as exc:  # noqa: BLE001 - the other N still run
                _log(f"cluster N={n}: {type(exc).__name__}: {exc}")
                runs[str(n)] = {
                    "workers": n,
                    "state": "error",
                    "error": f"{type(exc).__name__}: {exc}",
                }
    walls = {
        n: r.get("submit_to_stitched_s") for n, r in runs.items() if r.get("state") == "succeeded"
    }
    res["wall_ratio_3_vs_1"] = (
        walls["3"] / walls["1"] if walls.get("1") and walls.get("3") else None
    )
    res["goals"] = {
        key: all(r.get("goals", {}).get(key, False) for r in runs.values())
        for key in ("first_tile_ratio", "first_tile_ratio_same_work")
    }
    return res
