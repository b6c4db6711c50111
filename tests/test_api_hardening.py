"""Hostile input at the API (issue 12, its API part): what a request without a valid token, a
small file claiming a huge image, an implausible number or a malformed cursor costs the server,
and what the answers tell.

Where the point is the server's own behaviour (what it reads off the socket, writes, holds in
memory), the requests go over real HTTP to a ``microgeo serve`` process (``ApiServer``), whose
``/proc/<pid>/io`` (``rchar``: bytes read by any read call, the socket's included; ``wchar``:
bytes written, temporary files included) and ``/proc/<pid>/status`` (``VmHWM``: peak resident
memory) are sampled before and after. Elsewhere the in-process ``TestClient`` is enough.
"""

from __future__ import annotations

import base64
import json
import logging
import math
import os
import socket
import struct
import time
import zlib
from pathlib import Path
from urllib.parse import urlsplit

import httpx
import numpy as np
import pytest

from tests.api_fixtures import TUS, assert_problem, bearer, make_manifest
from tests.conftest import ApiServer, png_bomb

MiB = 1 << 20


# --------------------------------------------------------------------------- helpers
def _proc(pid: int) -> dict[str, int]:
    """rchar/wchar (bytes) and VmRSS/VmHWM (bytes) of a process."""
    out: dict[str, int] = {}
    for line in Path(f"/proc/{pid}/io").read_text().splitlines():
        key, _, value = line.partition(":")
        out[key] = int(value)
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        key, _, value = line.partition(":")
        if key in ("VmRSS", "VmHWM"):
            out[key] = int(value.split()[0]) * 1024
    return out


def _delta(before: dict[str, int], after: dict[str, int]) -> dict[str, int]:
    return {k: after[k] - before[k] for k in ("rchar", "wchar", "VmHWM")}


def _du(folder: Path) -> int:
    return sum(p.stat().st_size for p in folder.rglob("*") if p.is_file())


