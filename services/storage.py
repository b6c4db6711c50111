"""Content-addressed object store (SPEC section 7): local disk by default, S3 for many machines.

Objects are addressed by the SHA-256 of their bytes (``sha256/ab/cdef...``); writing the same
bytes twice is a no-op, so tasks that store their outputs are idempotent. Local writes go to a
temporary file in the same folder and are renamed into place (atomic on POSIX); readers never
see half an object. Ranged reads serve HTTP ``Range`` requests.

Besides content-addressed objects a store holds *staged* objects at plain keys (never under
``sha256/``): the chunks of resumable uploads in progress (``uploads/<id>/<offset>``, see
``api/routers/uploads.py``), written with ``put_staged``, listed with ``list_staged``, read with
``open_range`` and removed with ``delete_prefix``.
"""

from __future__ import annotations

import hashlib
import mimetypes
import os
import shutil
import tempfile
from collections.abc import Iterator
from pathlib import Path
from typing import BinaryIO, Protocol
from urllib.parse import urlparse

from services.errors import MicrogeoError, NotFound, TransientError
from services.files import CHUNK, sha256_file


def content_type(path: str | os.PathLike) -> str:
    """The MIME type an object is served with, from its file name (EXR: ``image/x-exr``)."""
    path = Path(path)
    if path.suffix.lower() == ".exr":
        return "image/x-exr"
    return mimetypes.guess_type(path.name)[0] or "application/octet-stream"


def key_for(digest: str) -> str:
    if len(digest) != 64 or any(c not in "0123456789abcdef" for c in digest):
        raise ValueError(f"not a sha256 hex digest: {digest!r}")
    return f"sha256/{digest[:2]}/{digest}"


class ObjectStore(Protocol):
    url: str

    def put_file(self, path: str | os.PathLike, *, digest: str | None = None, move: bool = False) -> tuple[str, int]: ...
    def put_bytes(self, data: bytes) -> tuple[str, int]: ...
    def exists(self, key: str) -> bool: ...
    def size(self, key: str) -> int: ...
    def open_range(self, key: str, start: int = 0, end: int | None = None) -> Iterator[bytes]: ...
    def get_to_file(self, key: str, dest: str | os.PathLike) -> Path: ...
    def delete(self, key: str) -> None: ...
    def put_staged(self, key: str, path: str | os.PathLike) -> int: ...
    def list_staged(self, prefix: str) -> list[tuple[str, int]]: ...
    def delete_prefix(self, prefix: str) -> int: ...
    def list_objects(self) -> list[tuple[str, int, float]]: ...


def _staged_key(key: str) -> str:
    """A staging key: relative, normalized and outside the content-addressed ``sha256/``."""
    parts = key.split("/")
    if parts[0] == "sha256" or any(p in ("", ".", "..") for p in parts):
        raise ValueError(f"not a staging key: {key!r}")
    return key


def _staged_prefix(prefix: str) -> str:
    """A folder-like prefix for listing and deleting staged objects (ends with ``/``)."""
    return _staged_key(prefix.rstrip("/")) + "/"


