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
        # full-on pair (ratio 1); the fitted normals absorb a little, their noise adds a little.
        assert 0.85 < e["ratio_to_expected"] < 1.25, (name, e)
        # in the camera's own noise: sqrt(2) from the full-on frame the albedos were divided from
        assert e["ratio_to_noise"] < 1.6, (name, e)
        assert e["relative_rms"] < 0.012, (name, e)
    for cond in ("gradient_x", "gradient_y", "gradient_z", "gradient_x_inv", "gradient_y_inv"):
        assert 0.7 < diffs[cond]["ratio_to_expected"] < 1.1, (cond, diffs[cond])
    # The flash's cross frame is predicted within noise; its polarization difference is set by
    # the normals' noise under the narrow lobe (docs/exemplar-check.md), not by the camera's.
    assert frames["point_cross.exr"]["ratio_to_expected"] < 1.1
    assert 1.5 < diffs["point"]["ratio_to_expected"] < 4.0
    saved = json.loads((root / "out" / "check.json").read_text())
    assert saved["schema"] == "microgeo.exemplar-check/1"
    assert (root / "out" / "grad_x_par.png").stat().st_size > 1000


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
