"""Many microgeo machines on one host, sharing only PostgreSQL, Redis and an S3 store.

``Cluster(base, n_workers)`` starts a private ``redis-server``, a fresh PostgreSQL database
``microgeo_cluster_<hex>`` (made through ``MICROGEO_TEST_PG`` or the local ``postgres`` admin URL,
dropped ``WITH (FORCE)`` at exit), a moto S3 server with one bucket, one API process
(``MICROGEO_HOME=base/api``) and workers ``w1``..``wN`` (``MICROGEO_HOME=base/machines/w<i>``,
``MICROGEO_MACHINE=w<i>``, ``TMPDIR`` in that home). Logs are in ``base/logs``. Worker numbers
start at 1. As root, where mount namespaces work, each worker runs under ``unshare -m`` with a
read-only empty tmpfs over every other machine's home and the API's (``cluster.isolated``), so
a job that relies on another machine's local files fails as it would on a real fleet. Every
process leads its own process group (``os.killpg`` kills a whole machine). With
``own_caches`` each worker also has its own ``XDG_CACHE_HOME`` and ``POCL_CACHE_DIR`` (the kernel
caches a new machine starts without); tests share the host's.
"""

from __future__ import annotations

import os
import shlex
import shutil
import signal
import subprocess
import sys
import time
import uuid
from pathlib import Path
from typing import Self

import httpx

from microgeo.bench._stack import free_port

PG_ADMIN_URL = "postgresql://postgres@127.0.0.1:5432/postgres"
AWS = {
    "AWS_ACCESS_KEY_ID": "microgeo",
    "AWS_SECRET_ACCESS_KEY": "microgeo",
    "AWS_DEFAULT_REGION": "us-east-1",
}
_ISOLATION: bool | None = None


def pg_admin_url() -> str:
    return os.environ.get("MICROGEO_TEST_PG", PG_ADMIN_URL)


def can_isolate(scratch: Path) -> bool:
    """Root, and ``unshare -m`` may mount a tmpfs (probed once per process)."""
    global _ISOLATION
    if _ISOLATION is None:
        _ISOLATION = False
        if os.geteuid() == 0 and shutil.which("unshare"):
            d = scratch / ".probe"
            d.mkdir(parents=True, exist_ok=True)
            cmd = f"mount --make-rprivate / && mount -t tmpfs -o ro tmpfs {shlex.quote(str(d))}"
            r = subprocess.run(
                ["unshare", "-m", "--", "sh", "-c", cmd], capture_output=True, check=False
            )
            _ISOLATION = r.returncode == 0
            d.rmdir()
    return _ISOLATION


def group_alive(pgid: int) -> list[int]:
    """The live (not zombie) processes of process group ``pgid``, from /proc."""
    out = []
    for d in os.listdir("/proc"):
        if d.isdigit():
            try:
                with open(f"/proc/{d}/stat", "rb") as f:
                    fields = f.read().rsplit(b")", 1)[1].split()
            except OSError:
                continue
            if int(fields[2]) == pgid and fields[0] not in (b"Z", b"X"):
                out.append(int(d))
    return out


