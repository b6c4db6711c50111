"""An exemplar re-rendered under its session's conditions (issue 17 item 5; Graham et al. 2013,
Figs. 4, 5): the residual against the frames is the camera noise, and a spoiled exemplar's is
clearly larger."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from services import simulate, skin
from services.measure import process_session
from services.measure_check import _read_maps, check_exemplar, frame_noise_variance


@pytest.fixture(scope="module")
def measured(tmp_path_factory):
    root = tmp_path_factory.mktemp("check")
    h = skin.generate_skin((64, 64), region="forehead", seed=1)
    sess = simulate.simulate_session(h, rig="led-sphere", out_dir=root / "session", noise="realistic",
                                     seed=1).parent
    process_session(sess, root / "exemplar", brdf_iterations=1, progress=None)
    return root / "exemplar", sess, root


def _by_file(report):
    return {e["file"]: e for e in report["frames"]}


def _by_cond(report):
    return {e["condition"]: e for e in report["differences"]}


def test_check_exemplar_residual_is_the_camera_noise(measured):
    ex, sess, root = measured
    rep = check_exemplar(ex, sess, out_dir=root / "out")
    frames, diffs = _by_file(rep), _by_cond(rep)
    assert rep["camera_noise"]["source"] == "ground_truth/truth.json"
    assert len(frames) == 16 and not rep["skipped"]
    # The albedos are divided from the full-on pair: the cross full-on frame is reproduced exactly.
    assert frames["full_on_cross.exr"]["relative_rms"] < 1e-5
    for name, e in frames.items():
        if name.startswith(("full_on", "point")):
            continue
        # An exact exemplar leaves the frame's own noise plus what the albedos carry from the
        # full-on pair, less what the normals' fit absorbed of it, plus what their error adds
        # (ratio 1; the linearized solve, _fitted_normal_variance).
        assert 0.9 < e["ratio_to_expected"] < 1.15, (name, e)
        if name.endswith("_par.exr"):
            assert abs(e["normal_fit_variance_share"]) < 0.2, (name, e)
        # in the camera's own noise: sqrt(2) from the full-on frame the albedos were divided from
        assert e["ratio_to_noise"] < 1.6, (name, e)
        assert e["relative_rms"] < 0.012, (name, e)
    # The grey specular albedo carries the grey full-on difference's noise only (not each
    # channel's): the differences are predicted to 10 % (0.79 to 0.83 when that was per channel).
    for cond in ("gradient_x", "gradient_y", "gradient_z", "gradient_x_inv", "gradient_y_inv",
                 "gradient_z_inv"):
        assert 0.9 < diffs[cond]["ratio_to_expected"] < 1.1, (cond, diffs[cond])
    # The flash's cross frame is predicted within noise. Its polarization difference carries the
    # normals' own noise under the narrow lobe (the normals were not estimated from the flash):
    # within the expected RMS with that share, 1.5 to 6 times it without (docs/exemplar-check.md).
    assert frames["point_cross.exr"]["ratio_to_expected"] < 1.1
    assert 0.7 < diffs["point"]["ratio_to_expected"] < 1.1
    assert 1.5 < diffs["point"]["ratio_to_expected_without_normals"] < 6.0
    assert 0.7 < frames["point_par.exr"]["ratio_to_expected"] < 1.1
    nn = rep["normal_noise"]
    assert nn["integrable_projection"] and 0.5 < nn["raw_deg"] < 3.0
    assert nn["written_deg"] == pytest.approx(nn["raw_deg"] / math.sqrt(2))
    # the gradients, which the normals were estimated from, carry no share of it
    assert all("normal_carried_rms" not in e for e in rep["frames"] if e["condition"] != "point")
    saved = json.loads((root / "out" / "check.json").read_text())
    assert saved["schema"] == "microgeo.exemplar-check/1"
    assert (root / "out" / "grad_x_par.png").stat().st_size > 1000


def test_the_specular_albedo_goes_with_the_written_normals(measured):
    """``specular_albedo.exr`` is normalized at ``normals.exr``'s normal (the integrable
    projection): rendered with the exemplar's own single scattering, the grey full-on
    polarization difference the measurement divided is reproduced exactly (the colour frames
    keep their per-channel noise); normalized at the separation's own per-pixel normal it was
    not (docs/measurement.md section 3.5)."""
    from services.measure_check import _read_maps, exemplar_gain, render_frames
    from services.session import load_session

    _, session_dir, root = measured
    ex = root / "exemplar_model_ss"  # the layered model's rho_ss written beside it (section 3.5)
    process_session(session_dir, ex, brdf_iterations=1, sc_constant="model", progress=None)
    sess = load_session(session_dir)
    b = json.loads((ex / "brdf.json").read_text())
    w = np.asarray(json.loads((ex / "report.json").read_text())["channel_weights"])
    gain = exemplar_gain(ex)
    r = render_frames(_read_maps(ex), sess, lobes=b["lobes"], eta=b["eta"], weights=w, gain=gain)
    par, cross = sess.frame("full_on", "parallel"), sess.frame("full_on", "cross")
    grey_render = ((r[par.file] - r[cross.file]) / gain) @ w
    grey_photo = ((sess.pixels(par)[..., :3] - sess.pixels(cross)[..., :3]) / gain) @ w
    rel = np.sqrt(np.mean((grey_render - grey_photo) ** 2) / np.mean(grey_photo**2))
    assert rel < 1e-5  # measured 5e-7


def test_a_large_session_is_checked_on_its_central_window(measured):
    """Above ``max_pixels`` the check compares a central window (a full-size session would
    need some 18 GB in float64): the same per-pixel residuals on fewer pixels."""
    from services.measure_check import check_window

    assert check_window(2290, 3430) == (slice(727, 1563), slice(1088, 2341))  # 836 x 1253 ~ 2^20
    assert check_window(64, 64) == (slice(0, 64), slice(0, 64))
    ex, sess, _ = measured
    whole = _by_file(check_exemplar(ex, sess))
    rep = check_exemplar(ex, sess, max_pixels=32 * 32)
    assert rep["window"] == {"x0": 16, "y0": 16, "width": 32, "height": 32}
    frames = _by_file(rep)
    assert len(frames) == 16
    for name, e in frames.items():
        if name.startswith(("full_on", "point")):
            continue
        # the noise per pixel is the same; the window's ratio follows the whole frame's
        assert e["ratio_to_expected"] == pytest.approx(whole[name]["ratio_to_expected"], rel=0.2), name
        assert e["rms"] != whole[name]["rms"]


def test_check_exemplar_spoiled_normals_give_a_larger_residual(measured):
    ex, sess, _ = measured
    good = check_exemplar(ex, sess)
    maps = _read_maps(ex)
    a = math.radians(3.0)  # every normal rotated by 3 degrees about the y axis
    rot = np.array([[math.cos(a), 0.0, math.sin(a)], [0.0, 1.0, 0.0], [-math.sin(a), 0.0, math.cos(a)]])
    maps["normals"] = maps["normals"] @ rot.T
    bad = check_exemplar(ex, sess, maps=maps)
    g, b = _by_cond(good), _by_cond(bad)
    # Under the x gradient and its complement a 3 degree tilt moves S by about 5 % of the
    # full-on S on average: tens of standard errors of the mean (the exact exemplar: about one).
    for cond in ("gradient_x", "gradient_x_inv"):
        assert abs(g[cond]["mean_over_standard_error"]) < 4.0, (cond, g[cond])
        assert abs(b[cond]["mean_over_standard_error"]) > 30.0, (cond, b[cond])
        assert b[cond]["rms"] > 1.2 * g[cond]["rms"]
    # the y gradient does not see a rotation about y
    assert abs(b["gradient_y"]["mean_over_standard_error"]) < 4.0
    # the flash's narrow lobe sees it in every pixel
    assert b["point"]["rms"] > 3.0 * g["point"]["rms"], (g["point"], b["point"])


def test_frame_noise_variance_matches_the_simulator_camera():
    rng = np.random.default_rng(0)
    cam = simulate.CameraModel()
    radiance = np.full((200, 200, 3), 0.05, np.float32)
    exposure = 8.0  # 0.4 of full scale
    frames = [simulate.apply_camera(radiance, exposure_s=exposure, camera=cam, rng=rng) / exposure
              for _ in range(2)]
    measured = float(np.var(frames[0] - frames[1]) / 2.0)
    model = float(frame_noise_variance(radiance, exposure_s=exposure, full_well_e=cam.full_well_e,
                                       read_noise_e=cam.read_noise_e, bits=cam.bits).mean())
    assert abs(measured / model - 1.0) < 0.03


def test_exemplar_check_cli_writes_the_report_and_refuses_a_missing_session(measured, tmp_path, capsys):
    from microgeo.cli import main

    ex, sess, _ = measured
    assert main(["exemplar", "check", str(ex), str(sess), "--out", str(tmp_path / "o"), "--json"]) == 0
    rep = json.loads(capsys.readouterr().out)
    assert rep["schema"] == "microgeo.exemplar-check/1" and len(rep["differences"]) == 8
    assert (tmp_path / "o" / "check.json").is_file() and (tmp_path / "o" / "point_par.png").is_file()
    assert main(["exemplar", "check", str(ex), str(tmp_path / "none"), "--out", str(tmp_path / "p")]) == 2
    assert "no session.json" in capsys.readouterr().err


def test_summarize_check_judges_each_condition_against_the_camera_noise(measured):
    from services.check_report import WITHIN_NOISE, summarize_check

    ex, sess, _ = measured
    summary = summarize_check(check_exemplar(ex, sess))
    conds = {c["condition"]: c for c in summary["conditions"]}
    assert list(conds) == ["full_on", "gradient_x", "gradient_y", "gradient_z", "gradient_x_inv",
                           "gradient_y_inv", "gradient_z_inv", "point"]
    for name in ("gradient_x", "gradient_y", "gradient_z", "gradient_x_inv", "gradient_y_inv", "point"):
        assert conds[name]["within_noise"] is True, conds[name]
    # the flash is judged with the normals' share of its expected residual
    assert conds["point"]["polarization_difference"]["ratio"] < WITHIN_NOISE
    assert summary["verdict"] == "within_noise" and not summary["outside"]
    # the full-on frames carry no albedo noise: judged against the frame's own noise
    full = {f["polarization"]: f for f in conds["full_on"]["frames"]}
    assert full["cross"]["ratio"] == full["cross"]["ratio_to_noise"] < 1e-3
    # a spoiled exemplar (every normal tilted by 8 degrees) leaves the x gradients' noise
    maps = _read_maps(ex)
    a = math.radians(8.0)
    rot = np.array([[math.cos(a), 0.0, math.sin(a)], [0.0, 1.0, 0.0], [-math.sin(a), 0.0, math.cos(a)]])
    maps["normals"] = maps["normals"] @ rot.T
    bad = summarize_check(check_exemplar(ex, sess, maps=maps))
    assert {"gradient_x", "gradient_x_inv"} <= set(bad["outside"]), bad["outside"]


def test_check_previews_are_photograph_render_difference_per_frame(measured, tmp_path):
    import cv2

    ex, sess, _ = measured
    rep = check_exemplar(ex, sess, out_dir=tmp_path, previews="separate")
    grad = _by_file(rep)["grad_x_par.exr"]
    assert grad["previews"] == {"photograph": "grad_x_par/photograph.png", "render": "grad_x_par/render.png",
                                "difference": "grad_x_par/difference.png"}
    photo, render, diff = (cv2.imread(str(tmp_path / grad["previews"][k])).astype(float) for k in
                           ("photograph", "render", "difference"))
    assert photo.shape == render.shape == diff.shape == (64, 64, 3)
    # one exposure for both: a render within the noise looks like its photograph
    assert abs(photo.mean() - render.mean()) < 2.0 and photo.mean() > 60
    # the difference is mid grey on average (no residual), spread by the noise (+-4 sigma = 0..255)
    assert abs(diff.mean() - 127.5) < 4.0 and 15.0 < diff.std() < 60.0
    s = _by_cond(rep)["point"]
    assert s["previews"]["difference"] == "point_polarization_difference/difference.png"
    assert (tmp_path / s["previews"]["difference"]).is_file()
    with pytest.raises(ValueError, match="previews"):
        check_exemplar(ex, sess, previews="sheet")


def _committed_session(client, tokens, folder):
    """A simulated session pushed through the API as a rig would: its manifest declares the
    camera's noise (the simulator's camera, as a real rig would declare its sensor's)."""
    from tests.api_fixtures import bearer, create_session, upload_frame

    manifest = json.loads((folder / "session.json").read_text())
    cam = json.loads((folder / "ground_truth" / "truth.json").read_text())["camera"]
    manifest["camera"].update({k: cam[k] for k in ("full_well_e", "read_noise_e", "bits", "averaged_shots")})
    sess = create_session(client, tokens["capture"], manifest)
    for f in manifest["frames"]:
        upload_frame(client, tokens["capture"], sess["id"], f["file"], (folder / f["file"]).read_bytes(),
                     chunk=4 << 20)
    r = client.post(f"/v1/sessions/{sess['id']}/commit", headers=bearer(tokens["capture"]))
    assert r.status_code == 202, r.text
    return sess["id"], r.json()["id"]


