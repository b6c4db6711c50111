"""The face synthesis cut into units of work for a job queue (issue 4, item 4).

``prepare`` validates the inputs and plans the face in a work folder (coarse levels solved once
per region); ``run_tile`` synthesizes one work item; ``stitch`` streams the items into the
output maps. Each call is idempotent: re-running ``prepare`` with the same inputs gives the
same plan (random numbers are hashed from global pixel coordinates), ``run_tile`` skips an item
whose result exists, and ``stitch`` writes into a temporary folder renamed at the end. No queue
code here: ``workers/jobs_synthesis.py`` turns these into Celery tasks.

A plan folder can move to another machine: the input files it names (the scan, the exemplars)
are recorded relative to the plan folder when they sit beside it (under its parent folder), and
``item_files`` / ``stitch_files`` say which of its files each step reads, so a machine fetches
only those.
"""

from __future__ import annotations

import os
import shutil
from pathlib import Path
from typing import Any

from services.synthesis.face import (
    finish_face,
    item_path,
    load_plan,
    plan_face,
    run_face_tile,
    validate_inputs,
    write_plan,
)
from services.synthesis.face.plan import meso_rows_name
from services.synthesis.params import SynthesisParams

__all__ = [
    "exemplar_displacements",
    "item_files",
    "item_pixels",
    "item_rows",
    "load_plan",
    "prepare",
    "run_tile",
    "stitch",
    "stitch_files",
    "summary",
]


def prepare(
    scan: dict[str, Path],
    exemplars: dict[str, Path],
    work_dir: str | os.PathLike,
    *,
    params: dict[str, Any] | None = None,
    progress=None,
) -> dict[str, Any]:
    """Validate and plan a face synthesis; returns ``{"tiles": [...], "summary": {...}}``.

    ``scan`` holds local paths ``displacement`` (EXR), ``mask`` (PNG) and optionally
    ``specular_albedo``; ``exemplars`` maps a region to an exemplar folder. Bad input raises
    ``InvalidInput`` before any work. ``params`` holds ``SynthesisParams`` fields
    (``SynthesisParams.from_mapping``: other keys and None values are ignored) and ``tile``.
    """
    params = dict(params or {})
    prm = SynthesisParams.from_mapping(params)
    inputs = validate_inputs(
        scan["displacement"],
        scan["mask"],
        {r: Path(p) for r, p in exemplars.items()},
        params=prm,
        specular_albedo=scan.get("specular_albedo"),
        texel_aspect=params.get("texel_aspect"),
    )
    work = Path(work_dir)
    if (work / "plan.json").exists():
        plan = load_plan(work)
    else:
        tmp = work.with_name(work.name + ".part")
        shutil.rmtree(tmp, ignore_errors=True)
        plan_face(inputs, tmp, tile=int(params.get("tile", 1024)), progress=progress)
        _relative_inputs(tmp, work)
        shutil.rmtree(work, ignore_errors=True)
        os.replace(tmp, work)  # a plan is complete or absent
        plan = load_plan(work)
    return {"tiles": plan["items"], "summary": summary(plan)}


def summary(plan: dict[str, Any]) -> dict[str, Any]:
    """A plan's size in a few numbers (for the job's result)."""
    return {
        "out_shape": plan.get("out_shape"),
        "out_pitch_um": plan.get("out_pitch_um"),
        "components": len(plan.get("components", [])),
        "items": len(plan["items"]),
    }


def _relative_inputs(tmp: Path, work: Path) -> None:
    """Record the input paths under ``work``'s parent relative to ``work`` (the plan moves with them)."""
    plan = load_plan(tmp)
    base = work.parent.resolve()

    def rel(p):
        if not p:
            return p
        q = Path(p).resolve()
        return os.path.relpath(q, work.resolve()) if base in q.parents else str(p)

    for ex in plan["exemplars"].values():
        for k in ("path", "displacement", "specular_albedo"):
            ex[k] = rel(ex.get(k))
    plan["meso_source"] = rel(plan.get("meso_source"))
    write_plan(tmp, plan)


def item_files(plan: dict[str, Any], index: int) -> list[str]:
    """The plan folder's files that ``run_tile(index)`` reads: of the scan, the rows file of
    its ``scan_rows`` (``item_rows``) where the plan has them, else ``meso.npy``."""
    item = plan["items"][index]
    comp = plan["components"][item["component"]]
    return [
        "plan.json",
        meso_rows_name(item) or "meso.npy",
        f"exemplar_{comp['exemplar']}.npz",
        f"coarse_{comp['index']}.npz",
        f"weight_{comp['index']}.npy",
    ]


def item_rows(plan: dict[str, Any], index: int) -> dict[str, tuple[str, int, int]]:
    """The files of ``item_files`` that are a part of a stored one: ``{name: (stored file,
    first row, end row)}`` (the scan's rows the item reads, ``tiles.tile_scan_box``)."""
    item = plan["items"][index]
    name = meso_rows_name(item)
    if name is None:
        return {}
    r0, r1 = item["scan_rows"]
    return {name: ("meso.npy", int(r0), int(r1))}


def item_pixels(plan: dict[str, Any], index: int) -> int:
    """Output pixels item ``index`` solves (its outer box): what its time scales with."""
    y0, y1, x0, x1 = plan["items"][index]["outer"]
    return int((y1 - y0) * (x1 - x0))


def stitch_files(plan: dict[str, Any]) -> list[str]:
    """The plan folder's files that ``stitch`` reads (besides the items and the exemplar maps)."""
    names = ["plan.json", "meso.npy", *(f"weight_{c['index']}.npy" for c in plan["components"])]
    if plan.get("has_scan_specular"):
        names.append("scan_specular.npy")
    return names


def exemplar_displacements(plan: dict[str, Any]) -> dict[str, str]:
    """Region -> the exemplar displacement path the stitch's region reports read (relative to
    the plan folder when the plan was prepared beside its inputs)."""
    return {name: ex["displacement"] for name, ex in plan["exemplars"].items()}


def run_tile(work_dir: str | os.PathLike, index: int, *, progress=None) -> Path:
    """Synthesize work item ``index``; returns its result file (an ``.npz``)."""
    return run_face_tile(work_dir, index, progress=progress)


def stitch(
    work_dir: str | os.PathLike,
    tile_files: dict[int, Path],
    out_dir: str | os.PathLike,
    *,
    progress=None,
) -> dict[str, Any]:
    """Stitch the items (results fetched from wherever they were made) into ``out_dir``."""
    work = Path(work_dir)
    for index, path in tile_files.items():
        dest = item_path(work, index)
        if not dest.exists():
            dest.parent.mkdir(parents=True, exist_ok=True)
            shutil.copyfile(path, dest)
    return finish_face(work, out_dir, progress=progress)
