"""Previews: linear maps tone-mapped for display, thumbnails, 4K views and comparison strips.

Display only (SPEC section 3): previews are 8-bit sRGB PNGs; the EXR maps stay the data.

- renders and albedos (scene-linear): an exposure (automatic: the 99.5th percentile maps to
  white) and the sRGB transfer function (``services.imageio.srgb_encode``);
- displacement: grey, normalized between its 0.5th and 99.5th percentiles (raw data: no
  transfer function);
- normals: ``(n + 1) / 2`` (raw data);
- masks: one colour per region label.

Maps are reduced before tone mapping, with an area filter (``cv2.INTER_AREA``) in linear
space, so a thumbnail's highlights are averages of radiance, not of display values.
Comparison strips put panels side by side under labels with one exposure shared by all
render panels, so differences between panels are differences of the data (the paper's
Figs. 8 to 10: mesostructure only against synthesized microstructure, meso- against
micro-scale BRDF, constrained against unconstrained synthesis).

Writing is atomic per file (``services.imageio.write_png``) and every preview of a call is
computed before the first is written, so a failed render never replaces a good preview.
"""

from __future__ import annotations

import math
import os
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from services.imageio import Image, srgb_encode, write_png

__all__ = [
    "KINDS",
    "auto_exposure",
    "comparison_strip",
    "reduce",
    "to_display",
    "tone_map",
    "write_comparison",
    "write_previews",
]

KINDS = ("render", "albedo", "displacement", "normal", "mask")
THUMBNAIL_PX = 512
VIEW_PX = 4096
_PERCENTILE = 99.5
_LABEL_COLOURS = np.array([
    [0.10, 0.10, 0.10], [0.90, 0.60, 0.20], [0.30, 0.70, 0.90], [0.90, 0.30, 0.30],
    [0.40, 0.80, 0.40], [0.70, 0.50, 0.90], [0.95, 0.90, 0.40], [0.50, 0.50, 0.50],
], np.float32)
_KIND_BY_IMAGE = {"render": "render", "specular_albedo": "albedo", "diffuse_albedo": "albedo",
                  "single_scatter_albedo": "albedo", "displacement": "displacement",
                  "normal": "normal", "mask": "mask", "image": "render"}


def _pixels(value: Any) -> np.ndarray:
    arr = np.asarray(value.pixels if isinstance(value, Image) else value)
    if arr.ndim == 3 and arr.shape[2] == 1:
        arr = arr[:, :, 0]
    if arr.ndim not in (2, 3) or (arr.ndim == 3 and arr.shape[2] not in (3, 4)) or min(arr.shape[:2]) < 1:
        raise ValueError(f"a preview needs an (H, W), (H, W, 1), (H, W, 3) or (H, W, 4) map, got {arr.shape}")
    if arr.ndim == 3 and arr.shape[2] == 4:
        arr = arr[:, :, :3]
    return arr


def _infer_kind(name: str, value: Any) -> str:
    if isinstance(value, Image) and value.kind in _KIND_BY_IMAGE and value.kind != "image":
        return _KIND_BY_IMAGE[value.kind]
    low = name.lower()
    for key, kind in (("normal", "normal"), ("displacement", "displacement"), ("height", "displacement"),
                      ("mask", "mask"), ("albedo", "albedo")):
        if key in low:
            return kind
    return "render"


def reduce(pixels: np.ndarray, max_side: int, *, kind: str = "render") -> np.ndarray:
    """Shrink so the longest side is at most ``max_side``, area-filtered in linear space.

    Masks are reduced by nearest neighbour (labels must not mix); normals are renormalized.
    """
    arr = np.asarray(pixels)
    h, w = arr.shape[:2]
    if max_side < 1:
        raise ValueError(f"max_side must be >= 1, got {max_side}")
    scale = max_side / max(h, w)
    if scale >= 1:
        return arr
    size = (max(1, round(w * scale)), max(1, round(h * scale)))
    if kind == "mask":
        return cv2.resize(arr, size, interpolation=cv2.INTER_NEAREST)
    out = cv2.resize(np.ascontiguousarray(arr, dtype=np.float32), size, interpolation=cv2.INTER_AREA)
    if kind == "normal":
        out = out / np.maximum(np.linalg.norm(out, axis=-1, keepdims=True), 1e-12)
    return out


def auto_exposure(linear: np.ndarray, *, percentile: float = _PERCENTILE) -> float:
    """Scale that maps the ``percentile``-th percentile of the (luminance of) a linear image to 1.

    Returns 1.0 for an all-black image.
    """
    arr = np.asarray(linear, dtype=np.float32)
    lum = _lum(arr) if arr.ndim == 3 else arr
    finite = lum[np.isfinite(lum)]
    if finite.size == 0:
        return 1.0
    top = float(np.percentile(finite, percentile))
    return 1.0 / top if top > 0 else 1.0


