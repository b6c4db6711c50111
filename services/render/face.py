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
  Cook-Torrance V-groove of ``services.brdf``: on a flat quad lit 8 and 30 degrees off the
  view the image means agree within 0.5% (tests/test_render_face.py); they differ more
  towards the silhouettes.
- ``diffuse`` (depolarized subsurface): a Lambertian lobe with the scan's diffuse albedo on a
  coarse (4K) normal map, the paper's choice of keeping subsurface scattering at 4K.

``parallel`` = specular + diffuse / 2 and ``cross`` = diffuse / 2 (the convention of
``services.render``: a linear polarizer passes half of the depolarized light). The diffuse pass
is coupled to the specular lobe as in ``services.render`` (Kelemen and Szirmay-Kalos 2001): it
receives only what the lobe did not reflect (about 2-7% is reflected on a face): a factor per
texel for the view, computed in texture space and rendered as part of the diffuse albedo
(``services.render.coupling``).

Sampling: square counts per render call are jittered on a k x k grid of each pixel
(``stratified``): 16 samples per 4K pixel in one call are the paper's 16K render box-filtered
to 4K (one jittered sample per 16K pixel); in calls of 4, a 2 x 2 grid per call.

Textures are half floats on the renderer's side (Mitsuba's ``bitmap`` with ``format="fp16"``):
a 16K RGB normal map takes 1.6 GB instead of 3.2 GB. Maps given as files are re-encoded band by
band into a half EXR in ``workdir`` (normals as ``(n + 1) / 2``, what Mitsuba's ``normalmap``
reads), which Mitsuba reads itself, so a 16K map is never held as float32 in this process.

Tangent frames: Mitsuba's ``normalmap`` puts a map's x along the surface's ``dp/du`` and its y
along ``n x dp/du``: the map's +y towards row 0 (SPEC section 2) on charts the UV layout does
not mirror (96% of the Lee Perry-Smith triangles; the mirrored rest see y flipped).
Texture coordinates follow ``services.scan_mesh``'s ``uv_origin``.