def test_measure_job_queues_the_check_and_the_api_shows_it(client, tokens, workspace, measured, tmp_path):
    """Through the queue's job bodies on one machine's store: the measure job's follow-up checks
    the exemplar it made; the API answers the per-condition summary and the images."""
    from services.db.models import Job
    from services.db.session import session_scope
    from tests.api_fixtures import bearer
    from workers.jobs_check import exemplar_check
    from workers.jobs_measure import measure
    from workers.runtime import run_job

    _, folder, _ = measured
    _, job_id = _committed_session(client, tokens, folder)
    assert run_job(job_id, measure, settings=workspace) == "succeeded"
    with session_scope(workspace.database_url) as db:
        job = db.get(Job, job_id)
        ex_id = job.result["exemplar_id"]
        kids = [db.get(Job, k) for k in job.result["follow_ups"]]
        (check_id,) = [k.id for k in kids if k.kind == "exemplar_check"]
        assert db.get(Job, check_id).queue == "measure"
    staff = bearer(tokens["staff"])
    r = client.get(f"/v1/exemplars/{ex_id}/check", headers=staff)
    assert r.status_code == 200 and r.json()["state"] == "pending", r.text
    assert run_job(check_id, exemplar_check, settings=workspace) == "succeeded"
    got = client.get(f"/v1/exemplars/{ex_id}/check", headers=staff).json()
    assert got["state"] == "checked" and got["job_id"] == check_id, got
    assert got["camera_noise"]["source"] == "session.json camera"
    conds = {c["condition"]: c for c in got["conditions"]}
    assert len(conds) == 8 and conds["gradient_y"]["within_noise"] is True
    # every condition within the noise, the flash with its normals' share (docs/exemplar-check.md)
    assert got["verdict"] == "within_noise" and got["outside"] == [], got["outside"]
    assert conds["point"]["within_noise"] is True
    grad = conds["gradient_x"]["frames"][0]
    assert 0.85 < grad["ratio_to_expected"] < 1.25 and set(grad["previews"]) == {"photograph", "render",
                                                                                  "difference"}
    png = client.get(f"/v1/artifacts/{grad['previews']['difference']}/content", headers=staff)
    assert png.status_code == 200 and png.content[:8] == b"\x89PNG\r\n\x1a\n"
    whole = client.get(f"/v1/artifacts/{got['report_artifact_id']}/content", headers=staff).json()
    assert whole["schema"] == "microgeo.exemplar-check/1" and whole["exemplar"] == ex_id
    # the check's images are not the exemplar's map previews
    ex = client.get(f"/v1/exemplars/{ex_id}", headers=staff).json()
    assert not [n for n in ex["previews"] if n.startswith("check/")]
    # nor part of its folder when a render or a synthesis fetches it
    from workers.inputs import exemplar_folder
    from workers.runtime import JobContext

    ctx = JobContext(job_id="t", kind="render", params={}, settings=workspace, attempt=1, workdir=tmp_path)
    fetched = exemplar_folder(ctx, ex_id, tmp_path / "ex")
    assert (fetched / "normals.exr").is_file() and not (fetched / "check").exists()
    # a second check replaces the first's artifacts
    r = client.post(f"/v1/exemplars/{ex_id}/check", headers=staff)
    assert r.status_code == 202 and r.json()["kind"] == "exemplar_check", r.text
    assert client.post(f"/v1/exemplars/{ex_id}/check", headers=staff).status_code == 409
    assert run_job(r.json()["id"], exemplar_check, settings=workspace) == "succeeded"
    again = client.get(f"/v1/exemplars/{ex_id}/check", headers=staff).json()
    assert again["job_id"] == r.json()["id"]
    assert client.get(f"/v1/artifacts/{grad['previews']['difference']}", headers=staff).status_code == 404
    new = {c["condition"]: c for c in again["conditions"]}["gradient_x"]["frames"][0]
    assert new["ratio_to_expected"] == grad["ratio_to_expected"]  # the same frames and maps
    png = client.get(f"/v1/artifacts/{new['previews']['difference']}/content", headers=staff)
    assert png.status_code == 200 and png.content[:8] == b"\x89PNG\r\n\x1a\n"