def _scan_files(folder: Path, size: int = 64, *, pitch: float | None = 250.0) -> tuple[Path, Path]:
    """A displacement EXR (with ``pitch`` as its attribute, or none) and a region mask."""
    from services.imageio import write_exr, write_mask_png

    folder.mkdir(parents=True, exist_ok=True)
    px = np.random.default_rng(0).normal(size=(size, size)).astype(np.float32)
    disp = folder / "meso.exr"
    if pitch is not None:
        write_exr(disp, px, kind="displacement", pixel_size_um=pitch, units="um")
    else:  # an EXR without microgeo:pixel_size_um (write_exr insists on one for maps)
        import OpenImageIO as oiio

        spec = oiio.ImageSpec(size, size, 1, oiio.FLOAT)
        spec.channelnames = ("Y",)
        spec.attribute("compression", "zip")
        spec.attribute("microgeo:kind", "displacement")
        out = oiio.ImageOutput.create(str(disp))
        assert out.open(str(disp), spec)
        assert out.write_image(px[:, :, None])
        out.close()
    labels = np.zeros((size, size), np.uint8)
    labels[:, size // 2 :] = 1
    mask = write_mask_png(folder / "mask.png", labels)
    return disp, mask


def _scan_post(disp: Path, mask: Path, **data) -> dict:
    return {
        "data": {"name": "face", **data},
        "files": {
            "displacement": (disp.name, disp.read_bytes()),
            "mask": (mask.name, mask.read_bytes()),
        },
    }


class _Stream:
    """A request body of ``total`` zero bytes, given ``block`` at a time; ``taken`` counts what
    the HTTP client took (an upper bound on what reached the server: the rest was never sent)."""

    def __init__(self, total: int, block: int = 64 << 10):
        self.total, self.block, self.taken = total, block, 0

    def __iter__(self):
        chunk = b"\0" * self.block
        while self.taken < self.total:
            n = min(self.block, self.total - self.taken)
            self.taken += n
            yield chunk[:n]


def _raw_request(url: str, head: str, body: bytes = b"") -> socket.socket:
    """Open a connection and send a request head (and the first bytes of its body)."""
    u = urlsplit(url)
    sock = socket.create_connection((u.hostname, u.port), timeout=20)
    sock.sendall(head.encode("latin-1") + b"\r\n" + body)
    return sock


def _read_status(sock: socket.socket, timeout: float = 20) -> tuple[int, str]:
    """The status and the head of the answer on ``sock`` (which then is closed)."""
    sock.settimeout(timeout)
    data = b""
    try:
        while b"\r\n\r\n" not in data:
            part = sock.recv(65536)
            if not part:
                break
            data += part
    finally:
        sock.close()
    head = data.split(b"\r\n\r\n", 1)[0].decode("latin-1")
    return int(head.split(" ", 2)[1]), head


def _exemplar(settings) -> str:
    from services.db.models import Exemplar, Subject
    from services.db.session import session_scope

    with session_scope(settings.database_url) as db:
        if db.get(Subject, "S1") is None:
            db.add(Subject(id="S1"))
            db.flush()
        ex = Exemplar(
            subject_id="S1",
            region="forehead",
            pixel_size_um=7.0,
            width=64,
            height=64,
            brdf={},
            report={},
            maps={},
        )
        db.add(ex)
        db.flush()
        return ex.id


@pytest.fixture
def server_tmp(tmp_path, monkeypatch) -> Path:
    """The TMPDIR of the API process started by the test (where multipart parts spool)."""
    folder = tmp_path / "server-tmp"
    folder.mkdir()
    monkeypatch.setenv("TMPDIR", str(folder))
    return folder


@pytest.fixture
def server(workspace, server_tmp):
    srv = ApiServer(workspace)
    yield srv
    srv.stop()


# --------------------------------------------------------------------------- 1. the body gate
def test_no_token_or_wrong_role_is_refused_before_the_body_is_read(
    server, server_tmp, workspace, tokens
):
    """A 300 MiB multipart scan with no token (issue 12: ~297 MiB of temp files, then 401)
    is answered 401 having written nothing but its log line; an unknown token the same; a
    capture token 403 on the scans route, a staff token 403 on a tus PATCH. The client could
    send only a few MiB (socket buffers) before the server closed the connection. A small
    body with a valid token is read and spooled, which shows that ``wchar`` sees such writes
    (``rchar`` counts file reads, the spooled parts', not the socket's)."""
    pid = server.proc.pid
    big = 300 * MiB
    multipart = {"Content-Type": "multipart/form-data; boundary=xyz", "Content-Length": str(big)}
    with httpx.Client(base_url=server.url, timeout=60) as http:
        assert http.get("/v1/health").status_code == 200
        # The control: 8 MiB with a staff token is received, spooled and copied (422: junk).
        before = _proc(pid)
        r = http.post(
            "/v1/scans",
            headers=bearer(tokens["staff"]),
            data={"name": "x"},
            files={"displacement": ("d.exr", os.urandom(8 * MiB)), "mask": ("m.png", b"x")},
        )
        assert_problem(r, 422)
        control = _delta(before, _proc(pid))
        assert control["rchar"] >= 8 * MiB and control["wchar"] >= 8 * MiB, control

        cases = [
            ("POST", "/v1/scans", {}, 401),
            ("POST", "/v1/scans", bearer("mg_" + "x" * 43), 401),
            ("POST", "/v1/scans", bearer(tokens["capture"]), 403),
            ("PATCH", "/v1/uploads/whatever", {**TUS}, 401),
            ("PATCH", "/v1/uploads/whatever", bearer(tokens["staff"], **TUS), 403),
        ]
        measured = []
        for method, path, headers, status in cases:
            before = _proc(pid)
            t0 = time.monotonic()
            stream = _Stream(big)
            r = http.request(method, path, content=stream, headers={**multipart, **headers})
            seconds = time.monotonic() - t0
            d = _delta(before, _proc(pid))
            measured.append((method, path, status, d, stream.taken, round(seconds, 3)))
            body = assert_problem(r, status)
            assert body["request_id"] == r.headers["x-request-id"]
            if status == 401:
                assert r.headers["www-authenticate"].startswith("Bearer")
            if path.startswith("/v1/uploads"):
                assert r.headers["tus-resumable"] == "1.0.0"
            # Of the 300 MiB, the client got a few MiB into the sockets' buffers before the
            # server closed; the server wrote its log line, read no file, held no more memory.
            assert stream.taken < 32 * MiB, (method, path, stream.taken)
            assert d["rchar"] < 64 << 10 and d["wchar"] < 16 << 10, (method, path, d)
            assert d["VmHWM"] < 16 * MiB, (method, path, d)
        print("\ncontrol (8 MiB, staff):", control)
        for row in measured:
            print("refused:", row)
    assert _du(server_tmp) == 0
    assert not any((workspace.home / "tmp").iterdir())


def test_every_operation_checks_token_and_role_before_its_body(api_app, tokens):
    """For every operation of the OpenAPI document: a body with no token answers 401 and one
    with a role the operation refuses 403, with not one byte of the body received (counted at
    the application's ``receive``)."""
    from starlette.testclient import TestClient

    received = [0]

    async def counting(scope, receive, send):
        async def counted():
            message = await receive()
            if message["type"] == "http.request":
                received[0] += len(message.get("body", b""))
            return message

        await api_app(scope, counted, send)

    policies = api_app.state.route_policies
    doc = api_app.openapi()
    checked = 0
    with TestClient(counting, raise_server_exceptions=False) as client:
        for template, item in doc["paths"].items():
            path = template.replace("{", "").replace("}", "")  # /v1/jobs/job_id: no such row
            for method, op in item.items():
                if method.upper() == "HEAD":
                    continue
                policy = policies[op["operationId"]]
                body = {"content": b'{"x": "' + b"y" * 4096 + b'"}'}
                json_type = {"Content-Type": "application/json", **TUS}
                if policy.roles is None:  # /v1/health
                    continue
                received[0] = 0
                r = client.request(method.upper(), path, headers=json_type, **body)
                assert_problem(r, 401)
                assert received[0] == 0, (method, template)
                refused = sorted({"capture", "staff", "admin"} - {x.value for x in policy.roles})
                if refused:
                    r = client.request(
                        method.upper(),
                        path,
                        headers={**json_type, **bearer(tokens[refused[0]])},
                        **body,
                    )
                    assert_problem(r, 403)
                    assert received[0] == 0, (method, template, refused[0])
                checked += 1
    assert checked >= 30


def test_limits_per_route_and_concurrent_large_bodies_per_token(server, workspace, tokens):
    """Content-Length above the route's limit answers 413 before the body (only the head is
    sent here); a token may have ``max_large_bodies_per_token`` (4) large bodies in flight: the
    fifth answers 429 with Retry-After, another token's is taken, and once one ends the first
    token is taken again."""
    staff, cap = tokens["staff"], tokens["capture"]

    def head(method: str, path: str, token: str | None, length: int, extra: str = "") -> str:
        auth = f"Authorization: Bearer {token}\r\n" if token else ""
        return (
            f"{method} {path} HTTP/1.1\r\nHost: x\r\n{auth}Content-Length: {length}\r\n"
            f"Content-Type: multipart/form-data; boundary=xyz\r\n{extra}"
        )

    # 413 from the head alone: scans above max_scan_bytes (1 GiB), a tus PATCH above
    # max_chunk_bytes (64 MiB), a JSON route above max_json_bytes (1 MiB).
    for method, path, token, length, extra in (
        ("POST", "/v1/scans", staff, (1 << 30) + 1, ""),
        ("PATCH", "/v1/uploads/x", cap, (64 * MiB) + 1, "Tus-Resumable: 1.0.0\r\n"),
        ("POST", "/v1/synthesis", staff, MiB + 1, ""),
        ("POST", "/v1/sessions", cap, MiB + 1, ""),
    ):
        status, answer = _read_status(_raw_request(server.url, head(method, path, token, length, extra)))
        assert status == 413, (path, answer)
    # Without a token, the same heads answer 401: the token is checked first.
    status, _ = _read_status(_raw_request(server.url, head("POST", "/v1/scans", None, 1 << 31)))
    assert status == 401

    # Four large scan bodies in flight (the head and the start of a file part sent, the rest
    # pending: the server waits for it), then a fifth.
    part = (
        b'--xyz\r\nContent-Disposition: form-data; name="displacement"; filename="d.exr"\r\n'
        b"Content-Type: application/octet-stream\r\n\r\n" + b"\0" * 1024
    )
    held = [
        _raw_request(server.url, head("POST", "/v1/scans", staff, 10 * MiB), part)
        for _ in range(4)
    ]
    time.sleep(1.0)  # let the server take all four
    status, answer = _read_status(
        _raw_request(server.url, head("POST", "/v1/scans", staff, 10 * MiB), part)
    )
    assert status == 429 and "retry-after: 5" in answer.lower(), answer
    # A small body is not a large one; another token's large body is taken.
    r = httpx.post(
        f"{server.url}/v1/scans", headers=bearer(staff), data={"name": "x"}, timeout=30
    )
    assert r.status_code == 422, r.text
    other = _raw_request(server.url, head("POST", "/v1/scans", tokens["admin"], 10 * MiB), part)
    other.settimeout(1.0)
    with pytest.raises(TimeoutError):  # taken: the server waits for the rest of its body
        other.recv(1)
    other.close()
    # One of the four ends: the token may send a large body again.
    held.pop().close()
    time.sleep(1.0)
    sock = _raw_request(server.url, head("POST", "/v1/scans", staff, 2 * MiB))
    sock.sendall(b"\0" * (2 * MiB))
    status, answer = _read_status(sock)
    assert status in (400, 422), answer  # parsed (junk), not 429
    for s in held:
        s.close()


def test_a_chunked_body_is_counted_against_the_limit(client, api_app, tokens):
    """Without Content-Length the body is counted while it is received: 413 past the limit."""
    api_app.state.settings.max_json_bytes = 4096

    def chunks():
        yield b'{"role": "staff", "name": "'
        for _ in range(10):
            yield b"x" * 1024
        yield b'"}'

    r = client.post(
        "/v1/tokens",
        content=chunks(),
        headers=bearer(tokens["admin"], **{"Content-Type": "application/json"}),
    )
    assert_problem(r, 413)


# --------------------------------------------------------------------------- 2. images
def test_scan_image_bombs_are_refused_from_their_header(server, workspace, tokens, tmp_path, snapshot):
    """A 20000^2 PNG of a few hundred KB (1.6 GB as float, 400 MB as uint8) posted as a scan's
    mask, or as its displacement, answers 422 naming the file and the limit (max_scan_pixels,
    8192^2), and the API's peak memory does not move."""
    bomb = tmp_path / "bomb.png"
    png_bomb(bomb, 20000, 20000)
    assert bomb.stat().st_size < MiB
    disp, mask = _scan_files(tmp_path / "ok")
    pid = server.proc.pid
    staff = bearer(tokens["staff"])
    with httpx.Client(base_url=server.url, timeout=60, headers=staff) as http:
        # Warm up: a valid scan, so that everything the route imports is loaded.
        assert http.post("/v1/scans", **_scan_post(disp, mask)).status_code == 201
        before, rows = _proc(pid), snapshot()
        limit = 8192 * 8192
        for field in ("mask", "displacement"):
            files = {"displacement": (disp.name, disp.read_bytes()), "mask": (mask.name, mask.read_bytes())}
            files[field] = ("bomb.png", bomb.read_bytes())
            r = http.post("/v1/scans", data={"name": "bomb"}, files=files)
            body = assert_problem(r, 422, contains=f"{field} (bomb.png)")
            assert "20000 x 20000 pixels" in body["detail"] and str(limit) in body["detail"]
            assert "max_scan_pixels" in body["detail"]
            assert body["errors"][0]["field"] == field and body["errors"][0]["limit"] == limit
        grown = _delta(before, _proc(pid))
        print(f"\nbomb: VmHWM grew {grown['VmHWM'] / MiB:.1f} MiB (idle peak "
              f"{before['VmHWM'] / MiB:.0f} MiB; decoded: 381 MiB uint8, 1526 MiB float)")
        assert grown["VmHWM"] < 32 * MiB, grown
        assert snapshot() == rows
    assert not any((workspace.home / "tmp").iterdir())


def test_oiio_size_refusals_name_the_api_limit_not_the_servers(client, tokens, tmp_path):
    """A header too large for OpenImageIO's own guard (limits:imagesize_MB) is answered with
    the image's size and this API's limit, not OpenImageIO's advice to raise its attribute."""
    bomb = tmp_path / "huge.png"
    z = zlib.compressobj(9)
    idat = z.compress(b"\0" * 16) + z.flush()

    def chunk(tag: bytes, data: bytes) -> bytes:
        return struct.pack(">I", len(data)) + tag + data + struct.pack(">I", zlib.crc32(tag + data))

    ihdr = struct.pack(">IIBBBBB", 200000, 200000, 8, 0, 0, 0, 0)
    bomb.write_bytes(b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr) + chunk(b"IDAT", idat) + chunk(b"IEND", b""))
    disp, _ = _scan_files(tmp_path / "ok")
    r = client.post(
        "/v1/scans",
        headers=bearer(tokens["staff"]),
        data={"name": "x"},
        files={"displacement": ("d.exr", disp.read_bytes()), "mask": ("huge.png", bomb.read_bytes())},
    )
    assert_problem(r, 422, contains="mask (huge.png): is 200000 x 200000 pixels")
    assert "limits:" not in r.text and "MB" not in r.text


