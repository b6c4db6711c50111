"""``microgeo submit|jobs|download`` against a running stack: a real ``microgeo serve`` over HTTP
and a real Celery worker process; the CLI runs as its own process with only
``MICROGEO_API_URL``/``MICROGEO_TOKEN`` (and an empty home of its own), as on a pipeline host."""

from __future__ import annotations

import hashlib
import os
import subprocess
import sys
import time
from pathlib import Path

import httpx
import numpy as np
import pytest

from services import imageio
from tests.conftest import REPO


def _cli(api_url: str, token: str, home: Path, *args: str, timeout: float = 180):
    env = {k: v for k, v in os.environ.items() if not k.startswith("MICROGEO_")}
    env.update({"MICROGEO_API_URL": api_url, "MICROGEO_TOKEN": token,
                "MICROGEO_HOME": str(home), "PYTHONUNBUFFERED": "1"})
    return subprocess.run([sys.executable, "-m", "microgeo.cli", *args], env=env, cwd=str(REPO),
                          capture_output=True, text=True, timeout=timeout, check=False)


class _InProcess:
    """The same CLI called in this process (``microgeo.cli.main``) over HTTP: the commands
    around the headline one, without a Python start each."""

    def __init__(self, capsys, monkeypatch, api_url: str, token: str) -> None:
        self.capsys = capsys
        monkeypatch.setenv("MICROGEO_API_URL", api_url)
        monkeypatch.setenv("MICROGEO_TOKEN", token)

    def __call__(self, *args: str) -> subprocess.CompletedProcess:
        from microgeo.cli import main

        self.capsys.readouterr()
        rc = main(list(args))
        out = self.capsys.readouterr()
        return subprocess.CompletedProcess(args, rc, out.out, out.err)


def exemplar_folder(root: Path, size: int = 128, seed: int = 5) -> Path:
    from services.skin import generate_skin

    d = root / "exemplar"
    ex = generate_skin((size, size), region="forehead", pixel_size_um=7.0, seed=seed)
    imageio.write_exr(d / "displacement.exr", ex, kind="displacement", pixel_size_um=7.0,
                      units="um")
    spec = (0.06 + 0.015 * np.tanh(ex / ex.std())).astype(np.float32)
    imageio.write_exr(d / "specular_albedo.exr", spec, kind="specular_albedo",
                      pixel_size_um=7.0, half=True)
    (d / "brdf.json").write_text('{"lobes": [{"m": 0.15, "weight": 0.88}, '
                                 '{"m": 0.05, "weight": 0.12}], "eta": 1.33}')
    return d


def scan_files(root: Path, size: int = 64) -> tuple[Path, Path]:
    from services.mesostructure import generate_face_mesostructure

    disp, _ = generate_face_mesostructure((size, size), pixel_size_um=60.0, seed=1)
    d = imageio.write_exr(root / "d.exr", disp, kind="displacement", pixel_size_um=14.0,
                          units="um")
    m = imageio.write_mask_png(root / "m.png", np.ones((size, size), np.uint8))
    return d, m


