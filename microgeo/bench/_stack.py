"""A private microgeo stack for benchmarks and the demo: API and worker processes, optionally
on a private Redis, in a workspace folder of their own."""

from __future__ import annotations

import os
import shutil
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path
from typing import Self

import httpx


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Stack:
    """Start ``microgeo serve`` and ``microgeo worker`` for ``home``; stop them on exit."""

    def __init__(self, home: Path, *, redis: bool = False, workers: int = 1, concurrency: int = 1,
                 queues: str = "measure,synthesis,render", port: int | None = None, host: str = "127.0.0.1",
                 env: dict[str, str] | None = None):
        self.home = Path(home)
        self.home.mkdir(parents=True, exist_ok=True)
        self.redis = redis
        self.n_workers = workers
        self.concurrency = concurrency
        self.queues = queues
        self.port = port or free_port()
        self.host = host
        self.url = f"http://{'127.0.0.1' if host in ('0.0.0.0', '::') else host}:{self.port}"
        self.extra_env = env or {}
        self.procs: list[subprocess.Popen] = []
        self.logs: list = []
        self.env: dict[str, str] = {}

    def _spawn(self, name: str, args: list[str]) -> subprocess.Popen:
        log = open(self.home / f"{name}.log", "ab")  # noqa: SIM115 - closed in __exit__
        self.logs.append(log)
        p = subprocess.Popen([sys.executable, "-m", "microgeo.cli", *args], env=self.env, stdout=log,
                             stderr=subprocess.STDOUT, start_new_session=True)
        self.procs.append(p)
        return p

    def __enter__(self) -> Self:
        env = {k: v for k, v in os.environ.items() if not k.startswith("MICROGEO_")}
        env.update({"MICROGEO_HOME": str(self.home), "PYTHONUNBUFFERED": "1"}, **self.extra_env)
        if self.redis:
            exe = shutil.which("redis-server")
            if not exe:
                raise RuntimeError("redis-server is not installed")
            rport = free_port()
            log = open(self.home / "redis.log", "ab")
            self.logs.append(log)
            self.procs.append(subprocess.Popen([exe, "--port", str(rport), "--bind", "127.0.0.1", "--save", "",
                                                "--appendonly", "no", "--dir", str(self.home)],
                                               stdout=log, stderr=subprocess.STDOUT, start_new_session=True))
            env["MICROGEO_BROKER_URL"] = f"redis://127.0.0.1:{rport}/0"
            time.sleep(0.3)
        self.env = env
        subprocess.run([sys.executable, "-m", "microgeo.cli", "migrate"], env=env, check=True,
                       stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        self._spawn("api", ["serve", "--host", self.host, "--port", str(self.port)])
        for i in range(self.n_workers):
            self._spawn(f"worker{i}", ["worker", "--queues", self.queues, "--concurrency", str(self.concurrency)])
        t0 = time.time()
        while time.time() - t0 < 60:
            try:
                if httpx.get(self.url + "/v1/health", timeout=1).status_code == 200:
                    break
            except httpx.HTTPError:
                time.sleep(0.1)
        else:
            self.__exit__(None, None, None)
            raise RuntimeError(f"the API did not start; see {self.home / 'api.log'}")
        for i in range(self.n_workers):
            log = self.home / f"worker{i}.log"
            while time.time() - t0 < 90 and b" ready." not in log.read_bytes():
                time.sleep(0.1)
        return self

    def token(self, role: str) -> str:
        out = subprocess.run([sys.executable, "-m", "microgeo.cli", "token", "create", "--role", role],
                             env=self.env, check=True, capture_output=True, text=True)
        return out.stdout.strip().splitlines()[-1]

    def __exit__(self, *exc) -> None:
        for p in reversed(self.procs):
            if p.poll() is None:
                try:
                    os.killpg(p.pid, signal.SIGTERM)
                except ProcessLookupError:
                    pass
        for p in self.procs:
            try:
                p.wait(15)
            except subprocess.TimeoutExpired:
                os.killpg(p.pid, signal.SIGKILL)
        for log in self.logs:
            log.close()