class Cluster:
    def __init__(
        self,
        base: Path,
        n_workers: int = 2,
        *,
        concurrency: int = 1,
        queues: str = "measure,synthesis,render",
        isolate: bool = True,
        app_env: str | None = None,
        extra_env: dict[str, str] | None = None,
        start_workers: list[int] | None = None,
        own_caches: bool = False,
    ):
        self.base = Path(base).resolve()
        self.n_workers, self.concurrency, self.queues = n_workers, concurrency, queues
        self.want_isolation, self.app_env, self.extra_env = isolate, app_env, extra_env or {}
        # Each worker with its own machine-wide caches (the OpenCL driver's compiled kernels,
        # microgeo's warm-up marker) in its home, as a new machine has: the benchmark's first
        # tiles then pay what a fleet's would. Off by default: tests share this host's.
        self.own_caches = own_caches
        # The workers ``start`` brings up (1-based; default all); the others wait for start_worker.
        self.start_workers = (
            list(range(1, n_workers + 1)) if start_workers is None else list(start_workers)
        )
        self.isolated = False
        self.logs_dir = self.base / "logs"
        self.procs: dict[str, subprocess.Popen] = {}
        self._files: list = []
        self._shared: dict[str, str] = {}
        self._dbname: str | None = None
        self._offsets: dict[str, int] = {}
        self.port = free_port()
        self.url = f"http://127.0.0.1:{self.port}"
        self.bucket = f"microgeo-{uuid.uuid4().hex[:8]}"

    # ---------------------------------------------------------------------------- layout
    def home(self, machine: str) -> Path:
        return self.base / "api" if machine == "api" else self.base / "machines" / machine

    def machines(self) -> list[str]:
        return [f"w{i}" for i in range(1, self.n_workers + 1)]

    def settings_env(self) -> dict[str, str]:
        """The shared URLs (database, broker, store, S3 endpoint and credentials)."""
        return dict(self._shared)

    def env(self, machine: str) -> dict[str, str]:
        """The environment of ``machine`` ("api" or "w<i>"): no inherited ``MICROGEO_*``."""
        env = {k: v for k, v in os.environ.items() if not k.startswith("MICROGEO_")}
        home = self.home(machine)
        env.update(
            self._shared, PYTHONUNBUFFERED="1", MICROGEO_HOME=str(home), TMPDIR=str(home / "tmp")
        )
        if machine != "api":
            env["MICROGEO_MACHINE"] = machine
            if self.own_caches:
                env.update(XDG_CACHE_HOME=str(home / ".cache"), POCL_CACHE_DIR=str(home / ".cache" / "pocl"))
        if self.app_env:
            env["MICROGEO_ENV"] = self.app_env
        env.update(self.extra_env)
        return env

    # ---------------------------------------------------------------------------- processes
    def _spawn(
        self, name: str, argv: list[str], env: dict[str, str] | None = None
    ) -> subprocess.Popen:
        log = open(self.logs_dir / f"{name}.log", "ab")  # noqa: SIM115 - open while the process runs
        self._files.append(log)
        p = subprocess.Popen(
            argv,
            env=env,
            stdout=log,
            stderr=subprocess.STDOUT,
            start_new_session=True,
            cwd=self.base,
        )
        self.procs[name] = p
        return p

    def _cli(self, *args: str) -> list[str]:
        return [sys.executable, "-m", "microgeo.cli", *args]

    def start_worker(self, i: int, *, wait: bool = True, timeout_s: float = 120) -> None:
        """Start worker ``i`` (1-based); with ``wait``, until Celery's " ready." in its log."""
        name = f"w{i}"
        log = self.logs_dir / f"{name}.log"
        self._offsets[name] = log.stat().st_size if log.exists() else 0
        args = f"worker --queues {self.queues} --concurrency {self.concurrency} --loglevel info"
        cmd = self._cli(*args.split())
        if self.isolated:
            others = [self.home("api")] + [self.home(m) for m in self.machines() if m != name]
            mounts = " && ".join(
                f"mount -t tmpfs -o ro tmpfs {shlex.quote(str(h))}" for h in others
            )
            script = f"mount --make-rprivate / && {mounts} && exec {shlex.join(cmd)}"
            cmd = ["unshare", "-m", "--", "sh", "-c", script]
        self._spawn(name, cmd, self.env(name))
        if wait:
            self.wait_ready(i, timeout_s=timeout_s)

    def wait_ready(self, i: int, *, timeout_s: float = 120) -> None:
        name, t0 = f"w{i}", time.time()
        log, p = self.logs_dir / f"{name}.log", self.procs[name]
        while b" ready." not in log.read_bytes()[self._offsets[name] :]:
            if p.poll() is not None or time.time() - t0 > timeout_s:
                raise RuntimeError(f"worker {name} did not start (exit {p.poll()}); see {log}")
            time.sleep(0.2)

    def kill_worker(self, i: int) -> None:
        """SIGKILL worker ``i``'s whole process group; wait until none of it is left."""
        p = self.procs[f"w{i}"]
        try:
            os.killpg(p.pid, signal.SIGKILL)
        except ProcessLookupError:
            pass
        p.wait(30)
        t0 = time.time()
        while group_alive(p.pid) and time.time() - t0 < 30:
            time.sleep(0.05)

    def pause_worker(self, i: int, pause: bool = True) -> None:
        """SIGSTOP (``pause``) or SIGCONT worker ``i``'s whole process group: a stopped machine
        changes no row, so what the database shows then is what it was doing."""
        try:
            os.killpg(self.procs[f"w{i}"].pid, signal.SIGSTOP if pause else signal.SIGCONT)
        except ProcessLookupError:
            pass

    def worker_log(self, i: int) -> str:
        return (self.logs_dir / f"w{i}.log").read_text(errors="replace")

    def token(self, role: str = "staff") -> str:
        out = subprocess.run(
            self._cli("token", "create", "--role", role),
            env=self.env("api"),
            check=True,
            capture_output=True,
            text=True,
        )
        return out.stdout.strip().splitlines()[-1]

    def _wait_http(self, url: str, what: str, timeout_s: float = 60, ok=lambda r: True) -> None:
        t0 = time.time()
        while time.time() - t0 < timeout_s:
            try:
                if ok(httpx.get(url, timeout=1)):
                    return
            except httpx.HTTPError:
                pass
            time.sleep(0.1)
        raise RuntimeError(f"{what} did not start; see {self.logs_dir}")

    # ---------------------------------------------------------------------------- lifecycle
    def start(self) -> Self:
        import boto3
        import psycopg

        for m in ["api", *self.machines()]:
            (self.home(m) / "tmp").mkdir(parents=True, exist_ok=True)
        self.logs_dir.mkdir(parents=True, exist_ok=True)
        self.isolated = bool(self.want_isolation and can_isolate(self.base))
        exe = shutil.which("redis-server")
        if not exe:
            raise RuntimeError("redis-server is not installed")
        rport, sport = free_port(), free_port()
        (self.base / "redis").mkdir(exist_ok=True)
        redis_args = f"--port {rport} --bind 127.0.0.1 --appendonly no".split()
        self._spawn("redis", [exe, *redis_args, "--save", "", "--dir", str(self.base / "redis")])
        admin = pg_admin_url()
        self._dbname = f"microgeo_cluster_{uuid.uuid4().hex[:12]}"
        with psycopg.connect(admin, autocommit=True, connect_timeout=5) as conn:
            conn.execute(f'CREATE DATABASE "{self._dbname}"')
        self._spawn("s3", [sys.executable, "-m", "moto.server", "-p", str(sport)])
        s3 = f"http://127.0.0.1:{sport}"
        self._wait_http(s3, "the moto S3 server")
        boto3.client(
            "s3",
            endpoint_url=s3,
            aws_access_key_id=AWS["AWS_ACCESS_KEY_ID"],
            aws_secret_access_key=AWS["AWS_SECRET_ACCESS_KEY"],
            region_name=AWS["AWS_DEFAULT_REGION"],
        ).create_bucket(Bucket=self.bucket)
        self._shared = {
            "MICROGEO_DATABASE_URL": admin.rsplit("/", 1)[0] + f"/{self._dbname}",
            "MICROGEO_BROKER_URL": f"redis://127.0.0.1:{rport}/0",
            "MICROGEO_STORE_URL": f"s3://{self.bucket}/microgeo",
            "MICROGEO_S3_ENDPOINT_URL": s3,
            **AWS,
        }
        # serve and worker both migrate on start: the API first, alone, on the fresh database
        self._spawn("api", self._cli("serve", "--port", str(self.port)), self.env("api"))
        self._wait_http(self.url + "/v1/health", "the API", ok=lambda r: r.status_code == 200)
        for i in self.start_workers:
            self.start_worker(i, wait=False)
        for i in self.start_workers:
            self.wait_ready(i)
        return self

    def stop(self, grace_s: float = 10) -> None:
        """SIGTERM the workers and the API (the leaders: Celery's warm shutdown), then S3 and
        Redis; SIGKILL each process group still there after ``grace_s``; drop the database."""
        workers = [f"w{i}" for i in range(self.n_workers, 0, -1)]
        for phase in (workers + ["api"], ["s3", "redis"]):
            live = [
                self.procs[n] for n in phase if n in self.procs and self.procs[n].poll() is None
            ]
            for p in live:
                p.terminate()
            deadline = time.time() + grace_s
            for p in live:
                try:
                    p.wait(max(deadline - time.time(), 0.1))
                except subprocess.TimeoutExpired:
                    pass
                try:  # the rest of the group too (pool processes)
                    os.killpg(p.pid, signal.SIGKILL)
                except ProcessLookupError:
                    pass
                p.wait(30)
        for f in self._files:
            f.close()
        self._files.clear()
        if self._dbname:
            import psycopg

            with psycopg.connect(pg_admin_url(), autocommit=True, connect_timeout=5) as conn:
                conn.execute(f'DROP DATABASE IF EXISTS "{self._dbname}" WITH (FORCE)')
            self._dbname = None

    def __enter__(self) -> Self:
        try:
            return self.start()
        except BaseException:
            self.stop(grace_s=2)
            raise

    def __exit__(self, *exc) -> None:
        self.stop()
