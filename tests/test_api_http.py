"""The API over real HTTP (uvicorn on a free port) with a standard tus client (tuspy)."""

from __future__ import annotations

import hashlib
import socket
import time
from urllib.parse import urlparse

import httpx
import pytest
from tusclient import client as tus_client
from tusclient.exceptions import TusCommunicationError, TusUploadFailed
from tusclient.uploader import Uploader

from tests.api_fixtures import TUS, bearer, frame_bytes, make_manifest


class Sha256Uploader(Uploader):
    """tuspy sends sha1 checksums by default; ask for the algorithm the server prefers."""

    CHECKSUM_ALGORITHM_PAIR = ("sha256", hashlib.sha256)


def _tus(base: str, token: str) -> tus_client.TusClient:
    return tus_client.TusClient(f"{base}/v1/uploads", headers={"Authorization": f"Bearer {token}"})


def _uploader(tc, path, session_id, *, chunk_size, url=None, cls=Sha256Uploader, checksum=True):
    return cls(
        file_path=str(path),
        client=tc,
        url=url,
        chunk_size=chunk_size,
        upload_checksum=checksum,
        metadata={
            "session_id": session_id,
            "filename": path.name,
            "sha256": _sha(path.read_bytes()),
        },
    )


def _sha(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def _session(http: httpx.Client, token: str, frames: dict[str, bytes], **kw) -> dict:
    r = http.post("/v1/sessions", json=make_manifest(frames, **kw), headers=bearer(token))
    assert r.status_code == 201, r.text
    return r.json()


@pytest.mark.alldb
def test_tuspy_uploads_a_session_and_commit_queues_the_job(
    live_api, tokens, frames, write_frames, enqueued
):
    cap = tokens["capture"]
    with httpx.Client(base_url=live_api, timeout=30) as http:
        assert http.get("/v1/health").json()["status"] == "ok"
        s = _session(http, cap, frames)
        tc = _tus(live_api, cap)
        for i, name in enumerate(frames):
            cls = Sha256Uploader if i % 2 == 0 else Uploader  # both sha256 and tuspy's default sha1
            up = _uploader(tc, write_frames / name, s["id"], chunk_size=64 << 10, cls=cls)
            up.upload()
            assert up.offset == len(frames[name])
        got = http.get(f"/v1/sessions/{s['id']}", headers=bearer(cap)).json()
        assert got["frames_uploaded"] == len(frames)
        r = http.post(f"/v1/sessions/{s['id']}/commit", headers=bearer(cap))
        assert r.status_code == 202 and r.headers["location"] == f"/v1/jobs/{r.json()['id']}"
        job = http.get(r.headers["location"], headers=bearer(cap)).json()
        assert job["kind"] == "measure" and job["state"] == "queued"
        assert enqueued.calls == [(job["id"], "measure")] and enqueued.committed_first == [True]


def test_tuspy_resumes_an_interrupted_upload_from_head(live_api, tokens, tmp_path, workspace):
    cap = tokens["capture"]
    data = frame_bytes(7, 300_000)
    path = tmp_path / "big_frame.exr"
    path.write_bytes(data)
    with httpx.Client(base_url=live_api, timeout=30) as http:
        s = _session(http, cap, {path.name: data})
        tc = _tus(live_api, cap)
        first = _uploader(tc, path, s["id"], chunk_size=50_000)
        first.upload(stop_at=150_000)  # the station stops mid-frame
        assert first.offset == 150_000
        frame = http.get(f"/v1/sessions/{s['id']}", headers=bearer(cap)).json()["frames"][0]
        assert not frame["uploaded"] and frame["upload"]["offset"] == 150_000

        # A new process knows only the URL: the uploader asks HEAD for the offset and goes on.
        second = _uploader(tc, path, s["id"], chunk_size=50_000, url=first.url)
        assert second.offset == 150_000
        second.upload()
        frame = http.get(f"/v1/sessions/{s['id']}", headers=bearer(cap)).json()["frames"][0]
        assert frame["uploaded"] and frame["size"] == len(data)
    digest = _sha(data)
    assert (workspace.home / "store" / "sha256" / digest[:2] / digest).read_bytes() == data


def test_connection_cut_mid_patch_keeps_the_bytes_and_tuspy_resumes(live_api, tokens, tmp_path):
    """The socket closes halfway through a PATCH body: the server keeps what arrived, HEAD
    reports it, and a tus client carries on from there."""
    cap = tokens["capture"]
    data = frame_bytes(3, 400_000)
    path = tmp_path / "cut_frame.exr"
    path.write_bytes(data)
    with httpx.Client(base_url=live_api, timeout=30) as http:
        s = _session(http, cap, {path.name: data})
        tc = _tus(live_api, cap)
        up = _uploader(tc, path, s["id"], chunk_size=len(data), checksum=False)
        up.set_url(up.create_url())
        loc = urlparse(up.url).path

        sent = 123_457
        host, port = urlparse(live_api).hostname, urlparse(live_api).port
        with socket.create_connection((host, port)) as sock:
            head = (
                f"PATCH {loc} HTTP/1.1\r\nHost: {host}:{port}\r\nAuthorization: Bearer {cap}\r\n"
                f"Tus-Resumable: 1.0.0\r\nUpload-Offset: 0\r\nContent-Type: application/offset+octet-stream\r\n"
                f"Content-Length: {len(data)}\r\n\r\n"
            ).encode()
            sock.sendall(head + data[:sent])
            sock.shutdown(socket.SHUT_WR)  # the connection drops mid-body
            time.sleep(0.2)

        offset = None
        for _ in range(100):
            r = http.head(loc, headers=bearer(cap, **TUS))
            offset = int(r.headers["upload-offset"])
            if offset == sent:
                break
            time.sleep(0.05)
        assert offset == sent

        resumed = _uploader(tc, path, s["id"], chunk_size=100_000, url=up.url)
        assert resumed.offset == sent
        resumed.upload()
        frame = http.get(f"/v1/sessions/{s['id']}", headers=bearer(cap)).json()["frames"][0]
        assert frame["uploaded"] and frame["sha256"] == _sha(data)


def test_tuspy_chunk_with_a_bad_checksum_is_refused(live_api, tokens, tmp_path):
    cap = tokens["capture"]
    data = frame_bytes(5, 100_000)
    path = tmp_path / "frame.exr"
    path.write_bytes(data)

    class LyingUploader(Sha256Uploader):
        CHECKSUM_ALGORITHM_PAIR = ("sha256", lambda chunk: hashlib.sha256(chunk + b"tampered"))

    with httpx.Client(base_url=live_api, timeout=30) as http:
        s = _session(http, cap, {path.name: data})
        tc = _tus(live_api, cap)
        bad = _uploader(tc, path, s["id"], chunk_size=40_000, cls=LyingUploader)
        with pytest.raises(TusUploadFailed) as info:
            bad.upload()
        assert info.value.status_code == 460
        assert (
            http.head(urlparse(bad.url).path, headers=bearer(cap, **TUS)).headers["upload-offset"]
            == "0"
        )
        good = _uploader(tc, path, s["id"], chunk_size=40_000, url=bad.url)
        good.upload()
        assert (
            http.get(f"/v1/sessions/{s['id']}", headers=bearer(cap)).json()["frames_uploaded"] == 1
        )


def test_tuspy_upload_of_the_wrong_file_is_refused(live_api, tokens, tmp_path):
    cap = tokens["capture"]
    path = tmp_path / "frame.exr"
    path.write_bytes(b"the real frame")
    with httpx.Client(base_url=live_api, timeout=30) as http:
        s = _session(http, cap, {path.name: b"the real frame"})
        path.write_bytes(b"another frame!")  # same length, other bytes
        up = Sha256Uploader(
            file_path=str(path),
            client=_tus(live_api, cap),
            chunk_size=1 << 20,
            metadata={"session_id": s["id"], "filename": path.name},
        )
        with pytest.raises(TusUploadFailed) as info:
            up.upload()
        assert info.value.status_code == 460
        assert (
            http.get(f"/v1/sessions/{s['id']}", headers=bearer(cap)).json()["frames_uploaded"] == 0
        )
        with pytest.raises(TusCommunicationError):  # the failed upload is gone (410)
            up.get_offset()


def test_errors_over_http_are_problem_json(live_api, tokens):
    with httpx.Client(base_url=live_api, timeout=30) as http:
        r = http.get("/v1/jobs")
        assert r.status_code == 401 and r.headers["www-authenticate"].startswith("Bearer")
        assert r.headers["content-type"] == "application/problem+json"
        r = http.get("/v1/no-such-thing", headers=bearer(tokens["staff"]))
        assert r.status_code == 404 and r.json()["type"] == "urn:microgeo:problem:not-found"
        r = http.put("/v1/jobs", headers=bearer(tokens["staff"]))
        assert r.status_code == 405 and "GET" in r.headers["allow"]
        r = http.post("/v1/tokens", json={"role": "emperor"}, headers=bearer(tokens["admin"]))
        assert r.status_code == 422 and r.json()["errors"][0]["field"] == "role"
        r = http.get("/v1/tokens", headers=bearer(tokens["staff"]))
        assert r.status_code == 403 and r.headers["content-type"] == "application/problem+json"
        big = b"x" * (2 << 20)
        r = http.post(
            "/v1/sessions",
            content=big,
            headers=bearer(tokens["capture"], **{"Content-Type": "application/json"}),
        )
        assert r.status_code == 413 and r.json()["status"] == 413


def test_serve_keeps_idle_connections_longer_than_clients_do(api_server):
    """uvicorn's default closes idle keep-alive connections after 5 s, the same as httpx's
    pool expiry: a request sent as the server closes fails with a read error (seen once in
    100 concurrent uploading sessions). ``microgeo serve`` keeps them 75 s."""
    import http.client
    import time
    from urllib.parse import urlsplit

    u = urlsplit(api_server)
    conn = http.client.HTTPConnection(u.hostname, u.port, timeout=10)
    try:
        conn.request("GET", "/v1/health")
        first = conn.getresponse()
        assert first.status == 200 and first.read()
        sock = conn.sock
        time.sleep(6.5)  # past uvicorn's default 5 s keep-alive
        conn.request("GET", "/v1/health")  # on the same socket: raises if the server closed it
        second = conn.getresponse()
        assert second.status == 200 and second.read()
        assert conn.sock is sock
    finally:
        conn.close()
