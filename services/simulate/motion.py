"""Subject motion during a simulated capture: per-frame translations and the shifted frames.

Frame k shows the subject translated by ``offset_px[k] = [dx, dy]`` (x along the columns, y
down the rows): its pixel (x, y) holds the reference frame's (x - dx, y - dy). The shift is a
Lanczos-4 resampling of the radiance (distant lights and an orthographic view make a
translation of the subject a translation of the image).
"""

from __future__ import annotations

import math

import cv2
import numpy as np

__all__ = ["motion_offsets"]


def motion_offsets(n_frames: int, motion_px: float, rng: np.random.Generator) -> np.ndarray:
    """Per-frame subject translation (N, 2) in pixels (dx right, dy down the rows).

    The first frame is the reference (0, 0); each other frame is displaced by an independent
    Gaussian draw of RMS length ``motion_px`` (``motion_px / sqrt 2`` per axis).
    """
    if not (math.isfinite(motion_px) and motion_px >= 0):
        raise ValueError(f"motion_px must be a non-negative number, got {motion_px!r}")
    off = rng.normal(0.0, motion_px / math.sqrt(2.0), size=(n_frames, 2)) if motion_px > 0 else np.zeros((n_frames, 2))
    if n_frames:
        off[0] = 0.0
    return off


def _shift(img: np.ndarray, dx: float, dy: float) -> np.ndarray:
    if dx == 0 and dy == 0:
        return img
    m = np.array([[1.0, 0.0, dx], [0.0, 1.0, dy]])
    out = cv2.warpAffine(img, m, (img.shape[1], img.shape[0]), flags=cv2.INTER_LANCZOS4,
                         borderMode=cv2.BORDER_REFLECT_101)
    return np.maximum(out.reshape(img.shape), 0.0)
