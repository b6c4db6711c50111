"""Face renders with Mitsuba 3: the scan's mesh under the synthesized maps (Graham et al. 2013,
section 6, Figs. 8-10 and 12; issue 17, item 4).

The mesh (``services.scan_mesh.load_mesh``) is rendered by Mitsuba 3's ``direct`` integrator
(one shadow ray to the light per camera sample, no indirect light) from a frontal pinhole
camera, lit by a point light beside the camera (a flash ``light_offset_deg`` off the lens,
its intensity set for unit irradiance at normal incidence on the framed point). Two passes are
rendered separately and composed as the polarization filters would see them:

- ``specular`` (polarization preserving): the two-lobe Beckmann Cook-Torrance lobe of
  ``services.brdf`` on the fine (16K) tangent-space normal map and the specular albedo map.
  Each lobe is a Mitsuba ``roughconductor`` (Beckmann, ``alpha`` = the RMS slope m, as
  ``tests/test_brdf.py`` checks against Mitsuba; ``eta`` = 1.33 and ``k`` = 0, for which the
  conductor Fresnel term is the dielectric one; ``specular_reflectance`` = rho_s); the two
  are mixed by a ``blendbsdf`` whose weight is the second lobe's weight, inside a
  ``normalmap``. Per-region lobes come from the region mask: ``alpha`` of each lobe and the
  blend weight are textures made from the mask (nearest-neighbour lookups), so every texel
  gets its region's ``w1 D(m1) + w2 D(m2)``. Mitsuba's shadowing-masking is Smith's, not the
  Cook-Torrance V-groove of ``services.brdf``: the two agree within 1% up to 40 degrees from
  the normal (the flat-quad test) and differ towards the silhouettes.
- ``diffuse`` (depolarized subsurface): a Lambertian lobe with the scan's diffuse albedo on a
  coarse (4K) normal map, the paper's choice of keeping subsurface scattering at 4K.

``parallel`` = specular + diffuse / 2 and ``cross`` = diffuse / 2 (the convention of
``services.render``: a linear polarizer passes half of the depolarized light). The Kelemen and
Szirmay-Kalos energy coupling of ``services.render`` is not applied: the diffuse pass receives
all of the light (the specular lobe reflects about 2-7% of it on a face).

Textures are half floats on the renderer's side (Mitsuba's ``bitmap`` with ``format="fp16"``):
a 16K RGB normal map takes 1.6 GB instead of 3.2 GB. Maps given as files are re-encoded band by
band into a half EXR in ``workdir`` (normals as ``(n + 1) / 2``, what Mitsuba's ``normalmap``
reads), which Mitsuba reads itself, so a 16K map is never held as float32 in this process.

Tangent frames: Mitsuba's ``normalmap`` puts a map's x along the surface's ``dp/du`` and its y
along ``n x dp/du``: the map's +y towards row 0 (SPEC section 2) on charts the UV layout does
not mirror (96% of the Lee Perry-Smith triangles; the mirrored rest see y flipped).
Texture coordinates follow ``services.scan_mesh``'s ``uv_origin``.

Variant: ``scalar_rgb`` (Mitsuba's tiled CPU renderer, one thread per core). ``llvm_ad_rgb``
loads here (Debian's libLLVM 15) but LLVM aborts the process compiling the ``roughconductor``
kernel ("Cannot select" in instruction selection), so it is not offered. The render is cut
into passes of ``spp_per_pass`` samples with different seeds, averaged (progress per pass).

References
----------
.. [1] G. Graham et al., "Measurement-Based Synthesis of Facial Microgeometry", Eurographics
       2013, section 6 (renders at 16K filtered to 4K, subsurface at 4K, parallel polarized).
.. [2] W. Jakob et al., "Mitsuba 3 renderer", https://mitsuba-renderer.org (3.5+).
.. [3] B. Walter et al., "Microfacet Models for Refraction through Rough Surfaces", EGSR 2007
       (Beckmann D, Smith shadowing).
"""

