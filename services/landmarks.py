"""Facial landmarks on a scan's mesh, and the region mask grown from them (issue 17, item 3).

A region mask (SPEC section 3) is usually drawn by an artist. Where none is given, this module
makes one from the scan itself:

1. :func:`render_frontal`: an orthographic z-buffered render of the textured mesh, keeping per
   pixel the texture coordinate and the depth, so that image positions map back to texture
   space. :func:`find_face_view` finds the axis view the face is upright in whatever the mesh's
   up and forward (glTF's +z/+y first, then all 24), :func:`frontal_view` turns it to face the
   eyes (a head turned or rolled on its mesh).
2. :func:`detect_landmarks`: the 468 face-mesh landmarks of MediaPipe's face-landmark model
   (``face_landmark.tflite`` of the legacy face-mesh solution, Kartynnik et al. 2019), run with
   OpenCV's DNN module (``cv2.dnn.readNetFromTFLite``, no MediaPipe runtime). The face's box is
   searched over a few crops of the render's silhouette and refined from the landmarks, as
   MediaPipe's own tracking does (the eye corners give the roll, 1.5x the landmarks' box).
3. :func:`regions_from_landmarks`: the six regions as polygons of landmark indices
   (:data:`REGION_POLYGONS`) drawn in the render, every other pixel of the face's area
   (the face oval, its upper arc raised to the hairline) given its nearest region, the eyes,
   brows, nostrils and lips left out; then each texel of the mesh's texture takes the label of
   the render pixel it projects to, when it is the visible surface there (depth test) and faces
   the camera.

The model ships inside the MediaPipe 0.10.21 wheel on PyPI (later wheels carry no model);
``make setup`` extracts it with :func:`install_model` (``python -m services.landmarks
install-model``), checked against :data:`MODEL_SHA256`, into ``<venv>/share/microgeo/``.
MediaPipe itself is not installed: it pins numpy < 2 and the non-headless OpenCV.

References
----------
.. [1] Y. Kartynnik, A. Ablavatski, I. Grishchenko, M. Grundmann, "Real-time Facial Surface
       Geometry from Monocular Video on Mobile GPUs", CVPR Workshops 2019 (the 468-point mesh).
.. [2] MediaPipe face-mesh solution: ``mediapipe/modules/face_landmark`` (192 x 192 RGB input
       in [0, 1]; outputs 468 x (x, y, z) in input pixels and a face-presence logit).
.. [3] G. Graham et al., "Measurement-Based Synthesis of Facial Microgeometry", Eurographics
       2013, Table 1 (the regions measured).
"""

from __future__ import annotations

import hashlib
import math
import os
import subprocess
import sys
import tempfile
import time
import zipfile
from dataclasses import dataclass, field
from functools import lru_cache
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from services.errors import InvalidInput
from services.regions import REGION_LABELS, REGIONS

__all__ = [
    "EXCLUDED",
    "FACE_OVAL",
    "FIRST_VIEWS",
    "MEDIAPIPE_VERSION",
    "MODEL_FILE",
    "MODEL_SHA256",
    "REGION_POLYGONS",
    "VIEWS",
    "FaceLandmarks",
    "FrontalRender",
    "NoFaceFound",
    "as_basis",
    "default_model_path",
    "detect_landmarks",
    "face_basis",
    "find_face_view",
    "frontal_view",
    "given_mask_front",
    "image_regions",
    "install_model",
    "landmark_region_mask",
    "landmark_view",
    "overlay",
    "region_agreement",
    "regions_from_landmarks",
    "render_frontal",
    "scan_front",
    "view_basis",
]

MEDIAPIPE_VERSION = "0.10.21"
MODEL_FILE = "face_landmark.tflite"
_MODEL_IN_WHEEL = "mediapipe/modules/face_landmark/face_landmark.tflite"
MODEL_SHA256 = "1055cb9d4a9ca8b8c688902a3a5194311138ba256bcc94e336d8373a5f30c814"
_INPUT = 192
#: face-presence probability below which no face is reported
MIN_FACE_SCORE = 0.5


# ------------------------------------------------------------------------- landmark indices
# Indices of MediaPipe's 468-point canonical face mesh (its face_mesh_connections.py). "Right"
# is the subject's right: the image's left in a frontal view. Checked by drawing them on the
# Lee Perry-Smith render (docs/scan-import.md).

#: the face's outline, clockwise in the image from the top of the forehead (10)
FACE_OVAL = (10, 338, 297, 332, 284, 251, 389, 356, 454, 323, 361, 288, 397, 365, 379, 378,
             400, 377, 152, 148, 176, 149, 150, 136, 172, 58, 132, 93, 234, 127, 162, 21, 54,
             103, 67, 109)
#: the outline's points above the eyes, raised towards the hairline by :data:`FOREHEAD_RAISE`
OVAL_UPPER = frozenset((162, 21, 54, 103, 67, 109, 10, 338, 297, 332, 284, 251, 389))
#: how far they move, as a fraction of the nasion (168) to chin (152) distance; MediaPipe's
#: outline stops about a third of the forehead below the hairline
FOREHEAD_RAISE = 0.3
#: the outline's points beside the temples, moved outwards (away from the nasion-chin line)
#: by :data:`TEMPLE_WIDEN` of the outer eye corners' distance: the temples turn away from a
#: frontal view, and MediaPipe's outline follows the silhouette's inner edge there
OVAL_TEMPLES = frozenset((54, 21, 162, 127, 284, 251, 389, 356))
TEMPLE_WIDEN = 0.06

_RIGHT_EYE = (33, 246, 161, 160, 159, 158, 157, 173, 133, 155, 154, 153, 145, 144, 163, 7)
_LEFT_EYE = (263, 466, 388, 387, 386, 385, 384, 398, 362, 382, 381, 380, 374, 373, 390, 249)
_RIGHT_BROW = (46, 53, 52, 65, 55, 107, 66, 105, 63, 70)
_LEFT_BROW = (276, 283, 282, 295, 285, 336, 296, 334, 293, 300)
_LIPS = (61, 185, 40, 39, 37, 0, 267, 269, 270, 409, 291, 375, 321, 405, 314, 17, 84, 181, 91,
         146)
#: left out of every region (0 in the mask): the eyes, the brows (hair), the lips
EXCLUDED: dict[str, tuple[tuple[int, ...], ...]] = {
    "eyes": (_RIGHT_EYE, _LEFT_EYE),
    "brows": (_RIGHT_BROW, _LEFT_BROW),
    "lips": (_LIPS,),
}

