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


def _tile(machine, start, seconds, pixels, fetch=0.0):
    from datetime import UTC, datetime

    iso = lambda t: datetime.fromtimestamp(t, UTC).isoformat()
    return {"started_at": iso(start), "finished_at": iso(start + seconds),
            "result": {"machine": machine, "fetch_s": fetch, "pixels": pixels}}


def test_first_tile_ratios_compare_a_tile_with_the_same_work_warm():
    # Tiles of one face differ a hundredfold in the pixels they solve. The planner's warm tiles
    # follow 0.5 s + 4 s per Mpx; each machine's first tile costs 1.5x (w1, the planner) and
    # 1.8x (w2, with a fetch) what the same tile costs warm, and both are large tiles.
    from microgeo.bench._face_queue import cluster_figures, tile_time_model

    warm = lambda px: 0.5 + 4e-6 * px
    sizes = [30_000, 120_000, 250_000, 400_000, 620_000, 90_000]
    tiles = [_tile("w1", 0.0, 1.5 * warm(800_000), 800_000)]
    tiles += [_tile("w1", 10.0 + 5 * i, warm(px), px) for i, px in enumerate(sizes)]
    tiles += [_tile("w2", 3.0, 1.8 * warm(700_000), 700_000, fetch=1.2), _tile("w2", 9.0, warm(50_000), 50_000)]
    a, b = tile_time_model([(px, warm(px)) for px in sizes])
    assert a == pytest.approx(0.5, rel=1e-6) and b == pytest.approx(4e-6, rel=1e-6)
    got = cluster_figures({"result": {"machine": "w1"}}, tiles, seen_workers=[], pid_machine={})
    assert got["planner_machine"] == "w1"
    m = got["machines"]
    assert m["w1"]["first_tile_ratio_same_work"] == pytest.approx(1.5, rel=1e-6)
    assert m["w2"]["first_tile_ratio_same_work"] == pytest.approx(1.8, rel=1e-6)
    assert m["w2"]["first_fetch_s"] == 1.2 and m["w2"]["fetch_s"] == pytest.approx(1.2)
    assert got["first_tile_ratio_same_work"] == pytest.approx(1.8, rel=1e-6)
    assert got["tile_model_s"]["per_mpx"] == pytest.approx(4.0, rel=1e-6)
    # Against the planner's median tile (its first included: 1.5 s) the same first tiles read
    # 3.7 and 4.0: over the 2x goal although neither adds more than 1.8x to its own work.
    med = sorted([1.5 * warm(800_000)] + [warm(px) for px in sizes])[3]
    assert got["planner_median_tile_s"] == pytest.approx(med)
    assert med == pytest.approx(1.5)
    assert got["first_tile_ratio"] == pytest.approx(1.8 * warm(700_000) / med, rel=1e-6)
    assert got["first_tile_ratio"] > 2.0
    assert got["goals"] == {"first_tile_ratio": False, "first_tile_ratio_same_work": True}
    # Without pixel counts (tiles of an older worker) there is no model and no same-work ratio.
    bare = [dict(t, result={k: v for k, v in t["result"].items() if k != "pixels"}) for t in tiles]
    got = cluster_figures({"result": {"machine": "w1"}}, bare, seen_workers=[], pid_machine={})
    assert got["first_tile_ratio_same_work"] is None and got["tile_model_s"] is None
    assert got["goals"]["first_tile_ratio_same_work"] is False