from __future__ import annotations

import math
import os
import tempfile
import time
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from services.brdf import DEFAULT_LOBES, load_brdf
from services.progress import Progress, noop

__all__ = [
    "FACE_PASSES",
    "MITSUBA_VARIANTS",
    "FacePasses",
    "compose",
    "face_camera",
    "render_face",
    "select_variant",
]

#: Mitsuba variants the face render uses (module docstring: why not llvm_ad_rgb).
MITSUBA_VARIANTS = ("scalar_rgb",)
FACE_PASSES = ("specular", "diffuse")
DEFAULT_SPP = 16
DEFAULT_LIGHT_OFFSET_DEG = 8.0
_BAND = 1024  # rows per band when re-encoding a map file


def select_variant(variant: str = "scalar_rgb") -> str:
    """Set and return the Mitsuba variant (one of ``MITSUBA_VARIANTS``)."""
    import mitsuba as mi

    if variant not in MITSUBA_VARIANTS:
        raise ValueError(f"variant must be one of {MITSUBA_VARIANTS}, got {variant!r} (llvm_ad_rgb "
                         "aborts the process on the Beckmann roughconductor with LLVM 15)")
    mi.set_variant(variant)
    return variant


# ------------------------------------------------------------------------------- inputs


def _mesh_arrays(mesh: Any, uv_origin: str) -> dict[str, np.ndarray]:
    from services.scan_mesh import _flip_uv, load_mesh

    m = load_mesh(mesh) if isinstance(mesh, (str, os.PathLike)) else dict(mesh)
    for key in ("positions", "normals", "texcoords", "indices"):
        if key not in m:
            raise ValueError(f"mesh: missing {key!r} (services.scan_mesh.load_mesh returns them)")
    return _flip_uv(m, uv_origin)


@dataclass(frozen=True)
class Camera:
    """A frontal pinhole camera: ``origin`` looks at ``target`` with ``fov_deg`` across the
    wider image side, up +y; ``light``: the point light's position (beside the lens)."""

    origin: tuple[float, float, float]
    target: tuple[float, float, float]
    fov_deg: float
    light: tuple[float, float, float]


def face_camera(positions: np.ndarray, *, framing: str = "face", width: int = 1, height: int = 1,
                light_offset_deg: float = DEFAULT_LIGHT_OFFSET_DEG) -> Camera:
    """Frame a head seen from +z (the face towards +z, +y up).

    ``framing``: ``face`` (a bust's head: the top 62% of the mesh's height, the Lee Perry-Smith
    scan down to the chin), ``closeup`` (brows to chin, the middle half of the head's width)
    or ``mesh`` (everything). ``positions`` (n, 3) in the mesh's units. The light is
    ``light_offset_deg`` above the lens, both aimed at the box's centre (on the front quarter
    of its depth); the point light's irradiance is 1 at normal incidence there.
    """
    if framing not in ("face", "closeup", "mesh"):
        raise ValueError(f"framing must be 'face', 'closeup' or 'mesh', got {framing!r}")
    p = np.asarray(positions, np.float64)
    lo, hi = p.min(0), p.max(0)
    tall = hi[1] - lo[1]
    sel = p
    if framing != "mesh":
        # a head and shoulders bust: the head is the top 62% (chin down to ~0.6 of the height)
        sel = p[p[:, 1] > hi[1] - 0.62 * tall]
    if framing == "closeup":
        # the face from the brows to the chin, the middle half of the head's width
        xc = 0.5 * (sel[:, 0].min() + sel[:, 0].max())
        wid = sel[:, 0].max() - sel[:, 0].min()
        sel = sel[(sel[:, 1] < hi[1] - 0.2 * tall) & (np.abs(sel[:, 0] - xc) < 0.25 * wid)]
    blo, bhi = sel.min(0), sel.max(0)
    centre = 0.5 * (blo + bhi)
    half = 0.5 * (bhi - blo)[:2] * 1.05
    aspect = width / height
    fov = 30.0
    # distance so that the box fills the frame (the wider side carries the fov)
    t = math.tan(math.radians(fov) / 2)
    need = max(half[0] / (t if aspect >= 1 else t * aspect), half[1] / (t / aspect if aspect >= 1 else t))
    target = np.array([centre[0], centre[1], bhi[2] - 0.25 * (bhi[2] - blo[2])])
    dist = need + (bhi[2] - target[2])
    origin = target + np.array([0.0, 0.0, dist])
    a = math.radians(light_offset_deg)
    light = target + dist * np.array([0.0, math.sin(a), math.cos(a)])
    return Camera(tuple(origin), tuple(target), fov, tuple(light))


