"""services.render.face: Mitsuba 3 face renders agree with services.brdf on a flat quad."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest

from services import brdf, imageio
from services.render import face
from tests.test_api_scan_import import _post, _run, scan_inputs  # noqa: F401 - the fixture

mi = pytest.importorskip("mitsuba")

from services.render import llvm

#: What ``variant="auto"`` picks on this machine (llvm_ad_rgb where an LLVM 16+ compiles the BSDF).
AUTO = "llvm_ad_rgb" if llvm.usable()[0] else "scalar_rgb"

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
    assert p.diffuse is None and p.meta["variant"] == AUTO and p.meta["spp"] == 64
    return p.specular


@pytest.mark.parametrize("light_deg", [8.0, 30.0])
def test_flat_quad_matches_services_brdf(light_deg):
    cam = _camera(light_deg)
    img = _render(cam, brdf={"lobes": LOBES})
    ref = _expected(cam, lambda x: np.broadcast_to([0.0, 0.0, 1.0], x.shape + (3,)),
                    lambda x: [(LOBES, np.ones(x.shape, bool))])
    assert np.allclose(img[..., 0], img[..., 1]) and np.allclose(img[..., 0], img[..., 2])
    _agree(img[..., 0], ref)


@pytest.mark.parametrize("variant", face.MITSUBA_VARIANTS)
def test_each_variant_matches_services_brdf(variant):
    # Both renderers the face render can use, each against the closed form (auto takes one).
    if variant == "llvm_ad_rgb" and not llvm.usable()[0]:
        pytest.skip(f"llvm_ad_rgb not usable here: {llvm.usable()[1]}")
    cam = _camera(8.0)
    p = face.render_face(_quad(), camera=cam, width=N, spp=64, passes=("specular",),
                         brdf={"lobes": LOBES}, variant=variant)
    assert p.meta["variant"] == variant
    ref = _expected(cam, lambda x: np.broadcast_to([0.0, 0.0, 1.0], x.shape + (3,)),
                    lambda x: [(LOBES, np.ones(x.shape, bool))])
    _agree(p.specular[..., 0], ref)


def test_llvm_calls_are_cut_to_the_lane_budget(monkeypatch):
    # The JIT variant holds a render call's samples at once: 16 asked per call at N^2 pixels
    # with a budget of 4 per pixel gives four calls of 4 (the same 16 samples in all).
    if not llvm.usable()[0]:
        pytest.skip(f"llvm_ad_rgb not usable here: {llvm.usable()[1]}")
    monkeypatch.setattr(face, "LLVM_MAX_LANES", N * N * 4)
    seen = []
    p = face.render_face(_quad(), camera=_camera(8.0), width=N, spp=16, spp_per_pass=16,
                         passes=("specular",), variant="llvm_ad_rgb",
                         progress=lambda f, m="": seen.append(m))
    assert [m.rpartition(": ")[2] for m in seen if m.endswith("spp")] == \
        ["4/16 spp", "8/16 spp", "12/16 spp", "16/16 spp"]
    assert p.meta["spp"] == 16 and p.meta["sampler"] == "stratified"


def test_auto_takes_scalar_rgb_for_maps_above_the_jits_budget(monkeypatch):
    # The JIT variant keeps about three times a map's half floats: "auto" leaves maps larger
    # than LLVM_AUTO_MAX_TEXELS (16K ones in production; 8 x 8 here) to scalar_rgb.
    monkeypatch.setattr(face, "LLVM_AUTO_MAX_TEXELS", 8 * 8)
    flat = np.zeros((8, 8, 3), np.float32)
    flat[..., 2] = 1.0
    got = {}
    for side in (8, 16):
        n = np.resize(flat, (side, side, 3))
        got[side] = face.render_face(_quad(), camera=_camera(8.0), width=8, spp=4,
                                     passes=("specular",), normals=n).meta["variant"]
    assert got == {8: AUTO, 16: "scalar_rgb"}


def test_libllvm_search_takes_the_newest_of_16_or_later(tmp_path, monkeypatch):
    for name in ("libLLVM-14.0.6.so.1", "libLLVM-15.so", "libLLVM-17.so.1", "libLLVM.so.19.1",
                 "libLLVMfoo.so"):
        (tmp_path / name).write_bytes(b"")
    monkeypatch.setattr(llvm, "_SEARCH", (str(tmp_path),))
    assert llvm.find_libllvm() == tmp_path / "libLLVM.so.19.1"
    (tmp_path / "libLLVM.so.19.1").unlink()
    (tmp_path / "libLLVM-17.so.1").unlink()
    assert llvm.find_libllvm() is None  # only 14 and 15 left


def test_llvm_15_is_never_used(tmp_path):
    # LLVM 15 aborts the process compiling the roughconductor: with it loaded, auto falls back
    # to scalar_rgb and asking for llvm_ad_rgb names the reason (a fresh process: Dr.Jit loads
    # its libLLVM once).
    import glob
    import os
    import subprocess
    import sys

    old = sorted(glob.glob("/usr/lib/*/libLLVM-15.so*"))
    if not old:
        pytest.skip("no LLVM 15 on this machine")
    code = ("from services.render import face\n"
            "print(face.select_variant())\n"
            "try:\n    face.select_variant('llvm_ad_rgb')\nexcept ValueError as e:\n    print(e)\n")
    env = {**os.environ, "DRJIT_LIBLLVM_PATH": old[0]}
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env,
                         check=True, timeout=120).stdout.splitlines()
    assert out[0] == "scalar_rgb"
    assert "LLVM 15" in out[1] and "aborts" in out[1], out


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


def _pixel_geometry(cam):
    """Points at the quad's pixel centres, unit directions to the light and to the camera, and
    the point light's irradiance factor E = D^2 / r^2."""
    t = math.tan(math.radians(FOV) / 2) * D
    c = (np.arange(N) + 0.5) / N * 2 - 1
    x, y = np.meshgrid(c * t, -c * t)
    p = np.stack([x, y, 0 * x], -1)
    l = np.array(cam.light)[None, None] - p
    r2 = np.sum(l * l, -1)
    v = np.array(cam.origin)[None, None] - p
    return l / np.sqrt(r2)[..., None], v / np.linalg.norm(v, axis=-1, keepdims=True), D * D / r2


