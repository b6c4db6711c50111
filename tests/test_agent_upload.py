"""The agent's uploader against the real API over HTTP: connection cuts mid-frame, the agent
killed and restarted, the server restarted, 5xx answers; every frame arrives intact exactly
once. The end-to-end test (capture --simulated, push, measured by a real worker) is last."""

from __future__ import annotations

import os
import random
import shutil
import signal
import socket
import sqlite3
import subprocess
import sys
import threading
import time
from pathlib import Path

import httpx
import pytest

from capture_agent.agent import Agent
from capture_agent.config import AgentSettings
from capture_agent.spool import FrameState, Spool, SpoolState
from capture_agent.uploader import RetryPolicy, Uploader

REPO = Path(__file__).resolve().parents[1]
CHUNK = 16 * 1024


# -- a TCP proxy we control ----------------------------------------------------------------------
class Proxy:
    """Forwards 127.0.0.1:port to the API; can cut connections after N client bytes, throttle
    the client's bytes, and refuse connections."""

    def __init__(self, upstream_port: int):
        self.upstream_port = upstream_port
        self.sock = socket.socket()
        self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.listen(64)
        self.port = self.sock.getsockname()[1]
        self.url = f"http://127.0.0.1:{self.port}"
        self.lock = threading.Lock()
        self.cut_at: list[int] = []
        self.rate: float | None = None
        self.sent = 0
        self.cuts = 0
        self.closed = False
        self._conns: list[socket.socket] = []
        threading.Thread(target=self._accept, daemon=True).start()

    def _accept(self) -> None:
        while not self.closed:
            try:
                client, _ = self.sock.accept()
            except OSError:
                return
            try:
                upstream = socket.create_connection(("127.0.0.1", self.upstream_port), timeout=5)
                upstream.settimeout(None)
            except OSError:
                _abort(client)
                continue
            with self.lock:
                self._conns += [client, upstream]
            threading.Thread(target=self._pump, args=(client, upstream, True), daemon=True).start()
            threading.Thread(target=self._pump, args=(upstream, client, False), daemon=True).start()

    def _pump(self, src: socket.socket, dst: socket.socket, counted: bool) -> None:
        try:
            while True:
                data = src.recv(4096)
                if not data:
                    break
                if counted:
                    with self.lock:
                        cut = self.cut_at[0] if self.cut_at else None
                        if cut is not None and self.sent + len(data) >= cut:
                            self.cut_at.pop(0)
                            keep = max(0, cut - self.sent)
                            self.sent += keep
                            self.cuts += 1
                        else:
                            keep = None
                            self.sent += len(data)
                    if keep is not None:
                        dst.sendall(data[:keep])
                        _abort(src)
                        _abort(dst)
                        return
                    if self.rate:
                        time.sleep(len(data) / self.rate)
                dst.sendall(data)
        except OSError:
            pass
        try:
            dst.shutdown(socket.SHUT_WR)
        except OSError:
            pass

    def close(self) -> None:
        self.closed = True
        self.sock.close()
        with self.lock:
            for c in self._conns:
                _abort(c)


def _abort(s: socket.socket) -> None:
    """Cut a connection now: linger 0 (reset), and shutdown first, because a close() alone does
    not wake (nor release) a socket that another thread is blocked reading."""
    for step in (lambda: s.setsockopt(socket.SOL_SOCKET, socket.SO_LINGER, b"\x01\x00\x00\x00\x00\x00\x00\x00"),
                 lambda: s.shutdown(socket.SHUT_RDWR), s.close):
        try:
            step()
        except OSError:
            pass


# -- fixtures -------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def template(tmp_path_factory) -> Path:
    """One simulated dome12 capture (64 x 64, 16 frames), copied into each test's agent home."""
    home = tmp_path_factory.mktemp("template-agent")
    with Agent(AgentSettings(home=home, station="rig-t")) as agent:
        s = agent.capture("dome12", subject="S1", region="forehead", simulated=True, size=64)
    return s.folder


def _home_with_session(tmp_path: Path, template: Path) -> Path:
    home = tmp_path / "agent"
    (home / "sessions").mkdir(parents=True)
    shutil.copytree(template, home / "sessions" / template.name)
    return home


def _settings(home: Path, url: str, token: str, **kw) -> AgentSettings:
    opts = {"home": home, "api_url": url, "token": token, "chunk_bytes": CHUNK, "retry_base_s": 0.05,
            "retry_max_s": 1.0, "max_retries": 12, "timeout_s": 10.0, "station": "rig-t"}
    opts.update(kw)
    return AgentSettings(**opts)


