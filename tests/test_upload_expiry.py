"""Uploads (issue 12): one active upload per frame, and idle uploads expired with their bytes
removed (by the API process at its start and periodically, and by the workers' reaper)."""

from __future__ import annotations

from datetime import UTC, datetime, timedelta

import pytest

from tests.api_fixtures import (
    OFFSET_STREAM,
    TUS,
    assert_problem,
    bearer,
    create_session,
    make_manifest,
    tus_metadata,
)


@pytest.fixture
def session(client, tokens, frames):
    return create_session(client, tokens["capture"], make_manifest(frames))


def _create(client, token, session_id, name, length):
    headers = bearer(token, **TUS, **{"Upload-Length": str(length),
                                      "Upload-Metadata": tus_metadata(session_id=session_id, filename=name)})
    r = client.post("/v1/uploads", headers=headers)
    assert r.status_code == 201, r.text
    return r.headers["location"]


def _patch(client, token, loc, offset, data):
    headers = bearer(token, **TUS, **{"Upload-Offset": str(offset), "Content-Type": OFFSET_STREAM})
    return client.patch(loc, content=data, headers=headers)


def _row(workspace, upload_id):
    from services.db.models import Upload
    from services.db.session import session_scope

    with session_scope(workspace.database_url) as db:
        up = db.get(Upload, upload_id)
        return (up.state.value, (up.meta or {}).get("error")) if up else None


def _age(workspace, upload_id, seconds):
    from services.db.models import Upload
    from services.db.session import session_scope

    with session_scope(workspace.database_url) as db:
        up = db.get(Upload, upload_id)
        up.updated_at = datetime.now(UTC) - timedelta(seconds=seconds)


def test_a_new_upload_of_a_frame_replaces_the_old(client, tokens, session, frames, workspace):
    cap = tokens["capture"]
    data = frames["frame_03.exr"]
    old = _create(client, cap, session["id"], "frame_03.exr", len(data))
    assert _patch(client, cap, old, 0, data[:1000]).status_code == 204
    old_id = old.rsplit("/", 1)[1]
    other = _create(client, cap, session["id"], "frame_02.exr", len(frames["frame_02.exr"]))  # another frame
    new = _create(client, cap, session["id"], "frame_03.exr", len(data))
    new_id = new.rsplit("/", 1)[1]
    state, error = _row(workspace, old_id)
    assert state == "failed" and "replaced" in error
    parts = workspace.home / "uploads"
    assert not (parts / f"{old_id}.part").exists() and (parts / f"{new_id}.part").exists()
    assert _row(workspace, other.rsplit("/", 1)[1])[0] == "in_progress"
    assert_problem(_patch(client, cap, old, 1000, data[1000:]), 410)
    assert_problem(client.head(old, headers=bearer(cap, **TUS)), 410)
    # The new one takes the whole frame.
    assert _patch(client, cap, new, 0, data).status_code == 204
    assert _row(workspace, new_id)[0] == "complete"


def test_idle_uploads_expire_with_their_bytes(client, tokens, session, frames, workspace):
    from api.upload_store import sweep_uploads

    cap = tokens["capture"]
    idle = _create(client, cap, session["id"], "frame_03.exr", len(frames["frame_03.exr"]))
    assert _patch(client, cap, idle, 0, frames["frame_03.exr"][:500]).status_code == 204
    busy = _create(client, cap, session["id"], "frame_02.exr", len(frames["frame_02.exr"]))
    idle_id, busy_id = idle.rsplit("/", 1)[1], busy.rsplit("/", 1)[1]
    _age(workspace, idle_id, 24 * 3600 + 60)
    _age(workspace, busy_id, 23 * 3600)
    assert sweep_uploads(workspace) == [idle_id]
    state, error = _row(workspace, idle_id)
    assert state == "failed" and error.startswith("expired")
    parts = workspace.home / "uploads"
    assert not (parts / f"{idle_id}.part").exists() and (parts / f"{busy_id}.part").exists()
    assert _row(workspace, busy_id)[0] == "in_progress"
    assert_problem(client.head(idle, headers=bearer(cap, **TUS)), 410)
    workspace.upload_idle_expiry_s = 3600  # the setting
    assert sweep_uploads(workspace) == [busy_id]
    assert not any(p.suffix == ".part" for p in parts.iterdir())