def _lambert(cam, rho_d, n):
    l, _, e = _pixel_geometry(cam)
    return rho_d / math.pi * np.sum(n * l, -1) * e


def _coupling(cam, n, rho_s, lobes=None):
    """services.render's coupling ``(1 - rho_s a(n.l)) (1 - rho_s a(n.v)) / (1 - rho_s abar)``
    at the pixel centres (the lobe weights normalized, as the face render renders them)."""
    from services.render.lobes import _albedo_table, specular_directional_albedo

    l, v, _ = _pixel_geometry(cam)
    lobes = lobes or [dict(lb) for lb in brdf.DEFAULT_LOBES]
    w = sum(lb["weight"] for lb in lobes)
    lobes = [{"m": lb["m"], "weight": lb["weight"] / w} for lb in lobes]
    _, abar = _albedo_table(tuple((lb["m"], lb["weight"]) for lb in lobes), 1.33)
    a = lambda mu: specular_directional_albedo(mu, lobes, eta=1.33)
    return (1 - rho_s * a(np.sum(n * l, -1))) * (1 - rho_s * a(np.sum(n * v, -1))) / (1 - rho_s * abar)


def test_diffuse_pass_and_polarization():
    cam = _camera(8.0)
    p = face.render_face(_quad(), camera=cam, width=N, spp=4, diffuse_albedo=0.6)
    flat = np.array([0.0, 0.0, 1.0])
    bare = face.render_face(_quad(), camera=cam, width=N, spp=4, diffuse_albedo=0.6,
                            passes=("diffuse",), coupling=False)
    np.testing.assert_allclose(bare.diffuse[..., 1], _lambert(cam, 0.6, flat), rtol=0.01)
    # coupled to the default lobe at the default specular albedo 1: near normal incidence
    # (1 - 0.020)^2 / (1 - 0.058), 2 % brighter than the bare Lambertian
    k = _coupling(cam, flat, 1.0)
    assert 1.015 < k.min() and k.max() < 1.021
    np.testing.assert_allclose(p.diffuse[..., 1], k * _lambert(cam, 0.6, flat), rtol=0.01)
    np.testing.assert_allclose(p.diffuse / bare.diffuse, np.repeat(k[..., None], 3, -1), rtol=1e-3)
    assert p.meta["coupling"] and not bare.meta["coupling"] and p.meta["sampler"] == "stratified"
    np.testing.assert_allclose(face.compose(p, "cross"), 0.5 * p.diffuse)
    np.testing.assert_allclose(face.compose(p, "parallel"), p.specular + 0.5 * p.diffuse)
    with pytest.raises(ValueError, match="polarization"):
        face.compose(p, "circular")


def test_diffuse_coupling_follows_normals_albedo_and_region_lobes():
    """A light 50 degrees off the lens towards +x, the 4K normal tilted 25 degrees away from it
    (the map's -x: the coupling must read the normal in the normal map's tangent frame), a
    specular albedo of 0.9 on the left and 0.4 on the right with the wide lobes there: each
    half is its own coupled Lambertian, 15-18 % (left) and 3-4 % (right) dimmer than the
    bare one."""
    cam = _camera(50.0, azimuth_deg=0.0)
    a = math.radians(25.0)
    n = np.array([-math.sin(a), 0.0, math.cos(a)])
    rho_s = np.full((16, 16), 0.9, np.float32)
    rho_s[:, 8:] = 0.4
    mask = np.ones((16, 16), np.uint8)
    mask[:, 8:] = 2
    kw = {"camera": cam, "width": N, "spp": 4, "diffuse_albedo": 0.5, "passes": ("diffuse",),
          "diffuse_normals": np.tile(n.astype(np.float32), (32, 32, 1))}
    p = face.render_face(_quad(), specular_albedo=rho_s, region_mask=mask,
                         region_brdfs={1: {"lobes": LOBES}, 2: {"lobes": WIDE}}, **kw)
    bare = face.render_face(_quad(), coupling=False, **kw)
    # (Mitsuba's normal-mapped Lambertian itself is 1 % below rho/pi (n.l) E at this tilt, for
    # either sign of it; the coupling is checked as the ratio to it)
    cols = np.arange(N)
    left, right = cols < N // 2 - 4, cols >= N // 2 + 4  # away from the albedo's bilinear seam
    ratio = p.diffuse[..., 0] / bare.diffuse[..., 0]
    k_l, k_r = _coupling(cam, n, 0.9, LOBES), _coupling(cam, n, 0.4, WIDE)
    np.testing.assert_allclose(ratio[:, left], k_l[:, left], rtol=2e-3)
    np.testing.assert_allclose(ratio[:, right], k_r[:, right], rtol=2e-3)
    assert 0.82 < k_l[:, left].min() and k_l[:, left].max() < 0.86
    assert 0.96 < k_r[:, right].min() and k_r[:, right].max() < 0.975
    # the normal read in a mirrored frame (towards the light) would couple differently
    k_flip = _coupling(cam, n * [-1, 1, 1], 0.9, LOBES)
    assert np.abs(k_flip[:, left] / k_l[:, left] - 1).min() > 0.1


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