class LocalStore:
    """Objects as files under one root folder."""

    def __init__(self, root: str | os.PathLike):
        self.root = Path(root)
        self.root.mkdir(parents=True, exist_ok=True)
        self.url = f"file://{self.root}"

    def _path(self, key: str) -> Path:
        p = (self.root / key).resolve()
        if self.root.resolve() not in p.parents:
            raise ValueError(f"key escapes the store: {key!r}")
        return p

    def put_file(self, path: str | os.PathLike, *, digest: str | None = None, move: bool = False) -> tuple[str, int]:
        """Store a file's bytes; returns (key, size).

        ``digest``: the file's sha256 when the caller has just computed it (saves a read).
        ``move``: take the file itself (a rename when it is on the store's file system).
        """
        digest = digest or sha256_file(path)
        key = key_for(digest)
        dest = self._path(key)
        if move and not dest.exists():
            dest.parent.mkdir(parents=True, exist_ok=True)
            try:
                size = os.stat(path).st_size
                os.replace(path, dest)
                return key, size
            except OSError:
                pass  # another file system: copy below
        if not dest.exists():
            dest.parent.mkdir(parents=True, exist_ok=True)
            fd, tmp = tempfile.mkstemp(dir=dest.parent, prefix=".tmp-")
            os.close(fd)
            try:
                shutil.copyfile(path, tmp)
                os.replace(tmp, dest)
            except BaseException:
                if os.path.exists(tmp):
                    os.unlink(tmp)
                raise
        return key, dest.stat().st_size

    def put_bytes(self, data: bytes) -> tuple[str, int]:
        key = key_for(hashlib.sha256(data).hexdigest())
        dest = self._path(key)
        if not dest.exists():
            dest.parent.mkdir(parents=True, exist_ok=True)
            fd, tmp = tempfile.mkstemp(dir=dest.parent, prefix=".tmp-")
            with os.fdopen(fd, "wb") as f:
                f.write(data)
            os.replace(tmp, dest)
        return key, len(data)

    def exists(self, key: str) -> bool:
        return self._path(key).is_file()

    def size(self, key: str) -> int:
        p = self._path(key)
        if not p.is_file():
            raise NotFound(f"no object {key}")
        return p.stat().st_size

    def open_range(self, key: str, start: int = 0, end: int | None = None) -> Iterator[bytes]:
        """Yield bytes ``start`` .. ``end`` (inclusive; None: to the end)."""
        p = self._path(key)
        if not p.is_file():
            raise NotFound(f"no object {key}")
        size = p.stat().st_size
        stop = size - 1 if end is None else min(end, size - 1)

        def gen() -> Iterator[bytes]:
            with open(p, "rb") as f:
                f.seek(start)
                left = stop - start + 1
                while left > 0:
                    block = f.read(min(CHUNK, left))
                    if not block:
                        break
                    left -= len(block)
                    yield block

        return gen()

    def get_to_file(self, key: str, dest: str | os.PathLike) -> Path:
        p = self._path(key)
        if not p.is_file():
            raise NotFound(f"no object {key}")
        dest = Path(dest)
        dest.parent.mkdir(parents=True, exist_ok=True)
        shutil.copyfile(p, dest)
        return dest

    def local_path(self, key: str) -> Path:
        """The file behind a key (local store only; lets readers skip a copy)."""
        p = self._path(key)
        if not p.is_file():
            raise NotFound(f"no object {key}")
        return p

    def delete(self, key: str) -> None:
        p = self._path(key)
        if p.exists():
            p.unlink()

    def put_staged(self, key: str, path: str | os.PathLike) -> int:
        """Store a file's bytes at exactly ``key`` (replacing what is there); returns the size."""
        dest = self._path(_staged_key(key))
        dest.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(dir=dest.parent, prefix=".tmp-")
        os.close(fd)
        try:
            shutil.copyfile(path, tmp)
            os.replace(tmp, dest)
        except BaseException:
            if os.path.exists(tmp):
                os.unlink(tmp)
            raise
        return dest.stat().st_size

    def list_staged(self, prefix: str) -> list[tuple[str, int]]:
        """``(key, size)`` of the staged objects under ``prefix``, sorted by key."""
        folder = self._path(_staged_prefix(prefix))
        if not folder.is_dir():
            return []
        out = []
        for p in folder.rglob("*"):
            if p.is_file() and not p.name.startswith(".tmp-"):
                out.append((p.relative_to(self.root.resolve()).as_posix(), p.stat().st_size))
        return sorted(out)

    def delete_prefix(self, prefix: str) -> int:
        """Delete every staged object under ``prefix``; returns how many there were."""
        folder = self._path(_staged_prefix(prefix))
        if not folder.is_dir():
            return 0
        n = sum(1 for p in folder.rglob("*") if p.is_file())
        shutil.rmtree(folder, ignore_errors=True)
        return n

    def list_objects(self) -> list[tuple[str, int, float]]:
        """``(key, size, mtime)`` of the content-addressed objects (``sha256/``), for the
        garbage collector."""
        folder = self.root / "sha256"
        out = []
        if folder.is_dir():
            for p in folder.rglob("*"):
                if p.is_file() and not p.name.startswith("."):
                    st = p.stat()
                    out.append((p.relative_to(self.root).as_posix(), st.st_size, st.st_mtime))
        return sorted(out)


