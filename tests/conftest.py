"""Shared fixtures: a private workspace per test, real Redis and PostgreSQL servers, a real
Celery worker process and a real uvicorn API server over HTTP.

- ``workspace``: a fresh MICROGEO_HOME with a migrated database (SQLite; PostgreSQL too for
  tests marked ``alldb``, when a server is reachable), the embedded filesystem broker, a local
  object store. Yields the Settings.
- ``redis_url``: a private redis-server on a free port for the whole run (never the machine's).
- ``worker``: a ``microgeo worker`` process for the workspace; ``api_server``: ``microgeo serve``.
- ``admin_token``, ``staff_token``, ``capture_token``: plain token strings for the workspace.
"""

from __future__ import annotations

import os
import shutil
import signal
import socket
import subprocess
import sys
import time
import uuid
from pathlib import Path

import httpx
import pytest

REPO = Path(__file__).resolve().parents[1]
SHARED_DATA = REPO.parent / "shared" / "data"
PG_ADMIN_URL = os.environ.get("MICROGEO_TEST_PG", "postgresql://postgres@127.0.0.1:5432/postgres")

pytest_plugins = [p for p in ("tests.api_fixtures",) if (REPO / (p.replace(".", "/") + ".py")).exists()]


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def shared_data(*parts: str) -> Path:
    """A path in ../shared/data, skipping the test with a reason where it is absent."""
    p = SHARED_DATA.joinpath(*parts)
    if not p.exists():
        pytest.skip(f"real data not available: {p} is absent (a clone outside the workplace)")
    return p


def _pg_available() -> bool:
    try:
        import psycopg

        with psycopg.connect(PG_ADMIN_URL, connect_timeout=2, autocommit=True):
            return True
    except Exception:  # noqa: BLE001 - any failure to connect means no server to use
        return False


_PG = None


def pg_available() -> bool:
    global _PG
    if _PG is None:
        _PG = _pg_available()
    return _PG


def pytest_generate_tests(metafunc):
    if "workspace" in metafunc.fixturenames and metafunc.definition.get_closest_marker("alldb"):
        metafunc.parametrize("workspace", ["sqlite", "postgres"], indirect=True)


def pytest_configure(config):
    config.addinivalue_line("markers", "alldb: run on SQLite and on PostgreSQL")


@pytest.fixture
def workspace(request, tmp_path, monkeypatch):
    from services.db.session import dispose_all, migrate
    from services.settings import get_settings, reset_settings

    backend = getattr(request, "param", "sqlite")
    home = tmp_path / "home"
    home.mkdir()
    for key in list(os.environ):
        if key.startswith("MICROGEO_") and key not in ("MICROGEO_TEST_PG", "MICROGEO_SHARED_DATA"):
            monkeypatch.delenv(key)
    monkeypatch.setenv("MICROGEO_HOME", str(home))
    monkeypatch.setenv("MICROGEO_ENV", "test")
    dbname = None
    if backend == "postgres":
        if not pg_available():
            pytest.skip(f"PostgreSQL not reachable at {PG_ADMIN_URL}")
        import psycopg

        dbname = f"microgeo_test_{uuid.uuid4().hex[:12]}"
        with psycopg.connect(PG_ADMIN_URL, autocommit=True) as conn:
            conn.execute(f'CREATE DATABASE "{dbname}"')
        monkeypatch.setenv("MICROGEO_DATABASE_URL", PG_ADMIN_URL.rsplit("/", 1)[0] + f"/{dbname}")
    reset_settings()
    dispose_all()
    settings = get_settings()
    migrate(settings.database_url)
    yield settings
    dispose_all()
    reset_settings()
    if dbname:
        import psycopg

        with psycopg.connect(PG_ADMIN_URL, autocommit=True) as conn:
            conn.execute(f'DROP DATABASE IF EXISTS "{dbname}" WITH (FORCE)')


def _token(settings, role: str) -> str:
    from services.db.models import Role
    from services.db.session import session_scope
    from services.tokens import create_token

    with session_scope(settings.database_url) as db:
        plain, _ = create_token(db, role=Role(role), name=f"test-{role}")
    return plain


@pytest.fixture
def admin_token(workspace) -> str:
    return _token(workspace, "admin")


