"""Exemplars in a scan's texel frame: texels that are not square on the surface.

A scan's texture is synthesized in texture pixels, but its texels need not be square on the
face: where a texel step along x covers ``aspect`` times the surface length of a step along y
(``aspect = l_x / l_y``, from the mesh's Jacobian, ``services.tangent.TextureFrames``; 1.2 to 1.7
on the Lee Perry-Smith face), an exemplar synthesized as it is comes out stretched by
``aspect`` along x on the surface. ``texel_exemplar`` resamples the exemplar so that in texture
pixels it looks as the skin would on those texels: its x axis compressed by ``sqrt(aspect)`` and
its y axis stretched by ``sqrt(aspect)``, so the pixel count and the nominal pitch (the
geometric mean of the two, the synthesis' ``pitch_um``) stay. ``exemplar_pixels`` maps the
resampled exemplar's pixel coordinates back to the exemplar's own (the source map's frame).
"""

from __future__ import annotations

import math

import cv2
import numpy as np

__all__ = ["ASPECT_RANGE", "exemplar_pixels", "texel_exemplar", "validate_aspect"]

#: Texel aspects accepted (a layout stretched more than 4 : 1 is not one to synthesize on).
ASPECT_RANGE = (0.25, 4.0)


def validate_aspect(value, where: str = "texel_aspect") -> float:
    """A texel aspect as a float within ``ASPECT_RANGE``; ``ValueError`` naming ``where``."""
    try:
        a = float(value)
    except (TypeError, ValueError):
        raise ValueError(f"{where}: a number is needed, got {value!r}") from None
    if not (math.isfinite(a) and ASPECT_RANGE[0] <= a <= ASPECT_RANGE[1]):
        raise ValueError(f"{where}: {a} is outside {ASPECT_RANGE[0]} to {ASPECT_RANGE[1]} "
                         "(the surface length of a texel step along x over that along y)")
    return a


def texel_exemplar(displacement: np.ndarray, albedo: np.ndarray | None, aspect: float
                   ) -> tuple[np.ndarray, np.ndarray | None]:
    """The exemplar (and its specular albedo) resampled to texels of ``aspect``: width divided
    and height multiplied by ``sqrt(aspect)`` (bicubic on the displacement, area or bilinear
    on the albedo), at the same nominal pitch. ``aspect == 1`` returns the inputs."""
    a = validate_aspect(aspect)
    if a == 1.0:
        return displacement, albedo
    h, w = displacement.shape[:2]
    s = math.sqrt(a)
    size = (max(8, round(w / s)), max(8, round(h * s)))  # (width, height) for OpenCV

    def go(img, interp):
        out = cv2.resize(np.ascontiguousarray(img, np.float32), size, interpolation=interp)
        return out.reshape(size[1], size[0], *img.shape[2:])

    disp = go(displacement, cv2.INTER_CUBIC)
    alb = None if albedo is None else go(albedo, cv2.INTER_LINEAR)
    return disp, alb


def exemplar_pixels(xy: np.ndarray, aspect: float, shape: tuple[int, int],
                    resampled_shape: tuple[int, int]) -> np.ndarray:
    """Pixel coordinates ``(x, y)`` (last axis) in the resampled exemplar of
    ``resampled_shape`` back in the exemplar's own ``shape`` (pixel centres at integers); -1
    stays -1."""
    out = np.asarray(xy, np.float32).copy()
    if aspect == 1.0:
        return out
    fx = shape[1] / resampled_shape[1]
    fy = shape[0] / resampled_shape[0]
    ok = out[..., 0] > -1.0  # -1: no source (a pixel's own coordinates are >= -0.5)
    out[..., 0] = np.where(ok, (out[..., 0] + 0.5) * fx - 0.5, -1.0)
    out[..., 1] = np.where(ok, (out[..., 1] + 0.5) * fy - 0.5, -1.0)
    return out