def test_front_puts_the_mesh_in_the_faces_frame():
    rng = np.random.default_rng(1)
    m = {"positions": rng.normal(size=(20, 3)), "normals": rng.normal(size=(20, 3)),
         "texcoords": rng.uniform(size=(20, 2)), "indices": np.zeros((1, 3), np.int64)}
    rot = np.array([[1.0, 0, 0], [0, 0, -1], [0, 1, 0]])  # a z-up export of the mesh
    turned = dict(m, positions=m["positions"] @ rot.T, normals=m["normals"] @ rot.T)
    for front in ("-y/+z", rot.T):
        back = face._mesh_arrays(turned, "bottom", front)
        assert np.allclose(back["positions"], m["positions"]) and np.allclose(back["normals"], m["normals"])
    assert face.front_basis(None) is None
    for bad in (np.eye(3) * 2, np.diag([1.0, 1.0, -1.0]), "+q/+y"):
        with pytest.raises(ValueError, match="front|view"):
            face.front_basis(bad)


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


def _in_frame(cam, pts) -> np.ndarray:
    """Which points a square frame of ``cam`` (looking along -z, +y up) holds."""
    d = np.asarray(pts) - np.array(cam.origin)
    t = math.tan(math.radians(cam.fov_deg) / 2)
    return (np.abs(d[:, 0]) <= t * -d[:, 2]) & (np.abs(d[:, 1]) <= t * -d[:, 2])


def test_face_camera_frames_the_labelled_face_of_any_mesh():
    """A head without shoulders: the bust rule (the top 62% of the height) cuts the chin off;
    the face's regions frame it whole, and the closeup holds the nose and cheeks."""
    from services.regions import REGION_LABELS

    rng = np.random.default_rng(3)
    head = rng.uniform([-1.2, -1.5, -1], [1.2, 2.0, 1.2], (4000, 3))
    labels = np.zeros(len(head), np.int64)
    front = head[:, 2] > 0.6
    labels[front & (head[:, 1] > 0.9)] = REGION_LABELS["forehead"]
    labels[front & (head[:, 1] <= 0.9) & (np.abs(head[:, 0]) < 0.3)] = REGION_LABELS["nose"]
    labels[front & (head[:, 1] <= 0.9) & (head[:, 1] > -0.6) & (np.abs(head[:, 0]) >= 0.3)] = \
        REGION_LABELS["cheeks"]
    labels[front & (head[:, 1] <= -0.6) & (head[:, 1] > -1.4) & (np.abs(head[:, 0]) >= 0.3)] = \
        REGION_LABELS["chin"]
    face_pts = head[labels > 0]
    bust = face.face_camera(head, width=64, height=64)
    assert not _in_frame(bust, face_pts).all()  # the chin is cut
    cam = face.face_camera(head, width=64, height=64, labels=labels)
    assert _in_frame(cam, face_pts).all()
    nose = head[labels == REGION_LABELS["nose"]]
    close = face.face_camera(head, framing="closeup", width=64, height=64, labels=labels)
    assert _in_frame(close, nose).all() and not _in_frame(close, face_pts).all()
    with pytest.raises(ValueError, match="labels"):
        face.face_camera(head, labels=labels[:10])


def _dome(n=9):
    """A shallow dome over [-1, 1]^2 facing +z, t = 0 at the bottom, with its vertex normals."""
    t = np.linspace(0, 1, n)
    u, v = np.meshgrid(t, t)
    x, y = 2 * u - 1, 2 * v - 1
    z = 0.3 * (1 - 0.5 * (x * x + y * y))
    pos = np.stack([x, y, z], -1).reshape(-1, 3)
    nrm = np.stack([0.3 * x, 0.3 * y, np.ones_like(x)], -1).reshape(-1, 3)
    nrm /= np.linalg.norm(nrm, axis=1, keepdims=True)
    idx = []
    for i in range(n - 1):
        for j in range(n - 1):
            a = i * n + j
            idx += [[a, a + 1, a + n + 1], [a, a + n + 1, a + n]]
    return {"positions": pos, "normals": nrm, "texcoords": np.stack([u, v], -1).reshape(-1, 2),
            "indices": np.array(idx, np.int64)}


def face_meso_normals(meso_path):
    from services.render import normals_from_displacement

    img = imageio.read_image(meso_path)
    return normals_from_displacement(img.pixels, pixel_size_um=img.pixel_size_um)