def test_an_imported_exemplar_has_no_photographs_to_check(client, tokens, workspace, measured):
    from tests.api_fixtures import bearer

    ex, _, _ = measured
    staff = bearer(tokens["staff"])
    files = [("files", (p.name, p.read_bytes())) for p in sorted(ex.glob("*.exr"))]
    r = client.post("/v1/exemplars", headers=staff, files=files, data={"region": "forehead"})
    assert r.status_code == 201, r.text
    ex_id = r.json()["id"]
    got = client.get(f"/v1/exemplars/{ex_id}/check", headers=staff).json()
    assert got["state"] == "no_photographs" and got["verdict"] == "no_photographs"
    assert "imported without a capture session" in got["reason"] and got["conditions"] == []
    r = client.post(f"/v1/exemplars/{ex_id}/check", headers=staff)
    assert r.status_code == 409 and "no photographs" in r.text
    assert client.get("/v1/exemplars/0123456789abcdef0123456789abcdef/check", headers=staff).status_code == 404


def test_exemplar_check_cli_separate_images_and_verdict(measured, tmp_path, capsys):
    from microgeo.cli import main

    ex, sess, _ = measured
    assert main(["exemplar", "check", str(ex), str(sess), "--out", str(tmp_path), "--images", "separate"]) == 0
    out = capsys.readouterr().out
    assert "gradient_x: within the camera noise" in out and "point: within the camera noise" in out
    assert out.rstrip().splitlines()[-1].startswith("verdict: within noise (bound 1.25x")
    for name in ("photograph", "render", "difference"):
        assert (tmp_path / "grad_y_cross" / f"{name}.png").is_file()
    assert (tmp_path / "gradient_y_polarization_difference" / "difference.png").is_file()
    assert not (tmp_path / "grad_y_cross.png").exists()


