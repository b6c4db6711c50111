"""Database models (SQLAlchemy 2, declarative with type annotations).

Schema changes go through numbered Alembic migrations in ``services/db/migrations``.
"""

from __future__ import annotations

import enum
import uuid
from datetime import UTC, datetime
from typing import Any, ClassVar

from sqlalchemy import (
    JSON,
    BigInteger,
    Boolean,
    DateTime,
    Enum,
    Float,
    ForeignKey,
    Index,
    Integer,
    String,
    Text,
    UniqueConstraint,
    false,
)
from sqlalchemy.orm import DeclarativeBase, Mapped, mapped_column, relationship


def utcnow() -> datetime:
    return datetime.now(UTC)


def new_id() -> str:
    return uuid.uuid4().hex


class Base(DeclarativeBase):
    type_annotation_map: ClassVar[dict] = {dict[str, Any]: JSON, list[Any]: JSON}


class Role(str, enum.Enum):
    """API token roles (SPEC section 7)."""

    capture = "capture"
    staff = "staff"
    pipeline = "pipeline"
    admin = "admin"


class JobState(str, enum.Enum):
    """The job life cycle: the contract between API, workers and dashboard.

    queued -> running -> succeeded | failed | cancelled. A running job asked to cancel stays
    running until its task notices (at its next progress report) and ends as cancelled.
    ``retry`` puts a failed or cancelled job back to queued with attempts + 1.
    """

    queued = "queued"
    running = "running"
    succeeded = "succeeded"
    failed = "failed"
    cancelled = "cancelled"

    @property
    def finished(self) -> bool:
        return self in (JobState.succeeded, JobState.failed, JobState.cancelled)


class SessionState(str, enum.Enum):
    """Capture session life cycle: open (uploading) -> committed -> measured | failed."""

    open = "open"
    committed = "committed"
    measured = "measured"
    failed = "failed"


class UploadState(str, enum.Enum):
    in_progress = "in_progress"
    complete = "complete"  # all bytes received and the sha256 verified
    failed = "failed"


def _ts() -> Mapped[datetime]:
    return mapped_column(DateTime(timezone=True), default=utcnow, nullable=False)


class ApiToken(Base):
    __tablename__ = "api_tokens"
    id: Mapped[str] = mapped_column(String(32), primary_key=True, default=new_id)
    name: Mapped[str] = mapped_column(String(200), default="")
    role: Mapped[Role] = mapped_column(Enum(Role, native_enum=False, length=16))
    token_hash: Mapped[str] = mapped_column(String(64), unique=True, index=True)
    prefix: Mapped[str] = mapped_column(String(16))
    created_at: Mapped[datetime] = _ts()
    revoked_at: Mapped[datetime | None] = mapped_column(DateTime(timezone=True), nullable=True)


class Subject(Base):
    __tablename__ = "subjects"
    id: Mapped[str] = mapped_column(String(100), primary_key=True)
    created_at: Mapped[datetime] = _ts()


class CaptureSession(Base):
    __tablename__ = "capture_sessions"
    __table_args__ = (UniqueConstraint("owner_token_id", "client_session_id", name="uq_session_owner_client"),)
    id: Mapped[str] = mapped_column(String(32), primary_key=True, default=new_id)
    client_session_id: Mapped[str] = mapped_column(String(200))
    owner_token_id: Mapped[str] = mapped_column(ForeignKey("api_tokens.id"), index=True)
    subject_id: Mapped[str] = mapped_column(ForeignKey("subjects.id"), index=True)
    region: Mapped[str] = mapped_column(String(40), index=True)
    rig_kind: Mapped[str] = mapped_column(String(40))
    manifest: Mapped[dict[str, Any]] = mapped_column(JSON)
    state: Mapped[SessionState] = mapped_column(Enum(SessionState, native_enum=False, length=16), default=SessionState.open)
    measure_job_id: Mapped[str | None] = mapped_column(String(32), nullable=True)
    exemplar_id: Mapped[str | None] = mapped_column(String(32), nullable=True)
    created_at: Mapped[datetime] = _ts()
    committed_at: Mapped[datetime | None] = mapped_column(DateTime(timezone=True), nullable=True)
    frames: Mapped[list[Frame]] = relationship(back_populates="session", order_by="Frame.index", cascade="all, delete-orphan")