def test_face_figures_write_each_figure(tmp_path):
    rng = np.random.default_rng(5)
    import cv2

    coarse = cv2.GaussianBlur(rng.normal(0, 60, (32, 32)).astype(np.float32), (0, 0), 2.0)
    meso = imageio.write_exr(tmp_path / "meso.exr", coarse, kind="displacement",
                             pixel_size_um=100.0, units="um")
    fine = cv2.resize(coarse, (128, 128), interpolation=cv2.INTER_CUBIC)
    fine += rng.normal(0, 6, (128, 128)).astype(np.float32)  # the microstructure
    disp = imageio.write_exr(tmp_path / "displacement.exr", fine, kind="displacement",
                             pixel_size_um=25.0, units="um")
    from services.render import normals_from_displacement

    normals = imageio.write_exr(tmp_path / "normals.exr", normals_from_displacement(fine, pixel_size_um=25.0),
                                kind="normal", pixel_size_um=25.0)
    synth = {"normals": normals, "specular_albedo": np.full((16, 16), 0.8, np.float32),
             "displacement": disp}
    seen = []
    r = face.face_figures(_dome(), tmp_path / "out", synthesis=synth, meso_displacement=meso,
                          diffuse_albedo=0.5, width=40, spp=2, workdir=tmp_path / "work",
                          progress=lambda f, m="": seen.append(f))
    assert set(r["figures"]) == {"fig08_meso_vs_synthesized", "fig10_brdf_scales", "fig12_face"}
    assert "fig09_alpha" in r["skipped"] and r["variant"] == AUTO and r["spp"] == 2
    assert seen[-1] == 1.0 and all(b >= a - 1e-9 for a, b in itertools.pairwise(seen))
    for stem, fig in r["figures"].items():
        img = imageio.read_image(fig["exr"]).pixels
        assert img.shape == (40, 2 * 40 + 8, 3), stem  # two panels and the gap
        assert (tmp_path / "out" / f"{stem}.png").is_file()
        assert len(fig["panels"]) == 2
    # the meso-scale lobes are wider than the micro-scale ones by the missing RMS slope
    assert r["micro_rms_slope"] > 0
    assert all(w["m"] > lb["m"] for w, lb in zip(r["meso_scale_lobes"]["default"], brdf.DEFAULT_LOBES))
    f8 = imageio.read_image(r["figures"]["fig08_meso_vs_synthesized"]["exr"]).pixels
    assert not np.allclose(f8[:, :40], f8[:, 48:], rtol=0.05)  # different normals, different glints
    f12 = imageio.read_image(r["figures"]["fig12_face"]["exr"]).pixels
    spec_plus = f12[:, :40] - f12[:, 48:]  # parallel - cross = the specular pass
    assert spec_plus.min() > -1e-3 and spec_plus.max() > 0.01
    assert (tmp_path / "out" / "face_renders.json").is_file()
    # the maps' orientation (uv_origin) is applied once: the figure's cross-polarized panel is
    # render_face's diffuse pass of the same mesh and maps, sample for sample
    rows = np.linspace(0.1, 0.9, 16, dtype=np.float32)[:, None, None] * np.ones((16, 16, 3), np.float32)
    r2 = face.face_figures(_dome(), tmp_path / "out2", synthesis=synth, meso_displacement=meso,
                           diffuse_albedo=rows, uv_origin="top", width=40, spp=2,
                           figures=("fig12_face",), workdir=tmp_path / "work")
    ref = face.render_face(_dome(), framing="face", diffuse_albedo=rows, uv_origin="top", width=40,
                           spp=2, passes=("diffuse",), diffuse_normals=face_meso_normals(meso),
                           specular_albedo=synth["specular_albedo"])  # the same coupling
    cross = imageio.read_image(r2["figures"]["fig12_face"]["exr"]).pixels[:, 48:]
    np.testing.assert_allclose(cross, 0.5 * ref.diffuse, rtol=2e-3, atol=1e-4)  # half floats


def _stored_synthesis(client, workspace, staff, scan_inputs, tmp_path):  # noqa: F811
    """A scan imported as mesh + maps (the cylinder patch of tests/test_api_scan_import.py) and a
    finished alpha 0.5 synthesis' stored 4x maps (as a stitch would store them): (its job id,
    the scan's pitch)."""
    from services.db.models import FaceScan, JobState
    from services.db.session import session_scope
    from services.storage import open_store
    from workers.dispatch import create_job

    files, h, _ = scan_inputs
    r = _post(client, staff, {"mesh": files["glb"], "normals": files["tangent"], "mask": files["mask"],
                              "displacement": files["disp8"], "specular_albedo": files["spec8"],
                              "diffuse_albedo": files["diffuse8"]}, normal_space="tangent",
              front="+z/+y")
    assert r.status_code == 202, r.text
    assert _run(workspace, r.json()["id"]) == "succeeded"
    with session_scope(workspace.database_url) as db:
        scan = db.query(FaceScan).one()
        scan_id, pitch = scan.id, scan.pixel_size_um
    out = _synthesis_maps(tmp_path / "synth", h, pitch, seed=3)
    store = open_store(workspace.store_url)
    with session_scope(workspace.database_url) as db:
        job = create_job(db, kind="synthesis", params={"scan_id": scan_id, "alpha": 0.5, "seed": 3,
                                                       "scale": 4, "exemplars": {}})
        _store_maps(db, store, out, job.id)
        job.state, job.progress, job.result = JobState.succeeded, 1.0, {"artifacts": {}}
        return job.id, pitch


