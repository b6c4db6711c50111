"""The face workflow: regions, one exemplar each, merged 16K maps and the report (SPEC 6, 8).

``synthesize_face`` runs the three steps a queue runs on many machines:

1. ``plan_face``: checks the inputs (``validate_inputs``), splits the region mask into connected
   components, prepares each exemplar once (``analogies.prepare_exemplar``), solves every
   component's coarse levels (``tiles.solve_coarse``) and lists the work items (component x
   output tile). Everything goes into a work folder.
2. ``run_face_tile``: one work item, from the work folder; idempotent (a finished item is
   skipped), so a lost worker costs one tile.
3. ``finish_face``: streams the tiles into the output maps one output tile at a time: the
   scan's low band plus each region's synthesized band, feathered by weights from a distance
   transform of the mask; outside the regions the scan upsampled (bicubic); the specular albedo
   borrowed from the exemplars through the source map; normals from the displacement;
   previews; ``report.json``. Outputs are written in a temporary folder renamed at the end.

Region labels (SPEC section 3): 1 forehead, 2 temples, 3 nose, 4 cheeks, 5 chin, 6 upper
eyelids (from the forehead exemplar unless one is given).
"""

from __future__ import annotations

import dataclasses
import functools
import json
import logging
import math
import os
import shutil
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from services.errors import ImageFileError, InvalidInput
from services.files import atomic_write_json, sha256_file
from services.regions import EXEMPLAR_FALLBACK, LABEL_REGIONS, region_name
from services.synthesis import tiles as _tiles
from services.synthesis.analogies import (
    BAND_SIGMAS_PX,
    SynthesisParams,
    apply_subband_gains,
    exemplar_subband_std,
    load_pyramid,
    prepare_exemplar,
    resolve_backend,
    save_pyramid,
    subband_gains,
)
from services.synthesis.pyramid import gaussian_lowpass, resample, sigma_for_cutoff

log = logging.getLogger(__name__)

__all__ = [
    "ExemplarSource",
    "FaceInputs",
    "finish_face",
    "plan_face",
    "region_name",
    "resolve_exemplar",
    "run_face_tile",
    "synthesize_face",
    "validate_inputs",
]

# Plausible pitches: a facial scan's texture (um/px) and a measured skin patch.
SCAN_PITCH_RANGE_UM = (5.0, 2000.0)
EXEMPLAR_PITCH_RANGE_UM = (0.5, 100.0)


@dataclass
class ExemplarSource:
    """An exemplar on disk: a folder (``displacement.exr`` + optional ``specular_albedo.exr``)
    or a displacement EXR."""

    path: Path
    displacement: Path
    specular_albedo: Path | None
    pitch_um: float
    shape: tuple[int, int]

    def load(self) -> tuple[np.ndarray, np.ndarray | None]:
        from services.imageio import read_image, read_map

        disp = read_map(self.displacement, "displacement").pixels
        alb = None
        if self.specular_albedo is not None:
            img = read_image(self.specular_albedo, kind="specular_albedo", channels=(1, 3))
            alb = img.pixels
            if alb.shape[:2] != disp.shape:
                raise ImageFileError(
                    self.specular_albedo,
                    f"is {alb.shape[1]}x{alb.shape[0]}, the displacement {disp.shape[1]}x{disp.shape[0]}",
                )
        return disp, alb


def resolve_exemplar(path: str | os.PathLike) -> ExemplarSource:
    """Find an exemplar's maps and read its header (size, pitch); raises ``InvalidInput``."""
    from services.exr_tiles import image_info

    p = Path(path)
    if p.is_dir():
        disp = p / "displacement.exr"
        if not disp.exists():
            raise InvalidInput(f"exemplar folder {p} has no displacement.exr")
        alb = p / "specular_albedo.exr"
        alb = alb if alb.exists() else None
    elif p.exists():
        disp, alb = p, None
    else:
        raise InvalidInput(f"exemplar {p}: no such file or folder")
    try:
        info = image_info(disp)
    except ImageFileError:
        raise
    except Exception as exc:
        raise ImageFileError(disp, f"not readable ({exc})") from exc
    if info["kind"] not in (None, "displacement", "image"):
        raise ImageFileError(disp, f"is a {info['kind']} map, expected displacement")
    pitch = info["pixel_size_um"]
    lo, hi = EXEMPLAR_PITCH_RANGE_UM
    if pitch is None:
        raise ImageFileError(
            disp, "has no microgeo:pixel_size_um (the exemplar's pixel pitch is missing)"
        )
    if not (lo <= pitch <= hi):
        raise ImageFileError(
            disp, f"implausible exemplar pitch {pitch} um/px (expected {lo} to {hi})"
        )
    return ExemplarSource(p, disp, alb, float(pitch), (info["height"], info["width"]))