# --------------------------------------------------------------------------- 3. numbers
def test_scan_pitch_is_checked_against_the_synthesis_range(client, tokens, tmp_path, workspace):
    """The EXR attribute (1e30) and the form field (1e-300) outside SCAN_PITCH_RANGE_UM answer
    422 naming the field and the range; a form pitch goes into the stored displacement."""
    from services.exr_tiles import image_info
    from services.synthesis.face.inputs import SCAN_PITCH_RANGE_UM

    staff = bearer(tokens["staff"])
    lo, hi = SCAN_PITCH_RANGE_UM
    disp, mask = _scan_files(tmp_path / "huge-pitch", pitch=1e30)
    body = assert_problem(client.post("/v1/scans", headers=staff, **_scan_post(disp, mask)), 422)
    assert body["errors"][0]["field"] == "displacement"
    assert f"expected {lo:g} to {hi:g}" in body["detail"] and "1e+30" in body["detail"]
    disp, mask = _scan_files(tmp_path / "ok")
    for value in ("1e-300", "4.9", "2001", "nan", "inf"):
        r = client.post("/v1/scans", headers=staff, **_scan_post(disp, mask, pixel_size_um=value))
        body = assert_problem(r, 422)
        assert body["errors"][0]["field"].endswith("pixel_size_um"), body

    def stored_pitch(scan: dict) -> float:
        art = client.get(f"/v1/artifacts/{scan['maps']['displacement']}", headers=staff).json()
        path = tmp_path / f"{scan['id']}.exr"
        path.write_bytes(client.get(art["content_url"], headers=staff).content)
        return image_info(path)["pixel_size_um"]

    bare, mask = _scan_files(tmp_path / "bare", pitch=None)
    r = client.post("/v1/scans", headers=staff, **_scan_post(bare, mask))
    assert_problem(r, 422, contains="pixel_size_um")  # no pitch at all
    r = client.post("/v1/scans", headers=staff, **_scan_post(bare, mask, pixel_size_um="300"))
    assert r.status_code == 201, r.text
    assert r.json()["pixel_size_um"] == 300.0 and stored_pitch(r.json()) == 300.0
    r = client.post("/v1/scans", headers=staff, **_scan_post(disp, mask, pixel_size_um="120"))
    assert r.status_code == 201 and stored_pitch(r.json()) == 120.0  # the form's replaces 250
    r = client.post("/v1/scans", headers=staff, **_scan_post(disp, mask))
    assert r.status_code == 201 and stored_pitch(r.json()) == 250.0