def _synthesis_maps(out, h, pitch, *, seed):
    """A synthesis' ``displacement``, ``normals`` and ``specular_albedo`` at 4x the scan's pitch:
    the scan's heights upsampled with a seeded microstructure."""
    from services.render import normals_from_displacement

    rng = np.random.default_rng(seed)
    fine = np.kron(h.astype(np.float32), np.ones((4, 4), np.float32)) * 2.0
    fine += rng.normal(0, 0.5, fine.shape).astype(np.float32)
    imageio.write_exr(out / "displacement.exr", fine, kind="displacement", pixel_size_um=pitch / 4, units="um")
    imageio.write_exr(out / "normals.exr", normals_from_displacement(fine, pixel_size_um=pitch / 4),
                      kind="normal", pixel_size_um=pitch / 4)
    imageio.write_exr(out / "specular_albedo.exr", np.full(fine.shape, 0.9, np.float32),
                      kind="specular_albedo", half=True, pixel_size_um=pitch / 4)
    return out


def _store_maps(db, store, out, job_id):
    from workers.artifacts import store_file

    for name, kind in (("displacement.exr", "displacement"), ("normals.exr", "normal"),
                       ("specular_albedo.exr", "specular_albedo")):
        store_file(db, store, out / name, name=name, kind=kind, job_id=job_id)


def test_face_render_job_through_the_api(client, workspace, tokens, enqueued, scan_inputs,  # noqa: F811
                                         tmp_path):
    """``POST /v1/renders {"face": true}`` on a finished synthesis: the render job's real body
    stores each figure asked for (EXR + PNG) and names them on the synthesis job."""
    from tests.api_fixtures import assert_problem, bearer
    from workers.jobs_render import render
    from workers.runtime import run_job

    staff = tokens["staff"]
    synth_id, _ = _stored_synthesis(client, workspace, staff, scan_inputs, tmp_path)
    s = bearer(staff)
    assert_problem(client.post("/v1/renders", json={"exemplar_id": "x", "face": True}, headers=s), 422)
    assert_problem(client.post("/v1/renders", json={"job_id": synth_id, "face": True,
                                                    "compare_job_id": "nope"}, headers=s), 422)
    assert_problem(client.post("/v1/renders", json={"job_id": synth_id, "face": True,
                                                    "face_figures": ["fig11"]}, headers=s), 422)
    asked = ["fig08_meso_vs_synthesized", "fig10_brdf_scales", "fig12_face"]
    r = client.post("/v1/renders", json={"job_id": synth_id, "face": True, "face_width": 32,
                                         "face_spp": 2, "face_figures": asked}, headers=s)
    assert r.status_code == 202, r.text
    rj = r.json()
    assert rj["params"]["face"] is True and rj["params"]["face_width"] == 32
    assert run_job(rj["id"], render, settings=workspace) == "succeeded"
    done = client.get(f"/v1/jobs/{rj['id']}", headers=s).json()
    assert done["progress"] == 1.0 and done["children"] == []  # no Fig. 9: no alpha 1.0 synthesis
    res = done["result"]
    assert res["face_figures"] == asked
    assert res["variant"] == AUTO and res["spp"] == 2
    assert res["skipped"] == {"fig09_alpha": "not asked for"}
    assert res["front"] == [[1, 0, 0], [0, 1, 0], [0, 0, 1]]  # the import's, stated there
    synth = client.get(f"/v1/jobs/{synth_id}", headers=s).json()
    named = synth["result"]["face_renders"]
    for stem in res["face_figures"]:
        assert {f"face/{stem}.exr", f"face/{stem}.png"} <= set(named)
    exr = tmp_path / "fig12.exr"
    exr.write_bytes(client.get(f"/v1/artifacts/{named['face/fig12_face.exr']}/content", headers=s).content)
    img = imageio.read_image(exr).pixels
    assert img.shape == (32, 72, 3) and img[:, :32].max() > 0  # the cylinder is lit


