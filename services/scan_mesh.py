"""A facial scan as it arrives: a mesh with UVs and texture maps (Graham et al. 2013, section 4).

The paper starts from a scan's mesh with a world-space normal map and 4K albedos, converts the
normals to tangent space and integrates them into the mesostructure displacement. This module
does that as plain functions:

- ``load_mesh``: a GLB/glTF or OBJ mesh through trimesh (all its meshes, node transforms
  applied), checked before parsing (file size; a GLB's header and its JSON chunk's vertex
  count).
- ``map_header`` / ``read_scan_map``: a map's width, height, channels and sample format read
  from its header and checked before any pixel is decoded (``services.imageio``).
- ``import_scan``: mesh + normal map (world or tangent space, stated) + optional displacement,
  diffuse and specular albedo maps -> tangent-space normals, the displacement integrated from
  them (``services.integrate``) or the given one checked against them (band correlation,
  height scale fitted), the quantization of the given displacement
  (``services.dequantize``) and, for a quantized one, the reconstructed mesostructure.

Texture coordinates: trimesh returns OpenGL-convention coordinates (t = 0 at the bottom of
the image) for OBJ and for glTF (whose own v runs downwards; trimesh flips it). Maps that
follow the mesh format's convention are ``uv_origin="bottom"``. Maps flipped against it, like
the Lee Perry-Smith JPEGs (made for three.js's ``flipY`` loading of the GLB), are
``uv_origin="top"``.

References
----------
.. [1] G. Graham et al., "Measurement-Based Synthesis of Facial Microgeometry", Eurographics
       2013, section 4.
.. [2] Khronos glTF 2.0 specification, section 4.4 (GLB header and chunks).
"""

from __future__ import annotations

import json
import math
import os
import struct
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import OpenImageIO as oiio
from scipy import ndimage as ndi

from services.errors import ImageFileError
from services.progress import Progress, noop

__all__ = [
    "MAX_MAP_PIXELS",
    "MAX_MESH_BYTES",
    "MAX_MESH_NAMES",
    "MAX_MESH_VERTICES",
    "REPORT_KEYS",
    "MeshNameError",
    "band_agreement",
    "import_report",
    "import_scan",
    "integrate_tangent_normals",
    "load_mesh",
    "map_header",
    "mesh_pitch_um",
    "parse_mesh_names",
    "read_scan_map",
]

#: A scan's maps are at most 16K on a side (SPEC section 6).
MAX_MAP_PIXELS = 16384 * 16384
MAX_MESH_BYTES = 1 << 30
MAX_MESH_VERTICES = 20_000_000
_GLB_MAGIC = 0x46546C67
_CHUNK_JSON = 0x4E4F534A


# ------------------------------------------------------------------------------------ mesh


def _check_glb_header(path: Path, size: int, max_vertices: int) -> None:
    with path.open("rb") as f:
        head = f.read(20)
        if len(head) < 20:
            raise ImageFileError(path, "too short for a GLB file")
        magic, version, length = struct.unpack_from("<III", head, 0)
        if magic != _GLB_MAGIC or version != 2:
            raise ImageFileError(path, "not a glTF 2.0 binary (GLB) file")
        if length > size:
            raise ImageFileError(path, f"GLB header says {length} bytes, the file has {size}")
        clen, ctype = struct.unpack_from("<II", head, 12)
        if ctype != _CHUNK_JSON or 20 + clen > size:
            raise ImageFileError(path, "GLB's first chunk is not a JSON chunk inside the file")
        try:
            doc = json.loads(f.read(clen).decode("utf-8"))
            count = sum(
                int(doc["accessors"][p["attributes"]["POSITION"]]["count"])
                for m in doc.get("meshes", [])
                for p in m.get("primitives", [])
                if "POSITION" in p.get("attributes", {})
            )
        except (ValueError, KeyError, IndexError, TypeError) as exc:
            raise ImageFileError(path, f"malformed glTF JSON chunk ({exc!r})") from None
    if count > max_vertices:
        raise ImageFileError(path, f"has {count} vertices, above the limit of {max_vertices}")


def _patched_glb(path: Path) -> bytes:
    """The GLB's bytes with what trimesh needs to keep every textured mesh: a default material on
    primitives without one (trimesh drops ``TEXCOORD_0`` there) and a scene of the root nodes
    where the file has none (trimesh then places no mesh)."""
    data = path.read_bytes()
    clen = struct.unpack_from("<I", data, 12)[0]
    doc = json.loads(data[20 : 20 + clen].decode("utf-8"))
    changed = False
    prims = [p for m in doc.get("meshes", []) for p in m.get("primitives", [])]
    if any("material" not in p for p in prims):
        doc.setdefault("materials", []).append({"name": "microgeo-default"})
        for p in prims:
            if "material" not in p:
                p["material"] = len(doc["materials"]) - 1
        changed = True
    if not doc.get("scenes") and doc.get("nodes"):
        children = {c for n in doc["nodes"] for c in n.get("children", [])}
        doc["scenes"] = [{"nodes": [i for i in range(len(doc["nodes"])) if i not in children]}]
        doc["scene"] = 0
        changed = True
    if not changed:
        return data
    js = json.dumps(doc).encode("utf-8")
    js += b" " * (-len(js) % 4)
    rest = data[20 + clen :]
    body = struct.pack("<II", len(js), _CHUNK_JSON) + js + rest
    return struct.pack("<III", _GLB_MAGIC, 2, 12 + len(body)) + body


