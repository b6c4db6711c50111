"""Windowed reading and streamed tiled writing of large OpenEXR maps (SPEC section 3).

A 16K float32 map is 1 GiB: nothing in the synthesis pipeline holds one whole. This module
reads a rectangle of a file without decoding the rest (``read_region``) and writes a tiled EXR
block by block (``TiledExrWriter``), with the same ``microgeo:*`` metadata as
``services.imageio.write_exr``. ``write_udim`` cuts a map into UDIM tiles
(``name.<UDIM>.exr``, tile = 1001 + u + 10 v).

OpenImageIO notes: ``read_scanlines`` and ``read_tiles`` return (H, W, C) arrays, and a 2-D
array handed to a writer is taken as one scanline of many channels, so every array passed to
OpenImageIO here is (H, W, C). ``read_tiles`` needs tile-aligned bounds (or the image edge):
the reader widens the request to whole tiles and slices.
"""

from __future__ import annotations

import logging
import os
import tempfile
from collections.abc import Sequence
from pathlib import Path
from typing import Any, Self

import numpy as np
import OpenImageIO as oiio

from services.errors import ImageFileError
from services.imageio import KINDS, _default_channels, set_map_attributes

log = logging.getLogger(__name__)

__all__ = ["TiledExrWriter", "image_info", "read_region", "udim_number", "write_udim"]

_LOSSLESS = {"zip", "zips", "piz", "none"}


def _open(path: Path):
    if not path.exists():
        raise ImageFileError(path, "no such file")
    inp = oiio.ImageInput.open(str(path))
    if inp is None:
        raise ImageFileError(path, f"not a readable image ({oiio.geterror().strip() or 'unknown'})")
    return inp


def image_info(path: str | os.PathLike) -> dict[str, Any]:
    """Header of an image without reading its pixels.

    Returns
    -------
    dict with ``width``, ``height``, ``nchannels``, ``channels`` (names), ``kind``
    (``microgeo:kind`` or None), ``pixel_size_um`` (or None), ``units``, ``source``,
    ``tiled``, ``tile_width``, ``tile_height`` and ``format`` (e.g. ``"float"``, ``"half"``).
    """
    path = Path(path)
    inp = _open(path)
    try:
        spec = inp.spec()
    finally:
        inp.close()
    pitch = spec.getattribute("microgeo:pixel_size_um")
    return {
        "width": int(spec.width),
        "height": int(spec.height),
        "nchannels": int(spec.nchannels),
        "channels": tuple(spec.channelnames),
        "kind": spec.get_string_attribute("microgeo:kind") or None,
        "pixel_size_um": float(pitch) if pitch is not None else None,
        "units": spec.get_string_attribute("microgeo:units") or None,
        "source": spec.get_string_attribute("microgeo:source") or None,
        "tiled": spec.tile_width > 0,
        "tile_width": int(spec.tile_width),
        "tile_height": int(spec.tile_height),
        "format": str(spec.format),
    }


def _channel_indices(spec, channels) -> list[int]:
    names = list(spec.channelnames)
    if channels is None:
        return list(range(spec.nchannels))
    if isinstance(channels, (int, str)):
        channels = [channels]
    out = []
    for c in channels:
        if isinstance(c, str):
            if c not in names:
                raise ValueError(f"channels: {c!r} not in {names}")
            out.append(names.index(c))
        else:
            if not 0 <= int(c) < spec.nchannels:
                raise ValueError(f"channels: index {c} out of range 0..{spec.nchannels - 1}")
            out.append(int(c))
    return out


