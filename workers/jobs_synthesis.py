"""Synthesis job bodies (issues 4 and 11): plan + global stage, tiles, stitch, on any machines.

The parent ``synthesis`` job fetches the scan and the exemplars, solves the coarse levels once
for the whole face (``services.synthesis.jobs.prepare``), stores the plan folder's files as
``plan/...`` artifacts of the parent, and fans out one ``synthesis_tile`` job per work item
(``workers.runtime.FanOut``). A tile fetches only the plan files its item reads into this
machine's cache (``runtime.cache_dir``; nothing when the planner ran here), synthesizes, stores
its result, and marks itself done under the parent's lock; the last one queues the
``synthesis_stitch``, which fetches the plan, the tiles and the exemplar maps on whichever
machine it lands, writes the outputs, finishes the parent and deletes the intermediates (plan
and tiles) from the store unless ``MICROGEO_KEEP_INTERMEDIATES`` is set. Job params carry ids
only: ``root_job_id`` and ``tile_index``.
"""

from __future__ import annotations

import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any

from services.db.models import Artifact, Job, JobState
from services.db.session import session_scope
from services.errors import InvalidInput, NotFound
from services.progress import scaled
from workers.artifacts import (
    delete_artifacts,
    delete_objects,
    fetch,
    fetch_npy_rows,
    store_file,
    store_folder,
)
from workers.inputs import exemplar_folder, scan_files
from workers.runtime import (
    FanOut,
    JobContext,
    cache_dir,
    child_done,
    complete_parent,
    spawn_children,
)

TILES = FanOut(child_kind="synthesis_tile", key="tile_index", then_kind="synthesis_stitch")
PLAN_PREFIX = "plan/"
_PLAN_PROGRESS = 0.3  # the parent's progress when its tiles are queued; tiles take it to 0.95


def _root_params(ctx: JobContext, root: str) -> dict[str, Any]:
    with session_scope(ctx.db_url) as db:
        job = db.get(Job, root)
        if job is None:
            raise NotFound(f"synthesis job {root} no longer exists")
        return dict(job.params or {})


def _inputs(ctx: JobContext, root: str, params: dict[str, Any], *, only: tuple[str, ...] | None = None) -> dict[str, Any]:
    """The scan and exemplar folders in this machine's cache for ``root`` (fetched once).

    ``only``: the exemplar files to fetch (all of them by default).
    """
    base = cache_dir(ctx.settings, root)
    scan = scan_files(ctx, params["scan_id"], base / "scan",
                       only=None if only is None else ("displacement", "mask", "specular_albedo"))
    exemplars = {region: exemplar_folder(ctx, ex_id, base / "exemplars" / ex_id, only=only)
                 for region, ex_id in params["exemplars"].items()}
    return {"scan": scan, "exemplars": exemplars, "base": base}


def _plan_keys(ctx: JobContext, root: str) -> dict[str, str]:
    """The stored plan's files of ``root``: {file name in the plan folder: object key}."""
    with session_scope(ctx.db_url) as db:
        arts = db.query(Artifact).filter(Artifact.job_id == root, Artifact.kind == "plan").all()
        return {a.name[len(PLAN_PREFIX):]: a.key for a in arts}


