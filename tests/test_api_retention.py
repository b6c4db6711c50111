"""Retention: DELETE scans, exemplars and sessions (an admin or the owner; 409 while a queued or
running job uses them), objects removed only when no row names them, and ``microgeo gc``."""

from __future__ import annotations

import numpy as np
import pytest

from services import imageio
from tests.api_fixtures import (
    assert_problem,
    bearer,
    create_session,
    make_manifest,
    tus_metadata,
    upload_frame,
)
from tests.test_client_remote import exemplar_folder


def _store_keys(workspace) -> set[str]:
    from services.storage import open_store

    return {k for k, _, _ in open_store(workspace.store_url).list_objects()}


def _referenced(workspace) -> set[str]:
    from services.db.session import session_scope
    from services.retention import referenced_keys

    with session_scope(workspace.database_url) as db:
        return referenced_keys(db)


def _scan(client, token, tmp_path, name="s"):
    disp = np.random.default_rng(2).normal(scale=5, size=(48, 48)).astype(np.float32)
    d = imageio.write_exr(tmp_path / "d.exr", disp, kind="displacement", pixel_size_um=20.0,
                          units="um")
    m = imageio.write_mask_png(tmp_path / "m.png", np.ones((48, 48), np.uint8))
    with open(d, "rb") as fd, open(m, "rb") as fm:
        r = client.post("/v1/scans", files={"displacement": ("d.exr", fd), "mask": ("m.png", fm)},
                        data={"name": name}, headers=bearer(token))
    assert r.status_code == 201, r.text
    return r.json()


@pytest.mark.alldb
def test_delete_scan_and_exemplar(workspace, client, tokens, tmp_path):
    staff, pipe = bearer(tokens["staff"]), bearer(tokens["pipeline"])
    scan = _scan(client, tokens["staff"], tmp_path)
    twin = _scan(client, tokens["staff"], tmp_path, name="twin")  # the same bytes
    folder = exemplar_folder(tmp_path, size=64)
    files = [("files", (p.relative_to(folder).as_posix(), p.read_bytes()))
             for p in sorted(folder.rglob("*")) if p.is_file()]
    r = client.post("/v1/exemplars", files=files, data={"region": "forehead"}, headers=pipe)
    assert r.status_code == 201, r.text
    ex = r.json()
    job = client.post("/v1/synthesis", json={"scan_id": scan["id"], "exemplars":
                                             {"forehead": ex["id"]}}, headers=staff).json()

    # A queued job reads them: 409 naming it; nothing changes.
    body = assert_problem(client.delete(f"/v1/scans/{scan['id']}", headers=staff), 409,
                          contains=job["id"])
    assert body["jobs"] == [job["id"]]
    assert_problem(client.delete(f"/v1/exemplars/{ex['id']}", headers=pipe), 409)
    assert client.post(f"/v1/jobs/{job['id']}/cancel", headers=staff).json()["state"] == "cancelled"

    # Only an admin or the owner.
    assert_problem(client.delete(f"/v1/scans/{scan['id']}", headers=pipe), 403,
                   contains="only an admin or the token that made it")
    assert_problem(client.delete(f"/v1/exemplars/{ex['id']}", headers=staff), 403)
    assert_problem(client.delete(f"/v1/scans/{scan['id']}", headers=bearer(tokens["capture"])),
                   403)

    keys_before = _store_keys(workspace)
    r = client.delete(f"/v1/scans/{scan['id']}", headers=staff)
    assert r.status_code == 204, r.text
    assert_problem(client.get(f"/v1/scans/{scan['id']}", headers=staff), 404)
    assert_problem(client.get(f"/v1/artifacts/{scan['maps']['mask']}", headers=staff), 404)
    assert _store_keys(workspace) == keys_before  # the twin still names the same objects
    assert client.get(f"/v1/artifacts/{twin['maps']['mask']}/content",
                      headers=staff).status_code == 200
    r = client.delete(f"/v1/scans/{twin['id']}", headers=bearer(tokens["admin"]))
    assert r.status_code == 204
    assert _store_keys(workspace) < keys_before

    r = client.delete(f"/v1/exemplars/{ex['id']}", headers=pipe)
    assert r.status_code == 204, r.text
    assert_problem(client.get(f"/v1/exemplars/{ex['id']}", headers=pipe), 404)
    assert_problem(client.delete(f"/v1/exemplars/{ex['id']}", headers=pipe), 404)
    # Nothing is left that no row names, and every row's object is there.
    assert _store_keys(workspace) == _referenced(workspace) == set()


def test_delete_session(workspace, client, tokens, frames):
    cap = tokens["capture"]
    s = create_session(client, cap, make_manifest(frames))
    names = list(frames)
    for name in names[:2]:
        upload_frame(client, cap, s["id"], name, frames[name])
    assert len(_store_keys(workspace)) == 2
    # An upload in progress: 409 (terminate it first).
    r = client.post("/v1/uploads", headers=bearer(cap, **{
        "Tus-Resumable": "1.0.0", "Upload-Length": str(len(frames[names[2]])),
        "Upload-Metadata": tus_metadata(session_id=s["id"], filename=names[2])}))
    assert r.status_code == 201
    assert_problem(client.delete(f"/v1/sessions/{s['id']}", headers=bearer(cap)), 409,
                   contains="upload(s) in progress")
    assert client.delete(r.headers["location"], headers=bearer(cap, **{"Tus-Resumable": "1.0.0"})
                         ).status_code == 204
    # Another station does not see it; staff may not delete sessions.
    assert_problem(client.delete(f"/v1/sessions/{s['id']}", headers=bearer(tokens["capture2"])),
                   404)
    assert_problem(client.delete(f"/v1/sessions/{s['id']}", headers=bearer(tokens["staff"])), 403)
    r = client.delete(f"/v1/sessions/{s['id']}", headers=bearer(cap))
    assert r.status_code == 204, r.text
    assert_problem(client.get(f"/v1/sessions/{s['id']}", headers=bearer(cap)), 404)
    assert _store_keys(workspace) == set()


