"""The renderer's OpenCL path: ``kernels/render.cl``, the NumPy shading and the box average
fused in one kernel per tile, on the one device of ``services.opencl`` (``get_context()``).

The kernel is compiled per configuration (lobe count, channels, factor, diffuse-normal source,
light kind, regions, single scattering) with ``-cl-fast-relaxed-math``; it agrees with the
NumPy reference (``services.render.shade``) to about 1e-5 relative.
"""

from __future__ import annotations

import threading
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from services.render.lobes import _MAX_LOBES, _N_MU, _SET_STRIDE

if TYPE_CHECKING:
    from services.render.setup import _Block, _Setup

__all__ = ["opencl_available"]

_CL_SOURCE = Path(__file__).with_name("kernels") / "render.cl"
_cl_lock = threading.Lock()
_cl_programs: dict[Any, Any] = {}


def opencl_available() -> bool:
    """True where the OpenCL device of ``services.opencl`` can be opened."""
    try:
        _cl_program()
        return True
    except Exception:  # noqa: BLE001 - any failure means: use numpy
        return False


def _cl_program(config: tuple[tuple[str, int], ...] = ()):
    """(context, queue, kernel) for one configuration, built once per context."""
    from services.opencl import build_program, get_context  # the one place that picks the device

    ctx, queue, _ = get_context()
    key = (id(ctx), config)
    with _cl_lock:
        kernel = _cl_programs.get(key)
        if kernel is None:
            import pyopencl as cl

            defines = {"N_MU": _N_MU, "MAX_LOBES": _MAX_LOBES, "SET_STRIDE": _SET_STRIDE, "NLOBES": 2,
                       "NCH": 1, "FACTOR": 1, "DMODE": 2, "LIGHT_POS": 0, "HAS_IDX": 0, "HAS_SS": 1,
                       **dict(config)}
            # fast-relaxed-math: 30 % less time on PoCL; agreement with NumPy stays ~1e-6 (tested)
            opts = [f"-D{k}={int(v)}" for k, v in sorted(defines.items())] + ["-cl-fast-relaxed-math"]
            prg = build_program(_CL_SOURCE.read_text(), opts)
            kernel = _cl_programs[key] = cl.Kernel(prg, "shade")
    return ctx, queue, kernel  # set_args and enqueue under _cl_lock


def _shade_opencl(setup: _Setup, b: _Block, factor: int) -> np.ndarray:
    """The same shading as ``_shade_numpy`` followed by ``_downsample``, as one kernel."""
    import pyopencl as cl

    halo = setup.halo
    h, w = b.y1 - b.y0, b.x1 - b.x0
    oh, ow, nch = h // factor, w // factor, setup.channels
    dmode = 1 if b.dn is not None else (0 if b.zblur is not None else 2)
    config = (("NLOBES", max(len(s.ms) for s in setup.sets)), ("NCH", nch), ("FACTOR", factor),
              ("DMODE", dmode), ("LIGHT_POS", int(setup.light_pos is not None)),
              ("HAS_IDX", int(b.idx is not None)), ("HAS_SS", int(setup.has_ss)))
    ctx, queue, kernel = _cl_program(config)
    mf = cl.mem_flags
    ro = mf.READ_ONLY | mf.COPY_HOST_PTR

    def buf(a):
        return cl.Buffer(ctx, ro, hostbuf=np.ascontiguousarray(a))

    dummy = np.zeros(1, np.float32)
    maps = []
    for m in (b.spec, b.diff, b.ss):
        px = 0 if m.shape[:2] == (1, 1) else m.shape[2]
        maps += [buf(m), np.int32(px), np.int32(m.shape[2])]
    H, W = setup.shape
    dx = setup.dx
    if setup.light_pos is None:
        light = np.array([*setup.light_dir, 0.0], np.float32)
        irr_scale = 1.0
    else:
        light = np.array([*setup.light_pos, 0.0], np.float32)
        irr_scale = float(setup.light_pos @ setup.light_pos)
    view = np.array([*setup.view, 0.0], np.float32)
    hv = setup.half_vector
    hdir = np.zeros(4, np.float32) if hv is None else np.array([*hv, hv @ setup.view], np.float32)
    ks, kd, kss = setup.pol_weights
    out = np.empty((oh, ow, nch), np.float32)
    with _cl_lock:
        out_buf = cl.Buffer(ctx, mf.WRITE_ONLY, out.nbytes)
        args = (
            buf(b.zpad), buf(b.zblur if b.zblur is not None else dummy),
            buf(b.dn if b.dn is not None else dummy),
            buf(b.idx if b.idx is not None else np.zeros(1, np.uint8)),
            np.int32(w), np.int32(h), np.int32(w + 2 * halo), np.int32(halo), np.float32(0.5 / dx),
            buf(setup.set_params), buf(setup.tables),
            *maps,
            light, hdir, np.float32(irr_scale),
            np.float32(dx), np.float32((b.x0 + 0.5 - W / 2) * dx), np.float32((H / 2 - 0.5 - b.y0) * dx),
            view, np.float32(ks), np.float32(kd), np.float32(kss), out_buf,
        )
        kernel.set_args(*args)  # ``args`` keeps the buffers alive until the copy has finished
        cl.enqueue_nd_range_kernel(queue, kernel, (ow, oh), None)
        cl.enqueue_copy(queue, out, out_buf, is_blocking=True)
        del args
    return out