def _fetch_plan(ctx: JobContext, root: str, files, parts=lambda plan: {}) -> tuple[Path, float]:
    """Bring the plan files ``files(plan)`` names into this machine's cache; (folder, seconds).

    ``plan.json`` comes first (it says which other files a step reads); files already here are
    not fetched again. A machine that planned the face has them all. ``parts(plan)``: the files
    among them that are rows of a stored ``.npy`` (``{name: (stored name, row0, row1)}``,
    ``services.synthesis.jobs.item_rows``), fetched by ranged reads; not fetched where the
    whole stored file is here.
    """
    from services.synthesis import jobs as sj

    plan_dir = cache_dir(ctx.settings, root) / "plan"
    t0 = time.perf_counter()
    keys: dict[str, str] | None = None
    if not (plan_dir / "plan.json").exists():
        keys = _plan_keys(ctx, root)
        if "plan.json" not in keys:
            raise InvalidInput(f"synthesis {root} has no stored plan; retry the synthesis job to plan it again")
        fetch(ctx.store, keys["plan.json"], plan_dir / "plan.json")
    plan = sj.load_plan(plan_dir)
    part = parts(plan)
    whole = _whole_instead(plan_dir, plan, part)  # {rows file: the stored file to fetch instead}
    part = {n: v for n, v in part.items() if n not in whole}
    wanted = dict.fromkeys(whole.get(n, n) for n in files(plan))
    missing = [n for n in wanted if not (plan_dir / n).exists()
               and not (n in part and (plan_dir / part[n][0]).exists())]
    if missing:
        keys = keys or _plan_keys(ctx, root)
        absent = [n for n in missing if (part[n][0] if n in part else n) not in keys]
        if absent:
            raise InvalidInput(f"synthesis {root}: the stored plan has no {absent[0]}")
        store = ctx.store

        def get(name: str) -> Path:
            if name in part:
                stored, r0, r1 = part[name]
                return fetch_npy_rows(store, keys[stored], plan_dir / name, r0, r1)
            return fetch(store, keys[name], plan_dir / name)

        # In parallel: a tile's first fetch is a few objects of very different sizes (the scan's
        # rows, an exemplar pyramid, a coarse solution), and object stores serve requests
        # concurrently.
        with ThreadPoolExecutor(max_workers=min(8, len(missing))) as pool:
            list(pool.map(get, missing))
    return plan_dir, (time.perf_counter() - t0) if (missing or keys) else 0.0


def _whole_instead(plan_dir: Path, plan: dict[str, Any], part: dict) -> dict[str, str]:
    """The rows files of ``part`` not worth fetching alone, each with the stored file to fetch
    instead: where the rows files this machine already holds of the scan and these rows would
    add up to more than the whole ``meso.npy``. A machine that runs many of a face's tiles then
    fetches the whole file once (at most twice its bytes in all); one that runs a few, less."""
    if not part:
        return {}
    h = max(int(plan["meso_shape"][0]), 1)
    whole = h * int(plan["meso_shape"][1]) * 4  # float32
    from services.synthesis.face.plan import MESO_ROWS_GLOB

    held = sum(p.stat().st_size for p in plan_dir.glob(MESO_ROWS_GLOB))
    return {name: stored for name, (stored, r0, r1) in part.items()
            if held + whole * (r1 - r0) / h > whole and not (plan_dir / name).exists()}


def synthesis(ctx: JobContext) -> dict[str, Any]:
    """Plan the face (or, on a retry, reuse the stored plan) and fan out its tiles."""
    from services.synthesis import jobs as sj

    root = ctx.job_id
    keys = _plan_keys(ctx, root)
    if "plan.json" in keys:  # a retry: the plan is stored; redo only what is missing
        plan_dir, _ = _fetch_plan(ctx, root, lambda plan: [])
        plan = sj.load_plan(plan_dir)
        ctx.log("plan found in the store: not planned again")
        summary = sj.summary(plan)
        n_items = len(plan["items"])
    else:
        inp = _inputs(ctx, root, ctx.params)
        # prepare reads the SynthesisParams fields (SynthesisParams.from_mapping) and ``tile``
        prepared = sj.prepare(inp["scan"], inp["exemplars"], inp["base"] / "plan", params=ctx.params,
                              progress=scaled(ctx.progress, 0.0, _PLAN_PROGRESS))
        plan_dir = inp["base"] / "plan"
        with session_scope(ctx.db_url) as db:
            for path in sorted(p for p in plan_dir.iterdir() if p.is_file()):
                store_file(db, ctx.store, path, name=PLAN_PREFIX + path.name, kind="plan", job_id=root)
        summary = prepared["summary"]
        n_items = len(prepared["tiles"])
    counts = spawn_children(ctx, TILES, n_items, {"root_job_id": root})
    ctx.log(f"tiles: {counts['created']} created, {counts['requeued']} re-queued, {counts['kept']} kept")
    ctx.progress(_PLAN_PROGRESS, f"{n_items} tiles queued", force=True)
    return {"tiles": n_items, "plan": summary, "machine": ctx.settings.machine}


