"""Finishing a planned face: stitch, normals, previews, UDIMs and the report (SPEC 6, 8).

``finish_face`` streams the work items into the output maps one output tile at a time
(``tiles.stitch_tiles``, each box composed by ``compose.Composer``) after the variance
matching of each region (``_region_gains``: the tiles' core sums, or per octave sub-band),
then writes the normals from the displacement (``_normals_pass``), the previews, optional
UDIM tiles and ``report.json`` (``report``). Outputs are written in a temporary folder renamed
at the end, so a folder is complete or absent.
"""

from __future__ import annotations

import functools
import math
import os
import shutil
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

from services.errors import InvalidInput
from services.exr_tiles import TiledExrWriter, read_region, write_udim
from services.preview import write_previews
from services.surfaces import central_slopes, normals_from_slopes, pad_border
from services.synthesis import tiles as _tiles
from services.synthesis.bandmatch import apply_subband_gains, subband_gains
from services.synthesis.face.compose import Composer
from services.synthesis.face.plan import item_path, load_plan, write_json
from services.synthesis.face.report import face_report, region_reports

__all__ = ["finish_face"]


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
        source = _provenance(plan)
        comp = Composer(work, plan, plan["exemplars"])
        files = [item_path(work, it["index"]) for it in plan["items"]]
        band_filters = _variance_matching(comp, files, plan)
        prev = _Previews(out_shape, comp.preview_factor)

        def compose(box, groups):
            maps = comp(box, groups)
            prev.add(box, maps)
            return maps

        t = time.perf_counter()
        st = stitch_tile or plan["tile"]
        _tiles.stitch_tiles(
            files,
            tmp,
            out_shape=out_shape,
            pixel_size_um=po,
            tile=st,
            compose=compose,
            outputs=_output_specs(source, extra),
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
        write_previews(
            dict(prev.maps),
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
        rep = face_report(plan)
        if report:
            t = time.perf_counter()
            rep["regions"] = region_reports(work, plan, tmp)
            timings["report_s"] = time.perf_counter() - t
        rep["timings_s"] = {k: round(v, 3) for k, v in timings.items()}
        write_json(tmp / "report.json", rep)
        if out_dir.exists():
            shutil.rmtree(out_dir)
        os.replace(tmp, out_dir)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return rep


def _provenance(plan: dict) -> str:
    """The outputs' ``source`` words: the scan and the exemplars, with their sha256."""
    return (
        f"microgeo synthesis; scan: {plan['meso_source'] or 'array'}"
        + (f" sha256:{plan['meso_sha256']}" if plan.get("meso_sha256") else "")
        + "; "
        + ", ".join(
            f"{k}: {e['displacement']} sha256:{e.get('sha256', '?')}"
            for k, e in plan["exemplars"].items()
        )
    )


def _output_specs(source: str, extra: dict) -> dict[str, dict]:
    """The stitched maps and their EXR headers."""
    return {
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


class _Previews:
    """Box-averaged copies of the displacement and specular albedo, filled box by box."""

    def __init__(self, out_shape, f: int) -> None:
        self.f = f
        disp = np.zeros((-(-out_shape[0] // f), -(-out_shape[1] // f)), np.float32)
        self.maps = {"displacement": disp, "specular_albedo": np.zeros_like(disp)}

    def add(self, box, maps) -> None:
        f = self.f
        y0, x0 = box[0] // f, box[2] // f
        for k, pv in self.maps.items():
            m = maps[k]
            hh, ww = m.shape[0] // f, m.shape[1] // f
            if hh and ww:
                pv[y0 : y0 + hh, x0 : x0 + ww] = (
                    m[: hh * f, : ww * f].reshape(hh, f, ww, f).mean(axis=(1, 3))
                )


def _variance_matching(comp: Composer, files, plan: dict) -> dict[str, Any]:
    """Set the composer's per-region gains; returns the per-group band filters of the
    sub-band gains (which replace the scalar gain: ``stitch_tiles`` filters the band)."""
    band_filters = {}
    if plan.get("match_std", True):
        comp.gains = _region_gains(files, plan)
        for c in plan["components"]:
            if c.get("subband_gains") is not None:
                band_filters[str(c["index"])] = functools.partial(
                    apply_subband_gains, gains=tuple(c["subband_gains"])
                )
                comp.gains[c["index"]] = 1.0
    return band_filters


def _region_gains(files, plan) -> dict[int, float]:
    """Variance matching per region component: the exemplar band's std over the synthesized
    band's, from the tiles' core sums (``tiles.synthesize_tile``), limited to [0.5, 2]. With
    ``band_match="subbands"`` also the per-sub-band gains (``bandmatch.subband_gains``) from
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


def _normals_pass(disp_path: Path, out_path: Path, shape, pitch, tile, extra, source):
    """Unit normals of the displacement by central differences, streamed band by band."""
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
            zpad = pad_border(band, (pad_top, pad_bot, 1, 1), "edge")
            dzdx, dzdy = central_slopes(zpad, 1, pitch, divide=True)  # +y is up (towards row 0)
            n = normals_from_slopes(dzdx, dzdy, divide=True)
            for x in range(0, w, tile):
                wr.write_block(y, x, n[:, x : x + tile].astype(np.float32))