Variant: ``"auto"`` (the default) takes ``llvm_ad_rgb``, Mitsuba's JIT-compiled vectorized
CPU renderer, where ``services.render.llvm.usable()`` finds an LLVM that compiles the Beckmann
``roughconductor`` (Debian 12's default LLVM 15 aborts the process on it; libllvm19 does not),
and ``scalar_rgb`` (the tiled CPU renderer, one thread per core) otherwise; the two agree to
the sampling noise. The JIT variant holds every sample of a render call at once, so its calls
are cut to at most ``LLVM_MAX_LANES`` samples (4 per pixel at 4096^2), and it keeps about
three times a map's half floats while rendering, so ``"auto"`` takes ``scalar_rgb`` for maps
larger than ``LLVM_AUTO_MAX_TEXELS`` (8192^2: the 16K maps of a synthesis). The render is cut into
passes of ``spp_per_pass`` samples with different seeds, averaged (progress per pass).

References
----------
.. [1] G. Graham et al., "Measurement-Based Synthesis of Facial Microgeometry", Eurographics
       2013, section 6 (renders at 16K filtered to 4K, subsurface at 4K, parallel polarized).
.. [2] W. Jakob et al., "Mitsuba 3 renderer", https://mitsuba-renderer.org (3.5+).
.. [3] B. Walter et al., "Microfacet Models for Refraction through Rough Surfaces", EGSR 2007
       (Beckmann D, Smith shadowing).
"""

from __future__ import annotations

import hashlib
import math
import os
import tempfile
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from services.brdf import DEFAULT_LOBES, load_brdf
from services.progress import Progress, noop
from services.regions import REGION_LABELS
from services.render import llvm
from services.render.coupling import MAX_SIDE, DiffuseCoupling, read_map
from services.render.setup import POLARIZATIONS

llvm.prepare()  # before Dr.Jit's first import in this process: it loads libLLVM then

__all__ = [
    "FACE_PASSES",
    "FIGURES",
    "MITSUBA_VARIANTS",
    "FacePasses",
    "compose",
    "face_camera",
    "face_figures",
    "render_face",
    "render_face_views",
    "select_variant",
]

#: Mitsuba variants the face render uses ("auto" picks one: module docstring).
MITSUBA_VARIANTS = ("scalar_rgb", "llvm_ad_rgb")
#: Samples per render call in ``llvm_ad_rgb`` (each is a lane of the JIT's wavefront: 4 per
#: pixel at 4096^2 peaked at 3.0 GiB with the scan's 4K maps).
LLVM_MAX_LANES = 4096 * 4096 * 4
#: The largest map ``variant="auto"`` renders with ``llvm_ad_rgb``: the 4K head peaked at 4.4 GiB
#: from 8192^2 maps (41 s; scalar_rgb 88 s, 2.4 GiB) but at 9.6 GiB from 16384^2 (89 s; scalar_rgb
#: 130 s, 4.35 GiB), over the render's 6 GiB goal, so 16K maps take scalar_rgb.
LLVM_AUTO_MAX_TEXELS = 8192 * 8192
FACE_PASSES = ("specular", "diffuse")
DEFAULT_SPP = 16
#: Mitsuba's sampler for square sample counts (``render_face_views``).
SAMPLER = "stratified"
DEFAULT_LIGHT_OFFSET_DEG = 8.0
_BAND = 1024  # rows per band when re-encoding a map file


def select_variant(variant: str = "auto") -> str:
    """Set and return the Mitsuba variant: one of ``MITSUBA_VARIANTS``, or ``"auto"``.

    ``"auto"``: ``llvm_ad_rgb`` where ``services.render.llvm.usable()``, else ``scalar_rgb``.
    Asking for ``llvm_ad_rgb`` where it is not usable is a ValueError that says why.
    """
    if variant != "auto" and variant not in MITSUBA_VARIANTS:
        raise ValueError(f"variant must be 'auto' or one of {MITSUBA_VARIANTS}, got {variant!r}")
    if variant != "scalar_rgb":
        ok, why = llvm.usable()
        if variant == "llvm_ad_rgb" and not ok:
            raise ValueError(f"variant llvm_ad_rgb is not usable here: {why}")
        variant = "llvm_ad_rgb" if ok else "scalar_rgb"
    import mitsuba as mi

    mi.set_variant(variant)
    return variant


# ------------------------------------------------------------------------------- inputs


def front_basis(front: Any) -> np.ndarray | None:
    """The face's front as a (3, 3) basis, rows image right, image up, towards the camera in
    the mesh's axes (``services.landmarks.as_basis``): a view name (``"-y/+z"``: a z-up mesh
    facing -y) or rows (a scan import's ``front``, found from the landmarks or stated); None:
    the mesh's own axes (+z front, +y up, glTF's)."""
    if front is None:
        return None
    from services.landmarks import as_basis

    try:
        return as_basis(front)
    except ValueError as exc:
        raise ValueError(f"front: {exc}") from None


def _mesh_arrays(mesh: Any, uv_origin: str, front: Any = None) -> dict[str, np.ndarray]:
    """The mesh's arrays, its positions and normals in the face's frame (``front_basis``:
    x right, y up, z towards the camera), which the cameras assume."""
    from services.scan_mesh import _flip_uv, load_mesh

    m = load_mesh(mesh) if isinstance(mesh, (str, os.PathLike)) else dict(mesh)
    for key in ("positions", "normals", "texcoords", "indices"):
        if key not in m:
            raise ValueError(f"mesh: missing {key!r} (services.scan_mesh.load_mesh returns them)")
    b = front_basis(front)
    if b is not None:
        m["positions"] = np.asarray(m["positions"], np.float64) @ b.T
        m["normals"] = np.asarray(m["normals"], np.float64) @ b.T
    return _flip_uv(m, uv_origin)


@dataclass(frozen=True)
class Camera:
    """A frontal pinhole camera: ``origin`` looks at ``target`` with ``fov_deg`` across the
    wider image side, up +y; ``light``: the point light's position (beside the lens)."""

    origin: tuple[float, float, float]
    target: tuple[float, float, float]
    fov_deg: float
    light: tuple[float, float, float]


#: the share of the face regions' box added on each side by the ``face`` framing
FACE_MARGIN = 0.08
#: the ``closeup`` framing's square side over the height of the nose region it is centred on
#: (eyes to mouth: the nose and the cheeks beside it, where the glints show)
CLOSEUP_NOSE_HEIGHTS = 1.6


def _vertex_labels(m: dict[str, np.ndarray], region_mask: Any) -> np.ndarray | None:
    """Each vertex's region label, read from ``region_mask`` at its texture coordinate (the
    mesh's coordinates after ``uv_origin``: row ``(1 - t) H``); None without a mask."""
    if region_mask is None:
        return None
    mask = np.asarray(region_mask)
    if mask.ndim == 3:
        mask = mask[..., 0]
    h, w = mask.shape[:2]
    uv = np.asarray(m["texcoords"], np.float64)
    col = np.clip(np.floor(uv[:, 0] * w), 0, w - 1).astype(np.int64)
    row = np.clip(np.floor((1.0 - uv[:, 1]) * h), 0, h - 1).astype(np.int64)
    return mask[row, col]


