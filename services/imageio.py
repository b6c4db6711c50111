"""Image I/O through OpenImageIO (SPEC section 3).

Maps are OpenEXR: float32 heights and normals, half allowed for albedo, lossless compression
(ZIP or PIZ) only, tiled above 4K, with ``microgeo:*`` metadata. Previews are 8-bit sRGB PNG or
JPEG; 16-bit PNG is read for photographs. Every array is row-major, row 0 at the top, shape
(H, W, C); single-channel maps are returned as (H, W).

OpenImageIO treats a 2-D array as one scanline row of many channels, so 2-D input is always
reshaped to (H, W, 1) before writing.
"""

from __future__ import annotations

import os
import tempfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Self

import numpy as np
import OpenImageIO as oiio

from services.errors import ImageFileError

KINDS = (
    "displacement",
    "normal",
    "specular_albedo",
    "diffuse_albedo",
    "single_scatter_albedo",
    "mask",
    "render",
    "source_map",
    "image",
)
CHANNELS = {"displacement": ("Y",), "normal": ("R", "G", "B"), "source_map": ("X", "Y")}
#: ``oiio:ColorSpace`` of each kind: reflectances and renders are scene-linear Rec.709 (a
#: caller may say ``lin_ap1_scene`` through ``extra``), everything else is data, which a
#: colour-managed tool must not convert. ``image`` (camera frames) carries none.
COLORSPACES = {
    "specular_albedo": "lin_rec709_scene",
    "diffuse_albedo": "lin_rec709_scene",
    "single_scatter_albedo": "lin_rec709_scene",
    "render": "lin_rec709_scene",
    "displacement": "data",
    "normal": "data",
    "mask": "data",
    "source_map": "data",
}
_LOSSLESS = {"zip", "zips", "piz", "none"}
TILE_THRESHOLD = 4096
TILE_SIZE = 64
#: The largest image ``read_image`` decodes whole, checked from the header before any pixel is
#: read (a 16K map: 16384^2). Callers at a trust boundary pass a tighter ``max_pixels``.
MAX_DECODE_PIXELS = 16384 * 16384
# OpenImageIO's own guard against absurd headers (its default is most of the machine's memory).
oiio.attribute("limits:imagesize_MB", 8192)


@dataclass
class Image:
    """Pixels with the metadata of SPEC section 3."""

    pixels: np.ndarray
    kind: str = "image"
    pixel_size_um: float | None = None
    units: str | None = None
    source: str | None = None
    channels: tuple[str, ...] = ()
    extra: dict[str, Any] = field(default_factory=dict)

    @property
    def shape(self) -> tuple[int, int]:
        return self.pixels.shape[:2]


def _as_hwc(pixels: np.ndarray) -> np.ndarray:
    if pixels.ndim == 2:
        return pixels[:, :, None]
    if pixels.ndim == 3:
        return pixels
    raise ValueError(f"pixels must be (H, W) or (H, W, C), got shape {pixels.shape}")


def _default_channels(kind: str, nch: int) -> tuple[str, ...]:
    if kind in CHANNELS and len(CHANNELS[kind]) == nch:
        return CHANNELS[kind]
    return {1: ("Y",), 2: ("X", "Y"), 3: ("R", "G", "B"), 4: ("R", "G", "B", "A")}.get(
        nch, tuple(f"C{i}" for i in range(nch))
    )


def set_map_attributes(spec, *, kind: str, pixel_size_um: float | None = None, units: str | None = None,
                       source: str | None = None, extra: dict[str, Any] | None = None) -> None:
    """The metadata block of every map microgeo writes (SPEC section 6), on an OIIO ImageSpec.

    ``oiio:ColorSpace`` follows the kind (``COLORSPACES``). A fixed ``DateTime`` (OpenEXR's
    ``capDate``) keeps files byte-identical for identical
    inputs, so a re-run task stores the same content address (idempotence); provenance lives in
    ``microgeo:source`` instead. ``extra`` attributes are written in sorted key order.
    """
    spec.attribute("microgeo:kind", kind)
    if pixel_size_um is not None:
        spec.attribute("microgeo:pixel_size_um", float(pixel_size_um))
    if units:
        spec.attribute("microgeo:units", units)
    if source:
        spec.attribute("microgeo:source", source)
    spec.attribute("DateTime", "1970:01:01 00:00:00")
    if kind in COLORSPACES:
        spec.attribute("oiio:ColorSpace", COLORSPACES[kind])
    for key, value in sorted((extra or {}).items()):
        spec.attribute(key, value if isinstance(value, (int, float)) else str(value))