@dataclass
class FaceInputs:
    """Checked inputs of a face synthesis (``validate_inputs``)."""

    meso: np.ndarray  # (H, W) float32 um
    meso_pitch_um: float
    mask: np.ndarray  # (H, W) uint8 labels
    exemplars: dict[str, ExemplarSource]  # region name -> source
    labels: dict[int, str]  # label present -> exemplar (region name) used
    params: SynthesisParams
    specular_albedo: np.ndarray | None = None  # the scan's, at its resolution (outside regions)
    meso_source: str | None = None
    extra: dict[str, Any] = field(default_factory=dict)

    @property
    def out_shape(self) -> tuple[int, int]:
        s = self.params.scale
        return int(round(self.meso.shape[0] * s)), int(round(self.meso.shape[1] * s))

    @property
    def out_pitch_um(self) -> float:
        return self.meso_pitch_um / self.params.scale


def _load_meso(meso, meso_pitch_um):
    from services.imageio import read_map

    source = None
    if isinstance(meso, (str, os.PathLike)):
        img = read_map(meso, "displacement", finite=False)
        arr, pitch, source = img.pixels, img.pixel_size_um, str(meso)
        if meso_pitch_um is not None:
            pitch = float(meso_pitch_um)
    else:
        arr = np.asarray(meso)
        pitch = meso_pitch_um
    if arr.ndim != 2:
        raise InvalidInput(
            f"the scan must be a one-channel (H, W) displacement, got shape {arr.shape}"
        )
    if pitch is None:
        raise InvalidInput(
            "the scan's pixel pitch is missing (microgeo:pixel_size_um or --meso-pitch)"
        )
    lo, hi = SCAN_PITCH_RANGE_UM
    if not (np.isfinite(pitch) and lo <= pitch <= hi):
        raise InvalidInput(f"implausible scan pitch {pitch} um/px (expected {lo} to {hi})")
    bad = int(np.count_nonzero(~np.isfinite(arr)))
    if bad:
        raise InvalidInput(f"the scan contains {bad} NaN or Inf values")
    return np.ascontiguousarray(arr, dtype=np.float32), float(pitch), source


def _load_mask(mask):
    if isinstance(mask, (str, os.PathLike)):
        from services.imageio import read_mask_png

        p = Path(mask)
        if not p.exists():
            raise InvalidInput(f"mask {p}: no such file")
        arr = read_mask_png(p)
    else:
        arr = np.asarray(mask)
        if arr.dtype.kind == "f":
            if not np.all(np.isfinite(arr)) or np.any(arr != np.round(arr)):
                raise InvalidInput("the region mask must hold integer labels")
        arr = arr.astype(np.int64)
    if arr.ndim != 2:
        raise InvalidInput(f"the region mask must be a 2-D label image, got shape {arr.shape}")
    return arr