def _exr_band_encoder(src: Path, dest: Path, *, normal: bool) -> Path:
    """Re-encode a map file as a half-float EXR band by band (normals as (n + 1) / 2)."""
    import OpenImageIO as oiio

    from services.exr_tiles import image_info, read_region

    info = image_info(src)
    h, w, c = info["height"], info["width"], info["nchannels"]
    if normal and c != 3:
        raise ValueError(f"{src}: a normal map needs 3 channels, it has {c}")
    spec = oiio.ImageSpec(w, h, c, oiio.HALF)
    spec.attribute("compression", "zip")
    out = oiio.ImageOutput.create(str(dest))
    if out is None or not out.open(str(dest), spec):
        raise OSError(f"{dest}: cannot write ({oiio.geterror()})")
    try:
        for y in range(0, h, _BAND):
            band = read_region(src, y, min(h, y + _BAND), 0, w)
            band = band.reshape(band.shape[0], w, c)
            if not np.all(np.isfinite(band)):
                raise ValueError(f"{src}: rows {y}..{y + band.shape[0]} hold NaN or Inf")
            if normal:
                band = band * 0.5 + 0.5
            if not out.write_scanlines(y, y + band.shape[0], 0, band.astype(np.float16)):
                raise OSError(f"{dest}: write failed ({out.geterror()})")
    finally:
        out.close()
    return dest


def _texture(mi, value: Any, name: str, workdir: Path, *, normal: bool = False,
             nearest: bool = False) -> Any:
    """A Mitsuba bitmap texture (half floats) from an EXR path or an array; a float: None."""
    base = {"type": "bitmap", "raw": True, "format": "fp16", "wrap_mode": "clamp",
            "filter_type": "nearest" if nearest else "bilinear"}
    if isinstance(value, (str, os.PathLike)):
        path = Path(value)
        if not path.is_file():
            raise ValueError(f"{name}: no such file {path}")
        enc = _exr_band_encoder(path, workdir / f"{name}.fp16.exr", normal=normal)
        return mi.load_dict({**base, "filename": str(enc)})
    arr = np.asarray(value, np.float32)
    if arr.ndim == 2:
        arr = arr[..., None]
    if arr.ndim != 3 or arr.shape[2] not in (1, 3):
        raise ValueError(f"{name}: a map must be (H, W), (H, W, 1) or (H, W, 3), got {arr.shape}")
    if normal and arr.shape[2] != 3:
        raise ValueError(f"{name}: a normal map needs 3 channels, got {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name}: holds NaN or Inf")
    if normal:
        arr = arr * 0.5 + 0.5
    return mi.load_dict({**base, "bitmap": mi.Bitmap(np.ascontiguousarray(arr))})


