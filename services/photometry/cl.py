"""The layered Newton solve (:func:`services.photometry.layers._layered_newton_block`, Ghosh
et al. 2008 / Ma et al. 2007 section 4) in OpenCL: ``kernels/layered_newton.cl``, one work
item per pixel in double precision, on the process's one device (``services.opencl``).

The kernel runs NumPy's operations in NumPy's order (same start, damped steps, tilt limit,
per-pixel stop, zero step where singular); results agree with NumPy to rounding (a square
root where NumPy takes ``hypot``), each pixel's from its own data only. The table coefficients
are uploaded once per calibration and device. ``pyopencl`` is imported inside the functions:
it takes a while to import, and the NumPy path never needs it.
"""

from __future__ import annotations

import math
import threading
import weakref
from pathlib import Path

import numpy as np

from services.opencl import build_program, get_context
from services.photometry._common import _EPS
from services.photometry.calibration import RigCalibration, pixel_blocks

__all__ = ["layered_newton"]

_SOURCE = Path(__file__).with_name("kernels") / "layered_newton.cl"
_lock = threading.Lock()
_programs: dict = {}
_tables: dict = {}
_LOCAL = 64  # work items per group


def _program():
    """The built program, once per context."""
    ctx, _, _ = get_context()
    with _lock:
        prg = _programs.get(id(ctx))
        if prg is None:
            prg = _programs[id(ctx)] = build_program(_SOURCE.read_text(), [])
        return prg


def _table_buffer(cal: RigCalibration, table: np.ndarray):
    """Device copy of the (G G, 4, 6) cell coefficients of ``table`` (kept while ``cal`` lives)."""
    import pyopencl as cl

    ctx, _, _ = get_context()
    key = (id(ctx), id(cal))
    with _lock:
        buf = _tables.get(key)
        if buf is None:
            coef = np.ascontiguousarray(cal._coefficients("newton", table).T, dtype=np.float64)
            buf = _tables[key] = cl.Buffer(
                ctx, cl.mem_flags.READ_ONLY | cl.mem_flags.COPY_HOST_PTR, hostbuf=coef)
            weakref.finalize(cal, _tables.pop, key, None)
        return buf


def layered_newton(cal: RigCalibration, table: np.ndarray, g: np.ndarray, b: np.ndarray,
                   n0: np.ndarray, iterations: int = 10) -> tuple[np.ndarray, np.ndarray]:
    """``_layered_newton_block`` on the device over blocks of ``cal.block_pixels`` pixels:
    g (P, 3), b (P,), n0 (P, 3) -> n (P, 3), a (P,) in float64; ``table`` the (G, G, 6)
    gradient tables (specular then diffuse)."""
    import pyopencl as cl

    g = np.ascontiguousarray(g, dtype=np.float64).reshape(-1, 3)
    b = np.ascontiguousarray(b, dtype=np.float64).reshape(-1)
    n0 = np.ascontiguousarray(n0, dtype=np.float64).reshape(-1, 3)
    if not len(g) == len(b) == len(n0):
        raise ValueError(f"layered Newton: {len(g)} gradient vectors, {len(b)} single-scattering "
                         f"albedos and {len(n0)} start normals; they must be as many")
    count = len(g)
    n = np.empty((count, 3))
    a = np.empty(count)
    if count == 0:
        return n, a
    ctx, queue, device = get_context()
    local = min(_LOCAL, device.max_work_group_size)  # one size: PoCL compiles one per size
    coef = _table_buffer(cal, table)
    knl = cl.Kernel(_program(), "layered_newton")  # one per call: callers may be threads
    axis = cal.axis
    step = float(axis[1] - axis[0])
    lim = math.sin(math.radians(cal.max_tilt_deg)) * 0.999
    mf = cl.mem_flags
    block = max(int(cal.block_pixels), 1)
    d_n = cl.Buffer(ctx, mf.WRITE_ONLY, size=min(count, block) * 3 * 8)
    d_a = cl.Buffer(ctx, mf.WRITE_ONLY, size=min(count, block) * 8)
    for sl in pixel_blocks(count, block):
        p = sl.stop - sl.start
        ro = mf.READ_ONLY | mf.USE_HOST_PTR  # no copy on a CPU device; blocking below
        d_g = cl.Buffer(ctx, ro, hostbuf=g[sl])
        d_b = cl.Buffer(ctx, ro, hostbuf=b[sl])
        d_n0 = cl.Buffer(ctx, ro, hostbuf=n0[sl])
        knl.set_args(coef, d_g, d_b, d_n0, d_n, d_a, np.int32(p), np.int32(len(axis)),
                     np.float64(axis[0]), np.float64(step), np.float64(axis[-1]), np.float64(lim),
                     np.float64(_EPS), np.int32(iterations))
        cl.enqueue_nd_range_kernel(queue, knl, (-(-p // local) * local,), (local,))
        cl.enqueue_copy(queue, n[sl], d_n)
        cl.enqueue_copy(queue, a[sl], d_a, is_blocking=True)
        d_g.release()
        d_b.release()
        d_n0.release()
    return n, a