@pytest.fixture
def staff_token(workspace) -> str:
    return _token(workspace, "staff")


@pytest.fixture
def capture_token(workspace) -> str:
    return _token(workspace, "capture")


@pytest.fixture(scope="session")
def redis_url(tmp_path_factory):
    exe = shutil.which("redis-server")
    if not exe:
        pytest.skip("redis-server is not installed (make test installs it with apt)")
    port = free_port()
    d = tmp_path_factory.mktemp("redis")
    proc = subprocess.Popen([exe, "--port", str(port), "--bind", "127.0.0.1", "--save", "", "--appendonly", "no",
                             "--dir", str(d)], stdout=subprocess.DEVNULL, stderr=subprocess.STDOUT)
    url = f"redis://127.0.0.1:{port}/0"
    import redis

    for _ in range(100):
        try:
            redis.Redis.from_url(url).ping()
            break
        except redis.ConnectionError:
            time.sleep(0.05)
    else:
        proc.kill()
        pytest.fail("private redis-server did not start")
    yield url
    proc.terminate()
    proc.wait(10)


def subprocess_env(settings, **extra) -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if not k.startswith("MICROGEO_")}
    env.update({
        "MICROGEO_HOME": str(settings.home),
        "MICROGEO_ENV": "test",
        "MICROGEO_DATABASE_URL": settings.database_url,
        "MICROGEO_BROKER_URL": settings.broker_url,
        "MICROGEO_STORE_URL": settings.store_url,
        "PYTHONUNBUFFERED": "1",
    })
    env.update({k: str(v) for k, v in extra.items()})
    return env


_PEAK = ("\nhwm = next(ln for ln in open('/proc/self/status') if ln.startswith('VmHWM:'))\n"
         "print('PEAK_MIB', int(hwm.split()[1]) // 1024)\n")


def run_measuring_peak(code: str, *args: str) -> tuple[str, int]:
    """Run ``code`` in a fresh Python in the repository; its stdout and its own peak RSS (MiB).

    The peak is VmHWM of the child's own address space: getrusage's ``ru_maxrss`` carries the
    forking parent's high-water mark across exec (a large pytest process made it read 1.18 GB).
    """
    out = subprocess.run([sys.executable, "-c", code + _PEAK, *args], cwd=REPO, capture_output=True,
                         text=True, timeout=300, check=True).stdout
    peak = next(ln for ln in out.splitlines() if ln.startswith("PEAK_MIB"))
    return out, int(peak.split()[1])


def stop_group(proc: subprocess.Popen, grace_s: float = 3.0) -> None:
    """End a test's server process group: SIGTERM, then SIGKILL after ``grace_s``.

    A test's teardown does not need a graceful stop (an idle Celery worker takes 2 to 8 s to
    finish its warm shutdown, uvicorn waits for the browser's keep-alive connections); the
    graceful paths are tested where they matter."""
    if proc.poll() is not None:
        return
    try:
        os.killpg(proc.pid, signal.SIGTERM)
        proc.wait(grace_s)
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGKILL)
        proc.wait(10)
    except ProcessLookupError:
        proc.wait(10)


class WorkerProcess:
    """A real ``microgeo worker`` process, with its log in a file."""

    def __init__(self, settings, *, queues="measure,synthesis,render", concurrency=1, env_extra=None):
        self.settings = settings
        self.log_path = settings.home / f"worker-{uuid.uuid4().hex[:6]}.log"
        self._log = open(self.log_path, "wb")  # noqa: SIM115 - closed when the worker stops
        cmd = [sys.executable, "-m", "microgeo.cli", "worker", "--queues", queues, "--concurrency", str(concurrency),
               "--loglevel", "info"]
        self.proc = subprocess.Popen(cmd, env=subprocess_env(settings, **(env_extra or {})), stdout=self._log,
                                     stderr=subprocess.STDOUT, start_new_session=True, cwd=str(REPO))
        self.wait_ready()

    def wait_ready(self, timeout=60.0):
        t0 = time.time()
        while time.time() - t0 < timeout:
            if self.proc.poll() is not None:
                raise RuntimeError(f"worker exited early:\n{self.log()}")
            if b" ready." in self.log_path.read_bytes():
                return
            time.sleep(0.1)
        raise RuntimeError(f"worker not ready after {timeout}s:\n{self.log()}")

    def log(self) -> str:
        return self.log_path.read_text(errors="replace")

    def children(self) -> list[int]:
        out = subprocess.run(["pgrep", "-P", str(self.proc.pid)], capture_output=True, text=True, check=False).stdout
        return [int(x) for x in out.split()]

    def stop(self):
        stop_group(self.proc)
        self._log.close()