def test_render_light_is_finite_and_normalized(client, tokens, workspace):
    staff = bearer(tokens["staff"])
    ex = _exemplar(workspace)
    r = client.post("/v1/renders", headers=staff, json={"exemplar_id": ex, "light": [1e308] * 3})
    assert r.status_code == 202, r.text
    light = r.json()["params"]["light"]
    assert all(math.isclose(x, 1 / math.sqrt(3)) for x in light)
    for bad in ([0, 0, 0], [1e-9, 0, 0], [1e308, -1e308, "x"]):
        r = client.post("/v1/renders", headers=staff, json={"exemplar_id": ex, "light": bad})
        assert_problem(r, 422)


@pytest.mark.parametrize("number", ["NaN", "Infinity", "-Infinity", "1e400", "-1e999"])
def test_json_bodies_refuse_nan_and_infinity(client, tokens, workspace, snapshot, number):
    """Starlette's json takes NaN and Infinity (and makes 1e400 inf); the API answers 422 and
    stores nothing (a manifest was stored as invalid JSON)."""
    before = snapshot()
    m = json.dumps(make_manifest({"a.exr": b"1"})).replace('"pixel_size_um": 7.0', f'"pixel_size_um": {number}')
    assert number in m
    r = client.post(
        "/v1/sessions",
        content=m,
        headers=bearer(tokens["capture"], **{"Content-Type": "application/json"}),
    )
    body = assert_problem(r, 422)
    assert body["errors"][0]["type"] == "json_invalid", body
    r = client.post(
        "/v1/renders",
        content=f'{{"exemplar_id": "x", "light": [{number}, 0, 1]}}',
        headers=bearer(tokens["staff"], **{"Content-Type": "application/json"}),
    )
    assert_problem(r, 422)
    assert snapshot() == before


