"""Block-wise measurement (issue 13): the per-pixel stages run over blocks of image rows
(``process_session(block_rows=...)``), and every output is bit for bit the same for any block
size; the block-wise lookups and Newton solves against the whole-image ones."""

from __future__ import annotations

import json

import numpy as np
import pytest

from services import photometry as P
from services import simulate, skin
from services.measure import process_session

MAPS = ("normals.exr", "diffuse_normals.exr", "displacement.exr", "specular_albedo.exr",
        "diffuse_albedo.exr", "single_scatter_albedo.exr")


@pytest.mark.parametrize("rig", ["dome12", "led-sphere"])
def test_process_session_outputs_do_not_depend_on_the_block_size(tmp_path, rig):
    h = skin.generate_skin(48, region="cheek", seed=5)[:, :40]
    s = simulate.simulate_session(h, rig=rig, out_dir=tmp_path / "s", noise="realistic", seed=5).parent
    outs = {}
    for rows in (None, 5, 16):
        out = tmp_path / f"ex-{rows}"
        process_session(s, out, brdf_iterations=1, block_rows=rows)
        outs[rows] = out
    for rows in (5, 16):
        for name in MAPS:
            assert (outs[rows] / name).read_bytes() == (outs[None] / name).read_bytes(), (rows, name)
        a = json.loads((outs[rows] / "brdf.json").read_text())
        b = json.loads((outs[None] / "brdf.json").read_text())
        assert a == b, rows
    report = json.loads((outs[None] / "report.json").read_text())
    assert report["brdf"]["lobes"][0]["m"] > 0.02


def test_block_pixels_of_the_calibration_give_identical_lookups_and_corrections():
    rng = np.random.default_rng(3)
    t = np.radians(rng.uniform(0, 40, 5000))
    a = rng.uniform(0, 2 * np.pi, 5000)
    n = np.stack([np.sin(t) * np.cos(a), np.sin(t) * np.sin(a), np.cos(t)], -1)
    whole = P.calibrate_rig(None, grid=21)
    small = P.calibrate_rig(None, grid=21, block_pixels=97)
    assert whole.block_pixels == P.BLOCK_PIXELS and small.block_pixels == 97
    for model in ("specular", "diffuse"):
        np.testing.assert_array_equal(small.forward(n, model), whole.forward(n, model))
        np.testing.assert_array_equal(small.full_response(n, model), whole.full_response(n, model))
        np.testing.assert_array_equal(small.correct(n, model), whole.correct(n, model))
    # the correction inverts the forward model: the uncorrected estimate of a known normal
    est = P.normalize(whole.estimate("diffuse")[..., :3].reshape(-1, 3))
    truth = np.stack(np.meshgrid(whole.axis, whole.axis, indexing="xy"), -1).reshape(-1, 2)
    ok = np.hypot(truth[:, 0], truth[:, 1]) < 0.5
    back = small.correct(est[ok], "diffuse")
    assert np.abs(back[:, :2] - truth[ok]).max() < 1e-6


def test_separate_specular_on_pixels_equals_the_whole_image_there(tmp_path):
    from services.imageio import read_image

    h = skin.generate_skin(40, region="nose", seed=2)
    s = simulate.simulate_session(h, rig="dome12", out_dir=tmp_path / "s", noise="realistic", seed=2).parent
    frames = json.loads((s / "session.json").read_text())["frames"]

    def diff(cond):
        img = {f["polarization"]: read_image(s / f["file"]).pixels for f in frames if f["condition"] == cond}
        return (img["parallel"] - img["cross"]).mean(axis=-1)

    full, grads = diff("full_on"), [diff(f"gradient_{k}") for k in "xyz"]
    comps = [diff(f"gradient_{k}_inv") for k in "xyz"]
    cal = P.calibrate_rig(simulate_rig_lights(), block_pixels=333)
    whole = P.separate_specular(full, grads, complements=comps, calibration=cal)
    idx = np.sort(np.random.default_rng(1).choice(full.size, 500, replace=False))
    part = P.separate_specular(full, grads, complements=comps, calibration=cal, pixels=idx)
    assert part.normals.shape == (500, 3) and part.specular_albedo.shape == (500,)
    np.testing.assert_array_equal(part.normals, whole.normals.reshape(-1, 3)[idx])
    np.testing.assert_array_equal(part.specular_albedo, whole.specular_albedo.reshape(-1)[idx])
    np.testing.assert_array_equal(part.single_scatter_albedo, whole.single_scatter_albedo.reshape(-1)[idx])
    assert float(whole.single_scatter_albedo.mean()) > 0


def simulate_rig_lights():
    from services.rigs import load_rig

    return load_rig("dome12").lights