def write_exr(
    path: str | os.PathLike,
    pixels: np.ndarray,
    *,
    kind: str,
    pixel_size_um: float | None,
    units: str | None = None,
    source: str | None = None,
    half: bool = False,
    compression: str = "zip",
    tiled: bool | None = None,
    channels: tuple[str, ...] | None = None,
    extra: dict[str, Any] | None = None,
) -> Path:
    """Write a map as OpenEXR, atomically (temporary file in the same folder, then rename).

    Parameters
    ----------
    pixels : (H, W) or (H, W, C) array; must be finite.
    kind : one of ``KINDS`` (``microgeo:kind``).
    pixel_size_um : pixel pitch in micrometres (``microgeo:pixel_size_um``); required for maps.
    half : store as half float (albedo and renders only; heights and normals stay float32).
    compression : ``zip`` or ``piz`` (lossless only).
    tiled : tile the file; default: when either side is above 4K.
    """
    path = Path(path)
    if kind not in KINDS:
        raise ValueError(f"kind must be one of {KINDS}, got {kind!r}")
    if compression.split(":")[0] not in _LOSSLESS:
        raise ValueError(f"compression must be lossless (zip or piz), got {compression!r}")
    if half and kind in ("displacement", "normal", "source_map"):
        raise ValueError(f"{kind} maps are stored as float32, not half")
    if kind != "image" and kind != "render" and (pixel_size_um is None or not pixel_size_um > 0):
        raise ValueError(f"pixel_size_um must be a positive number for a {kind} map")
    arr = _as_hwc(np.asarray(pixels))
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{path}: pixels contain NaN or Inf")
    h, w, nch = arr.shape
    chans = tuple(channels) if channels else _default_channels(kind, nch)
    if len(chans) != nch:
        raise ValueError(f"channels {chans} do not match {nch} channels of pixels")
    spec = oiio.ImageSpec(w, h, nch, oiio.HALF if half else oiio.FLOAT)
    spec.channelnames = chans
    spec.attribute("compression", compression)
    if tiled is None:
        tiled = max(h, w) > TILE_THRESHOLD
    if tiled:
        spec.tile_width = TILE_SIZE
        spec.tile_height = TILE_SIZE
    set_map_attributes(spec, kind=kind, pixel_size_um=pixel_size_um, units=units, source=source,
                       extra=extra)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".exr", dir=path.parent)
    os.close(fd)
    os.chmod(tmp, 0o644)  # mkstemp makes 0600; maps are shared with other users and containers
    try:
        out = oiio.ImageOutput.create(tmp)
        if out is None or not out.open(tmp, spec):
            raise OSError(f"{path}: cannot open for writing: {oiio.geterror()}")
        ok = out.write_image(np.ascontiguousarray(arr, dtype=np.float32))
        err = out.geterror()
        out.close()
        if not ok:
            raise OSError(f"{path}: write failed: {err}")
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise
    return path


def _open(path: Path):
    if not path.exists():
        raise ImageFileError(path, "no such file")
    if path.stat().st_size == 0:
        raise ImageFileError(path, "file is empty")
    inp = oiio.ImageInput.open(str(path))
    if inp is None:
        raise ImageFileError(path, f"not a readable image ({oiio.geterror().strip() or 'unknown format'})")
    return inp


