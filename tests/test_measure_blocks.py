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
