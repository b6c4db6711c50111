"""Region masks from facial landmarks (``services.landmarks``; issue 17, item 3).

The render and the mapping back to texture space on small synthetic meshes; the model (the
file ``make setup`` installs) on images without a face; the whole step on the Lee Perry-Smith
scan against its hand-drawn mask (shared data); the scan import without a mask.
"""

from __future__ import annotations

import json
import zipfile

import numpy as np
import pytest

from services import landmarks as L
from services.regions import REGION_LABELS, REGIONS
from tests.api_fixtures import assert_problem, bearer
from tests.test_api_scan_import import _post, _run, scan_inputs  # noqa: F401 (a fixture)
from tests.test_scan_mesh import UNIT_UM

needs_model = pytest.mark.skipif(not L.default_model_path().is_file(),
                                 reason=f"{L.default_model_path()} absent (make setup)")


def _quad(z: float, x0: float, x1: float, u0: float, u1: float):
    """A square facing +z from (x0, -1) to (x1, 1) at depth z, texture s from u0 to u1."""
    pos = np.array([[x0, -1, z], [x1, -1, z], [x1, 1, z], [x0, 1, z]], np.float64)
    uv = np.array([[u0, 0], [u1, 0], [u1, 1], [u0, 1]], np.float64)
    return pos, uv, np.array([[0, 1, 2], [0, 2, 3]], np.int64)


def _mesh(*quads):
    pos, uv, idx, base = [], [], [], 0
    for p, t, f in quads:
        pos.append(p)
        uv.append(t)
        idx.append(f + base)
        base += len(p)
    p = np.concatenate(pos)
    return {"positions": p, "texcoords": np.concatenate(uv), "indices": np.concatenate(idx),
            "normals": np.tile([0.0, 0.0, 1.0], (len(p), 1))}


def test_render_frontal_keeps_the_nearer_surface_and_its_texcoords():
    # Two overlapping squares: the far one (z = 0) textured left half, the near one (z = 1)
    # right half of a texture whose left half is dark and right half bright.
    mesh = _mesh(_quad(0.0, -1, 1, 0.0, 0.5), _quad(1.0, 0, 1, 0.5, 1.0))
    tex = np.zeros((8, 16, 3), np.uint8)
    tex[:, 8:] = 200
    r = L.render_frontal(mesh, tex, size=128)
    assert r.image.shape == (128, 128, 3) and r.image.dtype == np.uint8
    row = 64
    left, right = (r.project(np.array([[x, 0.0, 0.0]]))[0, 0] for x in (-0.5, 0.5))
    # The near square covers the right half: its texcoords, its depth, the bright texels.
    s, d = r.texcoord[row, int(right)], r.depth[row, int(right)]
    assert 0.5 <= s[0] <= 1.0 and d == pytest.approx(1.0)
    assert r.depth[row, int(left)] == pytest.approx(0.0) and r.texcoord[row, int(left), 0] < 0.5
    assert r.image[row, int(right)].min() > 100 and r.image[row, int(left)].max() < 5
    # The background has no texcoord and no triangle.
    assert np.isnan(r.texcoord[0, 0]).all() and r.triangle[0, 0] == -1
    # Texture coordinate s runs linearly across the far square's visible half.
    xs = np.arange(int(left) - 20, int(left) + 20)
    assert np.all(np.diff(r.texcoord[row, xs, 0]) > 0)


def test_render_frontal_refuses_bad_arguments():
    mesh = _mesh(_quad(0.0, -1, 1, 0, 1))
    with pytest.raises(ValueError, match="view"):
        L.render_frontal(mesh, np.zeros((4, 4, 3), np.uint8), view="up")
    with pytest.raises(ValueError, match="albedo"):
        L.render_frontal(mesh, np.zeros((4, 4, 2), np.uint8))


def test_region_agreement_counts_each_region():
    a = np.zeros((4, 4), np.uint8)
    b = np.zeros((4, 4), np.uint8)
    a[:2, :2], b[:2, :] = 1, 1  # forehead: 4 in common of 8
    a[3, 0], b[3, 0] = 3, 4
    agree = L.region_agreement(a, b)
    assert agree["forehead"] == {"iou": 0.5, "recall": 0.5}
    assert agree["nose"]["iou"] == 0.0 and agree["nose"]["recall"] is None
    assert agree["chin"] == {"iou": None, "recall": None}
    assert agree["labelled_agree"] == pytest.approx(4 / 5)
    with pytest.raises(ValueError, match="differ"):
        L.region_agreement(a, b[:2])