#: region -> polygons of landmark indices drawn in the render (subject's right, then left);
#: the rest of the face's area goes to the nearest region (:func:`regions_from_landmarks`)
REGION_POLYGONS: dict[str, tuple[tuple[int, ...], ...]] = {
    # above the brows and between the temples, up to the raised outline
    "forehead": ((54, 103, 67, 109, 10, 338, 297, 332, 284, 298, 293, 334, 296, 336, 9, 107,
                  66, 105, 63, 68),),
    # beside the brows' tails and the outer eye corners, from the outline to the cheekbones
    "temples": ((21, 54, 68, 63, 70, 156, 143, 127, 162),
                (251, 284, 298, 293, 300, 383, 372, 356, 389)),
    # from between the eyes to the tip and the alae
    "nose": ((168, 417, 465, 343, 437, 420, 429, 279, 331, 294, 327, 326, 2, 97, 98, 64, 102,
              49, 209, 198, 217, 114, 245, 193),),
    # below the eyes, beside the nose and the mouth, down to the jaw
    "cheeks": ((234, 127, 143, 111, 117, 118, 119, 120, 47, 126, 209, 129, 98, 165, 92, 186,
                57, 202, 210, 169, 136, 172, 58, 132, 93),
               (454, 356, 372, 340, 346, 347, 348, 349, 277, 355, 429, 358, 327, 391, 322, 410,
                287, 422, 430, 394, 365, 397, 288, 361, 323)),
    # below the lower lip, between the mouth's corners, down to the jaw's outline
    "chin": ((57, 43, 106, 182, 83, 18, 313, 406, 335, 273, 287, 422, 430, 394, 379, 378, 400,
              377, 152, 148, 176, 149, 150, 169, 210, 202),),
    # between the upper lid's edge and the brow
    "upper_eyelids": ((33, 246, 161, 160, 159, 158, 157, 173, 133, 243, 190, 56, 28, 27, 29, 30,
                       247, 130),
                      (263, 466, 388, 387, 386, 385, 384, 398, 362, 463, 414, 286, 258, 257,
                       259, 260, 467, 359)),
}


class NoFaceFound(InvalidInput):
    """The landmark model found no face in the frontal render (a clear refusal, not retried)."""


# ------------------------------------------------------------------------- the model

def default_model_path() -> Path:
    """Where ``make setup`` puts the model: ``<sys.prefix>/share/microgeo/face_landmark.tflite``."""
    return Path(sys.prefix) / "share" / "microgeo" / MODEL_FILE


def _sha256(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def install_model(dest: str | os.PathLike | None = None, *, wheel: str | os.PathLike | None = None) -> Path:
    """Extract ``face_landmark.tflite`` from the MediaPipe 0.10.21 wheel into ``dest``.

    The wheel is fetched with pip (``pip download --no-deps``: MediaPipe is not installed)
    unless ``wheel`` names a local copy; the model is checked against :data:`MODEL_SHA256`
    and written atomically. Returns ``dest`` (default :func:`default_model_path`).
    """
    dest = Path(dest) if dest is not None else default_model_path()
    with tempfile.TemporaryDirectory(prefix="mediapipe-wheel-") as tmp:
        if wheel is None:
            cmd = [sys.executable, "-m", "pip", "download", "--no-deps", "--only-binary=:all:",
                   "-q", "-d", tmp, f"mediapipe=={MEDIAPIPE_VERSION}"]
            subprocess.run(cmd, check=True)
            found = sorted(Path(tmp).glob("mediapipe-*.whl"))
            if not found:
                raise RuntimeError(f"pip download mediapipe=={MEDIAPIPE_VERSION}: no wheel")
            wheel = found[0]
        with zipfile.ZipFile(wheel) as z:
            data = z.read(_MODEL_IN_WHEEL)
    if _sha256(data) != MODEL_SHA256:
        raise RuntimeError(f"{wheel}: {_MODEL_IN_WHEEL} has sha256 {_sha256(data)}, "
                           f"expected {MODEL_SHA256}")
    dest.parent.mkdir(parents=True, exist_ok=True)
    tmp_path = dest.with_name(f".{dest.name}.tmp")
    tmp_path.write_bytes(data)
    os.replace(tmp_path, dest)
    return dest


@lru_cache(maxsize=2)
def _net(path: str):
    return cv2.dnn.readNetFromTFLite(path)


def _model(model_path: str | os.PathLike | None):
    path = Path(model_path) if model_path is not None else default_model_path()
    if not path.is_file():
        raise NoFaceFound(f"the face-landmark model is not installed: {path} is absent (make "
                          "setup, or python -m services.landmarks install-model)")
    return _net(str(path))


# ------------------------------------------------------------------------- frontal render

_AXES = {"+x": (1, 0, 0), "-x": (-1, 0, 0), "+y": (0, 1, 0), "-y": (0, -1, 0),
         "+z": (0, 0, 1), "-z": (0, 0, -1)}
#: every axis-aligned view, ``"<towards the camera>/<image up>"`` in mesh coordinates: the
#: six directions the face may look along times the four ups the image may have
VIEWS = tuple(f"{t}/{u}" for t in _AXES for u in _AXES if t[1] != u[1])
#: the views tried first, in this order (glTF and most DCC tools are y-up, glTF faces +z)
FIRST_VIEWS = ("+z/+y", "-z/+y", "+x/+y", "-x/+y")


def view_basis(view: str) -> np.ndarray:
    """The (3, 3) rows image right, image up, towards the camera of a view name of
    :data:`VIEWS` (``"-y/+z"``: the face looks along -y, +z up the image), or of a direction
    alone (``"+z"``: up +y; ``"+y"`` / ``"-y"``: up +z). Right-handed: right = up x towards."""
    name = str(view)
    toward, slash, up = name.partition("/")
    if not slash:
        up = "+z" if toward in ("+y", "-y") else "+y"
    if toward not in _AXES or up not in _AXES or toward[1] == up[1]:
        raise ValueError(f"view must be <towards the camera>/<image up>, two different axes "
                         f"of +x -x +y -y +z -z (e.g. -y/+z), or a direction alone, got {view!r}")
    t = np.array(_AXES[toward], np.float64)
    u = np.array(_AXES[up], np.float64)
    return np.stack([np.cross(u, t), u, t])


def as_basis(view: Any) -> np.ndarray:
    """A view as its (3, 3) basis (rows image right, image up, towards the camera in the
    mesh's axes): a name for :func:`view_basis`, or the rows themselves, which must be
    orthonormal and right-handed (a face's front found by :func:`face_basis`)."""
    if isinstance(view, str):
        return view_basis(view)
    b = np.asarray(view, np.float64)
    if b.shape != (3, 3) or not np.all(np.isfinite(b)) \
            or not np.allclose(b @ b.T, np.eye(3), atol=1e-5) or np.linalg.det(b) < 0:
        raise ValueError("a view's basis must be (3, 3) orthonormal, right-handed rows (right, "
                         "up, towards the camera)")
    return b


def _view_name(basis: np.ndarray) -> str:
    """The :data:`VIEWS` name of an axis-aligned basis (``"pose"`` for any other)."""
    for v in VIEWS:
        if np.allclose(view_basis(v), basis, atol=1e-9):
            return v
    return "pose"


@dataclass
class FrontalRender:
    """An orthographic render of a textured mesh and what maps it back to the mesh.

    ``image`` (S, S, 3) uint8 sRGB (albedo times a head-light Lambert term: the model needs
    the shading's depth cues); ``triangle`` (S, S) int32 visible triangle (-1: background);
    ``depth`` (S, S) float32 towards the camera (larger is nearer); ``texcoord`` (S, S, 2)
    float32 (NaN on the background); ``view``; ``basis`` (3, 3) the view's right, up and
    towards-camera axes; ``centre`` (2,) and ``scale`` (pixels per mesh unit) of the projection.
    """

    image: np.ndarray
    triangle: np.ndarray
    depth: np.ndarray
    texcoord: np.ndarray
    view: str
    basis: np.ndarray
    centre: np.ndarray
    scale: float

    def project(self, points: np.ndarray) -> np.ndarray:
        """Mesh positions (n, 3) -> (n, 3): image x, y (pixels, row 0 at the top) and depth."""
        q = np.asarray(points, np.float64) @ self.basis.T
        s = self.image.shape[0]
        return np.stack([(q[:, 0] - self.centre[0]) * self.scale + s / 2,
                         s / 2 - (q[:, 1] - self.centre[1]) * self.scale, q[:, 2]], axis=1)


def _rasterize(xy: np.ndarray, indices: np.ndarray, shape: tuple[int, int], order: np.ndarray) -> np.ndarray:
    """Triangle id at each pixel centre (-1: none), triangles drawn in ``order`` (last wins):
    ``cv2.fillConvexPoly`` at 1/16 pixel."""
    ids = np.full(shape, -1, dtype=np.int32)
    pts = np.round((xy[indices] - 0.5) * 16.0).astype(np.int32)
    for t in order:
        cv2.fillConvexPoly(ids, pts[t], int(t), lineType=cv2.LINE_8, shift=4)
    return ids


def _barycentric(xy: np.ndarray, indices: np.ndarray, ids: np.ndarray):
    """Covered pixels (rows, cols), their triangles and barycentric coordinates (n, 3)."""
    rr, cc = np.nonzero(ids >= 0)
    t = ids[rr, cc]
    tri = xy[indices[t]]
    e1, e2 = tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]
    det = e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0]
    det = np.where(np.abs(det) < 1e-12, 1e-12, det)
    dp = np.stack([cc + 0.5, rr + 0.5], axis=1) - tri[:, 0]
    b1 = (dp[:, 0] * e2[:, 1] - dp[:, 1] * e2[:, 0]) / det
    b2 = (e1[:, 0] * dp[:, 1] - e1[:, 1] * dp[:, 0]) / det
    return rr, cc, t, np.stack([1.0 - b1 - b2, b1, b2], axis=1)


