"""Every bad input is answered 4xx problem+json, and nothing stored changes; on SQLite and on
PostgreSQL (which refuses NUL characters that SQLite would take)."""

from __future__ import annotations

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


def _bad_requests(sid: str, loc: str) -> list[tuple[str, str, str, dict, int]]:
    """(role, method, path, request kwargs, expected status)."""
    tus = {**TUS, "Upload-Length": "10"}
    return [
        ("capture", "GET", "/v1/sessions?subject=S%001", {}, 422),
        ("staff", "GET", "/v1/jobs?session=a%00b", {}, 422),
        ("staff", "GET", "/v1/jobs?kind=x&nosuch=1", {}, 422),
        ("staff", "GET", "/v1/exemplars?region=elbow", {}, 422),
        ("staff", "GET", "/v1/sessions/..%2F..%2Fetc", {}, 404),
        ("staff", "GET", "/v1/jobs/bad%00id", {}, 422),
        ("admin", "POST", "/v1/tokens", {"json": {"role": "staff", "name": "a\x00b"}}, 422),
        ("admin", "POST", "/v1/webhooks", {"json": {"url": "https://x.example.com/\x00"}}, 422),
        (
            "admin",
            "POST",
            "/v1/webhooks",
            {  # a lone surrogate, as JSON escapes (an encoder would refuse it)
                "content": b'{"url": "https://x.example.com", "secret": "'
                + b"\\ud800" * 20
                + b'"}',
                "headers": {"Content-Type": "application/json"},
            },
            422,
        ),
        (
            "staff",
            "POST",
            "/v1/synthesis",
            {"json": {"scan_id": "a\x00", "exemplars": {"nose": "x"}}},
            422,
        ),
        ("staff", "POST", "/v1/renders", {"json": {"job_id": "a\x00"}}, 422),
        (
            "staff",
            "POST",
            "/v1/scans",
            {
                "data": {"name": "a\x00"},
                "files": {"displacement": ("d.exr", b"x"), "mask": ("m.png", b"y")},
            },
            422,
        ),
        (
            "capture",
            "POST",
            "/v1/uploads",
            {
                "headers": {
                    **tus,
                    "Upload-Metadata": tus_metadata(session_id="a\x00", filename="frame_00.exr"),
                }
            },
            400,
        ),
        (
            "capture",
            "POST",
            "/v1/uploads",
            {
                "headers": {
                    **tus,
                    "Upload-Metadata": tus_metadata(session_id=sid, filename="../../x"),
                }
            },
            400,
        ),
        (
            "capture",
            "POST",
            "/v1/sessions",
            {"json": {**make_manifest({"a.exr": b"1"}), "client_session_id": "x\x00"}},
            422,
        ),
        ("capture", "POST", "/v1/sessions", {"json": {"schema": "microgeo.capture/1"}}, 422),
        ("capture", "POST", f"/v1/sessions/{sid}/commit", {}, 409),
        ("staff", "POST", f"/v1/sessions/{sid}/commit", {}, 403),
        ("capture2", "GET", f"/v1/sessions/{sid}", {}, 404),
        ("capture", "GET", "/v1/tokens", {}, 403),
        ("capture", "GET", "/v1/exemplars", {}, 403),
        ("staff", "POST", "/v1/webhooks", {"json": {"url": "https://x.example.com"}}, 403),
        (
            "capture",
            "PATCH",
            loc,
            {
                "content": b"abc",
                "headers": {**TUS, "Upload-Offset": "5", "Content-Type": OFFSET_STREAM},
            },
            409,
        ),
        (
            "capture",
            "PATCH",
            loc,
            {
                "content": b"abc",
                "headers": {
                    **TUS,
                    "Upload-Offset": "0",
                    "Content-Type": OFFSET_STREAM,
                    "Upload-Checksum": "sha256 " + "A" * 43 + "=",
                },
            },
            460,
        ),
        (
            "capture",
            "PATCH",
            loc,
            {"content": b"abc", "headers": {"Upload-Offset": "0", "Content-Type": OFFSET_STREAM}},
            412,
        ),
        ("capture", "DELETE", loc, {"headers": {"Tus-Resumable": "2.0.0"}}, 412),
        (
            "staff",
            "PATCH",
            loc,
            {
                "content": b"abc",
                "headers": {**TUS, "Upload-Offset": "0", "Content-Type": OFFSET_STREAM},
            },
            403,
        ),
        ("capture", "PUT", "/v1/sessions", {}, 405),
        ("capture", "GET", "/v2/sessions", {}, 404),
    ]


@pytest.mark.alldb
def test_bad_inputs_are_problems_and_change_nothing(client, tokens, frames, snapshot):
    s = create_session(client, tokens["capture"], make_manifest(frames))
    r = client.post(
        "/v1/uploads",
        headers=bearer(
            tokens["capture"],
            **TUS,
            **{
                "Upload-Length": "3000",
                "Upload-Metadata": tus_metadata(session_id=s["id"], filename="frame_00.exr"),
            },
        ),
    )
    loc = r.headers["location"]
    before = snapshot()
    for role, method, path, kwargs, status in _bad_requests(s["id"], loc):
        headers = bearer(tokens[role], **kwargs.pop("headers", {}))
        r = client.request(method, path, headers=headers, **kwargs)
        assert r.status_code < 500, (method, path, r.text)
        assert_problem(r, status)
        assert snapshot() == before, (method, path)
