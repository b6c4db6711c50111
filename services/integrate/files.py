"""EXR to EXR, streamed: the bounded-memory path for maps up to 16K and beyond.

:func:`integrate_file` reads the normal map twice through ``services.exr_tiles.read_region``
(strips for the coarse level, then one window at a time) and writes finished rows with
``TiledExrWriter`` (tiled above 4K, written atomically), so memory is bounded by the coarse
grid, a few windows and one band of rows, not by the map (0.83 GiB for the whole process at
8K; docs/integration.md).
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from services.integrate.checks import _check_mask, _check_pitch, _check_shape2, _check_tile
from services.integrate.driver import _run
from services.integrate.perspective import _check_intrinsics
from services.integrate.sources import _NormalSource
from services.progress import Progress


def _read_mask_file(path, shape) -> np.ndarray:
    import OpenImageIO as oiio

    from services.errors import ImageFileError

    path = Path(path)
    if not path.exists():
        raise ImageFileError(path, "no such file")
    inp = oiio.ImageInput.open(str(path))
    if inp is None:
        raise ImageFileError(path, f"not a readable image ({oiio.geterror().strip()})")
    try:
        spec = inp.spec()
        px = inp.read_image(0, 0, 0, 1, "uint8")
        if px is None:
            raise ImageFileError(path, f"truncated or corrupt ({inp.geterror().strip()})")
    finally:
        inp.close()
    m = np.asarray(px).reshape(spec.height, spec.width)
    if m.shape != tuple(shape):
        raise ValueError(f"mask {path} is {m.shape[0]}x{m.shape[1]}, the normals are {shape[0]}x{shape[1]}")
    return m


def integrate_file(
    normals_exr: str | os.PathLike,
    out_exr: str | os.PathLike,
    *,
    mask: str | os.PathLike | np.ndarray | None = None,
    intrinsics: np.ndarray | None = None,
    progress: Progress | None = None,
    tile: int = 2048,
    source: str | None = None,
) -> Path:
    """Integrate a normal-map EXR into a displacement EXR, streaming both in windows.

    Parameters
    ----------
    normals_exr : path
        A ``normal`` map (SPEC section 3: R, G, B = x, y, z, float32, with
        ``microgeo:pixel_size_um``), scanline or tiled.
    out_exr : path
        Destination: kind ``displacement``, channel ``Y``, units ``um`` (``relative`` for a
        perspective depth), the input's pitch; tiled above 4K; written atomically.
    mask : path to an 8-bit mask or label PNG (nonzero inside) or an (H, W) array, optional
    intrinsics, progress, tile
        As for :func:`integrate_normals`.
    source : str, optional
        ``microgeo:source`` provenance to record.

    Returns
    -------
    The output path.

    Notes
    -----
    Reads the input twice (a strip pass for the coarse level, then one window at a time)
    and writes rows as soon as their windows are blended, so memory is bounded by a few
    windows and one band of rows whatever the map size (about 1 GiB at tile 2048, 16K).
    """
    from services.exr_tiles import TiledExrWriter, image_info, read_region
    from services.imageio import TILE_THRESHOLD, write_exr

    normals_exr, out_exr = Path(normals_exr), Path(out_exr)
    info = image_info(normals_exr)
    H, W = info["height"], info["width"]
    if info["nchannels"] != 3:
        raise ValueError(f"normals_exr: {normals_exr} has {info['nchannels']} channels, expected 3 (R, G, B)")
    if info["kind"] not in (None, "normal"):
        raise ValueError(f"normals_exr: {normals_exr} is a {info['kind']} map, expected normal")
    if info["pixel_size_um"] is None:
        raise ValueError(f"normals_exr: {normals_exr} has no microgeo:pixel_size_um (pixel pitch)")
    _check_shape2((H, W), "normals_exr")
    pitch = _check_pitch(info["pixel_size_um"])
    if mask is not None and not isinstance(mask, np.ndarray):
        mask = _read_mask_file(mask, (H, W))
    msk = _check_mask(mask, (H, W))
    K = _check_intrinsics(intrinsics)
    tile = _check_tile(tile)
    units = "relative" if K is not None else "um"
    src = _NormalSource(lambda y0, y1, x0, x1: read_region(normals_exr, y0, y1, x0, x1), (H, W),
                        np.float32, msk, pitch, K, name=f"normals_exr {normals_exr.name}")
    meta = {"kind": "displacement", "pixel_size_um": pitch, "units": units, "source": source}
    if max(H, W) <= TILE_THRESHOLD:
        out = np.empty((H, W), np.float32)

        def sink(y0, rows):
            out[y0:y0 + rows.shape[0]] = rows

        _run(src, sink, tile, progress)
        return write_exr(out_exr, out, **meta)

    writer = TiledExrWriter(out_exr, W, H, 1, **meta)
    pending: list[np.ndarray] = []
    state = {"y": 0}
    t = writer.tile

    def sink(y0, rows):
        pending.append(rows)
        buf = np.concatenate(pending) if len(pending) > 1 else pending[0]
        n = buf.shape[0] if y0 + rows.shape[0] == H else buf.shape[0] // t * t
        if n:
            writer.write_block(state["y"], 0, buf[:n])
            state["y"] += n
        pending[:] = [buf[n:]] if n < buf.shape[0] else []

    try:
        _run(src, sink, tile, progress)
    except BaseException:
        writer.abort()
        raise
    return writer.close()
