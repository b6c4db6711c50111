"""Scan ingestion from mesh + maps (services/scan_mesh.py, services/tangent.py, microgeo scan).

Small synthetic meshes (a tilted plane, a cylinder patch) with analytic frames and a known
height field; no shared data needed.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import trimesh

from services import scan_mesh as SM
from services import tangent as T
from services.errors import ImageFileError
from services.imageio import read_image, write_exr, write_png

UNIT_UM = 1e4  # 1 mesh unit = 1 cm
RADIUS, ANGLE, LENGTH = 1.0, 1.0, 2.0


def _rotation(a=0.4, b=-0.7, c=1.1) -> np.ndarray:
    def rx(t):
        return np.array([[1, 0, 0], [0, np.cos(t), -np.sin(t)], [0, np.sin(t), np.cos(t)]])

    def rz(t):
        return np.array([[np.cos(t), -np.sin(t), 0], [np.sin(t), np.cos(t), 0], [0, 0, 1]])

    return rz(c) @ rx(b) @ rz(a)


def _grid(n: int):
    s, t = np.meshgrid(np.linspace(0, 1, n), np.linspace(0, 1, n))
    uv = np.stack([s.ravel(), t.ravel()], axis=1)
    k = np.arange(n * n).reshape(n, n)
    a, b, c, d = k[:-1, :-1].ravel(), k[:-1, 1:].ravel(), k[1:, 1:].ravel(), k[1:, :-1].ravel()
    faces = np.concatenate([np.stack([a, b, c], 1), np.stack([a, c, d], 1)])
    return uv, faces


def _cylinder(n: int = 33):
    """A cylinder patch: s along the arc (angle ANGLE), t along the axis (+y)."""
    uv, faces = _grid(n)
    th = (uv[:, 0] - 0.5) * ANGLE
    pos = np.stack([RADIUS * np.sin(th), uv[:, 1] * LENGTH, RADIUS * np.cos(th)], axis=1)
    nrm = np.stack([np.sin(th), np.zeros_like(th), np.cos(th)], axis=1)
    return pos, nrm, uv, faces


def _height_px(size: int, seed: int = 3) -> np.ndarray:
    """A height field in micrometres on the texture: a few Gaussian bumps and dents."""
    rng = np.random.default_rng(seed)
    yy, xx = np.mgrid[0:size, 0:size] + 0.5
    h = np.zeros((size, size))
    for _ in range(12):
        cx, cy = rng.uniform(0.2, 0.8, 2) * size
        w = rng.uniform(0.03, 0.08) * size
        h += rng.uniform(-30, 30) * np.exp(-((xx - cx) ** 2 + (yy - cy) ** 2) / (2 * w * w))
    return h


def _tangent_normals(h: np.ndarray, frames: T.TextureFrames) -> np.ndarray:
    """SPEC-frame normals of height h (um) with the frames' texel lengths: +y towards row 0."""
    dx = np.gradient(h, axis=1) / frames.step_um_x
    dy = -np.gradient(h, axis=0) / frames.step_um_y
    n = np.stack([-dx, -dy, np.ones_like(h)], axis=2)
    return (n / np.linalg.norm(n, axis=2, keepdims=True)).astype(np.float32)


def _write_mesh(path: Path, pos, nrm, uv, faces) -> Path:
    mesh = trimesh.Trimesh(pos, faces, vertex_normals=nrm, process=False,
                           visual=trimesh.visual.TextureVisuals(uv=uv))
    mesh.export(str(path))
    return path


# ------------------------------------------------------------------------------ frames