def _lobe_maps(brdf: Any, region_mask: Any, region_brdfs: Mapping[int, Any] | None
               ) -> tuple[np.ndarray | float, ...]:
    """(m1, m2, w2) per texel (or scalars without a mask) and the common eta."""
    def two(b: Any, where: str) -> tuple[float, float, float, float]:
        try:
            b = load_brdf(b)
        except ValueError as exc:
            raise ValueError(f"{where}: {exc}") from None
        lobes = b["lobes"]
        if len(lobes) > 2:
            raise ValueError(f"{where}: the face render takes one or two lobes, got {len(lobes)}")
        if len(lobes) == 1:
            return lobes[0]["m"], lobes[0]["m"], 0.0, b["eta"]
        w2 = lobes[1]["weight"] / (lobes[0]["weight"] + lobes[1]["weight"])
        return lobes[0]["m"], lobes[1]["m"], w2, b["eta"]

    base = two(brdf if brdf is not None else {"lobes": list(DEFAULT_LOBES)}, "brdf")
    if region_mask is None or not region_brdfs:
        return base[0], base[1], base[2], base[3]
    mask = np.asarray(region_mask)
    if mask.ndim == 3:
        mask = mask[..., 0]
    if mask.ndim != 2 or not np.issubdtype(mask.dtype, np.integer):
        raise ValueError(f"region_mask: an integer label map (H, W) is needed, got {mask.dtype} {mask.shape}")
    lut = np.tile(np.array(base[:3], np.float32), (256, 1))
    eta = base[3]
    for label, b in region_brdfs.items():
        label = int(label)
        if not 0 <= label < 256:
            raise ValueError(f"region_brdfs: label {label} outside 0..255")
        m1, m2, w2, e = two(b, f"region_brdfs[{label}]")
        if abs(e - eta) > 1e-6:
            raise ValueError(f"region_brdfs[{label}]: eta {e} differs from {eta}: the face render "
                             "takes one index of refraction")
        lut[label] = (m1, m2, w2)
    per = lut[np.clip(mask, 0, 255)]
    return per[..., 0], per[..., 1], per[..., 2], eta


# ------------------------------------------------------------------------------- render


@dataclass
class FacePasses:
    """The rendered passes (linear HDR (H, W, 3) float32 radiance for unit irradiance at normal
    incidence on the framed point) and how they were made."""

    specular: np.ndarray | None
    diffuse: np.ndarray | None
    meta: dict[str, Any]


def compose(passes: FacePasses, polarization: str = "parallel") -> np.ndarray:
    """``parallel``: specular + diffuse / 2; ``cross``: diffuse / 2; ``none``: both in full."""
    spec = passes.specular
    diff = passes.diffuse
    if polarization not in ("parallel", "cross", "none"):
        raise ValueError(f"polarization must be 'parallel', 'cross' or 'none', got {polarization!r}")
    need = {"parallel": ("specular", "diffuse"), "cross": ("diffuse",), "none": ("specular", "diffuse")}
    for p in need[polarization]:
        if getattr(passes, p) is None:
            raise ValueError(f"a {polarization} image needs the {p} pass, which was not rendered")
    if polarization == "cross":
        return 0.5 * diff
    return spec + (0.5 if polarization == "parallel" else 1.0) * diff


def _mesh(mi, m: dict[str, np.ndarray], bsdf: Any) -> Any:
    props = mi.Properties()
    props["bsdf"] = bsdf
    nv, nf = len(m["positions"]), len(m["indices"])
    mesh = mi.Mesh("face", nv, nf, props, has_vertex_normals=True, has_vertex_texcoords=True)
    uv = np.asarray(m["texcoords"], np.float64).copy()
    uv[:, 1] = 1.0 - uv[:, 1]  # Mitsuba's v = 0 is the image's top row
    params = mi.traverse(mesh)
    scalar = mi.variant().startswith("scalar")

    def arr(a, dt):
        a = np.ascontiguousarray(np.asarray(a, dt).ravel())
        return a if scalar else (mi.UInt32(a) if dt == np.uint32 else mi.Float(a))

    params["vertex_positions"] = arr(m["positions"], np.float32)
    params["vertex_normals"] = arr(m["normals"], np.float32)
    params["vertex_texcoords"] = arr(uv, np.float32)
    params["faces"] = arr(m["indices"], np.uint32)
    params.update()
    return mesh


