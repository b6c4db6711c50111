"""The real facial scan at hand: Lee Perry-Smith's head (SPEC sections 2, 3, 6, 9).

The files stay in ``../shared/data/lee-perry-smith`` (or ``$MICROGEO_SHARED_DATA/
lee-perry-smith``) and are read in place, never copied. Everything derived from them carries
``ATTRIBUTION`` (CC BY 3.0). What this module adds is microgeo's own work:

- ``region_mask``: the face regions of SPEC section 3, polygons drawn once in the scan's
  texture space (``services/data/lps_regions.json``), rasterized at any size.
- ``mesh_texel_pitch_um``: the texture's pixel pitch from the mesh (3-D surface area per
  texel of ``LeePerrySmith.glb``), with a stated physical size of the head.
- ``load_lps_displacement``: the 8-bit displacement as float32 micrometres with a height
  scale (micrometres per grey level) that is a parameter; its default comes from
  ``calibrate_height_scale_um`` (the displacement's slopes fitted to the scan's own
  tangent-space normal map).
- ``load_lps_scan``: all of it in one dict, with the metadata for derived maps.

Why one module of about 650 lines: it is the one scan at hand, read in one order (files,
regions, mesh, displacement), in sections marked below. The mesh is read with trimesh
(``services.scan_mesh.load_mesh``); scans that arrive as mesh + maps go through
``services.scan_mesh.import_scan``.

Texture orientation: the JPEGs of this scan are stored for OpenGL's convention, so image row
``= (1 - v) * height`` for the glTF texture coordinate v (checked: the mesh's nose tip, ears
and lips land on those of the maps; the normal map's +y is towards row 0).

Scale: the mesh's units are not stated. Its bounding box (8.55 units wide) spans the
shoulders, not the ears; the ear-to-ear width of the head, at the height of the nose tip, is
3.61 units. With ``face_width_cm = 17`` across the ears (the assumption PROVENANCE.md gives)
that is 4.70 cm per unit and 145 um per texel; head length (19.6 cm) and face height
(nasion to chin, 11.5 cm) then agree with adult male norms. Reading the 17 cm across the
bounding box instead (``width_from="bbox"``) gives PROVENANCE's 61 um per texel, but a head
only 9 cm tall. See docs/real-scan.md.

References
----------
.. [1] "Infinite, 3D Head Scan" by Lee Perry-Smith (Infinite Realities), CC BY 3.0,
       triplegangers.com; files as in three.js examples/models/gltf/LeePerrySmith.
.. [2] Khronos glTF 2.0 specification, section 3.7.2 (meshes) and 4.4 (GLB).
.. [3] G. Graham et al., "Measurement-Based Synthesis of Facial Microgeometry", Eurographics
       2013, section 6 (texture space assumed area-preserving).
"""

from __future__ import annotations

import json
import math
import os
from functools import lru_cache
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from services.errors import ImageFileError, InvalidInput
from services.files import sha256_file
from services.regions import LABEL_REGIONS

__all__ = [
    "ATTRIBUTION",
    "COLOUR_FILE",
    "DEFAULT_FACE_WIDTH_CM",
    "DEFAULT_HEIGHT_SCALE_UM",
    "DISPLACEMENT_FILE",
    "MESH_FILE",
    "NORMAL_FILE",
    "TEXTURE_SIZE",
    "calibrate_height_scale_um",
    "load_lps_displacement",
    "load_lps_scan",
    "lps_data_dir",
    "mesh_texel_pitch_um",
    "read_glb",
    "region_mask",
    "region_polygons",
    "require_lps_data_dir",
]

ATTRIBUTION = (
    '"Infinite, 3D Head Scan" by Lee Perry-Smith (Infinite Realities), licensed under Creative '
    "Commons Attribution 3.0 Unported (https://creativecommons.org/licenses/by/3.0/); based on a "
    "work at triplegangers.com. Modified by microgeo (scaled, resampled, region mask, "
    "synthesized microstructure)."
)

SCAN_DIRNAME = "lee-perry-smith"
DISPLACEMENT_FILE = "Infinite-Level_02_Disp_NoSmoothUV-4096.jpg"
NORMAL_FILE = "Infinite-Level_02_Tangent_SmoothUV.jpg"
MESH_FILE = "LeePerrySmith.glb"
COLOUR_FILE = "Map-COL.jpg"
TEXTURE_SIZE = 4096
MID_GREY = 128.0