def validate_inputs(
    meso,
    mask,
    exemplars: dict[str, Any],
    *,
    meso_pitch_um: float | None = None,
    params: SynthesisParams | None = None,
    specular_albedo=None,
    extra: dict[str, Any] | None = None,
) -> FaceInputs:
    """Check every input of a face synthesis before any work; raise ``InvalidInput`` naming it.

    Parameters
    ----------
    meso : the scan's displacement: an EXR path (its ``microgeo:pixel_size_um`` is the pitch)
        or an (H, W) array with ``meso_pitch_um``.
    mask : region labels (SPEC section 3): an 8-bit PNG path or an (H, W) array, the scan's size.
    exemplars : region name -> exemplar folder or displacement EXR (or ``ExemplarSource``).
    params : synthesis parameters (checked against the exemplars: each must be larger than the
        window of every level at that level's pitch).
    specular_albedo : the scan's specular albedo (array at the scan's size, or a path), used
        outside the regions.

    Returns
    -------
    ``FaceInputs`` with the scan and mask loaded.

    Raises
    ------
    InvalidInput
        NaN in the scan, a missing or implausible pitch, mask and scan sizes that disagree,
        unknown labels or region names, a masked region without an exemplar, an exemplar
        smaller than a window, unreadable files.
    """
    params = params or SynthesisParams()
    arr, pitch, source = _load_meso(meso, meso_pitch_um)
    m = _load_mask(mask)
    if m.shape != arr.shape:
        raise InvalidInput(
            f"mask is {m.shape[1]}x{m.shape[0]} but the scan is {arr.shape[1]}x{arr.shape[0]}"
        )
    labels = set(int(v) for v in np.unique(m)) - {0}
    unknown = sorted(v for v in labels if v not in LABEL_REGIONS)
    if unknown:
        raise InvalidInput(f"mask has unknown labels {unknown} (expected 0..6, SPEC section 3)")
    if not labels:
        raise InvalidInput("the region mask selects no region (all zero)")
    srcs: dict[str, ExemplarSource] = {}
    for name, path in exemplars.items():
        key = region_name(name)
        if key in srcs:
            raise InvalidInput(f"two exemplars for region {key}")
        srcs[key] = path if isinstance(path, ExemplarSource) else resolve_exemplar(path)
    used: dict[int, str] = {}
    for lab in sorted(labels):
        name = LABEL_REGIONS[lab]
        if name in srcs:
            used[lab] = name
        elif EXEMPLAR_FALLBACK.get(name) in srcs:
            used[lab] = EXEMPLAR_FALLBACK[name]
        else:
            raise InvalidInput(
                f"the mask has region {lab} ({name}) but no exemplar was given for it"
            )
    plan = params.plan(pitch)
    for name in sorted(set(used.values())):
        src = srcs[name]
        for p, n in zip(plan.pitches_um, plan.windows, strict=True):
            f = src.pitch_um / p
            hh, ww = int(src.shape[0] * f), int(src.shape[1] * f)
            if min(hh, ww) < 2 * n + 2:
                raise InvalidInput(
                    f"exemplar for {name} ({src.shape[1]}x{src.shape[0]} px at {src.pitch_um} um) is "
                    f"{ww}x{hh} px at {p:g} um/px: smaller than twice its {n}x{n} window"
                )
        disp, _ = src.load()
        bad = int(np.count_nonzero(~np.isfinite(disp)))
        if bad:
            raise InvalidInput(f"exemplar for {name} contains {bad} NaN or Inf values")
    spec = None
    if specular_albedo is not None:
        if isinstance(specular_albedo, (str, os.PathLike)):
            from services.imageio import read_image

            spec = read_image(specular_albedo, channels=(1, 3)).pixels
        else:
            spec = np.asarray(specular_albedo, dtype=np.float32)
        if spec.shape[:2] != arr.shape:
            raise InvalidInput(
                f"the scan's specular albedo is {spec.shape[:2]}, the scan {arr.shape}"
            )
    return FaceInputs(
        arr, pitch, m.astype(np.uint8), srcs, used, params, spec, source, dict(extra or {})
    )


# --------------------------------------------------------------------------------------------
# Plan