def test_an_unpolarized_exemplar_is_not_checkable_and_the_job_says_why(client, tokens, workspace, tmp_path):
    """An OLAT dome without polarizers gives an exemplar without specular layers: its check job
    succeeds with the reason and the API answers ``not_checked`` with it (no failure)."""
    from services.db.models import Job
    from services.db.session import session_scope
    from tests.api_fixtures import bearer
    from workers.jobs_check import exemplar_check
    from workers.jobs_measure import measure
    from workers.runtime import run_job

    h = skin.generate_skin((32, 32), region="forehead", seed=3)
    folder = simulate.simulate_session(h, rig="olat-dome", out_dir=tmp_path / "s", noise="realistic",
                                       seed=3).parent
    _, job_id = _committed_session(client, tokens, folder)
    assert run_job(job_id, measure, settings=workspace) == "succeeded"
    with session_scope(workspace.database_url) as db:
        job = db.get(Job, job_id)
        ex_id = job.result["exemplar_id"]
        (check_id,) = [k for k in job.result["follow_ups"] if db.get(Job, k).kind == "exemplar_check"]
    assert run_job(check_id, exemplar_check, settings=workspace) == "succeeded"
    got = client.get(f"/v1/exemplars/{ex_id}/check", headers=bearer(tokens["staff"])).json()
    assert got["state"] == "not_checked" and got["job_id"] == check_id, got
    assert got["reason"].startswith("not checkable: the exemplar has no ") and "specular_albedo.exr" in got["reason"]