DEFAULT_FACE_WIDTH_CM = 17.0
# Ear-to-ear width of the mesh at the nose tip's height (``_head_width_units``): with 17 cm
# across it, 4.704 cm per mesh unit. Kept here so the default height scale can follow a
# different face width without reading the mesh.
_EARS_WIDTH_UNITS = 3.61425
# Micrometres per grey level from ``calibrate_height_scale_um`` at the default scale
# (4.704 cm per unit, 145 um per texel): 24.2 over forehead, temples, nose, cheeks and chin
# (each region alone 22.7 to 25.5). It scales with cm per unit.
DEFAULT_HEIGHT_SCALE_UM = 24.0
_DEFAULT_CM_PER_UNIT = DEFAULT_FACE_WIDTH_CM / _EARS_WIDTH_UNITS

_REGIONS_JSON = Path(__file__).resolve().parent / "data" / "lps_regions.json"
_REPO_ROOT = Path(__file__).resolve().parents[1]


# --------------------------------------------------------------------------------------------
# Locating the data


def lps_data_dir() -> Path | None:
    """The scan's folder, or None where it is absent.

    ``$MICROGEO_SHARED_DATA/lee-perry-smith`` when that variable is set, else
    ``<repo>/../shared/data/lee-perry-smith``. The folder counts as present when it holds
    the displacement map.
    """
    env = os.environ.get("MICROGEO_SHARED_DATA")
    root = Path(env).expanduser() if env else _REPO_ROOT.parent / "shared" / "data"
    d = root / SCAN_DIRNAME
    return d if (d / DISPLACEMENT_FILE).is_file() else None


def require_lps_data_dir(data_dir: str | os.PathLike | None = None) -> Path:
    """``data_dir`` or ``lps_data_dir()``; raises ``InvalidInput`` naming where it looked."""
    if data_dir is not None:
        d = Path(data_dir)
        if not d.is_dir():
            raise InvalidInput(f"Lee Perry-Smith scan folder {d} does not exist")
        return d
    d = lps_data_dir()
    if d is None:
        env = os.environ.get("MICROGEO_SHARED_DATA")
        where = Path(env) if env else _REPO_ROOT.parent / "shared" / "data"
        missing = where / SCAN_DIRNAME / DISPLACEMENT_FILE
        raise InvalidInput(
            f"the Lee Perry-Smith scan is not available: {missing} is absent "
            "(set MICROGEO_SHARED_DATA to the folder holding lee-perry-smith/)"
        )
    return d


# --------------------------------------------------------------------------------------------
# Region mask


@lru_cache(maxsize=4)
def _load_regions(path: str) -> dict[int, dict[str, Any]]:
    try:
        doc = json.loads(Path(path).read_text())
        regions = {int(k): v for k, v in doc["regions"].items()}
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise InvalidInput(f"{path}: not a region polygon file ({exc})") from None
    for label, reg in regions.items():
        if label not in LABEL_REGIONS:
            raise InvalidInput(f"{path}: unknown region label {label}")
        for poly in reg["polygons"]:
            a = np.asarray(poly, dtype=np.float64)
            if a.ndim != 2 or a.shape[1] != 2 or a.shape[0] < 3 or a.min() < 0 or a.max() > 1:
                raise InvalidInput(
                    f"{path}: region {label} has a polygon that is not >= 3 points in [0, 1]"
                )
    return regions


def region_polygons(path: str | os.PathLike | None = None) -> dict[int, list[np.ndarray]]:
    """The region polygons: label -> list of (n, 2) arrays of normalized (x, y), row 0 at top."""
    regions = _load_regions(str(path or _REGIONS_JSON))
    return {
        k: [np.asarray(p, dtype=np.float64) for p in v["polygons"]]
        for k, v in sorted(regions.items())
    }


