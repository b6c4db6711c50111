"""Engines and sessions: one engine per URL per process; migrations applied on start.

A process that forks (Celery's prefork pool, multiprocessing) must not share its parent's
pooled connections: two processes on one PostgreSQL socket interleave their protocol
(``DuplicatePreparedStatement``, ``INERROR``, "server closed the connection"). The child
therefore drops the inherited pools without closing them (SQLAlchemy's ``dispose(close=False)``
recipe), registered once with ``os.register_at_fork``, so every forked process opens its own.
"""

from __future__ import annotations

import contextlib
import fcntl
import functools
import os
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

from sqlalchemy import create_engine, event
from sqlalchemy.engine import Engine
from sqlalchemy.orm import Session, sessionmaker

MIGRATIONS = Path(__file__).with_name("migrations")


def normalize_url(url: str) -> str:
    """Use psycopg 3 for plain ``postgresql://`` URLs."""
    if url.startswith(("postgresql://", "postgres://")):
        return "postgresql+psycopg://" + url.split("://", 1)[1]
    return url


_ENGINES: list[Engine] = []


@functools.lru_cache(maxsize=8)
def get_engine(url: str) -> Engine:
    engine = _create_engine(normalize_url(url))
    _ENGINES.append(engine)
    return engine


def _create_engine(url: str) -> Engine:
    if url.startswith("sqlite"):
        path = url.split(":///", 1)[-1]
        if path and path != ":memory:":
            Path(path).parent.mkdir(parents=True, exist_ok=True)
        # The API serves requests from a thread pool (and uploads stream while holding a
        # session): the pool must cover that concurrency, or requests wait and fail. SQLite
        # itself serializes writers (WAL, busy_timeout).
        engine = create_engine(url, connect_args={"check_same_thread": False, "timeout": 30},
                               pool_size=48, max_overflow=80, pool_timeout=60)

        @event.listens_for(engine, "connect")
        def _pragmas(dbapi_conn, _record):  # WAL lets the API read while a worker writes
            cur = dbapi_conn.cursor()
            cur.execute("PRAGMA journal_mode=WAL")
            # WAL + NORMAL: a commit survives a crash of the process, not a power cut.
            cur.execute("PRAGMA synchronous=NORMAL")
            cur.execute("PRAGMA foreign_keys=ON")
            cur.execute("PRAGMA busy_timeout=30000")
            cur.close()

        return engine
    return create_engine(url, pool_pre_ping=True, pool_size=20, max_overflow=40, pool_timeout=60)


@functools.lru_cache(maxsize=8)
def _sessionmaker(url: str) -> sessionmaker[Session]:
    return sessionmaker(bind=get_engine(url), expire_on_commit=False)


@contextmanager
def session_scope(url: str) -> Iterator[Session]:
    """A session that commits on success and rolls back on error."""
    s = _sessionmaker(url)()
    try:
        yield s
        s.commit()
    except BaseException:
        s.rollback()
        raise
    finally:
        s.close()


def make_session(url: str) -> Session:
    return _sessionmaker(url)()


# pg_advisory_xact_lock key of the schema migration (any constant shared by all processes).
MIGRATION_LOCK_KEY = 0x6D67656F  # "mgeo"


def migrate(url: str) -> None:
    """Bring the database to the newest migration (``alembic upgrade head``).

    Any number of processes may call this at once on a fresh database (an API and its workers
    started together): on PostgreSQL the migration transaction first takes an advisory lock
    (``services/db/migrations/env.py``), so the others wait and then find the schema at head;
    on SQLite a file lock beside the database file does the same.
    """
    from alembic import command
    from alembic.config import Config

    cfg = Config()
    cfg.set_main_option("script_location", str(MIGRATIONS))
    cfg.set_main_option("sqlalchemy.url", normalize_url(url).replace("%", "%%"))
    cfg.attributes["engine"] = get_engine(url)
    cfg.attributes["advisory_lock_key"] = MIGRATION_LOCK_KEY
    with _sqlite_file_lock(url):
        command.upgrade(cfg, "head")


@contextlib.contextmanager
def _sqlite_file_lock(url: str) -> Iterator[None]:
    """An exclusive ``flock`` on ``<database>.migrate.lock`` for a file SQLite URL; else nothing."""
    path = url.split(":///", 1)[-1] if url.startswith("sqlite") else ""
    if not path or path == ":memory:":
        yield
        return
    lock = Path(path).with_name(Path(path).name + ".migrate.lock")
    lock.parent.mkdir(parents=True, exist_ok=True)
    fd = os.open(lock, os.O_RDWR | os.O_CREAT, 0o600)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX)
        yield
    finally:
        os.close(fd)


def dispose_all(*, close: bool = True) -> None:
    """Drop pooled connections (between tests; ``close=False`` in a forked child).

    ``close=False`` forgets the inherited connections without closing them: they belong to
    the parent, which goes on using them.
    """
    for engine in _ENGINES:
        engine.dispose(close=close)
    _ENGINES.clear()
    get_engine.cache_clear()
    _sessionmaker.cache_clear()


def _after_fork_in_child() -> None:
    dispose_all(close=False)


os.register_at_fork(after_in_child=_after_fork_in_child)
