"""Slopes and normals of a height field (SPEC section 2), one home for render and simulate.

Frames: x to the right (columns), y up (towards row 0), z out of the skin; heights and pitch
in micrometres. The slopes are ``p = dz/dx`` and ``q = dz/dy`` by central differences, and the
unit normal is ``n = (-p, -q, 1) / sqrt(1 + p^2 + q^2)`` (so ``dz/dx = -nx/nz``,
``dz/dy = -ny/nz``).

The copies this module replaced differ at the border and in float32 rounding; ``border``
names each, and each is kept bit for bit:

========== ============================================================ =====================
border     at the image border                                          rounding
========== ============================================================ =====================
odd        odd reflection ``2 z[0] - z[k]`` (a linear continuation):    times ``1 / (2 dx)``,
           the central difference there is the one-sided one. Works on  ``1 / sqrt`` (as
           padded tiles (``pad_border`` + ``central_slopes``).          ``render.cl``)
one_sided  ``numpy.gradient`` (``edge_order=1``): ``(z[1] - z[0]) / dx``  divide by ``2 dx``,
           (the same slopes as ``odd`` to float32 rounding).            divide by ``|n|``
edge       replicated edge pixel: ``(z[1] - z[0]) / (2 dx)``, half the   divide by ``2 dx``,
           one-sided slope.                                             divide by ``|n|``
========== ============================================================ =====================

``services.render`` uses ``odd`` (normals and tiles), ``services.simulate`` ``one_sided``.
"""

from __future__ import annotations

import numpy as np

__all__ = [
    "BORDERS",
    "central_slopes",
    "normals_from_height",
    "normals_from_slopes",
    "pad_border",
    "slopes",
]

BORDERS = ("odd", "one_sided", "edge")


def pad_border(
    block: np.ndarray, pads: tuple[int, int, int, int], border: str = "odd"
) -> np.ndarray:
    """Pad a 2-D block at the image's true borders: ``pads = (top, bottom, left, right)``.

    ``border="odd"``: odd reflection about the edge pixel, ``2 z[0] - z[k]``, which continues
    the surface linearly, so the central difference at the edge is the one-sided difference
    and a blur keeps the edge's slope (a block under 2 pixels a side is edge-padded);
    ``"edge"``: the edge pixel repeated.
    """
    top, bottom, left, right = pads
    if not any(pads):
        return block
    if border == "edge" or min(block.shape) < 2:
        return np.pad(block, ((top, bottom), (left, right)), mode="edge")
    if border != "odd":
        raise ValueError(f"border must be 'odd' or 'edge' to pad, got {border!r}")
    return np.pad(block, ((top, bottom), (left, right)), mode="reflect", reflect_type="odd")


def central_slopes(
    zpad: np.ndarray, halo: int, pixel_size_um: float, *, divide: bool = False
) -> tuple[np.ndarray, np.ndarray]:
    """Central-difference slopes ``(dz/dx, dz/dy)`` of the interior of a block with a halo.

    ``zpad`` is (h + 2 halo, w + 2 halo); the result is (h, w) each, +y towards row 0:
    ``dz/dy = (z[row - 1] - z[row + 1]) / (2 dx)``. ``divide=False`` multiplies by the
    float32 ``0.5 / dx`` (the render's and its OpenCL kernel's rounding); ``divide=True``
    divides by ``2 dx`` (``numpy.gradient``'s).
    """
    h, w = zpad.shape[0] - 2 * halo, zpad.shape[1] - 2 * halo
    r0, c0 = halo, halo
    dp = zpad[r0:r0 + h, c0 + 1:c0 + w + 1] - zpad[r0:r0 + h, c0 - 1:c0 + w - 1]
    dq = zpad[r0 - 1:r0 + h - 1, c0:c0 + w] - zpad[r0 + 1:r0 + h + 1, c0:c0 + w]
    if divide:
        return dp / (2 * pixel_size_um), dq / (2 * pixel_size_um)
    inv = np.float32(0.5 / pixel_size_um)
    return dp * inv, dq * inv


def normals_from_slopes(p: np.ndarray, q: np.ndarray, *, divide: bool = False) -> np.ndarray:
    """Unit normals (H, W, 3) float32 ``(-p, -q, 1) / sqrt(1 + p^2 + q^2)``.

    ``divide=False``: times ``1 / sqrt(1 + p^2 + q^2)`` (the render's rounding);
    ``divide=True``: divided by the vector's norm (``numpy.linalg.norm``).
    """
    if divide:
        n = np.empty(np.shape(p) + (3,), np.float32)
        n[..., 0] = -p
        n[..., 1] = -q
        n[..., 2] = 1.0
        n /= np.linalg.norm(n, axis=-1, keepdims=True)
        return n
    inv = 1.0 / np.sqrt(1.0 + p * p + q * q)
    return np.stack([-p * inv, -q * inv, inv], axis=-1).astype(np.float32, copy=False)


def slopes(
    height_um: np.ndarray, pixel_size_um: float, *, border: str = "one_sided"
) -> tuple[np.ndarray, np.ndarray]:
    """Slopes ``(dz/dx, dz/dy)`` (H, W) of a whole height map; see the module for ``border``.

    ``height_um`` is used as given (float32 in, float32 out); it needs 2 pixels a side for
    ``one_sided``.
    """
    if border == "one_sided":
        d_row, d_col = np.gradient(height_um, float(pixel_size_um))
        return d_col, -d_row  # dz/dy = -dz/drow
    if border not in BORDERS:
        raise ValueError(f"border must be one of {BORDERS}, got {border!r}")
    zpad = pad_border(height_um, (1, 1, 1, 1), border)
    return central_slopes(zpad, 1, pixel_size_um, divide=border == "edge")


def normals_from_height(
    height_um: np.ndarray, pixel_size_um: float, *, border: str = "one_sided"
) -> np.ndarray:
    """Unit normals (H, W, 3) float32 of a height map (SPEC section 2).

    ``dz/dx = -nx/nz`` and ``dz/dy = -ny/nz`` with x right, y up (towards row 0), both in
    micrometres; central differences inside, the border as ``border`` says (module table).

    Examples
    --------
    >>> h = np.tile(np.arange(4.0, dtype=np.float32), (4, 1))  # rises 1 um per 1 um pixel
    >>> np.round(normals_from_height(h, 1.0)[1, 1], 4)
    array([-0.7071,  0.    ,  0.7071], dtype=float32)
    """
    h = np.asarray(height_um, dtype=np.float32)
    p, q = slopes(h, pixel_size_um, border=border)
    return normals_from_slopes(p, q, divide=border != "odd")