class S3Store:
    """Objects in an S3-compatible bucket (AWS, MinIO, Ceph) through boto3."""

    def __init__(self, url: str, endpoint_url: str | None = None):
        import boto3

        parsed = urlparse(url)
        self.bucket = parsed.netloc
        self.prefix = parsed.path.strip("/")
        self.url = url
        self._s3 = boto3.client("s3", endpoint_url=endpoint_url or None)

    def _k(self, key: str) -> str:
        return f"{self.prefix}/{key}" if self.prefix else key

    def _call(self, fn, *args, **kwargs):
        from botocore.exceptions import ClientError, EndpointConnectionError

        try:
            return fn(*args, **kwargs)
        except ClientError as exc:
            code = exc.response.get("Error", {}).get("Code", "")
            if code in ("404", "NoSuchKey", "NotFound"):
                raise NotFound(str(exc)) from exc
            if code.startswith("5") or code in ("SlowDown", "RequestTimeout"):
                raise TransientError(str(exc)) from exc
            raise
        except EndpointConnectionError as exc:
            raise TransientError(str(exc)) from exc

    def put_file(self, path: str | os.PathLike, *, digest: str | None = None, move: bool = False) -> tuple[str, int]:
        key = key_for(digest or sha256_file(path))
        size = os.path.getsize(path)
        if not self.exists(key):
            self._call(self._s3.upload_file, str(path), self.bucket, self._k(key))
        return key, size

    def put_bytes(self, data: bytes) -> tuple[str, int]:
        key = key_for(hashlib.sha256(data).hexdigest())
        if not self.exists(key):
            self._call(self._s3.put_object, Bucket=self.bucket, Key=self._k(key), Body=data)
        return key, len(data)

    def exists(self, key: str) -> bool:
        try:
            self._call(self._s3.head_object, Bucket=self.bucket, Key=self._k(key))
            return True
        except NotFound:
            return False

    def size(self, key: str) -> int:
        return int(self._call(self._s3.head_object, Bucket=self.bucket, Key=self._k(key))["ContentLength"])

    def open_range(self, key: str, start: int = 0, end: int | None = None) -> Iterator[bytes]:
        rng = f"bytes={start}-{'' if end is None else end}"
        body: BinaryIO = self._call(self._s3.get_object, Bucket=self.bucket, Key=self._k(key), Range=rng)["Body"]
        return iter(lambda: body.read(CHUNK), b"")

    def get_to_file(self, key: str, dest: str | os.PathLike) -> Path:
        dest = Path(dest)
        dest.parent.mkdir(parents=True, exist_ok=True)
        tmp = dest.with_name(f".{dest.name}.part")
        self._call(self._s3.download_file, self.bucket, self._k(key), str(tmp))
        os.replace(tmp, dest)
        return dest

    def delete(self, key: str) -> None:
        self._call(self._s3.delete_object, Bucket=self.bucket, Key=self._k(key))

    def put_staged(self, key: str, path: str | os.PathLike) -> int:
        """Store a file's bytes at exactly ``key`` (replacing what is there); returns the size."""
        size = os.path.getsize(path)
        self._call(self._s3.upload_file, str(path), self.bucket, self._k(_staged_key(key)))
        return size

    def list_staged(self, prefix: str) -> list[tuple[str, int]]:
        """``(key, size)`` of the staged objects under ``prefix``, sorted by key."""
        full = self._k(_staged_prefix(prefix))
        strip = len(self._k(""))

        def run() -> list[tuple[str, int]]:
            out = []
            for page in self._s3.get_paginator("list_objects_v2").paginate(Bucket=self.bucket, Prefix=full):
                out.extend((o["Key"][strip:], int(o["Size"])) for o in page.get("Contents", []))
            return out

        return sorted(self._call(run))

    def delete_prefix(self, prefix: str) -> int:
        """Delete every staged object under ``prefix``; returns how many there were."""
        keys = [k for k, _ in self.list_staged(prefix)]
        for i in range(0, len(keys), 1000):  # DeleteObjects takes at most 1000 keys
            batch = [{"Key": self._k(k)} for k in keys[i : i + 1000]]
            resp = self._call(self._s3.delete_objects, Bucket=self.bucket, Delete={"Objects": batch, "Quiet": True})
            if resp.get("Errors"):
                err = resp["Errors"][0]
                code = str(err.get("Code", ""))
                msg = f"deleting {err.get('Key')}: {code} {err.get('Message', '')}"
                if code in ("InternalError", "SlowDown", "ServiceUnavailable") or code.startswith("5"):
                    raise TransientError(msg)
                raise MicrogeoError(msg)
        return len(keys)

    def list_objects(self) -> list[tuple[str, int, float]]:
        """``(key, size, mtime)`` of the content-addressed objects (``sha256/``)."""
        full = self._k("sha256/")
        strip = len(self._k(""))

        def run() -> list[tuple[str, int, float]]:
            out = []
            for page in self._s3.get_paginator("list_objects_v2").paginate(Bucket=self.bucket, Prefix=full):
                out.extend((o["Key"][strip:], int(o["Size"]), o["LastModified"].timestamp())
                           for o in page.get("Contents", []))
            return out

        return sorted(self._call(run))


def open_store(url: str, *, s3_endpoint_url: str | None = None) -> LocalStore | S3Store:
    """The store for a ``file://`` or ``s3://bucket/prefix`` URL."""
    parsed = urlparse(url)
    if parsed.scheme in ("", "file"):
        return LocalStore(parsed.path if parsed.scheme else url)
    if parsed.scheme == "s3":
        return S3Store(url, endpoint_url=s3_endpoint_url)
    raise ValueError(f"MICROGEO_STORE_URL: unsupported scheme {parsed.scheme!r} (use file:// or s3://)")
