"""The shipped deployment files hold no secrets and run nothing as root (issue 12)."""

from __future__ import annotations

import re

import yaml

from tests.conftest import REPO

_REQUIRED = re.compile(r"\$\{(POSTGRES_PASSWORD|REDIS_PASSWORD):\?[^}]+\}")


def _compose() -> dict:
    return yaml.safe_load((REPO / "docker-compose.yml").read_text())


def test_compose_takes_every_password_from_the_environment_and_requires_it():
    compose = _compose()
    services = compose["services"]
    pg = services["postgres"]["environment"]["POSTGRES_PASSWORD"]
    assert _REQUIRED.fullmatch(pg), pg
    redis_cmd = services["redis"]["command"]
    assert "--requirepass" in redis_cmd
    assert _REQUIRED.fullmatch(redis_cmd[redis_cmd.index("--requirepass") + 1])
    for name, svc in services.items():
        env = svc.get("environment") or {}
        for key in ("MICROGEO_DATABASE_URL", "MICROGEO_BROKER_URL"):
            if key in env:
                url = env[key]
                userinfo = url.split("//", 1)[1].split("@", 1)[0]
                secret = userinfo.split(":", 1)[1]
                assert _REQUIRED.fullmatch(secret), (name, key, url)
    assert len([s for s in services if s.startswith(("api", "worker"))]) == 4


def test_only_the_api_is_published_and_on_loopback():
    services = _compose()["services"]
    published = {name: svc["ports"] for name, svc in services.items() if svc.get("ports")}
    assert list(published) == ["api"]
    assert all(p.startswith("127.0.0.1:") for p in published["api"]), published


def test_the_image_runs_as_an_unprivileged_user():
    lines = [ln.strip() for ln in (REPO / "deploy" / "Dockerfile").read_text().splitlines()]
    users = [ln.split(None, 1)[1] for ln in lines if ln.startswith("USER ")]
    assert users and users[-1] not in ("root", "0"), users
    assert lines.index(f"USER {users[-1]}") > max(i for i, ln in enumerate(lines) if ln.startswith("RUN "))