def test_polygons_name_landmarks_and_every_region():
    assert set(L.REGION_POLYGONS) == set(REGIONS)
    for rings in (*L.REGION_POLYGONS.values(), *L.EXCLUDED.values()):
        for ring in rings:
            assert len(ring) >= 3 and all(0 <= k < 468 for k in ring)
    assert len(set(L.FACE_OVAL)) == 36


def test_install_model_checks_the_file_it_extracts(tmp_path):
    wheel = tmp_path / "mediapipe-0.10.21-py3-none-any.whl"
    with zipfile.ZipFile(wheel, "w") as z:
        z.writestr("mediapipe/modules/face_landmark/face_landmark.tflite", b"not the model")
    with pytest.raises(RuntimeError, match="sha256"):
        L.install_model(tmp_path / "m.tflite", wheel=wheel)
    assert not (tmp_path / "m.tflite").exists()


@needs_model
def test_install_model_from_a_wheel(tmp_path):
    wheel = tmp_path / "mediapipe-0.10.21-py3-none-any.whl"
    with zipfile.ZipFile(wheel, "w") as z:
        z.writestr("mediapipe/modules/face_landmark/face_landmark.tflite",
                   L.default_model_path().read_bytes())
    out = L.install_model(tmp_path / "share" / "m.tflite", wheel=wheel)
    assert out.read_bytes() == L.default_model_path().read_bytes()


def test_a_missing_model_is_named(tmp_path):
    with pytest.raises(L.NoFaceFound, match="not installed"):
        L.detect_landmarks(np.zeros((64, 64, 3), np.uint8), model_path=tmp_path / "none.tflite")


@needs_model
@pytest.mark.parametrize("value", [0, 128])
def test_detect_landmarks_finds_no_face_in_a_flat_image(value):
    with pytest.raises(L.NoFaceFound, match="no face found"):
        L.detect_landmarks(np.full((256, 256, 3), value, np.uint8))


@needs_model
def test_landmark_region_mask_says_no_face_on_a_plain_square():
    mesh = _mesh(_quad(0.0, -1, 1, 0, 1))
    with pytest.raises(L.NoFaceFound, match="give a region mask"):
        L.landmark_region_mask(mesh, np.full((16, 16, 3), 180, np.uint8), (32, 32),
                               render_px=256)


# ------------------------------------------------------------------------- the scan import

def test_import_without_mask_needs_a_diffuse_albedo(client, tokens, scan_inputs):  # noqa: F811
    files, _, _ = scan_inputs
    r = _post(client, tokens["staff"], {"mesh": files["glb"], "normals": files["tangent"]},
              normal_space="tangent")
    body = assert_problem(r, 422, contains="diffuse_albedo")
    assert body["errors"][0]["field"] == "mask"


@needs_model
def test_import_without_mask_fails_clearly_without_a_face(client, workspace, tokens, enqueued,
                                                          scan_inputs):  # noqa: F811
    files, _, _ = scan_inputs
    staff = tokens["staff"]
    r = _post(client, staff, {"mesh": files["glb"], "normals": files["tangent"],
                              "diffuse_albedo": files["diffuse8"]}, normal_space="tangent")
    assert r.status_code == 202, r.text
    assert _run(workspace, r.json()["id"]) == "failed"
    done = client.get(f"/v1/jobs/{r.json()['id']}", headers=bearer(staff)).json()
    assert "no face found" in done["error"] and "give a region mask" in done["error"]


