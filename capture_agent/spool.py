"""The agent's durable local spool: SQLite in the agent home, beside the session folders.

Layout of the agent home::

    spool.db                    sessions and per-frame upload progress (this module)
    incoming/<local_id>.partial a capture in progress (removed if the capture fails)
    sessions/<local_id>/        a finished capture: session.json and its frames

A capture is written under ``incoming/`` and renamed into ``sessions/`` only when the last
frame and the manifest are on disk, so ``sessions/`` never holds half a session; the spool
row is inserted right after the rename, and ``Spool.recover()`` (run on every open) adopts a
folder whose row was lost in a crash and deletes leftover ``.partial`` folders, except those a
capture in another process is still writing (it holds an ``flock`` on the folder's ``.lock``).

Session states in the spool (``SpoolState``; not the server's ``services.db.models.SessionState``),
in order::

    spooled -> created -> uploaded -> committed -> verified [-> deleted]
                                   \\-> rejected (the server refused it; needs an operator)

``created``: the server knows the session (its id is stored); ``uploaded``: every frame's
upload is complete; ``committed``: the commit was accepted (job id stored); ``verified``: the
server lists every frame complete with our sha256 and the session committed; ``deleted``: the
local folder was removed after verification (only with ``delete_after_verify``).

Each frame row keeps its tus upload URL (stored before the first byte is sent) and the last
offset the server confirmed; after a restart the uploader asks the server (HEAD) for the
offset, so the stored one is only a progress hint. Every change is its own committed
transaction (WAL journal, synchronous=FULL): a killed agent loses nothing it was told.
"""

from __future__ import annotations

import enum
import fcntl
import json
import os
import shutil
import sqlite3
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Self

SCHEMA_VERSION = 1

_SCHEMA = """
CREATE TABLE IF NOT EXISTS sessions (
    local_id TEXT PRIMARY KEY,
    client_session_id TEXT NOT NULL UNIQUE,
    folder TEXT NOT NULL,
    state TEXT NOT NULL,
    server_id TEXT,
    job_id TEXT,
    job_url TEXT,
    attempts INTEGER NOT NULL DEFAULT 0,
    last_error TEXT,
    created_at REAL NOT NULL,
    updated_at REAL NOT NULL
);
CREATE TABLE IF NOT EXISTS frames (
    local_id TEXT NOT NULL REFERENCES sessions(local_id) ON DELETE CASCADE,
    idx INTEGER NOT NULL,
    file TEXT NOT NULL,
    size INTEGER NOT NULL,
    sha256 TEXT NOT NULL,
    upload_url TEXT,
    offset INTEGER NOT NULL DEFAULT 0,
    state TEXT NOT NULL DEFAULT 'pending',
    PRIMARY KEY (local_id, file)
);
CREATE INDEX IF NOT EXISTS ix_sessions_state ON sessions(state);
"""


class SpoolState(str, enum.Enum):
    spooled = "spooled"
    created = "created"
    uploaded = "uploaded"
    committed = "committed"
    verified = "verified"
    deleted = "deleted"
    rejected = "rejected"

    @property
    def pending(self) -> bool:
        """Work left for ``agent push``."""
        return self in (SpoolState.spooled, SpoolState.created, SpoolState.uploaded,
                        SpoolState.committed)


class FrameState(str, enum.Enum):
    pending = "pending"
    uploading = "uploading"
    complete = "complete"


@dataclass(frozen=True)
class SpooledSession:
    local_id: str
    client_session_id: str
    folder: Path
    state: SpoolState
    server_id: str | None
    job_id: str | None
    job_url: str | None
    attempts: int
    last_error: str | None
    created_at: float
    updated_at: float


@dataclass(frozen=True)
class SpooledFrame:
    local_id: str
    idx: int
    file: str
    size: int
    sha256: str
    upload_url: str | None
    offset: int
    state: FrameState