#: at most this many names in ``load_mesh``'s ``meshes`` (``parse_mesh_names``)
MAX_MESH_NAMES = 64


def parse_mesh_names(text: str) -> list[str]:
    """The ``meshes`` of an import as given (the API's form field, ``--meshes``):
    comma-separated names, none empty, at most ``MAX_MESH_NAMES``; ``ValueError`` naming the
    rule otherwise."""
    names = [m.strip() for m in str(text).split(",")]
    if not all(names) or len(names) > MAX_MESH_NAMES:
        raise ValueError(f"comma-separated mesh names, none empty, at most {MAX_MESH_NAMES}; "
                         f"got {str(text)[:100]!r}")
    return names


class MeshNameError(ImageFileError):
    """``load_mesh``'s ``meshes`` names a mesh the file does not hold (the message lists the
    ones it does)."""


def load_mesh(
    path: str | os.PathLike,
    *,
    max_bytes: int = MAX_MESH_BYTES,
    max_vertices: int = MAX_MESH_VERTICES,
    meshes: Sequence[str] | None = None,
) -> dict[str, np.ndarray]:
    """A textured triangle mesh (GLB, glTF or OBJ) as arrays, through trimesh.

    Parameters
    ----------
    path : path
        ``.glb``, ``.gltf`` or ``.obj`` with texture coordinates.
    max_bytes, max_vertices : int
        Refused before parsing: a larger file; a GLB whose JSON chunk declares more vertices
        (other formats: checked after loading).
    meshes : names, optional
        The meshes the maps belong to (a glTF mesh or node name, an OBJ object or group):
        only those are read, the others listed as skipped; a name no mesh has is refused with
        the names the file holds. Default: every mesh with texture coordinates, then
        ``_one_texture_space``'s rule.

    Returns
    -------
    dict
        ``positions`` (n, 3) float64 in the file's units, each node's world transform applied;
        ``normals`` (n, 3) float64 unit vertex normals (the file's, else trimesh's
        angle-weighted ones), transformed by the inverse transpose; ``texcoords`` (n, 2)
        float64 in OpenGL's convention (t = 0 at the image bottom); ``indices`` (f, 3) int64:
        the scene's meshes that share one texture space joined, largest surface first
        (``_one_texture_space``); ``skipped`` (when any): the others, each ``{"name",
        "triangles", "why"}`` (no texture coordinates; texels that the face's already cover:
        eyes, teeth with maps of their own).

    Notes
    -----
    ``trimesh.load(..., process=False)`` keeps the file's vertices and order (no merging), so a
    vertex split at a UV seam stays split. Raises ``ImageFileError`` (an ``InvalidInput``)
    naming the file and the problem.
    """
    import trimesh  # heavy import, only where a mesh is read

    path = Path(path)
    if not path.is_file():
        raise ImageFileError(path, "no such file")
    size = path.stat().st_size
    if size > int(max_bytes):
        raise ImageFileError(path, f"is {size} bytes, above the limit of {int(max_bytes)}")
    ext = path.suffix.lower()
    if ext not in (".glb", ".gltf", ".obj"):
        raise ImageFileError(path, f"unsupported mesh format {ext!r} (GLB, glTF or OBJ)")
    if ext == ".glb":
        _check_glb_header(path, size, int(max_vertices))
    try:
        if ext == ".glb":
            scene = trimesh.load(
                trimesh.util.wrap_as_stream(_patched_glb(path)), file_type="glb",
                process=False, force="scene",
            )
        else:
            scene = trimesh.load(str(path), process=False, force="scene")
    except Exception as exc:  # noqa: BLE001 - trimesh raises many types on malformed files
        raise ImageFileError(path, f"not a readable {ext[1:].upper()} mesh ({exc})") from None
    parts, skipped = [], []
    wanted = None if meshes is None else {str(m) for m in meshes}
    found: set[str] = set()
    names: list[str] = []
    for node in scene.graph.nodes_geometry:
        mat, name = scene.graph[node]
        geom = scene.geometry[name]
        if not isinstance(geom, trimesh.Trimesh) or len(geom.faces) == 0:
            continue
        names.append(str(name))
        if wanted is not None:
            hit = wanted & {str(name), str(node)}
            if not hit:
                skipped.append({"name": str(name), "triangles": len(geom.faces),
                                "why": "not among the meshes named"})
                continue
            found |= hit
        uv = getattr(geom.visual, "uv", None)
        if uv is None or len(uv) != len(geom.vertices):
            skipped.append({"name": str(name), "triangles": len(geom.faces),
                            "why": "no texture coordinates"})
            continue
        mat = np.asarray(mat, np.float64)
        pos = np.asarray(geom.vertices, np.float64) @ mat[:3, :3].T + mat[:3, 3]
        nrm = np.asarray(geom.vertex_normals, np.float64) @ np.linalg.inv(mat[:3, :3])
        nrm /= np.maximum(np.linalg.norm(nrm, axis=1, keepdims=True), 1e-20)
        parts.append((str(name), pos, nrm, np.asarray(uv, np.float64),
                      np.asarray(geom.faces, np.int64)))
    if wanted is not None and wanted - found:
        raise MeshNameError(
            path, f"has no mesh named {', '.join(repr(m) for m in sorted(wanted - found))} "
                  f"(its meshes: {', '.join(repr(n) for n in sorted(set(names))) or 'none'})")
    if not parts:
        bare = [s["name"] for s in skipped if s["why"] == "no texture coordinates"]
        if bare:  # not one left out by ``meshes``
            raise ImageFileError(path, f"mesh {bare[0]!r} has no texture coordinates")
        raise ImageFileError(path, "no triangle mesh")
    parts, overlapping = _one_texture_space(parts)
    skipped += overlapping
    base = sum(len(pt[1]) for pt in parts)
    if base > int(max_vertices):
        raise ImageFileError(path, f"has {base} vertices, above the limit of {int(max_vertices)}")
    offsets = np.cumsum([0] + [len(pt[1]) for pt in parts])
    out = {
        "positions": np.concatenate([pt[1] for pt in parts]),
        "normals": np.concatenate([pt[2] for pt in parts]),
        "texcoords": np.concatenate([pt[3] for pt in parts]),
        "indices": np.concatenate([pt[4] + o for pt, o in zip(parts, offsets)]),
    }
    if not all(np.all(np.isfinite(v)) for v in out.values()):
        raise ImageFileError(path, "non-finite vertex attributes")
    if skipped:
        out["skipped"] = skipped
    return out