def test_import_with_a_mask_keeps_it_and_shows_it_over_the_albedo(client, workspace, tokens,
                                                                  enqueued, scan_inputs,  # noqa: F811
                                                                  tmp_path):
    from services.imageio import read_mask_png

    files, _, _ = scan_inputs
    staff = tokens["staff"]
    r = _post(client, staff, {"mesh": files["glb"], "normals": files["tangent"],
                              "mask": files["mask"], "diffuse_albedo": files["diffuse8"]},
              normal_space="tangent")
    assert r.status_code == 202, r.text
    assert _run(workspace, r.json()["id"]) == "succeeded"
    result = client.get(f"/v1/jobs/{r.json()['id']}", headers=bearer(staff)).json()["result"]
    scan = client.get(f"/v1/scans/{result['scan_id']}", headers=bearer(staff)).json()
    info = scan["meta"]["import"]["region_mask"]
    assert info["method"] == "given" and "front" not in scan["meta"]["import"]
    # The face renders' front is looked for in the y-up views: a cylinder has no face (and a
    # server without the model finds none), so the report says the renders keep the mesh's
    # axes and how to turn them; the import does not fail for it.
    assert "state the import's front" in info["front_note"], info
    if L.default_model_path().is_file():
        assert info["front_note"].startswith("no sure face in the y-up views (+z/+y "), info
    assert "region_overlay.png" in scan["meta"]["files"]
    assert "landmarks.png" not in scan["meta"]["files"]
    got = client.get(f"/v1/artifacts/{scan['maps']['mask']}/content", headers=bearer(staff))
    (tmp_path / "m.png").write_bytes(got.content)
    np.testing.assert_array_equal(read_mask_png(tmp_path / "m.png"),
                                  read_mask_png(files["mask"]))
    png = client.get(f"/v1/artifacts/{scan['meta']['files']['region_overlay.png']}/content",
                     headers=bearer(staff))
    assert png.status_code == 200 and png.content[:8] == b"\x89PNG\r\n\x1a\n"


# ------------------------------------------------------------------------- Lee Perry-Smith

@needs_model
@pytest.mark.shared_data
def _rotation(axis: str, deg: float) -> np.ndarray:
    a = np.radians(deg)
    c, s = np.cos(a), np.sin(a)
    i, j = {"x": (1, 2), "y": (2, 0), "z": (0, 1)}[axis]
    r = np.eye(3)
    r[i, i], r[i, j], r[j, i], r[j, j] = c, -s, s, c
    return r


#: the hand mask's floors (measured at 1024^2 with the face's frontal view: 0.67 / 0.41 / 0.58 /
#: 0.43 / 0.50 / 0.15; docs/scan-import.md at 4096^2); the eyelids differ by design (the hand
#: mask keeps only the lid, these reach the brow)
LPS_FLOORS = {"forehead": 0.6, "temples": 0.3, "nose": 0.53, "cheeks": 0.38, "chin": 0.45,
              "upper_eyelids": 0.08}


def test_view_names_cover_every_axis_view():
    assert len(L.VIEWS) == 24 and len(set(L.VIEWS)) == 24
    for v in L.VIEWS:
        b = L.view_basis(v)
        assert np.allclose(b @ b.T, np.eye(3)) and np.linalg.det(b) == pytest.approx(1.0)
        assert L._view_name(b) == v
    # A direction alone keeps the former names: up +y (+z for the y directions).
    assert np.array_equal(L.view_basis("+z"), [[1, 0, 0], [0, 1, 0], [0, 0, 1]])
    assert np.array_equal(L.view_basis("+x"), [[0, 0, -1], [0, 1, 0], [1, 0, 0]])
    assert np.array_equal(L.view_basis("-y"), L.view_basis("-y/+z"))
    for bad in ("+z/-z", "up", "+w/+y", "+z/"):
        with pytest.raises(ValueError, match="view"):
            L.view_basis(bad)


@pytest.mark.parametrize("k", [1, 2, 3])
def test_a_turned_basis_renders_the_turned_image(k):
    # An L of two squares, so that every quarter turn of it differs.
    mesh = _mesh(_quad(0.0, -1, 0, 0, 0.5), _quad(0.0, 0, 1, 0.5, 1))
    mesh["positions"][4:, 1] = mesh["positions"][4:, 1] * 0.5 - 0.5
    albedo = np.zeros((8, 8, 3), np.uint8)
    base = L.render_frontal(mesh, albedo, size=256)
    turned = L.render_frontal(mesh, albedo, size=256, basis=L._turned(base.basis, k))
    a = np.rot90(base.triangle >= 0, k)
    b = turned.triangle >= 0
    # (the fill's edge rule moves an edge by up to a pixel: 2 % of this L's pixels)
    assert np.count_nonzero(a & b) / np.count_nonzero(a | b) > 0.97
    with pytest.raises(ValueError, match="basis"):
        L.render_frontal(mesh, albedo, size=96, basis=np.diag([1.0, 1.0, -1.0]))