def test_lists_and_error_lists_are_capped(client, tokens, snapshot):
    """200k lights (issue 12: a 10.7 MB 422) are refused from the list's length alone, with one
    error; 1000 bad lights (under max_list_items) give a 422 with 50 errors and the count."""
    cap = bearer(tokens["capture"], **{"Content-Type": "application/json"})
    before = snapshot()
    m = make_manifest({"a.exr": b"1"})
    m["rig"]["lights"] = [{}] * 200_000
    raw = json.dumps(m)
    assert len(raw) < MiB
    r = client.post("/v1/sessions", content=raw, headers=cap)
    body = assert_problem(r, 422, contains="rig.lights")
    assert "200000 items" in body["detail"] and "1024" in body["detail"]
    assert len(r.content) < 4096, len(r.content)
    m["rig"]["lights"] = [{"id": i} for i in range(1000)]
    r = client.post("/v1/sessions", content=json.dumps(m), headers=cap)
    body = assert_problem(r, 422)
    assert len(body["errors"]) == 50 and body["errors_total"] >= 1000, body.get("errors_total")
    assert len(r.content) < 32 << 10, len(r.content)
    print(f"\n200k lights: {len(raw)} bytes in, 422 of {len(r.content)} bytes out")
    assert snapshot() == before


# --------------------------------------------------------------------------- 4. cursors
@pytest.mark.parametrize(
    "stamp", ["0001-01-01T00:00:00+14:00", "9999-12-31T23:59:59-14:00"]
)
def test_out_of_range_cursor_is_400_on_every_list(client, tokens, stamp):
    cursor = base64.urlsafe_b64encode(json.dumps([stamp, "x"]).encode()).decode().rstrip("=")
    nul = base64.urlsafe_b64encode(json.dumps(["2026-01-01T00:00:00+00:00", "a\x00"]).encode())
    for path in ("/v1/sessions", "/v1/jobs", "/v1/exemplars", "/v1/scans", "/v1/tokens", "/v1/webhooks"):
        for c in (cursor, nul.decode().rstrip("=")):
            r = client.get(path, params={"cursor": c}, headers=bearer(tokens["admin"]))
            assert_problem(r, 400, contains="cursor")


