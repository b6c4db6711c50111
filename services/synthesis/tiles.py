"""Tiles: synthesis of a 16K map in units of work that fit anywhere (SPEC section 6, issue 4).

A 16K float32 map is 1 GiB, so no step holds one. The output is cut into a grid of tiles; a
tile is one unit of work (a Celery task in ``workers/``), its result a small ``.npz``, and one
stitch step streams the tiles into tiled EXR files.

Seams do not show because tiles are not synthesized independently:

1. The coarse levels are solved once over each region (``solve_coarse``), at low resolution.
2. Each tile solves the finest level(s) from that shared coarse source map, over its box plus
   a *halo* wide enough that the tile's core is exactly what one solve over the whole region
   would give: a sub-pass reads windows of radius r and neighbours at distance 1, so an error
   from the domain's edge moves at most ``r`` pixels inwards per sub-pass, and the halo is
   ``4 passes r`` (``analogies.level_domains``). Random numbers are hashed from *global*
   pixel coordinates, so every tile draws the same ones.
3. Tiles also overlap their neighbours by ``overlap`` pixels and are cross-faded there
   (``ramp``): where tiles agree, as they do, the blend changes nothing; on workers whose
   floating point differs (a GPU beside a CPU) it keeps any disagreement from forming a step.

About 600 lines in one module: the tile plan, the coarse solution, one tile and the stitch
share their box arithmetic and the tile file format.
"""

from __future__ import annotations

import math
import numbers
import os
from collections import OrderedDict
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from services.exr_tiles import TiledExrWriter, read_region
from services.files import atomic_savez
from services.synthesis.analogies import (
    crop_coords,
    grow_box,
    level_domains,
    low_margin_px,
    output_band,
    render_band_on,
    resolve_backend,
    solve_levels,
)
from services.synthesis.bandmatch import subband_stats
from services.synthesis.exemplar import ExemplarPyramid
from services.synthesis.guide import GuideMap
from services.synthesis.params import BAND_MARGIN_PX
from services.synthesis.target import b_crop_box

__all__ = [
    "CoarseSolution",
    "MesoRows",
    "Tile",
    "TileInputs",
    "load_tile",
    "plan_tiles",
    "ramp",
    "save_tile",
    "solve_coarse",
    "stitch_tiles",
    "synthesize_tile",
    "tile_scan_box",
]


@dataclass(frozen=True)
class Tile:
    """One output tile: its core ``box`` and the ``outer`` box synthesized (core + overlap)."""

    index: int
    row: int
    col: int
    box: tuple[int, int, int, int]  # y0, y1, x0, x1 (core)
    outer: tuple[int, int, int, int]  # core grown by the overlap, clipped to the image

    @property
    def shape(self) -> tuple[int, int]:
        return self.box[1] - self.box[0], self.box[3] - self.box[2]


def _is_int(x) -> bool:
    return isinstance(x, numbers.Integral) and not isinstance(x, bool)


def check_tiling(tile: int, overlap: int = 0) -> None:
    """Refuse, before any work, a tiling the face cannot use: ``tile`` a positive multiple of 64
    (the EXR tile grid ``stitch_tiles`` writes), ``overlap`` within ``[0, tile // 2]``."""
    if not _is_int(tile) or tile <= 0 or tile % 64:
        raise ValueError(f"tile must be a positive multiple of 64 (the output's EXR tile grid), got {tile!r}")
    if not _is_int(overlap) or not 0 <= overlap <= tile // 2:
        raise ValueError(f"overlap must be an integer within [0, tile // 2] = [0, {tile // 2}], got {overlap!r}")