class Frame(Base):
    """One frame the manifest lists; it is complete once its upload has been verified."""

    __tablename__ = "frames"
    __table_args__ = (UniqueConstraint("session_id", "file", name="uq_frame_session_file"),)
    id: Mapped[int] = mapped_column(Integer, primary_key=True, autoincrement=True)
    session_id: Mapped[str] = mapped_column(ForeignKey("capture_sessions.id", ondelete="CASCADE"), index=True)
    index: Mapped[int] = mapped_column(Integer)
    file: Mapped[str] = mapped_column(String(255))
    condition: Mapped[str] = mapped_column(String(40))
    polarization: Mapped[str] = mapped_column(String(16))
    sha256: Mapped[str] = mapped_column(String(64))
    size: Mapped[int | None] = mapped_column(BigInteger, nullable=True)
    object_key: Mapped[str | None] = mapped_column(String(200), nullable=True)
    session: Mapped[CaptureSession] = relationship(back_populates="frames")


class Upload(Base):
    """A resumable (tus 1.0) upload of one frame."""

    __tablename__ = "uploads"
    id: Mapped[str] = mapped_column(String(32), primary_key=True, default=new_id)
    session_id: Mapped[str | None] = mapped_column(ForeignKey("capture_sessions.id", ondelete="CASCADE"), index=True, nullable=True)
    owner_token_id: Mapped[str] = mapped_column(ForeignKey("api_tokens.id"), index=True)
    file: Mapped[str] = mapped_column(String(255), default="")
    length: Mapped[int] = mapped_column(BigInteger)
    offset: Mapped[int] = mapped_column(BigInteger, default=0)
    sha256: Mapped[str | None] = mapped_column(String(64), nullable=True)
    state: Mapped[UploadState] = mapped_column(Enum(UploadState, native_enum=False, length=16), default=UploadState.in_progress)
    object_key: Mapped[str | None] = mapped_column(String(200), nullable=True)
    meta: Mapped[dict[str, Any]] = mapped_column(JSON, default=dict)
    created_at: Mapped[datetime] = _ts()
    updated_at: Mapped[datetime] = _ts()


class Exemplar(Base):
    """A measured skin patch (SPEC section 5)."""

    __tablename__ = "exemplars"
    id: Mapped[str] = mapped_column(String(32), primary_key=True, default=new_id)
    subject_id: Mapped[str] = mapped_column(ForeignKey("subjects.id"), index=True)
    region: Mapped[str] = mapped_column(String(40), index=True)
    pixel_size_um: Mapped[float] = mapped_column(Float)
    width: Mapped[int] = mapped_column(Integer)
    height: Mapped[int] = mapped_column(Integer)
    brdf: Mapped[dict[str, Any]] = mapped_column(JSON, default=dict)
    maps: Mapped[dict[str, Any]] = mapped_column(JSON, default=dict)  # name -> artifact id
    report: Mapped[dict[str, Any]] = mapped_column(JSON, default=dict)
    session_id: Mapped[str | None] = mapped_column(ForeignKey("capture_sessions.id"), nullable=True)
    job_id: Mapped[str | None] = mapped_column(String(32), nullable=True, unique=True)
    # The token that uploaded it (POST /v1/exemplars, import with a token); None: measured or
    # imported on the server (only an admin deletes it).
    owner_token_id: Mapped[str | None] = mapped_column(String(32), nullable=True)
    created_at: Mapped[datetime] = _ts()


class FaceScan(Base):
    """A facial scan's mesostructure (displacement, region mask, optional specular albedo)."""

    __tablename__ = "face_scans"
    id: Mapped[str] = mapped_column(String(32), primary_key=True, default=new_id)
    name: Mapped[str] = mapped_column(String(200))
    subject_id: Mapped[str | None] = mapped_column(ForeignKey("subjects.id"), nullable=True)
    pixel_size_um: Mapped[float] = mapped_column(Float)
    width: Mapped[int] = mapped_column(Integer)
    height: Mapped[int] = mapped_column(Integer)
    maps: Mapped[dict[str, Any]] = mapped_column(JSON, default=dict)  # displacement, mask, specular_albedo
    meta: Mapped[dict[str, Any]] = mapped_column(JSON, default=dict)
    owner_token_id: Mapped[str | None] = mapped_column(String(32), nullable=True)  # its uploader
    created_at: Mapped[datetime] = _ts()