def test_fig9_alpha_1_child_fails_then_retries_only_what_is_missing(client, workspace, tokens, enqueued,
                                                                     scan_inputs, tmp_path):  # noqa: F811
    """A face render asked for Fig. 9 without ``compare_job_id`` fans out to the alpha 1.0
    synthesis (same parameters, alpha 1.0) and waits; the child's failure fails the render,
    naming it; a retry re-queues that child, not a second one; once it has succeeded, a failed
    figures step is all that a second retry runs."""
    from services.db.models import Artifact, Job, JobState
    from services.db.session import session_scope
    from services.storage import open_store
    from tests.api_fixtures import bearer
    from workers.jobs_render import render
    from workers.jobs_synthesis import synthesis
    from workers.runtime import CHILDREN, complete_parent, run_job

    staff = tokens["staff"]
    s = bearer(staff)
    synth_id, pitch = _stored_synthesis(client, workspace, staff, scan_inputs, tmp_path)
    r = client.post("/v1/renders", json={"job_id": synth_id, "face": True, "face_width": 24,
                                         "face_spp": 1, "face_figures": ["fig09_alpha"]}, headers=s)
    assert r.status_code == 202, r.text
    rid = r.json()["id"]
    assert run_job(rid, render, settings=workspace) == "waiting"
    waiting = client.get(f"/v1/jobs/{rid}", headers=s).json()
    (child_id,) = waiting["children"]
    child = client.get(f"/v1/jobs/{child_id}", headers=s).json()
    source = client.get(f"/v1/jobs/{synth_id}", headers=s).json()
    assert child["kind"] == "synthesis" and child["parent_id"] == rid
    assert child["params"] == {**source["params"], "alpha": 1.0, "compare_index": 0}
    assert waiting["state"] == "running" and child_id in waiting["message"]
    assert waiting["result"]["compare_job_id"] == child_id
    with session_scope(workspace.database_url) as db:
        assert db.get(Job, child_id).owner_token_id == db.get(Job, rid).owner_token_id is not None
    # The child's plan fails (the stored synthesis has no exemplars): so does the face render.
    assert run_job(child_id, synthesis, settings=workspace) == "failed"
    failed = client.get(f"/v1/jobs/{rid}", headers=s).json()
    assert failed["state"] == "failed" and f"synthesis {child_id} failed" in failed["message"]
    # A retry re-queues the failed child; no second synthesis.
    assert client.post(f"/v1/jobs/{rid}/retry", headers=s).status_code == 202
    assert run_job(rid, render, settings=workspace) == "waiting"
    again = client.get(f"/v1/jobs/{rid}", headers=s).json()
    assert again["children"] == [child_id]
    assert client.get(f"/v1/jobs/{child_id}", headers=s).json()["state"] == "queued"
    assert "0 created, 1 re-queued, 0 kept" in client.get(f"/v1/jobs/{rid}/logs", headers=s).text
    # The child succeeds as a stitch ends it (different microstructure: seed 4) without its
    # normals: the figures step fails, and so does the face render.
    _, h, _ = scan_inputs
    store = open_store(workspace.store_url)
    with session_scope(workspace.database_url) as db:
        job = db.get(Job, child_id)
        job.state, job.worker = JobState.running, CHILDREN
        _store_maps(db, store, _synthesis_maps(tmp_path / "alpha1", h, pitch, seed=4), child_id)
        db.query(Artifact).filter(Artifact.job_id == child_id, Artifact.name == "normals.exr").delete()
    complete_parent(child_id, workspace, state=JobState.succeeded, message="stitched")
    kids = client.get("/v1/jobs", params={"parent": rid}, headers=s).json()["items"]
    (step,) = [k for k in kids if k["kind"] == "render"]
    assert step["params"] == {"root_job_id": rid} and step["state"] == "queued"
    assert run_job(step["id"], render, settings=workspace) == "failed"
    failed = client.get(f"/v1/jobs/{rid}", headers=s).json()
    assert failed["state"] == "failed" and f"render {step['id']} failed" in failed["message"]
    assert "normals.exr" in failed["error"]
    # The normals back, a second retry keeps the child and runs the figures step alone.
    with session_scope(workspace.database_url) as db:
        _store_maps(db, store, tmp_path / "alpha1", child_id)
    assert client.post(f"/v1/jobs/{rid}/retry", headers=s).status_code == 202
    assert run_job(rid, render, settings=workspace) == "waiting"
    assert "0 created, 0 re-queued, 1 kept" in client.get(f"/v1/jobs/{rid}/logs", headers=s).text
    assert client.get(f"/v1/jobs/{step['id']}", headers=s).json()["state"] == "queued"
    assert run_job(step["id"], render, settings=workspace) == "succeeded"
    done = client.get(f"/v1/jobs/{rid}", headers=s).json()
    assert done["state"] == "succeeded" and done["progress"] == 1.0
    assert done["result"]["face_figures"] == ["fig09_alpha"]
    assert done["result"]["compare_job_id"] == child_id
    arts = {a["name"]: a["id"] for a in client.get(f"/v1/jobs/{rid}/artifacts", headers=s).json()["items"]}
    exr = tmp_path / "fig09.exr"
    exr.write_bytes(client.get(f"/v1/artifacts/{arts['face/fig09_alpha.exr']}/content", headers=s).content)
    img = imageio.read_image(exr).pixels
    assert img.shape == (24, 56, 3)
    assert not np.allclose(img[:, :24], img[:, 32:], rtol=0.05)  # alpha 1.0 | alpha 0.5


def test_a_failed_tile_of_the_alpha_1_synthesis_fails_the_face_render(client, workspace, tokens, enqueued,
                                                                      scan_inputs, tmp_path):  # noqa: F811
    """Two levels down: a tile of the alpha 1.0 synthesis fails, which ends that synthesis
    (it waits on its tiles) and, through it, the face render waiting on it, naming the child."""
    from services.db.models import Job, JobState
    from services.db.session import session_scope
    from services.errors import InvalidInput
    from tests.api_fixtures import bearer
    from workers.dispatch import create_job
    from workers.jobs_render import render
    from workers.runtime import CHILDREN, run_job

    s = bearer(tokens["staff"])
    synth_id, _ = _stored_synthesis(client, workspace, tokens["staff"], scan_inputs, tmp_path)
    r = client.post("/v1/renders", json={"job_id": synth_id, "face": True, "face_width": 16, "face_spp": 1},
                    headers=s)
    rid = r.json()["id"]
    assert run_job(rid, render, settings=workspace) == "waiting"
    (child_id,) = client.get(f"/v1/jobs/{rid}", headers=s).json()["children"]
    with session_scope(workspace.database_url) as db:  # the child planned and fanned out its tile
        child = db.get(Job, child_id)
        child.state, child.worker = JobState.running, CHILDREN
        child.result = {"fan_out": {"child_kind": "synthesis_tile", "key": "tile_index", "total": 1, "done": []}}
        tile_id = create_job(db, kind="synthesis_tile", parent_id=child_id,
                             params={"root_job_id": child_id, "tile_index": 0}).id

    def broken(ctx):
        raise InvalidInput("the tile's plan file is unreadable")

    assert run_job(tile_id, broken, settings=workspace) == "failed"
    child = client.get(f"/v1/jobs/{child_id}", headers=s).json()
    assert child["state"] == "failed" and f"synthesis_tile {tile_id} failed" in child["message"]
    done = client.get(f"/v1/jobs/{rid}", headers=s).json()
    assert done["state"] == "failed" and done["message"] == (
        f"synthesis {child_id} failed: the tile's plan file is unreadable")


