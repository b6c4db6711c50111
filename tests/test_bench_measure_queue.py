"""The full-size-through-the-queue benchmark's code path at a tiny size (issue 13, item 3):
a simulated 64 x 48 dome12 session at realistic noise put in a capture agent's spool, pushed by
the agent's uploader to a private stack (Redis, API, one worker), measured by the measure job,
rendered and checked by the jobs it queues; the figures the benchmark reports come back."""

from __future__ import annotations

import json
import shutil

import pytest

from microgeo.bench._measure_queue import bench_full_size_queue

pytestmark = [pytest.mark.slow, pytest.mark.redis,
              pytest.mark.skipif(shutil.which("redis-server") is None, reason="needs redis-server")]

W, H = 64, 48


@pytest.fixture(scope="module")
def result(tmp_path_factory):
    work = tmp_path_factory.mktemp("measure-queue")
    out = bench_full_size_queue(work, size=(W, H), cases=(("dome12", "realistic"),), timeout_s=240)
    out["_work"] = work
    return out


def test_session_goes_through_the_queue_end_to_end(result):
    assert result["size_px"] == [W, H]
    row = result["dome12/realistic"]
    assert "error" not in row, row.get("error")
    session = json.loads((result["_work"] / "sessions" / f"{W}x{H}_dome12_realistic" / "session.json").read_text())
    assert row["session"] == {"rig": session["rig"]["id"], "frames": 16, "width": W, "height": H,
                              "frames_mb": row["session"]["frames_mb"]}
    assert row["push"]["state"] == "verified" and row["push"]["error"] is None
    assert row["push"]["wall_s"] > 0 and row["push"]["mb_per_s"] > 0
    # the exemplar the measure job stored is the session's size, with the maps it compares
    assert (row["exemplar"]["width"], row["exemplar"]["height"]) == (W, H)
    assert {"normals.exr", "specular_albedo.exr", "displacement.exr"} <= set(row["exemplar"]["maps"])
    for key in ("measure_job", "render_job", "check_job"):
        job = row[key]
        assert job["state"] == "succeeded", (key, job.get("error"))
        assert job["queue_wait_s"] >= 0 and job["wall_s"] > 0
    stages = row["measure_job"]["stages_s"]
    assert {"load", "motion", "specular", "brdf_fit", "integrate", "write"} <= set(stages)
    assert stages["total"] <= row["measure_job"]["wall_s"]
    # the worker's tree (the Celery parent and its prefork child) was sampled while it measured
    mem = row["measure_job"]["memory"]
    assert mem["samples"] > 0 and mem["processes"] >= 2 and mem["peak_process_hwm_gib"] > 0.05
    assert 0 < row["measure_job"]["worker_cpu_s"] < 2 * row["measure_job"]["wall_s"] + 5
    e2e = row["end_to_end_s"]
    assert row["push"]["wall_s"] < e2e["push_start_to_exemplar"] <= e2e["push_start_to_render_done"]
    assert e2e["push_start_to_render_done"] <= e2e["push_start_to_all_done"]


def test_exemplar_errors_against_the_ground_truth(result):
    """The stored exemplar, downloaded through the API, has dome12's accuracy at realistic
    noise (goal 2 degrees; 1.6 measured at this size) and the forehead's lobes within 10 %."""
    err = result["dome12/realistic"]["errors"]
    assert err["normals"]["mean_deg"] < 2.5
    assert max(err["brdf"]["rel_error"].values()) < 0.10
