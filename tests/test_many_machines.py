"""A face synthesized across worker machines that share only PostgreSQL, Redis and S3 (issue 11).

Real servers: a private Redis, a fresh PostgreSQL database, moto's S3 server over HTTP, an API
process and three ``microgeo worker`` processes, each with its own MICROGEO_HOME; as root each
worker runs in its own mount namespace with the other machines' homes hidden behind read-only
empty mounts (``microgeo.bench._cluster``). The story: w1 plans the face and starts on its
tiles; it is SIGKILLed mid-tile; w2 and w3, which never held the plan, start, fetch what each
tile reads, re-run the orphaned tile, and the stitch runs on one of them. The store has lost an
exemplar map meanwhile, so the stitch fails after every tile has succeeded; once the map is put
back, retrying the parent re-queues only the stitch, without planning again.
"""

from __future__ import annotations

import json
import re
import shutil
import subprocess
import sys
import time

import httpx
import numpy as np
import pytest

from tests.conftest import REPO, pg_available

pytestmark = pytest.mark.timeout(900)


def _exemplar_folder(root):
    from services.imageio import write_exr
    from services.skin import generate_skin

    d = root / "exemplar"
    disp = generate_skin((192, 192), region="forehead", pixel_size_um=7.0, seed=4)
    write_exr(d / "displacement.exr", disp, kind="displacement", units="um", pixel_size_um=7.0)
    write_exr(d / "specular_albedo.exr", np.full(disp.shape, 0.06, np.float32), kind="specular_albedo",
              pixel_size_um=7.0, half=True)
    (d / "brdf.json").write_text(json.dumps(
        {"lobes": [{"m": 0.15, "weight": 0.88}, {"m": 0.05, "weight": 0.12}], "eta": 1.33}))
    return d


def _db(cluster):
    from services.db.session import session_scope

    return session_scope(cluster.settings_env()["MICROGEO_DATABASE_URL"])


def _jobs(cluster, root):
    from services.db.models import Job

    with _db(cluster) as db:
        rows = db.query(Job).filter((Job.id == root) | (Job.parent_id == root)).all()
        for r in rows:
            db.expunge(r)
        return rows


def _wait(pred, timeout, what, dump=None):
    t0 = time.time()
    while time.time() - t0 < timeout:
        got = pred()
        if got:
            return got
        time.sleep(0.2)
    raise TimeoutError(f"{what}\n{dump() if dump else ''}")


def _dump(cluster, root):
    """The face's jobs and the tail of each started worker's log, for a failure message."""
    rows = [(j.kind, (j.params or {}).get("tile_index"), j.state.value, j.attempts, j.worker, j.message)
            for j in _jobs(cluster, root)]
    logs = []
    for i in (1, 2, 3):
        try:
            logs.append(f"--- w{i}\n{cluster.worker_log(i)[-3000:]}")
        except FileNotFoundError:
            pass
    return "\n".join([repr(rows), *logs])


def _s3(cluster):
    import boto3

    env = cluster.settings_env()
    return boto3.client("s3", endpoint_url=env["MICROGEO_S3_ENDPOINT_URL"],
                        aws_access_key_id=env["AWS_ACCESS_KEY_ID"],
                        aws_secret_access_key=env["AWS_SECRET_ACCESS_KEY"],
                        region_name=env["AWS_DEFAULT_REGION"])