# --------------------------------------------------------------------------- 5. what users read
def test_problems_carry_a_request_id_and_no_server_paths(client, api_app, tokens, tmp_path, workspace, caplog):
    caplog.set_level(logging.INFO, logger="microgeo.api")
    r = client.get("/v1/jobs")
    body = assert_problem(r, 401)
    assert body["request_id"] == r.headers["x-request-id"] and len(body["request_id"]) == 32
    r = client.get("/v1/jobs", headers={"X-Request-ID": "agent-7.42"})
    assert r.json()["request_id"] == "agent-7.42" == r.headers["x-request-id"]
    r = client.get("/v1/jobs", headers={"X-Request-ID": "<script>" * 3})
    assert r.json()["request_id"] != "<script>" * 3
    assert client.get("/v1/health").headers["x-request-id"]

    # An unreadable displacement: OpenImageIO names the server's temporary file in full.
    _, mask = _scan_files(tmp_path / "m")
    r = client.post(
        "/v1/scans",
        headers=bearer(tokens["staff"]),
        data={"name": "x"},
        files={"displacement": ("d.exr", b"not an exr at all"), "mask": ("m.png", mask.read_bytes())},
    )
    body = assert_problem(r, 422, contains="displacement (d.exr)")
    assert str(workspace.home) not in r.text and "/tmp" not in r.text
    assert "displacement.exr" in body["detail"]
    logged = [rec.getMessage() for rec in caplog.records if body["request_id"] in rec.getMessage()]
    assert any(str(workspace.home) in line for line in logged), logged

    # An unhandled error: no traceback or path in the answer, all of it in the log.
    def boom():
        raise RuntimeError(f"{workspace.home}/work/secret/inputs.npz is gone")

    api_app.add_api_route("/v1/boom", boom, include_in_schema=False)
    r = client.get("/v1/boom", headers=bearer(tokens["staff"]))
    body = assert_problem(r, 500)
    assert str(workspace.home) not in r.text and "Traceback" not in r.text
    assert body["request_id"] in body["detail"]
    errors = [rec for rec in caplog.records if rec.levelno >= logging.ERROR]
    assert any(body["request_id"] in rec.getMessage() and rec.exc_info for rec in errors)