def test_large_session_path_fits_on_a_subset_close_to_the_whole_image(tmp_path, monkeypatch):
    """The rounds of a large session (here made large by lowering the thresholds) solve and
    fit a fixed random subset; the lobes and normals stay close to the whole-image run."""
    from services.imageio import read_image
    from services.measure import rounds

    h = skin.generate_skin(64, region="forehead", seed=9)
    s = simulate.simulate_session(h, rig="dome12", out_dir=tmp_path / "s", noise="none", seed=9).parent
    ref = process_session(s, tmp_path / "whole", brdf_iterations=2)
    monkeypatch.setattr(rounds, "FIT_SUBSET_PIXELS", 2000)
    monkeypatch.setattr(rounds, "NOISE_CROP_PIXELS", 48 * 48)
    sub = process_session(s, tmp_path / "subset", brdf_iterations=2)
    for a, b in zip(ref["brdf"]["lobes"], sub["brdf"]["lobes"]):
        assert abs(a["m"] / b["m"] - 1) < 0.02 and abs(a["weight"] - b["weight"]) < 0.02, (ref["brdf"], sub["brdf"])
    gt = read_image(s / "ground_truth" / "normals.exr").pixels
    e_ref = float(P.angular_error_deg(read_image(tmp_path / "whole" / "normals.exr").pixels, gt).mean())
    e_sub = float(P.angular_error_deg(read_image(tmp_path / "subset" / "normals.exr").pixels, gt).mean())
    assert e_sub < 0.5 and abs(e_sub - e_ref) < 0.02, (e_ref, e_sub)


def test_a_session_with_motion_streamed_per_block_gives_the_outputs_of_whole_frames(tmp_path, monkeypatch):
    """Frames not held (services.measure.frames): twelve of the sixteen frames are summarized
    for the motion estimator in phase load and registered block by block in phase images; the
    outputs are those of holding every frame whole, for any block size."""
    from services.measure import frames as F

    h = skin.generate_skin(96, region="forehead", seed=4)
    s = simulate.simulate_session(h, rig="dome12", out_dir=tmp_path / "s", noise="none", seed=4,
                                  motion_px=1.5).parent
    widest = []
    captured = F.StreamedFrame._captured

    def spy(self, lo, hi):
        out = captured(self, lo, hi)
        widest.append(len(self._buf))
        return out

    monkeypatch.setattr(F.StreamedFrame, "_captured", spy)
    outs = {}
    for rows in (None, 5, 16):
        outs[rows] = tmp_path / f"ex-{rows}"
        process_session(s, outs[rows], brdf_iterations=1, block_rows=rows)
        assert widest and max(widest) <= (rows or 96) + 7 + F.READ_BLOCK_ROWS, (rows, max(widest))
        widest.clear()
    monkeypatch.setattr(F, "streamed", lambda sess, plan: set())  # every frame held whole
    outs["held"] = tmp_path / "ex-held"
    process_session(s, outs["held"], brdf_iterations=1)
    assert not widest
    for key in (5, 16, "held"):
        for name in MAPS:
            assert (outs[key] / name).read_bytes() == (outs[None] / name).read_bytes(), (key, name)
        for name in ("brdf.json",):
            assert json.loads((outs[key] / name).read_text()) == json.loads((outs[None] / name).read_text())
        a = json.loads((outs[key] / "report.json").read_text())["motion"]
        b = json.loads((outs[None] / "report.json").read_text())["motion"]
        assert a == b, key
    assert len(b["applied"]) >= 8, b["applied"]


def test_phase_load_holds_only_the_frames_later_stages_read_whole(tmp_path):
    from services.measure import frames as F
    from services.measure.plan import plan_measurement
    from services.session import load_session

    h = skin.generate_skin(64, region="forehead", seed=2)
    s = simulate.simulate_session(h, rig="dome12", out_dir=tmp_path / "s", noise="none", seed=2).parent
    sess = load_session(s, read_pixels=False)
    plan = plan_measurement(sess, sc_constant="model", compensate_motion=True, brdf_iterations=1, integrable=True,
                            eta=1.33, single_scatter_sigma_px=24.0)
    got = F.read_frames(sess, plan)
    held = {k for k, v in got.items() if isinstance(v, np.ndarray)}
    assert held == set(sess._cache) == {sess.frame(c, p).file for c in ("full_on", "point")
                                        for p in ("parallel", "cross")}
    assert len(got) == 16 and all(isinstance(got[k], F.StreamedFrame) for k in set(got) - held)
    key = sess.frame("gradient_x", "cross").file
    whole = sess.pixels(sess.frame("gradient_x", "cross"))
    np.testing.assert_array_equal(np.concatenate([got[key].rows(y, min(y + 7, 64)) for y in range(0, 64, 7)]), whole)
    got[key].close()
    assert got[key]._buf is None
    np.testing.assert_array_equal(got[key].rows(10, 20), whole[10:20])  # read again after a close
    np.testing.assert_array_equal(sess.region(sess.frame("gradient_x", "cross"), 5, 30, 10, 41), whole[5:30, 10:41])