def test_lee_perry_smith_regions_agree_with_the_hand_drawn_mask():
    import cv2

    from services import scan as lps
    from services.scan_mesh import load_mesh

    d = lps.lps_data_dir()
    if d is None:
        pytest.skip("../shared/data/lee-perry-smith absent")
    mesh = load_mesh(d / "LeePerrySmith.glb")
    albedo = cv2.imread(str(d / "Map-COL.jpg"))[..., ::-1].copy()
    shape = (1024, 1024)
    labels, report, _, lm = L.landmark_region_mask(mesh, albedo, shape, uv_origin="top")
    assert report["view"] == "+z/+y" and report["face_score"] > 0.99 and report["frontal"]
    assert report["landmarks"] == report["landmarks_on_mesh"] == 468
    assert "regions_missing" not in report
    # The eyes' outer corners are level and either side of the nose's bridge (168).
    p = lm.points
    assert abs(p[33, 1] - p[263, 1]) < 5 and p[33, 0] < p[168, 0] < p[263, 0]
    agree = L.region_agreement(labels, lps.region_mask(shape))
    print(json.dumps(agree))
    for name, floor in LPS_FLOORS.items():
        assert agree[name]["iou"] > floor, (name, agree[name])
    assert agree["labelled_agree"] > 0.8
    # Paired regions come out on both sides of the face's middle (texture x = 0.5 here).
    for name in ("temples", "cheeks", "upper_eyelids"):
        cols = np.nonzero(labels == REGION_LABELS[name])[1] / shape[1]
        assert (cols < 0.5).mean() == pytest.approx(0.5, abs=0.1), name


def test_cli_import_keeps_a_given_mask_and_refuses_a_faceless_one(tmp_path, scan_inputs,  # noqa: F811
                                                                   capsys):
    from microgeo.cli import main
    from services.imageio import read_mask_png

    files, _, _ = scan_inputs
    base = ["scan", "import", str(files["glb"]), "--normals", str(files["tangent"]),
            "--normal-space", "tangent", "--diffuse", str(files["diffuse8"]), "--unit-um",
            str(UNIT_UM)]
    assert main([*base, "--mask", str(files["mask"]), "--out", str(tmp_path / "a")]) == 0
    report = json.loads((tmp_path / "a" / "report.json").read_text())
    assert {k: report["region_mask"][k] for k in ("method", "file")} == {
        "method": "given", "file": "mask.png"}
    # no face in the y-up views (or no model): the renders keep the mesh's axes, and it says so
    assert "front" not in report and "state the import's front" in report["region_mask"][
        "front_note"]
    # A stated front: no search, the renders take it.
    assert main([*base, "--mask", str(files["mask"]), "--front=-y/+z",
                 "--out", str(tmp_path / "f")]) == 0
    report = json.loads((tmp_path / "f" / "report.json").read_text())
    assert report["region_mask"] == {"method": "given", "file": "mask.png"}
    assert report["front_from"] == "given"
    assert report["files"]["region_overlay"] == "region_overlay.png"
    # the texels' aspect of each region the mask has (for synthesize --texel-aspect)
    assert set(report["texel_aspect"]) == {"forehead", "nose"}
    assert "texel aspect (synthesize --texel-aspect): forehead=" in capsys.readouterr().err
    np.testing.assert_array_equal(read_mask_png(tmp_path / "a" / "region_mask.png"),
                                  read_mask_png(files["mask"]))
    if L.default_model_path().is_file():
        # No mask: the landmarks are searched for, and a plain cylinder has no face.
        assert main([*base, "--out", str(tmp_path / "b")]) == 2
        assert "no face found" in capsys.readouterr().err
    # --no-region-mask: no search, no mask.
    assert main([*base, "--no-region-mask", "--out", str(tmp_path / "c")]) == 0
    report = json.loads((tmp_path / "c" / "report.json").read_text())
    assert report["region_mask"] is None and "region_mask" not in report["files"]


@needs_model
@pytest.mark.parametrize("pose", ["z-up, turned 30 degrees", "z-down, turned and rolled",
                                  "upside down", "pitched 40 degrees"])