@pytest.mark.parametrize("mirrored", [False, True])
def test_vertex_tangents_of_a_tilted_plane(mirrored):
    uv, faces = _grid(5)
    rot = _rotation()
    pos = np.stack([uv[:, 0] * 3.0, uv[:, 1] * 2.0, np.zeros(len(uv))], 1) @ rot.T
    nrm = np.tile(rot[:, 2], (len(uv), 1))
    tex = uv.copy()
    if mirrored:
        tex[:, 0] = 1.0 - tex[:, 0]
    tang, signs, cn = T.vertex_tangents(pos, tex, nrm, faces)
    want_t = -rot[:, 0] if mirrored else rot[:, 0]
    np.testing.assert_allclose(tang.reshape(-1, 3), np.tile(want_t, (tang.size // 3, 1)), atol=1e-9)
    assert np.all(signs == (-1.0 if mirrored else 1.0))
    # The bitangent sign * N x T is dP/dt in both cases.
    b = signs[..., None] * np.cross(cn, tang)
    np.testing.assert_allclose(b.reshape(-1, 3), np.tile(rot[:, 1], (b.size // 3, 1)), atol=1e-9)


def test_rasterized_frames_of_a_cylinder_match_the_analytic_ones():
    pos, nrm, uv, faces = _cylinder()
    fr = T.rasterize_frames(pos, uv, nrm, faces, (64, 64), unit_um=UNIT_UM)
    assert fr.mask.mean() > 0.95
    cols = (np.arange(64) + 0.5) / 64
    th = (cols - 0.5) * ANGLE
    m = fr.mask
    want_t = np.stack([np.cos(th), 0 * th, -np.sin(th)], 1)[None].repeat(64, 0)
    t_unit = fr.tangent / np.linalg.norm(fr.tangent, axis=2, keepdims=True).clip(1e-9)
    assert np.abs(t_unit - want_t)[m].max() < 0.02
    # Interpolated, not renormalized (as a shader): slightly short between vertices.
    b = fr.bitangent[m]
    np.testing.assert_allclose(b / np.linalg.norm(b, axis=1, keepdims=True),
                               np.tile([0, 1, 0], (m.sum(), 1)), atol=1e-6)
    assert 0.999 < np.linalg.norm(b, axis=1).min() <= 1.0 + 1e-6
    # Texel lengths: the arc and the axis over 64 texels, in micrometres.
    assert np.median(fr.step_um_x[m]) == pytest.approx(RADIUS * ANGLE / 64 * UNIT_UM, rel=2e-3)
    assert np.median(fr.step_um_y[m]) == pytest.approx(LENGTH / 64 * UNIT_UM, rel=1e-6)


def test_world_to_tangent_inverts_the_shader_transform():
    pos, nrm, uv, faces = _cylinder()
    fr = T.rasterize_frames(pos, uv, nrm, faces, (64, 64), unit_um=UNIT_UM)
    tn = _tangent_normals(_height_px(64), fr)
    world = T.tangent_to_world(tn, fr)
    back = T.world_to_tangent(world, fr)
    err = np.degrees(np.arccos(np.clip((back * tn).sum(2), -1, 1)))[fr.mask]
    assert err.max() < 0.05
    assert back.dtype == np.float32


# ------------------------------------------------------------------------------ mesh files


@pytest.mark.parametrize("ext", ["glb", "obj"])
def test_load_mesh_keeps_vertices_and_texcoords(tmp_path, ext):
    pos, nrm, uv, faces = _cylinder(9)
    path = _write_mesh(tmp_path / f"c.{ext}", pos, nrm, uv, faces)
    m = SM.load_mesh(path)
    assert m["positions"].shape == (81, 3) and m["indices"].shape == (128, 3)
    # Same triangles in 3-D and in texture space (vertex order may differ in OBJ).
    np.testing.assert_allclose(m["positions"][m["indices"]], pos[faces], atol=1e-6)
    np.testing.assert_allclose(m["texcoords"][m["indices"]], uv[faces], atol=1e-6)
    np.testing.assert_allclose(m["normals"][m["indices"]], nrm[faces], atol=1e-5)


def test_load_mesh_refuses_bad_files(tmp_path):
    bad = tmp_path / "x.glb"
    bad.write_bytes(b"glTF" + b"\0" * 30)
    with pytest.raises(ImageFileError, match="GLB"):
        SM.load_mesh(bad)
    with pytest.raises(ImageFileError, match="no such file"):
        SM.load_mesh(tmp_path / "missing.obj")
    pos, nrm, uv, faces = _cylinder(9)
    glb = _write_mesh(tmp_path / "c.glb", pos, nrm, uv, faces)
    with pytest.raises(ImageFileError, match="81 vertices, above the limit of 50"):
        SM.load_mesh(glb, max_vertices=50)
    with pytest.raises(ImageFileError, match="bytes, above the limit"):
        SM.load_mesh(glb, max_bytes=100)
    plain = tmp_path / "plain.obj"
    trimesh.Trimesh(pos, faces, process=False).export(str(plain))
    with pytest.raises(ImageFileError, match="no texture coordinates"):
        SM.load_mesh(plain)
    (tmp_path / "m.stl").write_bytes(b"solid x")
    with pytest.raises(ImageFileError, match="unsupported mesh format"):
        SM.load_mesh(tmp_path / "m.stl")


def test_map_header_is_checked_before_decoding(tmp_path):
    p = write_png(tmp_path / "n.png", np.full((40, 30, 3), 0.5, np.float32))
    h = SM.map_header(p)
    assert (h["width"], h["height"], h["channels"], h["bits"], h["integer"]) == (30, 40, 3, 8, True)
    with pytest.raises(ImageFileError, match="above the limit of 1000"):
        SM.map_header(p, max_pixels=1000)
    with pytest.raises(ImageFileError, match="has 3 channels, expected 1"):
        SM.map_header(p, channels=(1,))


# ------------------------------------------------------------------------------ import


def _scan_files(tmp_path: Path, size: int = 128, flip: bool = False, ext: str = "glb"):
    pos, nrm, uv, faces = _cylinder()
    mesh = _write_mesh(tmp_path / f"cyl.{ext}", pos, nrm, uv, faces)
    fr = T.rasterize_frames(pos, uv, nrm, faces, (size, size), unit_um=UNIT_UM)
    h = _height_px(size)
    tn = _tangent_normals(h, fr)
    world = T.tangent_to_world(tn, fr)
    world[~fr.mask] = (0, 0, 1)
    pitch = float(np.sqrt(fr.step_um_x * fr.step_um_y)[fr.mask].mean())
    f = (lambda a: a[::-1].copy()) if flip else (lambda a: a)
    files = {
        "mesh": mesh,
        "world": write_exr(tmp_path / "world.exr", f(world), kind="normal", pixel_size_um=pitch),
        "tangent": write_exr(tmp_path / "tangent.exr", f(tn), kind="normal", pixel_size_um=pitch),
        "disp": write_exr(tmp_path / "disp.exr", f(h.astype(np.float32)), kind="displacement",
                          pixel_size_um=pitch),
    }
    return files, h, fr


@pytest.mark.parametrize(("space", "ext"), [("world", "glb"), ("tangent", "glb"), ("world", "obj")])
def test_import_scan_integrates_the_normals_to_the_height(tmp_path, space, ext):
    files, h, _ = _scan_files(tmp_path, ext=ext)
    r = SM.import_scan(files["mesh"], files[space], normal_space=space, unit_um=UNIT_UM)
    assert r["tangent_normals"].shape == (128, 128, 3) and r["integrated_um"].dtype == np.float32
    assert r["pixel_size_um"] == pytest.approx(np.sqrt(RADIUS * ANGLE * LENGTH) / 128 * UNIT_UM,
                                               rel=2e-3)
    m = r["integration_mask"]
    z = r["integrated_um"][m]
    want = h[m] - h[m].mean()
    assert np.corrcoef(z, want)[0, 1] > 0.999
    assert np.sqrt(np.mean((z - z.mean() - want) ** 2)) < 0.02 * want.std()
    assert r["agreement"] is None and r["quantization"] is None


@pytest.mark.parametrize(("encode", "corr_min"), [(np.floor, 0.99), (np.rint, 0.77)])
def test_an_8bit_normal_map_alone_integrates_without_a_ramp(tmp_path, encode, corr_min):
    # 8 bits hold no zero tilt (127 -> -0.0039, 128 -> +0.0039): integrated as it is, the flat
    # parts' code became a ramp across the island (correlation with the true height 0.42 when
    # the encoder floors, 0.68 when it rounds: this field's tilts are 1 or 2 codes). Each
    # island's net slope is removed: 0.997 and 0.79.
    files, h, _ = _scan_files(tmp_path)
    tn = read_image(files["tangent"]).pixels
    png = write_png(tmp_path / "t8.png", encode((tn + 1.0) / 2.0 * 255.0) / 255.0)
    r = SM.import_scan(files["mesh"], png, normal_space="tangent", unit_um=UNIT_UM)
    m = r["integration_mask"]
    z, want = r["integrated_um"][m], h[m] - h[m].mean()
    corr = np.corrcoef(z, want)[0, 1]
    assert corr > corr_min, corr
    ns = r["net_slope_removed"]
    assert ns["islands"] == 1
    bias = -1.0 / 255.0 if encode is np.floor else 0.0  # the codes' mean offset from the truth
    assert abs(ns["x_tilt"] - bias) < 0.002 and abs(ns["y_tilt"] - bias) < 0.002, ns
    f = SM.import_scan(files["mesh"], files["tangent"], normal_space="tangent", unit_um=UNIT_UM)
    assert abs(f["net_slope_removed"]["x_tilt"]) < 1e-3  # the float map: nothing to remove


def test_import_scan_reports_agreement_with_a_given_displacement(tmp_path):
    files, h, _ = _scan_files(tmp_path, flip=True)
    r = SM.import_scan(files["mesh"], files["world"], normal_space="world", unit_um=UNIT_UM,
                       displacement_path=files["disp"], uv_origin="top")
    a = r["agreement"]
    assert a["corr"] > 0.995
    assert a["scale_um_per_unit"] == pytest.approx(1.0, abs=0.02)
    assert r["height_scale_um"] == 1.0  # a float file is micrometres already
    assert r["quantization"]["quantized"] is False
    np.testing.assert_allclose(r["mesostructure_um"], h[::-1], atol=1e-4)


def test_import_scan_fits_the_scale_of_an_8bit_displacement(tmp_path):
    files, h, _ = _scan_files(tmp_path)
    grey = np.clip(np.rint(h / 2.0) + 128, 0, 255)  # 2 um a grey level
    disp = write_png(tmp_path / "d.png", grey / 255.0)
    r = SM.import_scan(files["mesh"], files["tangent"], normal_space="tangent", unit_um=UNIT_UM,
                       displacement_path=disp)
    assert r["height_scale_um"] == pytest.approx(2.0, rel=0.03)
    q = r["quantization"]
    assert q["quantized"] and q["step"] == 1.0 and q["step_um"] == pytest.approx(2.0, rel=0.03)
    # The reconstruction is closer to the true surface than the 8-bit steps.
    m = r["integration_mask"]
    err_q = (r["displacement_um"] - (h - 0))[m]
    err_f = (r["mesostructure_um"] - h)[m]
    assert np.std(err_f) < 0.6 * np.std(err_q)
    # its fine band comes from the normal map: nothing shorter than that map's Nyquist wavelength
    rec = r["reconstruction"]
    assert rec["resolution_um"] == pytest.approx(2.0 * max(r["pixel_size_um"], r["displacement_pixel_size_um"]))


def test_import_scan_refuses_a_map_too_large_from_its_header(tmp_path):
    files, _, _ = _scan_files(tmp_path, size=64)
    with pytest.raises(ImageFileError, match="above the limit"):
        SM.import_scan(files["mesh"], files["tangent"], normal_space="tangent",
                       max_pixels=64 * 63)
    with pytest.raises(ValueError, match="normal_space"):
        SM.import_scan(files["mesh"], files["tangent"], normal_space="object")


def test_cli_scan_import_writes_maps_and_report(tmp_path, capsys):
    from microgeo.cli import main
    from services.imageio import read_map

    files, h, _ = _scan_files(tmp_path, size=64)
    out = tmp_path / "out"
    rc = main(["scan", "import", str(files["mesh"]), "--normals", str(files["world"]),
               "--normal-space", "world", "--displacement", str(files["disp"]),
               "--unit-um", str(UNIT_UM), "--out", str(out), "--json", "--front=+x/+y"])
    assert rc == 0
    rep = json.loads(capsys.readouterr().out)
    assert rep["agreement"]["corr"] > 0.99
    # the face's front stated, for render-face (rows right, up, towards the camera)
    assert rep["front_from"] == "given" and rep["front"] == [[0, 0, -1], [0, 1, 0], [1, 0, 0]]
    assert json.loads((out / "report.json").read_text())["agreement"] == rep["agreement"]
    n = read_map(out / "normals.exr", "normal")
    assert n.pixels.shape == (64, 64, 3) and n.pixel_size_um == pytest.approx(rep["pixel_size_um"])
    d = read_map(out / "displacement.exr", "displacement")
    np.testing.assert_allclose(d.pixels, h, atol=1e-3)
    rc = main(["scan", "import", str(files["mesh"]), "--normals", str(tmp_path / "none.png"),
               "--normal-space", "world", "--out", str(out)])
    assert rc == 2
    rc = main(["scan", "import", str(files["mesh"]), "--normals", str(files["world"]),
               "--normal-space", "world", "--out", str(out), "--front", "+x/+x"])
    assert rc == 2 and "--front: view must be" in capsys.readouterr().err


def test_triangles_off_the_map_do_not_count_in_the_pitch():
    """A head whose back lies in a second UDIM tile (u in [1, 2]): the pitch is the face's,
    the triangles off the map are counted, and a mesh with none on the map is refused."""
    from services.scan_mesh import mesh_pitch_um, triangles_on_map

    def quad(x0, u0, size):
        pos = np.array([[x0, 0, 0], [x0 + size, 0, 0], [x0 + size, size, 0], [x0, size, 0]], float)
        uv = np.array([[u0, 0], [u0 + 1, 0], [u0 + 1, 1], [u0, 1]], float)
        return pos, uv

    p1, t1 = quad(0.0, 0.0, 1.0)
    p2, t2 = quad(5.0, 1.0, 3.0)  # another tile, 9 times the area
    idx = np.array([[0, 1, 2], [0, 2, 3]])
    face_only = {"positions": p1, "texcoords": t1, "indices": idx}
    both = {"positions": np.concatenate([p1, p2]), "texcoords": np.concatenate([t1, t2]),
            "indices": np.concatenate([idx, idx + 4])}
    assert triangles_on_map(both).tolist() == [True, True, False, False]
    want = mesh_pitch_um(face_only, (100, 100), unit_um=1e4)
    assert want == pytest.approx(100.0)  # 1 unit = 1e4 um over 100 px
    assert mesh_pitch_um(both, (100, 100), unit_um=1e4) == pytest.approx(want)
    with pytest.raises(ValueError, match="UDIM"):
        mesh_pitch_um({"positions": p2, "texcoords": t2, "indices": idx}, (100, 100), unit_um=1e4)


def test_load_mesh_keeps_the_meshes_of_one_texture_space(tmp_path):
    """A GLB of a face, its back laid out beside it in the same texture, an eye whose texture
    coordinates cover the face's texels (a surface with maps of its own) and a mesh without
    texture coordinates: the face and its back are joined, the other two skipped and named."""
    import trimesh

    from services.scan_mesh import load_mesh

    def part(x0, size, uv0, uv1, with_uv=True):
        v = np.array([[x0, 0, 0], [x0 + size, 0, 0], [x0 + size, size, 0], [x0, size, 0]], float)
        uv = np.array([[uv0[0], uv0[1]], [uv1[0], uv0[1]], [uv1[0], uv1[1]], [uv0[0], uv1[1]]])
        m = trimesh.Trimesh(v, [[0, 1, 2], [0, 2, 3]], process=False)
        if with_uv:
            m.visual = trimesh.visual.TextureVisuals(uv=uv)
        return m

    scene = trimesh.Scene()
    scene.add_geometry(part(0.0, 2.0, (0.0, 0.0), (0.5, 1.0)), geom_name="face")
    scene.add_geometry(part(5.0, 1.0, (0.5, 0.0), (1.0, 1.0)), geom_name="back")
    scene.add_geometry(part(9.0, 0.3, (0.1, 0.2), (0.4, 0.6)), geom_name="eye")
    scene.add_geometry(part(12.0, 0.3, (0, 0), (1, 1), with_uv=False), geom_name="teeth")
    path = tmp_path / "head.glb"
    path.write_bytes(scene.export(file_type="glb"))
    mesh = load_mesh(path)
    assert mesh["indices"].shape == (4, 3) and len(mesh["positions"]) == 8
    assert mesh["positions"][:4, 0].max() == pytest.approx(2.0)  # the largest surface first
    skipped = {s["name"]: s for s in mesh["skipped"]}
    assert set(skipped) == {"eye", "teeth"}
    assert "cover 100% of its texels where 'face'" in skipped["eye"]["why"]
    assert skipped["teeth"]["why"] == "no texture coordinates"
    # The meshes the maps belong to, named (a bust whose body outweighs the head): only those;
    # a name the file lacks is refused with the names it holds.
    back = load_mesh(path, meshes=["back"])
    assert back["indices"].shape == (2, 3) and back["positions"][:, 0].min() == pytest.approx(5)
    assert {s["name"]: s["why"] for s in back["skipped"]} == {
        "face": "not among the meshes named", "eye": "not among the meshes named",
        "teeth": "not among the meshes named"}
    both = load_mesh(path, meshes=["back", "eye"])  # named, still one texture space
    assert both["indices"].shape == (4, 3) and both["positions"][:, 0].min() == pytest.approx(5)
    with pytest.raises(SM.MeshNameError, match=r"has no mesh named 'ears', 'nose' \(its meshes: "
                       r"'back', 'eye', 'face', 'teeth'\)"):
        load_mesh(path, meshes=["back", "nose", "ears"])
    # the mesh named has no texture coordinates: the refusal names it, not one left out
    # (a scene read face first, then the bare mesh)
    two = trimesh.Scene()
    two.add_geometry(part(12.0, 0.3, (0, 0), (1, 1), with_uv=False), geom_name="bare")
    two.add_geometry(part(0.0, 2.0, (0.0, 0.0), (0.5, 1.0)), geom_name="face")
    (tmp_path / "two.glb").write_bytes(two.export(file_type="glb"))
    with pytest.raises(ImageFileError, match="mesh 'bare' has no texture coordinates"):
        load_mesh(tmp_path / "two.glb", meshes=["bare"])


def test_import_scan_finds_a_directx_normal_map(tmp_path):
    """A tangent-space map with its green channel flipped (DirectX's convention, Unreal's and
    Substance's default) is told from its curl and read as such; stated wrongly, it is read as
    stated and the report warns."""
    files, h, _ = _scan_files(tmp_path)
    tn = read_image(files["tangent"]).pixels
    dx = write_exr(tmp_path / "tangent_dx.exr", tn * np.array([1, -1, 1], np.float32),
                   kind="normal", pixel_size_um=1.0)

    def corr(r):
        m = r["integration_mask"]
        return np.corrcoef(r["integrated_um"][m], h[m])[0, 1]

    gl = SM.import_scan(files["mesh"], files["tangent"], normal_space="tangent", unit_um=UNIT_UM)
    assert gl["normal_green"]["convention"] == "opengl" and gl["normal_green"]["curl_ratio"] < 0.1
    auto = SM.import_scan(files["mesh"], dx, normal_space="tangent", unit_um=UNIT_UM)
    g = auto["normal_green"]
    assert g["convention"] == "directx" and g["from"] == "curl" and g["curl_ratio"] > 10, g
    assert corr(auto) > 0.999 and np.allclose(auto["tangent_normals"], gl["tangent_normals"], atol=1e-6)
    wrong = SM.import_scan(files["mesh"], dx, normal_space="tangent", unit_um=UNIT_UM,
                           normal_green="opengl")
    assert "other convention" in wrong["normal_green"]["warning"] and corr(wrong) < 0.99
    stated = SM.import_scan(files["mesh"], dx, normal_space="tangent", unit_um=UNIT_UM,
                            normal_green="directx")
    assert stated["normal_green"]["from"] == "stated" and "warning" not in stated["normal_green"]
    with pytest.raises(ValueError, match="normal_green"):
        SM.import_scan(files["mesh"], dx, normal_space="tangent", unit_um=UNIT_UM, normal_green="y")
    w = SM.import_scan(files["mesh"], files["world"], normal_space="world", unit_um=UNIT_UM)
    assert w["normal_green"] is None  # a world-space map has no green convention
