"""``synthesize_face``: the whole face on one machine, the three steps a queue spreads out.

``plan_face`` (``plan``), every ``run_face_tile`` (``tile``) in turn, then ``finish_face``
(``finish``), in a work folder (a temporary one unless given); progress is split 15 / 65 / 20 %.
"""

from __future__ import annotations

import os
import shutil
import tempfile
import time
from pathlib import Path
from typing import Any

from services.progress import scaled
from services.synthesis.face.finish import finish_face
from services.synthesis.face.inputs import validate_inputs
from services.synthesis.face.plan import plan_face, write_json
from services.synthesis.face.tile import run_face_tile
from services.synthesis.params import SynthesisParams

__all__ = ["synthesize_face"]


def synthesize_face(
    meso_path_or_array,
    mask,
    exemplars: dict[str, Any],
    *,
    out_dir: str | os.PathLike,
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
    texel_aspect: dict[str, float] | None = None,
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
    params : ``SynthesisParams`` fields (alpha, kappa, scale, seed, ...); the others keep
        their defaults, which live there alone.
    tile, overlap : output tiles of the work items and their cross-fade.
    feather_um : width of the seams between regions (default 4 scan pixels).
    backend : ``auto`` (OpenCL where a device exists), ``opencl`` or ``numpy``.
    work_dir : where the plan and tile results go (default: a temporary folder, removed).
    texel_aspect : region -> the surface length of a texel step along x over that along y
        (``services.scan_mesh.region_texel_aspect``): each exemplar is synthesized on its
        region's texels (``services.synthesis.texels``); None: square texels.

    Examples
    --------
    >>> rep = synthesize_face("scan.exr", "mask.png", {"forehead": "ex/forehead"},
    ...                       out_dir="out")                                   # doctest: +SKIP
    """
    prm = SynthesisParams(**params)
    t0 = time.perf_counter()
    inputs = validate_inputs(
        meso_path_or_array,
        mask,
        exemplars,
        meso_pitch_um=meso_pitch_um,
        params=prm,
        specular_albedo=specular_albedo,
        extra=extra,
        texel_aspect=texel_aspect,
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
        write_json(work / "plan.json", plan)
        rep = finish_face(work, out_dir, udim=udim, progress=scaled(progress, 0.8, 1.0))
    finally:
        if own_work and not keep_work:
            shutil.rmtree(work, ignore_errors=True)
    rep["total_s"] = round(time.perf_counter() - t0, 3)
    write_json(Path(out_dir) / "report.json", rep)
    return rep