def tone_map(pixels: np.ndarray, *, kind: str = "render", exposure: float | None = None) -> np.ndarray:
    """Display-referred float32 in [0, 1] for an 8-bit preview.

    Parameters
    ----------
    pixels : (H, W) or (H, W, 3) array.
    kind : one of ``KINDS``.
    exposure : linear scale for renders and albedos (default: ``auto_exposure`` for renders,
        1 for albedos); ignored for data maps.

    Returns
    -------
    (H, W) or (H, W, 3) float32; masks become RGB.

    Examples
    --------
    >>> [round(float(x), 3) for x in tone_map(np.array([0.0, 0.5, 2.0]), exposure=1.0)]
    [0.0, 0.735, 1.0]
    """
    if kind not in KINDS:
        raise ValueError(f"kind must be one of {KINDS}, got {kind!r}")
    arr = np.asarray(pixels, dtype=np.float32)
    if kind == "mask":
        lab = np.clip(np.rint(arr if arr.ndim == 2 else arr[..., 0]), 0, 255).astype(np.int64)
        return _LABEL_COLOURS[lab % len(_LABEL_COLOURS)]
    if not np.all(np.isfinite(arr)):
        raise ValueError("the map contains NaN or Inf: no preview is made from it")
    if kind == "normal":
        if arr.ndim != 3 or arr.shape[2] != 3:
            raise ValueError(f"a normal map needs 3 channels, got shape {arr.shape}")
        return np.clip((arr + 1.0) * 0.5, 0.0, 1.0).astype(np.float32)
    if kind == "displacement":
        lo, hi = np.percentile(arr, [100 - _PERCENTILE, _PERCENTILE])
        if hi <= lo:
            return np.full(arr.shape, 0.5, np.float32)
        return np.clip((arr - lo) / (hi - lo), 0.0, 1.0).astype(np.float32)
    if exposure is None:
        exposure = auto_exposure(arr) if kind == "render" else 1.0
    if not (math.isfinite(exposure) and exposure > 0):
        raise ValueError(f"exposure must be a positive number, got {exposure}")
    return srgb_encode(np.maximum(arr, 0.0) * np.float32(exposure))


def to_display(value: Any, *, kind: str | None = None, max_side: int | None = THUMBNAIL_PX,
               exposure: float | None = None, name: str = "") -> np.ndarray:
    """Reduce (area filter, linear) then tone-map one map; ``kind`` inferred when None."""
    kind = kind or _infer_kind(name, value)
    arr = _pixels(value)
    if max_side is not None:
        arr = reduce(arr, max_side, kind=kind)
    return tone_map(arr, kind=kind, exposure=exposure)


def _stem(name: str) -> str:
    stem = Path(name).name
    for suffix in (".exr", ".png", ".tx"):
        if stem.lower().endswith(suffix):
            stem = stem[: -len(suffix)]
    if not stem or any(c in stem for c in "/\\") or stem.startswith("."):
        raise ValueError(f"not a usable preview name: {name!r}")
    return stem


def write_previews(
    maps: Mapping[str, Any],
    out_dir: str | os.PathLike,
    *,
    kinds: Mapping[str, str] | None = None,
    exposure: float | None = None,
    thumbnail_px: int = THUMBNAIL_PX,
    view_px: int | None = VIEW_PX,
) -> list[Path]:
    """Write ``<name>.png`` (thumbnail) and, for maps larger than it, ``<name>_4k.png``.

    Parameters
    ----------
    maps : {name: Image or array}
        Linear maps; the kind of each comes from ``kinds``, the ``Image``'s kind, or its name
        (``normal``, ``displacement``/``height``, ``mask``, ``albedo``; otherwise a render).
    out_dir : folder (created).
    exposure : linear scale for every render (default: automatic per render, the same for a
        render's thumbnail and view).
    thumbnail_px, view_px : longest sides (``view_px=None``: no views).

    Returns
    -------
    The files written, in order. Everything is computed before the first file is written;
    each file is replaced atomically, so a failure leaves the earlier previews in place.
    """
    if thumbnail_px < 16:
        raise ValueError(f"thumbnail_px must be >= 16, got {thumbnail_px}")
    kinds = dict(kinds or {})
    jobs: list[tuple[Path, np.ndarray]] = []
    out = Path(out_dir)
    for name, value in maps.items():
        stem = _stem(name)
        kind = kinds.get(name) or _infer_kind(name, value)
        arr = _pixels(value)
        exp = exposure
        if exp is None and kind == "render":
            exp = auto_exposure(reduce(arr, max(thumbnail_px, view_px or 0), kind=kind))
        jobs.append((out / f"{stem}.png", to_display(arr, kind=kind, max_side=thumbnail_px, exposure=exp)))
        if view_px and max(arr.shape[:2]) > thumbnail_px:
            jobs.append((out / f"{stem}_4k.png", to_display(arr, kind=kind, max_side=view_px, exposure=exp)))
    return [write_png(path, img) for path, img in jobs]