def region_mask(
    shape: tuple[int, int] = (TEXTURE_SIZE, TEXTURE_SIZE), *, path: str | os.PathLike | None = None
) -> np.ndarray:
    """The scan's region mask (SPEC section 3 labels) rasterized at ``shape``.

    Parameters
    ----------
    shape : (rows, cols)
        Raster size; the polygons are in normalized texture coordinates, so any size works
        (4096 x 4096 matches the displacement).
    path : path, optional
        Polygon file; default ``services/data/lps_regions.json``.

    Returns
    -------
    (rows, cols) uint8
        0 not synthesized, 1 forehead, 2 temples, 3 nose, 4 cheeks, 5 chin, 6 upper eyelids.

    Notes
    -----
    ``cv2.fillPoly`` with 4 bits of sub-pixel precision; a pixel belongs to a polygon when
    its centre does. Labels are drawn in increasing order (regions do not overlap).

    Examples
    --------
    >>> m = region_mask((512, 512))
    >>> sorted(int(v) for v in np.unique(m))
    [0, 1, 2, 3, 4, 5, 6]
    """
    try:
        rows, cols = (int(v) for v in shape)
    except (TypeError, ValueError):
        raise ValueError(f"shape must be (rows, cols), got {shape!r}") from None
    if rows < 1 or cols < 1:
        raise ValueError(f"shape must be positive, got {shape!r}")
    out = np.zeros((rows, cols), dtype=np.uint8)
    scale = np.array([cols, rows], dtype=np.float64) * 16.0
    for label, polys in region_polygons(path).items():
        # Pixel (r, c) has its centre at normalized ((c + 0.5) / cols, (r + 0.5) / rows).
        pts = [np.round(p * scale - 8.0).astype(np.int32) for p in polys]
        cv2.fillPoly(out, pts, int(label), lineType=cv2.LINE_8, shift=4)
    return out


# --------------------------------------------------------------------------------------------
# The mesh


def read_glb(path: str | os.PathLike) -> dict[str, np.ndarray]:
    """Triangles of a glTF 2.0 binary (GLB): positions, texture coordinates, indices.

    Parameters
    ----------
    path : path
        A ``.glb`` file whose meshes have ``POSITION`` and ``TEXCOORD_0`` attributes.

    Returns
    -------
    dict
        ``positions`` (n, 3) float64 in the scene's units, each mesh node's world transform
        applied; ``texcoords`` (n, 2) float64 glTF (u, v) (v downwards, as the file stores it);
        ``indices`` (t, 3) int64 triangles into them, all primitives of all meshes joined.

    Notes
    -----
    Read with trimesh through ``services.scan_mesh.load_mesh`` (header checked first), whose
    OpenGL-convention coordinates are flipped back to glTF's: ``v = 1 - t``.
    """
    from services.scan_mesh import load_mesh

    path = Path(path)
    if path.suffix.lower() != ".glb":
        raise ImageFileError(path, "not a glTF 2.0 binary (GLB) file name")
    mesh = load_mesh(path)
    uv = mesh["texcoords"].copy()
    uv[:, 1] = 1.0 - uv[:, 1]
    return {"positions": mesh["positions"], "texcoords": uv, "indices": mesh["indices"]}


def _head_width_units(positions: np.ndarray, band: float = 0.05) -> float:
    """Ear-to-ear width: x extent of the vertices within +-band x (bbox height) of the height
    of the nose tip (the vertex furthest along +z: a glTF asset faces +z, +y up)."""
    y_nose = positions[int(np.argmax(positions[:, 2])), 1]
    height = float(np.ptp(positions[:, 1]))
    sel = positions[np.abs(positions[:, 1] - y_nose) <= band * height]
    return float(np.ptp(sel[:, 0]))


def _image_uv(texcoords: np.ndarray) -> np.ndarray:
    """glTF (u, v) -> normalized image (x, y) of this scan's files: y = 1 - v."""
    xy = texcoords.copy()
    xy[:, 1] = 1.0 - xy[:, 1]
    return xy


def _triangle_ids(xy: np.ndarray, indices: np.ndarray, size: int, area_t: np.ndarray) -> np.ndarray:
    """(size, size) int32 raster of the triangle covering each texel centre (-1: none).

    Drawn from the smallest texture area to the largest, so where triangles overlap in
    texture space (folds) the larger one wins.
    """
    ids = np.full((size, size), -1, dtype=np.int32)
    pts = np.round(xy[indices] * size * 16.0 - 8.0).astype(np.int32)
    for t in np.argsort(area_t, kind="stable"):
        cv2.fillConvexPoly(ids, pts[t], int(t), lineType=cv2.LINE_8, shift=4)
    return ids


