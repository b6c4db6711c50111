"""Push spooled sessions to the API: idempotent session create, tus 1.0 uploads, commit, verify.

The agent talks to the server only through the public HTTP API (``/v1``):

1. ``POST /v1/sessions`` with the session's ``session.json``: idempotent by
   ``client_session_id`` (201 created, 200 the same session again, 409 a different session
   under that id: the session is ``rejected``). The server's session id goes into the spool.
2. For each frame, a tus 1.0 upload (core, creation, checksum): ``POST /v1/uploads`` with
   ``Upload-Length`` and ``Upload-Metadata`` (``session_id``, ``filename``, ``sha256`` of the
   whole file); the upload URL is stored in the spool *before* the first byte is sent. Then
   ``PATCH`` chunks of ``chunk_bytes`` at ``Upload-Offset`` with ``Upload-Checksum: sha256
   <base64 digest of the chunk>``. After any failure the uploader asks ``HEAD`` for the offset
   the server holds and goes on from there; an upload the server no longer knows (404/410) is
   created again. The server checks the whole file's sha256 when the last byte arrives.
3. ``POST /v1/sessions/{id}/commit`` -> 202 with ``Location: /v1/jobs/{job_id}``.
4. ``GET /v1/sessions/{id}``: every frame complete with our sha256 and the session
   committed -> ``verified``; only then, and only with ``delete_after_verify``, is the local
   folder deleted.

Retries: connection errors, timeouts, 5xx, 429 and tus 409 (offset mismatch) / 460 (checksum
mismatch) are retried with exponential backoff and jitter (delay for attempt k: ``c/2 +
uniform(0, c/2)`` with ``c = min(retry_max_s, retry_base_s * 2**k)``; ``Retry-After`` is
honoured), and the count starts again whenever an upload makes progress. After
``max_retries`` failures in a row the session stays in the spool (its last error recorded) for
the next ``agent push``. 401/403 stop the push (the token is wrong); other 4xx answers mark the
session ``rejected`` with the server's problem detail.

Why our own tus client rather than tuspy: the per-chunk ``Upload-Checksum``, resuming from an
upload URL kept in our own SQLite spool, and one retry policy across session create, PATCH,
HEAD and commit are each a few lines here, and each would be a subclass or a patch of tuspy's
internals; httpx is already a dependency.
"""

from __future__ import annotations

import base64
import hashlib
import json
import logging
import random
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Self
from urllib.parse import urljoin

import httpx

from capture_agent.config import AgentSettings
from capture_agent.spool import FrameState, Spool, SpooledFrame, SpooledSession, SpoolState
from services.progress import Progress

log = logging.getLogger(__name__)

TUS_VERSION = "1.0.0"
RETRY_STATUS = frozenset({423, 429, 500, 502, 503, 504})  # 423: a cut PATCH still holds the upload


class UploadError(Exception):
    """A push that did not finish."""


class TransientUploadError(UploadError):
    """Retries exhausted on errors that may go away (network, server down); try again later."""


class RejectedError(UploadError):
    """The server refused the session for good (4xx with a problem detail)."""


class AuthError(UploadError):
    """The server refused the token (401/403): no session can be pushed."""


def _problem(resp: httpx.Response) -> str:
    try:
        doc = resp.json()
    except ValueError:
        return f"HTTP {resp.status_code}: {resp.text[:200]}"
    if isinstance(doc, dict):
        title = doc.get("title") or ""
        detail = doc.get("detail") or ""
        if not isinstance(detail, str):
            detail = json.dumps(detail)[:300]
        return f"HTTP {resp.status_code} {title}: {detail}".strip().rstrip(":")
    return f"HTTP {resp.status_code}"


def _b64(s: str | bytes) -> str:
    return base64.b64encode(s.encode() if isinstance(s, str) else s).decode("ascii")


