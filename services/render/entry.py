"""The renderer's entry points: ``render`` (at the displacement's resolution) and
``render_downsampled`` (16K shaded in tiles, box-averaged to 4K as it goes).

Tiles of ``tile x tile`` pixels are prepared (``services.render.setup``) and shaded
(``services.render.shade``) by up to two threads, with at most that many tiles in memory; each
tile reads its inputs with a halo, so tiled and whole-image renders agree to float32 rounding.
"""

from __future__ import annotations

import os
from collections import deque
from collections.abc import Mapping
from concurrent.futures import ThreadPoolExecutor
from typing import Any

import numpy as np

from services.progress import Progress, noop
from services.render.inputs import Displacement
from services.render.setup import DEFAULT_DIFFUSE_SIGMA_PX, DEFAULT_LIGHT, _prepare, _Setup, _setup
from services.render.shade import _shade

__all__ = ["render", "render_downsampled"]


def _run(setup: _Setup, disp: Displacement, factor: int, tile: int, progress: Progress | None,
         workers: int | None) -> np.ndarray:
    H, W = setup.shape
    if H % factor or W % factor:
        raise ValueError(f"the displacement's {H}x{W} pixels are not a whole number of "
                         f"{factor}x{factor} blocks (factor={factor})")
    tile = max(factor, tile // factor * factor)
    out = np.empty((H // factor, W // factor, setup.channels), np.float32)
    boxes = [(y, min(H, y + tile), x, min(W, x + tile)) for y in range(0, H, tile) for x in range(0, W, tile)]
    progress = progress or noop
    workers = max(1, int(workers or min(2, os.cpu_count() or 1)))

    def one(box):
        y0, y1, x0, x1 = box
        out[y0 // factor:y1 // factor, x0 // factor:x1 // factor] = _shade(setup, _prepare(setup, disp, box), factor)

    if workers == 1 or len(boxes) == 1:
        for i, box in enumerate(boxes):
            one(box)
            progress((i + 1) / len(boxes), f"tile {i + 1}/{len(boxes)}")
        return out
    # a bounded pipeline: at most ``workers`` tiles in memory at once
    pending: deque = deque()
    done = 0
    with ThreadPoolExecutor(workers) as ex:
        for box in boxes:
            pending.append(ex.submit(one, box))
            if len(pending) >= workers:
                pending.popleft().result()
                done += 1
                progress(done / len(boxes), f"tile {done}/{len(boxes)}")
        while pending:
            pending.popleft().result()
            done += 1
            progress(done / len(boxes), f"tile {done}/{len(boxes)}")
    return out


_OPTIONS_DOC = """
    brdf : dict or path
        ``brdf.json`` (``services.brdf.load_brdf``): the lobes and eta used where no region
        BRDF applies. Required.
    light : (x, y, z), optional
        Direction towards a distant light (normalized here); default ``DEFAULT_LIGHT``, a
        flash beside the camera (8 degrees off the view). ``z <= 0`` is a ValueError.
    light_position_um : (x, y, z), optional
        A point light at this position instead (micrometres; origin at the map's centre on
        the zero height; +x right, +y up). Irradiance falls off as 1/r^2, normalized to 1 at
        normal incidence at the origin.
    view : (x, y, z)
        Orthographic view direction (default (0, 0, 1)).
    specular_albedo, diffuse_albedo, single_scatter_albedo : float or map, optional
        Maps (arrays, ``Image``s or EXR paths), 1 or 3 channels, at the displacement's size
        or an integer fraction of it (then upsampled bilinearly). ``specular_albedo``
        multiplies the Cook-Torrance lobe (1: a clean dielectric of index eta, the
        convention of ``services.simulate``). Defaults: 1.0, 0.5 grey, 0.0.
    diffuse_normals : (h, w, 3) map, optional
        Normals for the diffuse term (e.g. the scan's 4K normals), at the displacement's
        size or an integer fraction of it; default: those of the displacement blurred by a
        Gaussian of ``diffuse_sigma_px``.
    polarization : {"parallel", "cross", "none"}
        ``parallel``: specular + diffuse / 2 + single scattering; ``cross``: diffuse / 2;
        ``none``: everything.
    region_mask : (h, w) label map, optional, and region_brdfs : {label: brdf}, optional
        Per-region lobes (labels of SPEC section 3; a PNG, an EXR or an array at the
        displacement's size or an integer fraction of it, upsampled by nearest neighbour);
        labels without an entry use ``brdf``.
    diffuse_sigma_px : float
        Gaussian blur of the displacement for the default diffuse normals (pixels; 0: the
        specular normals).
    backend : {"auto", "numpy", "opencl"}
        ``auto``: OpenCL (the device of ``services.opencl``) for maps of 1 Mpx and
        more where a device opens, else NumPy (the reference).
    workers : int, optional
        Threads preparing and shading tiles (default: up to 2).
    progress : callable(fraction, message), optional
"""


def render(
    displacement_um: Any,
    *,
    pixel_size_um: float | None = None,
    brdf: Any = None,
    light: Any = DEFAULT_LIGHT,
    light_position_um: Any = None,
    view: Any = (0.0, 0.0, 1.0),
    specular_albedo: Any = None,
    diffuse_albedo: Any = None,
    single_scatter_albedo: Any = None,
    diffuse_normals: Any = None,
    polarization: str = "parallel",
    region_mask: Any = None,
    region_brdfs: Mapping[int, Any] | None = None,
    diffuse_sigma_px: float = DEFAULT_DIFFUSE_SIGMA_PX,
    backend: str = "auto",
    tile: int = 1024,
    workers: int | None = None,
    progress: Progress | None = None,
) -> np.ndarray:
    """Point-lit render of a displacement map at its own resolution.

    Parameters
    ----------
    displacement_um : (H, W) array, ``Image`` or EXR path
        Heights in micrometres.
    pixel_size_um : float
        Pixel pitch (required unless the map carries it).
{options}    tile : int
        Tile side in pixels (bounds the temporary memory, about 200 bytes per tile pixel).

    Returns
    -------
    (H, W) float32 for one-channel albedos, else (H, W, 3): linear HDR reflected radiance for
    a light of unit irradiance at normal incidence.

    Notes
    -----
    Per pixel, with ``n`` from the central-difference slopes, ``h = (l + v) / |l + v|``, ``E``
    the irradiance factor (1 for a distant light) and ``a(mu)`` the lobe's directional albedo:

    - specular ``L_s = rho_s sum_k w_k D(n.h; m_k) F(v.h) G / (4 n.v) E`` (Cook and Torrance
      1982 with the normalized Beckmann D of Walter et al. 2007);
    - diffuse ``L_d = rho_d (1 - rho_s a(n_d.l)) (1 - rho_s a(n_d.v)) / (1 - rho_s abar)
      (n_d.l) E / pi`` on the diffuse normal n_d (Kelemen and Szirmay-Kalos 2001);
    - single scattering, the same coupled Lambertian lobe on the specular normal with
      ``rho_ss`` (polarization preserving, as in ``services.simulate``).

    The reflected flux is ``rho_s a(mu_l) + (1 - rho_s a(mu_l)) (rho_d + rho_ss)``: never
    more than arrives for ``rho_s <= 1`` and ``rho_d + rho_ss <= 1`` (with n_d = n). About 70
    float32 operations per pixel.

    Examples
    --------
    >>> z = np.zeros((8, 8), np.float32)
    >>> img = render(z, pixel_size_um=7.0, brdf={{"lobes": [{{"m": 0.15, "weight": 1.0}}]}},
    ...              light=(0, 0, 1), diffuse_albedo=0.0)
    >>> img.shape, img.dtype, round(float(img[4, 4]), 4)  # D(0) F(1) / 4
    ((8, 8), dtype('float32'), 0.0709)
    """
    disp = Displacement(displacement_um, pixel_size_um)
    setup = _setup(disp, brdf=brdf, light=light, light_position_um=light_position_um, view=view,
                   specular_albedo=specular_albedo, diffuse_albedo=diffuse_albedo,
                   single_scatter_albedo=single_scatter_albedo, diffuse_normals=diffuse_normals,
                   polarization=polarization, region_mask=region_mask, region_brdfs=region_brdfs,
                   diffuse_sigma_px=diffuse_sigma_px, backend=backend)
    out = _run(setup, disp, 1, _tile(tile), progress, workers)
    return out[:, :, 0] if out.shape[2] == 1 else out


def render_downsampled(
    path_or_arrays: Any,
    factor: int = 4,
    tile: int = 2048,
    *,
    pixel_size_um: float | None = None,
    brdf: Any = None,
    light: Any = DEFAULT_LIGHT,
    light_position_um: Any = None,
    view: Any = (0.0, 0.0, 1.0),
    specular_albedo: Any = None,
    diffuse_albedo: Any = None,
    single_scatter_albedo: Any = None,
    diffuse_normals: Any = None,
    polarization: str = "parallel",
    region_mask: Any = None,
    region_brdfs: Mapping[int, Any] | None = None,
    diffuse_sigma_px: float = DEFAULT_DIFFUSE_SIGMA_PX,
    backend: str = "auto",
    workers: int | None = None,
    progress: Progress | None = None,
) -> np.ndarray:
    """Render at the displacement's resolution (e.g. 16K) and area-average down by ``factor``.

    Parameters
    ----------
    path_or_arrays : EXR path, ``Image``, (H, W) array, or a dict
        The displacement; a dict holds ``displacement`` and optionally ``specular_albedo``,
        ``diffuse_albedo``, ``single_scatter_albedo``, ``diffuse_normals``, ``region_mask``
        (paths or arrays), which take the place of the keyword arguments of the same names.
    factor : int
        Downsampling factor (4: 16K to 4K); H and W must be multiples of it.
    tile : int
        Tile side at the full resolution (rounded down to a multiple of ``factor``). Files are
        read tile by tile with a halo (``services.exr_tiles.read_region``: OpenImageIO
        ``read_tiles`` / ``read_scanlines`` of a window), so the full-resolution maps are
        never held whole.
{options}
    Returns
    -------
    (H / factor, W / factor[, 3]) float32 linear radiance: the mean of the full-resolution
    radiance over each factor x factor block (a box area filter in linear space, so the
    highlights of sub-pixel microgeometry keep their energy).

    Notes
    -----
    Tiles share only a halo of ``1 + ceil(4 sigma)`` pixels, read again per tile (the slope
    stencil and the diffuse blur see real neighbours, so there are no seams); the result
    equals a full-resolution render averaged afterwards, to float32 rounding. Peak memory:
    the output, the reduced auxiliary maps (held whole) and about 200 bytes per tile pixel
    per worker (NumPy) or 40 (OpenCL).
    """
    if isinstance(path_or_arrays, Mapping):
        maps = dict(path_or_arrays)
        if "displacement" not in maps:
            raise ValueError("path_or_arrays: a dict needs a 'displacement' entry")
        disp_src = maps.pop("displacement")
        allowed = {"specular_albedo", "diffuse_albedo", "single_scatter_albedo", "diffuse_normals",
                   "region_mask"}
        unknown = set(maps) - allowed
        if unknown:
            raise ValueError(f"path_or_arrays: unknown maps {sorted(unknown)}; allowed {sorted(allowed)}")
        specular_albedo = maps.get("specular_albedo", specular_albedo)
        diffuse_albedo = maps.get("diffuse_albedo", diffuse_albedo)
        single_scatter_albedo = maps.get("single_scatter_albedo", single_scatter_albedo)
        diffuse_normals = maps.get("diffuse_normals", diffuse_normals)
        region_mask = maps.get("region_mask", region_mask)
    else:
        disp_src = path_or_arrays
    if isinstance(factor, bool) or not isinstance(factor, (int, np.integer)) or factor < 1:
        raise ValueError(f"factor must be a positive integer, got {factor!r}")
    disp = Displacement(disp_src, pixel_size_um)
    setup = _setup(disp, brdf=brdf, light=light, light_position_um=light_position_um, view=view,
                   specular_albedo=specular_albedo, diffuse_albedo=diffuse_albedo,
                   single_scatter_albedo=single_scatter_albedo, diffuse_normals=diffuse_normals,
                   polarization=polarization, region_mask=region_mask, region_brdfs=region_brdfs,
                   diffuse_sigma_px=diffuse_sigma_px, backend=backend)
    out = _run(setup, disp, int(factor), _tile(tile), progress, workers)
    return out[:, :, 0] if out.shape[2] == 1 else out


def _tile(tile: Any) -> int:
    if isinstance(tile, bool) or not isinstance(tile, (int, np.integer)) or tile < 16:
        raise ValueError(f"tile must be an integer of at least 16 pixels, got {tile!r}")
    return int(tile)


render.__doc__ = render.__doc__.format(options=_OPTIONS_DOC.lstrip("\n"))
render_downsampled.__doc__ = render_downsampled.__doc__.format(options=_OPTIONS_DOC.strip("\n"))
