"""services.render.face: Mitsuba 3 face renders agree with services.brdf on a flat quad."""

from __future__ import annotations

import math

import numpy as np
import pytest

from services import brdf, imageio
from services.render import face

mi = pytest.importorskip("mitsuba")

LOBES = [{"m": 0.15, "weight": 0.88}, {"m": 0.05, "weight": 0.12}]
WIDE = [{"m": 0.3, "weight": 0.6}, {"m": 0.2, "weight": 0.4}]
D = 4.0  # camera distance to the quad
FOV = 12.0
N = 24  # image side


def _quad():
    """A 2 x 2 quad in the z = 0 plane facing +z; t = 0 at the bottom (OpenGL)."""
    return {
        "positions": np.array([[-1, -1, 0], [1, -1, 0], [1, 1, 0], [-1, 1, 0]], np.float64),
        "normals": np.tile([0.0, 0.0, 1.0], (4, 1)),
        "texcoords": np.array([[0, 0], [1, 0], [1, 1], [0, 1]], np.float64),
        "indices": np.array([[0, 1, 2], [0, 2, 3]], np.int64),
    }


def _camera(light_deg: float, azimuth_deg: float = 90.0) -> face.Camera:
    a, b = math.radians(light_deg), math.radians(azimuth_deg)
    light = D * np.array([math.sin(a) * math.cos(b), math.sin(a) * math.sin(b), math.cos(a)])
    return face.Camera((0.0, 0.0, D), (0.0, 0.0, 0.0), FOV, tuple(light))


SUB = 4  # sub-pixels per pixel side: the box filter's area average


def _expected(cam: face.Camera, n_of_x, lobes_of_x, rho=1.0) -> np.ndarray:
    """rho f_s (n.l) E averaged over each pixel's footprint on the quad (services.brdf),
    E = D^2 / r^2 (unit irradiance at normal incidence at the target)."""
    t = math.tan(math.radians(FOV) / 2) * D
    c = (np.arange(N * SUB) + 0.5) / (N * SUB) * 2 - 1
    x, y = np.meshgrid(c * t, -c * t)  # row 0 at the top (+y)
    p = np.stack([x, y, np.zeros_like(x)], -1)
    v = np.array(cam.origin) - p
    v /= np.linalg.norm(v, axis=-1, keepdims=True)
    l = np.array(cam.light) - p
    r2 = np.sum(l * l, -1)
    l /= np.sqrt(r2)[..., None]
    out = np.zeros(x.shape)
    n = n_of_x(x)
    for (lobes, sel) in lobes_of_x(x):
        f = brdf.specular_two_lobe(n, l, v, lobes)
        out[sel] = (rho * f * np.maximum(np.sum(n * l, -1), 0) * D * D / r2)[sel]
    return out.reshape(N, SUB, N, SUB).mean(axis=(1, 3))


def _agree(img, ref, *, pixel=0.03, mean=0.005):
    """Per pixel within the 64-sample noise of the pixel average; on average (the bias of Smith
    against V-groove shadowing) within ``mean``."""
    np.testing.assert_allclose(img, ref, rtol=pixel)
    assert abs(img.mean() / ref.mean() - 1) < mean


def _render(cam, **kw):
    p = face.render_face(_quad(), camera=cam, width=N, spp=64, passes=("specular",), **kw)
    assert p.diffuse is None and p.meta["variant"] == "scalar_rgb" and p.meta["spp"] == 64
    return p.specular


@pytest.mark.parametrize("light_deg", [8.0, 30.0])
def test_flat_quad_matches_services_brdf(light_deg):
    cam = _camera(light_deg)
    img = _render(cam, brdf={"lobes": LOBES})
    ref = _expected(cam, lambda x: np.broadcast_to([0.0, 0.0, 1.0], x.shape + (3,)),
                    lambda x: [(LOBES, np.ones(x.shape, bool))])
    assert np.allclose(img[..., 0], img[..., 1]) and np.allclose(img[..., 0], img[..., 2])
    _agree(img[..., 0], ref)


def test_region_lobes_and_specular_albedo_per_texel(tmp_path):
    """Left half of the texture: label 1 (two narrow lobes), right half: label 2 (wide), and a
    specular albedo of 0.5 on the right; an EXR file for the albedo (the band-encoded route)."""
    cam = _camera(8.0)
    mask = np.ones((16, 16), np.uint8)
    mask[:, 8:] = 2
    rho = np.ones((16, 16), np.float32)
    rho[:, 8:] = 0.5
    path = imageio.write_exr(tmp_path / "specular_albedo.exr", rho, kind="specular_albedo",
                             half=True, pixel_size_um=10.0)
    img = _render(cam, region_mask=mask, region_brdfs={1: {"lobes": LOBES}, 2: {"lobes": WIDE}},
                  specular_albedo=path, workdir=tmp_path / "work")
    flat = lambda x: np.broadcast_to([0.0, 0.0, 1.0], x.shape + (3,))
    left = _expected(cam, flat, lambda x: [(LOBES, x < 0)])
    right = _expected(cam, flat, lambda x: [(WIDE, x > 0)], rho=0.5)
    cols = np.arange(N)
    # away from the seam, where the bilinear albedo blends over a texel (3.6 pixels)
    keep_l, keep_r = cols < N // 2 - 4, cols >= N // 2 + 4
    _agree(img[:, keep_l, 0], left[:, keep_l])
    _agree(img[:, keep_r, 0], right[:, keep_r])