def test_the_api_sweeps_at_its_start(api_app, client, tokens, session, frames, workspace):
    from starlette.testclient import TestClient

    cap = tokens["capture"]
    loc = _create(client, cap, session["id"], "frame_01.exr", len(frames["frame_01.exr"]))
    uid = loc.rsplit("/", 1)[1]
    _age(workspace, uid, 2 * 24 * 3600)
    leftover = workspace.home / "uploads" / "0123456789abcdef0123456789abcdef.part"  # no row
    leftover.write_bytes(b"x" * 10)
    with TestClient(api_app, raise_server_exceptions=False) as again:
        import time

        for _ in range(100):
            if _row(workspace, uid)[0] == "failed" and not leftover.exists():
                break
            time.sleep(0.05)
        assert_problem(again.head(loc, headers=bearer(cap, **TUS)), 410)
    assert not (workspace.home / "uploads" / f"{uid}.part").exists() and not leftover.exists()


def test_staged_uploads_expire_their_staging_objects(workspace, tokens, s3_endpoint, tmp_path):
    """With an S3 store (moto over HTTP) an expired upload's staging objects ``uploads/<id>/``
    are deleted, and only those: a live upload's chunks stay."""
    import boto3

    from api import upload_store
    from services.db.models import ApiToken, Upload, UploadState
    from services.db.session import session_scope
    from services.storage import open_store

    boto3.client("s3", endpoint_url=s3_endpoint).create_bucket(Bucket="microgeo")
    store = open_store("s3://microgeo/staging-test", s3_endpoint_url=s3_endpoint)
    with session_scope(workspace.database_url) as db:
        owner = db.query(ApiToken).filter(ApiToken.name == "test-capture").one()
        idle = Upload(owner_token_id=owner.id, file="f.exr", length=10, offset=5, state=UploadState.in_progress,
                      updated_at=datetime.now(UTC) - timedelta(days=2))
        live = Upload(owner_token_id=owner.id, file="g.exr", length=10, offset=5, state=UploadState.in_progress,
                      updated_at=datetime.now(UTC))
        db.add_all([idle, live])
        db.flush()
        uid, keep = idle.id, live.id
    chunk = tmp_path / "chunk"
    chunk.write_bytes(b"12345")
    for u in (uid, keep):
        store.put_staged(f"{upload_store.staging_prefix(u)}0", chunk)
    assert len(store.list_staged(upload_store.staging_prefix(uid))) == 1
    assert upload_store.sweep_uploads(workspace, store) == [uid]
    assert store.list_staged(upload_store.staging_prefix(uid)) == []
    assert [k for k, _ in store.list_staged(upload_store.staging_prefix(keep))] == [f"uploads/{keep}/0"]
    assert _row(workspace, uid)[0] == "failed" and _row(workspace, keep)[0] == "in_progress"


def test_a_token_has_a_quota_of_bytes_in_flight(client, tokens, session, frames, workspace):
    """The bytes still to come over a token's unfinished uploads are capped: a new upload past
    the quota is refused (413, naming the setting) and writes nothing; bytes received or an
    upload replaced free their share."""
    from services.db.models import Upload
    from services.db.session import session_scope

    cap = tokens["capture"]
    f3, f2 = frames["frame_03.exr"], frames["frame_02.exr"]
    workspace.max_upload_bytes_in_flight = len(f3) + len(f2) - 1
    first = _create(client, cap, session["id"], "frame_03.exr", len(f3))
    with session_scope(workspace.database_url) as db:
        rows = db.query(Upload).count()
    r = client.post("/v1/uploads", headers=bearer(cap, **TUS, **{
        "Upload-Length": str(len(f2)),
        "Upload-Metadata": tus_metadata(session_id=session["id"], filename="frame_02.exr")}))
    assert_problem(r, 413, contains="max_upload_bytes_in_flight")
    with session_scope(workspace.database_url) as db:
        assert db.query(Upload).count() == rows  # nothing written
    # A new upload of the same frame replaces the old one: the old one's bytes do not count.
    again = _create(client, cap, session["id"], "frame_03.exr", len(f3))
    assert _row(workspace, first.rsplit("/", 1)[1])[0] == "failed"
    assert _patch(client, cap, again, 0, f3[:1000]).status_code == 204  # 1000 bytes in: room for f2
    second = _create(client, cap, session["id"], "frame_02.exr", len(f2))
    assert _row(workspace, second.rsplit("/", 1)[1])[0] == "in_progress"