def _label_bar(text: str, width: int, height: int) -> np.ndarray:
    bar = np.full((height, width, 3), 0.12, np.float32)
    scale = height / 40.0
    thickness = max(1, round(scale * 1.5))
    (tw, th), _ = cv2.getTextSize(text, cv2.FONT_HERSHEY_SIMPLEX, scale, thickness)
    while tw > width - 8 and scale > 0.3:
        scale *= 0.9
        (tw, th), _ = cv2.getTextSize(text, cv2.FONT_HERSHEY_SIMPLEX, scale, thickness)
    org = (max(4, (width - tw) // 2), (height + th) // 2)
    cv2.putText(bar, text, org, cv2.FONT_HERSHEY_SIMPLEX, scale, (0.95, 0.95, 0.95), thickness, cv2.LINE_AA)
    return bar


def comparison_strip(
    panels: Sequence[tuple[str, Any]],
    *,
    kind: str = "render",
    height: int = THUMBNAIL_PX,
    exposure: float | None = None,
    gap: int = 4,
) -> np.ndarray:
    """Side-by-side panels under their labels, as display-referred RGB in [0, 1].

    Parameters
    ----------
    panels : [(label, map), ...]
        Linear maps of the same kind (any sizes: each is area-reduced to ``height`` rows).
    kind : the maps' kind (``tone_map``).
    height : panel height in pixels.
    exposure : one scale for every render panel (default: automatic from all panels
        together, so equal radiance shows as equal grey across the strip).
    gap : pixels between panels.

    Returns
    -------
    (label bar + height, sum of widths + gaps, 3) float32.
    """
    if not panels:
        raise ValueError("a comparison strip needs at least one panel")
    reduced = []
    for label, value in panels:
        arr = np.ascontiguousarray(_pixels(value), dtype=np.float32)
        h, w = arr.shape[:2]
        if h != height:
            size = (max(1, round(w * height / h)), height)
            # area filter when shrinking; nearest when enlarging (show the pixels)
            interp = cv2.INTER_NEAREST if kind == "mask" or h < height else cv2.INTER_AREA
            arr = cv2.resize(arr, size, interpolation=interp)
            if kind == "normal":
                arr = arr / np.maximum(np.linalg.norm(arr, axis=-1, keepdims=True), 1e-12)
        reduced.append((str(label), arr))
    if kind == "render" and exposure is None:
        exposure = auto_exposure(np.concatenate([np.ravel(_lum(a)) for _, a in reduced]))
    bar_h = max(20, height // 12)
    cols = []
    for i, (label, arr) in enumerate(reduced):
        img = tone_map(arr, kind=kind, exposure=exposure)
        img = np.repeat(img[..., None], 3, axis=-1) if img.ndim == 2 else img
        cols.append(np.concatenate([_label_bar(label, img.shape[1], bar_h), img], axis=0))
        if i < len(reduced) - 1 and gap > 0:
            cols.append(np.zeros((bar_h + height, gap, 3), np.float32))
    return np.concatenate(cols, axis=1)


def _lum(arr: np.ndarray) -> np.ndarray:
    """Rec. 709 luminance of (..., 3) linear RGB; (H, W) passes through."""
    if arr.ndim == 3 and arr.shape[2] == 3:
        return arr @ np.array([0.2126, 0.7152, 0.0722], np.float32)
    return arr


def write_comparison(path: str | os.PathLike, panels: Sequence[tuple[str, Any]], **kwargs: Any) -> Path:
    """``comparison_strip`` written atomically as an 8-bit sRGB PNG (or JPEG by suffix)."""
    return write_png(path, comparison_strip(panels, **kwargs))


def meso_vs_synthesized(meso_render: Any, synthesized_render: Any, **kwargs: Any) -> np.ndarray:
    """Strip of a render of the mesostructure alone against one with the synthesized
    microstructure (Graham et al. 2013, Fig. 8)."""
    return comparison_strip([("mesostructure only", meso_render),
                             ("synthesized microstructure", synthesized_render)], **kwargs)


def brdf_scales(meso_scale_render: Any, micro_scale_render: Any, **kwargs: Any) -> np.ndarray:
    """Strip of the mesostructure under a meso-scale BRDF (a wide lobe standing in for the
    unresolved microgeometry) against the microgeometry under the micro-scale BRDF (Fig. 10)."""
    return comparison_strip([("meso-scale BRDF", meso_scale_render),
                             ("micro-scale BRDF + microgeometry", micro_scale_render)], **kwargs)


def constrained_vs_unconstrained(constrained_render: Any, unconstrained_render: Any,
                                 **kwargs: Any) -> np.ndarray:
    """Strip of constrained synthesis (alpha < 1) against unconstrained (alpha = 1) (Fig. 9)."""
    return comparison_strip([("constrained synthesis", constrained_render),
                             ("unconstrained synthesis", unconstrained_render)], **kwargs)


# --------------------------------------------------------------------------- folders
_MAP_FILES = {"displacement.exr": "displacement", "normals.exr": "normal", "diffuse_normals.exr": "normal",
              "specular_albedo.exr": "albedo", "diffuse_albedo.exr": "albedo",
              "single_scatter_albedo.exr": "albedo"}


def read_reduced(path: str | os.PathLike, max_side: int) -> np.ndarray:
    """Read a map reduced so its longest side is at most ``max_side``, band by band.

    An integer factor ``f = ceil(longest / max_side)`` is averaged over f x f blocks (area
    filter, linear); only ``f`` rows of tiles are decoded at a time, so a 16K map costs a few
    hundred MiB, not its full size. Normals are renormalized by the caller's tone mapping.
    """
    from services.exr_tiles import image_info, read_region

    info = image_info(path)
    h, w, nch = info["height"], info["width"], info["nchannels"]
    f = max(1, math.ceil(max(h, w) / max_side))
    if f == 1:
        px = read_region(path, 0, h, 0, w)
        return px
    oh, ow = h // f, w // f
    out = np.empty((oh, ow, nch), np.float32)
    band = max(1, 1024 // f) * f
    for y in range(0, oh * f, band):
        y1 = min(oh * f, y + band)
        px = read_region(path, y, y1, 0, ow * f)
        px = px[:, :, None] if px.ndim == 2 else px
        out[y // f:y1 // f] = px.reshape((y1 - y) // f, f, ow, f, nch).mean(axis=(1, 3))
    return out[:, :, 0] if nch == 1 else out


def rms_slope(displacement: Any, *, pixel_size_um: float | None = None, tile: int = 2048) -> float:
    """RMS surface slope ``sqrt(mean(p^2 + q^2))`` of a displacement map (array or EXR path),
    read tile by tile; the quantity the specular lobe's m is compared with (SPEC section 8)."""
    from services.render.inputs import Displacement
    from services.surfaces import central_slopes

    disp = Displacement(displacement, pixel_size_um)
    h, w = disp.shape
    total = 0.0
    for y in range(0, h, tile):
        for x in range(0, w, tile):
            y1, x1 = min(h, y + tile), min(w, x + tile)
            p, q = central_slopes(disp.block(y, y1, x, x1, 1), 1, disp.dx)
            total += float(np.sum(p.astype(np.float64) ** 2 + q.astype(np.float64) ** 2))
    return math.sqrt(total / (h * w))


def meso_scale_lobes(lobes: Sequence[Mapping[str, float]], micro_rms_slope: float) -> list[dict[str, float]]:
    """Lobes widened by the unresolved microgeometry: ``m' = sqrt(m^2 + s^2)`` per lobe (the
    RMS slopes of independent Gaussian-like slope distributions add in quadrature)."""
    s2 = max(0.0, float(micro_rms_slope)) ** 2
    return [{"m": math.sqrt(lb["m"] ** 2 + s2), "weight": lb["weight"]} for lb in lobes]


def folder_previews(
    folder: str | os.PathLike,
    *,
    out_dir: str | os.PathLike | None = None,
    brdf: Any = None,
    light: Any = None,
    region_mask: Any = None,
    region_brdfs: Mapping[int, Any] | None = None,
    meso_displacement: Any = None,
    unconstrained_displacement: Any = None,
    view_px: int = VIEW_PX,
    progress: Any = None,
) -> list[Path]:
    """The previews of an exemplar folder or a synthesis output folder (SPEC sections 5, 6).

    Writes into ``out_dir`` (default ``folder/previews``): thumbnails and views of each map
    present (``displacement``, ``normals``, albedos), parallel- and cross-polarized renders of
    the displacement (area-averaged down to at most ``view_px``), and comparison strips: with
    ``meso_displacement`` (the scan's mesostructure), ``compare_meso_vs_synthesized.png``
    (Fig. 8) and ``compare_brdf_scales.png`` (Fig. 10: the mesostructure under lobes widened by
    the microgeometry's RMS slope against the microgeometry under the micro-scale lobes); with
    ``unconstrained_displacement``, ``compare_constrained_vs_unconstrained.png`` (Fig. 9).

    ``brdf`` defaults to ``folder/brdf.json``, else the paper's forehead lobes. Albedo maps in
    camera values (``microgeo:units`` ``camera``: a session without a radiometric calibration)
    are shown but not rendered with (the renders take the default albedos). Everything is
    computed before the first file is written (a failure leaves earlier previews in place).
    """
    from services.brdf import DEFAULT_LOBES, load_brdf
    from services.exr_tiles import image_info
    from services.render import DEFAULT_LIGHT, render_downsampled

    folder = Path(folder)
    disp_path = folder / "displacement.exr"
    if not disp_path.is_file():
        raise ValueError(f"{folder}: no displacement.exr to render")
    out = Path(out_dir) if out_dir is not None else folder / "previews"
    if brdf is None:
        brdf = folder / "brdf.json" if (folder / "brdf.json").is_file() else {"lobes": list(DEFAULT_LOBES)}
    b = load_brdf(brdf)
    light = DEFAULT_LIGHT if light is None else light
    info = image_info(disp_path)
    size = max(info["height"], info["width"])
    factor = 1
    while size // factor > view_px or info["height"] % factor or info["width"] % factor:
        factor += 1
        if factor > size:
            raise ValueError(f"{disp_path}: no integer reduction of {info['height']}x{info['width']} fits {view_px}")
    maps_in = {"displacement": disp_path}
    for name in ("specular_albedo", "diffuse_albedo", "single_scatter_albedo", "diffuse_normals"):
        path = folder / f"{name}.exr"
        # albedos in camera values (an uncalibrated session, microgeo:units "camera") are not
        # reflectance: the renders take the defaults instead (docs/measurement.md section 3.5)
        if path.is_file() and not (name.endswith("_albedo") and image_info(path).get("units") == "camera"):
            maps_in[name] = path
    if region_mask is not None:
        maps_in["region_mask"] = region_mask
    progress = progress or (lambda f, m="": None)
    renders = {}
    for i, pol in enumerate(("parallel", "cross")):
        progress(0.1 + 0.3 * i, f"render ({pol})")
        renders[f"render_{pol}"] = render_downsampled(maps_in, factor, brdf=b, light=light, polarization=pol,
                                                     region_brdfs=region_brdfs)
    jobs: dict[str, Any] = dict(renders)
    kinds = {k: "render" for k in renders}
    for fname, kind in _MAP_FILES.items():
        p = folder / fname
        if p.is_file():
            jobs[p.stem] = read_reduced(p, view_px)
            kinds[p.stem] = kind
    strips: list[tuple[Path, np.ndarray]] = []
    micro = renders["render_parallel"]
    if meso_displacement is not None:
        progress(0.7, "mesostructure renders")
        meso = render_downsampled(meso_displacement, 1, brdf=b, light=light)
        s_micro = math.sqrt(max(0.0, rms_slope(disp_path) ** 2 - rms_slope(meso_displacement) ** 2))
        meso_wide = render_downsampled(meso_displacement, 1, light=light,
                                       brdf={"lobes": meso_scale_lobes(b["lobes"], s_micro), "eta": b["eta"]})
        strips.append((out / "compare_meso_vs_synthesized.png", meso_vs_synthesized(meso, micro)))
        strips.append((out / "compare_brdf_scales.png", brdf_scales(meso_wide, micro)))
    if unconstrained_displacement is not None:
        progress(0.85, "unconstrained render")
        unc = render_downsampled(unconstrained_displacement, factor, brdf=b, light=light)
        strips.append((out / "compare_constrained_vs_unconstrained.png",
                       constrained_vs_unconstrained(micro, unc)))
    # compute every preview before writing any
    images = []
    for name, value in jobs.items():
        kind = kinds[name]
        arr = _pixels(value)
        exp = auto_exposure(arr) if kind == "render" else None
        images.append((out / f"{name}.png", to_display(arr, kind=kind, max_side=THUMBNAIL_PX, exposure=exp)))
        if max(arr.shape[:2]) > THUMBNAIL_PX:
            images.append((out / f"{name}_4k.png", to_display(arr, kind=kind, max_side=view_px, exposure=exp)))
    written = [write_png(p, img) for p, img in images + strips]
    progress(1.0, "previews written")
    return written