def read_image(
    path: str | os.PathLike,
    *,
    kind: str | None = None,
    channels: int | tuple[int, ...] | None = None,
    require_pixel_size: bool = False,
    finite: bool = True,
    max_pixels: int | None = None,
) -> Image:
    """Read any image OpenImageIO knows; EXR metadata is returned in the ``Image``.

    Parameters
    ----------
    kind : if given, the file's ``microgeo:kind`` must match where it is present.
    channels : allowed channel count(s); others are refused.
    require_pixel_size : refuse a file without ``microgeo:pixel_size_um``.
    finite : refuse NaN or Inf.
    max_pixels : refuse, from the header and before decoding, an image of more pixels
        (default ``MAX_DECODE_PIXELS``).

    Returns
    -------
    Image with float32 pixels: EXR as stored, 8- and 16-bit files scaled to [0, 1] (no
    colour conversion: the caller decides whether the data are sRGB). One channel gives (H, W).
    """
    path = Path(path)
    inp = _open(path)
    try:
        spec = inp.spec()
        if spec.width <= 0 or spec.height <= 0:
            raise ImageFileError(path, "image has no pixels")
        limit = MAX_DECODE_PIXELS if max_pixels is None else int(max_pixels)
        if spec.width * spec.height > limit:
            raise ImageFileError(
                path, f"is {spec.width} x {spec.height} pixels, above the limit of {limit} pixels"
            )
        pixels = inp.read_image(0, 0, 0, spec.nchannels, "float")
        if pixels is None:
            raise ImageFileError(path, f"truncated or corrupt ({inp.geterror().strip()})")
        err = inp.geterror()
        if err:
            raise ImageFileError(path, f"truncated or corrupt ({err.strip()})")
    finally:
        inp.close()
    pixels = np.asarray(pixels, dtype=np.float32).reshape(spec.height, spec.width, spec.nchannels)
    nch = spec.nchannels
    if channels is not None:
        allowed = (channels,) if isinstance(channels, int) else tuple(channels)
        if nch not in allowed:
            raise ImageFileError(path, f"has {nch} channels, expected {' or '.join(map(str, allowed))}")
    if finite and not np.all(np.isfinite(pixels)):
        bad = int(np.count_nonzero(~np.isfinite(pixels)))
        raise ImageFileError(path, f"contains {bad} NaN or Inf values where data must be finite")
    file_kind = spec.get_string_attribute("microgeo:kind") or None
    if kind is not None and file_kind is not None and file_kind != kind:
        raise ImageFileError(path, f"is a {file_kind} map, expected {kind}")
    pitch_attr = spec.getattribute("microgeo:pixel_size_um")
    pitch = float(pitch_attr) if pitch_attr is not None else None
    if pitch is not None and not (np.isfinite(pitch) and pitch > 0):
        raise ImageFileError(path, f"implausible microgeo:pixel_size_um {pitch}")
    if require_pixel_size and pitch is None:
        raise ImageFileError(path, "has no microgeo:pixel_size_um attribute (pixel pitch missing)")
    return Image(
        pixels=pixels[:, :, 0] if nch == 1 else pixels,
        kind=file_kind or kind or "image",
        pixel_size_um=pitch,
        units=spec.get_string_attribute("microgeo:units") or None,
        source=spec.get_string_attribute("microgeo:source") or None,
        channels=tuple(spec.channelnames),
    )


#: Image rows :meth:`RowReader.blocks` decodes at a time by default: a multiple of the 16
#: scanlines an OpenEXR ZIP chunk holds (and of the usual tile heights).
ROW_BLOCK = 64


class RowReader:
    """An image read in blocks of whole rows (OpenImageIO ``read_scanlines``, or
    ``read_tiles`` over full tile rows for a tiled file), so a caller holds one block of the
    decoded image, not the whole of it.

    The header is read on opening: ``width``, ``height`` and ``nchannels``; an image of more
    than ``max_pixels`` (default :data:`MAX_DECODE_PIXELS`) is refused before any pixel is
    decoded. :meth:`blocks` yields ``(y0, pixels)`` with float32 pixels ``(rows, W, C)`` (as
    :func:`read_image` returns them, EXR as stored), top to bottom. A truncated or corrupt
    file is an :class:`~services.errors.ImageFileError` at the block that fails.

    Examples
    --------
    >>> with RowReader("frame.exr") as r:                     # doctest: +SKIP
    ...     for y0, block in r.blocks(64):
    ...         out[y0:y0 + len(block)] = block
    """

    def __init__(self, path: str | os.PathLike, *, max_pixels: int | None = None) -> None:
        self.path = Path(path)
        self._inp = _open(self.path)
        spec = self._inp.spec()
        self._spec = spec
        self.width, self.height, self.nchannels = spec.width, spec.height, spec.nchannels
        try:
            if spec.width <= 0 or spec.height <= 0:
                raise ImageFileError(self.path, "image has no pixels")
            limit = MAX_DECODE_PIXELS if max_pixels is None else int(max_pixels)
            if spec.width * spec.height > limit:
                raise ImageFileError(
                    self.path, f"is {spec.width} x {spec.height} pixels, above the limit of {limit} pixels"
                )
        except ImageFileError:
            self.close()
            raise

    def blocks(self, rows: int = ROW_BLOCK):
        """Yield ``(y0, pixels)`` for consecutive blocks of ``rows`` rows (the last may be
        shorter; a tiled file's blocks are rounded up to whole tile rows)."""
        spec, inp = self._spec, self._inp
        if self._inp is None:
            raise ValueError(f"{self.path}: reader is closed")
        rows = max(int(rows), 1)
        if spec.tile_height > 0:
            rows = -(-rows // spec.tile_height) * spec.tile_height
        for y0 in range(0, spec.height, rows):
            y1 = min(y0 + rows, spec.height)
            if spec.tile_width > 0:
                px = inp.read_tiles(0, 0, spec.x, spec.x + spec.width, spec.y + y0, spec.y + y1, 0, 1,
                                    0, spec.nchannels, "float")
            else:
                px = inp.read_scanlines(0, 0, spec.y + y0, spec.y + y1, 0, 0, spec.nchannels, "float")
            err = inp.geterror()
            if px is None or err:
                raise ImageFileError(self.path, f"truncated or corrupt ({(err or 'no pixels').strip()})")
            yield y0, np.asarray(px, dtype=np.float32).reshape(y1 - y0, spec.width, spec.nchannels)

    def close(self) -> None:
        if self._inp is not None:
            self._inp.close()
            self._inp = None

    def __enter__(self) -> Self:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def read_map(path: str | os.PathLike, kind: str, **kwargs: Any) -> Image:
    """Read a microgeo map: its pitch is required, its kind checked."""
    nch = {"displacement": 1, "normal": 3, "source_map": 2, "mask": 1}.get(kind)
    kwargs.setdefault("channels", nch)
    return read_image(path, kind=kind, require_pixel_size=True, **kwargs)


def write_png(path: str | os.PathLike, pixels: np.ndarray, *, bits: int = 8) -> Path:
    """Write display-referred pixels in [0, 1] (already tone-mapped) as 8- or 16-bit PNG/JPEG."""
    path = Path(path)
    if bits not in (8, 16):
        raise ValueError(f"bits must be 8 or 16, got {bits}")
    arr = _as_hwc(np.clip(np.nan_to_num(np.asarray(pixels, dtype=np.float32)), 0.0, 1.0))
    h, w, nch = arr.shape
    spec = oiio.ImageSpec(w, h, nch, oiio.UINT8 if bits == 8 else oiio.UINT16)
    if path.suffix.lower() in (".jpg", ".jpeg"):
        spec.attribute("Compression", "jpeg:92")
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.stem}.", suffix=path.suffix, dir=path.parent)
    os.close(fd)
    os.chmod(tmp, 0o644)
    try:
        out = oiio.ImageOutput.create(str(path))
        if out is None or not out.open(tmp, spec):
            raise OSError(f"{path}: cannot open for writing: {oiio.geterror()}")
        ok = out.write_image(np.ascontiguousarray(arr))
        out.close()
        if not ok:
            raise OSError(f"{path}: write failed")
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise
    return path


