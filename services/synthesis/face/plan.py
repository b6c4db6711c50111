"""The plan of a face synthesis and its work folder (SPEC section 6).

``plan_face`` splits the region mask into connected components (``_components``: a box and
a feathered weight each, from a distance transform of the mask; specks smaller than
``MIN_COMPONENT_PX`` join the nearest larger component of their label, and a label of more
than ``MAX_COMPONENTS`` larger ones is planned as one, so a speckled or hostile mask costs
what its label's box costs, not a coarse solve per speck), prepares each exemplar once
(``exemplar.prepare_exemplar``), solves every component's coarse levels
(``tiles.solve_coarse``) and lists the work items (component x output tile; a tile where the
component's weight is 0 with the band filter's reach around it is left out). Everything goes
into the work folder: ``plan.json`` (``load_plan`` / ``write_plan``), ``meso.npy``,
``weight_<i>.npy``, ``exemplar_<region>.npz``, ``coarse_<i>.npz`` and, once made, the items'
results (``item_path``).
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import time
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from services.files import atomic_write_json, sha256_file
from services.regions import LABEL_REGIONS
from services.synthesis import tiles as _tiles
from services.synthesis.analogies import resolve_backend
from services.synthesis.bandmatch import exemplar_subband_std
from services.synthesis.cutoff import CutoffChoice, choose_cutoff
from services.synthesis.exemplar import prepare_exemplar, save_pyramid
from services.synthesis.face.inputs import FaceInputs
from services.synthesis.params import BAND_MARGIN_PX
from services.synthesis.texels import texel_exemplar

__all__ = ["MAX_COMPONENTS", "MESO_ROWS_GLOB", "MIN_COMPONENT_PX", "item_path", "load_plan", "meso_rows_name",
           "plan_face", "write_json", "write_plan"]

#: Connected parts of a label smaller than this many scan pixels are planned with the nearest
#: larger part of the label (centroid distance), or together when the label has no larger one.
MIN_COMPONENT_PX = 64
#: A label with more larger parts than this is planned as one component (its whole box).
MAX_COMPONENTS = 16


def _component_groups(stats: np.ndarray, centroids: np.ndarray) -> list[np.ndarray]:
    """Which connected parts (1-based ids of ``cv2.connectedComponentsWithStats``) are planned
    together: each part alone when it has ``MIN_COMPONENT_PX`` pixels or more, the smaller ones
    with the nearest such part; all in one when there are none or more than ``MAX_COMPONENTS``.
    Groups come in the order of their larger part (a mask without specks plans as before)."""
    area = stats[1:, 4]
    n = len(area)
    major = np.flatnonzero(area >= MIN_COMPONENT_PX)
    if n == 0:
        return []
    if len(major) == 0 or len(major) > MAX_COMPONENTS:
        return [np.arange(1, n + 1)]
    owner = np.arange(n)
    minor = np.flatnonzero(area < MIN_COMPONENT_PX)
    if len(minor):
        from scipy.spatial import cKDTree

        _, near = cKDTree(centroids[1:][major]).query(centroids[1:][minor])
        owner[minor] = major[np.asarray(near)]
    return [np.flatnonzero(owner == k) + 1 for k in major]


def _components(mask: np.ndarray, labels: dict[int, str], feather_px: float) -> list[dict]:
    comps = []
    margin = math.ceil(feather_px / 2) + 3
    h, w = mask.shape
    for lab in sorted(labels):
        sel = (mask == lab).astype(np.uint8)
        n, cc, stats, cents = cv2.connectedComponentsWithStats(sel, connectivity=8)
        for ids in _component_groups(stats, cents):
            x = int(stats[ids, 0].min())
            y = int(stats[ids, 1].min())
            x1 = int((stats[ids, 0] + stats[ids, 2]).max())
            y1 = int((stats[ids, 1] + stats[ids, 3]).max())
            area = int(stats[ids, 4].sum())
            box = (
                max(0, y - margin),
                min(h, y1 + margin),
                max(0, x - margin),
                min(w, x1 + margin),
            )
            member = np.zeros(n, bool)
            member[ids] = True
            inside = member[cc[box[0] : box[1], box[2] : box[3]]]
            d_in = cv2.distanceTransform(inside.astype(np.uint8), cv2.DIST_L2, 5)
            d_out = cv2.distanceTransform((~inside).astype(np.uint8), cv2.DIST_L2, 5)
            sd = np.where(inside, d_in - 0.5, -(d_out - 0.5))
            wgt = np.clip(0.5 + sd / max(feather_px, 1e-6), 0.0, 1.0).astype(np.float32)
            comps.append(
                {
                    "label": lab,
                    "region": LABEL_REGIONS[lab],
                    "exemplar": labels[lab],
                    "b_box": box,
                    "area_px": area,
                    "weight": wgt,
                }
            )
    return comps


def _touches(weight: np.ndarray, b_box, outer, scale: float) -> bool:
    """Whether a component's weight (scan pitch, over ``b_box``) is non-zero anywhere near a
    tile's ``outer`` box (output pixels): within the reach of the band filter
    (``BAND_MARGIN_PX``) and of the weight's bilinear upsampling. A tile where it is not adds
    nothing to the output and is not planned."""
    reach = math.ceil(BAND_MARGIN_PX / scale) + 2
    y0 = max(0, math.floor(outer[0] / scale) - reach - b_box[0])
    y1 = min(weight.shape[0], math.ceil(outer[1] / scale) + reach - b_box[0])
    x0 = max(0, math.floor(outer[2] / scale) - reach - b_box[2])
    x1 = min(weight.shape[1], math.ceil(outer[3] / scale) + reach - b_box[2])
    return y1 > y0 and x1 > x0 and bool(weight[y0:y1, x0:x1].max() > 0)


def plan_face(
    inputs: FaceInputs,
    work_dir: str | os.PathLike,
    *,
    tile: int = 1024,
    overlap: int = 16,
    feather_um: float | None = None,
    tile_levels: int = 1,
    backend: str = "auto",
    progress=None,
) -> dict[str, Any]:
    """Prepare a face synthesis in ``work_dir``: exemplars, coarse levels, the work items.

    Returns the plan (also ``work_dir/plan.json``); ``plan["items"]`` lists the work items for
    ``run_face_tile``.
    """
    _tiles.check_tiling(tile, overlap)  # before the coarse solve, not at the stitch
    work = Path(work_dir)
    work.mkdir(parents=True, exist_ok=True)
    prm = inputs.params
    scale = prm.scale
    pb = inputs.meso_pitch_um
    if prm.cutoff_um is None:  # chosen from the scan over its regions (issue 14)
        choice = choose_cutoff(
            inputs.meso,
            pb,
            mask=np.isin(inputs.mask, list(inputs.labels)) * inputs.mask,
            floor_um=prm.cutoff_floor_um,
        )
        prm = dataclasses.replace(prm, cutoff_um=choice.cutoff_um)
    else:
        choice = CutoffChoice(prm.cutoff_um, "override")
    feather_px = (feather_um if feather_um is not None else 4.0 * pb) / pb
    t0 = time.perf_counter()
    np.save(work / "meso.npy", inputs.meso)
    comps = _components(inputs.mask, inputs.labels, feather_px)
    weights: dict[int, np.ndarray] = {}
    out_shape = inputs.out_shape
    for i, c in enumerate(comps):
        y0, y1, x0, x1 = c["b_box"]
        c["index"] = i
        c["out_box"] = (
            int(y0 * scale),
            min(out_shape[0], math.ceil(y1 * scale)),
            int(x0 * scale),
            min(out_shape[1], math.ceil(x1 * scale)),
        )
        weights[i] = c.pop("weight")
        np.save(work / f"weight_{i}.npy", weights[i])
    if inputs.specular_albedo is not None:
        np.save(work / "scan_specular.npy", inputs.specular_albedo.astype(np.float32))
    timings = {"plan_inputs_s": time.perf_counter() - t0}
    backend = resolve_backend(backend)
    exemplars = {}
    items = []
    t_prep = t_coarse = 0.0
    names = sorted({c["exemplar"] for c in comps})
    for ei, name in enumerate(names):
        src = inputs.exemplars[name]
        t = time.perf_counter()
        disp, alb = src.load()
        aspect = inputs.texel_aspect.get(name, 1.0)
        disp, alb = texel_exemplar(disp, alb, aspect)  # the skin as it lies on these texels
        pyr = prepare_exemplar(
            disp, src.pitch_um, b_pitch_um=pb, params=prm, specular_albedo=alb, cutoff_choice=choice
        )
        save_pyramid(pyr, work / f"exemplar_{name}.npz")
        exemplars[name] = {
            "path": str(src.path),
            "displacement": str(src.displacement),
            "specular_albedo": str(src.specular_albedo) if src.specular_albedo else None,
            "pitch_um": src.pitch_um,
            "shape": list(src.shape),
            "texel_aspect": aspect,
            "texel_shape": list(disp.shape[:2]),
            "sha256": sha256_file(src.displacement),
            "hp_std_um": pyr.hp_std,
            "subband_std_um": [float(v) for v in exemplar_subband_std(pyr)],
            "mean_albedo": None if alb is None else float(np.mean(alb)),
            "pca_explained": [lev.basis_p.explained for lev in pyr.levels],
        }
        t_prep += time.perf_counter() - t
        for c in comps:
            if c["exemplar"] != name:
                continue
            t = time.perf_counter()
            co = _tiles.solve_coarse(
                inputs.meso,
                inputs.meso.shape,
                pyr,
                c["out_box"],
                out_shape,
                tile_levels=tile_levels,
                overlap=overlap,
                backend=backend,
                region_mask=inputs.mask == c["label"],
            )
            c["guide_gain"] = co.gain
            c["guide_filter"] = list(co.guide.coef) if co.guide is not None else None
            c["guide_signal_gain"] = co.guide.signal_gain if co.guide is not None else None
            co.save(work / f"coarse_{c['index']}.npz")
            t_coarse += time.perf_counter() - t
            for tl in _tiles.plan_tiles(out_shape, tile, overlap, within=c["out_box"]):
                if not _touches(weights[c["index"]], c["b_box"], tl.outer, scale):
                    continue
                sb = _tiles.tile_scan_box(pyr, co.level, tl, inputs.meso.shape, out_shape)
                items.append(
                    {
                        "index": len(items),
                        "component": c["index"],
                        "box": list(tl.box),
                        "outer": list(tl.outer),
                        "row": tl.row,
                        "col": tl.col,
                        "scan_rows": [int(sb[0]), int(sb[1])],  # what its tile reads of meso.npy
                    }
                )
            if progress is not None:
                progress((ei + 1) / len(names), f"prepared {name}")
        del pyr
    timings.update(prepare_exemplars_s=t_prep, coarse_levels_s=t_coarse)
    plan = {
        "schema": "microgeo.synthesis-plan/1",
        "out_shape": list(out_shape),
        "out_pitch_um": inputs.out_pitch_um,
        "meso_shape": list(inputs.meso.shape),
        "meso_pitch_um": pb,
        "meso_source": inputs.meso_source,
        "meso_sha256": sha256_file(inputs.meso_source) if inputs.meso_source else None,
        "params": dataclasses.asdict(prm),
        "cutoff_um": prm.cutoff_for(pb),
        "cutoff": choice.as_dict(),
        "tile": tile,
        "overlap": overlap,
        "tile_levels": tile_levels,
        "feather_px_scan": feather_px,
        "backend": backend,
        "components": [
            {k: (list(v) if isinstance(v, tuple) else v) for k, v in c.items()} for c in comps
        ],
        "exemplars": exemplars,
        "items": items,
        "timings": timings,
        "has_scan_specular": inputs.specular_albedo is not None,
        "extra": inputs.extra,
    }
    write_json(work / "plan.json", plan)
    return plan


def write_json(path: Path, obj) -> None:
    """Write ``obj`` as JSON atomically (NumPy scalars and arrays, paths as plain values)."""
    atomic_write_json(path, obj, default=_json_default)


def _json_default(o):
    if isinstance(o, (np.floating, np.integer)):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, Path):
        return str(o)
    raise TypeError(f"not JSON serializable: {type(o).__name__}")


def load_plan(work_dir) -> dict[str, Any]:
    return json.loads((Path(work_dir) / "plan.json").read_text())


def write_plan(work_dir, plan: dict[str, Any]) -> None:
    """Replace ``work_dir/plan.json`` atomically."""
    write_json(Path(work_dir) / "plan.json", plan)


#: The rows files ``meso_rows_name`` names, as a glob (what a machine holds of the scan).
MESO_ROWS_GLOB = "meso.rows-*.npy"


def meso_rows_name(item: dict) -> str | None:
    """The work folder's file of the scan rows item ``item`` reads (``scan_rows``), where a
    machine keeps only those of ``meso.npy`` (``tiles.MesoRows``); None for a plan without
    them (made before session 14)."""
    rows = item.get("scan_rows")
    return None if rows is None else f"meso.rows-{int(rows[0])}-{int(rows[1])}.npy"


def item_path(work_dir, index: int) -> Path:
    """Where work item ``index``'s result goes in the work folder."""
    return Path(work_dir) / "tiles" / f"item_{index:05d}.npz"