def _region_fractions(
    xy: np.ndarray, indices: np.ndarray, mask: np.ndarray, n: int = 6
) -> np.ndarray:
    """(t, labels+1) fraction of each triangle's area over each mask label, from the
    centroids of its n^2 equal-area sub-triangles."""
    bary = []
    for i in range(n):
        for j in range(n - i):
            bary.append(((i + 1 / 3) / n, (j + 1 / 3) / n))
            if i + j <= n - 2:
                bary.append(((i + 2 / 3) / n, (j + 2 / 3) / n))
    b = np.asarray(bary)
    w = np.stack([b[:, 0], b[:, 1], 1.0 - b[:, 0] - b[:, 1]], axis=1)  # (n^2, 3)
    pts = np.einsum("sk,tkd->tsd", w, xy[indices])  # (t, n^2, 2)
    rows = np.clip((pts[..., 1] * mask.shape[0]).astype(np.int64), 0, mask.shape[0] - 1)
    cols = np.clip((pts[..., 0] * mask.shape[1]).astype(np.int64), 0, mask.shape[1] - 1)
    lab = mask[rows, cols].astype(np.int64)
    nl = int(mask.max()) + 1
    frac = np.zeros((indices.shape[0], nl))
    np.add.at(
        frac,
        (np.repeat(np.arange(indices.shape[0]), lab.shape[1]), lab.ravel()),
        1.0 / lab.shape[1],
    )
    return frac


def _triangle_geometry(mesh: dict[str, np.ndarray], texture_size: int):
    """Per triangle: 3-D area (units^2), texture area (texels), 3-D length of one texel
    step along x and along y (units), and the image (x, y) of the vertices."""
    p, idx = mesh["positions"], mesh["indices"]
    xy = _image_uv(mesh["texcoords"])
    a, b, c = p[idx[:, 0]], p[idx[:, 1]], p[idx[:, 2]]
    area3 = 0.5 * np.linalg.norm(np.cross(b - a, c - a), axis=1)
    ta, tb, tc = xy[idx[:, 0]], xy[idx[:, 1]], xy[idx[:, 2]]
    et = np.stack([tb - ta, tc - ta], axis=1) * texture_size  # texels
    det = et[:, 0, 0] * et[:, 1, 1] - et[:, 0, 1] * et[:, 1, 0]
    area_t = 0.5 * np.abs(det)
    ok = np.abs(det) > 1e-12
    jac = np.zeros((idx.shape[0], 2, 3))
    # dP/dx and dP/dy per texel: solve [e1_t; e2_t] J = [e1_3d; e2_3d].
    jac[ok] = np.linalg.solve(et[ok], np.stack([b - a, c - a], axis=1)[ok])
    return area3, area_t, np.linalg.norm(jac[:, 0], axis=1), np.linalg.norm(jac[:, 1], axis=1), xy