def test_submit_synthesis_wait_download(workspace, api_server, worker, staff_token, tmp_path,
                                        capsys, monkeypatch):
    home = tmp_path / "pipeline-host"  # the CLI's own: it never sees the server's database
    home.mkdir()
    cli = _InProcess(capsys, monkeypatch, api_server, staff_token)

    r = cli("submit", "exemplar", str(exemplar_folder(tmp_path)), "--region", "forehead",
            "--subject", "P9")
    assert r.returncode == 0, r.stderr
    ex_id = r.stdout.strip()
    d, m = scan_files(tmp_path)
    r = cli("submit", "scan", "--displacement", str(d), "--mask", str(m), "--name", "tiny")
    assert r.returncode == 0, r.stderr
    scan_id = r.stdout.strip()
    assert "regions forehead" in r.stderr

    out = tmp_path / "out"
    r = _cli(api_server, staff_token, home, "submit", "synthesis", "--scan", scan_id,
             "--exemplar", f"forehead={ex_id}", "--scale", "2", "--seed", "3", "--cutoff-um", "120", "--deliverables", "exr,tx,udim",
             "--udim-size", "64",
             "--wait", "--download", str(out))
    assert r.returncode == 0, (r.stderr, worker.log()[-3000:])
    job_id = r.stdout.strip().splitlines()[-1]
    assert "100%" in r.stderr and f"job {job_id} succeeded" in r.stderr  # the progress bar

    staff = httpx.Client(base_url=api_server, headers={"Authorization": f"Bearer {staff_token}"})
    arts = staff.get(f"/v1/jobs/{job_id}/artifacts").json()["items"]
    names = {a["name"] for a in arts}
    assert {"displacement.exr", "normals.exr", "specular_albedo.exr", "source_map.exr",
            "report.json"} <= names
    for a in arts:  # every artifact, byte for byte
        got = hashlib.sha256((out / a["name"]).read_bytes()).hexdigest()
        assert got == a["sha256"] and (out / a["name"]).stat().st_size == a["size"], a["name"]
    img = imageio.read_map(out / "displacement.exr", "displacement")
    assert img.shape == (128, 128) and img.pixel_size_um == pytest.approx(7.0)
    # The .tx deliverables: tiled, mip-mapped to 1x1, tagged, level 0 the EXR's pixels.
    from tests.test_deliverables import mip_levels

    for name, cs in (("displacement", "data"), ("normals", "data"),
                     ("specular_albedo", "lin_rec709_scene")):
        levels, spec, level0 = mip_levels(out / f"{name}.tx")
        assert [lv[:2] for lv in levels] == [(128 >> i, 128 >> i) for i in range(8)], name
        assert spec["oiio:ColorSpace"] == cs and spec["tile"] == (64, 64), (name, spec)
        exr = imageio.read_image(out / f"{name}.exr").pixels
        assert np.array_equal(level0.reshape(exr.shape), exr), name
        for n, (y, x) in ((1011, (0, 0)), (1012, (0, 64)), (1001, (64, 0)), (1002, (64, 64))):
            tile = imageio.read_image(out / "udim" / f"{name}.{n}.exr").pixels
            assert np.array_equal(tile, exr[y : y + 64, x : x + 64]), (name, n)
            assert mip_levels(out / "udim" / f"{name}.{n}.tx")[1]["oiio:ColorSpace"] == cs
    assert not list(out.rglob("*.part"))

    # One ZIP of the outputs, streamed: every member the artifact's bytes.
    import zipfile

    from microgeo.client import Client

    with Client(api_server, staff_token) as c:
        z = c.download_zip(job_id, tmp_path / "outputs.zip")
    with zipfile.ZipFile(z) as zf:
        assert sorted(zf.namelist()) == sorted(names)
        for a in arts:
            assert hashlib.sha256(zf.read(a["name"])).hexdigest() == a["sha256"], a["name"]

    # wait hands each poll's whole job to on_poll (a finished job: one poll)
    polls = []
    with Client(api_server, staff_token) as c:
        got = c.wait(job_id, on_poll=polls.append, on_progress=lambda p, m: polls.append((p, m)))
    assert got["state"] == "succeeded" and polls[0]["id"] == job_id and polls[1] == (1.0, got["message"] or "")
    assert len(polls) == 2

    # jobs show / list / logs
    r = cli("jobs", "show", job_id, "--json")
    assert r.returncode == 0 and '"state": "succeeded"' in r.stdout
    r = cli("jobs", "list", "--kind", "synthesis")
    assert r.returncode == 0 and r.stdout.startswith(job_id) and "succeeded" in r.stdout
    r = cli("jobs", "logs", job_id, "--tail", "3")
    assert r.returncode == 0 and 1 <= len(r.stdout.splitlines()) <= 3

    # Resume by range: a .part holding the first half is completed, not fetched again; a .part
    # whose bytes are wrong fails the SHA-256 check (exit 3, removed), and a rerun fetches it.
    target = out / "displacement.exr"
    whole = target.read_bytes()
    target.unlink()
    Path(str(target) + ".part").write_bytes(whole[: len(whole) // 2])
    r = cli("download", job_id, str(out))
    assert r.returncode == 0, r.stderr
    assert target.read_bytes() == whole
    target.unlink()
    Path(str(target) + ".part").write_bytes(b"\0" * (len(whole) // 2))
    r = cli("download", job_id, str(out))
    assert r.returncode == 3 and "sha256" in r.stderr and "displacement.exr" in r.stderr
    assert not target.exists() and not Path(str(target) + ".part").exists()
    r = cli("download", job_id, str(out))
    assert r.returncode == 0 and target.read_bytes() == whole

    # A waited-for job that does not succeed: exit 1 with its state (cancelled while waiting).
    env = {k: v for k, v in os.environ.items() if not k.startswith("MICROGEO_")}
    env.update({"MICROGEO_API_URL": api_server, "MICROGEO_TOKEN": staff_token,
                "MICROGEO_HOME": str(home)})
    waiting = subprocess.Popen(
        [sys.executable, "-m", "microgeo.cli", "submit", "synthesis", "--scan", scan_id,
         "--exemplar", f"forehead={ex_id}", "--scale", "2", "--seed", "4", "--wait",
         "--no-progress"], env=env, cwd=str(REPO), stdout=subprocess.PIPE,
        stderr=subprocess.PIPE, text=True)
    try:
        second = None
        for _ in range(200):
            items = staff.get("/v1/jobs", params={"kind": "synthesis"}).json()["items"]
            second = next((j for j in items if j["params"].get("seed") == 4), None)
            if second:
                break
            time.sleep(0.05)
        assert second is not None, "the second synthesis was not submitted"
        cancel = staff.post(f"/v1/jobs/{second['id']}/cancel")
        # 409: it ended before the cancel reached it (on a quiet machine a 2x synthesis can)
        assert cancel.status_code in (200, 409), cancel.text
        out_, err_ = waiting.communicate(timeout=120)
    finally:
        waiting.kill()
    final = staff.get(f"/v1/jobs/{second['id']}").json()
    if cancel.status_code == 409 and final["state"] == "succeeded":
        # it ended first: the waiting command reports success (exit 0) and names the job
        assert waiting.returncode == 0 and second["id"] in out_, (final, err_)
    else:
        # Cancelled, as asked; once, under load, the job ended failed instead (the runtime's
        # state, not the CLI's: see the report of issue 15). The command names the state, exits 1.
        assert final["state"] in ("cancelled", "failed") and waiting.returncode == 1, (final, err_)
        assert f"job {second['id']} {final['state']}" in err_ and second["id"] not in out_

    # Refusals: the problem's detail, exit 2; a finished job cannot be cancelled (409).
    r = cli("submit", "synthesis", "--scan", "nope", "--exemplar", f"forehead={ex_id}", "--wait")
    assert r.returncode == 2 and "HTTP 422: scan_id: no scan nope" in r.stderr, r.stderr
    r = cli("jobs", "cancel", job_id)
    assert r.returncode == 2 and "HTTP 409" in r.stderr and "already ended" in r.stderr

    # The synthesis queued a render of its result: cancel it (the worker then stops at once).
    import json

    r = cli("jobs", "list", "--kind", "render", "--json")
    (render,) = [j for j in json.loads(r.stdout)["items"] if j["params"].get("job_id") == job_id]
    r = cli("jobs", "cancel", render["id"], "--json")
    if r.returncode == 0:  # queued or running: cancelled, or asked to stop at its next report
        after = json.loads(r.stdout)
        assert after["state"] == "cancelled" or after["cancel_requested"], after
    else:  # it had already finished
        assert r.returncode == 2 and "already ended" in r.stderr, r.stderr

    # Retention: the outputs are kept while their render is queued or running (409), then
    # deleted with their objects; gc then finds nothing that no row names.
    from microgeo.client import ApiError
    from services.storage import open_store
    from tests.conftest import wait_job

    with Client(api_server, staff_token) as c:
        if c.job(render["id"])["state"] in ("queued", "running"):
            with pytest.raises(ApiError) as err:
                c.delete_job_outputs(job_id)
            assert err.value.status == 409 and render["id"] in err.value.detail
        wait_job(workspace, render["id"], timeout=60)
        c.delete_job_outputs(job_id)
        assert c.job_artifacts(job_id) == []
        assert c.job(job_id)["result"]["outputs_deleted_at"]
    from services.db.models import Artifact
    from services.db.session import session_scope

    store_keys = {k for k, _, _ in open_store(workspace.store_url).list_objects()}
    left = {f"sha256/{a['sha256'][:2]}/{a['sha256']}" for a in arts} & store_keys
    with session_scope(workspace.database_url) as db:  # kept only where another row names it
        named = {a.key: a.name for a in db.query(Artifact).filter(Artifact.key.in_(left))}
    assert set(named) == left
    r = cli("gc", "--dry-run", "--grace-s", "0")
    assert r.returncode == 0 and "would remove 0 unreferenced" in r.stderr, r.stderr

    monkeypatch.setenv("MICROGEO_TOKEN", "mg_wrong")
    r = cli("jobs", "list")
    assert r.returncode == 2 and "HTTP 401" in r.stderr


def test_a_get_is_sent_again_after_a_dropped_connection():
    """The client sends a GET again when the server drops the connection without an answer
    (an API restarting under load); a POST without an Idempotency-Key is not sent twice."""
    import socket
    import threading

    from microgeo.client import ApiError, Client

    srv = socket.create_server(("127.0.0.1", 0))
    seen: list[bytes] = []

    def serve():
        for i in range(3):
            conn, _ = srv.accept()
            with conn:
                seen.append(conn.recv(65536).split(b"\r\n", 1)[0])
                if i in (0, 2):  # the first GET and the POST: dropped without a byte
                    continue
                body = b'{"status": "ok"}'
                conn.sendall(b"HTTP/1.1 200 OK\r\nContent-Type: application/json\r\n"
                             b"Content-Length: %d\r\nConnection: close\r\n\r\n%s" % (len(body), body))

    t = threading.Thread(target=serve, daemon=True)
    t.start()
    url = f"http://127.0.0.1:{srv.getsockname()[1]}"
    with Client(url, "token", timeout=10) as c:
        assert c.health() == {"status": "ok"}
        with pytest.raises(ApiError) as err:
            c.cancel("j1")
    t.join(10)
    srv.close()
    assert err.value.status == 0
    assert seen == [b"GET /v1/health HTTP/1.1", b"GET /v1/health HTTP/1.1", b"POST /v1/jobs/j1/cancel HTTP/1.1"]
