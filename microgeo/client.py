"""A small typed client of the microgeo HTTP API (httpx), for pipelines and the CLI.

``Client(url, token)`` (or ``Client.from_env()``: ``MICROGEO_API_URL``, ``MICROGEO_TOKEN``)
submits scans, syntheses and renders, follows jobs, and downloads artifacts. Every answer that
is not 2xx raises ``ApiError`` carrying the RFC 9457 problem (``status``, ``detail``,
``errors``). Submissions send an ``Idempotency-Key`` (one per call unless given), so that a
POST retried after a dropped connection answers the first job instead of making a second one.

Downloads go to ``<name>.part`` first, resume with ``Range: bytes=<have>-`` and ``If-Range``
(the artifact's ETag, its SHA-256), are verified against the artifact's SHA-256 and only then
renamed into place; a file already there with the right digest is not fetched again.

Example::

    with Client.from_env() as c:
        job = c.submit_synthesis({"scan_id": scan, "exemplars": {"forehead": ex}, "scale": 2})
        job = c.wait(job["id"], on_progress=lambda p, msg: print(p, msg))
        c.download_job(job["id"], "out/")
"""

from __future__ import annotations

import contextlib
import hashlib
import os
import time
import uuid
from collections.abc import Callable, Mapping
from pathlib import Path, PurePosixPath
from typing import Any, Self

import httpx

from services.files import sha256_file

Json = dict[str, Any]
FINISHED = ("succeeded", "failed", "cancelled")
_RETRY_CONNECT = 3  # a GET, or a POST with an Idempotency-Key, is safe to send again


class ApiError(Exception):
    """A problem answer (RFC 9457) or an unreachable API."""

    def __init__(self, status: int, detail: str, problem: Json | None = None) -> None:
        super().__init__(f"{status}: {detail}" if status else detail)
        self.status = status
        self.detail = detail
        self.problem = problem or {}


class DownloadError(Exception):
    """A downloaded file whose SHA-256 differs from the artifact's."""