def mesh_texel_pitch_um(
    glb_path: str | os.PathLike | None = None,
    *,
    face_width_cm: float = DEFAULT_FACE_WIDTH_CM,
    width_from: str = "ears",
    texture_size: int = TEXTURE_SIZE,
    region_mask: np.ndarray | None = None,
) -> dict[str, Any]:
    """Pixel pitch of the scan's texture from its mesh: 3-D surface area per texel.

    Parameters
    ----------
    glb_path : path, optional
        The mesh; default ``LeePerrySmith.glb`` in ``lps_data_dir()``.
    face_width_cm : float
        Physical width assumed for the mesh's ``width_from`` extent (17 cm, ear to ear).
    width_from : {"ears", "bbox"}
        ``"ears"``: the head's ear-to-ear width (x extent of the vertices at the nose tip's
        height); ``"bbox"``: the whole bounding box's width (for this mesh, the shoulders).
    texture_size : int
        Texels per side of the texture the pitch is for (4096 for the displacement).
    region_mask : (H, W) uint8, optional
        A label image in the same texture space: adds the pitch of each region.

    Returns
    -------
    dict
        ``pixel_size_um`` (the pitch), ``units_per_texel``, ``cm_per_unit``,
        ``width_units``, ``width_from``, ``face_width_cm``, ``bbox_units``, ``ears_width_units``,
        ``pixel_size_um_by_width`` (both readings), ``mesh_area_units2``,
        ``uv_coverage`` (fraction of the texture the mesh covers), ``triangles``, and with a
        mask ``regions``: label -> ``pixel_size_um``, ``anisotropy`` (3-D length of a texel
        step along x over along y), ``area_cm2``.

    Notes
    -----
    ``units_per_texel = sqrt(sum_t A3(t) / sum_t A_tex(t))`` with A3 the triangle's 3-D area
    and A_tex its area in texels (texture coordinates times ``texture_size``): the side of a
    texel on the surface if the texture space were area-preserving, as the paper assumes.
    ``pixel_size_um = units_per_texel * cm_per_unit * 1e4`` with ``cm_per_unit =
    face_width_cm / width_units``.

    References
    ----------
    Graham et al. 2013, section 6; glTF 2.0, section 3.4 (+y up, front towards +z).

    Region pitches integrate over the part of each triangle inside the region (36
    sub-triangle samples). Where the mesh folds over itself in texture space (the closed
    eyes) the 3-D area per texel is not a pitch: the upper eyelids' value is not meaningful.
    """
    path = Path(glb_path) if glb_path is not None else require_lps_data_dir() / MESH_FILE
    fw = float(face_width_cm)
    if not (math.isfinite(fw) and 1.0 <= fw <= 100.0):
        raise ValueError(
            f"face_width_cm must be a plausible head width in cm (1..100), got {face_width_cm!r}"
        )
    if width_from not in ("ears", "bbox"):
        raise ValueError(f"width_from must be 'ears' or 'bbox', got {width_from!r}")
    if int(texture_size) < 1:
        raise ValueError(f"texture_size must be positive, got {texture_size!r}")
    mesh = read_glb(path)
    area3, area_t, lx, ly, xy = _triangle_geometry(mesh, int(texture_size))
    if area_t.sum() <= 0:
        raise ImageFileError(path, "the mesh covers no area in texture space")
    units_per_texel = math.sqrt(area3.sum() / area_t.sum())
    pos = mesh["positions"]
    bbox = np.ptp(pos, axis=0)
    ears = _head_width_units(pos)
    widths = {"ears": ears, "bbox": float(bbox[0])}
    cm_per_unit = fw / widths[width_from]
    um = units_per_texel * cm_per_unit * 1e4
    out: dict[str, Any] = {
        "pixel_size_um": um,
        "units_per_texel": units_per_texel,
        "cm_per_unit": cm_per_unit,
        "width_units": widths[width_from],
        "width_from": width_from,
        "face_width_cm": fw,
        "bbox_units": [float(v) for v in bbox],
        "ears_width_units": ears,
        "pixel_size_um_by_width": {k: units_per_texel * fw / w * 1e4 for k, w in widths.items()},
        "mesh_area_units2": float(area3.sum()),
        "uv_coverage": float(area_t.sum() / int(texture_size) ** 2),
        "triangles": int(mesh["indices"].shape[0]),
        "texture_size": int(texture_size),
        "glb": str(path),
    }
    if region_mask is not None:
        m = np.asarray(region_mask)
        if m.ndim != 2 or m.dtype.kind not in "ui":
            raise ValueError(
                f"region_mask must be a 2-D integer label image, got {m.dtype} {m.shape}"
            )
        frac = _region_fractions(xy, mesh["indices"], m)
        regions = {}
        for label in range(1, frac.shape[1]):
            f = frac[:, label]
            a_t = float((area_t * f).sum())
            if a_t <= 0:
                continue
            a3 = float((area3 * f).sum())
            regions[label] = {
                "name": LABEL_REGIONS.get(label, str(label)),
                "pixel_size_um": math.sqrt(a3 / a_t) * cm_per_unit * 1e4,
                "anisotropy": float((lx * area_t * f).sum() / (ly * area_t * f).sum()),
                "area_cm2": a3 * cm_per_unit**2,
                "texels": round(a_t),
            }
        out["regions"] = regions
    return out


# --------------------------------------------------------------------------------------------
# Displacement and its height scale


def _read_grey(path: Path, size: int | None = None) -> np.ndarray:
    if not path.is_file():
        raise ImageFileError(path, "no such file")
    img = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
    if img is None:
        raise ImageFileError(path, "not a readable image")
    if size is not None and img.shape != (size, size):
        raise ImageFileError(
            path, f"expected {size} x {size} pixels, got {img.shape[1]} x {img.shape[0]}"
        )
    return img