#: side of the texture-space raster on which the meshes' coverages are compared
_OVERLAP_PX = 256
#: a mesh whose texels overlap the kept ones' by more than this share of its own is skipped
_OVERLAP_MAX = 0.02


def _one_texture_space(parts: list[tuple]) -> tuple[list[tuple], list[dict[str, Any]]]:
    """The scene's meshes that share one texture space: largest surface first, each further
    one kept only where its texture coordinates do not cover the kept ones' texels (a head in
    parts laid out side by side), else skipped (eyes, teeth, a second copy of a mesh: surfaces
    with maps of their own, whose triangles would otherwise be written over the face's texels).
    Returns (kept parts, what was skipped and why)."""
    if len(parts) == 1:
        return parts, []

    n = _OVERLAP_PX
    union = np.zeros((n, n), np.uint8)
    kept, skipped = [], []
    for pt in sorted(parts, key=lambda pt: _surface_area(pt[1], pt[4]), reverse=True):
        uv, f = pt[3], pt[4]
        tri = np.stack([uv[f][..., 0] * n, (1.0 - uv[f][..., 1]) * n], axis=-1)
        cover = np.zeros((n, n), np.uint8)
        cv2.fillPoly(cover, list(np.round(tri * 16).astype(np.int32)), 1, lineType=cv2.LINE_8,
                     shift=4)
        own = int(np.count_nonzero(cover))
        shared = int(np.count_nonzero(cover & union))
        if kept and own and shared > _OVERLAP_MAX * own:
            skipped.append({"name": pt[0], "triangles": len(f),
                            "why": f"its texture coordinates cover {shared / own:.0%} of its texels "
                                   f"where {kept[0][0]!r} has its own: a surface with maps of its own"})
            continue
        kept.append(pt)
        union |= cover
    return kept, skipped


def _surface_area(positions: np.ndarray, indices: np.ndarray) -> float:
    """The triangles' 3-D area, in the mesh's units squared."""
    a, b, c = (positions[indices[:, k]] for k in range(3))
    return float(0.5 * np.linalg.norm(np.cross(b - a, c - a), axis=1).sum())


#: how far outside [0, 1] a texture coordinate may lie and still be on the map (rounding)
UV_TOLERANCE = 1e-4


def triangles_on_map(mesh: dict[str, np.ndarray]) -> np.ndarray:
    """Which triangles lie on the map: every texture coordinate within [0, 1] (to
    ``UV_TOLERANCE``). Those outside (a UDIM tile other than 1001, a tiled or mirrored layout)
    get none of the map's texels."""
    uv = np.asarray(mesh["texcoords"], np.float64)[np.asarray(mesh["indices"], np.int64)]
    return np.all((uv >= -UV_TOLERANCE) & (uv <= 1.0 + UV_TOLERANCE), axis=(1, 2))


def mesh_pitch_um(mesh: dict[str, np.ndarray], shape: tuple[int, int], *, unit_um: float) -> float:
    """Area-preserving pixel pitch of a map of ``shape`` on the mesh (Graham et al. 2013, s. 6).

    ``sqrt(sum 3-D triangle area / sum texture-space triangle area in pixels) * unit_um``, over
    the triangles on the map (``triangles_on_map``: a head whose back lies in another UDIM tile
    is measured by its face alone).
    """
    on = triangles_on_map(mesh)
    if not np.any(on):
        raise ValueError("no triangle's texture coordinates lie within [0, 1], where the maps "
                         "are (UDIM tiles other than 1001 are not read)")
    p, uv, idx = mesh["positions"], mesh["texcoords"], np.asarray(mesh["indices"])[on]
    area3 = _surface_area(p, idx)
    t = uv[idx] * np.array([shape[1], shape[0]], np.float64)
    e1, e2 = t[:, 1] - t[:, 0], t[:, 2] - t[:, 0]
    area_t = 0.5 * np.abs(e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0]).sum()
    if area_t <= 0:
        raise ValueError("mesh covers no area in texture space")
    return float(math.sqrt(area3 / area_t) * float(unit_um))


