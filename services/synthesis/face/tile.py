"""One work item of a planned face: its tile's finest levels, from the work folder.

``run_face_tile`` is idempotent (a finished item is skipped), so a lost worker costs one tile;
the tile's core is exactly what one solve over the whole region would give (``tiles``).
"""

from __future__ import annotations

import functools
import os
from pathlib import Path

import numpy as np

from services.synthesis import tiles as _tiles
from services.synthesis.exemplar import load_pyramid
from services.synthesis.face.plan import item_path, load_plan, meso_rows_name

__all__ = ["run_face_tile"]


@functools.lru_cache(maxsize=2)
def _cached_pyramid(path: str, mtime: float):
    return load_pyramid(path)


def _meso_source(work: Path, item: dict):
    """The whole scan where this machine has it (the planner's), else the rows of it the item
    reads (``plan.meso_rows_name``, fetched alone by a worker)."""
    whole = work / "meso.npy"
    name = meso_rows_name(item)
    if whole.exists() or name is None or not (work / name).exists():
        return whole
    return _tiles.MesoRows(work / name, int(item["scan_rows"][0]))


def run_face_tile(
    work_dir: str | os.PathLike, index: int, *, backend: str | None = None, progress=None
) -> Path:
    """Synthesize work item ``index`` of a plan; skipped when its result already exists."""
    work = Path(work_dir)
    out = item_path(work, index)
    if out.exists():
        return out
    plan = load_plan(work)
    it = plan["items"][index]
    comp = plan["components"][it["component"]]
    pyr_path = work / f"exemplar_{comp['exemplar']}.npz"
    pyr = _cached_pyramid(str(pyr_path), pyr_path.stat().st_mtime)
    coarse = _tiles.CoarseSolution.load(work / f"coarse_{comp['index']}.npz")
    weight = (
        np.load(work / f"weight_{comp['index']}.npy"),
        tuple(comp["b_box"]),
        plan["params"]["scale"],
    )
    inputs = _tiles.TileInputs(
        _meso_source(work, it),
        tuple(plan["meso_shape"]),
        pyr,
        coarse,
        tuple(plan["out_shape"]),
        backend=backend or plan["backend"],
        weight=weight,
    )
    tl = _tiles.Tile(index, it["row"], it["col"], tuple(it["box"]), tuple(it["outer"]))
    res = _tiles.synthesize_tile(inputs, tl, progress=progress)
    return _tiles.save_tile(out, res, group=str(comp["index"]))