def test_gc_dry_run_grace_and_removal(workspace, client, tokens, tmp_path, capsys):
    from microgeo.cli import main
    from services.storage import open_store

    scan = _scan(client, tokens["staff"], tmp_path)
    store = open_store(workspace.store_url)
    stray, _ = store.put_bytes(b"left behind by a crash between row and object deletion")
    kept = _referenced(workspace)
    assert len(kept) == 2 and stray not in kept

    assert main(["gc", "--dry-run"]) == 0  # the default grace keeps a young object
    err = capsys.readouterr().err
    assert "would remove 0 unreferenced" in err and "1 unreferenced within the grace" in err
    assert main(["gc", "--dry-run", "--grace-s", "0"]) == 0
    out = capsys.readouterr()
    assert out.out.split("\t")[0] == stray and "would remove 1 unreferenced" in out.err
    assert stray in _store_keys(workspace)
    assert main(["gc", "--grace-s", "0"]) == 0
    assert "removed 1 unreferenced" in capsys.readouterr().err
    assert _store_keys(workspace) == kept  # what rows name is untouched
    assert client.get(f"/v1/artifacts/{scan['maps']['displacement']}/content",
                      headers=bearer(tokens["staff"])).status_code == 200
    assert main(["gc", "--grace-s", "-1"]) == 2


def test_gc_retention_periods(workspace, tmp_path, capsys):
    """``--outputs-days`` / ``--intermediates-days``: what is older goes, what a queued job
    reads and what is younger stays."""
    from datetime import UTC, datetime, timedelta

    from microgeo.cli import main
    from services.db.models import Artifact, Job, JobState
    from services.db.session import session_scope
    from services.storage import open_store
    from workers.artifacts import store_file

    store = open_store(workspace.store_url)
    old, young = datetime.now(UTC) - timedelta(days=10), datetime.now(UTC) - timedelta(days=1)

    def job(db, kind, state, finished, **kw):
        j = Job(kind=kind, queue="synthesis", state=JobState(state), finished_at=finished,
                params=kw.pop("params", {}), **kw)
        db.add(j)
        db.flush()
        return j.id

    def art(db, job_id, name, kind, text):
        f = tmp_path / f"{job_id}-{name.replace('/', '_')}"
        f.write_text(text)
        return store_file(db, store, f, name=name, kind=kind, job_id=job_id).key

    with session_scope(workspace.database_url) as db:
        a = job(db, "synthesis", "succeeded", old)
        ka = art(db, a, "displacement.exr", "displacement", "a's output")
        b = job(db, "synthesis", "failed", old)
        kb = art(db, b, "plan/plan.json", "plan", "b's plan")
        bt = job(db, "synthesis_tile", "succeeded", old, parent_id=b)
        kbt = art(db, bt, "tiles/0000.npz", "tile", "b's tile")
        c = job(db, "synthesis", "succeeded", young)
        kc = art(db, c, "displacement.exr", "displacement", "c's output")
        d = job(db, "render", "succeeded", old)
        kd = art(db, d, "render.exr", "render", "d's output")
        job(db, "render", "queued", None, params={"job_id": d})  # reads d's outputs
    argv = ["gc", "--outputs-days", "7", "--intermediates-days", "7"]
    assert main([*argv, "--dry-run"]) == 0
    assert "would delete the outputs of 1 job(s) and the intermediates of 1 synthesis job(s) " \
           "(3 artifacts)" in capsys.readouterr().err
    assert {ka, kb, kbt, kc, kd} <= _store_keys(workspace)
    assert main(argv) == 0
    assert "deleted the outputs of 1 job(s)" in capsys.readouterr().err
    keys = _store_keys(workspace)
    assert not {ka, kb, kbt} & keys and {kc, kd} <= keys
    with session_scope(workspace.database_url) as db:
        assert db.query(Artifact).filter(Artifact.job_id.in_([a, b, bt])).count() == 0
        assert db.get(Job, a).result["outputs_deleted_at"]
        assert db.query(Artifact).filter(Artifact.job_id.in_([c, d])).count() == 2
    assert main(["gc", "--outputs-days", "-1"]) == 2


def test_delete_command_over_http(live_api, tokens, tmp_path, capsys, monkeypatch):
    """``microgeo delete``: 0 when deleted, 2 with the problem's detail when refused."""
    import httpx

    from microgeo.cli import main

    with httpx.Client(base_url=live_api) as c:
        scan = _scan(c, tokens["staff"], tmp_path)
    monkeypatch.setenv("MICROGEO_API_URL", live_api)
    monkeypatch.setenv("MICROGEO_TOKEN", tokens["pipeline"])
    assert main(["delete", "scan", scan["id"]]) == 2
    assert "HTTP 403: only an admin or the token that made it" in capsys.readouterr().err
    monkeypatch.setenv("MICROGEO_TOKEN", tokens["staff"])
    assert main(["delete", "scan", scan["id"]]) == 0
    assert f"scan {scan['id']} deleted" in capsys.readouterr().err
    assert main(["delete", "scan", scan["id"]]) == 2
    assert f"HTTP 404: no scan {scan['id']}" in capsys.readouterr().err