# ------------------------------------------------------------------------------------ maps


def map_header(
    path: str | os.PathLike,
    *,
    channels: tuple[int, ...] | None = None,
    max_pixels: int = MAX_MAP_PIXELS,
) -> dict[str, Any]:
    """A map's header, checked before any pixel is decoded.

    Returns ``{"width", "height", "channels", "format", "bits", "integer", "file_format"}``;
    raises ``ImageFileError`` for an unreadable file, more than ``max_pixels`` pixels or a
    channel count not in ``channels``.
    """
    path = Path(path)
    if not path.is_file():
        raise ImageFileError(path, "no such file")
    if path.stat().st_size == 0:
        raise ImageFileError(path, "file is empty")
    inp = oiio.ImageInput.open(str(path))
    if inp is None:
        raise ImageFileError(path, f"not a readable image ({oiio.geterror().strip()})")
    try:
        spec = inp.spec()
        fmt = inp.format_name()
    finally:
        inp.close()
    w, h, nch = spec.width, spec.height, spec.nchannels
    if w <= 0 or h <= 0:
        raise ImageFileError(path, "image has no pixels")
    if w * h > int(max_pixels):
        raise ImageFileError(path, f"is {w} x {h} pixels, above the limit of {int(max_pixels)}")
    if channels is not None and nch not in channels:
        raise ImageFileError(
            path, f"has {nch} channels, expected {' or '.join(map(str, channels))}"
        )
    base = str(spec.format).lower()
    bits = {"uint8": 8, "uint16": 16, "half": 16, "float": 32, "uint": 32}.get(base, 0)
    return {
        "width": w,
        "height": h,
        "channels": nch,
        "format": base,
        "bits": bits,
        "integer": base in ("uint8", "uint16"),
        "file_format": fmt,
    }


def read_scan_map(
    path: str | os.PathLike,
    *,
    channels: tuple[int, ...] | None = None,
    max_pixels: int = MAX_MAP_PIXELS,
) -> tuple[np.ndarray, dict[str, Any]]:
    """A map's pixels after its header check: ``(pixels, header)``.

    Integer files (8/16-bit) come back as float32 levels (0..255 or 0..65535, exact), float
    files as stored; (H, W) for one channel, (H, W, C) otherwise.
    """
    from services.imageio import read_image

    hdr = map_header(path, channels=channels, max_pixels=max_pixels)
    img = read_image(path, channels=channels, max_pixels=max_pixels)
    px = img.pixels
    if hdr["integer"]:
        px = np.rint(px * np.float32(2 ** hdr["bits"] - 1)).astype(np.float32)
    return px, hdr


def _decode_normals(px: np.ndarray, hdr: dict[str, Any]) -> np.ndarray:
    """Integer files: n = 2 c / (2^bits - 1) - 1; float files raw. Renormalized."""
    n = px[..., :3].astype(np.float64)
    if hdr["integer"]:
        n = n * (2.0 / (2 ** hdr["bits"] - 1)) - 1.0
    norm = np.linalg.norm(n, axis=2, keepdims=True)
    return np.where(norm > 1e-6, n / np.maximum(norm, 1e-6), np.array([0.0, 0.0, 1.0]))


def _flip_uv(mesh: dict[str, np.ndarray], uv_origin: str) -> dict[str, np.ndarray]:
    if uv_origin == "bottom":
        return mesh
    if uv_origin != "top":
        raise ValueError(f"uv_origin must be 'bottom' or 'top', got {uv_origin!r}")
    uv = mesh["texcoords"].copy()
    uv[:, 1] = 1.0 - uv[:, 1]
    return dict(mesh, texcoords=uv)


# ------------------------------------------------------------------------------------ integration


def _slopes(n: np.ndarray, mask: np.ndarray, frames, pixel_size_um: float):
    """The height's slopes in texture pixels from tangent normals (0 off ``mask``):
    ``p = s_x l_x / pitch``, ``q = s_y l_y / pitch`` (``integrate_tangent_normals``' notes)."""
    nz = np.where(mask, n[..., 2], 1.0)
    p = np.where(mask, -n[..., 0] / nz * frames.step_um_x / pixel_size_um, 0.0)
    q = np.where(mask, -n[..., 1] / nz * frames.step_um_y / pixel_size_um, 0.0)
    return p, q


#: the conventions of a tangent-space map's green channel: +y along the bitangent (OpenGL,
#: MikkTSpace's, Blender's, Maya's) or along minus it (DirectX: Unreal, Substance's default)
NORMAL_GREEN = ("auto", "opengl", "directx")
#: a detected convention needs the other one's curl this many times the chosen one's
GREEN_CURL_MARGIN = 2.0
#: the curl is compared on blocks so that the map is at most this many blocks a side (the
#: 8-bit codes' noise, which is curl in both conventions alike, averages out)
GREEN_BLOCKS = 256


