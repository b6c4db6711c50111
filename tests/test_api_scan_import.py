"""``POST /v1/scans/import`` and the ``scan_import`` job (issue 17, item 1; docs/scan-import.md).

The API in-process, the job's real body through ``workers.runtime.run_job``, small synthetic
meshes (the cylinder patch of tests/test_scan_mesh.py) with a known height field.
"""

from __future__ import annotations

import io

import numpy as np
import pytest
import trimesh

from services import tangent as T
from services.imageio import read_image, write_exr, write_mask_png, write_png
from tests.api_fixtures import assert_problem, bearer
from tests.test_scan_mesh import UNIT_UM, _cylinder, _height_px, _tangent_normals, _write_mesh

SIZE = 64


@pytest.fixture
def scan_inputs(tmp_path):
    """A cylinder patch (GLB and OBJ), its tangent and world normal maps, an 8-bit
    displacement, a mask (forehead | nose), 8-bit albedos, and the true height (um)."""
    pos, nrm, uv, faces = _cylinder()
    fr = T.rasterize_frames(pos, uv, nrm, faces, (SIZE, SIZE), unit_um=UNIT_UM)
    h = _height_px(SIZE)
    tn = _tangent_normals(h, fr)
    world = T.tangent_to_world(tn, fr)
    world[~fr.mask] = (0, 0, 1)
    pitch = float(np.sqrt(fr.step_um_x * fr.step_um_y)[fr.mask].mean())
    labels = np.zeros((SIZE, SIZE), np.uint8)
    labels[:, : SIZE // 2], labels[:, SIZE // 2 :] = 1, 3
    files = {
        "glb": _write_mesh(tmp_path / "cyl.glb", pos, nrm, uv, faces),
        "obj": _write_mesh(tmp_path / "cyl.obj", pos, nrm, uv, faces),
        "tangent": write_exr(tmp_path / "tangent.exr", tn, kind="normal", pixel_size_um=pitch),
        "world": write_exr(tmp_path / "world.exr", world, kind="normal", pixel_size_um=pitch),
        "disp8": write_png(tmp_path / "disp.png", np.clip(np.rint(h / 2.0) + 128, 0, 255) / 255),
        "mask": write_mask_png(tmp_path / "mask.png", labels),
        "spec8": write_png(tmp_path / "spec.png", np.full((SIZE, SIZE, 3), 0.5, np.float32)),
        "spec_half": write_png(tmp_path / "spec_half.png",
                               np.full((SIZE // 2, SIZE // 2), 0.5, np.float32)),
        "diffuse8": write_png(tmp_path / "col.png", np.full((SIZE, SIZE, 3), 0.7, np.float32)),
    }
    return files, h, fr


def _post(client, token, files: dict, **data):
    form = {"name": "cylinder", "unit_um": str(UNIT_UM), **data}
    parts = {k: (p.name, p.read_bytes()) if hasattr(p, "read_bytes") else p
             for k, p in files.items()}
    return client.post("/v1/scans/import", data=form, files=parts, headers=bearer(token))


def _run(workspace, job_id: str) -> str:
    from workers.jobs_scan import scan_import
    from workers.runtime import run_job

    return run_job(job_id, scan_import, settings=workspace)


def _content(client, token, artifact_id: str, path):
    r = client.get(f"/v1/artifacts/{artifact_id}/content", headers=bearer(token))
    assert r.status_code == 200, r.text
    path.write_bytes(r.content)
    return path


def test_import_tangent_space_gives_a_scan(client, workspace, tokens, enqueued, scan_inputs,
                                           tmp_path):
    files, h, fr = scan_inputs
    staff = tokens["staff"]
    upload = {"mesh": files["glb"], "normals": files["tangent"], "mask": files["mask"],
              "displacement": files["disp8"], "specular_albedo": files["spec8"]}
    r = _post(client, staff, upload, normal_space="tangent", subject_id="S9", front="-y/+z",
              meshes="geometry_0")
    assert r.status_code == 202, r.text
    job = r.json()
    assert job["kind"] == "scan_import" and job["state"] == "queued"
    assert r.headers["Location"] == f"/v1/jobs/{job['id']}"
    assert enqueued.calls == [(job["id"], "scan_import")] and enqueued.committed_first == [True]
    # The same request with the same Idempotency-Key answers the same job.
    key = {"Idempotency-Key": "imp-1"}
    first = client.post("/v1/scans/import", headers={**bearer(staff), **key},
                        data={"name": "cylinder", "unit_um": str(UNIT_UM),
                              "normal_space": "tangent"},
                        files={k: (p.name, p.read_bytes()) for k, p in upload.items()})
    again = client.post("/v1/scans/import", headers={**bearer(staff), **key},
                        data={"name": "cylinder", "unit_um": str(UNIT_UM),
                              "normal_space": "tangent"},
                        files={k: (p.name, p.read_bytes()) for k, p in upload.items()})
    assert first.status_code == again.status_code == 202
    assert again.json()["id"] == first.json()["id"]
    assert again.headers["Idempotent-Replayed"] == "true"

    assert _run(workspace, job["id"]) == "succeeded"
    done = client.get(f"/v1/jobs/{job['id']}", headers=bearer(staff)).json()
    assert done["state"] == "succeeded", done
    report = done["result"]["report"]
    assert report["agreement"]["corr"] > 0.98
    imported = client.get(f"/v1/scans/{done['result']['scan_id']}", headers=bearer(staff)).json()
    # the front stated (a z-up mesh facing -y) is what the face renders will look at
    assert imported["meta"]["import"]["front_from"] == "given"
    assert imported["meta"]["import"]["front"] == [[1, 0, 0], [0, 0, 1], [0, -1, 0]]
    # the meshes the maps belong to, named: kept in the report for the face renders
    assert imported["meta"]["import"]["meshes"] == ["geometry_0"]
    assert imported["meta"]["import"]["meshes_skipped"] == []
    green = imported["meta"]["import"]["normal_green"]  # the float map: no curl as read
    assert green["convention"] == "opengl" and green["from"] == "curl" and green["curl_ratio"] < 0.1
    assert report["quantization"]["quantized"] and report["quantization"]["step"] == 1.0
    assert report["height_scale_um"] == pytest.approx(2.0, rel=0.05)
    scan_id = done["result"]["scan_id"]
    scan = client.get(f"/v1/scans/{scan_id}", headers=bearer(staff)).json()
    assert set(scan["maps"]) == {"displacement", "mask", "specular_albedo"}
    assert (scan["width"], scan["height"], scan["subject_id"]) == (SIZE, SIZE, "S9")
    want_pitch = float(np.sqrt(2.0) / SIZE * UNIT_UM)  # sqrt(3-D area / texture area)
    assert scan["pixel_size_um"] == pytest.approx(want_pitch, rel=5e-3)
    assert scan["meta"]["regions"] == ["forehead", "nose"]
    # the texels' aspect per region, from the mesh's Jacobian (what the synthesis takes)
    sel = fr.mask & (fr.step_um_y > 0)
    want = float(np.median(fr.step_um_x[sel] / fr.step_um_y[sel]))
    aspect = scan["meta"]["texel_aspect"]
    assert set(aspect) == {"forehead", "nose"} and aspect["forehead"] == pytest.approx(want, rel=0.02)
    # the 8-bit displacement was reconstructed with the normals: the scan holds nothing shorter
    # than the normal map's Nyquist wavelength (the synthesis' cut-off floor)
    assert scan["meta"]["resolution_um"] == pytest.approx(
        2.0 * report["pixel_size_um"], rel=1e-6) == report["reconstruction"]["resolution_um"]
    assert {"mesh.glb", "normals_source.exr", "normals.exr", "import_report.json"} <= set(
        scan["meta"]["files"])
    # The displacement is what the synthesis reads: one channel, um, with its pitch.
    disp = read_image(_content(client, staff, scan["maps"]["displacement"], tmp_path / "d.exr"),
                      kind="displacement", channels=1, require_pixel_size=True)
    assert disp.pixel_size_um == pytest.approx(scan["pixel_size_um"])
    m = fr.mask
    assert np.corrcoef(disp.pixels[m], h[m])[0, 1] > 0.99
    spec = read_image(_content(client, staff, scan["maps"]["specular_albedo"],
                               tmp_path / "s.exr"))
    np.testing.assert_allclose(spec.pixels, 0.214, atol=2e-3)  # sRGB 0.5 decoded to linear
    # A second run of the finished job (a duplicate delivery) makes no second scan.
    from services.db.models import FaceScan, Job, JobState
    from services.db.session import session_scope

    with session_scope(workspace.database_url) as db:
        db.get(Job, job["id"]).state = JobState.queued
    assert _run(workspace, job["id"]) == "succeeded"
    with session_scope(workspace.database_url) as db:
        assert db.query(FaceScan).count() == 1


def test_import_world_space_obj_without_displacement(client, workspace, tokens, scan_inputs,
                                                     tmp_path):
    files, h, fr = scan_inputs
    staff = tokens["staff"]
    r = _post(client, staff, {"mesh": files["obj"], "normals": files["world"],
                              "mask": files["mask"], "diffuse_albedo": files["diffuse8"],
                              "specular_albedo": files["spec_half"]},
              normal_space="world")
    assert r.status_code == 202, r.text
    job_id = r.json()["id"]
    assert _run(workspace, job_id) == "succeeded"
    result = client.get(f"/v1/jobs/{job_id}", headers=bearer(staff)).json()["result"]
    assert result["report"]["agreement"] is None and result["report"]["quantization"] is None
    scan = client.get(f"/v1/scans/{result['scan_id']}", headers=bearer(staff)).json()
    assert set(scan["maps"]) == {"displacement", "mask", "specular_albedo"}
    assert {"mesh.obj", "diffuse_albedo.exr"} <= set(scan["meta"]["files"])
    # A specular albedo of half the size is resampled to the displacement's.
    spec = read_image(_content(client, staff, scan["maps"]["specular_albedo"],
                               tmp_path / "s.exr"))
    assert spec.pixels.shape == (SIZE, SIZE)
    np.testing.assert_allclose(spec.pixels, 0.214, atol=2e-3)
    assert scan["meta"]["import"]["specular_resampled"] == {"from": [32, 32], "to": [64, 64]}
    disp = read_image(_content(client, staff, scan["maps"]["displacement"], tmp_path / "d.exr"),
                      kind="displacement", channels=1, require_pixel_size=True)
    assert disp.pixel_size_um == pytest.approx(scan["pixel_size_um"])
    m = fr.mask.copy()
    m[:2], m[-2:], m[:, :2], m[:, -2:] = False, False, False, False
    assert np.corrcoef(disp.pixels[m], h[m])[0, 1] > 0.99  # integrated from world normals


def _no_uv_obj() -> bytes:
    pos, _, _, faces = _cylinder(9)
    buf = io.BytesIO()
    buf.write(trimesh.Trimesh(pos, faces, process=False).export(file_type="obj").encode())
    return buf.getvalue()


@pytest.mark.parametrize("case", ["not_a_mesh", "empty_mesh", "no_uvs", "normals_too_large",
                                  "mask_size", "implausible_unit", "bad_front", "no_such_mesh",
                                  "empty_mesh_name"])
def test_import_refusals_store_nothing(client, api_app, workspace, tokens, enqueued,
                                       scan_inputs, snapshot, case):
    files, _, _ = scan_inputs
    upload = {"mesh": files["glb"], "normals": files["tangent"], "mask": files["mask"]}
    data = {"normal_space": "tangent"}
    if case == "not_a_mesh":
        upload["mesh"] = ("head.glb", b"this is not a GLB file at all")
        field, text = "mesh", "mesh (head.glb): not a glTF 2.0 binary"
    elif case == "empty_mesh":
        upload["mesh"] = ("head.glb", b"")
        field, text = "mesh", "mesh (head.glb): too short for a GLB file"
    elif case == "no_uvs":
        upload["mesh"] = ("flat.obj", _no_uv_obj())
        field, text = "mesh", "mesh (flat.obj):"
    elif case == "normals_too_large":
        api_app.state.settings.max_scan_pixels = SIZE * SIZE - 1
        field, text = "normals", f"normals (tangent.exr): is {SIZE} x {SIZE} pixels, above"
    elif case == "mask_size":
        upload["displacement"] = ("half.exr", write_exr(
            files["mask"].parent / "half.exr", np.zeros((SIZE // 2, SIZE // 2), np.float32),
            kind="displacement", pixel_size_um=200.0).read_bytes())
        field, text = "mask", "mask (mask.png): is 64x64, the displacement will be 32x32"
    elif case == "bad_front":
        data["front"] = "+z/-z"
        field, text = "front", "front: view must be <towards the camera>/<image up>"
    elif case == "no_such_mesh":
        data["meshes"] = "head, ears"
        field, text = "meshes", ("meshes: the mesh file has no mesh named 'ears', 'head' (its "
                                 "meshes: 'geometry_0')")
    elif case == "empty_mesh_name":
        data["meshes"] = "head,,ears"
        field, text = "meshes", "meshes: comma-separated mesh names, none empty"
    else:
        data["unit_um"] = "1"
        field, text = "unit_um", "unit_um: the scan's pitch"
    before = snapshot()
    r = _post(client, tokens["staff"], upload, **data)
    body = assert_problem(r, 422, contains=text)
    assert body["errors"][0]["field"] == field
    if case == "no_uvs":
        assert "texture coordinates" in body["detail"]
    assert snapshot() == before and enqueued.calls == []
    assert not any((workspace.home / "tmp").iterdir())


def test_import_needs_staff_and_the_mask(client, api_app, tokens, scan_inputs):
    # Its multipart body is bounded like POST /v1/scans', not by max_json_bytes.
    assert api_app.state.route_policies["import_scan"].limit_setting == "max_scan_bytes"
    files, _, _ = scan_inputs
    upload = {"mesh": files["glb"], "normals": files["tangent"], "mask": files["mask"]}
    assert_problem(_post(client, tokens["capture"], upload, normal_space="tangent"), 403)
    del upload["mask"]
    assert_problem(_post(client, tokens["staff"], upload, normal_space="tangent"), 422)
    upload["mask"] = files["mask"]
    assert_problem(_post(client, tokens["staff"], upload, normal_space="object"), 422)