@dataclass
class RetryPolicy:
    max_retries: int = 8
    base_s: float = 0.5
    max_s: float = 30.0

    def delay(self, attempt: int, rng: random.Random, retry_after: float | None = None) -> float:
        cap = min(self.max_s, self.base_s * (2 ** attempt))
        d = cap / 2 + rng.uniform(0, cap / 2)
        if retry_after is not None:
            d = max(d, min(retry_after, self.max_s))
        return d


class _Transient(Exception):
    def __init__(self, message: str, retry_after: float | None = None):
        super().__init__(message)
        self.retry_after = retry_after


class ApiClient:
    """httpx with the bearer token, tus headers and the retry policy."""

    def __init__(self, settings: AgentSettings, *, transport: httpx.BaseTransport | None = None,
                 sleep: Callable[[float], None] = time.sleep, rng: random.Random | None = None):
        self.settings = settings
        self.base_url = settings.api_url
        self.policy = RetryPolicy(settings.max_retries, settings.retry_base_s, settings.retry_max_s)
        self.sleep = sleep
        self.rng = rng or random.Random()
        headers = {"Tus-Resumable": TUS_VERSION, "User-Agent": "microgeo-capture-agent/1"}
        if settings.token:
            headers["Authorization"] = f"Bearer {settings.token}"
        self.http = httpx.Client(base_url=self.base_url, headers=headers,
                                 timeout=httpx.Timeout(settings.timeout_s), transport=transport)

    def close(self) -> None:
        self.http.close()

    def url(self, path_or_url: str, *, base: str | None = None) -> str:
        return urljoin((base or self.base_url) + "/", path_or_url)

    def once(self, method: str, url: str, **kwargs: Any) -> httpx.Response:
        """One request; transport errors and retryable statuses become ``_Transient``."""
        try:
            resp = self.http.request(method, url, **kwargs)
        except httpx.TransportError as exc:
            raise _Transient(f"{method} {url}: {type(exc).__name__}: {exc}") from None
        if resp.status_code in RETRY_STATUS:
            retry_after = None
            try:
                retry_after = float(resp.headers.get("Retry-After", ""))
            except ValueError:
                pass
            raise _Transient(f"{method} {url}: {_problem(resp)}", retry_after)
        if resp.status_code in (401, 403):
            raise AuthError(f"{method} {url}: the server refused the token ({_problem(resp)}); "
                            "check MICROGEO_TOKEN (role capture)")
        return resp

    def request(self, method: str, url: str, **kwargs: Any) -> httpx.Response:
        """A request retried with backoff (only for requests that are safe to repeat)."""
        return self.retrying(lambda: self.once(method, url, **kwargs), f"{method} {url}")

    def retrying(self, fn: Callable[[], Any], what: str) -> Any:
        attempt = 0
        while True:
            try:
                return fn()
            except _Transient as exc:
                if attempt >= self.policy.max_retries:
                    raise TransientUploadError(f"{what}: gave up after {attempt + 1} attempts: {exc}") from None
                d = self.policy.delay(attempt, self.rng, exc.retry_after)
                log.info("%s failed (%s); retry %d in %.2f s", what, exc, attempt + 1, d)
                self.sleep(d)
                attempt += 1


@dataclass
class PushResult:
    local_id: str
    client_session_id: str
    state: SpoolState
    server_id: str | None = None
    job_id: str | None = None
    error: str | None = None


@dataclass
class PushReport:
    results: list[PushResult] = field(default_factory=list)

    @property
    def ok(self) -> bool:
        return all(r.error is None for r in self.results)


def _frame_complete(item: dict[str, Any]) -> bool:
    """Whether the server lists a frame as uploaded and verified (tolerant of field names)."""
    for key in ("uploaded", "complete", "verified"):  # the API's FrameOut: "uploaded"
        if key in item:
            return bool(item[key])
    for key in ("upload_state", "state", "status"):
        v = item.get(key)
        if isinstance(v, str):
            return v in ("complete", "completed", "verified")
    upload = item.get("upload")
    if isinstance(upload, dict):
        return _frame_complete(upload)
    return False