def face_camera(positions: np.ndarray, *, framing: str = "face", width: int = 1, height: int = 1,
                light_offset_deg: float = DEFAULT_LIGHT_OFFSET_DEG,
                labels: np.ndarray | None = None) -> Camera:
    """Frame a head seen from +z (the face towards +z, +y up).

    ``framing``: ``face`` (the face), ``closeup`` (cheeks and nose) or ``mesh`` (everything).
    With ``labels`` (each position's region label, SPEC section 3; ``_vertex_labels``) the face
    is what the region mask labels, ``FACE_MARGIN`` of its box added on each side, and the
    closeup a square ``CLOSEUP_NOSE_HEIGHTS`` times the nose region's height centred on it,
    whatever else the mesh holds (a bust, a head alone, a face cut out). Without them a bust is
    assumed: the face is the top 62% of the mesh's height (the Lee Perry-Smith scan down to the
    chin), the closeup eyes to mouth across the middle 44% of the head's width. ``positions`` (n, 3) in the mesh's units. The light is
    ``light_offset_deg`` above the lens, both aimed at the box's centre (on the front quarter
    of its depth); the point light's irradiance is 1 at normal incidence there.
    """
    if framing not in ("face", "closeup", "mesh"):
        raise ValueError(f"framing must be 'face', 'closeup' or 'mesh', got {framing!r}")
    p = np.asarray(positions, np.float64)
    lo, hi = p.min(0), p.max(0)
    tall = hi[1] - lo[1]
    sel = p
    lab = None if labels is None else np.asarray(labels).ravel()
    if lab is not None and lab.shape[0] != p.shape[0]:
        raise ValueError(f"labels: one per position expected, got {lab.shape[0]} for {p.shape[0]}")
    face = None if lab is None else lab > 0
    margin = 0.0
    if framing == "face" and face is not None and np.count_nonzero(face) >= 3:
        sel, margin = p[face], FACE_MARGIN
    elif framing == "closeup" and lab is not None and np.count_nonzero(
            nose := lab == REGION_LABELS["nose"]) >= 3:
        n_lo, n_hi = p[nose].min(0), p[nose].max(0)
        c, half_side = 0.5 * (n_lo + n_hi), 0.5 * CLOSEUP_NOSE_HEIGHTS * (n_hi[1] - n_lo[1])
        near = np.all(np.abs(p[:, :2] - c[:2]) <= half_side, axis=1) & (lab > 0)
        sel = np.concatenate([p[near], [c - [half_side, half_side, 0], c + [half_side, half_side, 0]]])
    elif framing != "mesh":
        # a head and shoulders bust: the head is the top 62% (chin down to ~0.6 of the height)
        sel = p[p[:, 1] > hi[1] - 0.62 * tall]
        if framing == "closeup":
            # eyes to mouth (a quarter of a bust's height below its top to a half), the middle
            # of the head's width: cheeks and nose, where the glints show the microstructure
            xc = 0.5 * (sel[:, 0].min() + sel[:, 0].max())
            wid = sel[:, 0].max() - sel[:, 0].min()
            y = sel[:, 1]
            sel = sel[(y < hi[1] - 0.24 * tall) & (y > hi[1] - 0.5 * tall)
                      & (np.abs(sel[:, 0] - xc) < 0.22 * wid)]
    blo, bhi = sel.min(0), sel.max(0)
    centre = 0.5 * (blo + bhi)
    half = 0.5 * (bhi - blo)[:2] * (1.05 + 2 * margin)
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
    spec.attribute("compression", "none")  # a scratch copy: fast to write and for Mitsuba to read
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
        st = path.stat()
        tag = hashlib.sha1(f"{path.resolve()}|{st.st_size}|{st.st_mtime_ns}|{normal}".encode()).hexdigest()[:12]
        enc = workdir / f"{name}-{tag}.fp16.exr"  # made once per source file and workdir
        if not enc.is_file():
            _exr_band_encoder(path, enc.with_suffix(".part.exr"), normal=normal)
            os.replace(enc.with_suffix(".part.exr"), enc)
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


def _lobe_lut(brdf: Any, region_mask: Any, region_brdfs: Mapping[int, Any] | None
              ) -> tuple[np.ndarray, float, np.ndarray | None]:
    """The lobes as the specular pass renders them: a (256, 3) table of (m1, m2, w2) per label
    (the weights normalized to sum to 1; labels without an entry in ``region_brdfs`` take
    ``brdf``'s), the common eta, and the integer label map (None without per-region lobes)."""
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
    lut = np.tile(np.array(base[:3], np.float32), (256, 1))
    eta = base[3]
    if region_mask is None or not region_brdfs:
        return lut, eta, None
    mask = np.asarray(region_mask)
    if mask.ndim == 3:
        mask = mask[..., 0]
    if mask.ndim != 2 or not np.issubdtype(mask.dtype, np.integer):
        raise ValueError(f"region_mask: an integer label map (H, W) is needed, got {mask.dtype} {mask.shape}")
    for label, b in region_brdfs.items():
        label = int(label)
        if not 0 <= label < 256:
            raise ValueError(f"region_brdfs: label {label} outside 0..255")
        m1, m2, w2, e = two(b, f"region_brdfs[{label}]")
        if abs(e - eta) > 1e-6:
            raise ValueError(f"region_brdfs[{label}]: eta {e} differs from {eta}: the face render "
                             "takes one index of refraction")
        lut[label] = (m1, m2, w2)
    return lut, eta, np.clip(mask, 0, 255)