def load_lps_displacement(
    *,
    height_scale_um: float = DEFAULT_HEIGHT_SCALE_UM,
    path: str | os.PathLike | None = None,
    dequantize_sigma_px: float = 0.0,
) -> np.ndarray:
    """The scan's mesostructure displacement in micrometres.

    Parameters
    ----------
    height_scale_um : float
        Micrometres per grey level. Default 24.0, calibrated against the scan's normal map
        at the default texel pitch (``calibrate_height_scale_um``): grey 64..255 is then
        -1.5 mm..+3.0 mm (these maps also hold the difference between the smooth base mesh
        and the scanned shape: nose, lips, ears), the face's wrinkles tens to a few hundred
        micrometres.
    path : path, optional
        The 8-bit JPEG; default ``Infinite-Level_02_Disp_NoSmoothUV-4096.jpg`` in
        ``lps_data_dir()``.
    dequantize_sigma_px : float
        Optional Gaussian blur (pixels) against the 8-bit steps; 0 keeps the file's values.

    Returns
    -------
    (4096, 4096) float32
        ``(grey - 128) * height_scale_um``, positive out of the skin, row 0 at the top.
    """
    hs = float(height_scale_um)
    if not (math.isfinite(hs) and hs > 0):
        raise ValueError(
            "height_scale_um must be a positive number of micrometres per grey level, "
            f"got {height_scale_um!r}"
        )
    p = Path(path) if path is not None else require_lps_data_dir() / DISPLACEMENT_FILE
    grey = _read_grey(p).astype(np.float32)
    disp = (grey - np.float32(MID_GREY)) * np.float32(hs)
    if dequantize_sigma_px > 0:
        disp = cv2.GaussianBlur(
            disp, (0, 0), float(dequantize_sigma_px), borderType=cv2.BORDER_REFLECT
        )
    return disp


def calibrate_height_scale_um(
    *,
    face_width_cm: float = DEFAULT_FACE_WIDTH_CM,
    width_from: str = "ears",
    labels: tuple[int, ...] = (1, 2, 3, 4, 5),
    size: int = 1024,
    data_dir: str | os.PathLike | None = None,
) -> dict[str, Any]:
    """Height scale of the 8-bit displacement from the scan's tangent-space normal map.

    The normal map records the slopes of the same detailed surface: a grey-level gradient g
    (levels per texel) and the surface slope s = -n_xy / n_z satisfy ``s = k g / l`` with l
    the 3-D length of a texel step (from the mesh, per triangle and direction) and k the
    micrometres per grey level sought. k is the least-squares fit over the region texels.

    Parameters
    ----------
    face_width_cm, width_from : see ``mesh_texel_pitch_um`` (k is proportional to cm/unit).
    labels : regions fitted (default all but the eyelids, whose eyeball geometry differs).
    size : raster size of the fit (the normal map's 1024).
    data_dir : the scan's folder; default ``lps_data_dir()``.

    Returns
    -------
    dict
        ``height_scale_um`` (all directions), ``height_scale_um_x``, ``_y``, ``corr``
        (correlation of predicted and measured slopes), ``by_region``, ``cm_per_unit``.
    """
    d = require_lps_data_dir(data_dir)
    pitch = mesh_texel_pitch_um(d / MESH_FILE, face_width_cm=face_width_cm, width_from=width_from)
    mesh = read_glb(d / MESH_FILE)
    _, area_t, lx, ly, xy = _triangle_geometry(mesh, size)
    ids = _triangle_ids(xy, mesh["indices"], size, area_t)
    um_per_unit = pitch["cm_per_unit"] * 1e4
    # Slivers (under a quarter texel in texture space) have ill-conditioned texel lengths.
    has = (ids >= 0) & (area_t[np.maximum(ids, 0)] >= 0.25)
    lx_um = np.where(has, lx[np.maximum(ids, 0)], np.nan) * um_per_unit
    ly_um = np.where(has, ly[np.maximum(ids, 0)], np.nan) * um_per_unit
    grey = _read_grey(d / DISPLACEMENT_FILE).astype(np.float64)
    g = cv2.GaussianBlur(cv2.resize(grey, (size, size), interpolation=cv2.INTER_AREA), (0, 0), 1.0)
    nrm_bgr = cv2.imread(str(d / NORMAL_FILE), cv2.IMREAD_COLOR)
    if nrm_bgr is None:
        raise ImageFileError(d / NORMAL_FILE, "not a readable image")
    n = nrm_bgr[:, :, ::-1].astype(np.float64) / 127.5 - 1.0
    if n.shape[:2] != (size, size):
        n = cv2.resize(n, (size, size), interpolation=cv2.INTER_AREA)
    n = cv2.GaussianBlur(n, (0, 0), 1.0)
    sx, sy = -n[..., 0] / n[..., 2], -n[..., 1] / n[..., 2]  # +y towards row 0
    gx = np.gradient(g, axis=1) / lx_um
    gy = -np.gradient(g, axis=0) / ly_um
    mask = region_mask((size, size))

    def fit(sel):
        a = np.concatenate([gx[sel], gy[sel]])
        b = np.concatenate([sx[sel], sy[sel]])
        ok = np.isfinite(a) & np.isfinite(b)
        a, b = a[ok], b[ok]
        return float(a @ b / (a @ a)), float(np.corrcoef(a, b)[0, 1])

    sel = np.isin(mask, labels) & has
    k, corr = fit(sel)
    kx = float(np.nansum(gx[sel] * sx[sel]) / np.nansum(gx[sel] ** 2))
    ky = float(np.nansum(gy[sel] * sy[sel]) / np.nansum(gy[sel] ** 2))
    by_region = {}
    for lab in labels:
        s = (mask == lab) & has
        if s.any():
            by_region[LABEL_REGIONS[lab]] = fit(s)[0]
    return {
        "height_scale_um": k,
        "height_scale_um_x": kx,
        "height_scale_um_y": ky,
        "corr": corr,
        "by_region": by_region,
        "cm_per_unit": pitch["cm_per_unit"],
        "pixel_size_um": pitch["pixel_size_um"],
    }


