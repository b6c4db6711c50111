"""A machine's OpenCL synthesis kernels compiled before its first tile (issue 11's first-tile goal).

The kernels are built per set of ``-D`` constants (window, PCA blocks, vector width; ``cl.kernel``),
and a device compiles each set the first time a machine meets it: on PoCL's CPU device about
3.8 s of a 2048^2 face's first tile (5.5 s against 1.7 s for the same tile warm, this
development VM), more than the tile itself. The driver keeps what it compiled on disk (PoCL's
kernel cache, ``POCL_CACHE_DIR`` or ``~/.cache/pocl``; NVIDIA's compute cache), so one small
synthesis at the default parameters, run once per machine in any process, leaves every later
process a cache hit for the sets a default face uses (its three levels' windows, 5, 7 and 9 on
the Lee Perry-Smith scan, and the vote).

``warm_up`` runs that synthesis (a 32^2 procedural scan, 4x, on the process's device);
``warm_up_once`` does it unless this machine's marker for these kernel sources and this device
already says it was done (``marker``). The worker runs ``warm_up_once`` in a
process of its own at start when it consumes the synthesis queue
(``microgeo.commands.core.worker``), and ``microgeo warmup`` runs it by hand or in an image build.
"""

from __future__ import annotations

import hashlib
import json
import os
import time
from pathlib import Path
from typing import Any

__all__ = ["cache_dir", "marker", "warm_up", "warm_up_once"]

_KERNELS = Path(__file__).with_name("kernels")


def cache_dir() -> Path:
    """This machine's microgeo cache: ``$XDG_CACHE_HOME/microgeo`` or ``~/.cache/microgeo``
    (machine-wide like the drivers' own kernel caches, not per workspace)."""
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base) / "microgeo"


def marker(spec: str) -> Path:
    """This machine's marker for the kernels compiled on device ``spec`` (``opencl.configure``'s
    spec, "" the default choice): named by the kernels' sources, PyOpenCL's version and the spec,
    so it is found without opening the device; it holds the device's name and the warm-up's
    figures. A device changed under the same spec (a driver update, a GPU added) finds the
    marker and compiles on its first tile, as without a warm-up (``microgeo warmup --force``)."""
    import pyopencl

    h = hashlib.sha256()
    for p in sorted(_KERNELS.glob("*.cl")):
        h.update(p.name.encode())
        h.update(p.read_bytes())
    h.update(pyopencl.VERSION_TEXT.encode())
    h.update(spec.encode())
    return cache_dir() / f"kernels-{h.hexdigest()[:16]}"


def warm_up() -> dict[str, Any]:
    """Compile the kernel sets a default synthesis uses, by running a small one on the OpenCL
    backend; ``{device, variants, seconds}``. ``RuntimeError`` without an OpenCL device."""
    from services import opencl
    from services.skin import generate_skin
    from services.synthesis import cl
    from services.synthesis.analogies import synthesize

    if not opencl.available():
        raise RuntimeError(f"no OpenCL device to warm up ({opencl.describe()})")
    t = time.perf_counter()
    before = len(cl._programs)
    ex = generate_skin((256, 384), region="cheek", pixel_size_um=7.0, seed=1)
    b = generate_skin((32, 32), region="cheek", pixel_size_um=145.0, seed=2)
    synthesize(b, 145.0, ex, 7.0, backend="opencl")
    return {
        "device": opencl.describe(),
        "variants": len(cl._programs) - before,
        "seconds": round(time.perf_counter() - t, 3),
    }


def warm_up_once(*, force: bool = False) -> dict[str, Any]:
    """``warm_up`` unless this machine's ``marker`` for the configured device says it was
    done; the result says ``{"cached": true, ...}`` then. The marker is written after a warm-up
    that succeeded (atomically: two workers starting together both warm, harmlessly)."""
    from services import opencl

    path = marker(opencl.device_spec())
    if path.is_file() and not force:
        return {"cached": True, "marker": str(path), **json.loads(path.read_text() or "{}")}
    if not opencl.available():
        return {"skipped": f"no OpenCL device ({opencl.describe()})"}
    out = warm_up()
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{os.getpid()}")
    tmp.write_text(json.dumps({**out, "at": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())}))
    os.replace(tmp, path)
    return {"cached": False, **out, "marker": str(path)}
