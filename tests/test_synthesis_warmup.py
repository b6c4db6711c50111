"""``services.synthesis.warmup``: a machine's synthesis kernels compiled once, before its first
tile, and the worker that does it at start (issue 11's first-tile goal)."""

from __future__ import annotations

import json
import os
import time
from pathlib import Path

import pytest

from services import opencl
from services.synthesis import warmup
from services.synthesis.params import SynthesisParams

pytestmark = pytest.mark.skipif(not opencl.available(), reason="no OpenCL device")


def _pocl_cache() -> str:
    """This host's PoCL kernel cache, so a test that moves ``XDG_CACHE_HOME`` keeps it warm."""
    return os.environ.get("POCL_CACHE_DIR") or str(Path.home() / ".cache" / "pocl" / "kcache")


def test_warm_up_once_compiles_then_finds_its_marker(tmp_path, monkeypatch):
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path))
    from services.synthesis import cl

    mark = warmup.marker(opencl.device_spec())
    assert mark.parent == tmp_path / "microgeo" and not mark.exists()
    cl._programs.clear()  # this process's builds: the warm-up builds a default face's sets
    first = warmup.warm_up_once()
    assert first["cached"] is False and first["device"] == opencl.describe()
    # The three levels' correction and projection kernels (the windows of a default face at
    # the Lee Perry-Smith scan's pitch: 5, 7, 9) and the vote.
    windows = set(SynthesisParams().plan(143.6).windows)
    assert len(windows) == 3 and first["variants"] >= 7, (windows, first)
    assert {k[2] for k in cl._programs} >= {"correct", "project", "vote"}
    assert {dict(k[3])["N"] for k in cl._programs if k[2] == "correct"} >= windows
    assert mark.is_file() and json.loads(mark.read_text())["variants"] == first["variants"]
    again = warmup.warm_up_once()
    assert again["cached"] is True and again["device"] == first["device"]
    forced = warmup.warm_up_once(force=True)
    assert forced["cached"] is False and forced["variants"] == 0  # built already in this process


def test_marker_depends_on_the_device_spec_and_the_kernels(tmp_path, monkeypatch):
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path))
    assert warmup.marker("") != warmup.marker("pocl:0")
    assert warmup.marker("") == warmup.marker("")
    src = tmp_path / "kernels"
    src.mkdir()
    for p in warmup._KERNELS.glob("*.cl"):
        (src / p.name).write_bytes(p.read_bytes())
    before = warmup.marker("")
    monkeypatch.setattr(warmup, "_KERNELS", src)
    assert warmup.marker("") == before
    first = min(src.glob("*.cl"))
    first.write_text(first.read_text() + "\n// changed\n")
    assert warmup.marker("") != before


def test_synthesis_worker_warms_the_kernels_at_start_once_per_machine(workspace, tmp_path):
    from tests.conftest import WorkerProcess

    env = {"XDG_CACHE_HOME": str(tmp_path / "cache"), "POCL_CACHE_DIR": _pocl_cache()}
    w = WorkerProcess(workspace, queues="synthesis", env_extra=env)
    try:
        t0 = time.time()
        while "synthesis kernel variant(s)" not in w.log():
            assert "warm-up failed" not in w.log(), w.log()
            assert time.time() - t0 < 120, w.log()
            time.sleep(0.2)
        marks = list((tmp_path / "cache" / "microgeo").glob("kernels-*"))
        assert len(marks) == 1 and json.loads(marks[0].read_text())["variants"] >= 7
    finally:
        w.stop()
    # A second start on the same machine finds the marker and starts no warm-up.
    w = WorkerProcess(workspace, queues="synthesis", env_extra=env)
    try:
        assert "synthesis kernels already compiled on this machine" in w.log()
        assert "synthesis kernel variant(s)" not in w.log()
    finally:
        w.stop()