def load_lps_scan(
    *,
    height_scale_um: float | None = None,
    face_width_cm: float = DEFAULT_FACE_WIDTH_CM,
    width_from: str = "ears",
    data_dir: str | os.PathLike | None = None,
    with_region_pitch: bool = False,
) -> dict[str, Any]:
    """The Lee Perry-Smith scan as microgeo's synthesis input (SPEC section 6).

    Parameters
    ----------
    height_scale_um : float, optional
        Micrometres per grey level; default ``DEFAULT_HEIGHT_SCALE_UM`` scaled by the chosen
        cm per mesh unit (the calibration is proportional to it), i.e. 24.0 at the default.
    face_width_cm, width_from : see ``mesh_texel_pitch_um``.
    data_dir : the scan's folder; default ``lps_data_dir()`` (raises ``InvalidInput`` when
        absent).
    with_region_pitch : also compute each region's own pitch (about 1 s).

    Returns
    -------
    dict
        ``displacement_um`` (4096, 4096) float32, ``pixel_size_um``, ``region_mask``
        (4096, 4096) uint8, ``region_labels``, ``height_scale_um``, ``pitch`` (the
        ``mesh_texel_pitch_um`` dict), ``attribution``, ``source`` (files and sha256, for
        ``microgeo:source``), and ``exr_extra``: attributes to pass as ``extra`` to
        ``services.imageio.write_exr`` for every derived map (attribution and assumptions).
    """
    d = require_lps_data_dir(data_dir)
    mask = region_mask((TEXTURE_SIZE, TEXTURE_SIZE))
    pitch = mesh_texel_pitch_um(
        d / MESH_FILE,
        face_width_cm=face_width_cm,
        width_from=width_from,
        region_mask=region_mask((1024, 1024)) if with_region_pitch else None,
    )
    hs = (
        DEFAULT_HEIGHT_SCALE_UM * pitch["cm_per_unit"] / _DEFAULT_CM_PER_UNIT
        if height_scale_um is None
        else float(height_scale_um)
    )
    disp = load_lps_displacement(height_scale_um=hs, path=d / DISPLACEMENT_FILE)
    files = {name: sha256_file(d / name) for name in (DISPLACEMENT_FILE, MESH_FILE)}
    source = "lee-perry-smith: " + ", ".join(f"{k} sha256:{v}" for k, v in files.items())
    return {
        "displacement_um": disp,
        "pixel_size_um": float(pitch["pixel_size_um"]),
        "region_mask": mask,
        "region_labels": dict(LABEL_REGIONS),
        "height_scale_um": hs,
        "pitch": pitch,
        "attribution": ATTRIBUTION,
        "source": source,
        "exr_extra": {
            "microgeo:attribution": ATTRIBUTION,
            "microgeo:height_scale_um_per_level": hs,
            "microgeo:face_width_cm": float(face_width_cm),
            "microgeo:pitch_width_from": width_from,
        },
    }