def render_face(
    mesh: Any,
    *,
    normals: Any = None,
    specular_albedo: Any = 1.0,
    brdf: Any = None,
    region_mask: Any = None,
    region_brdfs: Mapping[int, Any] | None = None,
    diffuse_albedo: Any = 0.5,
    diffuse_normals: Any = None,
    uv_origin: str = "bottom",
    width: int = 1024,
    height: int | None = None,
    spp: int = DEFAULT_SPP,
    spp_per_pass: int = 4,
    framing: str = "face",
    camera: Camera | None = None,
    light_offset_deg: float = DEFAULT_LIGHT_OFFSET_DEG,
    passes: tuple[str, ...] = FACE_PASSES,
    variant: str = "scalar_rgb",
    threads: int | None = None,
    workdir: str | os.PathLike | None = None,
    progress: Progress | None = None,
) -> FacePasses:
    """Render a face's specular and diffuse passes with Mitsuba 3 (module docstring).

    Parameters
    ----------
    mesh : mesh path (GLB/glTF/OBJ) or ``services.scan_mesh.load_mesh``'s dict.
    normals : tangent-space unit normals for the specular pass ((H, W, 3) array or EXR path,
        e.g. a synthesis output's 16K ``normals.exr``); None: the mesh's own shading normals.
    specular_albedo : rho_s, a float or a 1- or 3-channel map (array or EXR path).
    brdf, region_mask, region_brdfs : lobes (``services.brdf.load_brdf``; at most two per set)
        for the texels whose label has no entry in ``region_brdfs``; the label map selects
        per-region lobes (any size: looked up by nearest neighbour in UV).
    diffuse_albedo : the scan's diffuse albedo (float or map, linear).
    diffuse_normals : tangent-space normals of the diffuse pass (the 4K mesostructure's), or None.
    uv_origin : ``bottom`` or ``top``: which row of the maps holds t = 0 (``services.scan_mesh``).
    width, height : image size (height default: width).
    spp, spp_per_pass : samples per pixel in all, and per Mitsuba render call (the passes are
        averaged; progress is reported after each).
    framing, camera : ``face_camera``'s framing, or an explicit ``Camera``.
    passes : which of ``FACE_PASSES`` to render.
    variant : one of ``MITSUBA_VARIANTS``.
    threads : render threads (default: Mitsuba's, all cores).
    workdir : folder for the half-float copies of map files (default: a temporary folder).

    Returns
    -------
    FacePasses with ``meta``: variant, spp, size, camera, seconds per pass.
    """
    import drjit as dr

    progress = progress or noop
    height = int(height or width)
    width = int(width)
    if width < 1 or height < 1:
        raise ValueError(f"width and height must be positive, got {width}x{height}")
    spp, spp_per_pass = int(spp), int(spp_per_pass)
    if spp < 1 or spp_per_pass < 1:
        raise ValueError(f"spp and spp_per_pass must be positive, got {spp}, {spp_per_pass}")
    unknown = set(passes) - set(FACE_PASSES)
    if unknown or not passes:
        raise ValueError(f"passes must be a non-empty subset of {FACE_PASSES}, got {passes!r}")
    m = _mesh_arrays(mesh, uv_origin)
    v = select_variant(variant)
    import mitsuba as mi

    if threads:
        dr.set_thread_count(int(threads))
    cam = camera or face_camera(m["positions"], framing=framing, width=width, height=height,
                                light_offset_deg=light_offset_deg)
    tmp = None
    if workdir is None:
        tmp = tempfile.TemporaryDirectory(prefix="microgeo-face-")
        workdir = tmp.name
    work = Path(workdir)
    work.mkdir(parents=True, exist_ok=True)
    meta: dict[str, Any] = {"variant": v, "spp": spp, "width": width, "height": height,
                            "integrator": "direct (1 light sample)", "camera": cam.__dict__,
                            "seconds": {}}
    out: dict[str, np.ndarray | None] = {"specular": None, "diffuse": None}
    try:
        sensor = {
            "type": "perspective", "fov": cam.fov_deg, "fov_axis": "larger",
            "to_world": mi.ScalarTransform4f().look_at(origin=list(cam.origin), target=list(cam.target),
                                                       up=[0, 1, 0]),
            "film": {"type": "hdrfilm", "width": width, "height": height, "pixel_format": "rgb",
                     "rfilter": {"type": "box"}},
            "sampler": {"type": "independent"},
        }
        d2 = float(np.sum((np.array(cam.light) - np.array(cam.target)) ** 2))
        light = {"type": "point", "position": list(cam.light), "intensity": {"type": "rgb", "value": d2}}
        todo = [p for p in FACE_PASSES if p in passes]
        for k, name in enumerate(todo):
            t0 = time.perf_counter()
            progress(k / len(todo), f"{name} pass: loading textures")
            bsdf = _specular_bsdf(mi, normals, specular_albedo, brdf, region_mask, region_brdfs, work) \
                if name == "specular" else _diffuse_bsdf(mi, diffuse_albedo, diffuse_normals, work)
            scene = mi.load_dict({
                "type": "scene",
                "integrator": {"type": "direct", "emitter_samples": 1, "bsdf_samples": 0},
                "sensor": sensor, "light": light, "face": _mesh(mi, m, bsdf)})
            del bsdf
            acc = np.zeros((height, width, 3), np.float64)
            chunks = [spp_per_pass] * (spp // spp_per_pass) + ([spp % spp_per_pass] if spp % spp_per_pass else [])
            done = 0
            for i, n in enumerate(chunks):
                img = mi.render(scene, spp=n, seed=i)
                acc += np.asarray(img, np.float64).reshape(height, width, -1)[..., :3] * n
                done += n
                progress((k + done / spp) / len(todo), f"{name} pass: {done}/{spp} spp")
            del scene
            out[name] = (acc / spp).astype(np.float32)
            meta["seconds"][name] = round(time.perf_counter() - t0, 2)
    finally:
        if tmp is not None:
            tmp.cleanup()
    return FacePasses(out["specular"], out["diffuse"], meta)


def _specular_bsdf(mi, normals, specular_albedo, brdf, region_mask, region_brdfs, work: Path):
    m1, m2, w2, eta = _lobe_maps(brdf, region_mask, region_brdfs)
    if isinstance(specular_albedo, (int, float)):
        rho = {"type": "rgb", "value": float(specular_albedo)}
    else:
        rho = _texture(mi, specular_albedo, "specular_albedo", work)

    def scalar_or_tex(x, name):
        return float(x) if np.ndim(x) == 0 else _texture(mi, x, name, work, nearest=True)

    a1, a2 = scalar_or_tex(m1, "lobe_m1"), scalar_or_tex(m2, "lobe_m2")
    lobe = {"type": "roughconductor", "distribution": "beckmann", "eta": float(eta), "k": 0.0,
            "specular_reflectance": rho}
    inner = {"type": "blendbsdf", "weight": scalar_or_tex(w2, "lobe_w2"),
             "bsdf_0": {**lobe, "alpha": a1}, "bsdf_1": {**lobe, "alpha": a2}}
    if normals is not None:
        inner = {"type": "normalmap", "normalmap": _texture(mi, normals, "normals", work, normal=True),
                 "bsdf": inner}
    return mi.load_dict(inner)


def _diffuse_bsdf(mi, diffuse_albedo, diffuse_normals, work: Path):
    if isinstance(diffuse_albedo, (int, float)):
        rho = {"type": "rgb", "value": float(diffuse_albedo)}
    else:
        rho = _texture(mi, diffuse_albedo, "diffuse_albedo", work)
    inner = {"type": "diffuse", "reflectance": rho}
    if diffuse_normals is not None:
        inner = {"type": "normalmap",
                 "normalmap": _texture(mi, diffuse_normals, "diffuse_normals", work, normal=True),
                 "bsdf": inner}
    return mi.load_dict(inner)