class Spool:
    """The spool database; one per agent home. Thread-safe (one connection, one lock)."""

    def __init__(self, home: str | os.PathLike):
        self.home = Path(home)
        self.sessions_dir = self.home / "sessions"
        self.incoming_dir = self.home / "incoming"
        self.sessions_dir.mkdir(parents=True, exist_ok=True)
        self.incoming_dir.mkdir(parents=True, exist_ok=True)
        self.path = self.home / "spool.db"
        self._lock = threading.RLock()
        self._partial_locks: dict[Path, int] = {}
        self._db = sqlite3.connect(self.path, timeout=30.0, isolation_level=None,
                                   check_same_thread=False)
        self._db.row_factory = sqlite3.Row
        self._db.execute("PRAGMA journal_mode=WAL")
        self._db.execute("PRAGMA synchronous=FULL")
        self._db.execute("PRAGMA foreign_keys=ON")
        version = self._db.execute("PRAGMA user_version").fetchone()[0]
        if version > SCHEMA_VERSION:
            raise RuntimeError(f"{self.path} has spool schema {version}; this agent knows {SCHEMA_VERSION}")
        self._db.executescript(_SCHEMA)  # idempotent (IF NOT EXISTS); its own transaction
        self._db.execute(f"PRAGMA user_version={SCHEMA_VERSION}")
        self.recover()

    def close(self) -> None:
        with self._lock:
            self._db.close()

    def __enter__(self) -> Self:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    @contextmanager
    def _tx(self) -> Iterator[sqlite3.Connection]:
        with self._lock:
            self._db.execute("BEGIN IMMEDIATE")
            try:
                yield self._db
            except BaseException:
                self._db.execute("ROLLBACK")
                raise
            self._db.execute("COMMIT")

    # -- captures --------------------------------------------------------------------------
    def new_partial(self, local_id: str) -> Path:
        """A fresh folder for a capture in progress, locked (``flock``) while this spool is
        writing it, so that another agent process's ``recover`` leaves it alone."""
        path = self.incoming_dir / f"{local_id}.partial"
        if path.exists():
            shutil.rmtree(path)
        path.mkdir(parents=True)
        fd = os.open(path / ".lock", os.O_RDWR | os.O_CREAT, 0o600)
        fcntl.flock(fd, fcntl.LOCK_EX)
        self._partial_locks[path] = fd
        return path

    def _unlock(self, partial: Path) -> None:
        fd = self._partial_locks.pop(partial, None)
        if fd is not None:
            os.close(fd)

    def discard_partial(self, partial: Path) -> None:
        shutil.rmtree(partial, ignore_errors=True)
        self._unlock(partial)

    def add_session(self, partial: Path, local_id: str) -> SpooledSession:
        """Move a finished capture folder into the spool and record it (state ``spooled``)."""
        dest = self.sessions_dir / local_id
        if dest.exists():
            raise FileExistsError(f"spool already holds a session folder {dest}")
        _fsync_tree(partial)
        os.replace(partial, dest)  # with its lock: recover() never sees it unlocked in incoming/
        (dest / ".lock").unlink(missing_ok=True)
        self._unlock(partial)
        _fsync_dir(self.sessions_dir)
        return self._adopt(dest)

    def _adopt(self, folder: Path) -> SpooledSession:
        manifest = json.loads((folder / "session.json").read_text())
        local_id = folder.name
        now = time.time()
        with self._tx() as db:
            if db.execute("SELECT 1 FROM sessions WHERE local_id = ?", (local_id,)).fetchone():
                return self.session(local_id)  # another agent process adopted it first
            db.execute(
                "INSERT INTO sessions (local_id, client_session_id, folder, state, created_at, updated_at) "
                "VALUES (?, ?, ?, ?, ?, ?)",
                (local_id, manifest["client_session_id"], str(folder), SpoolState.spooled.value, now, now))
            for i, fr in enumerate(manifest["frames"]):
                size = (folder / fr["file"]).stat().st_size
                db.execute("INSERT INTO frames (local_id, idx, file, size, sha256) VALUES (?, ?, ?, ?, ?)",
                           (local_id, i, fr["file"], size, fr["sha256"]))
        return self.session(local_id)

    def recover(self) -> list[str]:
        """Delete partial captures nobody is writing; adopt finished folders that have no row."""
        for p in self.incoming_dir.glob("*.partial"):
            if p in self._partial_locks:
                continue
            try:
                fd = os.open(p / ".lock", os.O_RDWR | os.O_CREAT, 0o600)
            except OSError:
                continue  # gone meanwhile (renamed into sessions/), or not ours to judge
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                continue  # a capture in another process is writing it
            finally:
                os.close(fd)
            shutil.rmtree(p, ignore_errors=True)
        adopted = []
        known = {s.local_id for s in self.sessions()}
        for folder in sorted(self.sessions_dir.iterdir()):
            if folder.is_dir() and folder.name not in known and (folder / "session.json").is_file():
                self._adopt(folder)
                adopted.append(folder.name)
        return adopted

    # -- queries ---------------------------------------------------------------------------
    def session(self, local_id: str) -> SpooledSession:
        with self._lock:
            row = self._db.execute("SELECT * FROM sessions WHERE local_id = ?", (local_id,)).fetchone()
        if row is None:
            raise LookupError(f"no spooled session {local_id!r}")
        return _session(row)

    def find(self, key: str) -> SpooledSession:
        """A session by local id, client_session_id or server id."""
        with self._lock:
            row = self._db.execute(
                "SELECT * FROM sessions WHERE local_id = ? OR client_session_id = ? OR server_id = ?",
                (key, key, key)).fetchone()
        if row is None:
            raise LookupError(f"no spooled session {key!r}")
        return _session(row)

    def sessions(self, *, pending: bool = False) -> list[SpooledSession]:
        with self._lock:
            rows = self._db.execute("SELECT * FROM sessions ORDER BY created_at, local_id").fetchall()
        out = [_session(r) for r in rows]
        return [s for s in out if s.state.pending] if pending else out

    def frames(self, local_id: str) -> list[SpooledFrame]:
        with self._lock:
            rows = self._db.execute("SELECT * FROM frames WHERE local_id = ? ORDER BY idx", (local_id,)).fetchall()
        return [_frame(r) for r in rows]

    def bytes_pending(self, local_id: str) -> tuple[int, int]:
        """(confirmed bytes, total bytes) of a session's frames."""
        frames = self.frames(local_id)
        done = sum(f.size if f.state == FrameState.complete else f.offset for f in frames)
        return done, sum(f.size for f in frames)

    # -- updates ---------------------------------------------------------------------------
    def update_session(self, local_id: str, **fields: Any) -> None:
        allowed = {"state", "server_id", "job_id", "job_url", "attempts", "last_error"}
        bad = set(fields) - allowed
        if bad:
            raise ValueError(f"cannot update {sorted(bad)}")
        if "state" in fields:
            fields["state"] = SpoolState(fields["state"]).value
        fields["updated_at"] = time.time()
        cols = ", ".join(f"{k} = ?" for k in fields)
        with self._tx() as db:
            db.execute(f"UPDATE sessions SET {cols} WHERE local_id = ?", (*fields.values(), local_id))

    def note_attempt(self, local_id: str, error: str | None) -> None:
        with self._tx() as db:
            db.execute("UPDATE sessions SET attempts = attempts + 1, last_error = ?, updated_at = ? "
                       "WHERE local_id = ?", (error, time.time(), local_id))

    def update_frame(self, local_id: str, file: str, **fields: Any) -> None:
        allowed = {"upload_url", "offset", "state"}
        bad = set(fields) - allowed
        if bad:
            raise ValueError(f"cannot update {sorted(bad)}")
        if "state" in fields:
            fields["state"] = FrameState(fields["state"]).value
        cols = ", ".join(f"{k} = ?" for k in fields)
        with self._tx() as db:
            db.execute(f"UPDATE frames SET {cols} WHERE local_id = ? AND file = ?",
                       (*fields.values(), local_id, file))

    def delete_local(self, local_id: str) -> None:
        """Remove a verified session's folder; the row stays as a record (state ``deleted``)."""
        s = self.session(local_id)
        if s.state != SpoolState.verified:
            raise RuntimeError(f"session {local_id} is {s.state.value}, only verified sessions are deleted")
        shutil.rmtree(s.folder, ignore_errors=True)
        self.update_session(local_id, state=SpoolState.deleted)


def _session(row: sqlite3.Row) -> SpooledSession:
    return SpooledSession(row["local_id"], row["client_session_id"], Path(row["folder"]),
                          SpoolState(row["state"]), row["server_id"], row["job_id"], row["job_url"],
                          row["attempts"], row["last_error"], row["created_at"], row["updated_at"])


def _frame(row: sqlite3.Row) -> SpooledFrame:
    return SpooledFrame(row["local_id"], row["idx"], row["file"], row["size"], row["sha256"],
                        row["upload_url"], row["offset"], FrameState(row["state"]))


def _fsync_dir(path: Path) -> None:
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def _fsync_tree(folder: Path) -> None:
    for p in folder.rglob("*"):
        if p.is_file():
            with open(p, "rb") as f:
                os.fsync(f.fileno())
    _fsync_dir(folder)