def _albedo_srgb(albedo: np.ndarray) -> np.ndarray:
    """An albedo map as float32 sRGB in [0, 1], 3 channels: integer files are sRGB-coded
    already; float maps are linear and are encoded."""
    from services.imageio import srgb_encode

    a = np.asarray(albedo)
    if a.ndim == 2:
        a = a[..., None]
    if a.ndim != 3 or a.shape[2] not in (1, 3, 4):
        raise ValueError(f"albedo must be (H, W), (H, W, 3) or (H, W, 4), got {a.shape}")
    a = a[..., :3] if a.shape[2] >= 3 else np.repeat(a, 3, axis=2)
    if np.issubdtype(a.dtype, np.integer):
        return (a.astype(np.float32) / np.float32(np.iinfo(a.dtype).max))
    return srgb_encode(np.clip(np.nan_to_num(a.astype(np.float32)), 0.0, 1.0))


def render_frontal(
    mesh: dict[str, np.ndarray],
    albedo: np.ndarray,
    *,
    size: int = 1024,
    view: str = "+z",
    basis: np.ndarray | None = None,
) -> FrontalRender:
    """Render ``mesh`` (``services.scan_mesh.load_mesh``'s dict, texture coordinates in
    OpenGL's convention, row = (1 - t) H) with ``albedo`` orthographically from ``view``.

    Parameters
    ----------
    mesh : dict with ``positions``, ``normals``, ``texcoords``, ``indices``.
    albedo : the diffuse albedo map (uint8/uint16: sRGB-coded; float: linear).
    size : the square image's side in pixels; the mesh's extent across the view fills it.
    view : a name of :data:`VIEWS` (``"+z/+y"``: the face looks along +z, glTF's front, +y up
        the image) or a direction alone (:func:`view_basis`).
    basis : (3, 3) orthonormal rows image right, image up, towards the camera, instead of
        ``view`` (any direction: the face's own frontal view, :func:`face_basis`).

    Returns
    -------
    FrontalRender

    Notes
    -----
    A painter's z-buffer: front-facing triangles drawn far to near by their centroid's depth
    (``cv2.fillConvexPoly``), then each pixel's barycentric coordinates interpolate the texture
    coordinate, depth and normal; the albedo is sampled bilinearly (``cv2.remap``) and shaded
    ``albedo * (0.15 + 0.85 max(0, n . l))`` in linear light, ``l`` a light above the camera.
    Cost: one fill per triangle plus O(size^2); about 1 s for the Lee Perry-Smith mesh at 1024.
    """
    from services.imageio import srgb_decode, srgb_encode

    basis = as_basis(view if basis is None else basis)
    view = _view_name(basis)
    if not 64 <= int(size) <= 8192:
        raise ValueError(f"size must be 64..8192 pixels, got {size}")
    size = int(size)
    p = np.asarray(mesh["positions"], np.float64)
    idx = np.asarray(mesh["indices"], np.int64)
    uv = np.asarray(mesh["texcoords"], np.float64)
    q = p @ basis.T
    lo, hi = q[:, :2].min(0), q[:, :2].max(0)
    extent = float((hi - lo).max())
    if not extent > 0:
        raise ValueError("the mesh has no extent across the view")
    r = FrontalRender(image=np.zeros((size, size, 3), np.uint8), triangle=np.empty(0),
                      depth=np.empty(0), texcoord=np.empty(0), view=view, basis=basis,
                      centre=(lo + hi) / 2, scale=(size - 8) / extent)
    proj = r.project(p)
    xy = proj[:, :2]
    tri = xy[idx]
    # Image y runs down: a triangle counter-clockwise from the camera has negative area here.
    area2 = ((tri[:, 1, 0] - tri[:, 0, 0]) * (tri[:, 2, 1] - tri[:, 0, 1])
             - (tri[:, 2, 0] - tri[:, 0, 0]) * (tri[:, 1, 1] - tri[:, 0, 1]))
    front = np.nonzero(area2 < 0)[0]
    depth_c = proj[idx[front], 2].mean(axis=1)
    ids = _rasterize(xy, idx, (size, size), front[np.argsort(depth_c, kind="stable")])
    rr, cc, t, bary = _barycentric(xy, idx, ids)
    tc = np.einsum("nc,nck->nk", bary, uv[idx[t]])
    depth = np.full((size, size), -np.inf, np.float32)
    depth[rr, cc] = np.einsum("nc,nc->n", bary, proj[idx[t], 2])
    texcoord = np.full((size, size, 2), np.nan, np.float32)
    texcoord[rr, cc] = tc
    nrm = np.einsum("nc,nck->nk", bary, np.asarray(mesh["normals"], np.float64)[idx[t]])
    nrm /= np.maximum(np.linalg.norm(nrm, axis=1, keepdims=True), 1e-12)
    light = basis[2] + 0.35 * basis[1]
    shade = 0.15 + 0.85 * np.clip(nrm @ (light / np.linalg.norm(light)), 0.0, 1.0)
    tex = _albedo_srgb(albedo)
    h, w = tex.shape[:2]
    mapx = np.full((size, size), -10.0, np.float32)
    mapy = mapx.copy()
    mapx[rr, cc] = tc[:, 0] * w - 0.5
    mapy[rr, cc] = (1.0 - tc[:, 1]) * h - 0.5
    colour = cv2.remap(tex, mapx, mapy, cv2.INTER_LINEAR, borderMode=cv2.BORDER_WRAP)
    lit = np.zeros((size, size, 3), np.float32)
    lit[rr, cc] = srgb_decode(colour[rr, cc]) * shade[:, None].astype(np.float32)
    r.image = np.rint(srgb_encode(np.clip(lit, 0.0, 1.0)) * 255).astype(np.uint8)
    r.triangle, r.depth, r.texcoord = ids, depth, texcoord
    return r