def test_synthesis_across_three_machines_with_a_kill_and_a_retry(tmp_path):
    if not pg_available() or shutil.which("redis-server") is None:
        pytest.skip("needs a reachable PostgreSQL and redis-server")
    from microgeo.bench._cluster import Cluster
    from services import imageio
    from services.db.models import Artifact, Job, JobState
    from services.mesostructure import generate_face_mesostructure

    ex_dir = _exemplar_folder(tmp_path)
    # 16 tiles of 256^2 (a 1024^2 output): enough of them that w1 is seen mid-tile with tiles
    # behind it, now that a tile of this size takes 0.15 to 0.5 s (4 tiles were too few).
    disp, _ = generate_face_mesostructure((512, 512), pixel_size_um=60.0, seed=1)
    d_path = imageio.write_exr(tmp_path / "scan.exr", disp, kind="displacement", pixel_size_um=14.0, units="um")
    m_path = imageio.write_mask_png(tmp_path / "mask.png", np.ones((512, 512), np.uint8))

    with Cluster(tmp_path / "c", n_workers=3, start_workers=[1],
                 extra_env={"MICROGEO_JOB_LEASE_S": "20"}) as c:
        staff = httpx.Client(base_url=c.url, headers={"Authorization": f"Bearer {c.token('staff')}"}, timeout=60)
        out = subprocess.run([sys.executable, "-m", "microgeo.cli", "exemplar", "import", str(ex_dir),
                              "--region", "forehead", "--json"], env=c.env("api"), cwd=str(REPO),
                             capture_output=True, text=True, check=True)
        ex_id = json.loads(out.stdout)["id"]
        with open(d_path, "rb") as fd, open(m_path, "rb") as fm:
            r = staff.post("/v1/scans", files={"displacement": ("d.exr", fd), "mask": ("m.png", fm)},
                           data={"name": "cluster"})
        assert r.status_code == 201, r.text
        r = staff.post("/v1/synthesis", json={"scan_id": r.json()["id"], "exemplars": {"forehead": ex_id},
                                              "seed": 3, "scale": 2, "cutoff_um": 120.0, "tile": 256})
        assert r.status_code == 202, r.text
        root = r.json()["id"]

        # w1 planned and is in the middle of a tile, with at least one behind it.
        def w1_mid_tile():
            tiles = [j for j in _jobs(c, root) if j.kind == "synthesis_tile"]
            done = [t for t in tiles if t.state == JobState.succeeded]
            running = [t for t in tiles if t.state == JobState.running]
            return (tiles, running[0]) if done and running and len(done) + 1 < len(tiles) else None

        # Seen mid-tile, w1 is stopped (SIGSTOP) and looked at again: a tile can end between
        # the look and the kill, and then no tile would be orphaned.
        t0 = time.time()
        while True:
            _wait(w1_mid_tile, 300 - (time.time() - t0), "w1 never got into its tiles",
                  dump=lambda: _dump(c, root))
            c.pause_worker(1)
            got = w1_mid_tile()
            if got:
                break
            c.pause_worker(1, False)
        tiles, victim = got
        assert len(tiles) >= 4
        # The store loses the exemplar's displacement map (an operator's clean-up gone wrong).
        with _db(c) as db:
            key = db.query(Artifact).filter(Artifact.exemplar_id == ex_id,
                                            Artifact.name == "displacement.exr").one().key
        s3, bucket, s3_key = _s3(c), c.bucket, f"microgeo/{key}"
        lost = s3.get_object(Bucket=bucket, Key=s3_key)["Body"].read()
        s3.delete_object(Bucket=bucket, Key=s3_key)
        c.kill_worker(1)  # the planner machine is gone, mid-tile, with its plan cache
        c.start_worker(2)
        c.start_worker(3)

        parent = _wait(lambda: next((j for j in _jobs(c, root) if j.id == root and j.state.finished), None),
                       400, "the face never ended", dump=lambda: _dump(c, root))
        jobs = _jobs(c, root)
        tiles = [j for j in jobs if j.kind == "synthesis_tile"]
        stitch = [j for j in jobs if j.kind == "synthesis_stitch"]
        assert parent.state == JobState.failed, (parent.state, parent.message, c.worker_log(2)[-3000:])
        assert all(t.state == JobState.succeeded for t in tiles), [(t.state, t.error) for t in tiles]
        assert len(stitch) == 1 and stitch[0].state == JobState.failed
        assert "no object" in (stitch[0].error or "") or "Not Found" in (stitch[0].error or ""), stitch[0].error
        redone = next(t for t in tiles if t.id == victim.id)
        assert redone.attempts == 2 and "previous worker lost" in redone.log
        machines = {t.result["machine"] for t in tiles}
        assert "w1" in machines and machines & {"w2", "w3"}, machines
        # A machine that never held the plan pays a download for its first tile, not a plan.
        for t in tiles:
            if t.result["machine"] != "w1":
                assert "plan found" not in (t.log or "")
        for t in tiles:  # every tile's log times its stages and its run
            assert re.search(r"^\d\d:\d\d:\d\d done in \d+\.\d+ s \(attempt \d\)$", t.log or "", re.MULTILINE), t.log
        fetched = {m: [t.result["fetch_s"] for t in tiles if t.result["machine"] == m] for m in machines}
        assert all(max(fetched[m]) > 0 for m in machines - {"w1"}), fetched  # its first tile fetched
        assert all(v == 0 for v in fetched["w1"]), fetched  # the planner had every file
        assert all(t.result["pixels"] > 0 for t in tiles)  # what each solved, for the bench's model
        attempts = {t.id: t.attempts for t in tiles}

        # Put the map back (same bytes, same address) and retry the failed face.
        s3.put_object(Bucket=bucket, Key=s3_key, Body=lost)
        r = staff.post(f"/v1/jobs/{root}/retry")
        assert r.status_code == 202, r.text
        def ended():  # the parent and its stitch (which finishes the parent, then cleans up)
            jobs = _jobs(c, root)
            return jobs if all(j.state.finished for j in jobs if j.id == root or j.kind == "synthesis_stitch") else None

        jobs = _wait(ended, 300, "the retried face never ended")
        parent = next(j for j in jobs if j.id == root)
        assert parent.state == JobState.succeeded, (parent.message, parent.error)
        assert "plan found in the store" in parent.log
        tiles = [j for j in jobs if j.kind == "synthesis_tile"]
        assert {t.id: t.attempts for t in tiles} == attempts  # no tile ran again
        (stitch,) = [j for j in jobs if j.kind == "synthesis_stitch"]
        assert stitch.state == JobState.succeeded and stitch.result["machine"] in ("w2", "w3")
        assert stitch.result["intermediates_deleted"] > len(tiles)  # every tile, and the plan's files

        got = staff.get(f"/v1/artifacts/{parent.result['artifacts']['displacement.exr']}/content")
        assert got.status_code == 200
        (tmp_path / "out.exr").write_bytes(got.content)
        img = imageio.read_map(tmp_path / "out.exr", "displacement")
        assert img.shape == (1024, 1024) and img.pixel_size_um == pytest.approx(7.0)
        assert np.isfinite(img.pixels).all() and float(np.std(img.pixels)) > 0.1

        # No job row names a machine's path; the intermediates are gone from the database and S3.
        base = str(c.base)
        for j in _jobs(c, root):
            assert base not in json.dumps(j.params) and base not in json.dumps(j.result or {}), (j.kind, j.params)
            assert "plan_dir" not in (j.params or {})
        with _db(c) as db:
            left = db.query(Artifact).filter(Artifact.kind.in_(("plan", "tile"))).count()
            kept = {a.key for a in db.query(Artifact).all()}
        assert left == 0
        listed = s3.list_objects_v2(Bucket=bucket, Prefix="microgeo/sha256/").get("Contents", [])
        stored = {o["Key"].removeprefix("microgeo/") for o in listed}
        assert stored <= kept | {key}, sorted(stored - kept)[:5]
        # Every live machine's cache of this face is swept once the face has ended.
        for m in ("w2", "w3"):
            cache = c.home(m) / "work" / "cache" / root
            _wait(lambda cache=cache: not cache.exists(), 60, f"{m} kept its cache of {root}")
        with _db(c) as db:
            assert db.get(Job, root).state == JobState.succeeded