def test_job_errors_and_logs_are_answered_without_paths_or_tracebacks(client, tokens, workspace):
    from services.db.models import Job, JobState
    from services.db.session import session_scope

    where = f"{workspace.home}/work/synthesis-inputs/abc/scan/displacement.exr"
    trace = (
        "Traceback (most recent call last):\n"
        '  File "/srv/microgeo/workers/jobs.py", line 10, in run\n'
        "    body()\n"
        f"MemoryError: reading {where}"
    )
    with session_scope(workspace.database_url) as db:
        job = Job(kind="render", queue="render", state=JobState.failed, error=trace,
                  log=f"reading {where}\n{trace}\ndone\n", params={})
        db.add(job)
        db.flush()
        job_id = job.id
    r = client.get(f"/v1/jobs/{job_id}", headers=bearer(tokens["staff"]))
    error = r.json()["error"]
    assert "/srv" not in error and str(workspace.home) not in error and "File " not in error
    assert "MemoryError: reading displacement.exr" in error
    log = client.get(f"/v1/jobs/{job_id}/logs", headers=bearer(tokens["staff"])).text
    assert str(workspace.home) not in log and "/srv" not in log
    assert "reading displacement.exr" in log and "done" in log


# --------------------------------------------------------------------------- 6. headers, /docs
def test_security_headers_and_attachments(client, tokens, workspace):
    from api.middleware import API_CSP
    from services.db.models import Artifact
    from services.db.session import session_scope
    from services.storage import open_store

    r = client.get("/v1/health")
    assert r.headers["x-content-type-options"] == "nosniff"
    assert r.headers["content-security-policy"] == API_CSP
    r = client.get("/v1/jobs")
    assert r.headers["x-content-type-options"] == "nosniff" and "default-src 'none'" in r.headers[
        "content-security-policy"
    ]
    assert "script-src 'self'" in client.get("/").headers["content-security-policy"]  # the dashboard's own

    store = open_store(workspace.store_url)
    ids = {}
    with session_scope(workspace.database_url) as db:
        for name, ctype in (
            ("preview.png", "image/png"),
            ("x.html", "text/html"),
            ("x.svg", "image/svg+xml"),
            ("report.json", "application/json"),
        ):
            key, size = store.put_bytes(f"<html>{name}</html>".encode())
            art = Artifact(name=name, kind="preview", key=key, size=size, content_type=ctype)
            db.add(art)
            db.flush()
            ids[name] = art.id
    staff = bearer(tokens["staff"])
    for name, disposition in (
        ("preview.png", "inline"),
        ("x.html", "attachment"),
        ("x.svg", "attachment"),
        ("report.json", "attachment"),
    ):
        r = client.get(f"/v1/artifacts/{ids[name]}/content", headers=staff)
        assert r.status_code == 200
        assert r.headers["content-disposition"] == f'{disposition}; filename="{name}"'
        assert r.headers["x-content-type-options"] == "nosniff"
        assert r.headers["content-security-policy"] == API_CSP


def test_docs_are_served_from_the_installed_package(client, workspace):
    from api.docs_ui import DOCS_CSP, swagger_ui_dir
    from api.main import create_app
    from services.settings import Settings

    r = client.get("/docs")
    assert r.status_code == 200 and r.headers["content-security-policy"] == DOCS_CSP
    assert "http" not in r.text and "cdn" not in r.text.lower() and "<script>" not in r.text
    folder = swagger_ui_dir()
    assert folder is not None
    r = client.get("/docs/assets/swagger-ui-bundle.js")
    assert r.status_code == 200 and r.content == (folder / "swagger-ui-bundle.js").read_bytes()
    assert r.headers["x-content-type-options"] == "nosniff"
    assert client.get("/docs/init.js").text.count("SwaggerUIBundle(") == 1
    assert client.get("/docs/assets/swagger-editor.js").status_code == 404
    assert client.get("/docs/assets/..%2F__init__.py").status_code == 404
    off = create_app(Settings(home=workspace.home, database_url=workspace.database_url, api_docs=False))
    from starlette.testclient import TestClient

    with TestClient(off) as c:
        assert c.get("/docs").status_code == 404
        assert c.get("/openapi.json").status_code == 200