# ------------------------------------------------------------------------- landmarks

@dataclass
class FaceLandmarks:
    """The 468 face-mesh landmarks found in an image.

    ``points`` (468, 2) float64 image x, y in pixels; ``z`` (468,) relative depth in pixels
    (the model's, smaller is nearer); ``score`` the face-presence probability (sigmoid of the
    model's logit, ``logit``: it tells faces apart where the probability rounds to 1);
    ``roi`` (centre x, centre y, side, roll in radians) of the last crop; ``iterations`` the
    refinements run.
    """

    points: np.ndarray
    z: np.ndarray
    score: float
    roi: tuple[float, float, float, float]
    iterations: int = 0
    logit: float = math.nan
    meta: dict[str, Any] = field(default_factory=dict)


def _roi_matrix(cx: float, cy: float, side: float, roll: float) -> np.ndarray:
    """The 2 x 3 affine from the model's 192-px input to the image (crop centred, rotated)."""
    c, s, k = math.cos(roll), math.sin(roll), side / _INPUT
    a = np.array([[c * k, -s * k, 0.0], [s * k, c * k, 0.0]])
    a[:, 2] = np.array([cx, cy]) - a[:, :2] @ np.array([_INPUT / 2, _INPUT / 2])
    return a


def _infer(net, image: np.ndarray, roi: tuple[float, float, float, float]):
    a = _roi_matrix(*roi)
    crop = cv2.warpAffine(image, a, (_INPUT, _INPUT), flags=cv2.WARP_INVERSE_MAP | cv2.INTER_AREA,
                          borderMode=cv2.BORDER_CONSTANT)
    # MediaPipe's ImageToTensorCalculator: RGB in [0, 1]; OpenCV's importer takes NCHW.
    net.setInput((crop.astype(np.float32) / 255.0).transpose(2, 0, 1)[None])
    names = net.getUnconnectedOutLayersNames()
    outs = net.forward(names)
    logit = next(o for o in outs if o.size == 1).item()
    lm = next(o for o in outs if o.size == 468 * 3).reshape(468, 3).astype(np.float64)
    pts = lm[:, :2] @ a[:, :2].T + a[:, 2]
    return float(logit), pts, lm[:, 2] * (roi[2] / _INPUT)


def _presence(logit: float) -> float:
    return 1.0 / (1.0 + math.exp(-max(min(logit, 60.0), -60.0)))


def _roi_from_points(pts: np.ndarray) -> tuple[float, float, float, float]:
    """MediaPipe's landmarks-to-ROI: the box of the points, 1.5 x its longer side, rolled so
    that the outer eye corners (33, 263) are level."""
    d = pts[263] - pts[33]
    roll = math.atan2(d[1], d[0])
    c, s = math.cos(-roll), math.sin(-roll)
    centre0 = pts.mean(axis=0)
    rot = (pts - centre0) @ np.array([[c, s], [-s, c]])
    lo, hi = rot.min(axis=0), rot.max(axis=0)
    mid = (lo + hi) / 2
    centre = centre0 + mid @ np.array([[c, -s], [s, c]])
    return float(centre[0]), float(centre[1]), float(1.5 * (hi - lo).max()), roll


def _best_start(net, img: np.ndarray, foreground: np.ndarray | None, grid: tuple[int, int] = (4, 5)):
    """The best of the starting crops (module docstring of :func:`detect_landmarks`; ``grid``
    their columns and rows of centres for each of the three sizes): (logit, roi)."""
    if foreground is not None and np.any(foreground):
        rows, cols = np.nonzero(foreground)
        x0, x1, y0, y1 = cols.min(), cols.max() + 1, rows.min(), rows.max() + 1
    else:
        x0, y0, (y1, x1) = 0, 0, img.shape[:2]
    width, height = float(x1 - x0), float(y1 - y0)
    starts = []
    for frac in (0.3, 0.45, 0.6):
        side = frac * max(width, 1.0)
        for fy in np.linspace(0.2, 0.8, grid[1]):
            for fx in np.linspace(0.3, 0.7, grid[0]):
                roi = (x0 + fx * width, y0 + fy * min(height, 1.6 * width), side, 0.0)
                starts.append((_infer(net, img, roi)[0], roi))
    return max(starts, key=lambda s: s[0])


def _refine(net, img: np.ndarray, roi, iterations: int) -> FaceLandmarks:
    """MediaPipe's tracking loop from ``roi``: the next crop from the landmarks until it moves
    by less than 1 % of its side."""
    logit, pts, z = _infer(net, img, roi)
    n = 0
    for n in range(1, int(iterations) + 1):
        new = _roi_from_points(pts)
        moved = math.hypot(new[0] - roi[0], new[1] - roi[1]) + abs(new[2] - roi[2])
        roi = new
        logit, pts, z = _infer(net, img, roi)
        if moved < 0.01 * roi[2]:
            break
    return FaceLandmarks(points=pts, z=z, score=_presence(logit), roi=roi, iterations=n,
                         logit=logit)


def _find(net, img: np.ndarray, foreground: np.ndarray | None,
          iterations: int = 6) -> tuple[float, FaceLandmarks]:
    """The starting crops' search, then the tracking loop from the best: (the best start's
    logit, the landmarks)."""
    start, roi = _best_start(net, img, foreground)
    return start, _refine(net, img, roi, iterations)


def detect_landmarks(
    image: np.ndarray,
    *,
    foreground: np.ndarray | None = None,
    model_path: str | os.PathLike | None = None,
    iterations: int = 6,
) -> FaceLandmarks:
    """The face-mesh landmarks of the one face in ``image`` (uint8 RGB).

    Parameters
    ----------
    image : (H, W, 3) uint8 RGB.
    foreground : (H, W) bool, optional; the starting crops tile its box (default: the image).
    model_path : the ``face_landmark.tflite`` file (default :func:`default_model_path`).
    iterations : refinements of the crop from the landmarks (MediaPipe's tracking loop).

    Returns
    -------
    FaceLandmarks

    Notes
    -----
    The face-detection stage of MediaPipe is replaced by a search: square crops of 3 sizes
    (0.3, 0.45, 0.6 of the foreground box's width) on a 4 x 5 grid over its upper part, each
    scored by the model's face presence; the best start is refined until the crop moves by
    less than 1% of its side. Raises :class:`NoFaceFound` when the final presence is below
    :data:`MIN_FACE_SCORE`. Cost: about 70 inferences of 192 x 192 (a few ms each).
    """
    img = np.asarray(image)
    if img.ndim != 3 or img.shape[2] != 3 or img.dtype != np.uint8:
        raise ValueError(f"image must be (H, W, 3) uint8 RGB, got {img.shape} {img.dtype}")
    start, lm = _find(_model(model_path), img, foreground, iterations)
    if lm.score < MIN_FACE_SCORE:
        raise NoFaceFound(f"no face found in the frontal render (face presence {lm.score:.3f}, "
                          f"below {MIN_FACE_SCORE}; the best starting crop scored "
                          f"{_presence(start):.3f})")
    return lm