@pytest.fixture
def proxy_factory():
    made = []

    def make(port: int) -> Proxy:
        p = Proxy(port)
        made.append(p)
        return p

    yield make
    for p in made:
        p.close()


def _port(url: str) -> int:
    return int(url.rsplit(":", 1)[1])


def assert_exactly_once(workspace, url: str, token: str, server_id: str, folder: Path) -> None:
    """Every manifest frame is on the server, verified, with our bytes, from exactly one upload."""
    import json

    from services.db.models import Frame, Upload, UploadState
    from services.db.session import session_scope
    from services.files import sha256_file
    from services.storage import key_for

    manifest = json.loads((folder / "session.json").read_text())
    doc = httpx.get(f"{url}/v1/sessions/{server_id}", headers={"Authorization": f"Bearer {token}"}).json()
    assert doc["state"] in ("committed", "measured")
    by_file = {f["file"]: f for f in doc["frames"]}
    store_root = Path(workspace.store_url.removeprefix("file://"))
    with session_scope(workspace.database_url) as db:
        for entry in manifest["frames"]:
            assert by_file[entry["file"]]["uploaded"] is True
            frame = db.query(Frame).filter_by(session_id=server_id, file=entry["file"]).one()
            assert frame.object_key == key_for(entry["sha256"])
            assert sha256_file(store_root / frame.object_key) == entry["sha256"] == sha256_file(folder / entry["file"])
            complete = db.query(Upload).filter_by(session_id=server_id, file=entry["file"],
                                                  state=UploadState.complete).count()
            assert complete == 1, f"{entry['file']}: {complete} complete uploads"


# -- tests ------------------------------------------------------------------------------------------
def test_retry_policy_backoff_with_jitter():
    p = RetryPolicy(max_retries=5, base_s=0.5, max_s=4.0)
    rng = random.Random(1)
    for k in range(8):
        cap = min(4.0, 0.5 * 2 ** k)
        for _ in range(20):
            d = p.delay(k, rng)
            assert cap / 2 <= d <= cap
    assert p.delay(0, rng, retry_after=3.0) >= 3.0
    assert p.delay(0, rng, retry_after=100.0) <= 4.0


def _home_named(tmp_path: Path, name: str, template: Path, *, subject: str | None = None) -> Path:
    import json

    home = tmp_path / name
    dest = home / "sessions" / template.name
    shutil.copytree(template, dest)
    if subject is not None:  # the same client_session_id with another manifest
        m = json.loads((dest / "session.json").read_text())
        m["subject"]["id"] = subject
        (dest / "session.json").write_text(json.dumps(m))
    return home


def test_connection_cuts_and_5xx_mid_frame(workspace, api_server, capture_token, tmp_path, template,
                                           proxy_factory):
    """Connections cut in the middle of PATCH bodies, and 5xx / 429 answers on create, PATCH,
    HEAD and commit: retried with backoff, resumed from HEAD."""
    proxy = proxy_factory(_port(api_server))
    proxy.cut_at = [25_000, 90_000, 205_000, 330_000]  # chunks are 16 KiB, frames ~40 KB
    fail = {("POST", "/v1/sessions"): [503, 500], ("PATCH", None): [0, 0, 0, 0, 0, 503, 502],
            ("HEAD", None): [500], ("POST", "commit"): [429]}
    seen: list[tuple[str, int]] = []

    class Flaky(httpx.BaseTransport):
        def __init__(self):
            self.inner = httpx.HTTPTransport()

        def handle_request(self, request):
            path = request.url.path
            for (method, what), codes in fail.items():
                hit = what is None or path == what or path.endswith(what)
                if request.method == method and hit and codes:
                    code = codes.pop(0)
                    if code:
                        seen.append((request.method, code))
                        return httpx.Response(code, headers={"Retry-After": "0"},
                                              json={"title": "injected", "status": code})
            return self.inner.handle_request(request)

        def close(self):
            self.inner.close()

    home = _home_with_session(tmp_path, template)
    sleeps: list[float] = []
    settings = _settings(home, proxy.url, capture_token)
    with Agent(settings) as agent, Uploader(settings, agent.spool, transport=Flaky(), sleep=sleeps.append) as up:
        report = up.push_all()
        assert report.ok, report
        (r,) = report.results
        assert proxy.cuts == 4
        assert {("POST", 503), ("PATCH", 503), ("HEAD", 500), ("POST", 429)} <= set(seen)
        assert len(sleeps) >= 9 and all(0 < d <= settings.retry_max_s for d in sleeps)
        assert_exactly_once(workspace, api_server, capture_token, r.server_id, agent.folder(r.local_id))