def write_mask_png(path: str | os.PathLike, labels: np.ndarray) -> Path:
    """Write an 8-bit label image (region mask, SPEC section 3) losslessly as PNG."""
    labels = np.asarray(labels)
    if labels.ndim != 2:
        raise ValueError(f"labels must be 2-D, got shape {labels.shape}")
    if labels.min() < 0 or labels.max() > 255:
        raise ValueError("labels must be in 0..255")
    return write_png(path, labels.astype(np.float32) / 255.0, bits=8)


def read_mask_png(path: str | os.PathLike, *, max_pixels: int | None = None) -> np.ndarray:
    """Read an 8-bit label image as uint8 (H, W): its first channel only.

    The size is checked from the header before decoding (``max_pixels``, default
    ``MAX_DECODE_PIXELS``); an 8-bit file is decoded straight to uint8 (one byte a pixel, not
    the four per channel of a float read), any other depth as float and rounded as before.
    """
    path = Path(path)
    inp = _open(path)
    try:
        spec = inp.spec()
        if spec.width <= 0 or spec.height <= 0:
            raise ImageFileError(path, "image has no pixels")
        if spec.nchannels not in (1, 2, 3, 4):
            raise ImageFileError(path, f"has {spec.nchannels} channels, expected 1 or 2 or 3 or 4")
        limit = MAX_DECODE_PIXELS if max_pixels is None else int(max_pixels)
        if spec.width * spec.height > limit:
            raise ImageFileError(
                path, f"is {spec.width} x {spec.height} pixels, above the limit of {limit} pixels"
            )
        as_bytes = spec.format == oiio.UINT8
        pixels = inp.read_image(0, 0, 0, 1, "uint8" if as_bytes else "float")
        err = inp.geterror()
        if pixels is None or err:
            raise ImageFileError(path, f"truncated or corrupt ({(err or '').strip()})")
    finally:
        inp.close()
    px = np.asarray(pixels).reshape(spec.height, spec.width)
    if as_bytes:
        return np.ascontiguousarray(px, dtype=np.uint8)
    return np.rint(px.astype(np.float32) * 255.0).astype(np.uint8)


def srgb_decode(encoded: np.ndarray) -> np.ndarray:
    """sRGB-encoded [0, 1] to linear (IEC 61966-2-1), e.g. an 8-bit albedo texture."""
    x = np.asarray(encoded)
    return np.where(x <= 0.04045, x / 12.92, ((x + 0.055) / 1.055) ** 2.4).astype(np.float32)


def srgb_encode(linear: np.ndarray) -> np.ndarray:
    """Linear [0, 1] to sRGB-encoded [0, 1] (IEC 61966-2-1) for previews."""
    x = np.clip(linear, 0.0, 1.0)
    return np.where(x <= 0.0031308, 12.92 * x, 1.055 * np.power(x, 1 / 2.4) - 0.055).astype(np.float32)
