"""The LLVM library behind Mitsuba's JIT variant ``llvm_ad_rgb``, found and checked (issue 17).

Dr.Jit loads ``libLLVM`` once, when it is first imported (``DRJIT_LIBLLVM_PATH`` names the
file; otherwise it takes the system's default). LLVM 15, Debian 12's default, aborts the whole
process in instruction selection ("Cannot select") while compiling the Beckmann
``roughconductor`` the face render uses; LLVM 19 (Debian 12's ``libllvm19``, which ``make
setup`` installs) compiles it, and the JIT variant renders the 4K head about 3.6 times faster
than ``scalar_rgb`` (docs/render.md). So:

- ``prepare()`` (called by ``services.render.face`` at import, before any Dr.Jit import of its
  own) points ``DRJIT_LIBLLVM_PATH`` at the newest ``libLLVM`` of major version 16 or more on
  this machine, unless the variable is set already (a user's choice wins);
- ``usable()`` says whether this process may render with ``llvm_ad_rgb``: a child process first
  renders the face's own two-lobe BSDF under a normal map with that library (an abort then costs
  the child, never a worker), and the library this process loaded must be the one the child
  checked. The answer is kept for the process.

Nothing here imports Mitsuba in this process except ``usable()``.
"""

from __future__ import annotations

import functools
import glob
import os
import re
import subprocess
import sys
from pathlib import Path

__all__ = ["MIN_MAJOR", "find_libllvm", "prepare", "usable"]

#: The oldest LLVM major version tried (15 aborts on the roughconductor; 19 is verified).
MIN_MAJOR = 16
_ENV = "DRJIT_LIBLLVM_PATH"
_SEARCH = (
    "/usr/lib/x86_64-linux-gnu",
    "/usr/lib/aarch64-linux-gnu",
    "/usr/lib64",
    "/usr/lib",
    "/usr/local/lib",
    "/usr/lib/llvm-*/lib",
)
_NAME = re.compile(r"libLLVM(?:-|\.so\.)(\d+)")


def find_libllvm() -> Path | None:
    """The newest ``libLLVM`` shared library of major version >= ``MIN_MAJOR`` here, or None."""
    best: tuple[int, Path] | None = None
    for folder in _SEARCH:
        for path in glob.glob(os.path.join(folder, "libLLVM*.so*")):
            m = _NAME.search(os.path.basename(path))
            if m is None or not os.path.isfile(path):
                continue
            major = int(m.group(1))
            if major >= MIN_MAJOR and (best is None or major > best[0]):
                best = (major, Path(path))
    return None if best is None else best[1]


def prepare() -> str | None:
    """Point ``DRJIT_LIBLLVM_PATH`` at ``find_libllvm()`` unless it is set or Dr.Jit is loaded.

    Returns the variable's value afterwards (None: Dr.Jit takes the system's default).
    """
    if _ENV not in os.environ and "drjit" not in sys.modules:
        lib = find_libllvm()
        if lib is not None:
            os.environ[_ENV] = str(lib)
    return os.environ.get(_ENV)


# A render of the face's own specular BSDF (services.render.face._specular_bsdf: a blend of
# two Beckmann roughconductors under a normal map, lobes from textures) in llvm_ad_rgb.
_PROBE = r"""
import sys, tempfile
from pathlib import Path
import numpy as np
import drjit as dr
import mitsuba as mi
mi.set_variant("llvm_ad_rgb")
from services.render import face
with tempfile.TemporaryDirectory() as work:
    n = np.zeros((8, 8, 3), np.float32); n[..., 2] = 1.0
    bsdf = face._specular_bsdf(mi, n, np.full((8, 8, 3), 0.8, np.float32), None,
                               np.ones((8, 8), np.uint8),
                               {1: {"lobes": [{"m": 0.15, "weight": 0.9}, {"m": 0.05, "weight": 0.1}]}},
                               Path(work))
    scene = mi.load_dict({"type": "scene", "integrator": {"type": "direct"},
        "sensor": {"type": "perspective", "film": {"type": "hdrfilm", "width": 8, "height": 8},
                   "to_world": mi.ScalarTransform4f().look_at(origin=[0, 0, 3], target=[0, 0, 0],
                                                              up=[0, 1, 0])},
        "light": {"type": "point", "position": [0.2, 0, 3], "intensity": {"type": "rgb", "value": 9.0}},
        "face": {"type": "rectangle", "bsdf": bsdf}})
    img = np.asarray(mi.render(scene, spp=4))
    assert np.isfinite(img).all() and img.mean() > 0
print("llvm", *dr.detail.llvm_version())
"""


@functools.lru_cache(maxsize=1)
def usable() -> tuple[bool, str]:
    """``(ok, why)``: may this process render with ``llvm_ad_rgb`` (module docstring)?"""
    prepare()
    try:
        import drjit as dr
    except ImportError as exc:  # pragma: no cover - mitsuba is a dependency
        return False, f"Dr.Jit is not importable ({exc})"
    if not dr.has_backend(dr.JitBackend.LLVM):
        return False, "Dr.Jit found no LLVM library (install libllvm19, or set DRJIT_LIBLLVM_PATH)"
    loaded = tuple(dr.detail.llvm_version())
    if loaded[0] < MIN_MAJOR:
        return False, (
            f"LLVM {'.'.join(map(str, loaded))} is loaded, which aborts compiling the "
            f"Beckmann roughconductor; LLVM {MIN_MAJOR} or later is needed (libllvm19)"
        )
    repo = Path(__file__).resolve().parents[2]
    env = dict(os.environ)
    env["PYTHONPATH"] = str(repo) + os.pathsep + env.get("PYTHONPATH", "")
    try:
        proc = subprocess.run(
            [sys.executable, "-c", _PROBE],
            capture_output=True,
            text=True,
            env=env,
            timeout=300,
            check=False,
        )
    except subprocess.TimeoutExpired:
        return False, "the LLVM probe render did not finish in 300 s"
    if proc.returncode != 0:
        tail = (proc.stderr.strip().splitlines() or ["no output"])[-1]
        return False, f"the LLVM probe render failed (exit {proc.returncode}: {tail[:200]})"
    probed = tuple(int(x) for x in proc.stdout.split()[-3:])
    if probed != loaded:
        return False, (
            f"the probe checked LLVM {'.'.join(map(str, probed))} but this process "
            f"loaded {'.'.join(map(str, loaded))}"
        )
    return True, f"LLVM {'.'.join(map(str, loaded))}"