def _spool_rows(home: Path) -> list[tuple[str, int, int, str, str | None]]:
    try:
        con = sqlite3.connect(f"file:{home / 'spool.db'}?mode=ro", uri=True, timeout=5)
    except sqlite3.OperationalError:
        return []
    try:
        return con.execute("SELECT file, offset, size, state, upload_url FROM frames ORDER BY idx").fetchall()
    except sqlite3.OperationalError:
        return []
    finally:
        con.close()


def _agent_env(home: Path, url: str, token: str) -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if not k.startswith("MICROGEO_")}
    env.update(MICROGEO_AGENT_HOME=str(home), MICROGEO_API_URL=url, MICROGEO_TOKEN=token,
               MICROGEO_AGENT_CHUNK_BYTES=str(CHUNK), MICROGEO_AGENT_RETRY_BASE_S="0.05",
               MICROGEO_AGENT_RETRY_MAX_S="1", PYTHONUNBUFFERED="1")
    return env


def test_agent_killed_mid_frame_and_restarted(workspace, api_server, capture_token, tmp_path, template,
                                               proxy_factory):
    proxy = proxy_factory(_port(api_server))
    proxy.rate = 60_000  # bytes/s: a 16 KiB chunk takes ~0.3 s, long enough to be killed inside
    home = _home_with_session(tmp_path, template)
    log = open(tmp_path / "agent.log", "wb")  # noqa: SIM115 (the child writes it until killed)
    proc = subprocess.Popen([sys.executable, "-m", "microgeo.cli", "agent", "push"], cwd=str(REPO),
                            env=_agent_env(home, proxy.url, capture_token), stdout=log, stderr=subprocess.STDOUT,
                            start_new_session=True)
    interrupted = None
    try:
        t0 = time.time()
        while time.time() - t0 < 60 and proc.poll() is None:
            rows = _spool_rows(home)
            done = [r for r in rows if r[3] == FrameState.complete.value]
            mid = [r for r in rows if r[3] == FrameState.uploading.value and 0 < r[1] < r[2]]
            if len(done) >= 2 and mid:
                interrupted = mid[0]
                break
            time.sleep(0.01)
        assert interrupted is not None, (tmp_path / "agent.log").read_text()
        os.killpg(proc.pid, signal.SIGKILL)
        proc.wait(10)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait(10)
        log.close()
    assert proc.returncode == -signal.SIGKILL

    # Restart (in this process, straight to the server): resumes the interrupted frame's upload.
    with Agent(_settings(home, api_server, capture_token)) as agent:
        (s,) = agent.spool.sessions()
        assert s.state == SpoolState.created
        report = agent.push()
        assert report.ok, report
        (r,) = report.results
        assert_exactly_once(workspace, api_server, capture_token, r.server_id, agent.folder(r.local_id))
    from services.db.models import Upload
    from services.db.session import session_scope

    file, _, _, _, url = interrupted
    with session_scope(workspace.database_url) as db:
        ups = db.query(Upload).filter_by(session_id=r.server_id, file=file).all()
        assert [u.id for u in ups] == [url.rsplit("/", 1)[1]], "the interrupted upload was resumed, not redone"


def test_server_restarted_mid_push(workspace, api_server_handle, capture_token, tmp_path, template,
                                   proxy_factory):
    srv = api_server_handle
    proxy = proxy_factory(srv.port)
    proxy.rate = 80_000
    home = _home_with_session(tmp_path, template)
    result = {}

    def run():
        with Agent(_settings(home, proxy.url, capture_token, retry_max_s=2.0, max_retries=14)) as agent:
            result["report"] = agent.push()

    t = threading.Thread(target=run)
    t.start()
    t0 = time.time()
    while time.time() - t0 < 60:
        if sum(1 for r in _spool_rows(home) if r[3] == FrameState.complete.value) >= 2:
            break
        time.sleep(0.02)
    # The server dies (SIGKILL: no graceful shutdown, a PATCH may be half written) and comes
    # back on the same port; the agent retries with backoff meanwhile.
    os.killpg(srv.proc.pid, signal.SIGKILL)
    srv.proc.wait(10)
    srv._log.close()
    srv.start()
    proxy.rate = None
    t.join(120)
    assert not t.is_alive()
    report = result["report"]
    assert report.ok, report
    (r,) = report.results
    assert_exactly_once(workspace, srv.url, capture_token, r.server_id, home / "sessions" / r.local_id)


