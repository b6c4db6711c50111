"""``ruff check .`` (the project's rules in pyproject.toml) passes, as ``make lint`` asks: the
suite keeps the house as clean as it found it."""

from __future__ import annotations

import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def test_ruff_check_passes():
    ruff = shutil.which("ruff", path=str(Path(sys.executable).parent)) or shutil.which("ruff")
    if ruff is None:
        pytest.skip("ruff is not installed (a test dependency: pip install -e '.[test]')")
    r = subprocess.run([ruff, "check", "--no-cache", "."], cwd=ROOT, capture_output=True,
                       text=True, check=False, timeout=120)
    assert r.returncode == 0, r.stdout[-4000:] + r.stderr[-1000:]