def test_cancelling_the_alpha_1_synthesis_ends_the_face_render(client, workspace, tokens, enqueued,
                                                                scan_inputs, tmp_path):  # noqa: F811
    """The alpha 1.0 synthesis is a job users see and may cancel; the face render waiting on
    it then ends cancelled, naming it, instead of waiting for ever, and may be retried."""
    from tests.api_fixtures import bearer
    from workers.jobs_render import render
    from workers.runtime import run_job

    s = bearer(tokens["staff"])
    synth_id, _ = _stored_synthesis(client, workspace, tokens["staff"], scan_inputs, tmp_path)
    rid = client.post("/v1/renders", json={"job_id": synth_id, "face": True}, headers=s).json()["id"]
    assert run_job(rid, render, settings=workspace) == "waiting"
    (child_id,) = client.get(f"/v1/jobs/{rid}", headers=s).json()["children"]
    assert client.post(f"/v1/jobs/{child_id}/cancel", headers=s).json()["state"] == "cancelled"
    done = client.get(f"/v1/jobs/{rid}", headers=s).json()
    assert done["state"] == "cancelled" and done["message"] == f"synthesis {child_id} cancelled"
    assert client.post(f"/v1/jobs/{rid}/retry", headers=s).status_code == 202
    assert run_job(rid, render, settings=workspace) == "waiting"
    assert client.get(f"/v1/jobs/{child_id}", headers=s).json()["state"] == "queued"


@pytest.mark.slow
def test_fig9_from_one_face_render_job_on_a_worker(workspace, api_server, worker, staff_token, scan_inputs,  # noqa: F811
                                                   tmp_path):
    """The whole story on real parts (a ``microgeo serve`` process, a ``microgeo worker``
    process): a scan imported as mesh + maps, a real alpha 0.5 synthesis, then one face render
    job with no ``compare_job_id``. It queues the alpha 1.0 synthesis as its child (every
    parameter of the rendered one, alpha 1.0: a normal synthesis with its tiles and its own
    outputs), waits for it, and renders every figure; Fig. 9's halves differ."""
    import httpx

    from services.exemplar_import import import_exemplar
    from services.imageio import write_exr
    from services.skin import generate_skin
    from tests.api_fixtures import bearer
    from tests.conftest import wait_job

    files, _, _ = scan_inputs
    api = httpx.Client(base_url=api_server, headers=bearer(staff_token), timeout=60)
    r = _post(api, staff_token, {"mesh": files["glb"], "normals": files["tangent"], "mask": files["mask"],
                                 "displacement": files["disp8"], "specular_albedo": files["spec8"],
                                 "diffuse_albedo": files["diffuse8"]}, normal_space="tangent")
    assert r.status_code == 202, r.text
    imp = wait_job(workspace, r.json()["id"], timeout=120)
    assert imp.state.value == "succeeded", (imp.error, worker.log()[-3000:])
    ex = tmp_path / "exemplar"
    disp = 6.0 * generate_skin((128, 128), region="forehead", pixel_size_um=30.0, seed=4)  # rough: glints
    write_exr(ex / "displacement.exr", disp, kind="displacement", units="um", pixel_size_um=30.0)
    write_exr(ex / "specular_albedo.exr", np.full(disp.shape, 0.8, np.float32), kind="specular_albedo",
              pixel_size_um=30.0, half=True)
    ex_id = import_exemplar(ex, region="forehead", settings=workspace)["id"]
    r = api.post("/v1/synthesis", json={"scan_id": imp.result["scan_id"], "alpha": 0.5, "seed": 3, "scale": 2,
                                        "exemplars": {"forehead": ex_id, "nose": ex_id}})
    assert r.status_code == 202, r.text
    synth = wait_job(workspace, r.json()["id"], timeout=240)
    assert synth.state.value == "succeeded", (synth.error, synth.message, worker.log()[-3000:])

    r = api.post("/v1/renders", json={"job_id": synth.id, "face": True, "face_width": 24, "face_spp": 1})
    assert r.status_code == 202, r.text
    rid = r.json()["id"]
    done = wait_job(workspace, rid, timeout=300)
    assert done.state.value == "succeeded", (done.error, done.message, worker.log()[-3000:])
    job = api.get(f"/v1/jobs/{rid}").json()
    kids = {k["kind"]: k for k in api.get("/v1/jobs", params={"parent": rid}).json()["items"]}
    assert set(kids) == {"synthesis", "render"} and len(job["children"]) == 2
    child = kids["synthesis"]
    assert child["params"] == {**synth.params, "alpha": 1.0, "compare_index": 0}
    assert child["state"] == "succeeded" and job["result"]["compare_job_id"] == child["id"]
    assert kids["render"]["params"] == {"root_job_id": rid}
    tiles = api.get("/v1/jobs", params={"parent": child["id"]}).json()["items"]
    assert {t["kind"] for t in tiles} == {"synthesis_tile", "synthesis_stitch"}
    own = {a["name"] for a in api.get(f"/v1/jobs/{child['id']}/artifacts").json()["items"]}
    assert {"normals.exr", "specular_albedo.exr", "displacement.exr"} <= own
    assert f"alpha 1.0 synthesis {child['id']} for Fig. 9: 1 created" in api.get(f"/v1/jobs/{rid}/logs").text
    res = job["result"]
    assert res["face_figures"] == sorted(["fig08_meso_vs_synthesized", "fig09_alpha", "fig10_brdf_scales",
                                          "fig12_face"])
    assert res["skipped"] == {} and job["progress"] == 1.0
    arts = {a["name"]: a["id"] for a in api.get(f"/v1/jobs/{rid}/artifacts").json()["items"]}
    assert {"face/fig09_alpha.png", "face/fig09_alpha_alpha1.png", "face/fig09_alpha_synth.png"} <= set(arts)
    exr = tmp_path / "fig09.exr"
    exr.write_bytes(api.get(f"/v1/artifacts/{arts['face/fig09_alpha.exr']}/content").content)
    img = imageio.read_image(exr).pixels
    assert img.shape == (24, 56, 3) and img[:, :24].max() > 0
    left, right = img[:, :24], img[:, 32:]  # alpha 1.0 | alpha 0.5: the same diffuse, other glints
    assert not np.allclose(left, right, rtol=0.05) and np.abs(left - right).mean() > 0.01 * img.mean()
    assert api.get(f"/v1/jobs/{synth.id}").json()["result"]["face_renders"]["face/fig09_alpha.exr"] == \
        arts["face/fig09_alpha.exr"]