def test_spool_recovers_orphans_and_partials(tmp_path, template):
    home = _home_with_session(tmp_path, template)
    (home / "incoming").mkdir()
    (home / "incoming" / "x.partial").mkdir()
    (home / "incoming" / "x.partial" / "full_on_par.exr").write_bytes(b"half")
    with Spool(home) as spool:
        (s,) = spool.sessions()
        assert s.state == SpoolState.spooled and len(spool.frames(s.local_id)) == 16
        assert not (home / "incoming" / "x.partial").exists()
    with Spool(home) as spool:  # reopening adopts nothing twice
        assert len(spool.sessions()) == 1
        # A capture in progress (this spool holds its lock) survives another process's recover.
        partial = spool.new_partial("20990101T000000000Z-0002")
        with Spool(home) as other:
            assert partial.is_dir()
            spool.discard_partial(partial)
            other.recover()
            assert not partial.exists() and len(other.sessions()) == 1


@pytest.mark.slow
def test_capture_simulated_then_push_is_measured(workspace, api_server, worker, capture_token, tmp_path,
                                                 monkeypatch, capsys):
    """The issue's "done when": ``agent capture --simulated`` then ``agent push`` gives an
    exemplar through the API and the queue. While the worker measures: a wrong token, deletion
    after verification, a 409 conflict, and ``--watch`` from a restored copy of the spool."""
    from microgeo.cli import main
    from tests.conftest import wait_job

    home = tmp_path / "agent"
    monkeypatch.setenv("MICROGEO_AGENT_HOME", str(home))
    monkeypatch.setenv("MICROGEO_API_URL", api_server)
    monkeypatch.setenv("MICROGEO_AGENT_CHUNK_BYTES", str(CHUNK))
    assert main(["agent", "capture", "--rig", "dome12", "--simulated", "--subject", "S7",
                 "--region", "cheek", "--size", "64"]) == 0
    (folder,) = (home / "sessions").iterdir()
    copy = tmp_path / "copy"
    shutil.copytree(folder, copy)

    # A wrong token: one-line error, exit 2, the session stays spooled.
    monkeypatch.setenv("MICROGEO_TOKEN", "mg_not-a-token")
    assert main(["agent", "push"]) == 2
    assert "refused the token" in capsys.readouterr().err
    monkeypatch.setenv("MICROGEO_TOKEN", capture_token)
    assert main(["agent", "push"]) == 0
    assert ": verified (server " in capsys.readouterr().out
    with Agent(AgentSettings()) as agent:
        (s,) = agent.sessions()
        assert s.state == SpoolState.verified and s.job_id
        assert folder.is_dir()  # delete_after_verify is off by default
        assert agent.push().results == []  # nothing left to do
    assert_exactly_once(workspace, api_server, capture_token, s.server_id, folder)

    # Another rig PC's spool with a different manifest under the same client_session_id: 409.
    other = _home_named(tmp_path, "other", copy, subject="someone-else")
    with Agent(_settings(other, api_server, capture_token)) as agent:
        (r3,) = agent.push().results
        assert r3.state == SpoolState.rejected and "client_session_id" in r3.error
        assert agent.spool.sessions(pending=True) == []
        assert (other / "sessions" / copy.name).is_dir()  # a rejected session is kept

    # push --watch from a restored copy of the spool: the server answers 200 (the same
    # session), the frames are there already, the commit gives the same job.
    restored = _home_named(tmp_path, "restored", copy)
    stop = threading.Event()
    reports = []
    with Agent(_settings(restored, api_server, capture_token, watch_interval_s=0.1)) as agent:
        t = threading.Thread(target=agent.watch, kwargs={"stop": stop, "on_report": reports.append})
        t.start()
        t0 = time.time()
        while not reports and time.time() - t0 < 30:
            time.sleep(0.05)
        stop.set()
        t.join(10)
        (r4,) = reports[0].results
        assert r4.state == SpoolState.verified and (r4.server_id, r4.job_id) == (s.server_id, s.job_id)

    # Deletion, once configured, of what the server has verified.
    monkeypatch.setenv("MICROGEO_AGENT_DELETE_AFTER_VERIFY", "1")
    with Agent(AgentSettings()) as agent:
        agent.push()
        assert agent.spool.session(s.local_id).state == SpoolState.deleted
        assert not folder.exists()

    job = wait_job(workspace, s.job_id, timeout=240)
    assert job.state.value == "succeeded", job.error
    auth = {"Authorization": f"Bearer {capture_token}"}
    doc = httpx.get(f"{api_server}/v1/sessions/{s.server_id}", headers=auth).json()
    assert doc["state"] == "measured" and doc["exemplar_id"]