@pytest.mark.parametrize("axis", [0, 1])
def test_normal_map_tangent_frame(axis):
    """A constant tangent-space normal tilted 10 degrees towards +x (the texture's columns) or
    +y (towards row 0, SPEC section 2) tilts the world normal towards +x or +y."""
    cam = _camera(8.0, azimuth_deg=0.0 if axis == 0 else 90.0)
    a = math.radians(10.0)
    n = np.zeros(3)
    n[axis], n[2] = math.sin(a), math.cos(a)
    img = _render(cam, brdf={"lobes": LOBES}, normals=np.tile(n.astype(np.float32), (8, 8, 1)))
    ref = _expected(cam, lambda x: np.broadcast_to(n, x.shape + (3,)),
                    lambda x: [(LOBES, np.ones(x.shape, bool))])
    wrong = n.copy()
    wrong[axis] = -wrong[axis]
    ref_wrong = _expected(cam, lambda x: np.broadcast_to(wrong, x.shape + (3,)),
                          lambda x: [(LOBES, np.ones(x.shape, bool))])
    _agree(img[..., 0], ref)
    assert np.abs(img[..., 0] - ref_wrong).max() > 10 * np.abs(img[..., 0] - ref).max()


def test_diffuse_pass_and_polarization():
    cam = _camera(8.0)
    p = face.render_face(_quad(), camera=cam, width=N, spp=4, diffuse_albedo=0.6)
    t = math.tan(math.radians(FOV) / 2) * D
    c = (np.arange(N) + 0.5) / N * 2 - 1
    x, y = np.meshgrid(c * t, -c * t)
    l = np.array(cam.light)[None, None] - np.stack([x, y, 0 * x], -1)
    r2 = np.sum(l * l, -1)
    lam = 0.6 / math.pi * (l[..., 2] / np.sqrt(r2)) * D * D / r2
    np.testing.assert_allclose(p.diffuse[..., 1], lam, rtol=0.01)
    np.testing.assert_allclose(face.compose(p, "cross"), 0.5 * p.diffuse)
    np.testing.assert_allclose(face.compose(p, "parallel"), p.specular + 0.5 * p.diffuse)
    with pytest.raises(ValueError, match="polarization"):
        face.compose(p, "circular")


def test_bad_inputs_are_named():
    cam = _camera(8.0)
    with pytest.raises(ValueError, match="one or two lobes"):
        _render(cam, brdf={"lobes": [{"m": 0.1, "weight": 0.5}, {"m": 0.2, "weight": 0.3},
                                     {"m": 0.3, "weight": 0.2}]})
    with pytest.raises(ValueError, match="eta"):
        _render(cam, region_mask=np.ones((4, 4), np.uint8),
                region_brdfs={1: {"lobes": LOBES, "eta": 1.5}})
    with pytest.raises(ValueError, match="normal map needs 3 channels"):
        _render(cam, normals=np.ones((4, 4), np.float32))
    with pytest.raises(ValueError, match="variant"):
        _render(cam, variant="cuda_ad_rgb")
    with pytest.raises(ValueError, match="passes"):
        face.render_face(_quad(), camera=cam, width=8, passes=("glints",))
    with pytest.raises(ValueError, match="mesh: missing 'normals'"):
        face.render_face({"positions": np.zeros((3, 3))}, camera=cam, width=8)


def test_face_camera_frames_the_head_of_a_bust():
    rng = np.random.default_rng(0)
    shoulders = rng.uniform([-4, -4, -2], [4, -1, 0], (500, 3))
    head = rng.uniform([-1.2, -1, -1], [1.2, 4, 1.5], (500, 3))
    cam = face.face_camera(np.concatenate([shoulders, head]), width=64, height=64)
    assert cam.target[1] > 0.5 and cam.origin[2] > 1.5  # above the shoulders, in front
    lx = np.array(cam.light) - np.array(cam.target)
    ox = np.array(cam.origin) - np.array(cam.target)
    angle = math.degrees(math.acos(lx @ ox / np.linalg.norm(lx) / np.linalg.norm(ox)))
    assert angle == pytest.approx(face.DEFAULT_LIGHT_OFFSET_DEG)