def test_cli_render_face(tmp_path, capsys):
    """``microgeo render-face``: a GLB and a synthesis folder in, the figures out; a missing
    input is named."""
    import json

    from microgeo.cli import main
    from services.render import normals_from_displacement
    from tests.test_scan_mesh import _write_mesh

    d = _dome()
    mesh = _write_mesh(tmp_path / "dome.glb", d["positions"], d["normals"], d["texcoords"], d["indices"])
    rng = np.random.default_rng(2)
    coarse = rng.normal(0, 2, (32, 32)).astype(np.float32)
    meso = imageio.write_exr(tmp_path / "meso.exr", coarse, kind="displacement", pixel_size_um=100.0,
                             units="um")
    synth = tmp_path / "synth"
    fine = rng.normal(0, 3, (64, 64)).astype(np.float32)
    imageio.write_exr(synth / "displacement.exr", fine, kind="displacement", pixel_size_um=50.0, units="um")
    imageio.write_exr(synth / "normals.exr", normals_from_displacement(fine, pixel_size_um=50.0),
                      kind="normal", pixel_size_um=50.0)
    imageio.write_exr(synth / "specular_albedo.exr", np.ones((64, 64), np.float32), kind="specular_albedo",
                      pixel_size_um=50.0, half=True)
    out = tmp_path / "out"
    args = ["render-face", str(mesh), "--synthesis", str(synth), "--meso", str(meso), "--out", str(out),
            "--figures", "fig08_meso_vs_synthesized", "--width", "24", "--spp", "1", "--json", "--quiet"]
    assert main(args) == 0
    r = json.loads(capsys.readouterr().out)
    assert list(r["figures"]) == ["fig08_meso_vs_synthesized"] and r["width"] == 24
    assert (out / "fig08_meso_vs_synthesized.exr").is_file() and not (out / ".textures").exists()
    # The same dome exported z-up (facing -y): with its front stated it renders as the y-up one.
    rot = np.array([[1.0, 0, 0], [0, 0, -1], [0, 1, 0]])  # +y -> +z, +z -> -y
    zup = _write_mesh(tmp_path / "dome_zup.glb", d["positions"] @ rot.T, d["normals"] @ rot.T,
                      d["texcoords"], d["indices"])
    out_z = tmp_path / "out_zup"
    args_z = [zup if a == str(mesh) else out_z if a == str(out) else a for a in args]
    assert main([str(a) for a in args_z] + ["--front=-y/+z"]) == 0
    capsys.readouterr()
    same = imageio.read_image(out / "fig08_meso_vs_synthesized.exr").pixels
    turned = imageio.read_image(out_z / "fig08_meso_vs_synthesized.exr").pixels
    assert same.max() > 0 and np.abs(turned - same).max() < 1e-3 * same.max()
    # without it the camera looks at the dome's edge from +z
    assert main([str(a) for a in args_z]) == 0
    capsys.readouterr()
    edge = imageio.read_image(out_z / "fig08_meso_vs_synthesized.exr").pixels
    assert np.abs(edge - same).max() > 0.1 * same.max()
    assert main(args + ["--front", "+z/-z"]) == 2
    assert "front" in capsys.readouterr().err
    # --meshes: the named mesh renders as the whole file does; a name the file lacks is named.
    out_m = tmp_path / "out_meshes"
    assert main([str(out_m) if a == str(out) else a for a in args] + ["--meshes", "geometry_0"]) == 0
    capsys.readouterr()
    named = imageio.read_image(out_m / "fig08_meso_vs_synthesized.exr").pixels
    np.testing.assert_array_equal(named, same)
    assert main(args + ["--meshes", "head"]) == 2
    assert "has no mesh named 'head' (its meshes: 'geometry_0')" in capsys.readouterr().err
    (synth / "normals.exr").unlink()
    assert main(args) == 2
    assert "normals.exr: no such file" in capsys.readouterr().err