def green_curl_ratio(tangent_normals: np.ndarray, frames, *, pixel_size_um: float) -> float | None:
    """How much less integrable a tangent-space map is as read than with its green channel
    flipped: the mean square curl ``dp/drow + dq/dcol`` of its slopes (those
    ``integrate_tangent_normals`` integrates) over that of the flipped map's, on blocks of the
    map (``GREEN_BLOCKS``). Under 1: the map reads as OpenGL's convention, over 1 as
    DirectX's (a height field's slopes have no curl; flipping one slope's sign gives them
    ``2 dp/drow``). None where too few blocks are covered. The Lee Perry-Smith map: 0.17."""
    n = np.asarray(tangent_normals, np.float64)
    mask = frames.mask & (n[..., 2] > 0.05)
    p, q = _slopes(n, mask, frames, pixel_size_um)
    h, w = mask.shape
    k = max(1, math.ceil(max(h, w) / GREEN_BLOCKS))
    hb, wb = h // k, w // k
    if hb < 8 or wb < 8:
        return None

    def blocks(a):
        return a[: hb * k, : wb * k].reshape(hb, k, wb, k).mean(axis=(1, 3))

    cover = blocks(mask.astype(np.float64))
    full = cover > 0.999
    ps, qs = blocks(p), blocks(q)
    dp = np.zeros_like(ps)
    dq = np.zeros_like(qs)
    dp[1:-1] = (ps[2:] - ps[:-2]) / 2
    dq[:, 1:-1] = (qs[:, 2:] - qs[:, :-2]) / 2
    ok = full.copy()
    ok[1:-1] &= full[2:] & full[:-2]
    ok[:, 1:-1] &= full[:, 2:] & full[:, :-2]
    ok[0] = ok[-1] = False
    ok[:, 0] = ok[:, -1] = False
    if np.count_nonzero(ok) < 64:
        return None
    read = float(np.mean((dp + dq)[ok] ** 2))
    flipped = float(np.mean((dp - dq)[ok] ** 2))
    if flipped <= 0:
        return None
    return read / flipped


def choose_green(ratio: float | None, stated: str) -> dict[str, Any]:
    """The green channel's convention of a tangent-space map: ``stated`` unless ``"auto"``,
    then DirectX's where the map's curl as read is over ``GREEN_CURL_MARGIN`` times the flipped
    map's, else OpenGL's. Returns ``{"convention", "from" ("stated" or "curl"), "curl_ratio",
    "warning" (a stated convention the curl contradicts by the margin)}``."""
    if stated not in NORMAL_GREEN:
        raise ValueError(f"normal_green must be one of {', '.join(NORMAL_GREEN)}, got {stated!r}")
    out: dict[str, Any] = {"curl_ratio": ratio}
    if stated == "auto":
        directx = ratio is not None and ratio > GREEN_CURL_MARGIN
        out.update(convention="directx" if directx else "opengl", **{"from": "curl"})
        return out
    out.update(convention=stated, **{"from": "stated"})
    if ratio is not None:
        other = ratio > GREEN_CURL_MARGIN if stated == "opengl" else ratio < 1 / GREEN_CURL_MARGIN
        if other:
            out["warning"] = (f"the map integrates better in the other convention (curl as read "
                              f"{ratio:.3g} times the flipped map's)")
    return out


