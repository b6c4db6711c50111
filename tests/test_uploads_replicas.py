"""tus uploads shared by two API replicas: real servers, no mocks.

A moto S3 server over HTTP is the object store, a PostgreSQL database is shared, and two
``microgeo serve`` processes each have their own MICROGEO_HOME (so they share no local file).
An upload started on one replica is resumed, refused, locked and terminated on the other.
"""

from __future__ import annotations

import hashlib
import subprocess
import sys
import time

import httpx
import pytest

from tests.api_fixtures import (
    OFFSET_STREAM,
    TUS,
    assert_problem,
    bearer,
    chunk_checksum,
    create_session,
    frame_bytes,
    make_manifest,
    tus_metadata,
)
from tests.conftest import ApiServer, free_port

BUCKET = "microgeo"
PREFIX = "replicas"
POSTGRES = pytest.mark.parametrize("workspace", ["postgres"], indirect=True)

FRAMES = {
    "frame_00.exr": frame_bytes(0, 300_000),
    "frame_01.exr": frame_bytes(1, 40_000),
    "frame_02.exr": frame_bytes(2, 60_000),
    "frame_03.exr": frame_bytes(3, 5_000),
}


@pytest.fixture
def s3(tmp_path, monkeypatch):
    """A moto S3 server on a free port with an empty bucket; yields (endpoint, boto3 client)."""
    import boto3

    monkeypatch.setenv("AWS_ACCESS_KEY_ID", "test")
    monkeypatch.setenv("AWS_SECRET_ACCESS_KEY", "test")
    monkeypatch.setenv("AWS_DEFAULT_REGION", "us-east-1")
    port = free_port()
    proc = subprocess.Popen(
        [sys.executable, "-m", "moto.server", "-p", str(port)],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    url = f"http://127.0.0.1:{port}"
    try:
        for _ in range(400):
            try:
                httpx.get(url, timeout=0.5)
                break
            except httpx.HTTPError:
                time.sleep(0.05)
        client = boto3.client("s3", endpoint_url=url)
        client.create_bucket(Bucket=BUCKET)
        yield url, client
    finally:
        proc.terminate()
        proc.wait(10)


@pytest.fixture
def replicas(workspace, s3, tmp_path):
    """Two API servers on one PostgreSQL database and one S3 store, with separate homes."""
    endpoint, _ = s3
    servers = []
    try:
        for name in ("api1", "api2"):
            home = tmp_path / name
            home.mkdir()
            # MICROGEO_* variables other than those subprocess_env sets are not passed on, so
            # the S3 endpoint goes into each replica's own config file.
            (home / "config.toml").write_text(f's3_endpoint_url = "{endpoint}"\n')
            settings = workspace.model_copy(
                update={"home": home, "store_url": f"s3://{BUCKET}/{PREFIX}"}
            )
            servers.append(ApiServer(settings))
        yield servers
    finally:
        for srv in servers:
            srv.stop()


@pytest.fixture
def apis(replicas):
    with (
        httpx.Client(base_url=replicas[0].url, timeout=30) as a1,
        httpx.Client(base_url=replicas[1].url, timeout=30) as a2,
    ):
        yield a1, a2


@pytest.fixture
def session(apis, tokens):
    return create_session(apis[0], tokens["capture"], make_manifest(FRAMES))


def _keys(s3client, under: str) -> dict[str, int]:
    resp = s3client.list_objects_v2(Bucket=BUCKET, Prefix=f"{PREFIX}/{under}")
    return {o["Key"]: o["Size"] for o in resp.get("Contents", [])}


def _staged(s3client, loc: str) -> dict[str, int]:
    return _keys(s3client, f"uploads/{loc.rsplit('/', 1)[1]}/")


def _create(api, token, session_id, name, data, **extra):
    r = api.post(
        "/v1/uploads",
        headers=bearer(
            token,
            **TUS,
            **{
                "Upload-Length": str(len(data)),
                "Upload-Metadata": tus_metadata(session_id=session_id, filename=name, **extra),
            },
        ),
    )
    assert r.status_code == 201, r.text
    return r.headers["location"]


def _patch(api, token, loc, offset, data, checksum=None):
    headers = bearer(token, **TUS, **{"Upload-Offset": str(offset), "Content-Type": OFFSET_STREAM})
    if checksum:
        headers["Upload-Checksum"] = checksum
    return api.patch(loc, content=data, headers=headers)


def _head_offset(api, token, loc) -> int:
    r = api.head(loc, headers=bearer(token, **TUS))
    assert r.status_code == 200, r.status_code
    return int(r.headers["upload-offset"])


def _frame(api, token, session_id, name):
    s = api.get(f"/v1/sessions/{session_id}", headers=bearer(token)).json()
    return next(f for f in s["frames"] if f["file"] == name)


# Each test starts a moto server and two API processes (seconds each on a small machine), so
# the scenarios, each on its own frame of one session, share them two by two.


@POSTGRES
def test_resume_and_terminate_across_replicas(apis, replicas, s3, tokens, session):
    _resume_on_the_other_replica(apis, replicas, s3, tokens, session)
    _termination_on_the_other_replica(apis, replicas, s3, tokens, session)


@POSTGRES
def test_refusals_and_locks_across_replicas(apis, replicas, s3, tokens, session, workspace):
    _refusals_on_the_other_replica_change_nothing(apis, replicas, s3, tokens, session)
    _a_patch_in_flight_elsewhere_locks_the_row(apis, tokens, session, workspace)


def _no_local_files(replicas):
    """No .part, spool or lock file on either API machine: the bytes live in S3."""
    for srv in replicas:
        folder = srv.settings.home / "uploads"
        left = sorted(p.name for p in folder.iterdir()) if folder.exists() else []
        assert left == [], f"{srv.url}: {left}"


def _resume_on_the_other_replica(apis, replicas, s3, tokens, session):
    a1, a2 = apis
    _, s3client = s3
    cap = tokens["capture"]
    name = "frame_00.exr"
    data = FRAMES[name]
    digest = hashlib.sha256(data).hexdigest()
    loc = _create(a1, cap, session["id"], name, data, sha256=digest)

    r = _patch(a1, cap, loc, 0, data[:100_000], chunk_checksum(data[:100_000]))
    assert r.status_code == 204 and r.headers["upload-offset"] == "100000", r.text
    upload_id = loc.rsplit("/", 1)[1]
    assert _staged(s3client, loc) == {f"{PREFIX}/uploads/{upload_id}/{0:020d}": 100_000}
    assert not _frame(a2, cap, session["id"], name)["uploaded"]
    _no_local_files(replicas)  # the chunk is in S3, not on API 1's disk

    assert _head_offset(a2, cap, loc) == 100_000
    r = _patch(
        a2, cap, loc, 100_000, data[100_000:250_000], chunk_checksum(data[100_000:250_000], "sha1")
    )
    assert r.status_code == 204 and r.headers["upload-offset"] == "250000", r.text
    r = _patch(a2, cap, loc, 250_000, data[250_000:], chunk_checksum(data[250_000:]))
    assert r.status_code == 204 and r.headers["upload-offset"] == str(len(data)), r.text

    frame = _frame(a1, cap, session["id"], name)
    assert (
        frame["uploaded"] and frame["size"] == len(data) and frame["upload"]["state"] == "complete"
    )
    key = f"{PREFIX}/sha256/{digest[:2]}/{digest}"
    assert s3client.get_object(Bucket=BUCKET, Key=key)["Body"].read() == data
    assert _staged(s3client, loc) == {}, "the staging objects are deleted"
    assert _keys(s3client, "uploads/") == {} and _keys(s3client, "sha256/") == {key: len(data)}
    _no_local_files(replicas)
    assert _head_offset(a1, cap, loc) == len(data)
    assert_problem(_patch(a1, cap, loc, len(data), b""), 409, contains="already complete")


def _refusals_on_the_other_replica_change_nothing(apis, replicas, s3, tokens, session):
    a1, a2 = apis
    _, s3client = s3
    cap = tokens["capture"]
    name = "frame_02.exr"
    data = FRAMES[name]
    loc = _create(a1, cap, session["id"], name, data)
    assert _patch(a1, cap, loc, 0, data[:20_000], chunk_checksum(data[:20_000])).status_code == 204
    staged = _staged(s3client, loc)
    assert list(staged.values()) == [20_000]

    corrupted = bytearray(data[20_000:30_000])
    corrupted[7] ^= 0xFF
    body = assert_problem(
        _patch(a2, cap, loc, 20_000, bytes(corrupted), chunk_checksum(data[20_000:30_000])), 460
    )
    assert body["offset"] == 20_000
    assert _head_offset(a1, cap, loc) == 20_000 and _head_offset(a2, cap, loc) == 20_000
    assert _staged(s3client, loc) == staged, "a chunk failing its checksum is never stored"

    body = assert_problem(_patch(a2, cap, loc, 0, data[:20_000]), 409)
    assert body["offset"] == 20_000
    assert_problem(_patch(a2, cap, loc, 30_000, data[30_000:]), 409)
    assert _staged(s3client, loc) == staged and _head_offset(a2, cap, loc) == 20_000

    # A replica that crashed between storing a chunk and advancing the offset left objects past
    # the database offset: they are replaced or ignored.
    upload_id = loc.rsplit("/", 1)[1]
    for offset in (20_000, 25_000):
        s3client.put_object(
            Bucket=BUCKET, Key=f"{PREFIX}/uploads/{upload_id}/{offset:020d}", Body=b"stale" * 3000
        )
    assert _patch(a2, cap, loc, 20_000, data[20_000:45_000]).status_code == 204
    assert (
        _patch(a1, cap, loc, 45_000, data[45_000:], chunk_checksum(data[45_000:])).status_code
        == 204
    )
    assert _frame(a2, cap, session["id"], name)["uploaded"]
    digest = hashlib.sha256(data).hexdigest()
    body = s3client.get_object(Bucket=BUCKET, Key=f"{PREFIX}/sha256/{digest[:2]}/{digest}")["Body"]
    assert body.read() == data
    assert _staged(s3client, loc) == {}
    _no_local_files(replicas)


def _a_patch_in_flight_elsewhere_locks_the_row(apis, tokens, session, workspace):
    """The lock is the upload's database row, so it holds across machines: 423 while held."""
    import psycopg

    a1, a2 = apis
    cap = tokens["capture"]
    name = "frame_03.exr"
    data = FRAMES[name]
    loc = _create(a1, cap, session["id"], name, data)
    upload_id = loc.rsplit("/", 1)[1]
    url = workspace.database_url.replace("postgresql+psycopg://", "postgresql://")
    with psycopg.connect(url) as conn:  # as a PATCH in flight on a third replica holds it
        conn.execute("SELECT id FROM uploads WHERE id = %s FOR UPDATE", (upload_id,))
        assert_problem(_patch(a2, cap, loc, 0, data), 423)
        assert_problem(a1.delete(loc, headers=bearer(cap, **TUS)), 423)
        conn.rollback()
    assert _head_offset(a2, cap, loc) == 0
    assert _patch(a2, cap, loc, 0, data).status_code == 204
    assert _frame(a1, cap, session["id"], name)["uploaded"]


def _termination_on_the_other_replica(apis, replicas, s3, tokens, session):
    a1, a2 = apis
    _, s3client = s3
    cap = tokens["capture"]
    name = "frame_01.exr"
    data = FRAMES[name]
    loc = _create(a1, cap, session["id"], name, data)
    assert _patch(a1, cap, loc, 0, data[:10_000]).status_code == 204
    assert _patch(a1, cap, loc, 10_000, data[10_000:20_000]).status_code == 204
    assert len(_staged(s3client, loc)) == 2
    r = a2.delete(loc, headers=bearer(cap, **TUS))
    assert r.status_code == 204 and r.headers["tus-resumable"] == "1.0.0"
    assert _staged(s3client, loc) == {}
    assert_problem(a1.head(loc, headers=bearer(cap, **TUS)), 404)
    assert_problem(a2.delete(loc, headers=bearer(cap, **TUS)), 404)
    assert not _frame(a1, cap, session["id"], name)["uploaded"]
    assert _keys(s3client, "uploads/") == {}
    _no_local_files(replicas)
    # A new upload of the same frame works.
    loc = _create(a2, cap, session["id"], name, data)
    assert _patch(a2, cap, loc, 0, data, chunk_checksum(data)).status_code == 204
    assert _frame(a1, cap, session["id"], name)["uploaded"]


def test_staged_uploads_on_sqlite_are_locked_by_a_flock(workspace, s3, tokens):
    """One machine with SQLite and an S3 store: chunks are staged in S3 all the same, and a
    PATCH holds a flock on ``uploads/<id>.lock`` instead of a row lock."""
    import fcntl
    import os
    import warnings

    from api.main import create_app

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        from starlette.testclient import TestClient

    endpoint, s3client = s3
    settings = workspace.model_copy(
        update={"store_url": f"s3://{BUCKET}/{PREFIX}", "s3_endpoint_url": endpoint}
    )
    assert settings.database_url.startswith("sqlite")
    cap = tokens["capture"]
    name = "frame_02.exr"
    data = FRAMES[name]
    with TestClient(create_app(settings), raise_server_exceptions=False) as client:
        session = create_session(client, cap, make_manifest(FRAMES))
        loc = _create(client, cap, session["id"], name, data)
        assert _patch(client, cap, loc, 0, data[:30_000]).status_code == 204
        assert list(_staged(s3client, loc).values()) == [30_000]
        lock = settings.home / "uploads" / f"{loc.rsplit('/', 1)[1]}.lock"
        fd = os.open(lock, os.O_RDWR | os.O_CREAT)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX)  # as a PATCH in flight holds it
            assert_problem(_patch(client, cap, loc, 30_000, data[30_000:]), 423)
            assert_problem(client.delete(loc, headers=bearer(cap, **TUS)), 423)
        finally:
            os.close(fd)
        r = _patch(client, cap, loc, 30_000, data[30_000:], chunk_checksum(data[30_000:]))
        assert r.status_code == 204, r.text
        assert _frame(client, cap, session["id"], name)["uploaded"]
        digest = hashlib.sha256(data).hexdigest()
        key = f"{PREFIX}/sha256/{digest[:2]}/{digest}"
        assert s3client.get_object(Bucket=BUCKET, Key=key)["Body"].read() == data
        assert _staged(s3client, loc) == {}
        assert not list((settings.home / "uploads").iterdir())