def _lobe_maps(brdf: Any, region_mask: Any, region_brdfs: Mapping[int, Any] | None
               ) -> tuple[np.ndarray | float, ...]:
    """(m1, m2, w2) per texel (or scalars without a mask) and the common eta."""
    lut, eta, mask = _lobe_lut(brdf, region_mask, region_brdfs)
    if mask is None:
        return float(lut[0, 0]), float(lut[0, 1]), float(lut[0, 2]), eta
    per = lut[mask]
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
    if polarization not in POLARIZATIONS:
        raise ValueError(f"polarization must be one of {POLARIZATIONS}, got {polarization!r}")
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


def render_face(mesh: Any, *, camera: Camera | None = None, framing: str = "face",
                **kwargs: Any) -> FacePasses:
    """Render a face's specular and diffuse passes with Mitsuba 3 (module docstring); one view
    (``framing`` or ``camera``) of :func:`render_face_views`, whose parameters it takes."""
    return render_face_views(mesh, [camera or framing], **kwargs)[0]


def render_face_views(
    mesh: Any,
    views: Sequence[str | Camera] = ("face",),
    *,
    normals: Any = None,
    specular_albedo: Any = 1.0,
    brdf: Any = None,
    region_mask: Any = None,
    region_brdfs: Mapping[int, Any] | None = None,
    diffuse_albedo: Any = 0.5,
    diffuse_normals: Any = None,
    uv_origin: str = "bottom",
    front: Any = None,
    width: int = 1024,
    height: int | None = None,
    spp: int = DEFAULT_SPP,
    spp_per_pass: int = 4,
    diffuse_spp: int | None = None,
    light_offset_deg: float = DEFAULT_LIGHT_OFFSET_DEG,
    passes: tuple[str, ...] = FACE_PASSES,
    coupling: bool = True,
    variant: str = "auto",
    threads: int | None = None,
    workdir: str | os.PathLike | None = None,
    progress: Progress | None = None,
) -> list[FacePasses]:
    """Render a face's passes from several views, the textures loaded once per pass.

    Parameters
    ----------
    mesh : mesh path (GLB/glTF/OBJ) or ``services.scan_mesh.load_mesh``'s dict.
    views : framings of ``face_camera`` (``face``, ``closeup``, ``mesh``) or ``Camera``s.
    normals : tangent-space unit normals for the specular pass ((H, W, 3) array or EXR path,
        e.g. a synthesis output's 16K ``normals.exr``); None: the mesh's own shading normals.
    specular_albedo : rho_s, a float or a 1- or 3-channel map (array or EXR path).
    brdf, region_mask, region_brdfs : lobes (``services.brdf.load_brdf``; at most two per set)
        for the texels whose label has no entry in ``region_brdfs``; the label map selects
        per-region lobes (any size: looked up by nearest neighbour in UV).
    diffuse_albedo : the scan's diffuse albedo (float or map, linear).
    diffuse_normals : tangent-space normals of the diffuse pass (the 4K mesostructure's), or None.
    uv_origin : ``bottom`` or ``top``: which row of the maps holds t = 0 (``services.scan_mesh``).
    front : the face's front (``front_basis``: a view name such as ``"-y/+z"`` or a scan
        import's ``front``); None: +z front, +y up. The framings look at it.
    width, height : image size (height default: width).
    spp, spp_per_pass : samples per pixel in all, and per Mitsuba render call (the calls are
        averaged; progress is reported after each).
    diffuse_spp : samples per pixel of the diffuse pass (default ``spp``): its 4K normals and
        albedo vary slowly across a pixel, so fewer samples do.
    passes : which of ``FACE_PASSES`` to render.
    coupling : the diffuse pass receives only what the specular lobe (``specular_albedo``,
        ``brdf``, ``region_brdfs``) did not reflect, as in ``services.render``
        (``services.render.coupling``); False: all of the light.
    variant : ``"auto"`` or one of ``MITSUBA_VARIANTS`` (``select_variant``; ``"auto"`` takes
        ``scalar_rgb`` where a map of the passes has more than ``LLVM_AUTO_MAX_TEXELS``); in
        ``llvm_ad_rgb`` a render call takes at most ``LLVM_MAX_LANES`` samples, so
        ``spp_per_pass`` may be cut (the samples in all are the same).
    threads : render threads (default: Mitsuba's, all cores).
    workdir : folder for the half-float copies of map files (default: a temporary folder).

    Returns
    -------
    One FacePasses per view, with ``meta``: variant, spp, spp_per_call (after the JIT's cut),
    size, camera, seconds per pass.
    """
    import drjit as dr

    progress = progress or noop
    height = int(height or width)
    width = int(width)
    if width < 1 or height < 1:
        raise ValueError(f"width and height must be positive, got {width}x{height}")
    spp, spp_per_pass = int(spp), int(spp_per_pass)
    dspp = int(diffuse_spp or spp)
    if spp < 1 or spp_per_pass < 1 or dspp < 1:
        raise ValueError(f"spp, spp_per_pass and diffuse_spp must be positive, got {spp}, "
                         f"{spp_per_pass}, {diffuse_spp}")
    unknown = set(passes) - set(FACE_PASSES)
    if unknown or not passes:
        raise ValueError(f"passes must be a non-empty subset of {FACE_PASSES}, got {passes!r}")
    if not views:
        raise ValueError("views: at least one framing or camera")
    m = _mesh_arrays(mesh, uv_origin, front)
    if variant == "auto":  # the JIT variant's maps cost it about 3 times their half floats
        maps = ([normals, specular_albedo] if "specular" in passes else []) + \
            ([diffuse_albedo, diffuse_normals] if "diffuse" in passes else [])
        if max(map(_texels, maps), default=0) > LLVM_AUTO_MAX_TEXELS:
            variant = "scalar_rgb"
    v = select_variant(variant)
    import mitsuba as mi

    if v == "llvm_ad_rgb":
        spp_per_pass = min(spp_per_pass, max(1, LLVM_MAX_LANES // (width * height)))
    if threads:
        dr.set_thread_count(int(threads))
    labels = _vertex_labels(m, region_mask)
    cams = [c if isinstance(c, Camera) else
            face_camera(m["positions"], framing=c, width=width, height=height,
                        light_offset_deg=light_offset_deg, labels=labels) for c in views]
    tmp = None
    if workdir is None:
        tmp = tempfile.TemporaryDirectory(prefix="microgeo-face-")
        workdir = tmp.name
    work = Path(workdir)
    work.mkdir(parents=True, exist_ok=True)
    metas = [{"variant": v, "spp": spp, "diffuse_spp": dspp, "spp_per_call": spp_per_pass,
              "width": width, "height": height,
              "integrator": "direct (1 light sample, no indirect light)", "camera": cam.__dict__,
              "sampler": _sampler_name(spp, spp_per_pass, dspp),
              "coupling": bool(coupling and "diffuse" in passes),
              "seconds": {}} for cam in cams]
    out: list[dict[str, np.ndarray | None]] = [{"specular": None, "diffuse": None} for _ in cams]

    def sensor(cam: Camera, n: int) -> dict[str, Any]:
        # a square count of samples is jittered on an n = k x k grid of the pixel (a pixel
        # rendered at k times the resolution, box filtered), any other independently
        square = round(math.sqrt(n)) ** 2 == n
        return {
            "type": "perspective", "fov": cam.fov_deg, "fov_axis": "larger",
            "to_world": mi.ScalarTransform4f().look_at(origin=list(cam.origin),
                                                       target=list(cam.target), up=[0, 1, 0]),
            "film": {"type": "hdrfilm", "width": width, "height": height,
                     "pixel_format": "rgb", "rfilter": {"type": "box"}},
            "sampler": {"type": SAMPLER if square else "independent", "sample_count": n},
        }

    try:
        todo = [p for p in FACE_PASSES if p in passes]
        steps = len(todo) * len(cams)
        for k, name in enumerate(todo):
            n_spp = spp if name == "specular" else dspp
            chunks = _chunks(n_spp, spp_per_pass)
            t0 = time.perf_counter()
            progress(k * len(cams) / steps, f"{name} pass: loading textures")
            coupled = None
            face_shape = None
            if name == "diffuse" and coupling:
                progress(k * len(cams) / steps, f"{name} pass: coupling to the specular lobe")
                coupled = _CoupledAlbedo(m, diffuse_albedo, diffuse_normals, specular_albedo, brdf,
                                         region_mask, region_brdfs)
            else:
                bsdf = _specular_bsdf(mi, normals, specular_albedo, brdf, region_mask, region_brdfs,
                                      work) if name == "specular" else \
                    _diffuse_bsdf(mi, diffuse_albedo, diffuse_normals, work)
                face_shape = _mesh(mi, m, bsdf)
                del bsdf
            t_load = time.perf_counter() - t0
            for j, cam in enumerate(cams):
                t1 = time.perf_counter()
                if coupled is not None:  # the albedo times this view's coupling factor
                    face_shape = _mesh(mi, m, _diffuse_bsdf(mi, coupled(cam), diffuse_normals, work))
                d2 = float(np.sum((np.array(cam.light) - np.array(cam.target)) ** 2))
                direct = {"type": "direct", "emitter_samples": 1, "bsdf_samples": 0}
                scenes = {}
                acc = np.zeros((height, width, 3), np.float64)
                done = 0
                for i, n in enumerate(chunks):
                    if n not in scenes:  # the sampler's grid is part of the scene
                        scenes[n] = mi.load_dict({
                            "type": "scene",
                            "integrator": direct,
                            "sensor": sensor(cam, n),
                            "light": {"type": "point", "position": list(cam.light),
                                      "intensity": {"type": "rgb", "value": d2}},
                            "face": face_shape})
                    img = np.asarray(mi.render(scenes[n], spp=n, seed=i)).reshape(height, width, -1)
                    acc += img[..., :3].astype(np.float64) * n
                    del img
                    done += n
                    progress((k * len(cams) + j + done / n_spp) / steps,
                             f"{name} pass, view {j + 1}/{len(cams)}: {done}/{n_spp} spp")
                del scenes
                if coupled is not None:
                    face_shape = None
                out[j][name] = (acc / n_spp).astype(np.float32)
                metas[j]["seconds"][name] = round(time.perf_counter() - t1 + t_load * (j == 0), 2)
            del face_shape
    finally:
        if tmp is not None:
            tmp.cleanup()
    return [FacePasses(o["specular"], o["diffuse"], meta) for o, meta in zip(out, metas)]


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


def _chunks(n: int, per: int) -> list[int]:
    return [per] * (n // per) + ([n % per] if n % per else [])


def _sampler_name(spp: int, per: int, dspp: int) -> str:
    """``SAMPLER`` when every render call's count is a square (``stratified`` then jitters it
    on a grid), else which calls are independent."""
    sq = [round(math.sqrt(c)) ** 2 == c for n in (spp, dspp) for c in _chunks(n, per)]
    return SAMPLER if all(sq) else ("independent" if not any(sq) else f"{SAMPLER} and independent")


def _texels(value: Any) -> int:
    """A map's texel count for the variant's choice (0: no map, or one the load will refuse)."""
    try:
        shape = _map_shape(value)
    except (OSError, ValueError, RuntimeError):
        return 0
    return 0 if shape is None else int(shape[0]) * int(shape[1])


def _map_shape(value: Any) -> tuple[int, int] | None:
    if value is None or isinstance(value, (int, float)):
        return None
    if isinstance(value, (str, os.PathLike)):
        from services.exr_tiles import image_info

        info = image_info(value)
        return int(info["height"]), int(info["width"])
    return tuple(np.shape(value)[:2])


class _CoupledAlbedo:
    """The diffuse albedo times a view's coupling factor (``services.render.coupling``): the
    factor on the albedo map's texels (else the diffuse normals', the specular albedo's, or
    1024^2), at most ``MAX_SIDE`` a side; an albedo map with more texels keeps them and the
    factor is interpolated (bilinear) onto them."""

    def __init__(self, m, diffuse_albedo, diffuse_normals, specular_albedo, brdf, region_mask,
                 region_brdfs) -> None:
        shape = next((s for s in map(_map_shape, (diffuse_albedo, diffuse_normals, specular_albedo))
                      if s is not None), (1024, 1024))
        f = max(1.0, max(shape) / MAX_SIDE)
        grid = (max(1, round(shape[0] / f)), max(1, round(shape[1] / f)))
        lut, eta, labels = _lobe_lut(brdf, region_mask, region_brdfs)
        self.coupling = DiffuseCoupling(m, shape=grid, lobe_lut=lut, eta=eta, region_mask=labels,
                                        specular_albedo=specular_albedo,
                                        diffuse_normals=diffuse_normals)
        self.rho = None if isinstance(diffuse_albedo, (int, float)) else \
            read_map(diffuse_albedo, "diffuse_albedo", max_side=2 * MAX_SIDE)
        self.value = float(diffuse_albedo) if self.rho is None else None
        if self.rho is not None and self.rho.shape[2] not in (1, 3):
            raise ValueError(f"diffuse_albedo: 1 or 3 channels expected, got {self.rho.shape[2]}")

    def __call__(self, cam: Camera) -> np.ndarray:
        k = self.coupling.factor(light=cam.light, origin=cam.origin)
        if self.rho is None:
            return k * self.value
        import cv2

        h, w = self.rho.shape[:2]
        if k.shape[:2] != (h, w):
            k = cv2.resize(k, (w, h), interpolation=cv2.INTER_LINEAR).reshape(h, w, -1)
        return self.rho * k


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



# ------------------------------------------------------------------------------ figures

#: The paper's face figures: file stem, panels (label, pass key), framing, caption.
FIGURES = {
    "fig08_meso_vs_synthesized": ((("mesostructure only", "meso"), ("synthesized", "synth")),
                                  "closeup", ("Mesostructure only against synthesized microstructure "
                                             "(Graham et al. 2013, Fig. 8)")),
    "fig09_alpha": ((("alpha 1.0", "alpha1"), ("this synthesis", "synth")), "closeup",
                    "Synthesis with alpha 1.0 (the exemplar alone) against this job's alpha (Fig. 9)"),
    "fig10_brdf_scales": ((("meso-scale BRDF, mesostructure", "meso_wide"),
                           ("micro-scale BRDF, microstructure", "synth")), "closeup",
                          ("Meso-scale BRDF on the mesostructure against the micro-scale BRDF on the "
                          "synthesized microstructure (Fig. 10)")),
    "fig12_face": ((("parallel polarized", "synth"), ("cross polarized", "cross")), "face",
                   "The full face, parallel and cross polarized (Fig. 12)"),
}
_GAP = 8  # black pixels between panels


def face_figures(
    mesh: Any,
    out_dir: str | os.PathLike,
    *,
    synthesis: Mapping[str, Any],
    meso_displacement: Any,
    compare: Mapping[str, Any] | None = None,
    alpha: float | None = None,
    diffuse_albedo: Any = 0.5,
    brdf: Any = None,
    region_mask: Any = None,
    region_brdfs: Mapping[int, Any] | None = None,
    uv_origin: str = "bottom",
    front: Any = None,
    figures: Sequence[str] = tuple(FIGURES),
    width: int = 1024,
    spp: int = DEFAULT_SPP,
    diffuse_spp: int | None = None,
    variant: str = "auto",
    workdir: str | os.PathLike | None = None,
    progress: Progress | None = None,
) -> dict[str, Any]:
    """The paper's face figures (``FIGURES``), each an EXR (linear, panels side by side) and a
    PNG preview (one exposure for all panels, labelled), plus a PNG per panel for the zoom.

    Parameters
    ----------
    mesh : the scan's mesh (path or ``load_mesh`` dict).
    out_dir : where ``<figure>.exr``, ``<figure>.png``, ``<figure>_<panel>.png`` and
        ``face_renders.json`` are written.
    synthesis : the synthesis output: ``normals`` (16K tangent-space normals, EXR path or
        array) and ``specular_albedo``; ``displacement`` (for the microgeometry's RMS slope).
    meso_displacement : the scan's mesostructure (an EXR path carrying its pitch, or an
        ``Image``): its normals are the diffuse pass's 4K normals and Figs. 8 and 10's
        mesostructure-only specular normals.
    compare : Fig. 9's alpha 1.0 synthesis (``normals``, ``specular_albedo``); without it
        Fig. 9 is skipped (named in ``skipped``).
    alpha : this synthesis' alpha (Fig. 9's label).
    diffuse_albedo, brdf, region_mask, region_brdfs, uv_origin, front : as
        ``render_face_views``.
    figures : which of ``FIGURES``.
    width, spp, diffuse_spp : each panel's size (square) and samples per pixel (the diffuse
        pass: ``diffuse_spp``, default ``spp``).
    variant : Mitsuba's, for every render (``render_face_views``: ``"auto"`` chooses per render).

    Returns
    -------
    dict: ``figures`` {stem: {"exr", "png", "panels", "caption"}}, ``skipped`` {stem: why},
    ``meso_scale_lobes`` (Fig. 10), ``micro_rms_slope``, ``front`` (the face's front the
    cameras looked at, None: the mesh's axes), ``variant`` (those used, joined by
    ``+``), ``variants`` and ``seconds`` (per pass and view), ``spp``, ``width``.

    Notes
    -----
    Fig. 10's meso-scale lobes are ``services.preview.meso_scale_lobes``: each lobe widened by
    the RMS slope the mesostructure lacks, ``s^2 = s_16K^2 - s_meso^2`` (the conventional
    approach: a BRDF fitted at 4K absorbs the unresolved microgeometry). The diffuse pass is
    the same for every figure of a framing and rendered once.
    """
    import json

    from services import imageio, preview
    from services.render.geometry import normals_from_displacement
    from services.render.inputs import Displacement

    progress = progress or noop
    unknown = [f for f in figures if f not in FIGURES]
    if unknown:
        raise ValueError(f"figures: unknown {unknown}; known {list(FIGURES)}")
    for key in ("normals", "specular_albedo"):
        if synthesis.get(key) is None:
            raise ValueError(f"synthesis: missing {key!r}")
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    skipped: dict[str, str] = {}
    figs = [f for f in figures]
    if "fig09_alpha" in figs and not compare:
        figs.remove("fig09_alpha")
        skipped["fig09_alpha"] = "needs an alpha 1.0 synthesis of the same scan (compare)"
    meso = Displacement(meso_displacement, None)
    meso_n = normals_from_displacement(meso.block(0, meso.shape[0], 0, meso.shape[1], 0),
                                       pixel_size_um=meso.dx)
    fb = front_basis(front)
    m = _mesh_arrays(mesh, uv_origin, fb)
    base = brdf if brdf is not None else {"lobes": list(DEFAULT_LOBES)}
    # which specular renders each framing needs
    needs: dict[str, set[str]] = {}
    for f in figs:
        panels, framing, _ = FIGURES[f]
        needs.setdefault(framing, set()).update(k for _, k in panels if k != "cross")
    keys = sorted(set().union(*needs.values())) if needs else []
    result: dict[str, Any] = {"figures": {}, "skipped": skipped, "seconds": {}, "variants": {},
                              "front": None if fb is None else fb.tolist()}
    wide_brdf, wide_regions = base, region_brdfs
    if "meso_wide" in keys:
        disp = synthesis.get("displacement")
        if disp is None:
            raise ValueError("synthesis: Fig. 10 needs its 'displacement' (the RMS slope)")
        s_micro = math.sqrt(max(0.0, preview.rms_slope(disp) ** 2 - preview.rms_slope(meso_displacement) ** 2))
        b = load_brdf(base)
        wide_brdf = {"lobes": preview.meso_scale_lobes(b["lobes"], s_micro), "eta": b["eta"]}
        wide_regions = {k: {"lobes": preview.meso_scale_lobes(load_brdf(v)["lobes"], s_micro),
                            "eta": load_brdf(v)["eta"]} for k, v in (region_brdfs or {}).items()}
        result["micro_rms_slope"] = round(s_micro, 5)
        result["meso_scale_lobes"] = {"default": wide_brdf["lobes"],
                                      **{str(k): v["lobes"] for k, v in wide_regions.items()}}
    spec_inputs = {
        "synth": {"normals": synthesis["normals"], "specular_albedo": synthesis["specular_albedo"],
                      "brdf": base, "region_brdfs": region_brdfs},
        "meso": {"normals": meso_n, "specular_albedo": synthesis["specular_albedo"], "brdf": base,
                     "region_brdfs": region_brdfs},
        "meso_wide": {"normals": meso_n, "specular_albedo": synthesis["specular_albedo"], "brdf": wide_brdf,
                          "region_brdfs": wide_regions},
        "alpha1": {"normals": (compare or {}).get("normals"),
                       "specular_albedo": (compare or {}).get("specular_albedo"), "brdf": base,
                       "region_brdfs": region_brdfs},
    }
    framings = sorted(needs)
    steps = len(keys) + 1
    # ``m`` has its texture coordinates flipped after ``uv_origin`` already
    common = {"region_mask": region_mask, "uv_origin": "bottom", "width": width, "spp": spp,
              "workdir": workdir, "variant": variant}
    images: dict[tuple[str, str], np.ndarray] = {}
    meta: dict[str, Any] = {}
    for i, key in enumerate(keys):
        views = [fr for fr in framings if key in needs[fr]]
        got = render_face_views(m, views, passes=("specular",), **spec_inputs[key], **common,
                                progress=_scaled(progress, i / steps, (i + 1) / steps, key))
        for fr, p in zip(views, got):
            images[(key, fr)] = p.specular
            result["seconds"][f"{key}/{fr}"] = p.meta["seconds"]["specular"]
            result["variants"][f"{key}/{fr}"] = p.meta["variant"]
            meta = p.meta
    # one diffuse pass per framing for every figure, coupled to the synthesis' specular albedo
    # and micro-scale lobes (Fig. 10's wider meso-scale lobes are not coupled separately)
    got = render_face_views(m, framings, passes=("diffuse",), diffuse_albedo=diffuse_albedo,
                            diffuse_normals=meso_n, diffuse_spp=diffuse_spp,
                            specular_albedo=synthesis["specular_albedo"], brdf=base,
                            region_brdfs=region_brdfs, **common,
                            progress=_scaled(progress, len(keys) / steps, 1.0, "diffuse"))
    diffuse = {fr: p.diffuse for fr, p in zip(framings, got)}
    for fr, p in zip(framings, got):
        result["seconds"][f"diffuse/{fr}"] = p.meta["seconds"]["diffuse"]
        result["variants"][f"diffuse/{fr}"] = p.meta["variant"]
    for f in figs:
        panels, framing, caption = FIGURES[f]
        imgs = []
        for label, key in panels:
            passes = FacePasses(images.get((key, framing)), diffuse[framing], {})
            imgs.append((label if key != "synth" or f != "fig09_alpha" or alpha is None
                         else f"alpha {alpha:g}", compose(passes, "cross" if key == "cross" else "parallel")))
        gap = np.zeros((imgs[0][1].shape[0], _GAP, 3), np.float32)
        strip = np.concatenate([x for _, img in imgs for x in (img, gap)][:-1], axis=1)
        exr = imageio.write_exr(out / f"{f}.exr", strip, kind="render", pixel_size_um=None,
                                half=True, source="microgeo services.render.face (Mitsuba 3)",
                                extra={"microgeo:panels": json.dumps([lb for lb, _ in imgs])})
        exposure = preview.auto_exposure(strip)
        png = imageio.write_png(out / f"{f}.png", preview.comparison_strip(
            imgs, height=imgs[0][1].shape[0], exposure=exposure, gap=_GAP))
        pan = {}
        for (label, key), (_, img) in zip(panels, imgs):
            pan[key] = str(imageio.write_png(out / f"{f}_{key}.png", preview.tone_map(img, exposure=exposure)))
        result["figures"][f] = {"exr": str(exr), "png": str(png), "panels": pan, "caption": caption,
                                "labels": [lb for lb, _ in imgs], "framing": framing}
    result.update({k: meta.get(k) for k in ("spp", "width", "height", "integrator")})
    result["variant"] = "+".join(sorted(set(result["variants"].values())))
    result["polarization"] = "parallel = specular + diffuse / 2, cross = diffuse / 2 (separate passes)"
    (out / "face_renders.json").write_text(json.dumps(result, indent=2))
    progress(1.0, f"{len(result['figures'])} face figures")
    return result


def _scaled(progress: Progress, a: float, b: float, what: str) -> Progress:
    return lambda f, msg="": progress(a + (b - a) * f, f"{what}: {msg}")
