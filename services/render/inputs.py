"""Inputs of the renderer: the displacement and the auxiliary maps, read block by block.

A map is an array, an ``Image`` or an image path, at the displacement's size or an integer
fraction of it. Full-size files are read window by window (``services.exr_tiles.read_region``),
so a 16K map is never held whole; reduced maps (a 4K albedo, normals, a region mask) are held
whole and upsampled per block (bilinear with pixel centres aligned; nearest for labels). The
displacement's blocks carry a halo, continued by odd reflection at the image's borders.
"""

from __future__ import annotations

import math
import os
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from services.checks import check_pitch
from services.render.geometry import _check_displacement
from services.surfaces import pad_border

__all__: list[str] = []


class _Map:
    """An auxiliary map at the displacement's size or an integer fraction of it.

    Full-size maps may be files (read window by window); reduced ones are held whole and
    upsampled per block (bilinear, pixel centres aligned; nearest for labels).
    """

    def __init__(self, name: str, data: Any, full: tuple[int, int], *, channels: tuple[int, ...],
                 nearest: bool = False, kind: str | None = None) -> None:
        self.name, self.nearest = name, nearest
        self.path: Path | None = None
        if isinstance(data, (str, os.PathLike)):
            from services.exr_tiles import image_info

            self.path = Path(data)
            if not self.path.exists():
                raise ValueError(f"{name}: {self.path}: no such file")
            info = image_info(self.path)
            shape, nch = (info["height"], info["width"]), info["nchannels"]
            if kind and info["kind"] and info["kind"] != kind:
                raise ValueError(f"{name}: {self.path} is a {info['kind']} map, expected {kind}")
        else:
            if hasattr(data, "pixels"):
                data = data.pixels
            arr = np.asarray(data, dtype=np.float32)
            if arr.ndim == 2:
                arr = arr[:, :, None]
            if arr.ndim != 3:
                raise ValueError(f"{name} must be (H, W) or (H, W, C), got shape {np.shape(data)}")
            self.arr = arr
            shape, nch = arr.shape[:2], arr.shape[2]
        if nch not in channels:
            raise ValueError(f"{name} has {nch} channels, expected {' or '.join(map(str, channels))}")
        self.nch = nch
        fh, fw = full
        sy, sx = fh / shape[0], fw / shape[1]
        if not (sy == sx and sy >= 1 and sy == int(sy)):
            raise ValueError(
                f"{name} is {shape[0]}x{shape[1]}, the displacement {fh}x{fw}: sizes must match "
                f"or differ by one integer factor")
        self.s = int(sy)
        self.shape = shape
        if self.path is not None and nearest and self.path.suffix.lower() != ".exr":
            from services.imageio import read_mask_png  # 8-bit label image (SPEC section 3)

            self.arr = read_mask_png(self.path).astype(np.float32)[:, :, None]
            self.path = None
        elif self.path is not None and self.s > 1:  # reduced maps are small: hold them whole
            from services.imageio import read_image

            img = read_image(self.path)
            self.arr = img.pixels[:, :, None] if img.pixels.ndim == 2 else img.pixels
            self.path = None
        if self.path is None and not np.all(np.isfinite(self.arr)):
            raise ValueError(f"{name} contains NaN or Inf")

    def block(self, y0: int, y1: int, x0: int, x1: int) -> np.ndarray:
        """Rows y0:y1, columns x0:x1 of the map at the displacement's resolution, (h, w, C)."""
        s = self.s
        if s == 1:
            if self.path is not None:
                from services.exr_tiles import read_region

                out = read_region(self.path, y0, y1, x0, x1)
                out = out[:, :, None] if out.ndim == 2 else out
                if not np.all(np.isfinite(out)):
                    raise ValueError(f"{self.name}: {self.path} contains NaN or Inf")
                return out
            return self.arr[y0:y1, x0:x1]
        if self.nearest:
            src = self.arr[y0 // s:(y1 - 1) // s + 1, x0 // s:(x1 - 1) // s + 1]
            up = np.repeat(np.repeat(src, s, axis=0), s, axis=1)
            return up[y0 - (y0 // s) * s:y1 - (y0 // s) * s, x0 - (x0 // s) * s:x1 - (x0 // s) * s]
        h, w = self.shape
        sy0, sx0 = max(0, y0 // s - 1), max(0, x0 // s - 1)
        sy1, sx1 = min(h, (y1 - 1) // s + 2), min(w, (x1 - 1) // s + 2)
        src = np.ascontiguousarray(self.arr[sy0:sy1, sx0:sx1])
        up = cv2.resize(src, ((sx1 - sx0) * s, (sy1 - sy0) * s), interpolation=cv2.INTER_LINEAR)
        up = up[:, :, None] if up.ndim == 2 else up
        return up[y0 - sy0 * s:y1 - sy0 * s, x0 - sx0 * s:x1 - sx0 * s]


class Displacement:
    """The displacement (array, ``Image`` or file) and its pitch; blocks with a halo."""

    def __init__(self, data: Any, pixel_size_um: float | None) -> None:
        self.path: Path | None = None
        pitch = None
        if isinstance(data, (str, os.PathLike)):
            from services.exr_tiles import image_info

            self.path = Path(data)
            if not self.path.exists():
                raise ValueError(f"displacement: {self.path}: no such file")
            info = image_info(self.path)
            if info["kind"] not in (None, "displacement"):
                raise ValueError(f"{self.path} is a {info['kind']} map, expected displacement")
            if info["nchannels"] != 1:
                raise ValueError(f"{self.path} has {info['nchannels']} channels, a displacement has 1")
            self.shape = (info["height"], info["width"])
            pitch = info["pixel_size_um"]
        else:
            if hasattr(data, "pixels"):
                pitch = data.pixel_size_um
                data = data.pixels
            self.arr = _check_displacement(data)
            self.shape = self.arr.shape
        if pixel_size_um is not None:
            pitch = pixel_size_um
        if pitch is None:
            raise ValueError("pixel_size_um is required: the displacement map carries no pixel pitch")
        self.dx = check_pitch(pitch)

    def block(self, y0: int, y1: int, x0: int, x1: int, halo: int) -> np.ndarray:
        """Rows y0:y1, columns x0:x1 with ``halo`` pixels around (odd reflection at borders)."""
        h, w = self.shape
        ry0, ry1, rx0, rx1 = max(0, y0 - halo), min(h, y1 + halo), max(0, x0 - halo), min(w, x1 + halo)
        if self.path is not None:
            from services.exr_tiles import read_region

            z = read_region(self.path, ry0, ry1, rx0, rx1, channels=0)
            if not np.all(np.isfinite(z)):
                raise ValueError(f"{self.path}: displacement contains NaN or Inf")
        else:
            z = self.arr[ry0:ry1, rx0:rx1]
        pads = (ry0 - (y0 - halo), (y1 + halo) - ry1, rx0 - (x0 - halo), (x1 + halo) - rx1)
        return pad_border(np.ascontiguousarray(z, dtype=np.float32), pads, "odd")


def _albedo(name: str, value: Any, full: tuple[int, int], default: float, kind: str) -> Any:
    """A scalar albedo stays a float; a map becomes a ``_Map``."""
    if value is None:
        return float(default)
    if isinstance(value, (int, float, np.floating)) and not isinstance(value, bool):
        if not (math.isfinite(float(value)) and float(value) >= 0):
            raise ValueError(f"{name} must be a finite number >= 0, got {value}")
        return float(value)
    if isinstance(value, (str, os.PathLike)) and Path(value).is_file():
        from services.exr_tiles import image_info

        if image_info(value).get("units") == "camera":  # docs/measurement.md section 3.5
            raise ValueError(f"{name}: {value} holds camera values (microgeo:units 'camera': measured without a "
                             "radiometric calibration), not the reflectance the render takes")
    return _Map(name, value, full, channels=(1, 3), kind=kind)
