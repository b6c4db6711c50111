"""The tus 1.0 wire protocol (https://tus.io/protocols/resumable-upload) as the upload routes
speak it: core plus the creation, checksum and termination extensions. Versions and extensions,
the ``Tus-Resumable`` check, ``Upload-Metadata`` and ``Upload-Checksum`` parsing.

The routes are in ``api.routers.uploads``; where an upload's bytes live, in ``api.upload_store``.
"""

from __future__ import annotations

import base64
import binascii
import hashlib
import re
from collections.abc import Callable
from typing import Annotated, Any

from fastapi import Depends, Header

from api.problems import Problem

TUS_VERSION = "1.0.0"
TUS_EXTENSIONS = "creation,checksum,termination"
# sha256 is the one we ask for; sha1 and md5 because common tus clients (tuspy) send sha1.
CHECKSUMS: dict[str, Callable[[], Any]] = {
    "sha256": hashlib.sha256,
    "sha1": hashlib.sha1,
    "md5": hashlib.md5,
}
OFFSET_STREAM = "application/offset+octet-stream"
_KEY = re.compile(r"^[!-~]{1,100}$")


def require_tus(
    tus_resumable: Annotated[
        str | None,
        Header(
            alias="Tus-Resumable",
            json_schema_extra={"enum": [TUS_VERSION]},
            description="the tus protocol version: 1.0.0",
        ),
    ] = None,
) -> None:
    if tus_resumable != TUS_VERSION:
        raise Problem(
            412,
            f"Tus-Resumable must be {TUS_VERSION}, got {tus_resumable!r}",
            headers={"Tus-Version": TUS_VERSION},
        )


TUS = [Depends(require_tus)]


def parse_metadata(header: str | None) -> dict[str, str]:
    """``Upload-Metadata``: comma-separated ``key base64value`` pairs (value optional)."""
    meta: dict[str, str] = {}
    if not header or not header.strip():
        return meta
    for pair in header.split(","):
        parts = pair.strip().split(" ")
        if not parts[0] or len(parts) > 2 or parts[0] in meta:
            raise Problem(400, f"Upload-Metadata: malformed pair {pair.strip()!r}")
        if not _KEY.match(parts[0]):
            # tus: keys are ASCII without spaces and commas; control characters were stored
            # and echoed back in HEAD.
            raise Problem(
                400,
                "Upload-Metadata: a key must be 1 to 100 printable ASCII characters, "
                f"got {parts[0][:100]!r}",
            )
        value = ""
        if len(parts) == 2:
            try:
                value = base64.b64decode(parts[1], validate=True).decode("utf-8")
            except (binascii.Error, UnicodeDecodeError):
                raise Problem(
                    400, f"Upload-Metadata: the value of {parts[0]!r} is not base64 of UTF-8 text"
                ) from None
        if any(ord(c) < 32 or 0x7F <= ord(c) < 0xA0 for c in value):
            raise Problem(
                400, f"Upload-Metadata: the value of {parts[0]!r} contains a control character"
            )
        meta[parts[0]] = value
    return meta


def encode_metadata(meta: dict[str, str]) -> str:
    return ",".join(
        f"{k} {base64.b64encode(v.encode()).decode()}" if v else k for k, v in meta.items()
    )


def parse_checksum(header: str | None) -> tuple[str, bytes] | None:
    if header is None:
        return None
    parts = header.strip().split(" ")
    if len(parts) != 2:
        raise Problem(400, "Upload-Checksum must be '<algorithm> <base64 digest>'")
    algo, b64 = parts
    if algo not in CHECKSUMS:
        raise Problem(400, f"Upload-Checksum: algorithm {algo!r} is not supported (use sha256)")
    try:
        digest = base64.b64decode(b64, validate=True)
    except binascii.Error:
        raise Problem(400, "Upload-Checksum: the digest is not base64") from None
    if len(digest) != CHECKSUMS[algo]().digest_size:
        raise Problem(
            400, f"Upload-Checksum: a {algo} digest has {CHECKSUMS[algo]().digest_size} bytes"
        )
    return algo, digest


#: The ``Tus-Resumable`` header of an answer, for OpenAPI ``responses`` entries.
TUS_RESPONSE = {"Tus-Resumable": {"schema": {"type": "string"}, "description": "1.0.0"}}