def read_region(
    path: str | os.PathLike,
    y0: int,
    y1: int,
    x0: int,
    x1: int,
    *,
    channels: int | str | Sequence[int | str] | None = None,
) -> np.ndarray:
    """Read the rectangle rows ``y0:y1``, columns ``x0:x1`` of an image as float32.

    Parameters
    ----------
    path : image file (EXR, scanline or tiled; any format OpenImageIO reads).
    y0, y1, x0, x1 : half-open bounds, clipped to nothing: they must lie inside the image.
    channels : channel indices or names to return (default: all).

    Returns
    -------
    (h, w) float32 for one channel, else (h, w, c).

    Notes
    -----
    Only the scanlines (or the tiles) that intersect the rectangle are decoded, so the cost is
    proportional to ``(y1 - y0) * width`` for scanline files and to the rectangle's area,
    rounded out to whole tiles, for tiled files.

    Examples
    --------
    >>> patch = read_region("displacement.exr", 0, 256, 1024, 1280)  # doctest: +SKIP
    """
    path = Path(path)
    inp = _open(path)
    try:
        spec = inp.spec()
        w, h = spec.width, spec.height
        if not (0 <= y0 < y1 <= h and 0 <= x0 < x1 <= w):
            raise ValueError(f"region y {y0}:{y1}, x {x0}:{x1} outside the {h}x{w} image {path}")
        idx = _channel_indices(spec, channels)
        cb, ce = min(idx), max(idx) + 1
        if spec.tile_width > 0:
            tw, th = spec.tile_width, spec.tile_height
            ry0, rx0 = (y0 // th) * th, (x0 // tw) * tw
            ry1, rx1 = min(-(-y1 // th) * th, h), min(-(-x1 // tw) * tw, w)
            px = inp.read_tiles(
                0, 0, spec.x + rx0, spec.x + rx1, spec.y + ry0, spec.y + ry1, 0, 1, cb, ce, "float"
            )
        else:
            ry0, rx0, ry1 = y0, 0, y1
            px = inp.read_scanlines(0, 0, spec.y + y0, spec.y + y1, 0, cb, ce, "float")
        if px is None:
            raise ImageFileError(path, f"truncated or corrupt ({inp.geterror().strip()})")
    finally:
        inp.close()
    px = np.asarray(px, dtype=np.float32).reshape(ry1 - ry0, -1, ce - cb)
    px = px[y0 - ry0 : y1 - ry0, x0 - rx0 : x1 - rx0, [i - cb for i in idx]]
    return np.ascontiguousarray(px[:, :, 0] if len(idx) == 1 else px)


class TiledExrWriter:
    """Stream a tiled OpenEXR map to disk block by block; atomic on ``close``.

    Parameters
    ----------
    path : destination; written as a temporary file in the same folder, renamed on close.
    width, height, nchannels : image size.
    kind : ``microgeo:kind`` (one of ``services.imageio.KINDS``).
    pixel_size_um : pixel pitch (``microgeo:pixel_size_um``), required except for renders.
    units, source : ``microgeo:units`` and ``microgeo:source``.
    half : store as half float (not for displacement, normal or source maps).
    tile : EXR tile size in pixels.
    compression : ``zip`` or ``piz`` (lossless only).
    channels : channel names (default after the kind, e.g. ``Y`` or ``R,G,B``).

    Notes
    -----
    ``write_block(y0, x0, block)`` takes a block whose top-left corner lies on the tile grid;
    its size is free. Pixels of partly covered tiles wait in a buffer of tile rows until their
    tile is complete, then the tile is written; memory is bounded by the tile rows still open
    (about ``tile * width * nchannels * 4`` bytes each). Tiles are written in random-Y line
    order so any block order is accepted without OpenEXR holding the image. ``close`` refuses
    an image with tiles never written, so a half-written map can't be mistaken for a finished
    one; ``abort`` (or an exception inside ``with``) removes the temporary file.

    Examples
    --------
    >>> with TiledExrWriter("d.exr", 256, 256, 1, kind="displacement",
    ...                     pixel_size_um=15.0) as w:                       # doctest: +SKIP
    ...     w.write_block(0, 0, np.zeros((256, 256), np.float32))
    """

    def __init__(
        self,
        path: str | os.PathLike,
        width: int,
        height: int,
        nchannels: int,
        *,
        kind: str,
        pixel_size_um: float | None,
        units: str | None = None,
        source: str | None = None,
        half: bool = False,
        tile: int = 64,
        compression: str = "zip",
        channels: Sequence[str] | None = None,
        extra: dict[str, Any] | None = None,
    ) -> None:
        if kind not in KINDS:
            raise ValueError(f"kind must be one of {KINDS}, got {kind!r}")
        if compression.split(":")[0] not in _LOSSLESS:
            raise ValueError(f"compression must be lossless (zip or piz), got {compression!r}")
        if half and kind in ("displacement", "normal", "source_map"):
            raise ValueError(f"{kind} maps are stored as float32, not half")
        if kind not in ("image", "render") and (pixel_size_um is None or not pixel_size_um > 0):
            raise ValueError(f"pixel_size_um must be a positive number for a {kind} map")
        if width <= 0 or height <= 0 or nchannels <= 0:
            raise ValueError(
                f"width, height, nchannels must be positive, got {width}, {height}, {nchannels}"
            )
        if tile <= 0 or tile % 16:
            raise ValueError(f"tile must be a positive multiple of 16, got {tile}")
        self.path = Path(path)
        self.width, self.height, self.nchannels, self.tile = (
            int(width),
            int(height),
            int(nchannels),
            int(tile),
        )
        chans = tuple(channels) if channels else _default_channels(kind, nchannels)
        if len(chans) != nchannels:
            raise ValueError(f"channels {chans} do not match nchannels={nchannels}")
        spec = oiio.ImageSpec(
            self.width, self.height, self.nchannels, oiio.HALF if half else oiio.FLOAT
        )
        spec.channelnames = chans
        spec.tile_width = spec.tile_height = self.tile
        spec.attribute("compression", compression)
        spec.attribute("openexr:lineOrder", "randomY")
        set_map_attributes(spec, kind=kind, pixel_size_um=pixel_size_um, units=units,
                           source=source, extra=extra)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        fd, self._tmp = tempfile.mkstemp(
            prefix=f".{self.path.name}.", suffix=".exr", dir=self.path.parent
        )
        os.close(fd)
        os.chmod(self._tmp, 0o644)  # mkstemp makes 0600; maps are shared with other users
        self._out = oiio.ImageOutput.create(self._tmp)
        if self._out is None or not self._out.open(self._tmp, spec):
            err = oiio.geterror()
            os.unlink(self._tmp)
            raise OSError(f"{self.path}: cannot open for writing: {err}")
        self._ntx = -(-self.width // self.tile)
        self._nty = -(-self.height // self.tile)
        self._bands: dict[int, np.ndarray] = {}  # tile row -> (th, width, nch) buffer
        self._covered = np.zeros((self._nty, self._ntx), np.int64)  # pixels received per tile
        self._written = np.zeros((self._nty, self._ntx), bool)
        self._closed = False

    def _tile_area(self, ty: int, tx: int) -> int:
        th = min(self.tile, self.height - ty * self.tile)
        tw = min(self.tile, self.width - tx * self.tile)
        return th * tw

    def write_block(self, y0: int, x0: int, block: np.ndarray) -> None:
        """Write ``block`` ((h, w) or (h, w, c), finite) with its top-left pixel at (y0, x0).

        ``y0`` and ``x0`` must be multiples of ``tile``; blocks must not overlap.
        """
        if self._closed:
            raise ValueError(f"{self.path}: writer is closed")
        arr = np.asarray(block, dtype=np.float32)
        if arr.ndim == 2:
            arr = arr[:, :, None]
        if arr.ndim != 3 or arr.shape[2] != self.nchannels:
            raise ValueError(f"block must be (h, w, {self.nchannels}), got shape {np.shape(block)}")
        h, w = arr.shape[:2]
        if y0 % self.tile or x0 % self.tile:
            raise ValueError(f"block corner ({y0}, {x0}) is not on the {self.tile}-pixel tile grid")
        if y0 < 0 or x0 < 0 or y0 + h > self.height or x0 + w > self.width or h == 0 or w == 0:
            raise ValueError(
                f"block {h}x{w} at ({y0}, {x0}) outside the {self.height}x{self.width} image"
            )
        if not np.all(np.isfinite(arr)):
            raise ValueError(f"{self.path}: block at ({y0}, {x0}) contains NaN or Inf")
        t = self.tile
        for ty in range(y0 // t, -(-(y0 + h) // t)):
            by0, by1 = max(y0, ty * t), min(y0 + h, (ty + 1) * t)
            band = self._bands.get(ty)
            if band is None:
                band = self._bands[ty] = np.zeros(
                    (min(t, self.height - ty * t), self.width, self.nchannels), np.float32
                )
            band[by0 - ty * t : by1 - ty * t, x0 : x0 + w] = arr[by0 - y0 : by1 - y0]
            for tx in range(x0 // t, -(-(x0 + w) // t)):
                bx0, bx1 = max(x0, tx * t), min(x0 + w, (tx + 1) * t)
                self._covered[ty, tx] += (by1 - by0) * (bx1 - bx0)
            self._flush_band(ty)

    def _flush_band(self, ty: int) -> None:
        t = self.tile
        band = self._bands[ty]
        ready = np.array(
            [
                (not self._written[ty, tx]) and self._covered[ty, tx] >= self._tile_area(ty, tx)
                for tx in range(self._ntx)
            ]
        )
        tx = 0
        while tx < self._ntx:
            if not ready[tx]:
                tx += 1
                continue
            run_end = tx
            while run_end < self._ntx and ready[run_end]:
                run_end += 1
            xb, xe = tx * t, min(run_end * t, self.width)
            yb, ye = ty * t, ty * t + band.shape[0]
            if not self._out.write_tiles(
                xb, xe, yb, ye, 0, 1, np.ascontiguousarray(band[:, xb:xe])
            ):
                raise OSError(f"{self.path}: write_tiles failed: {self._out.geterror()}")
            self._written[ty, tx:run_end] = True
            tx = run_end
        if self._written[ty].all():
            del self._bands[ty]

    def missing_tiles(self) -> int:
        """How many tiles are not yet complete."""
        return int(np.count_nonzero(~self._written))

    def abort(self) -> None:
        """Stop writing and remove the temporary file; the destination is left untouched."""
        if self._closed:
            return
        self._closed = True
        try:
            self._out.close()
        finally:
            if os.path.exists(self._tmp):
                os.unlink(self._tmp)

    def close(self) -> Path:
        """Finish the file and rename it into place; refuses an incomplete image."""
        if self._closed:
            return self.path
        missing = self.missing_tiles()
        if missing:
            self.abort()
            raise ValueError(f"{self.path}: {missing} of {self._written.size} tiles never written")
        self._closed = True
        ok = self._out.close()
        if ok is False:
            os.unlink(self._tmp)
            raise OSError(f"{self.path}: close failed: {self._out.geterror()}")
        os.replace(self._tmp, self.path)
        return self.path

    def __enter__(self) -> Self:
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is not None:
            self.abort()
        else:
            self.close()


def udim_number(u: int, v: int) -> int:
    """UDIM tile number of tile column ``u`` (0..9) and row ``v`` (0 = bottom of UV space)."""
    if not 0 <= u < 10 or v < 0:
        raise ValueError(f"UDIM u must be 0..9 and v >= 0, got u={u}, v={v}")
    return 1001 + u + 10 * v


def write_udim(
    path_pattern: str | os.PathLike,
    src: str | os.PathLike,
    *,
    udim_size: int = 4096,
    tile: int = 64,
    compression: str = "zip",
) -> list[Path]:
    """Cut a map into UDIM tiles ``name.<UDIM>.exr`` (tile = 1001 + u + 10 v).

    Parameters
    ----------
    path_pattern : destination with the literal ``<UDIM>``, e.g. ``out/displacement.<UDIM>.exr``.
    src : the (tiled) map to cut; read one UDIM tile at a time.
    udim_size : pixels per UDIM tile side; the map's width and height must be multiples of it.

    Returns
    -------
    The files written. Image row 0 is the top of UV space, so the top row of tiles has the
    largest v. Metadata (``microgeo:*``) is copied from ``src``.
    """
    pattern = str(path_pattern)
    if "<UDIM>" not in pattern:
        raise ValueError(f"path_pattern must contain <UDIM>, got {pattern!r}")
    info = image_info(src)
    w, h = info["width"], info["height"]
    if w % udim_size or h % udim_size:
        raise ValueError(f"map {w}x{h} is not a whole number of {udim_size}-pixel UDIM tiles")
    nu, nv = w // udim_size, h // udim_size
    if nu > 10:
        raise ValueError(f"a UDIM row holds 10 tiles, the map needs {nu}")
    kind = info["kind"] or "image"
    written = []
    for row in range(nv):
        for u in range(nu):
            v = nv - 1 - row
            dest = Path(pattern.replace("<UDIM>", str(udim_number(u, v))))
            with TiledExrWriter(
                dest,
                udim_size,
                udim_size,
                info["nchannels"],
                kind=kind,
                pixel_size_um=info["pixel_size_um"],
                units=info["units"],
                source=info["source"],
                half=info["format"] == "half",
                tile=tile,
                compression=compression,
                channels=info["channels"],
            ) as wr:
                step = max(tile, (1 << 22) // (udim_size * info["nchannels"]) // tile * tile)
                for y in range(0, udim_size, step):
                    y1 = min(udim_size, y + step)
                    blk = read_region(
                        src,
                        row * udim_size + y,
                        row * udim_size + y1,
                        u * udim_size,
                        (u + 1) * udim_size,
                    )
                    wr.write_block(y, 0, blk)
            written.append(dest)
    return written