def _components(mask: np.ndarray, labels: dict[int, str], feather_px: float) -> list[dict]:
    import cv2

    comps = []
    margin = int(math.ceil(feather_px / 2)) + 3
    h, w = mask.shape
    for lab in sorted(labels):
        sel = (mask == lab).astype(np.uint8)
        n, cc, stats, _ = cv2.connectedComponentsWithStats(sel, connectivity=8)
        for k in range(1, n):
            x, y, ww, hh, area = (int(v) for v in stats[k])
            box = (
                max(0, y - margin),
                min(h, y + hh + margin),
                max(0, x - margin),
                min(w, x + ww + margin),
            )
            inside = cc[box[0] : box[1], box[2] : box[3]] == k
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
    work = Path(work_dir)
    work.mkdir(parents=True, exist_ok=True)
    prm = inputs.params
    scale = prm.scale
    pb = inputs.meso_pitch_um
    feather_px = (feather_um if feather_um is not None else 4.0 * pb) / pb
    t0 = time.perf_counter()
    np.save(work / "meso.npy", inputs.meso)
    comps = _components(inputs.mask, inputs.labels, feather_px)
    out_shape = inputs.out_shape
    for i, c in enumerate(comps):
        y0, y1, x0, x1 = c["b_box"]
        c["index"] = i
        c["out_box"] = (
            int(y0 * scale),
            min(out_shape[0], int(math.ceil(y1 * scale))),
            int(x0 * scale),
            min(out_shape[1], int(math.ceil(x1 * scale))),
        )
        np.save(work / f"weight_{i}.npy", c.pop("weight"))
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
        pyr = prepare_exemplar(disp, src.pitch_um, b_pitch_um=pb, params=prm, specular_albedo=alb)
        save_pyramid(pyr, work / f"exemplar_{name}.npz")
        exemplars[name] = {
            "path": str(src.path),
            "displacement": str(src.displacement),
            "specular_albedo": str(src.specular_albedo) if src.specular_albedo else None,
            "pitch_um": src.pitch_um,
            "shape": list(src.shape),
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
            co.save(work / f"coarse_{c['index']}.npz")
            t_coarse += time.perf_counter() - t
            for tl in _tiles.plan_tiles(out_shape, tile, overlap, within=c["out_box"]):
                items.append(
                    {
                        "index": len(items),
                        "component": c["index"],
                        "box": list(tl.box),
                        "outer": list(tl.outer),
                        "row": tl.row,
                        "col": tl.col,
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
    _write_json(work / "plan.json", plan)
    return plan


def _write_json(path: Path, obj) -> None:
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
    _write_json(Path(work_dir) / "plan.json", plan)


@functools.lru_cache(maxsize=2)
def _cached_pyramid(path: str, mtime: float):
    return load_pyramid(path)


def item_path(work_dir, index: int) -> Path:
    return Path(work_dir) / "tiles" / f"item_{index:05d}.npz"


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
        work / "meso.npy",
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


# --------------------------------------------------------------------------------------------
# Finish: stitch, normals, previews, report


class _Composer:
    """Builds the final maps of one output box from the blended tile results."""

    def __init__(self, work: Path, plan: dict, pyr_info: dict):
        self.plan = plan
        self.meso = np.load(work / "meso.npy", mmap_mode="r")
        self.spec = (
            np.load(work / "scan_specular.npy", mmap_mode="r")
            if plan["has_scan_specular"]
            else None
        )
        self.scale = plan["params"]["scale"]
        self.pb = plan["meso_pitch_um"]
        self.po = plan["out_pitch_um"]
        self.cut = plan["cutoff_um"]
        self.comps = plan["components"]
        self.weights = {c["index"]: np.load(work / f"weight_{c['index']}.npy") for c in self.comps}
        means = [
            e["mean_albedo"] for e in plan["exemplars"].values() if e["mean_albedo"] is not None
        ]
        self.outside_albedo = float(np.mean(means)) if means else 1.0
        self.albedo_channels = 1
        self.ex_pitch = {name: e["pitch_um"] for name, e in plan["exemplars"].items()}
        self.sigma = sigma_for_cutoff(self.cut, self.pb)
        self.preview_factor = max(1, int(math.ceil(max(plan["out_shape"]) / 2048)))
        self.gains = {c["index"]: 1.0 for c in self.comps}

    def scan_bands(self, box):
        from services.synthesis.analogies import b_crop_box

        y0, y1, x0, x1 = box
        bshape = self.meso.shape
        cb = b_crop_box(box, self.po, self.pb, bshape, self.cut, extra=2)
        crop = np.asarray(self.meso[cb[0] : cb[1], cb[2] : cb[3]], dtype=np.float32)
        low = gaussian_lowpass(crop, self.sigma)
        kw = dict(
            src_pitch=self.pb,
            dst_pitch=self.po,
            dst_box=box,
            src_origin=(cb[0], cb[2]),
            src_shape=bshape,
        )
        return resample(low, **kw), resample(crop, **kw)

    def outside_spec(self, box):
        h, w = box[1] - box[0], box[3] - box[2]
        if self.spec is None:
            return np.full((h, w), self.outside_albedo, np.float32)
        from services.synthesis.analogies import b_crop_box

        bshape = self.meso.shape
        cb = b_crop_box(box, self.po, self.pb, bshape, self.cut, extra=2)
        chans = self.spec[cb[0] : cb[1], cb[2] : cb[3]]
        kw = dict(
            src_pitch=self.pb,
            dst_pitch=self.po,
            dst_box=box,
            src_origin=(cb[0], cb[2]),
            src_shape=bshape,
        )
        if chans.ndim == 2:
            return resample(np.asarray(chans), **kw)
        return np.mean(
            [resample(np.asarray(chans[..., k]), **kw) for k in range(chans.shape[2])], axis=0
        )

    def __call__(self, box, groups):
        h, w = box[1] - box[0], box[3] - box[2]
        low, up = self.scan_bands(box)
        disp = low.copy()
        spec = np.zeros((h, w), np.float32)
        wsum = np.zeros((h, w), np.float32)
        wmax = np.zeros((h, w), np.float32)
        src = np.full((h, w, 2), -1.0, np.float32)
        parts = []
        for g in groups:
            c = self.comps[int(g["group"])]
            wgt = (
                _tiles.weight_up(self.weights[c["index"]], c["b_box"], box, self.scale)
                * g["covered"]
            )
            parts.append((c, g, wgt))
            wsum += wgt
        norm = np.where(wsum > 1.0, wsum, 1.0)
        for c, g, wgt in parts:
            wgt = wgt / norm
            disp += (wgt * np.float32(self.gains[c["index"]])) * g["band"]
            if "albedo" in g:
                a = g["albedo"] if g["albedo"].ndim == 2 else g["albedo"].mean(axis=2)
                spec += wgt * a
            else:
                spec += wgt * self.outside_albedo
            better = wgt > wmax
            wmax = np.where(better, wgt, wmax)
            f = self.po / self.ex_pitch[c["exemplar"]]
            native = (g["coords"].astype(np.float32) + 0.5) * f - 0.5
            src = np.where(better[..., None], native[..., ::-1], src)  # (x, y) order
        w0 = np.clip(1.0 - np.minimum(wsum, 1.0), 0.0, 1.0)
        disp += w0 * (up - low)
        spec += w0 * self.outside_spec(box)
        src = np.where((w0 >= wmax)[..., None], -1.0, src)
        return {"displacement": disp, "specular_albedo": spec, "source_map": src}


def _normals_pass(disp_path: Path, out_path: Path, shape, pitch, tile, extra, source):
    from services.exr_tiles import TiledExrWriter, read_region

    h, w = shape
    with TiledExrWriter(
        out_path,
        w,
        h,
        3,
        kind="normal",
        pixel_size_um=pitch,
        units="unit",
        source=source,
        extra=extra,
    ) as wr:
        for y in range(0, h, tile):
            y1 = min(h, y + tile)
            ya, yb = max(0, y - 1), min(h, y1 + 1)
            band = read_region(disp_path, ya, yb, 0, w)
            pad_top = 1 if ya == y else 0
            pad_bot = 1 if yb == y1 else 0
            p = np.pad(band, ((pad_top, pad_bot), (1, 1)), mode="edge")
            dzdx = (p[1:-1, 2:] - p[1:-1, :-2]) / (2 * pitch)
            dzdy = (p[:-2, 1:-1] - p[2:, 1:-1]) / (2 * pitch)  # +y is up (towards row 0)
            n = np.stack([-dzdx, -dzdy, np.ones_like(dzdx)], axis=2)
            n /= np.linalg.norm(n, axis=2, keepdims=True)
            for x in range(0, w, tile):
                wr.write_block(y, x, n[:, x : x + tile].astype(np.float32))


def finish_face(
    work_dir: str | os.PathLike,
    out_dir: str | os.PathLike,
    *,
    udim: bool = False,
    udim_size: int | None = None,
    stitch_tile: int | None = None,
    report: bool = True,
    progress=None,
) -> dict[str, Any]:
    """Stitch a planned face whose work items are all done into ``out_dir``; returns the report."""
    from services.exr_tiles import read_region, write_udim

    work = Path(work_dir)
    plan = load_plan(work)
    missing = [it["index"] for it in plan["items"] if not item_path(work, it["index"]).exists()]
    if missing:
        raise InvalidInput(f"{len(missing)} work items are not done (first: {missing[:5]})")
    out_dir = Path(out_dir)
    out_dir.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{out_dir.name}.", dir=out_dir.parent))
    timings = dict(plan.get("timings", {}))
    try:
        out_shape = tuple(plan["out_shape"])
        po = plan["out_pitch_um"]
        extra = {k: v for k, v in (plan.get("extra") or {}).items()}
        source = (
            f"microgeo synthesis; scan: {plan['meso_source'] or 'array'}"
            + (f" sha256:{plan['meso_sha256']}" if plan.get("meso_sha256") else "")
            + "; "
            + ", ".join(
                f"{k}: {e['displacement']} sha256:{e.get('sha256', '?')}"
                for k, e in plan["exemplars"].items()
            )
        )
        comp = _Composer(work, plan, plan["exemplars"])
        files = [item_path(work, it["index"]) for it in plan["items"]]
        band_filters = {}
        if plan.get("match_std", True):
            comp.gains = _region_gains(files, plan)
            for c in plan["components"]:
                if c.get("subband_gains") is not None:
                    # The sub-band gains replace the scalar one (stitch_tiles filters the band).
                    band_filters[str(c["index"])] = functools.partial(
                        apply_subband_gains, gains=tuple(c["subband_gains"])
                    )
                    comp.gains[c["index"]] = 1.0
        f = comp.preview_factor
        prev = {
            "displacement": np.zeros((-(-out_shape[0] // f), -(-out_shape[1] // f)), np.float32)
        }
        prev["specular_albedo"] = np.zeros_like(prev["displacement"])

        def compose(box, groups):
            maps = comp(box, groups)
            y0, x0 = box[0] // f, box[2] // f
            for k in prev:
                m = maps[k]
                hh, ww = m.shape[0] // f, m.shape[1] // f
                if hh and ww:
                    prev[k][y0 : y0 + hh, x0 : x0 + ww] = (
                        m[: hh * f, : ww * f].reshape(hh, f, ww, f).mean(axis=(1, 3))
                    )
            return maps

        t = time.perf_counter()
        outputs = {
            "displacement": {
                "nchannels": 1,
                "kind": "displacement",
                "units": "um",
                "source": source,
                "extra": extra,
            },
            "specular_albedo": {
                "nchannels": 1,
                "kind": "specular_albedo",
                "half": True,
                "source": source,
                "extra": extra,
            },
            "source_map": {
                "nchannels": 2,
                "kind": "source_map",
                "units": "exemplar px",
                "source": source,
                "extra": extra,
            },
        }
        st = stitch_tile or plan["tile"]
        _tiles.stitch_tiles(
            files,
            tmp,
            out_shape=out_shape,
            pixel_size_um=po,
            tile=st,
            compose=compose,
            outputs=outputs,
            band_filters=band_filters,
            progress=progress,
        )
        timings["stitch_s"] = time.perf_counter() - t
        t = time.perf_counter()
        _normals_pass(
            tmp / "displacement.exr", tmp / "normals.exr", out_shape, po, st, extra, source
        )
        timings["normals_s"] = time.perf_counter() - t
        t = time.perf_counter()
        from services.preview import write_previews

        write_previews(
            {"displacement": prev["displacement"], "specular_albedo": prev["specular_albedo"]},
            tmp / "previews",
            kinds={"specular_albedo": "albedo"},
            view_px=None,
        )
        timings["previews_s"] = time.perf_counter() - t
        if udim:
            t = time.perf_counter()
            size = udim_size or max(1024, out_shape[1] // 4)
            for name in ("displacement", "specular_albedo", "normals"):
                write_udim(tmp / "udim" / f"{name}.<UDIM>.exr", tmp / f"{name}.exr", udim_size=size)
            timings["udim_s"] = time.perf_counter() - t
        rep: dict[str, Any] = {
            "schema": "microgeo.synthesis-report/1",
            "out_shape": list(out_shape),
            "out_pixel_size_um": po,
            "meso_pixel_size_um": plan["meso_pitch_um"],
            "params": plan["params"],
            "cutoff_um": plan["cutoff_um"],
            "backend": plan["backend"],
            "device": _device_words(plan["backend"]),
            "exemplars": plan["exemplars"],
            "work_items": len(plan["items"]),
            "band_gains": {
                f"{c['region']}#{c['index']}": c.get("band_gain", 1.0) for c in plan["components"]
            },
            # Per octave sub-band (``SynthesisParams.band_match = "subbands"``): the gains
            # applied instead of ``band_gains`` (which is then the whole band's std ratio), for
            # sub-bands split by Gaussians of ``sigmas_px`` output pixels, finest first.
            "subband_gains": {
                f"{c['region']}#{c['index']}": c.get("subband_gains") for c in plan["components"]
            },
            "subband_sigmas_px": list(BAND_SIGMAS_PX),
            # The guide's remapping per component (``analogies.GuideMap``): its equivalent gain
            # and the coefficients of its spectral filter (None: the std-only remapping).
            "guide_remap": {
                f"{c['region']}#{c['index']}": {
                    "gain": c.get("guide_gain"),
                    "filter": c.get("guide_filter"),
                }
                for c in plan["components"]
            },
            "regions": {},
        }
        if plan.get("extra", {}).get("microgeo:attribution"):
            rep["attribution"] = plan["extra"]["microgeo:attribution"]
        if report:
            t = time.perf_counter()
            rep["regions"] = _region_reports(work, plan, tmp, read_region)
            timings["report_s"] = time.perf_counter() - t
        rep["timings_s"] = {k: round(v, 3) for k, v in timings.items()}
        _write_json(tmp / "report.json", rep)
        if out_dir.exists():
            shutil.rmtree(out_dir)
        os.replace(tmp, out_dir)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return rep


def _region_gains(files, plan) -> dict[int, float]:
    """Variance matching per region component: the exemplar band's std over the synthesized
    band's, from the tiles' core sums (``tiles.synthesize_tile``), limited to [0.5, 2]. With
    ``band_match="subbands"`` also the per-sub-band gains (``analogies.subband_gains``) from
    the tiles' sub-band sums, stored as the component's ``subband_gains``."""
    sums: dict[int, np.ndarray] = {}
    subs: dict[int, np.ndarray] = {}
    without: set[int] = set()  # components with a tile from before the sub-band sums
    for f in files:
        with np.load(f) as z:
            g = int(str(z["meta_group"]))
            sums[g] = sums.get(g, 0) + z["stats"]
            if "substats" in z.files:
                subs[g] = subs.get(g, 0) + z["substats"]
            else:
                without.add(g)
    for g in without:
        subs.pop(g, None)
    per_band = plan["params"].get("band_match", "std") == "subbands"
    gains = {}
    for c in plan["components"]:
        st = sums.get(c["index"])
        gains[c["index"]] = 1.0
        if st is None or st[0] < 2:
            continue
        n, s1, s2 = st
        sd = math.sqrt(max(s2 / n - (s1 / n) ** 2, 0.0))
        target = plan["exemplars"][c["exemplar"]]["hp_std_um"]
        if sd > 1e-12:
            gains[c["index"]] = float(np.clip(target / sd, 0.5, 2.0))
        c["band_gain"] = gains[c["index"]]
        ex_sub = plan["exemplars"][c["exemplar"]].get("subband_std_um")
        if per_band and subs.get(c["index"]) is not None and ex_sub is not None:
            c["subband_gains"] = list(subband_gains(subs[c["index"]], ex_sub, target))
    return gains


def _device_words(backend: str) -> str:
    if backend != "opencl":
        return "numpy (CPU)"
    from services import opencl

    return opencl.describe()


def _region_reports(
    work: Path, plan: dict, out: Path, read_region, max_side: int = 1024
) -> dict[str, Any]:
    """SPEC section 8 measures per region, on the largest square inside each region."""
    from services import metrics

    scale = plan["params"]["scale"]
    pb, po = plan["meso_pitch_um"], plan["out_pitch_um"]
    meso = np.load(work / "meso.npy", mmap_mode="r")
    out_shape = plan["out_shape"]
    reports: dict[str, Any] = {}
    by_region: dict[str, list] = {}
    for c in plan["components"]:
        by_region.setdefault(c["region"], []).append(c)
    for region, comps in by_region.items():
        c = max(comps, key=lambda c: c["area_px"])
        y0, y1, x0, x1 = c["b_box"]
        wgt = np.load(work / f"weight_{c['index']}.npy")
        try:
            r, cc, hh, ww = metrics.inscribed_window(wgt >= 0.999)
        except ValueError:
            continue
        side_b = min(hh, ww, int(max_side // scale))
        if side_b * scale < 64:
            reports[region] = {"skipped": f"region too small for the measures ({side_b} scan px)"}
            continue
        r += (hh - side_b) // 2
        cc += (ww - side_b) // 2
        by0, bx0 = y0 + r, x0 + cc
        # The measures low-pass the scan window they are given: give them a margin of the
        # filter's support so that the band they compare is the one the synthesis used.
        m = int(math.ceil(4 * sigma_for_cutoff(plan["cutoff_um"], pb))) + 2
        ya, xa = max(0, by0 - m), max(0, bx0 - m)
        yb = min(meso.shape[0], by0 + side_b + m)
        xb = min(meso.shape[1], bx0 + side_b + m)
        oya, oxa = int(ya * scale), int(xa * scale)
        oyb, oxb = min(out_shape[0], int(yb * scale)), min(out_shape[1], int(xb * scale))
        outp = read_region(out / "displacement.exr", oya, oyb, oxa, oxb)
        srcm = read_region(out / "source_map.exr", oya, oyb, oxa, oxb)
        bwin = np.asarray(meso[ya:yb, xa:xb], dtype=np.float64)
        n_out = int(side_b * scale)
        oy0, ox0 = int(by0 * scale) - oya, int(bx0 * scale) - oxa
        win = (oy0, ox0, min(n_out, outp.shape[0] - oy0), min(n_out, outp.shape[1] - ox0))
        inner = np.zeros(outp.shape, bool)
        inner[win[0] : win[0] + win[2], win[1] : win[1] + win[3]] = True
        ex_info = plan["exemplars"][c["exemplar"]]
        from services.imageio import read_map

        ex = read_map(work / ex_info["displacement"], "displacement").pixels  # relative: see jobs.prepare
        try:
            q = metrics.quality_report(
                outp,
                bwin,
                ex,
                out_pixel_size_um=po,
                meso_pixel_size_um=pb,
                exemplar_pixel_size_um=ex_info["pitch_um"],
                cutoff_um=plan["cutoff_um"],
                source_map=srcm,
                source_pixel_size_um=ex_info["pitch_um"],
                source_order="xy",
                mask=inner,
                eval_window=win,
            )
            mid = metrics.mesostructure_preservation(
                outp,
                bwin,
                out_pixel_size_um=po,
                meso_pixel_size_um=pb,
                cutoff_um=3.0 * pb,
                mask=inner,
            )
            q["mesostructure_mid_band"] = mid
        except ValueError as exc:
            q = {"error": str(exc)}
        oy0, ox0, oy1, ox1 = (
            oya + win[0],
            oxa + win[1],
            oya + win[0] + win[2],
            oxa + win[1] + win[3],
        )
        q["window_out"] = [oy0, ox0, oy1 - oy0, ox1 - ox0]
        q["exemplar"] = c["exemplar"]
        reports[region] = q
        # A full-resolution look at the microstructure: the window's band (output - low band).
        try:
            from services.preview import write_previews

            lb = metrics.lowpass(bwin, pixel_size_um=pb, cutoff_um=plan["cutoff_um"])
            lo = resample(
                lb, src_pitch=pb, dst_pitch=po, dst_box=(0, outp.shape[0], 0, outp.shape[1])
            )
            band = (outp - lo)[win[0] : win[0] + win[2], win[1] : win[1] + win[3]]
            write_previews(
                {f"detail_{region}": band.astype(np.float32)},
                out / "previews",
                kinds={f"detail_{region}": "displacement"},
                thumbnail_px=max(16, max(band.shape)),
                view_px=None,
            )
            q["preview"] = f"previews/detail_{region}.png"
        except Exception as exc:  # noqa: BLE001 - a preview never fails the job
            log.warning("detail preview of %s failed: %s", region, exc)
    return reports


def synthesize_face(
    meso_path_or_array,
    mask,
    exemplars: dict[str, Any],
    *,
    out_dir: str | os.PathLike,
    alpha: float = 0.5,
    kappa: float = 1.0,
    scale: float = 4.0,
    seed: int = 0,
    tile: int = 1024,
    overlap: int = 16,
    progress=None,
    meso_pitch_um: float | None = None,
    specular_albedo=None,
    udim: bool = False,
    backend: str = "auto",
    work_dir: str | os.PathLike | None = None,
    feather_um: float | None = None,
    extra: dict[str, Any] | None = None,
    keep_work: bool = False,
    **params: Any,
) -> dict[str, Any]:
    """Synthesize a face's microstructure into ``out_dir`` (SPEC section 6); returns the report.

    Parameters
    ----------
    meso_path_or_array : the scan's mesostructure displacement (EXR path, or array with
        ``meso_pitch_um``).
    mask : region labels (PNG path or array), the scan's size.
    exemplars : region name -> exemplar folder or displacement EXR.
    out_dir : receives ``displacement.exr`` (tiled), ``specular_albedo.exr``, ``normals.exr``,
        ``source_map.exr`` (exemplar x, y in the exemplar's own pixels; -1 outside the
        regions), ``report.json``, ``previews/`` (and ``udim/`` with ``udim=True``).
    alpha, kappa, scale, seed : see ``SynthesisParams``; ``params`` sets the others.
    tile, overlap : output tiles of the work items and their cross-fade.
    feather_um : width of the seams between regions (default 4 scan pixels).
    backend : ``auto`` (OpenCL where a device exists), ``opencl`` or ``numpy``.
    work_dir : where the plan and tile results go (default: a temporary folder, removed).

    Examples
    --------
    >>> rep = synthesize_face("scan.exr", "mask.png", {"forehead": "ex/forehead"},
    ...                       out_dir="out")                                   # doctest: +SKIP
    """
    from services.progress import scaled

    prm = SynthesisParams(alpha=alpha, kappa=kappa, scale=scale, seed=seed, **params)
    t0 = time.perf_counter()
    inputs = validate_inputs(
        meso_path_or_array,
        mask,
        exemplars,
        meso_pitch_um=meso_pitch_um,
        params=prm,
        specular_albedo=specular_albedo,
        extra=extra,
    )
    t_val = time.perf_counter() - t0
    own_work = work_dir is None
    work = Path(tempfile.mkdtemp(prefix="microgeo-synth-")) if own_work else Path(work_dir)
    try:
        plan = plan_face(
            inputs,
            work,
            tile=tile,
            overlap=overlap,
            feather_um=feather_um,
            backend=backend,
            progress=scaled(progress, 0.0, 0.15),
        )
        t = time.perf_counter()
        n = len(plan["items"])
        tile_prog = scaled(progress, 0.15, 0.8)
        for i in range(n):
            run_face_tile(work, i)
            tile_prog((i + 1) / n, f"tile {i + 1}/{n}")
        plan["timings"]["tiles_s"] = time.perf_counter() - t
        plan["timings"]["validate_s"] = t_val
        _write_json(work / "plan.json", plan)
        rep = finish_face(work, out_dir, udim=udim, progress=scaled(progress, 0.8, 1.0))
    finally:
        if own_work and not keep_work:
            shutil.rmtree(work, ignore_errors=True)
    rep["total_s"] = round(time.perf_counter() - t0, 3)
    _write_json(Path(out_dir) / "report.json", rep)
    return rep
