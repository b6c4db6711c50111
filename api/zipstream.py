"""One ZIP of stored objects, made while it is sent (``GET /v1/jobs/{id}/outputs.zip``).

``zipfile`` writes to a sink that cannot seek, so every member carries a data descriptor and the
archive needs no temporary file; members are stored (EXR maps are compressed already) with
ZIP64 where a member passes 2 GiB. Memory: one chunk of the store's stream at a time.
"""

from __future__ import annotations

import io
import zipfile
from collections.abc import Iterable, Iterator
from datetime import datetime


class _Sink(io.RawIOBase):
    """What ``zipfile`` writes, taken out in pieces by the generator."""

    def __init__(self) -> None:
        self.data = bytearray()

    def writable(self) -> bool:
        return True

    def write(self, b) -> int:  # type: ignore[override]
        self.data += b
        return len(b)

    def take(self) -> bytes:
        out, self.data = bytes(self.data), bytearray()
        return out


def zip_artifacts(
    store, members: Iterable[tuple[str, str, int, datetime | None]]
) -> Iterator[bytes]:
    """Yield a ZIP of ``(name, key, size, time)`` objects from ``store``."""
    sink = _Sink()
    with zipfile.ZipFile(sink, "w", compression=zipfile.ZIP_STORED, allowZip64=True) as zf:
        for name, key, size, when in members:
            stamp = (when or datetime(1980, 1, 1)).timetuple()[:6]
            info = zipfile.ZipInfo(name, date_time=max(stamp, (1980, 1, 1, 0, 0, 0)))
            info.compress_type = zipfile.ZIP_STORED
            info.file_size = size
            with zf.open(info, "w", force_zip64=size >= 1 << 31) as out:
                if size:
                    for chunk in store.open_range(key, 0, size - 1):
                        out.write(chunk)
                        if len(sink.data) >= 1 << 20:
                            yield sink.take()
            yield sink.take()
    yield sink.take()
