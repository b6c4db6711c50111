"""``microgeo bench synthesis --full-face --queue --quick``: the queue benchmark's plumbing on a
small crop (private Redis stack, exemplar import, scan upload, synthesis, stitch, render)."""

from __future__ import annotations

import shutil

import pytest

from tests.conftest import shared_data


def test_face_queue_quick(tmp_path, monkeypatch):
    if not shutil.which("redis-server"):
        pytest.skip("redis-server is not installed")
    shared_data("lee-perry-smith")
    from microgeo.bench._face_queue import run_face_queue

    res = run_face_queue(tmp_path / "out", quick=True, goal_s=1200, goal_gib=6, timeout_s=300)
    assert res["state"] == "succeeded", res.get("error") or res.get("worker_log_tail")
    assert res["render_state"] == "succeeded"
    assert res["tiles"]["count"] >= 1 and res["tiles"]["succeeded"] == res["tiles"]["count"]
    assert res["out_shape"] == [1024, 1024]
    stages = res["stages_s"]
    for key in ("plan_coarse_s", "tiles_s", "stitch_s", "render_s"):
        assert stages[key] is not None and stages[key] >= 0, key
    assert 0 < res["wall_submit_to_stitch_done_s"] <= res["wall_submit_to_render_done_s"]
    assert res["memory"]["peak_tree_rss_gib"] > 0.05 and res["memory"]["processes"] >= 2
    measured = [r for r in res["regions"].values() if "spectrum_distance" in r]
    assert measured and all(0.99 < r["lowpass_corr"] <= 1.0 for r in measured)
    assert res["goals"] == {"time": True, "memory": True}
