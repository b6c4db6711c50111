"""Everything a route receives through ``Depends``: settings, database session, object store,
the queue, the current token and the permission checks, as ``Annotated`` aliases.

Roles (SPEC section 7):

- ``capture``: a capture station; creates sessions and uploads, commits, and reads only its own
  sessions, uploads and the jobs of its sessions (others' are answered 404, not 403, so that
  their existence does not leak).
- ``staff`` and ``pipeline``: read everything; create scans, synthesis and render jobs; cancel
  and retry jobs.
- ``admin``: everything, and manages tokens and webhooks.

Tests override ``get_enqueue`` (and any other) through ``app.dependency_overrides``.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator
from typing import Annotated

from fastapi import Depends, Path, Request
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer
from sqlalchemy import or_, select
from sqlalchemy.orm import Session

from api.problems import Problem
from services.db.models import ApiToken, Artifact, CaptureSession, Job, Role, Upload
from services.db.session import make_session
from services.settings import Settings
from services.storage import LocalStore, S3Store
from services.tokens import authenticate

READ_ALL = (Role.staff, Role.pipeline, Role.admin)


def get_settings(request: Request) -> Settings:
    return request.app.state.settings


SettingsDep = Annotated[Settings, Depends(get_settings)]


def get_db(settings: SettingsDep) -> Iterator[Session]:
    db = make_session(settings.database_url)
    try:
        yield db
    finally:
        db.close()


DB = Annotated[Session, Depends(get_db)]


def get_store(request: Request) -> LocalStore | S3Store:
    return request.app.state.store


Store = Annotated[LocalStore | S3Store, Depends(get_store)]


def _send_to_queue(job_id: str, kind: str) -> None:
    from workers.dispatch import enqueue

    enqueue(job_id, kind)


def get_enqueue() -> Callable[[str, str], None]:
    """The function that sends a committed job to its queue: ``enqueue(job_id, kind)``."""
    return _send_to_queue


Enqueue = Annotated[Callable[[str, str], None], Depends(get_enqueue)]

_bearer = HTTPBearer(auto_error=False, description="An API token: `Authorization: Bearer mg_...`")


#: The 401 answers (detail, WWW-Authenticate), shared with ``api.middleware.BodyGateMiddleware``
#: which gives them before a request body is read.
NO_TOKEN = (
    "this route needs a bearer token (Authorization: Bearer mg_...)",
    'Bearer realm="microgeo"',
)
BAD_TOKEN = ("the bearer token is unknown or revoked", 'Bearer realm="microgeo", error="invalid_token"')


def forbidden_detail(role: Role, roles: tuple[Role, ...] | frozenset[Role]) -> str:
    names = ", ".join(r.value for r in Role if r in roles)
    return f"a {role.value} token may not do this (needs: {names})"


def current_token(
    db: DB, cred: Annotated[HTTPAuthorizationCredentials | None, Depends(_bearer)]
) -> ApiToken:
    if cred is None:
        raise Problem(401, NO_TOKEN[0], headers={"WWW-Authenticate": NO_TOKEN[1]})
    token = authenticate(db, cred.credentials)
    if token is None:
        raise Problem(401, BAD_TOKEN[0], headers={"WWW-Authenticate": BAD_TOKEN[1]})
    return token


CurrentToken = Annotated[ApiToken, Depends(current_token)]


def require_roles(*roles: Role) -> Callable[[ApiToken], ApiToken]:
    """A dependency that lets only tokens with one of ``roles`` through (403 otherwise)."""

    def check(token: CurrentToken) -> ApiToken:
        if token.role not in roles:
            raise Problem(403, forbidden_detail(token.role, roles))
        return token

    check.__name__ = f"require_{'_'.join(r.value for r in roles)}"
    check.roles = frozenset(roles)  # type: ignore[attr-defined]  (read by the body gate)
    return check


AnyToken = CurrentToken
CaptureToken = Annotated[ApiToken, Depends(require_roles(Role.capture, Role.admin))]
StaffToken = Annotated[ApiToken, Depends(require_roles(*READ_ALL))]
AdminToken = Annotated[ApiToken, Depends(require_roles(Role.admin))]


def sees_all(token: ApiToken) -> bool:
    return token.role != Role.capture


def visible_sessions(token: ApiToken):
    """A filter clause on CaptureSession for the sessions a token may see (None: all)."""
    return None if sees_all(token) else CaptureSession.owner_token_id == token.id


def visible_jobs(token: ApiToken):
    """A filter clause on Job: a capture token sees its own jobs and those of its sessions."""
    if sees_all(token):
        return None
    own_sessions = select(CaptureSession.id).where(CaptureSession.owner_token_id == token.id)
    return or_(Job.owner_token_id == token.id, Job.session_id.in_(own_sessions))


IdPath = Annotated[str, Path(min_length=1, max_length=64, pattern=r"^[A-Za-z0-9_-]+$")]


def load_session(session_id: IdPath, db: DB, token: CurrentToken) -> CaptureSession:
    s = db.get(CaptureSession, session_id)
    if s is None or (not sees_all(token) and s.owner_token_id != token.id):
        raise Problem(404, f"no session {session_id}")
    return s


def load_job(job_id: IdPath, db: DB, token: CurrentToken) -> Job:
    job = db.get(Job, job_id)
    if job is None or not job_visible(db, token, job):
        raise Problem(404, f"no job {job_id}")
    return job


def job_visible(db: Session, token: ApiToken, job: Job) -> bool:
    if sees_all(token) or job.owner_token_id == token.id:
        return True
    if job.session_id:
        s = db.get(CaptureSession, job.session_id)
        return s is not None and s.owner_token_id == token.id
    return False


def load_upload(upload_id: IdPath, db: DB, token: CaptureToken) -> Upload:
    up = db.get(Upload, upload_id)
    if up is None or (token.role != Role.admin and up.owner_token_id != token.id):
        raise Problem(404, f"no upload {upload_id}")
    return up


def load_artifact(artifact_id: IdPath, db: DB, token: CurrentToken) -> Artifact:
    art = db.get(Artifact, artifact_id)
    if art is not None and not sees_all(token):
        job = db.get(Job, art.job_id) if art.job_id else None
        if job is None or not job_visible(db, token, job):
            art = None
    if art is None:
        raise Problem(404, f"no artifact {artifact_id}")
    return art


SessionForToken = Annotated[CaptureSession, Depends(load_session)]
JobForToken = Annotated[Job, Depends(load_job)]
UploadForToken = Annotated[Upload, Depends(load_upload)]
ArtifactForToken = Annotated[Artifact, Depends(load_artifact)]