def test_docs_render_in_a_browser_under_their_csp(live_api):
    """Swagger UI from the package renders the OpenAPI 3.1 document under DOCS_CSP: no CSP
    violation, no script error, no request to another origin."""
    sync_api = pytest.importorskip("playwright.sync_api", reason="Python Playwright is not installed")
    chromium = Path("/usr/bin/chromium")
    if not chromium.exists():
        pytest.skip("Debian's chromium is not installed at /usr/bin/chromium")
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        pw = sync_api.sync_playwright().start()
    try:
        browser = pw.chromium.launch(
            executable_path=str(chromium),
            headless=True,
            args=["--no-sandbox", "--disable-gpu", "--disable-background-networking"],
        )
        page = browser.new_page()
        errors, elsewhere = [], []
        page.on("pageerror", lambda exc: errors.append(str(exc)))
        page.on(
            "request",
            lambda req: None if req.url.startswith(live_api) or req.url.startswith("data:") else elsewhere.append(req.url),
        )
        page.add_init_script(
            "document.addEventListener('securitypolicyviolation', (e) => "
            "{(window.__csp = window.__csp || []).push(e.violatedDirective + ' ' + e.blockedURI)});"
        )
        page.goto(f"{live_api}/docs")
        page.wait_for_selector("#operations-sessions-create_session", timeout=20000)
        assert page.locator(".opblock").count() >= 30
        page.click("#operations-sessions-create_session .opblock-summary")  # body schema
        page.wait_for_selector("#operations-sessions-create_session .opblock-body", timeout=10000)
        page.click("#operations-scans-create_scan .opblock-summary")  # multipart form
        page.wait_for_selector("#operations-scans-create_scan .opblock-body", timeout=10000)
        csp = page.evaluate("window.__csp || []")
        browser.close()
    finally:
        pw.stop()
    assert not errors, errors
    assert not csp, csp
    assert not elsewhere, elsewhere


# --------------------------------------------------------------------------- 7. uploads, forms
def test_refused_uploads_write_nothing(client, tokens, snapshot):
    """A zero-length upload of a non-empty frame answers 460 before a row is written (it left a
    failed upload behind); metadata keys and values with control characters answer 400."""
    from tests.api_fixtures import create_session, tus_metadata

    cap = tokens["capture"]
    s = create_session(client, cap, make_manifest({"a.exr": b"123", "empty.exr": b""}))
    before = snapshot()

    def create(length: int, meta: str):
        return client.post(
            "/v1/uploads",
            headers=bearer(cap, **TUS, **{"Upload-Length": str(length), "Upload-Metadata": meta}),
        )

    meta = tus_metadata(session_id=s["id"], filename="a.exr")
    assert_problem(create(0, meta), 460)
    ok = tus_metadata(session_id=s["id"], filename="a.exr")
    b64 = base64.b64encode(b"x").decode()
    for bad in (ok + f",ke\x01y {b64}", ok + f",k\x7f {b64}", ok + ",note " + base64.b64encode(b"a\nb").decode()):
        assert_problem(create(3, bad), 400)
    assert snapshot() == before
    r = create(0, tus_metadata(session_id=s["id"], filename="empty.exr"))  # the empty frame
    assert r.status_code == 201, r.text


def test_scan_multipart_takes_at_most_its_files(client, tokens, tmp_path):
    import inspect

    from fastapi import APIRouter

    from api.routers.scans import _FORM_LIMITS

    if "form_limits" not in inspect.signature(APIRouter.post).parameters:
        pytest.skip("this FastAPI has no per-route form limits")
    assert _FORM_LIMITS["form_limits"]["max_files"] == 3
    disp, mask = _scan_files(tmp_path / "f")
    files = [
        ("displacement", ("d.exr", disp.read_bytes())),
        ("mask", ("m.png", mask.read_bytes())),
        *[("extra", (f"x{i}.bin", b"x" * 10)) for i in range(4)],
    ]
    r = client.post("/v1/scans", headers=bearer(tokens["staff"]), data={"name": "x"}, files=files)
    assert_problem(r, 400)
