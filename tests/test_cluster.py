"""``microgeo.bench._cluster.Cluster``: API and two worker machines on PostgreSQL, Redis and S3
(moto), each worker unable to see the other machines' homes where mount namespaces work."""

from __future__ import annotations

import os
import shutil

import httpx
import pytest

from tests.conftest import PG_ADMIN_URL, pg_available


def _mounts(pid: int) -> dict[str, str]:
    """Mount point -> filesystem type in ``pid``'s mount namespace."""
    out = {}
    with open(f"/proc/{pid}/mountinfo") as f:
        for line in f:
            left, right = line.split(" - ", 1)
            out[left.split()[4]] = right.split()[0]
    return out


def test_cluster_two_workers(tmp_path):
    if not shutil.which("redis-server"):
        pytest.skip("redis-server is not installed (make test installs it with apt)")
    if not pg_available():
        pytest.skip(f"PostgreSQL not reachable at {PG_ADMIN_URL}")
    import psycopg

    from microgeo.bench._cluster import Cluster, group_alive, pg_admin_url

    with Cluster(tmp_path / "c", n_workers=2, queues="measure") as cluster:
        assert httpx.get(cluster.url + "/v1/health", timeout=5).status_code == 200
        for i in (1, 2):
            assert " ready." in cluster.worker_log(i)
            assert cluster.procs[f"w{i}"].poll() is None
        env = cluster.env("w2")
        assert env["MICROGEO_MACHINE"] == "w2" and env["MICROGEO_HOME"] == str(cluster.home("w2"))
        assert env["MICROGEO_STORE_URL"].startswith("s3://")
        assert set(cluster.settings_env()) >= {
            "MICROGEO_DATABASE_URL",
            "MICROGEO_BROKER_URL",
            "MICROGEO_STORE_URL",
            "MICROGEO_S3_ENDPOINT_URL",
        }
        token = cluster.token("staff")
        r = httpx.get(
            cluster.url + "/v1/jobs", headers={"Authorization": f"Bearer {token}"}, timeout=10
        )
        assert r.status_code == 200, r.text
        dbname = env["MICROGEO_DATABASE_URL"].rsplit("/", 1)[1]

        pid2 = cluster.procs["w2"].pid
        mounts = _mounts(pid2)
        if cluster.isolated:
            assert mounts.get(str(cluster.home("w1"))) == "tmpfs"
            assert mounts.get(str(cluster.home("api"))) == "tmpfs"
            assert str(cluster.home("w2")) not in mounts
            assert os.listdir(f"/proc/{pid2}/root{cluster.home('w1')}") == []
            assert os.listdir(cluster.home("w1"))  # its own files, seen from here
        else:
            assert str(cluster.home("w1")) not in mounts

        pid1 = cluster.procs["w1"].pid
        assert len(group_alive(pid1)) >= 2  # the worker and its pool process
        cluster.kill_worker(1)
        assert cluster.procs["w1"].poll() is not None
        assert group_alive(pid1) == []  # the pool processes are gone with it
        assert cluster.procs["w2"].poll() is None
    with psycopg.connect(pg_admin_url(), autocommit=True) as conn:
        assert (
            conn.execute("SELECT 1 FROM pg_database WHERE datname = %s", (dbname,)).fetchone()
            is None
        )