# ------------------------------------------------------------------------- regions

def _face_outline(pts: np.ndarray) -> np.ndarray:
    """The face oval with its upper arc raised along the face's up direction (chin to nasion)
    by :data:`FOREHEAD_RAISE` of that distance."""
    up = pts[168] - pts[152]
    side = pts[263] - pts[33]
    out = pts[list(FACE_OVAL)].copy()
    for i, k in enumerate(FACE_OVAL):
        if k in OVAL_UPPER:
            out[i] += FOREHEAD_RAISE * up
        if k in OVAL_TEMPLES:
            out[i] += TEMPLE_WIDEN * side * np.sign(np.dot(pts[k] - pts[168], side))
    return out


def _polygon(pts: np.ndarray, ring: tuple[int, ...], outline: np.ndarray) -> np.ndarray:
    """A polygon's image points; outline points (raised) replace their landmarks."""
    pos = {k: i for i, k in enumerate(FACE_OVAL)}
    moved = OVAL_UPPER | OVAL_TEMPLES
    return np.array([outline[pos[k]] if k in moved else pts[k] for k in ring])


def _fill(img: np.ndarray, poly: np.ndarray, value: int) -> None:
    cv2.fillPoly(img, [np.round(poly * 16).astype(np.int32)], int(value), lineType=cv2.LINE_8,
                 shift=4)