class Client:
    """The microgeo API over HTTP with a bearer token."""

    def __init__(
        self,
        url: str,
        token: str | None,
        *,
        timeout: float = 60.0,
        transport: httpx.BaseTransport | None = None,
    ) -> None:
        if not url:
            raise ValueError("no API URL: set MICROGEO_API_URL or pass --api-url")
        headers = {"User-Agent": "microgeo-client/1"}
        if token:
            headers["Authorization"] = f"Bearer {token}"
        self.url = url.rstrip("/")
        self._http = httpx.Client(
            base_url=self.url, headers=headers, timeout=timeout, transport=transport
        )

    @classmethod
    def from_env(cls, url: str | None = None, token: str | None = None, **kw: Any) -> Client:
        """A client for ``MICROGEO_API_URL`` and ``MICROGEO_TOKEN`` (arguments take precedence)."""
        return cls(
            url or os.environ.get("MICROGEO_API_URL", ""),
            token or os.environ.get("MICROGEO_TOKEN") or None,
            **kw,
        )

    def close(self) -> None:
        self._http.close()

    def __enter__(self) -> Self:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # --- plumbing ---------------------------------------------------------------------------

    def _request(self, method: str, path: str, *, idempotent: bool = False, **kw: Any) -> httpx.Response:
        attempts = _RETRY_CONNECT if idempotent or method == "GET" else 1
        for attempt in range(attempts):
            try:
                r = self._http.request(method, path, **kw)
                break
            except (httpx.ConnectError, httpx.RemoteProtocolError, httpx.ReadError) as exc:
                if attempt + 1 >= attempts:
                    raise ApiError(0, f"cannot reach {self.url}: {exc}") from None
                time.sleep(0.5 * 2**attempt)
                files = kw.get("files") or {}
                for f in files.values() if isinstance(files, dict) else (v for _, v in files):
                    if isinstance(f, tuple) and hasattr(f[1], "seek"):
                        f[1].seek(0)  # rewind the files to send them again
            except httpx.HTTPError as exc:
                raise ApiError(0, f"{method} {path}: {type(exc).__name__}: {exc}") from None
        if r.status_code >= 400:
            raise _problem(r)
        return r

    def _json(self, method: str, path: str, **kw: Any) -> Any:
        return self._request(method, path, **kw).json()

    # --- reading ----------------------------------------------------------------------------

    def health(self) -> Json:
        return self._json("GET", "/v1/health")

    def me(self) -> Json:
        return self._json("GET", "/v1/me")

    def job(self, job_id: str) -> Json:
        return self._json("GET", f"/v1/jobs/{job_id}")

    def _page(self, path: str, limit: int, cursor: str | None, filters: dict[str, str | None]) -> Json:
        params: dict[str, Any] = {k: v for k, v in filters.items() if v is not None}
        params["limit"] = limit
        if cursor:
            params["cursor"] = cursor
        return self._json("GET", path, params=params)

    def jobs(self, *, limit: int = 50, cursor: str | None = None, **filters: str | None) -> Json:
        """One page of jobs (``kind``, ``state``, ``subject``, ``session``, ``parent``)."""
        return self._page("/v1/jobs", limit, cursor, filters)

    def job_logs(self, job_id: str, *, tail: int | None = None) -> str:
        params = {"tail": tail} if tail else None
        return self._request("GET", f"/v1/jobs/{job_id}/logs", params=params).text

    def job_artifacts(self, job_id: str) -> list[Json]:
        return self._json("GET", f"/v1/jobs/{job_id}/artifacts")["items"]

    def artifact(self, artifact_id: str) -> Json:
        return self._json("GET", f"/v1/artifacts/{artifact_id}")

    def sessions(self, *, limit: int = 50, cursor: str | None = None, **filters: str | None) -> Json:
        """One page of capture sessions (``subject``, ``state``, ``region``)."""
        return self._page("/v1/sessions", limit, cursor, filters)

    def scan(self, scan_id: str) -> Json:
        return self._json("GET", f"/v1/scans/{scan_id}")

    def exemplar(self, exemplar_id: str) -> Json:
        return self._json("GET", f"/v1/exemplars/{exemplar_id}")

    # --- jobs -------------------------------------------------------------------------------

    def cancel(self, job_id: str) -> Json:
        return self._json("POST", f"/v1/jobs/{job_id}/cancel")

    def retry(self, job_id: str) -> Json:
        return self._json("POST", f"/v1/jobs/{job_id}/retry")

    def wait(
        self,
        job_id: str,
        *,
        on_progress: Callable[[float, str], None] | None = None,
        on_poll: Callable[[Json], None] | None = None,
        poll_s: float = 0.5,
        timeout_s: float | None = None,
    ) -> Json:
        """Poll a job until it ends; returns its last state (whatever it is). ``on_progress``
        gets each poll's progress and message, ``on_poll`` the whole job."""
        t0 = time.monotonic()
        while True:
            job = self.job(job_id)
            if on_poll is not None:
                on_poll(job)
            if on_progress is not None:
                on_progress(float(job.get("progress") or 0.0), job.get("message") or "")
            if job["state"] in FINISHED:
                return job
            if timeout_s is not None and time.monotonic() - t0 > timeout_s:
                raise TimeoutError(f"job {job_id} is still {job['state']} after {timeout_s:g} s")
            time.sleep(poll_s)

    # --- deleting (an admin or the owner; 409 while a job uses it) ------------------------

    def delete_scan(self, scan_id: str) -> None:
        self._request("DELETE", f"/v1/scans/{scan_id}")

    def delete_exemplar(self, exemplar_id: str) -> None:
        self._request("DELETE", f"/v1/exemplars/{exemplar_id}")

    def delete_session(self, session_id: str) -> None:
        self._request("DELETE", f"/v1/sessions/{session_id}")

    def delete_job_outputs(self, job_id: str) -> None:
        """A finished synthesis or render job's artifacts (the job row stays)."""
        self._request("DELETE", f"/v1/jobs/{job_id}/outputs")

    # --- submitting -------------------------------------------------------------------------

    @staticmethod
    def _key(idempotency_key: str | None) -> dict[str, str]:
        return {"Idempotency-Key": idempotency_key or uuid.uuid4().hex}

    def submit_synthesis(self, body: Mapping[str, Any], *, idempotency_key: str | None = None) -> Json:
        """``POST /v1/synthesis``: the queued job."""
        return self._json(
            "POST", "/v1/synthesis", json=dict(body), headers=self._key(idempotency_key),
            idempotent=True,
        )

    def submit_render(self, body: Mapping[str, Any], *, idempotency_key: str | None = None) -> Json:
        """``POST /v1/renders``: the queued job."""
        return self._json(
            "POST", "/v1/renders", json=dict(body), headers=self._key(idempotency_key),
            idempotent=True,
        )

    def submit_scan(
        self,
        displacement: str | os.PathLike,
        mask: str | os.PathLike,
        *,
        name: str,
        specular_albedo: str | os.PathLike | None = None,
        subject_id: str | None = None,
        pixel_size_um: float | None = None,
        idempotency_key: str | None = None,
    ) -> Json:
        """``POST /v1/scans`` (multipart): the stored scan."""
        data: dict[str, str] = {"name": name}
        if subject_id:
            data["subject_id"] = subject_id
        if pixel_size_um is not None:
            data["pixel_size_um"] = repr(float(pixel_size_um))
        paths = {"displacement": displacement, "mask": mask}
        if specular_albedo is not None:
            paths["specular_albedo"] = specular_albedo
        with contextlib.ExitStack() as stack:
            files = {k: (Path(p).name, stack.enter_context(open(p, "rb"))) for k, p in paths.items()}
            return self._json(
                "POST", "/v1/scans", data=data, files=files,
                headers=self._key(idempotency_key), idempotent=True, timeout=600,
            )

    def submit_exemplar(
        self, folder: str | os.PathLike, *, region: str, subject_id: str | None = None
    ) -> Json:
        """``POST /v1/exemplars`` (multipart): every file of an exemplar folder (SPEC section 5)
        under its path in the folder."""
        root = Path(folder)
        if not root.is_dir():
            raise ValueError(f"exemplar folder {root}: not a folder")
        paths = sorted(p for p in root.rglob("*") if p.is_file() and not p.name.startswith("."))
        data = {"region": region}
        if subject_id:
            data["subject_id"] = subject_id
        with contextlib.ExitStack() as stack:
            files = [
                ("files", (p.relative_to(root).as_posix(), stack.enter_context(open(p, "rb"))))
                for p in paths
            ]
            return self._json("POST", "/v1/exemplars", data=data, files=files, timeout=600)

    # --- downloading ------------------------------------------------------------------------

    def download_artifact(
        self,
        artifact: Json,
        dest: str | os.PathLike,
        *,
        on_bytes: Callable[[int], None] | None = None,
        chunk: int = 1 << 20,
    ) -> Path:
        """Fetch one artifact (its metadata as the API answers it) to ``dest``, resuming a
        ``dest.part`` left by an earlier try; verified by SHA-256 before the rename."""
        dest = Path(dest)
        want = artifact["sha256"]
        if dest.is_file() and dest.stat().st_size == artifact["size"] and sha256_file(dest) == want:
            return dest
        dest.parent.mkdir(parents=True, exist_ok=True)
        part = dest.with_name(dest.name + ".part")
        have = part.stat().st_size if part.exists() else 0
        if have > artifact["size"]:
            part.unlink()
            have = 0
        url = artifact.get("content_url") or f"/v1/artifacts/{artifact['id']}/content"
        headers = {}
        if 0 < have < artifact["size"]:
            headers = {"Range": f"bytes={have}-", "If-Range": f'"{want}"'}
        if have < artifact["size"] or artifact["size"] == 0:
            try:
                with self._http.stream("GET", url, headers=headers, timeout=600) as r:
                    if r.status_code >= 400:
                        r.read()
                        raise _problem(r)
                    mode = "ab" if r.status_code == 206 else "wb"  # 200: the whole content again
                    with open(part, mode) as out:
                        for block in r.iter_bytes(chunk):
                            out.write(block)
                            if on_bytes is not None:
                                on_bytes(len(block))
            except httpx.HTTPError as exc:
                raise ApiError(0, f"download of {artifact['name']} broke off: {exc}") from None
        got = sha256_file(part)
        if got != want:
            part.unlink()
            raise DownloadError(
                f"{artifact['name']}: sha256 {got} differs from the artifact's {want} (removed; "
                "download it again)"
            )
        os.replace(part, dest)
        return dest

    def download_zip(self, job_id: str, dest: str | os.PathLike) -> Path:
        """``GET /v1/jobs/{id}/outputs.zip`` to ``dest``; each member is checked against its
        artifact's SHA-256 before ``dest`` appears."""
        import zipfile

        dest = Path(dest)
        part = dest.with_name(dest.name + ".part")
        try:
            with self._http.stream("GET", f"/v1/jobs/{job_id}/outputs.zip", timeout=600) as r:
                if r.status_code >= 400:
                    r.read()
                    raise _problem(r)
                with open(part, "wb") as out:
                    out.writelines(r.iter_bytes(1 << 20))
        except httpx.HTTPError as exc:
            raise ApiError(0, f"download of job {job_id}'s ZIP broke off: {exc}") from None
        want = {a["name"]: a["sha256"] for a in self.job_artifacts(job_id)}
        with zipfile.ZipFile(part) as zf:
            for name in zf.namelist():
                h = hashlib.sha256()
                with zf.open(name) as f:
                    for block in iter(lambda f=f: f.read(1 << 20), b""):
                        h.update(block)
                if want.get(name) != h.hexdigest():
                    part.unlink()
                    raise DownloadError(f"{dest.name}: {name} differs from its artifact")
        os.replace(part, dest)
        return dest

    def download_job(
        self,
        job_id: str,
        folder: str | os.PathLike,
        *,
        on_file: Callable[[Json], None] | None = None,
        on_bytes: Callable[[int], None] | None = None,
    ) -> list[Path]:
        """Every artifact of a job into ``folder`` under its name (``previews/x.png`` makes the
        subfolder); returns the paths."""
        root = Path(folder)
        out = []
        for art in self.job_artifacts(job_id):
            rel = PurePosixPath(art["name"])
            if rel.is_absolute() or ".." in rel.parts:
                raise DownloadError(f"artifact {art['id']}: unsafe name {art['name']!r}")
            if on_file is not None:
                on_file(art)
            try:
                out.append(self.download_artifact(art, root.joinpath(*rel.parts),
                                                  on_bytes=on_bytes))
            except ApiError as exc:
                # Deleted since the listing (outputs deleted meanwhile): not an output any more.
                if exc.status != 404 or any(a["id"] == art["id"] for a in self.job_artifacts(job_id)):
                    raise
        return out


def _problem(r: httpx.Response) -> ApiError:
    try:
        body = r.json()
    except ValueError:
        body = None
    if isinstance(body, dict):
        detail = str(body.get("detail") or body.get("title") or r.reason_phrase)
        return ApiError(r.status_code, detail, body)
    return ApiError(r.status_code, r.reason_phrase or "error")