class Job(Base):
    __tablename__ = "jobs"
    __table_args__ = (Index("ix_jobs_state_created", "state", "created_at"),)
    id: Mapped[str] = mapped_column(String(32), primary_key=True, default=new_id)
    kind: Mapped[str] = mapped_column(String(40), index=True)  # measure, synthesis, synthesis_tile, stitch, render, demo
    queue: Mapped[str] = mapped_column(String(40))
    state: Mapped[JobState] = mapped_column(Enum(JobState, native_enum=False, length=16), default=JobState.queued, index=True)
    progress: Mapped[float] = mapped_column(Float, default=0.0)
    message: Mapped[str] = mapped_column(Text, default="")
    log: Mapped[str] = mapped_column(Text, default="")
    params: Mapped[dict[str, Any]] = mapped_column(JSON, default=dict)
    result: Mapped[dict[str, Any]] = mapped_column(JSON, default=dict)
    error: Mapped[str | None] = mapped_column(Text, nullable=True)
    attempts: Mapped[int] = mapped_column(Integer, default=0)
    cancel_requested: Mapped[bool] = mapped_column(Boolean, default=False)
    parent_id: Mapped[str | None] = mapped_column(ForeignKey("jobs.id"), nullable=True, index=True)
    owner_token_id: Mapped[str | None] = mapped_column(ForeignKey("api_tokens.id"), nullable=True)
    subject_id: Mapped[str | None] = mapped_column(String(100), nullable=True, index=True)
    session_id: Mapped[str | None] = mapped_column(String(32), nullable=True, index=True)
    worker: Mapped[str | None] = mapped_column(String(200), nullable=True)
    created_at: Mapped[datetime] = _ts()
    started_at: Mapped[datetime | None] = mapped_column(DateTime(timezone=True), nullable=True)
    finished_at: Mapped[datetime | None] = mapped_column(DateTime(timezone=True), nullable=True)
    heartbeat_at: Mapped[datetime | None] = mapped_column(DateTime(timezone=True), nullable=True)
    timings: Mapped[dict[str, Any]] = mapped_column(JSON, default=dict)


class Artifact(Base):
    """A stored file (map, preview, report) in the object store, owned by a job or exemplar."""

    __tablename__ = "artifacts"
    id: Mapped[str] = mapped_column(String(32), primary_key=True, default=new_id)
    name: Mapped[str] = mapped_column(String(255))
    kind: Mapped[str] = mapped_column(String(40))
    key: Mapped[str] = mapped_column(String(200))
    size: Mapped[int] = mapped_column(BigInteger)
    content_type: Mapped[str] = mapped_column(String(100), default="application/octet-stream")
    job_id: Mapped[str | None] = mapped_column(ForeignKey("jobs.id"), nullable=True, index=True)
    exemplar_id: Mapped[str | None] = mapped_column(ForeignKey("exemplars.id"), nullable=True, index=True)
    scan_id: Mapped[str | None] = mapped_column(ForeignKey("face_scans.id"), nullable=True, index=True)
    meta: Mapped[dict[str, Any]] = mapped_column(JSON, default=dict)
    created_at: Mapped[datetime] = _ts()


class Webhook(Base):
    __tablename__ = "webhooks"
    id: Mapped[str] = mapped_column(String(32), primary_key=True, default=new_id)
    url: Mapped[str] = mapped_column(String(2000))
    events: Mapped[list[Any]] = mapped_column(JSON, default=list)  # e.g. ["job.succeeded", "job.failed"]
    secret: Mapped[str] = mapped_column(String(100))
    active: Mapped[bool] = mapped_column(Boolean, default=True)
    owner_token_id: Mapped[str | None] = mapped_column(ForeignKey("api_tokens.id"), nullable=True)
    created_at: Mapped[datetime] = _ts()
    last_status: Mapped[str | None] = mapped_column(String(200), nullable=True)
    # Child jobs' (synthesis tiles, the stitch) events too; by default only root jobs'.
    include_children: Mapped[bool] = mapped_column(Boolean, default=False, server_default=false())


class IdempotencyKey(Base):
    """An ``Idempotency-Key`` of a POST (scans, synthesis, renders), per token and operation.

    ``status`` is None while the first request runs; then its answer's status and the id of
    what it made (``resource_id``), replayed for the same key and body until ``expires_at``.
    """

    __tablename__ = "idempotency_keys"
    __table_args__ = (UniqueConstraint("token_id", "operation", "key", name="uq_idempotency_key"),)
    id: Mapped[int] = mapped_column(Integer, primary_key=True, autoincrement=True)
    token_id: Mapped[str] = mapped_column(ForeignKey("api_tokens.id", ondelete="CASCADE"), index=True)
    operation: Mapped[str] = mapped_column(String(64))
    key: Mapped[str] = mapped_column(String(255))
    fingerprint: Mapped[str] = mapped_column(String(64))  # sha256 of the request's content
    status: Mapped[int | None] = mapped_column(Integer, nullable=True)
    resource_id: Mapped[str | None] = mapped_column(String(32), nullable=True)
    created_at: Mapped[datetime] = _ts()
    expires_at: Mapped[datetime] = mapped_column(DateTime(timezone=True), index=True)
