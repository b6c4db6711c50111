"""Many processes on one database (issue 11): first-time migrations started together, and
pooled connections after fork, on real PostgreSQL and SQLite."""

from __future__ import annotations

import os
import subprocess
import sys
import uuid

import pytest
from sqlalchemy import text

from tests.conftest import PG_ADMIN_URL, REPO, pg_available


@pytest.fixture
def fresh_pg_url():
    if not pg_available():
        pytest.skip(f"PostgreSQL not reachable at {PG_ADMIN_URL}")
    import psycopg

    name = f"microgeo_test_{uuid.uuid4().hex[:12]}"
    with psycopg.connect(PG_ADMIN_URL, autocommit=True) as conn:
        conn.execute(f'CREATE DATABASE "{name}"')
    yield PG_ADMIN_URL.rsplit("/", 1)[0] + f"/{name}"
    with psycopg.connect(PG_ADMIN_URL, autocommit=True) as conn:
        conn.execute(f'DROP DATABASE IF EXISTS "{name}" WITH (FORCE)')


def _migrate_together(url: str, home, n: int = 6) -> list[subprocess.CompletedProcess]:
    env = {k: v for k, v in os.environ.items() if not k.startswith("MICROGEO_")}
    env.update(MICROGEO_HOME=str(home), MICROGEO_DATABASE_URL=url)
    procs = [subprocess.Popen([sys.executable, "-m", "microgeo.cli", "migrate"], env=env, cwd=str(REPO),
                              stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True) for _ in range(n)]
    out = []
    for p in procs:
        so, se = p.communicate(timeout=120)
        out.append(subprocess.CompletedProcess(p.args, p.returncode, so, se))
    return out


def _tables(url: str) -> set[str]:
    from sqlalchemy import inspect

    from services.db.session import get_engine

    return set(inspect(get_engine(url)).get_table_names())


@pytest.mark.parametrize("backend", ["sqlite", "postgres"])
def test_first_migrations_started_together_all_succeed(backend, tmp_path, request):
    url = f"sqlite:///{tmp_path / 'fresh.db'}" if backend == "sqlite" else request.getfixturevalue("fresh_pg_url")
    results = _migrate_together(url, tmp_path / "home")
    failed = [r.stderr[-2000:] for r in results if r.returncode != 0]
    assert not failed, failed[0]
    assert {"jobs", "artifacts", "uploads", "alembic_version"} <= _tables(url)
    # Run again: nothing to do, still fine.
    assert all(r.returncode == 0 for r in _migrate_together(url, tmp_path / "home", n=2))


def test_forked_children_get_their_own_connections(fresh_pg_url):
    """Parent and forked children all use the database at once; the children must not talk
    over the parent's pooled PostgreSQL socket (Celery's prefork pool does exactly this)."""
    from services.db.session import dispose_all, get_engine, migrate, session_scope

    migrate(fresh_pg_url)
    with session_scope(fresh_pg_url) as db:  # the parent's pool now holds a live connection
        assert db.execute(text("select 1")).scalar() == 1
    parent_engine = get_engine(fresh_pg_url)
    pids = []
    for _ in range(4):
        pid = os.fork()
        if pid == 0:  # child: many short transactions, as a task's progress updates are
            code = 0
            try:
                assert get_engine(fresh_pg_url) is not parent_engine
                for i in range(40):
                    with session_scope(fresh_pg_url) as db:
                        if db.execute(text("select :i"), {"i": i}).scalar() != i:
                            code = 3
            except BaseException as exc:  # noqa: BLE001 - report any failure as the exit code
                print(f"child failed: {type(exc).__name__}: {exc}", file=sys.stderr)
                code = 2
            os._exit(code)
        pids.append(pid)
    for i in range(40):  # the parent keeps using its own connection meanwhile
        with session_scope(fresh_pg_url) as db:
            assert db.execute(text("select :i"), {"i": i}).scalar() == i
    codes = [os.waitpid(pid, 0)[1] for pid in pids]
    assert codes == [0, 0, 0, 0]
    with session_scope(fresh_pg_url) as db:  # and its connection still works after they exit
        assert db.execute(text("select 1")).scalar() == 1
    dispose_all()