def synthesis_tile(ctx: JobContext) -> dict[str, Any]:
    from services.synthesis import jobs as sj

    root = ctx.params["root_job_id"]
    idx = int(ctx.params["tile_index"])
    plan_dir, fetch_s = _fetch_plan(ctx, root, lambda plan: sj.item_files(plan, idx),
                                    lambda plan: sj.item_rows(plan, idx))
    out = sj.run_tile(plan_dir, idx, progress=ctx.progress)
    with session_scope(ctx.db_url) as db:
        art = store_file(db, ctx.store, Path(out), name=f"tiles/{idx:04d}.npz", kind="tile", job_id=ctx.job_id)
        art_id = art.id
    child_done(ctx, TILES, {"root_job_id": root}, progress=(_PLAN_PROGRESS, 0.95))
    return {"tile_index": idx, "artifact_id": art_id, "machine": ctx.settings.machine,
            "fetch_s": round(fetch_s, 3), "pixels": sj.item_pixels(sj.load_plan(plan_dir), idx)}


def synthesis_stitch(ctx: JobContext) -> dict[str, Any]:
    from services.synthesis import jobs as sj

    root = ctx.params["root_job_id"]
    t0 = time.perf_counter()
    plan_dir, _ = _fetch_plan(ctx, root, sj.stitch_files)
    plan = sj.load_plan(plan_dir)
    with session_scope(ctx.db_url) as db:
        tiles = db.query(Job).filter(Job.parent_id == root, Job.kind == TILES.child_kind).all()
        keys = {}
        for t in tiles:
            art = db.query(Artifact).filter(Artifact.job_id == t.id, Artifact.kind == "tile").first()
            if art is None:
                raise InvalidInput(f"tile job {t.id} has no output")
            keys[int(t.params["tile_index"])] = art.key
    missing = sorted(set(range(len(plan["items"]))) - set(keys))
    if missing:
        raise InvalidInput(f"{len(missing)} tiles have no output (first: {missing[:5]})")
    tile_files = {i: fetch(ctx.store, k, ctx.workdir / "tiles" / f"{i:04d}.npz") for i, k in sorted(keys.items())}
    # The region reports read the exemplars' displacement maps, beside the plan folder.
    root_params = _root_params(ctx, root)
    _inputs(ctx, root, root_params, only=("displacement.exr",))
    fetch_s = time.perf_counter() - t0
    out = ctx.workdir / "out"
    report = sj.stitch(plan_dir, tile_files, out, progress=scaled(ctx.progress, 0.0, 0.9))
    if set(root_params.get("deliverables") or []) - {"exr"}:
        from services.deliverables import write_deliverables

        made = write_deliverables(out, root_params["deliverables"],
                                  albedo_colorspace=root_params.get("albedo_colorspace")
                                  or "lin_rec709_scene", udim_size=root_params.get("udim_size"))
        ctx.log(f"deliverables: {', '.join(p.name for p in made)}")
    with session_scope(ctx.db_url) as db:
        stored = store_folder(db, ctx.store, out, job_id=root)
    complete_parent(root, ctx.settings, state=JobState.succeeded, message="stitched",
                    result={"artifacts": stored, "report": report})
    removed = 0
    if not ctx.settings.keep_intermediates:
        ids = [t.id for t in tiles]
        with session_scope(ctx.db_url) as db:
            arts = db.query(Artifact).filter(
                ((Artifact.job_id == root) & (Artifact.kind == "plan"))
                | (Artifact.job_id.in_(ids) & (Artifact.kind == "tile"))).all()
            removed = len(arts)
            orphans = delete_artifacts(db, arts)
        delete_objects(ctx.store, orphans)
    ctx.then("render", {"job_id": root})
    return {"artifacts": stored, "machine": ctx.settings.machine, "fetch_s": round(fetch_s, 3),
            "intermediates_deleted": removed}