def integrate_tangent_normals(
    tangent_normals: np.ndarray,
    frames,
    *,
    pixel_size_um: float,
    erode_px: int = 1,
    net_slope: dict[str, Any] | None = None,
    progress: Progress | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Displacement from tangent-space normals on the mesh's texture: ``(height_um, mask)``.

    Parameters
    ----------
    tangent_normals : (H, W, 3) float, SPEC frame (``services.tangent``).
    frames : ``services.tangent.TextureFrames`` of the same map (texel step lengths, coverage).
    pixel_size_um : the map's pitch (``mesh_pitch_um``).
    erode_px : texels removed at every UV island's border (their triangle is uncertain).
    net_slope : a dict that receives what was removed (below): ``{"islands", "x", "y"}``, the
        island count and the texel-weighted mean slopes (texture pixels of rise per pixel step,
        in the normal map's own x and y; ``x_tilt``, ``y_tilt`` the same as tangent-normal
        components).

    Notes
    -----
    A texel step along x rises by ``s_x * l_x`` (``s_x = -n_x / n_z`` per unit of surface
    length, ``l_x`` the texel's 3-D length along x from the triangle's Jacobian), so the texture
    is not assumed area-preserving here: ``services.integrate.integrate_gradients`` gets the
    slopes ``p = s_x l_x / pitch``, ``q = s_y l_y / pitch`` and integrates each UV island
    (connected part of the mask) with its own constant. 0 outside the mask.

    Each island's mean slope is removed first. A baked tangent-space map describes the surface
    against a low-poly one that follows it, so its net slope over an island is the height
    difference across the island over its length: about zero. An 8-bit map cannot hold a zero
    tilt (code 127 is -0.0039, 128 is +0.0039) and encoders differ on which they write (the Lee
    Perry-Smith map's flat texels read 127 in x and y: mean tilts -0.0043, -0.0056), so without
    this a normal map alone integrates to a ramp across every island (0.004 of its length:
    0.4 mm over 10 cm). On a cylinder patch with a known height field (tilts of 1 or 2 codes),
    8-bit normals written by flooring: correlation with the truth 0.42 -> 0.997; by rounding
    0.68 -> 0.79 (``tests/test_scan_mesh.py``).
    """
    from services.integrate import integrate_gradients

    n = np.asarray(tangent_normals, np.float64)
    mask = frames.mask & (n[..., 2] > 0.05)
    if erode_px > 0:
        k = np.ones((2 * erode_px + 1, 2 * erode_px + 1), np.uint8)
        mask = cv2.erode(mask.astype(np.uint8), k).astype(bool)
    p, q = _slopes(n, mask, frames, pixel_size_um)
    islands, count = ndi.label(mask)  # the integrator's islands (4-connected)
    if net_slope is not None:  # the islands' means weighted by their texels: the mask's means
        net_slope.update(islands=int(count), **{
            k: float(v[mask].mean()) if count else 0.0
            for k, v in (("x", p), ("y", q), ("x_tilt", n[..., 0]), ("y_tilt", n[..., 1]))})
    if count:
        idx = np.arange(1, count + 1)
        for g in (p, q):  # in place: each island's mean slope out
            g -= np.concatenate([[0.0], ndi.mean(g, islands, idx)])[islands] * mask
    h = integrate_gradients(p, q, pixel_size_um=pixel_size_um, mask=mask, progress=progress)
    return h, mask


def region_texel_aspect(frames, mask: np.ndarray) -> dict[str, float]:
    """Per region, the median over its covered texels of the surface length of a texel step
    along x over that along y (``TextureFrames.step_um_x / step_um_y``), for the synthesis to
    put its exemplar on those texels (``services.synthesis.texels``). ``mask``: the region
    labels (SPEC section 3), any size (looked up nearest at the frames' texels); a region with
    fewer than 16 covered texels there is left out.

    >>> import numpy as np; from services.tangent import TextureFrames
    >>> z = np.zeros((4, 4, 3), np.float32); ids = np.zeros((4, 4), np.int32)
    >>> f = TextureFrames(z, z, z, ids, np.full((4, 4), 3.0, np.float32), np.full((4, 4), 2.0, np.float32))
    >>> region_texel_aspect(f, np.full((8, 8), 4, np.uint8))
    {'cheeks': 1.5}
    """
    import cv2

    from services.regions import LABEL_REGIONS

    h, w = frames.step_um_x.shape
    lab = np.asarray(mask)
    if lab.shape != (h, w):
        lab = cv2.resize(lab.astype(np.uint8), (w, h), interpolation=cv2.INTER_NEAREST)
    ok = frames.mask & (frames.step_um_x > 0) & (frames.step_um_y > 0)
    out = {}
    for label, name in LABEL_REGIONS.items():
        sel = ok & (lab == label)
        if np.count_nonzero(sel) >= 16:
            out[name] = round(float(np.median(frames.step_um_x[sel] / frames.step_um_y[sel])), 4)
    return out


def band_agreement(
    a: np.ndarray,
    b: np.ndarray,
    mask: np.ndarray,
    *,
    low_sigma_px: float = 0.75,
    high_sigma_px: float = 8.0,
    erode_px: int = 8,
) -> dict[str, float]:
    """Correlation and scale of two height maps on the band both contain.

    The band is a difference of Gaussians: ``G(low_sigma) - G(high_sigma)`` of each map (in
    pixels of the maps, which share a grid), evaluated inside ``mask`` eroded by ``erode_px``
    (the filters see past island borders). Returns ``corr``, ``scale`` (least-squares
    ``b ~ scale * a``), ``std_a``, ``std_b``, ``pixels``.
    """
    m = np.asarray(mask, bool)
    w = m.astype(np.float64)

    def band(x):
        # Normalized (masked) Gaussians: pixels outside the mask do not leak in.
        x = np.where(m, x, 0.0).astype(np.float64)
        out = []
        for s in (low_sigma_px, high_sigma_px):
            num = cv2.GaussianBlur(x, (0, 0), s, borderType=cv2.BORDER_REFLECT)
            den = cv2.GaussianBlur(w, (0, 0), s, borderType=cv2.BORDER_REFLECT)
            out.append(num / np.maximum(den, 1e-9))
        return out[0] - out[1]

    k = np.ones((2 * erode_px + 1, 2 * erode_px + 1), np.uint8)
    sel = cv2.erode(m.astype(np.uint8), k).astype(bool)
    if sel.sum() < 16:
        raise ValueError("mask leaves fewer than 16 pixels to compare")
    ba, bb = band(a)[sel], band(b)[sel]
    ba, bb = ba - ba.mean(), bb - bb.mean()
    return {
        "corr": float(ba @ bb / math.sqrt((ba @ ba) * (bb @ bb))),
        "scale": float(ba @ bb / (ba @ ba)),
        "std_a": float(ba.std()),
        "std_b": float(bb.std()),
        "pixels": int(sel.sum()),
        "low_sigma_px": float(low_sigma_px),
        "high_sigma_px": float(high_sigma_px),
    }


# ------------------------------------------------------------------------------------ import


#: What an import report says of ``import_scan``'s result, wherever the report is written
#: (``microgeo scan import``, the ``scan_import`` job).
REPORT_KEYS = ("normal_space", "normal_green", "uv_origin", "unit_um", "pixel_size_um",
               "displacement_pixel_size_um", "triangles", "triangles_off_map", "meshes", "meshes_skipped",
               "uv_coverage", "height_scale_um",
               "agreement", "quantization", "reconstruction", "net_slope_removed", "timings_s")


def import_report(result: dict[str, Any]) -> dict[str, Any]:
    """The figures of an ``import_scan`` result that every import report carries
    (``REPORT_KEYS``; absent ones as None)."""
    return {k: result.get(k) for k in REPORT_KEYS}


def import_scan(
    mesh_path: str | os.PathLike,
    normals_path: str | os.PathLike,
    *,
    normal_space: str,
    displacement_path: str | os.PathLike | None = None,
    diffuse_path: str | os.PathLike | None = None,
    specular_path: str | os.PathLike | None = None,
    uv_origin: str = "bottom",
    normal_green: str = "auto",
    meshes: Sequence[str] | None = None,
    unit_um: float = 1e6,
    displacement_scale_um: float | None = None,
    displacement_mid: float | None = None,
    reconstruct: bool = True,
    crossover_px: float = 48.0,
    max_pixels: int = MAX_MAP_PIXELS,
    progress: Progress | None = None,
) -> dict[str, Any]:
    """A scan from mesh + maps: tangent normals, displacement, albedos, checks (section 4).

    Parameters
    ----------
    mesh_path : GLB, glTF or OBJ with texture coordinates (``load_mesh``).
    normals_path : the normal map; 8/16-bit files encode ``n = 2 c - 1``, float files raw.
    normal_space : ``"world"`` (the mesh's object space, converted with its MikkTSpace frames,
        ``services.tangent``) or ``"tangent"`` (MikkTSpace tangent space, +y along +t).
    displacement_path : optional displacement map (any size; compared at the normal map's).
    diffuse_path, specular_path : optional albedo maps (header-checked, returned as read).
    uv_origin : ``"bottom"`` (maps follow the mesh format's convention) or ``"top"`` (flipped
        against it, e.g. the Lee Perry-Smith files).
    normal_green : a tangent-space map's green channel: ``"opengl"`` (+y along the bitangent,
        MikkTSpace's), ``"directx"`` (flipped), or ``"auto"`` (``choose_green``: the one whose
        slopes have the less curl; reported as ``normal_green``).
    meshes : the meshes the maps belong to (``load_mesh``; reported as ``meshes``); default
        every mesh of the file's one texture space.
    unit_um : micrometres per mesh unit (glTF's unit is the metre: 1e6; Lee Perry-Smith at 17 cm
        ear to ear: 47040).
    displacement_scale_um, displacement_mid : the given displacement is ``(value - mid) *
        scale`` micrometres. Defaults: mid = half the range for integer files (128 for 8-bit), 0
        for float files; scale fitted to the integrated normals on their common band for integer
        files (reported as ``height_scale_um``), 1 for float files (already micrometres).
    reconstruct : for a quantized displacement, also return ``mesostructure_um``: the
        displacement's low frequencies fused with the normals' high frequencies
        (``services.dequantize.fuse_normals``, Nehab et al. 2005).
    crossover_px : the fusion's crossover wavelength in displacement pixels (48: on the Lee
        Perry-Smith cheek the axis-aligned gradient energy goes from 0.293 to 0.116 in surface
        metric, docs/scan-import.md).
    max_pixels : every map is refused above this, from its header.

    Returns
    -------
    dict
        ``tangent_normals`` (H, W, 3) float32 at the normal map's size, ``mask`` (H, W) bool
        (covered by the mesh), ``pixel_size_um`` (at that size), ``integrated_um`` (H, W)
        float32, ``displacement_um`` (the given one in micrometres at its own size, or the
        integrated one), ``displacement_pixel_size_um``, ``agreement`` (``band_agreement`` of
        the integrated against the given displacement at the normal map's size, or None),
        ``quantization`` (``services.dequantize.estimate_quantization``, or None),
        ``mesostructure_um`` (reconstructed, or the displacement), ``diffuse``, ``specular``
        (arrays or None), ``frames`` (the ``services.tangent.TextureFrames`` used),
        ``headers`` and ``timings_s``.
    """
    from services import dequantize, tangent

    prog = progress or noop
    if normal_space not in ("world", "tangent"):
        raise ValueError(f"normal_space must be 'world' or 'tangent', got {normal_space!r}")
    if normal_green not in NORMAL_GREEN:
        raise ValueError(f"normal_green must be one of {', '.join(NORMAL_GREEN)}, got "
                         f"{normal_green!r}")
    if not (math.isfinite(float(unit_um)) and float(unit_um) > 0):
        raise ValueError(f"unit_um must be a positive number, got {unit_um!r}")
    times: dict[str, float] = {}
    t0 = time.perf_counter()
    # Every header first, before any pixel of any map is decoded.
    headers = {"normals": map_header(normals_path, channels=(3, 4), max_pixels=max_pixels)}
    for key, p, ch in (
        ("displacement", displacement_path, (1, 2, 3, 4)),
        ("diffuse", diffuse_path, (1, 3, 4)),
        ("specular", specular_path, (1, 3, 4)),
    ):
        if p is not None:
            headers[key] = map_header(p, channels=ch, max_pixels=max_pixels)
    mesh = _flip_uv(load_mesh(mesh_path, meshes=meshes), uv_origin)
    times["mesh"] = time.perf_counter() - t0
    prog(0.05, "mesh read")
    px, hdr = read_scan_map(normals_path, channels=(3, 4), max_pixels=max_pixels)
    shape = (hdr["height"], hdr["width"])
    pitch = mesh_pitch_um(mesh, shape, unit_um=unit_um)
    t0 = time.perf_counter()
    frames = tangent.rasterize_frames(
        mesh["positions"], mesh["texcoords"], mesh["normals"], mesh["indices"], shape,
        unit_um=unit_um,
    )
    decoded = _decode_normals(px, hdr)
    green = None
    if normal_space == "world":
        tn = tangent.world_to_tangent(decoded, frames)
    else:
        green = choose_green(green_curl_ratio(decoded, frames, pixel_size_um=pitch), normal_green)
        tn = decoded
        if green["convention"] == "directx":
            tn = tn * np.array([1.0, -1.0, 1.0])
    tn = tn.astype(np.float32)
    times["frames"] = time.perf_counter() - t0
    prog(0.2, "tangent normals")
    t0 = time.perf_counter()
    net_slope: dict[str, Any] = {}
    integrated, imask = integrate_tangent_normals(
        tn, frames, pixel_size_um=pitch, net_slope=net_slope,
        progress=lambda f, m: prog(0.2 + 0.4 * f, m),
    )
    times["integrate"] = time.perf_counter() - t0
    out: dict[str, Any] = {
        "tangent_normals": tn,
        "frames": frames,
        "mask": frames.mask,
        "integration_mask": imask,
        "net_slope_removed": net_slope,
        "pixel_size_um": pitch,
        "integrated_um": integrated,
        "displacement_um": integrated,
        "displacement_pixel_size_um": pitch,
        "agreement": None,
        "quantization": None,
        "height_scale_um": None,
        "mesostructure_um": integrated,
        "headers": headers,
        "uv_origin": uv_origin,
        "unit_um": float(unit_um),
        "normal_space": normal_space,
        "normal_green": green,
        "triangles": int(mesh["indices"].shape[0]),
        "triangles_off_map": int(np.count_nonzero(~triangles_on_map(mesh))),
        "meshes": None if meshes is None else [str(m) for m in meshes],
        "meshes_skipped": list(mesh.get("skipped", [])),
        "uv_coverage": float(frames.mask.mean()),
    }
    if displacement_path is not None:
        t0 = time.perf_counter()
        dpx, dh = read_scan_map(displacement_path, max_pixels=max_pixels)
        raw = dpx[..., 0] if dpx.ndim == 3 else dpx
        quant = dequantize.estimate_quantization(
            raw, jpeg=dh["file_format"].lower() in ("jpeg", "jpg")
        )
        mid = displacement_mid
        if mid is None:
            mid = 2.0 ** (dh["bits"] - 1) if dh["integer"] else 0.0
        levels = raw.astype(np.float64) - float(mid)
        small = cv2.resize(levels, (shape[1], shape[0]), interpolation=cv2.INTER_AREA)
        agree = band_agreement(small, integrated, imask)
        if displacement_scale_um is not None:
            scale = float(displacement_scale_um)
        else:
            scale = agree["scale"] if dh["integer"] else 1.0
        agree["scale_um_per_unit"] = agree.pop("scale")
        disp = (levels * scale).astype(np.float32)
        dpitch = pitch * shape[1] / dh["width"]
        out.update(
            displacement_um=disp,
            displacement_pixel_size_um=dpitch,
            agreement=agree,
            quantization=dict(quant, step_um=quant["step"] * scale),
            height_scale_um=scale,
            mesostructure_um=disp,
        )
        times["displacement"] = time.perf_counter() - t0
        prog(0.7, "displacement compared")
        if reconstruct and quant["quantized"]:
            t0 = time.perf_counter()
            out["mesostructure_um"] = dequantize.fuse_normals(
                disp, tn, frames, pixel_size_um=dpitch, crossover_px=crossover_px
            )
            out["reconstruction"] = {
                "method": "fuse_normals (Nehab et al. 2005)",
                "crossover_px": float(crossover_px),
                "crossover_um": float(crossover_px) * dpitch,
                # its band above the crossover comes from the normal map: nothing shorter
                # than that map's Nyquist wavelength (the synthesis' cut-off floor)
                "resolution_um": 2.0 * max(pitch, dpitch),
            }
            times["reconstruct"] = time.perf_counter() - t0
    for key, p in (("diffuse", diffuse_path), ("specular", specular_path)):
        out[key] = None if p is None else read_scan_map(p, max_pixels=max_pixels)[0]
    out["timings_s"] = times
    prog(1.0, "scan imported")
    return out