def server_frames(doc: dict[str, Any]) -> dict[str, tuple[bool, str | None]]:
    """{file: (complete, sha256)} from a ``GET /v1/sessions/{id}`` document."""
    out = {}
    for item in doc.get("frames") or []:
        if isinstance(item, dict) and isinstance(item.get("file"), str):
            out[item["file"]] = (_frame_complete(item), item.get("sha256"))
    return out


def _server_state(doc: dict[str, Any]) -> str:
    v = doc.get("state") or doc.get("status") or ""
    return str(v)


class Uploader:
    """Pushes the spool's pending sessions through the API.

    Parameters
    ----------
    settings : the agent settings (API URL, token, chunk size, retry policy, deletion).
    spool : the spool of the agent home.
    transport : an httpx transport (tests).
    sleep : the sleep used between retries (tests make it instant).
    """

    def __init__(self, settings: AgentSettings, spool: Spool, *,
                 transport: httpx.BaseTransport | None = None,
                 sleep: Callable[[float], None] = time.sleep, rng: random.Random | None = None):
        self.settings = settings
        self.spool = spool
        self.api = ApiClient(settings, transport=transport, sleep=sleep, rng=rng)

    def close(self) -> None:
        self.api.close()

    def __enter__(self) -> Self:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # -- the whole spool -------------------------------------------------------------------
    def push_all(self, progress: Progress | None = None) -> PushReport:
        """Push every pending session, oldest first; ``AuthError`` stops at once."""
        report = PushReport()
        if self.settings.delete_after_verify:  # verified before deletion was switched on
            for s in self.spool.sessions():
                if s.state == SpoolState.verified:
                    self.spool.delete_local(s.local_id)
        pending = self.spool.sessions(pending=True)
        totals = {s.local_id: self.spool.bytes_pending(s.local_id)[1] or 1 for s in pending}
        grand = sum(totals.values()) or 1
        done_before = 0

        for s in pending:
            def sub(fraction: float, message: str = "", _base=done_before, _n=totals[s.local_id]) -> None:
                if progress is not None:
                    progress((_base + fraction * _n) / grand, message)

            report.results.append(self.push_session(s.local_id, progress=sub))
            done_before += totals[s.local_id]
        if progress is not None:
            progress(1.0, f"{len(report.results)} session(s)")
        return report

    def push_session(self, local_id: str, progress: Progress | None = None) -> PushResult:
        """Push one session as far as it goes; failures are recorded in the spool and returned."""
        s = self.spool.session(local_id)
        try:
            self._push(s, progress)
        except AuthError:
            raise
        except RejectedError as exc:
            self.spool.update_session(local_id, state=SpoolState.rejected, last_error=str(exc))
        except (TransientUploadError, OSError) as exc:
            self.spool.note_attempt(local_id, str(exc))
        s2 = self.spool.session(local_id)
        err = None if s2.state in (SpoolState.verified, SpoolState.deleted) else (s2.last_error or "not finished")
        return PushResult(local_id, s2.client_session_id, s2.state, s2.server_id, s2.job_id, err)

    # -- one session -----------------------------------------------------------------------
    def _push(self, s: SpooledSession, progress: Progress | None) -> None:
        report = progress or (lambda f, m="": None)
        manifest = json.loads((s.folder / "session.json").read_text())
        if s.state == SpoolState.spooled or s.server_id is None:
            self._create(s, manifest)
        else:
            self._sync(s, manifest)
        s = self.spool.session(s.local_id)
        if s.state == SpoolState.created:
            self._upload_frames(s, report)
            s = self.spool.session(s.local_id)
        if s.state == SpoolState.uploaded:
            self._commit(s, manifest)
            s = self.spool.session(s.local_id)
        if s.state == SpoolState.committed:
            self._verify(s, manifest)
            s = self.spool.session(s.local_id)
        if s.state == SpoolState.verified and self.settings.delete_after_verify:
            self.spool.delete_local(s.local_id)
        self.spool.update_session(s.local_id, last_error=None)
        report(1.0, f"{s.client_session_id}: {self.spool.session(s.local_id).state.value}")

    def _create(self, s: SpooledSession, manifest: dict[str, Any]) -> None:
        resp = self.api.request("POST", "/v1/sessions", json=manifest)
        if resp.status_code == 409:
            raise RejectedError(f"the server holds a different session under client_session_id "
                                f"{s.client_session_id!r} ({_problem(resp)})")
        if resp.status_code not in (200, 201):
            raise RejectedError(f"session create refused: {_problem(resp)}")
        server_id = str(resp.json()["id"])
        self.spool.update_session(s.local_id, server_id=server_id, state=SpoolState.created)
        log.info("session %s is %s on the server (%d)", s.client_session_id, server_id, resp.status_code)
        if resp.status_code == 200:  # it existed: some frames may be there already
            self._apply_server_frames(s.local_id, resp.json())

    def _get_session(self, server_id: str) -> dict[str, Any] | None:
        resp = self.api.request("GET", f"/v1/sessions/{server_id}")
        if resp.status_code == 404:
            return None
        if resp.status_code != 200:
            raise RejectedError(f"GET session {server_id}: {_problem(resp)}")
        return resp.json()

    def _sync(self, s: SpooledSession, manifest: dict[str, Any]) -> None:
        """Bring the spool in line with what the server holds (after a crash or restart)."""
        doc = self._get_session(s.server_id)  # type: ignore[arg-type]
        if doc is None:
            # The server lost the session (a reset database?): start it again.
            log.warning("server has no session %s any more; creating it again", s.server_id)
            for fr in self.spool.frames(s.local_id):
                self.spool.update_frame(s.local_id, fr.file, upload_url=None, offset=0, state=FrameState.pending)
            self.spool.update_session(s.local_id, state=SpoolState.spooled, server_id=None)
            self._create(self.spool.session(s.local_id), manifest)
            return
        self._apply_server_frames(s.local_id, doc)

    def _apply_server_frames(self, local_id: str, doc: dict[str, Any]) -> None:
        listed = server_frames(doc)
        for fr in self.spool.frames(local_id):
            complete, sha = listed.get(fr.file, (False, None))
            if complete and (sha is None or sha == fr.sha256):
                if fr.state != FrameState.complete:
                    self.spool.update_frame(local_id, fr.file, state=FrameState.complete, offset=fr.size)
            elif fr.state == FrameState.complete:
                # We thought it was done, the server does not: upload it (again) from HEAD.
                self.spool.update_frame(local_id, fr.file, state=FrameState.uploading)
        s = self.spool.session(local_id)
        all_done = all(f.state == FrameState.complete for f in self.spool.frames(local_id))
        state = _server_state(doc)
        if state in ("committed", "measured", "failed", "measuring") and all_done:
            job = doc.get("measure_job_id") or doc.get("job_id") or s.job_id
            if s.state in (SpoolState.created, SpoolState.uploaded):
                self.spool.update_session(local_id, state=SpoolState.committed, job_id=job)
        elif s.state in (SpoolState.uploaded, SpoolState.committed) and not all_done:
            self.spool.update_session(local_id, state=SpoolState.created)
        elif s.state == SpoolState.created and all_done:
            self.spool.update_session(local_id, state=SpoolState.uploaded)

    # -- frames ----------------------------------------------------------------------------
    def _upload_frames(self, s: SpooledSession, report: Progress) -> None:
        frames = self.spool.frames(s.local_id)
        total = sum(f.size for f in frames) or 1
        done = {f.file: (f.size if f.state == FrameState.complete else 0) for f in frames}

        for fr in frames:
            if fr.state == FrameState.complete:
                continue

            def on_bytes(offset: int, _file=fr.file) -> None:
                done[_file] = offset
                report(0.98 * sum(done.values()) / total, _file)

            self._upload_frame(s, fr, on_bytes)
            done[fr.file] = fr.size
        self.spool.update_session(s.local_id, state=SpoolState.uploaded)

    def _create_upload(self, s: SpooledSession, fr: SpooledFrame) -> str | None:
        """A new tus upload for a frame; None when the server already has the frame."""
        meta = ",".join(f"{k} {_b64(v)}" for k, v in
                        (("session_id", s.server_id or ""), ("filename", fr.file), ("sha256", fr.sha256)))
        resp = self.api.request("POST", "/v1/uploads",
                                headers={"Upload-Length": str(fr.size), "Upload-Metadata": meta})
        if resp.status_code == 409:
            # Already uploaded and verified (an answer we never saw), or the session moved on.
            doc = self._get_session(s.server_id)  # type: ignore[arg-type]
            complete, sha = server_frames(doc or {}).get(fr.file, (False, None))
            if complete and sha in (None, fr.sha256):
                return None
            raise RejectedError(f"upload of {fr.file} refused: {_problem(resp)}")
        if resp.status_code != 201 or "Location" not in resp.headers:
            raise RejectedError(f"upload of {fr.file} refused: {_problem(resp)}")
        url = self.api.url(resp.headers["Location"], base=str(resp.url))
        # Stored before any byte goes out: a restart resumes this upload instead of a new one.
        self.spool.update_frame(s.local_id, fr.file, upload_url=url, offset=0, state=FrameState.uploading)
        return url

    def _head(self, url: str, size: int) -> int | None:
        """The offset the server holds, or None when the upload is gone or not ours any more."""
        resp = self.api.request("HEAD", url)
        if resp.status_code in (404, 410):
            return None
        if resp.status_code not in (200, 204):
            raise RejectedError(f"HEAD {url}: {_problem(resp)}")
        try:
            offset = int(resp.headers["Upload-Offset"])
        except (KeyError, ValueError):
            raise _Transient(f"HEAD {url}: no Upload-Offset header") from None
        length = resp.headers.get("Upload-Length")
        if length is not None and length.isdigit() and int(length) != size:
            return None
        return offset

    def _patch(self, url: str, offset: int, chunk: bytes) -> int:
        digest = base64.b64encode(hashlib.sha256(chunk).digest()).decode("ascii")
        resp = self.api.once("PATCH", url, content=chunk, headers={
            "Upload-Offset": str(offset),
            "Content-Type": "application/offset+octet-stream",
            "Upload-Checksum": f"sha256 {digest}",
        })
        if resp.status_code in (409, 460):  # offset mismatch / chunk checksum mismatch
            raise _Transient(f"PATCH {url}: {_problem(resp)}")
        if resp.status_code in (404, 410):
            raise _Gone()
        if resp.status_code != 204 and resp.status_code != 200:
            raise _FinalRefused(_problem(resp))
        try:
            return int(resp.headers["Upload-Offset"])
        except (KeyError, ValueError):
            raise _Transient(f"PATCH {url}: answer without Upload-Offset") from None

    def _upload_frame(self, s: SpooledSession, fr: SpooledFrame, on_bytes: Callable[[int], None]) -> None:
        path = s.folder / fr.file
        if not path.is_file():
            raise RejectedError(f"frame {fr.file} is missing from {s.folder}")
        if path.stat().st_size != fr.size or _sha256(path) != fr.sha256:
            raise RejectedError(f"frame {fr.file} changed on disk since capture (sha256 or size differs)")
        chunk_bytes = self.settings.chunk_bytes
        created = 0
        url = fr.upload_url
        offset = self.api.retrying(lambda: self._head(url, fr.size), f"HEAD {url}") if url else None
        failures = 0
        with open(path, "rb") as f:
            while True:
                if offset is None:
                    # A new upload: the first, or one replacing an upload the server failed
                    # (whole-file sha256) or forgot. Bounded, so a server that never accepts
                    # the frame rejects the session instead of looping.
                    created += 1
                    if created > 3:
                        raise RejectedError(f"upload of {fr.file}: the server refused {created - 1} uploads")
                    url = self._create_upload(s, fr)
                    if url is None:
                        break
                    offset = 0
                on_bytes(offset)
                if offset >= fr.size:
                    break
                f.seek(offset)
                chunk = f.read(chunk_bytes)
                try:
                    new = self._patch(url, offset, chunk)
                except _Gone:
                    offset = None
                    continue
                except _FinalRefused as exc:
                    raise RejectedError(f"upload of {fr.file} refused: {exc}") from None
                except _Transient as exc:
                    if failures >= self.api.policy.max_retries:
                        raise TransientUploadError(f"upload of {fr.file}: gave up after {failures + 1} "
                                                   f"attempts: {exc}") from None
                    d = self.api.policy.delay(failures, self.api.rng, exc.retry_after)
                    log.info("PATCH %s failed (%s); asking the offset again in %.2f s", fr.file, exc, d)
                    self.api.sleep(d)
                    failures += 1
                    offset = self.api.retrying(lambda u=url: self._head(u, fr.size), f"HEAD {url}")
                    continue
                if new > offset:
                    failures = 0
                offset = new
                self.spool.update_frame(s.local_id, fr.file, offset=offset)
        self.spool.update_frame(s.local_id, fr.file, offset=fr.size, state=FrameState.complete)

    # -- commit and verify -----------------------------------------------------------------
    def _commit(self, s: SpooledSession, manifest: dict[str, Any]) -> None:
        resp = self.api.request("POST", f"/v1/sessions/{s.server_id}/commit")
        if resp.status_code in (200, 201, 202):
            loc = resp.headers.get("Location")
            job_id = None
            if loc:
                job_id = loc.rstrip("/").rsplit("/", 1)[-1]
            else:
                try:
                    job_id = resp.json().get("job_id") or resp.json().get("id")
                except ValueError:
                    pass
            self.spool.update_session(s.local_id, state=SpoolState.committed, job_id=job_id,
                                      job_url=self.api.url(loc) if loc else None)
            return
        if resp.status_code in (409, 422, 400):
            # Already committed (a commit whose answer was lost), or frames the server lacks.
            doc = self._get_session(s.server_id)  # type: ignore[arg-type]
            if doc is not None:
                self._apply_server_frames(s.local_id, doc)
                if self.spool.session(s.local_id).state in (SpoolState.committed, SpoolState.created):
                    return
            raise RejectedError(f"commit refused: {_problem(resp)}")
        raise RejectedError(f"commit refused: {_problem(resp)}")

    def _verify(self, s: SpooledSession, manifest: dict[str, Any]) -> None:
        doc = self._get_session(s.server_id)  # type: ignore[arg-type]
        if doc is None:
            raise TransientUploadError(f"session {s.server_id} not found on the server while verifying")
        listed = server_frames(doc)
        missing = [fr.file for fr in self.spool.frames(s.local_id)
                   if not (listed.get(fr.file, (False, None))[0]
                           and listed[fr.file][1] in (None, fr.sha256))]
        state = _server_state(doc)
        if missing:
            self._apply_server_frames(s.local_id, doc)
            raise TransientUploadError(f"server lacks {len(missing)} frame(s) after commit: {missing[:3]}")
        if state == "open":
            self.spool.update_session(s.local_id, state=SpoolState.uploaded)
            raise TransientUploadError("server shows the session open after the commit")
        self.spool.update_session(s.local_id, state=SpoolState.verified)


class _Gone(Exception):
    pass


class _FinalRefused(Exception):
    pass


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()