def plan_tiles(
    out_shape: tuple[int, int],
    tile: int,
    overlap: int = 0,
    *,
    within: tuple[int, int, int, int] | None = None,
) -> list[Tile]:
    """The tile grid of an output (row-major), optionally only the tiles meeting ``within``.

    Parameters
    ----------
    out_shape : (H, W) of the whole output.
    tile : tile side; a multiple of 64 keeps tiles on the EXR tile grid.
    overlap : pixels each tile extends into its neighbours (cross-faded by ``stitch_tiles``).
    within : (y0, y1, x0, x1); tiles are clipped to it (a region's box).

    Examples
    --------
    >>> [t.box for t in plan_tiles((100, 150), 64)][:2]
    [(0, 64, 0, 64), (0, 64, 64, 128)]
    """
    h, w = out_shape
    if tile <= 0 or overlap < 0:
        raise ValueError(f"tile must be positive and overlap >= 0, got {tile}, {overlap}")
    if overlap > tile // 2:
        raise ValueError(f"overlap {overlap} must be at most half the tile {tile}")
    wy0, wy1, wx0, wx1 = within or (0, h, 0, w)
    out = []
    for r in range(-(-h // tile)):
        for c in range(-(-w // tile)):
            y0, y1 = max(r * tile, wy0), min((r + 1) * tile, h, wy1)
            x0, x1 = max(c * tile, wx0), min((c + 1) * tile, w, wx1)
            if y0 >= y1 or x0 >= x1:
                continue
            outer = (
                max(wy0, y0 - overlap),
                min(wy1, y1 + overlap),
                max(wx0, x0 - overlap),
                min(wx1, x1 + overlap),
            )
            out.append(Tile(len(out), r, c, (y0, y1, x0, x1), outer))
    return out


def ramp(
    outer: tuple[int, int, int, int],
    core: tuple[int, int, int, int],
    box: tuple[int, int, int, int],
) -> np.ndarray:
    """Cross-fade weight of a tile over ``box`` (global): 1 in its core away from the edges,
    0.5 on a core edge shared with a neighbour, 0 at the outer edge; partition of unity with
    the neighbours' ramps. Edges where the outer box does not extend beyond the core (image or
    region border) stay at 1.
    """

    def axis(a0, a1, c0, c1, o0, o1):
        x = np.arange(a0, a1, dtype=np.float64) + 0.5
        wgt = np.ones_like(x)
        if c0 > o0:  # overlap on the low side
            ov = c0 - o0
            wgt = np.minimum(wgt, np.clip(0.5 + (x - c0) / (2 * ov), 0, 1))
        if o1 > c1:
            ov = o1 - c1
            wgt = np.minimum(wgt, np.clip(0.5 + (c1 - x) / (2 * ov), 0, 1))
        wgt[(x < o0) | (x > o1)] = 0
        return wgt

    wy = axis(box[0], box[1], core[0], core[1], outer[0], outer[1])
    wx = axis(box[2], box[3], core[2], core[3], outer[2], outer[3])
    return (wy[:, None] * wx[None, :]).astype(np.float32)


# --------------------------------------------------------------------------------------------
# The shared coarse solution and one tile


@dataclass
class CoarseSolution:
    """The source map of level ``level`` over a domain (global ``origin``), shared by tiles."""

    coords: np.ndarray  # (h, w, 2) int32
    origin: tuple[int, int]
    level: int
    gain: float = 1.0  # the guide's gain, shared by the region's tiles
    guide: GuideMap | None = None  # the guide's remapping (instead of the gain), shared too

    def save(self, path: str | os.PathLike) -> Path:
        return atomic_savez(
            path,
            coords=self.coords.astype(np.int32),
            origin=np.array(self.origin),
            level=np.array(self.level),
            gain=np.array(self.gain),
            **(self.guide.arrays() if self.guide is not None else {}),
        )

    @classmethod
    def load(cls, path: str | os.PathLike) -> CoarseSolution:
        with np.load(path) as z:
            gain = float(z["gain"]) if "gain" in z.files else 1.0
            guide = GuideMap.from_arrays(z)  # reads only the guide's arrays
            return cls(
                z["coords"], tuple(int(v) for v in z["origin"]), int(z["level"]), gain, guide
            )


@dataclass(frozen=True)
class MesoRows:
    """Rows ``row0 .. row0 + n`` of the scan in an ``.npy`` file of those rows alone (what a
    tile's machine fetched of it: ``tile_scan_box``); a crop outside them raises."""

    path: Path
    row0: int

    def crop(self, b_box) -> np.ndarray:
        y0, y1, x0, x1 = b_box
        rows = np.load(self.path, mmap_mode="r")
        if y0 < self.row0 or y1 > self.row0 + rows.shape[0]:
            raise ValueError(
                f"scan rows {y0}..{y1} asked, {self.path.name} holds rows "
                f"{self.row0}..{self.row0 + rows.shape[0]}"
            )
        return np.asarray(rows[y0 - self.row0 : y1 - self.row0, x0:x1], dtype=np.float32)


def _meso_crop(meso, b_box):
    """A crop of the scan (an array, an ``.npy`` path memory-mapped, ``MesoRows``, or an EXR
    read by region)."""
    y0, y1, x0, x1 = b_box
    if isinstance(meso, np.ndarray):
        return np.asarray(meso[y0:y1, x0:x1], dtype=np.float32)
    if isinstance(meso, MesoRows):
        return meso.crop(b_box)
    p = Path(meso)
    if p.suffix == ".npy":
        return np.asarray(np.load(p, mmap_mode="r")[y0:y1, x0:x1], dtype=np.float32)
    return read_region(p, y0, y1, x0, x1)


def solve_coarse(
    meso_b,
    b_shape: tuple[int, int],
    pyr: ExemplarPyramid,
    box_out: tuple[int, int, int, int],
    out_shape: tuple[int, int],
    *,
    tile_levels: int = 1,
    overlap: int = 0,
    backend: str = "auto",
    gain: float | None = None,
    region_mask: np.ndarray | None = None,
    halo_scale: float = 0.25,
    progress=None,
) -> CoarseSolution:
    """Solve the coarse levels once over a region's box (output coordinates).

    The result covers every tile of ``box_out`` (with its overlap and halo): tiles then solve
    only the finest ``tile_levels`` levels. The coarse domains need no full halo (every tile
    reads the same coarse map, so its edges cannot make tiles disagree): ``halo_scale``
    keeps a little, so the region's own edge sees some context. Without ``gain`` the guide
    is remapped as ``pyr.params.guide_remap`` says (``ExemplarPyramid.guide``: the exemplar's
    spectrum and histogram, or its standard deviation) over ``region_mask`` (a bool mask of
    the whole scan); a given ``gain`` scales it instead.
    """
    plan = pyr.plan
    L = plan.n_levels
    if not 1 <= tile_levels < L:
        raise ValueError(f"tile_levels must be in 1..{L - 1}, got {tile_levels}")
    last = L - 1 - tile_levels
    # The finest tile level's domains reach halo + overlap (+ the band's low margin) beyond
    # the box.
    first_tile = L - tile_levels
    grown = grow_box(box_out, overlap + low_margin_px(pyr), out_shape)
    f = 2 ** (L - 1 - first_tile)
    lbox = (grown[0] // f, -(-grown[1] // f), grown[2] // f, -(-grown[3] // f))
    doms = level_domains(lbox, out_shape, plan, first_tile, L - 1)
    d0 = doms[0]
    need = (d0[0] * f, d0[1] * f, d0[2] * f, d0[3] * f)
    need = (need[0], min(need[1], out_shape[0]), need[2], min(need[3], out_shape[1]))
    b = _crop_for(meso_b, b_shape, pyr, need, out_shape, 0, last)
    guide = None
    if gain is None:
        y0, x0 = b["origin"]
        m = None
        if region_mask is not None:
            m = np.asarray(
                region_mask[y0 : y0 + b["crop"].shape[0], x0 : x0 + b["crop"].shape[1]], bool
            )
        gain, guide = pyr.guide(b["crop"], m)
    s, origin = solve_levels(
        b["crop"],
        pyr,
        need,
        out_shape,
        first=0,
        last=last,
        b_origin=b["origin"],
        b_full_shape=b_shape,
        backend=backend,
        progress=progress,
        gain=gain,
        guide=guide,
        halo_scale=halo_scale,
    )
    return CoarseSolution(s, origin, last, float(gain), guide)


def _crop_box_for(b_shape, pyr, box_out, first_level, last_level=None):
    """The scan box (y0, y1, x0, x1) that levels ``first_level..last_level`` read for
    ``box_out``."""
    plan = pyr.plan
    L = plan.n_levels
    lbox = box_out
    y0, y1, x0, x1 = b_shape[0], 0, b_shape[1], 0
    last_level = L - 1 if last_level is None else last_level
    for l in range(first_level, last_level + 1):
        f = 2 ** (L - 1 - l)
        lb = (lbox[0] // f, -(-lbox[1] // f), lbox[2] // f, -(-lbox[3] // f))
        pad = 4 * max(plan.passes) * plan.windows[l] + plan.windows[l]
        c = b_crop_box(lb, plan.pitches_um[l], pyr.b_pitch_um, b_shape, pyr.cutoff_um, extra=pad)
        y0, y1, x0, x1 = min(y0, c[0]), max(y1, c[1]), min(x0, c[2]), max(x1, c[3])
    return (y0, y1, x0, x1)


def _crop_for(meso_b, b_shape, pyr, box_out, out_shape, first_level, last_level=None):
    """The scan crop that levels ``first_level..last_level`` need for ``box_out``."""
    y0, y1, x0, x1 = _crop_box_for(b_shape, pyr, box_out, first_level, last_level)
    crop = _meso_crop(meso_b, (y0, y1, x0, x1))
    return {"crop": crop, "origin": (y0, x0)}


def _solved_box(pyr, tile: Tile, out_shape) -> tuple[int, int, int, int]:
    """A tile's solved box: its outer box grown by what the band's part below the cut-off reads."""
    return grow_box(tile.outer, low_margin_px(pyr), out_shape)


def tile_scan_box(
    pyr: ExemplarPyramid, coarse_level: int, tile: Tile, b_shape, out_shape
) -> tuple[int, int, int, int]:
    """The scan box (y0, y1, x0, x1) ``synthesize_tile`` reads for ``tile`` above a coarse
    solution of ``coarse_level``: what a machine must have of the scan to run it (a worker
    fetches those rows alone, ``MesoRows``)."""
    solved = _solved_box(pyr, tile, out_shape)
    return _crop_box_for(tuple(b_shape), pyr, solved, coarse_level + 1)


def _linear_matrix(dst0, n_dst, ratio, src0, n_src):
    """Bilinear interpolation matrix, zero outside the source crop (weights only)."""
    u = (np.arange(dst0, dst0 + n_dst) + 0.5) * ratio - 0.5 - src0
    i0 = np.floor(u).astype(np.int64)
    t = u - i0
    m = np.zeros((n_dst, n_src), np.float32)
    for off, wt in ((0, 1 - t), (1, t)):
        idx = i0 + off
        ok = (idx >= 0) & (idx < n_src)
        m[np.nonzero(ok)[0], idx[ok]] += wt[ok]
    return m


def weight_up(weight, b_box, box, scale):
    """A region weight (at the scan's pitch over ``b_box``) bilinearly at the output over ``box``."""
    my = _linear_matrix(box[0], box[1] - box[0], 1.0 / scale, b_box[0], weight.shape[0])
    mx = _linear_matrix(box[2], box[3] - box[2], 1.0 / scale, b_box[2], weight.shape[1])
    return np.clip(my @ weight @ mx.T, 0.0, 1.0)


@dataclass
class TileInputs:
    """What a tile task needs: the scan (array or file), the prepared exemplar, the coarse
    solution, the output's shape; all cheap to load in a worker."""

    meso: Any  # (H, W) array, or a path (.npy memory-mapped, or an EXR read by region)
    b_shape: tuple[int, int]
    pyramid: ExemplarPyramid
    coarse: CoarseSolution
    out_shape: tuple[int, int]
    backend: str = "auto"
    vote_sigma: float = 1.0
    weight: tuple[np.ndarray, tuple[int, int, int, int], float] | None = None  # (w, b_box, scale)


def synthesize_tile(
    inputs: TileInputs, tile: Tile, params=None, progress=None
) -> dict[str, np.ndarray]:
    """Synthesize one tile's outer box from the shared coarse solution.

    Returns
    -------
    dict with ``outer`` and ``box`` (int arrays of 4), ``band`` (h, w) float32 (the
    synthesized high-pass, um, seam-voted by ``render_band``, before variance matching),
    ``coords`` (h, w, 2) int32 (source map at the output pitch), ``albedo`` when the exemplar
    has one, ``stats`` (count, sum, sum of squares of the core's band) for the region's
    variance matching and ``substats`` (``bandmatch.subband_stats`` of the core) for its
    per-sub-band variance matching. ``params`` is accepted for symmetry with the
    queue task; the parameters are the pyramid's own.
    """
    pyr = inputs.pyramid
    L = pyr.plan.n_levels
    first = inputs.coarse.level + 1
    solved = _solved_box(pyr, tile, inputs.out_shape)
    b = _crop_for(inputs.meso, inputs.b_shape, pyr, solved, inputs.out_shape, first)
    s, origin = solve_levels(
        b["crop"],
        pyr,
        solved,
        inputs.out_shape,
        first=first,
        last=L - 1,
        coarse=(inputs.coarse.coords, inputs.coarse.origin),
        b_origin=b["origin"],
        b_full_shape=inputs.b_shape,
        backend=inputs.backend,
        progress=progress,
        gain=inputs.coarse.gain,
        guide=inputs.coarse.guide,
    )
    coords = np.ascontiguousarray(crop_coords(s, origin, tile.outer))
    render_band = render_band_on(resolve_backend(inputs.backend))
    out = {
        "outer": np.array(tile.outer),
        "box": np.array(tile.box),
        # The vote reads one pixel beyond the solved box: the domain (with its halo) has it.
        "band": output_band(
            s,
            origin,
            tile.outer,
            pyr,
            inputs.out_shape,
            backend=inputs.backend,
            vote_sigma=inputs.vote_sigma,
        ),
        "coords": coords.astype(np.int32),
    }
    if pyr.albedo is not None:
        out["albedo"] = render_band(s, origin, tile.outer, pyr.albedo, sigma=inputs.vote_sigma)
    c = out["box"] - np.array([tile.outer[0], tile.outer[0], tile.outer[2], tile.outer[2]])
    core = out["band"][c[0] : c[1], c[2] : c[3]].astype(np.float64)
    # Sums for the region's variance matching (``band_gain``), done by the stitch step, over
    # the region itself (weight), not the margins around it.
    wc = (
        np.ones_like(core)
        if inputs.weight is None
        else weight_up(inputs.weight[0], inputs.weight[1], tile.box, inputs.weight[2]).astype(
            np.float64
        )
    )
    out["stats"] = np.array([wc.sum(), (wc * core).sum(), (wc * core * core).sum()])
    # The same per octave sub-band (``bandmatch.subband_stats``), taken over the outer box so
    # the core (the overlap inside it) sees no border: the region's sub-band gains.
    out["substats"] = subband_stats(out["band"], wc, core=tuple(int(v) for v in c))
    return out


def save_tile(path: str | os.PathLike, arrays: dict[str, np.ndarray], **meta: Any) -> Path:
    """Write a tile's result as ``.npz`` (atomically); ``meta`` values are stored as arrays."""
    extra = {f"meta_{k}": np.asarray(v) for k, v in meta.items()}
    packed = dict(arrays)
    if "coords" in packed:
        packed["coords"] = packed["coords"].astype(
            np.int16 if packed["coords"].max() < 32767 else np.int32
        )
    if "albedo" in packed:
        packed["albedo"] = packed["albedo"].astype(np.float16)
    return atomic_savez(path, **packed, **extra)


def load_tile(path: str | os.PathLike) -> dict[str, Any]:
    with np.load(path) as z:
        out = {k: z[k] for k in z.files}
    if "coords" in out:
        out["coords"] = out["coords"].astype(np.int32)
    if "albedo" in out:
        out["albedo"] = out["albedo"].astype(np.float32)
    return out


# --------------------------------------------------------------------------------------------
# Stitching


def _intersect(a, b):
    y0, y1, x0, x1 = max(a[0], b[0]), min(a[1], b[1]), max(a[2], b[2]), min(a[3], b[3])
    return (y0, y1, x0, x1) if y0 < y1 and x0 < x1 else None


def blend_items(
    items: Iterable[dict[str, Any]], box: tuple[int, int, int, int]
) -> dict[str, np.ndarray] | None:
    """Cross-fade tile results over ``box``: ``band`` and ``albedo`` by their ramps, ``coords``
    from the tile with the largest weight. Returns None where no tile covers the box."""
    h, w = box[1] - box[0], box[3] - box[2]
    acc = None
    for it in items:
        outer, core = tuple(int(v) for v in it["outer"]), tuple(int(v) for v in it["box"])
        sub = _intersect(outer, box)
        if sub is None:
            continue
        wgt = ramp(outer, core, sub)
        ys, xs = slice(sub[0] - box[0], sub[1] - box[0]), slice(sub[2] - box[2], sub[3] - box[2])
        ts = (
            slice(sub[0] - outer[0], sub[1] - outer[0]),
            slice(sub[2] - outer[2], sub[3] - outer[2]),
        )
        if acc is None:
            acc = {
                "weight": np.zeros((h, w), np.float32),
                "band": np.zeros((h, w), np.float32),
                "best": np.zeros((h, w), np.float32),
                "coords": np.full((h, w, 2), -1, np.int32),
            }
            if "albedo" in it:
                a = it["albedo"]
                acc["albedo"] = np.zeros((h, w) + a.shape[2:], np.float32)
        acc["weight"][ys, xs] += wgt
        acc["band"][ys, xs] += wgt * it["band"][ts]
        if "albedo" in acc and "albedo" in it:
            a = it["albedo"][ts]
            acc["albedo"][ys, xs] += (wgt if a.ndim == 2 else wgt[..., None]) * a
        better = wgt > acc["best"][ys, xs]
        acc["best"][ys, xs] = np.where(better, wgt, acc["best"][ys, xs])
        acc["coords"][ys, xs] = np.where(better[..., None], it["coords"][ts], acc["coords"][ys, xs])
    if acc is None:
        return None
    wsum = np.maximum(acc["weight"], 1e-12)
    acc["band"] /= wsum
    if "albedo" in acc:
        acc["albedo"] /= wsum if acc["albedo"].ndim == 2 else wsum[..., None]
    acc["covered"] = acc.pop("weight") > 1e-6
    acc.pop("best")
    return acc


class _ItemCache:
    def __init__(self, size: int = 16):
        self.size, self.data = size, OrderedDict()

    def get(self, path):
        key = str(path)
        if key in self.data:
            self.data.move_to_end(key)
            return self.data[key]
        val = load_tile(path)
        self.data[key] = val
        if len(self.data) > self.size:
            self.data.popitem(last=False)
        return val


def stitch_tiles(
    tile_files: Iterable[str | os.PathLike],
    out_dir: str | os.PathLike,
    *,
    out_shape: tuple[int, int],
    pixel_size_um: float,
    tile: int = 1024,
    compose: Callable[[tuple[int, int, int, int], list[dict[str, Any]]], dict[str, np.ndarray]]
    | None = None,
    outputs: dict[str, dict[str, Any]] | None = None,
    band_filters: dict[str, Callable[[np.ndarray], np.ndarray]] | None = None,
    progress=None,
) -> dict[str, Path]:
    """Stream tile results into tiled EXR files, one output tile at a time.

    Parameters
    ----------
    tile_files : ``.npz`` files of ``save_tile`` (each with ``outer`` and ``box``; a
        ``meta_group`` value, when present, groups tiles of one region).
    out_dir : folder of the EXR files.
    out_shape, pixel_size_um : the output map.
    tile : the stitch grid (multiple of 64); each step holds one grid tile of every map.
    compose : ``compose(box, groups) -> {name: array}`` maps the blended tile results of each
        group (``blend_items`` dicts with a ``group`` key) to the final maps of the box;
        default: ``{"displacement": band}`` of the single group.
    outputs : ``{name: {"nchannels", "kind", ...TiledExrWriter options}}``; default one
        displacement map.
    band_filters : ``{group: filter}``: a linear filter (reading at most ``BAND_MARGIN_PX -
        1`` pixels around a pixel, ``bandmatch.apply_subband_gains``) applied to the group's
        blended band before ``compose``. The band is blended over the grid tile grown by
        ``BAND_MARGIN_PX`` (within the map), filtered and cropped, so the result is the filter
        of the whole map's band.

    Returns
    -------
    ``{name: path}`` of the files written (renamed into place when all tiles are done).

    Notes
    -----
    Memory: one grid tile of each map plus the tile results that touch it (a small LRU cache).
    """
    check_tiling(tile)
    out_dir = Path(out_dir)
    files = [Path(f) for f in tile_files]
    index = []
    for f in files:
        with np.load(f) as z:
            outer = tuple(int(v) for v in z["outer"])
            group = str(z["meta_group"]) if "meta_group" in z.files else "0"
        index.append((outer, group, f))
    outputs = outputs or {"displacement": {"nchannels": 1, "kind": "displacement", "units": "um"}}
    compose = compose or _default_compose
    writers = {}
    try:
        for name, opt in outputs.items():
            opt = dict(opt)
            nch = opt.pop("nchannels")
            writers[name] = TiledExrWriter(
                out_dir / f"{name}.exr",
                out_shape[1],
                out_shape[0],
                nch,
                pixel_size_um=opt.pop("pixel_size_um", pixel_size_um),
                **opt,
            )
        cache = _ItemCache()
        grid = plan_tiles(out_shape, tile)
        band_filters = band_filters or {}
        for i, t in enumerate(grid):
            grown = grow_box(t.box, BAND_MARGIN_PX, out_shape) if band_filters else t.box
            groups: dict[str, list] = {}
            for outer, group, f in index:
                if _intersect(outer, t.box if group not in band_filters else grown) is not None:
                    groups.setdefault(group, []).append(cache.get(f))
            blended = []
            for g, items in groups.items():
                if g in band_filters:
                    b = blend_items(items, grown)
                    if b is not None:
                        b = _filtered_crop(b, band_filters[g], grown, t.box)
                else:
                    b = blend_items(items, t.box)
                if b is not None:
                    b["group"] = g
                    blended.append(b)
            maps = compose(t.box, blended)
            for name, wr in writers.items():
                wr.write_block(t.box[0], t.box[2], maps[name])
            if progress is not None:
                progress((i + 1) / len(grid), f"stitch tile {i + 1}/{len(grid)}")
        for wr in writers.values():
            wr.close()
    except BaseException:
        for wr in writers.values():
            wr.abort()
        raise
    return {name: out_dir / f"{name}.exr" for name in outputs}


def _filtered_crop(blended, filt, grown, box):
    """A group's blend over ``grown`` with its band filtered, cropped to ``box``; None where
    no tile covers ``box`` itself."""
    ys = slice(box[0] - grown[0], box[1] - grown[0])
    xs = slice(box[2] - grown[2], box[3] - grown[2])
    out = {}
    for k, v in blended.items():
        if k == "band":
            v = filt(v)
        out[k] = np.ascontiguousarray(v[ys, xs])
    return out if np.any(out["covered"]) else None


def _default_compose(box, groups):
    h, w = box[1] - box[0], box[3] - box[2]
    if not groups:
        return {"displacement": np.zeros((h, w), np.float32)}
    return {"displacement": groups[0]["band"]}


def halo_px(pyr: ExemplarPyramid, tile_levels: int = 1) -> int:
    """The halo (output pixels) a tile solves beyond its outer box."""
    plan = pyr.plan
    L = plan.n_levels
    total = 0
    for l in range(L - tile_levels, L):
        total += 4 * plan.passes[l] * max(plan.windows[l] // 2, 1) * 2 ** (L - 1 - l)
    return math.ceil(total)