def image_regions(pts: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    """The region labels (SPEC section 3) in the image the landmarks ``pts`` (468, 2) are in.

    The face's area is :func:`_face_outline`; inside it the polygons of
    :data:`REGION_POLYGONS` are drawn, every other pixel takes the nearest drawn region's
    label (``cv2.distanceTransformWithLabels``), and :data:`EXCLUDED` is cleared.
    """
    pts = np.asarray(pts, np.float64)
    if pts.shape != (468, 2):
        raise ValueError(f"pts must be (468, 2), got {pts.shape}")
    outline = _face_outline(pts)
    face = np.zeros(shape, np.uint8)
    _fill(face, outline, 1)
    drawn = np.zeros(shape, np.uint8)
    for name in REGIONS:
        for ring in REGION_POLYGONS[name]:
            _fill(drawn, _polygon(pts, ring, outline), REGION_LABELS[name])
    drawn[face == 0] = 0
    if not np.any(drawn):
        return drawn
    # Nearest drawn pixel for every other one: labels of the zero pixels of the source.
    _, nearest = cv2.distanceTransformWithLabels((drawn == 0).astype(np.uint8), cv2.DIST_L2, 5,
                                                 labelType=cv2.DIST_LABEL_PIXEL)
    ys, xs = np.nonzero(drawn)
    lut = np.zeros(int(nearest.max()) + 1, np.uint8)
    lut[nearest[ys, xs]] = drawn[ys, xs]
    out = np.where(face > 0, lut[nearest], 0).astype(np.uint8)
    clear = np.zeros(shape, np.uint8)
    for rings in EXCLUDED.values():
        for ring in rings:
            _fill(clear, pts[list(ring)], 1)
    out[clear > 0] = 0
    return out


def regions_from_landmarks(
    render: FrontalRender,
    mesh: dict[str, np.ndarray],
    landmarks: FaceLandmarks,
    shape: tuple[int, int],
    *,
    work_px: int = 2048,
    min_facing: float = 0.1,
) -> np.ndarray:
    """The region mask in texture space (``shape``, SPEC section 3 labels) from the landmarks.

    Parameters
    ----------
    render, mesh, landmarks : the render the landmarks were found in, its mesh, the landmarks.
    shape : (rows, cols) of the mask (the displacement's size).
    work_px : texels are labelled at most this many per side, then the labels are resized
        (nearest) to ``shape``.
    min_facing : a texel is labelled only where its normal's cosine with the view is above
        this (grazing surfaces are not seen well enough).

    Notes
    -----
    :func:`image_regions` labels the render; each texel (rasterized on the mesh's texture
    chart at the working size) is projected into the render and takes its pixel's label when
    it is the surface seen there: its depth within 1% of the mesh's extent of the render's
    z-buffer. Texels the view does not see stay 0.
    """
    h, w = (int(v) for v in shape)
    if h < 1 or w < 1:
        raise ValueError(f"shape must be positive, got {shape}")
    s = render.image.shape[0]
    img_labels = image_regions(landmarks.points, (s, s))
    k = min(1.0, work_px / max(h, w))
    wh, ww = max(1, round(h * k)), max(1, round(w * k))
    uv = np.asarray(mesh["texcoords"], np.float64)
    idx = np.asarray(mesh["indices"], np.int64)
    xy = np.stack([uv[:, 0] * ww, (1.0 - uv[:, 1]) * wh], axis=1)
    tri = xy[idx]
    area = 0.5 * np.abs((tri[:, 1, 0] - tri[:, 0, 0]) * (tri[:, 2, 1] - tri[:, 0, 1])
                        - (tri[:, 2, 0] - tri[:, 0, 0]) * (tri[:, 1, 1] - tri[:, 0, 1]))
    ids = _rasterize(xy, idx, (wh, ww), np.argsort(area, kind="stable"))
    rr, cc, t, bary = _barycentric(xy, idx, ids)
    p = np.einsum("nc,nck->nk", bary, np.asarray(mesh["positions"], np.float64)[idx[t]])
    nrm = np.einsum("nc,nck->nk", bary, np.asarray(mesh["normals"], np.float64)[idx[t]])
    facing = nrm @ render.basis[2] > min_facing * np.maximum(np.linalg.norm(nrm, axis=1), 1e-12)
    proj = render.project(p)
    px = np.clip(np.floor(proj[:, 0]).astype(np.int64), 0, s - 1)
    py = np.clip(np.floor(proj[:, 1]).astype(np.int64), 0, s - 1)
    tol = 0.01 * (s - 8) / render.scale
    seen = facing & (proj[:, 2] >= render.depth[py, px] - tol)
    small = np.zeros((wh, ww), np.uint8)
    small[rr[seen], cc[seen]] = img_labels[py[seen], px[seen]]
    if (wh, ww) == (h, w):
        return small
    return cv2.resize(small, (w, h), interpolation=cv2.INTER_NEAREST)


# ------------------------------------------------------------------------- the view

#: a face this sure in one of :data:`FIRST_VIEWS` ends the search (presence logit; 8 is a
#: presence of 0.99966: the Lee Perry-Smith head reads 19.6 in its front view, its false
#: faces in turned or upside-down views 2 to 4.4)
SURE_LOGIT = 8.0
#: the side of the small renders every axis view is scored on
SEARCH_PX = 384
#: the search's best starts refined in full before the view is chosen
SEARCH_REFINED = 3
#: the search's starting crops: columns and rows of centres for each of three sizes
SEARCH_GRID = (3, 3)


def _turned(basis: np.ndarray, k: int) -> np.ndarray:
    """The basis of a render turned by ``np.rot90(image, k)`` (k quarter turns
    anticlockwise): each turn's right is the former down, its up the former right."""
    b = np.asarray(basis, np.float64)
    for _ in range(k % 4):
        b = np.stack([-b[1], b[0], b[2]])
    return b


def _unproject(render: FrontalRender, pts: np.ndarray) -> np.ndarray:
    """Mesh positions (n, 3) of image points on the render's surface (NaN off it)."""
    s = render.image.shape[0]
    xi = np.clip(np.floor(pts[:, 0]).astype(np.int64), 0, s - 1)
    yi = np.clip(np.floor(pts[:, 1]).astype(np.int64), 0, s - 1)
    d = render.depth[yi, xi].astype(np.float64)
    q = np.stack([(pts[:, 0] - s / 2) / render.scale + render.centre[0],
                  (s / 2 - pts[:, 1]) / render.scale + render.centre[1],
                  np.where(np.isfinite(d), d, np.nan)], axis=1)
    return q @ render.basis


#: how far the face's front leans forward of the normal of the plane through the eyes'
#: corners and the mouth's (degrees; measured on the Lee Perry-Smith head in its own front view)
FACE_PLANE_LEAN_DEG = 11.6
#: the render's pitch is kept unless that front differs from it by more than this (degrees):
#: the plane's lean varies from face to face, the mesh's up is usually the head's
PITCH_KEPT_DEG = 15.0


def face_basis(render: FrontalRender, landmarks: FaceLandmarks) -> np.ndarray | None:
    """The face's frontal view from its landmarks on the mesh (rows, as :func:`render_frontal`'s
    ``basis``): image right along the line from the subject's right eye to the left (each eye
    the mean of its two corners, 33 and 133, 362 and 263, found on the mesh through the
    z-buffer), towards the camera the render's own direction made orthogonal to it, image up
    their cross product: the view turns to face the eyes (a head turned or rolled on its mesh)
    and keeps the render's pitch, unless the front from the plane of the eyes' and the mouth's
    corners (61, 291), leant forward by :data:`FACE_PLANE_LEAN_DEG`, differs from it by more
    than :data:`PITCH_KEPT_DEG` (a head pitched on its mesh), when that front is taken. None
    when a corner is off the mesh."""
    p = _unproject(render, np.asarray(landmarks.points)[[33, 133, 362, 263, 61, 291]])
    if not np.all(np.isfinite(p[:4])):
        return None
    right = (p[2] + p[3] - p[0] - p[1]) / 2
    if not np.linalg.norm(right) > 0:
        return None
    right /= np.linalg.norm(right)
    toward = render.basis[2] - (render.basis[2] @ right) * right
    if np.linalg.norm(toward) <= 0.5:  # the eyes' line within 30 degrees of the view: no face
        return None
    toward /= np.linalg.norm(toward)
    if np.all(np.isfinite(p[4:])):
        up = (p[0] + p[1] + p[2] + p[3]) / 4 - (p[4] + p[5]) / 2
        up -= (up @ right) * right
        if np.linalg.norm(up) > 0:
            up /= np.linalg.norm(up)
            a = math.radians(FACE_PLANE_LEAN_DEG)
            front = math.cos(a) * np.cross(right, up) - math.sin(a) * up
            if front @ toward < math.cos(math.radians(PITCH_KEPT_DEG)):
                toward = front / np.linalg.norm(front)
    return np.stack([right, np.cross(toward, right), toward])


def find_face_view(
    mesh: dict[str, np.ndarray],
    albedo: np.ndarray,
    *,
    render_px: int = 1024,
    model_path: str | os.PathLike | None = None,
    times: dict[str, float] | None = None,
    first_views_only: bool = False,
) -> tuple[FrontalRender, FaceLandmarks, dict[str, float]]:
    """The axis view the face is seen upright in, whatever the mesh's up and forward.

    :data:`FIRST_VIEWS` are tried first, at ``render_px``; the first whose face is sure
    (:data:`SURE_LOGIT`) is taken. Otherwise the other views of :data:`VIEWS` are scored: each
    of the six directions rendered once at :data:`SEARCH_PX` and turned through its four ups in
    the image plane, the best of :data:`SEARCH_GRID` starting crops of each (the model's
    presence logit) ranked, the
    :data:`SEARCH_REFINED` best refined; the best of those is rendered at ``render_px`` and
    found again, and the surest face of every full-size try is returned. The model's face
    presence is not enough alone: it reads 0.98 on the Lee Perry-Smith head upside down and
    0.89 on a turned view of it, with landmarks that fit nothing; the upright view's logit is
    several times theirs.

    Returns (render, landmarks, tried): ``tried`` the presence logit of each view tried
    (``@<px>`` marks the small renders). Raises :class:`NoFaceFound` when no view shows a face,
    or with ``first_views_only`` when none of :data:`FIRST_VIEWS` shows a sure one.
    """
    net = _model(model_path)
    times = {} if times is None else times
    tried: dict[str, float] = {}
    best: tuple[float, FrontalRender, FaceLandmarks] | None = None

    def full(view: str) -> None:
        nonlocal best
        t0 = time.perf_counter()
        render = render_frontal(mesh, albedo, size=render_px, view=view)
        times[f"render_{view}"] = time.perf_counter() - t0
        t0 = time.perf_counter()
        lm = _find(net, render.image, render.triangle >= 0)[1]
        times[f"landmarks_{view}"] = time.perf_counter() - t0
        tried[view] = lm.logit
        if best is None or lm.logit > best[0]:
            best = (lm.logit, render, lm)

    for v in FIRST_VIEWS:
        full(v)
        if best[0] >= SURE_LOGIT:
            return best[1], best[2], tried
    if first_views_only:
        raise NoFaceFound(
            "no sure face in the y-up views ("
            + ", ".join(f"{k} {v:.1f}" for k, v in tried.items())
            + f"; sure from a presence logit of {SURE_LOGIT:g})"
        )
    t0 = time.perf_counter()
    starts = []
    for t in _AXES:
        small = render_frontal(mesh, albedo, size=SEARCH_PX, view=t)
        if not np.any(small.triangle >= 0):
            continue
        for k in range(4):
            name = _view_name(_turned(small.basis, k))
            if name in tried:  # one of the first views, already tried in full
                continue
            img = np.ascontiguousarray(np.rot90(small.image, k))
            fg = np.ascontiguousarray(np.rot90(small.triangle >= 0, k))
            logit, roi = _best_start(net, img, fg, SEARCH_GRID)
            starts.append((logit, name, img, roi))
    starts.sort(key=lambda c: -c[0])
    found = []
    for _, name, img, roi in starts[:SEARCH_REFINED]:
        lm = _refine(net, img, roi, 6)
        tried[f"{name}@{SEARCH_PX}"] = lm.logit
        found.append((lm.logit, name))
    times["search"] = time.perf_counter() - t0
    if found:
        name = max(found)[1]
        if name not in tried:
            full(name)
    if best is None or _presence(best[0]) < MIN_FACE_SCORE:
        raise NoFaceFound("no face found on the mesh (face presence " + ", ".join(
            f"{v} {_presence(g):.3f}" for v, g in tried.items()) + f"; below {MIN_FACE_SCORE}"
            "): give a region mask, or a diffuse albedo the face can be seen in")
    return best[1], best[2], tried


#: the frontal view is taken again from its own landmarks until its direction moves by less
#: than this (degrees), at most :data:`FRONTAL_STEPS` times (the landmarks of a turned face
#: place its far eye short, so one step leaves part of the turn)
FRONTAL_TOLERANCE_DEG = 1.0
FRONTAL_STEPS = 3


def frontal_view(
    mesh: dict[str, np.ndarray],
    albedo: np.ndarray,
    render: FrontalRender,
    landmarks: FaceLandmarks,
    *,
    model_path: str | os.PathLike | None = None,
) -> tuple[FrontalRender, FaceLandmarks] | None:
    """The face rendered along its own frontal direction (:func:`face_basis`) and found
    again there (the starting crops' search, then MediaPipe's tracking loop), until the
    direction settles (:data:`FRONTAL_TOLERANCE_DEG`); None when the face's frame cannot be
    read or the model does not see a face in that view. A head turned or tilted on
    its mesh is then labelled as a frontal one is (the regions' polygons assume the face seen
    from the front)."""
    net = _model(model_path)
    out = None
    for _ in range(FRONTAL_STEPS):
        basis = face_basis(render, landmarks)
        if basis is None:
            break
        turn = math.degrees(math.acos(float(np.clip(basis[2] @ render.basis[2], -1.0, 1.0))))
        if out is not None and turn < FRONTAL_TOLERANCE_DEG:
            break
        pose = render_frontal(mesh, albedo, size=render.image.shape[0], basis=basis)
        # Found afresh, not from the landmarks carried over: a poor fit in a turned view
        # (a head 45 degrees between two axis views) carried over converges to a shifted one
        # that the model is as sure of.
        lm = _find(net, pose.image, pose.triangle >= 0)[1]
        if lm.score < MIN_FACE_SCORE:
            break
        out = render, landmarks = pose, lm
    return out


# ------------------------------------------------------------------------- the whole step

def landmark_region_mask(
    mesh: dict[str, np.ndarray],
    albedo: np.ndarray,
    shape: tuple[int, int],
    *,
    uv_origin: str = "bottom",
    view: str = "auto",
    frontal: bool = True,
    render_px: int = 1024,
    model_path: str | os.PathLike | None = None,
) -> tuple[np.ndarray, dict[str, Any], FrontalRender, FaceLandmarks]:
    """A scan's region mask from its own face: render, landmarks, regions (module docstring).

    Parameters
    ----------
    mesh : ``services.scan_mesh.load_mesh``'s dict.
    uv_origin : ``"bottom"`` (the maps follow the mesh format's texture convention) or
        ``"top"`` (flipped against it, as ``services.scan_mesh.import_scan``).
    albedo : the diffuse albedo map (uint8/uint16 sRGB-coded, or float linear).
    shape : (rows, cols) of the mask (the scan's displacement).
    view : ``"auto"`` (:func:`find_face_view`: the face found upright whatever the mesh's up
        and forward) or a view of :data:`VIEWS`.
    frontal : render the face again along its own frontal direction (:func:`frontal_view`)
        and label that render (a head turned on its mesh is labelled as a frontal one is).
    render_px : the render's side.
    model_path : the model file (default :func:`default_model_path`).

    Returns
    -------
    (labels, report, render, landmarks)
        labels (rows, cols) uint8, SPEC section 3; report: ``method``, ``model``, ``view`` (the
        axis view the face was found in) and ``view_logit``, ``views_tried`` ({view: presence
        logit}), ``frontal`` (the labels come from the face's own frontal render),
        ``front`` (that render's basis, rows right, up, towards the camera in mesh axes: the
        face's front, which the face renders take, ``services.render.face``), ``render_px``,
        ``landmarks`` (468), ``landmarks_on_mesh`` (how many fall on the rendered mesh),
        ``face_score`` (the model's face presence, the confidence) and ``face_logit``,
        ``refinements``, ``regions`` ({name: fraction of the mask's texels}), ``timings_s``;
        the render and landmarks used (for :func:`landmark_view`).

    Raises :class:`NoFaceFound` when no view shows a face.
    """
    mesh = _maps_uv(mesh, uv_origin)
    times: dict[str, float] = {}
    if view == "auto":
        render, lm, tried = find_face_view(mesh, albedo, render_px=render_px,
                                           model_path=model_path, times=times)
    else:
        t0 = time.perf_counter()
        render = render_frontal(mesh, albedo, size=render_px, view=view)
        times[f"render_{render.view}"] = time.perf_counter() - t0
        t0 = time.perf_counter()
        try:
            lm = detect_landmarks(render.image, foreground=render.triangle >= 0,
                                  model_path=model_path)
        except NoFaceFound as exc:
            if "not installed" in str(exc):
                raise
            raise NoFaceFound(f"no face found on the mesh ({render.view}: {exc}): give a "
                              "region mask, or a diffuse albedo the face can be seen in") from exc
        finally:
            times[f"landmarks_{render.view}"] = time.perf_counter() - t0
        tried = {render.view: lm.logit}
    axis_view, axis_logit, posed = render.view, lm.logit, None
    if frontal:
        t0 = time.perf_counter()
        posed = frontal_view(mesh, albedo, render, lm, model_path=model_path)
        times["frontal_view"] = time.perf_counter() - t0
        if posed is not None:
            render, lm = posed
    t0 = time.perf_counter()
    labels = regions_from_landmarks(render, mesh, lm, shape)
    times["regions"] = time.perf_counter() - t0
    s = render.image.shape[0]
    xi = np.clip(np.floor(lm.points).astype(np.int64), 0, s - 1)
    on_mesh = int(np.count_nonzero(render.triangle[xi[:, 1], xi[:, 0]] >= 0))
    counts = np.bincount(labels.ravel(), minlength=len(REGIONS) + 1)
    report = {
        "method": "landmarks",
        "model": f"MediaPipe {MEDIAPIPE_VERSION} {MODEL_FILE} (sha256 {MODEL_SHA256[:12]}), "
                 "OpenCV DNN",
        "view": axis_view,
        "view_logit": float(axis_logit),
        "views_tried": {k: float(v) for k, v in tried.items()},
        "frontal": posed is not None,
        "front": [[float(v) for v in row] for row in render.basis],
        "render_px": s,
        "landmarks": int(lm.points.shape[0]),
        "landmarks_on_mesh": on_mesh,
        "face_score": float(lm.score),
        "face_logit": float(lm.logit),
        "refinements": int(lm.iterations),
        "regions": {name: float(counts[i + 1] / labels.size) for i, name in enumerate(REGIONS)},
        "timings_s": times,
    }
    missing = [name for name, f in report["regions"].items() if f == 0]
    if missing:
        report["regions_missing"] = missing
    return labels, report, render, lm


def _maps_uv(mesh: dict[str, np.ndarray], uv_origin: str) -> dict[str, np.ndarray]:
    """The mesh with texture coordinates that address the maps as read (``uv_origin``
    ``"top"``: flipped against the mesh format's convention)."""
    if uv_origin not in ("bottom", "top"):
        raise ValueError(f"uv_origin must be 'bottom' or 'top', got {uv_origin!r}")
    if uv_origin == "bottom":
        return mesh
    uv = np.array(mesh["texcoords"], np.float64)
    uv[:, 1] = 1.0 - uv[:, 1]
    return dict(mesh, texcoords=uv)


def given_mask_front(
    mesh: dict[str, np.ndarray],
    albedo: np.ndarray,
    *,
    uv_origin: str = "bottom",
    render_px: int = 1024,
    model_path: str | os.PathLike | None = None,
) -> dict[str, Any]:
    """The face's front of a scan whose region mask is given (the mask needs no landmarks, the
    face renders need the front): the face found in :data:`FIRST_VIEWS` (a sure face, the y-up
    views glTF and the DCC tools' defaults export) and turned to face the eyes
    (:func:`frontal_view`), as ``front``, ``front_view`` and ``front_logit`` for the mask's
    report; without a sure face there, ``front_note`` says why and the renders keep the mesh's
    axes (a head exported z-up, a server without the model: state the import's ``front``).
    The full search of
    :func:`find_face_view` is not run: a given mask is often on a scan the model cannot read."""
    mesh = _maps_uv(mesh, uv_origin)
    try:
        render, lm, _ = find_face_view(
            mesh, albedo, render_px=render_px, model_path=model_path, first_views_only=True
        )
    except NoFaceFound as exc:  # also without the model: the given mask needs none
        return {"front_note": f"{exc}: the face renders take the mesh's axes (+z front, +y up); "
                              "state the import's front to turn them"}
    view, logit = render.view, lm.logit
    posed = frontal_view(mesh, albedo, render, lm, model_path=model_path)
    if posed is not None:
        render, lm = posed
    return {"front": [[float(v) for v in row] for row in render.basis], "front_view": view,
            "front_logit": float(lm.logit if posed is not None else logit),
            "front_frontal": posed is not None}


def scan_front(given: str | None, region_mask: dict[str, Any] | None) -> dict[str, Any]:
    """What a scan import records of the face's front (the face renders' camera,
    ``services.render.face.front_basis``): ``front`` (rows image right, up, towards the camera
    in the mesh's axes) and ``front_from``: ``given`` (the import's ``front``, a view name),
    ``landmarks`` (the view they were found in, turned to face the eyes), or nothing (the mesh's
    own axes: +z front, +y up). The view given also starts the landmarks' search; a given mask's
    front from the landmarks (``given_mask_front``) counts only where none is given."""
    info = region_mask or {}
    if info.get("front") is not None and (info.get("method") == "landmarks" or given is None):
        return {"front": info["front"], "front_from": "landmarks"}
    if given is not None:
        return {"front": view_basis(given).tolist(), "front_from": "given"}
    return {}


def region_agreement(labels: np.ndarray, reference: np.ndarray) -> dict[str, Any]:
    """Per-region agreement of a mask with a reference of the same size: intersection over
    union, and the fraction of the reference's texels given the same label (recall)."""
    a, b = np.asarray(labels), np.asarray(reference)
    if a.shape != b.shape:
        raise ValueError(f"labels {a.shape} and reference {b.shape} differ in size")
    out: dict[str, Any] = {}
    for i, name in enumerate(REGIONS):
        x, y = a == i + 1, b == i + 1
        union = int(np.count_nonzero(x | y))
        inter = int(np.count_nonzero(x & y))
        out[name] = {"iou": inter / union if union else None,
                     "recall": inter / int(np.count_nonzero(y)) if np.any(y) else None}
    face_a, face_b = a > 0, b > 0
    both = face_a & face_b
    out["labelled_agree"] = (float(np.count_nonzero(a[both] == b[both]) / np.count_nonzero(both))
                             if np.any(both) else None)
    return out


def overlay(albedo: np.ndarray, labels: np.ndarray, *, max_side: int = 1024,
            alpha: float = 0.45) -> np.ndarray:
    """The mask over the albedo for review: float32 RGB display values in [0, 1] at most
    ``max_side`` per side (``services.preview``'s region colours, ``alpha`` of them)."""
    from services.preview import tone_map

    lab = np.asarray(labels)
    k = min(1.0, max_side / max(lab.shape))
    size = (max(1, round(lab.shape[1] * k)), max(1, round(lab.shape[0] * k)))
    lab = cv2.resize(lab, size, interpolation=cv2.INTER_NEAREST)
    tex = cv2.resize(_albedo_srgb(albedo), size, interpolation=cv2.INTER_AREA)
    colours = tone_map(lab, kind="mask")
    return np.where(lab[..., None] > 0, (1 - alpha) * tex + alpha * colours, tex).astype(np.float32)


def landmark_view(render: FrontalRender, landmarks: FaceLandmarks) -> np.ndarray:
    """The render cropped to the face's box with the landmarks and the region outlines drawn,
    float32 RGB in [0, 1] (the review's second picture)."""
    img = render.image.copy()
    labels = image_regions(landmarks.points, img.shape[:2])
    edges = cv2.morphologyEx(labels, cv2.MORPH_GRADIENT, np.ones((3, 3), np.uint8)) > 0
    img[edges] = (255, 255, 255)
    for x, y in landmarks.points:
        cv2.circle(img, (round(float(x)), round(float(y))), 1, (40, 220, 40), -1)
    cx, cy, side, _ = landmarks.roi
    s = img.shape[0]
    x0, y0 = int(max(0, cx - side / 2)), int(max(0, cy - side / 2))
    x1, y1 = int(min(s, cx + side / 2)), int(min(s, cy + side / 2))
    return img[y0:y1, x0:x1].astype(np.float32) / 255.0


def main(argv: list[str] | None = None) -> int:
    """``python -m services.landmarks install-model [DEST] [--wheel WHEEL]`` (``make setup``)."""
    import argparse

    ap = argparse.ArgumentParser(prog="python -m services.landmarks")
    sub = ap.add_subparsers(dest="command", required=True)
    i = sub.add_parser("install-model", help="extract face_landmark.tflite from the MediaPipe "
                       f"{MEDIAPIPE_VERSION} wheel")
    i.add_argument("dest", nargs="?", default=None, help=f"default {default_model_path()}")
    i.add_argument("--wheel", default=None, help="a local copy of the wheel")
    args = ap.parse_args(argv)
    print(install_model(args.dest, wheel=args.wheel))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