@pytest.fixture
def worker(workspace):
    w = WorkerProcess(workspace, concurrency=1)
    yield w
    w.stop()


class ApiServer:
    """``microgeo serve`` on a free port, over HTTP."""

    def __init__(self, settings, port: int | None = None):
        self.settings = settings
        self.port = port or free_port()
        self.url = f"http://127.0.0.1:{self.port}"
        self.log_path = settings.home / f"api-{self.port}.log"
        self.start()

    def start(self):
        self._log = open(self.log_path, "ab")  # noqa: SIM115 - closed when the server stops
        cmd = [sys.executable, "-m", "microgeo.cli", "serve", "--port", str(self.port)]
        self.proc = subprocess.Popen(cmd, env=subprocess_env(self.settings), stdout=self._log, stderr=subprocess.STDOUT,
                                     start_new_session=True, cwd=str(REPO))
        t0 = time.time()
        while time.time() - t0 < 60:
            if self.proc.poll() is not None:
                raise RuntimeError(f"API exited early:\n{self.log_path.read_text()}")
            try:
                if httpx.get(self.url + "/v1/health", timeout=1).status_code == 200:
                    return
            except httpx.HTTPError:
                pass
            time.sleep(0.1)
        raise RuntimeError("API did not become healthy")

    def stop(self):
        stop_group(self.proc)
        self._log.close()

    def restart(self):
        self.stop()
        self.start()


@pytest.fixture
def api_server(workspace):
    srv = ApiServer(workspace)
    yield srv.url
    srv.stop()


@pytest.fixture
def api_server_handle(workspace):
    srv = ApiServer(workspace)
    yield srv
    srv.stop()


def wait_job(settings, job_id: str, *, timeout: float = 120.0, states=("succeeded", "failed", "cancelled")):
    """Poll the database until a job reaches one of ``states``; returns the Job row."""
    from services.db.models import Job
    from services.db.session import session_scope

    t0 = time.time()
    while time.time() - t0 < timeout:
        with session_scope(settings.database_url) as db:
            job = db.get(Job, job_id)
            if job is not None and job.state.value in states:
                db.expunge(job)
                return job
        time.sleep(0.1)
    raise TimeoutError(f"job {job_id} did not reach {states} in {timeout}s")


def png_bomb(path, width: int, height: int) -> None:
    """A valid 8-bit grey PNG of ``width`` x ``height`` zeros: a few hundred KB on disk that
    decode to ``width * height`` bytes (the decompression bomb of the hardening tests)."""
    import struct
    import zlib

    def chunk(tag: bytes, data: bytes) -> bytes:
        return struct.pack(">I", len(data)) + tag + data + struct.pack(">I", zlib.crc32(tag + data))

    z = zlib.compressobj(9)
    row = bytes(width + 1)  # filter byte 0, then the pixels
    idat = b"".join(z.compress(row) for _ in range(height)) + z.flush()
    ihdr = struct.pack(">IIBBBBB", width, height, 8, 0, 0, 0, 0)
    Path(path).write_bytes(b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr) + chunk(b"IDAT", idat) + chunk(b"IEND", b""))


@pytest.fixture
def s3_endpoint(tmp_path, monkeypatch):
    """moto's S3 server over HTTP on a free port, with test credentials in the environment."""
    port = free_port()
    proc = subprocess.Popen([sys.executable, "-m", "moto.server", "-p", str(port)],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    url = f"http://127.0.0.1:{port}"
    for _ in range(200):
        try:
            httpx.get(url, timeout=0.5)
            break
        except httpx.HTTPError:
            time.sleep(0.05)
    monkeypatch.setenv("AWS_ACCESS_KEY_ID", "test")
    monkeypatch.setenv("AWS_SECRET_ACCESS_KEY", "test")
    monkeypatch.setenv("AWS_DEFAULT_REGION", "us-east-1")
    yield url
    proc.terminate()
    proc.wait(10)