def test_lee_perry_smith_regions_whatever_the_meshs_axes(pose):
    """The same head with other up and forward axes (a z-up export, a head turned and rolled
    on its mesh, one upside down, one pitched): the face is found upright, the view turned to
    face it, and the mask agrees with the hand-drawn one as the head's own axes' does. Before the search
    over every axis view the z-up head gave a face presence of 0.89 in its +x view and the
    upside-down one 0.98 in +z, both with masks that missed every region."""
    import cv2

    from services import scan as lps
    from services.scan_mesh import load_mesh

    d = lps.lps_data_dir()
    if d is None:
        pytest.skip("../shared/data/lee-perry-smith absent")
    rot = {"z-up, turned 30 degrees": _rotation("x", 90) @ _rotation("y", 30),
           "z-down, turned and rolled": _rotation("x", -90) @ _rotation("y", -25)
           @ _rotation("z", 10),
           "upside down": _rotation("z", 180),
           "pitched 40 degrees": _rotation("x", 40)}[pose]
    mesh = load_mesh(d / "LeePerrySmith.glb")
    mesh = dict(mesh, positions=mesh["positions"] @ rot.T, normals=mesh["normals"] @ rot.T)
    albedo = cv2.imread(str(d / "Map-COL.jpg"))[..., ::-1].copy()
    shape = (1024, 1024)
    labels, report, _, _ = L.landmark_region_mask(mesh, albedo, shape, uv_origin="top")
    assert report["frontal"] and report["face_score"] > 0.99
    # The view, in the head's own axes, within 5 degrees of its front (+z).
    front = np.array(report["front"])
    assert np.allclose(front @ front.T, np.eye(3), atol=1e-9)
    assert (front[2] @ rot)[2] > np.cos(np.radians(5.0)), report
    agree = L.region_agreement(labels, lps.region_mask(shape))
    for name, floor in LPS_FLOORS.items():
        assert agree[name]["iou"] > floor, (pose, name, agree[name])


@needs_model
@pytest.mark.parametrize("pose", ["as shipped", "facing +x, turned 20 degrees", "z-up"])
def test_a_given_masks_scan_gets_its_front_from_the_y_up_views(pose):
    """A scan imported with its own mask still needs the face's front for the face renders:
    the y-up views (glTF's and the DCC tools' default export) are searched, and the front
    turned to face the eyes; a z-up head is not searched further (its report says to state
    the front), where before every given mask's scan rendered in the mesh's axes."""
    import cv2

    from services import scan as lps
    from services.scan_mesh import load_mesh

    d = lps.lps_data_dir()
    if d is None:
        pytest.skip("../shared/data/lee-perry-smith absent")
    rot = {"as shipped": np.eye(3), "facing +x, turned 20 degrees": _rotation("y", 110),
           "z-up": _rotation("x", 90)}[pose]
    mesh = load_mesh(d / "LeePerrySmith.glb")
    mesh = dict(mesh, positions=mesh["positions"] @ rot.T, normals=mesh["normals"] @ rot.T)
    albedo = cv2.imread(str(d / "Map-COL.jpg"))[..., ::-1].copy()
    info = L.given_mask_front(mesh, albedo, uv_origin="top")
    if pose == "z-up":
        assert "front" not in info and info["front_note"].startswith("no sure face"), info
        assert L.scan_front(None, {"method": "given", **info}) == {}
        return
    assert info["front_view"] == {"as shipped": "+z/+y"}.get(pose, "+x/+y")
    assert info["front_frontal"] and info["front_logit"] > L.SURE_LOGIT
    front = np.array(info["front"])
    assert np.allclose(front @ front.T, np.eye(3), atol=1e-9)
    # within 2 degrees of the head's own front (+z) and up (+y)
    assert (front[2] @ rot)[2] > np.cos(np.radians(2.0)) and (front[1] @ rot)[1] > 0.999
    got = L.scan_front(None, {"method": "given", **info})
    assert got == {"front": info["front"], "front_from": "landmarks"}
    assert L.scan_front("-y/+z", {"method": "given", **info})["front_from"] == "given"


def test_a_given_masks_front_without_the_model_is_a_note(tmp_path):
    # A server without the face-landmark model still imports a scan with its own mask.
    mesh = _mesh(_quad(0.0, -1, 1, 0, 1))
    info = L.given_mask_front(mesh, np.full((8, 8, 3), 0.5, np.float32),
                              model_path=tmp_path / "absent.tflite")
    assert set(info) == {"front_note"} and "not installed" in info["front_note"], info
