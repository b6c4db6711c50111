"""The content-addressed object store: local disk and an S3 endpoint over HTTP (moto server)."""

from __future__ import annotations

import hashlib

import pytest

from services.errors import NotFound
from services.storage import LocalStore, S3Store, open_store


def _exercise(store, tmp_path):
    data = bytes(range(256)) * 4096  # 1 MiB
    f = tmp_path / "blob.bin"
    f.write_bytes(data)
    key, size = store.put_file(f)
    digest = hashlib.sha256(data).hexdigest()
    assert key == f"sha256/{digest[:2]}/{digest}"
    assert size == len(data)
    assert store.put_file(f) == (key, size)  # idempotent
    assert store.exists(key) and store.size(key) == len(data)
    assert b"".join(store.open_range(key, 10, 19)) == data[10:20]
    assert b"".join(store.open_range(key, len(data) - 5)) == data[-5:]
    out = store.get_to_file(key, tmp_path / "copy.bin")
    assert out.read_bytes() == data
    k2, _ = store.put_bytes(b"hello")
    assert b"".join(store.open_range(k2)) == b"hello"
    store.delete(k2)
    assert not store.exists(k2)
    with pytest.raises(NotFound):
        store.size(k2)


def _exercise_staged(store, tmp_path):
    """Staged objects (upload chunks): plain keys, listed by prefix, replaced, deleted by prefix."""
    a, b, c = tmp_path / "a", tmp_path / "b", tmp_path / "c"
    a.write_bytes(b"A" * 1000)
    b.write_bytes(b"B" * 10)
    c.write_bytes(b"C" * 7)
    assert store.put_staged("uploads/u1/00000000000000000000", a) == 1000
    assert store.put_staged("uploads/u1/00000000000000001000", b) == 10
    assert store.put_staged("uploads/u10/00000000000000000000", c) == 7  # a prefix's neighbour
    assert store.list_staged("uploads/u1/") == [
        ("uploads/u1/00000000000000000000", 1000),
        ("uploads/u1/00000000000000001000", 10),
    ]
    assert store.list_staged("uploads/u1") == store.list_staged("uploads/u1/")
    assert b"".join(store.open_range("uploads/u1/00000000000000001000")) == b"B" * 10
    # Sending a chunk again replaces its object.
    assert store.put_staged("uploads/u1/00000000000000001000", c) == 7
    assert b"".join(store.open_range("uploads/u1/00000000000000001000")) == b"C" * 7
    assert store.list_staged("uploads/nothing/") == []
    assert store.delete_prefix("uploads/u1/") == 2
    assert store.list_staged("uploads/u1/") == []
    assert store.delete_prefix("uploads/u1/") == 0
    assert store.list_staged("uploads/u10/") == [("uploads/u10/00000000000000000000", 7)]
    assert store.delete_prefix("uploads/u10") == 1
    for bad in ("sha256/ab/cd", "../x", "uploads//x", "", "uploads/./x"):
        with pytest.raises(ValueError, match="staging key"):
            store.put_staged(bad, a)
    for bad in ("sha256/", "sha256", "/", ""):
        with pytest.raises(ValueError):
            store.delete_prefix(bad)


def test_local_store_atomic_content_addressed(tmp_path):
    store = LocalStore(tmp_path / "store")
    _exercise(store, tmp_path)
    assert not list((tmp_path / "store").rglob(".tmp-*"))
    with pytest.raises(ValueError, match="escapes"):
        store.exists("../../etc/passwd")


def test_local_store_staged_objects(tmp_path):
    store = LocalStore(tmp_path / "store")
    _exercise_staged(store, tmp_path)
    assert not [p for p in (tmp_path / "store").rglob("*") if p.is_file()]


def test_open_store_refuses_unknown_scheme():
    with pytest.raises(ValueError, match="unsupported scheme"):
        open_store("ftp://x/y")


def test_s3_store_over_http(tmp_path, s3_endpoint):
    import boto3

    boto3.client("s3", endpoint_url=s3_endpoint).create_bucket(Bucket="microgeo")
    store = open_store("s3://microgeo/prefix", s3_endpoint_url=s3_endpoint)
    assert isinstance(store, S3Store)
    _exercise(store, tmp_path)
    _exercise_staged(store, tmp_path)
    unprefixed = open_store("s3://microgeo", s3_endpoint_url=s3_endpoint)
    _exercise_staged(unprefixed, tmp_path)


def _exercise_npy_rows(store, tmp_path):
    """``workers.artifacts.fetch_npy_rows``: rows of a stored ``.npy`` by two ranged reads."""
    import numpy as np

    from services.errors import InvalidInput
    from workers.artifacts import fetch_npy_rows

    a = np.arange(300 * 70, dtype=np.float32).reshape(300, 70) * 0.5
    np.save(tmp_path / "a.npy", a)
    key, _ = store.put_file(tmp_path / "a.npy")
    got = fetch_npy_rows(store, key, tmp_path / "rows.npy", 37, 211)
    np.testing.assert_array_equal(np.load(got), a[37:211])
    np.testing.assert_array_equal(np.load(fetch_npy_rows(store, key, tmp_path / "all.npy", 0, 300)), a)
    for r0, r1 in ((0, 301), (5, 5), (-1, 3)):
        with pytest.raises(InvalidInput, match="rows"):
            fetch_npy_rows(store, key, tmp_path / f"bad{r0}_{r1}.npy", r0, r1)
    np.save(tmp_path / "f.npy", np.asfortranarray(a))
    fkey, _ = store.put_file(tmp_path / "f.npy")
    with pytest.raises(InvalidInput, match="Fortran"):
        fetch_npy_rows(store, fkey, tmp_path / "f_rows.npy", 0, 10)
    assert not list(tmp_path.glob(".*.part"))  # nothing half-written left


def test_npy_rows_from_the_local_store(tmp_path):
    _exercise_npy_rows(LocalStore(tmp_path / "store"), tmp_path)


def test_npy_rows_from_s3_over_http(tmp_path, s3_endpoint):
    import boto3

    boto3.client("s3", endpoint_url=s3_endpoint).create_bucket(Bucket="microgeo")
    _exercise_npy_rows(open_store("s3://microgeo/p", s3_endpoint_url=s3_endpoint), tmp_path)
