"""The OpenCL path of synthesis: program cache and the level solver.

The device is the process's one choice (``services.opencl``). Kernels live in ``kernels/*.cl``
and are built once per context and set of compile-time constants.

The kernels run exactly the algorithm of ``matching.NumpySolver`` (same candidates, same
order, same hash-based random numbers, the same ``passes.pass_config``); only floating-point
summation order differs. ``pyopencl`` is imported inside the functions that use it: it takes
seconds to import, and the NumPy path never needs it.
"""

from __future__ import annotations

import logging
import math
import threading
import weakref
from pathlib import Path

import numpy as np

from services.opencl import build_program, get_context
from services.synthesis.params import SUBPASSES
from services.synthesis.passes import pass_config
from services.synthesis.rng import pass_key

log = logging.getLogger(__name__)

__all__ = [
    "ClSolver",
    "project_target",
    "render_band",
]

_KERNELS = Path(__file__).with_name("kernels")
_lock = threading.Lock()
_programs: dict = {}
_exemplar_buffers: dict = {}


def kernel(name: str, entry: str, defines: dict[str, int]):
    """Build ``kernels/<name>.cl`` with ``-D`` constants, once per context and constants, and
    return its kernel ``entry`` (one instance per build: callers run on one thread)."""
    import pyopencl as cl

    ctx, _, _ = get_context()
    key = (id(ctx), name, entry, tuple(sorted(defines.items())))
    with _lock:
        knl = _programs.get(key)
        if knl is None:
            src = (_KERNELS / f"{name}.cl").read_text()
            opts = [f"-D{k}={int(v)}" for k, v in sorted(defines.items())]
            prg = build_program(src, opts)
            knl = _programs[key] = cl.Kernel(prg, entry)
        return knl


def layout(lev) -> tuple[int, int, int]:
    """(VW, DPB, DAB): the vector width and the blocks of each term in the kernels."""
    vw = 8 if max(lev.dp, lev.da) <= 8 else 16
    return vw, -(-lev.dp // vw), -(-lev.da // vw)


def identity_filters(lev) -> bool:
    """True for the no-PCA basis (diagonal filters over the full window)."""
    nn = lev.n * lev.n
    filt = lev.basis_p.filters.reshape(nn, -1)
    return lev.dp == nn and not np.count_nonzero(filt - np.diag(np.diag(filt)))


def _interleave(a: np.ndarray, vw: int) -> np.ndarray:
    """Half floats in the kernels' order: in each block of vw, dims (k, k + vw/2) side by side."""
    h = a.astype(np.float16).reshape(a.shape[:-1] + (-1, 2, vw // 2))
    return np.ascontiguousarray(np.swapaxes(h, -1, -2)).reshape(a.shape)


def _pad_blocks(a: np.ndarray, blocks: int, vw: int) -> np.ndarray:
    out = np.zeros(a.shape[:-1] + (blocks * vw,), a.dtype if a.dtype == np.float16 else np.float32)
    out[..., : a.shape[-1]] = a
    return out


def _level_buffers(lev):
    """Device copies of one exemplar level (kept while the level lives)."""
    import pyopencl as cl

    ctx, _, _ = get_context()
    key = id(lev)
    with _lock:
        bufs = _exemplar_buffers.get(key)
        if bufs is None:
            mf = cl.mem_flags
            ro = mf.READ_ONLY | mf.COPY_HOST_PTR
            vw, dpb, dab = layout(lev)
            nn = lev.n * lev.n
            filt = lev.basis_p.filters.reshape(nn, -1)
            if identity_filters(lev):
                filt = np.ascontiguousarray(np.diag(filt))  # no PCA: the diagonal weights
            else:
                filt = _pad_blocks(filt, dpb, vw)
            parts = [_pad_blocks(lev.fex[..., : lev.dp], dpb, vw)]
            if dab:
                parts.append(_pad_blocks(lev.fex[..., lev.dp :], dab, vw))
            fex = _interleave(np.concatenate(parts, axis=2) if len(parts) > 1 else parts[0], vw)
            kset = lev.kset if lev.kset.shape[2] else np.zeros((1, 1, 1, 2), np.int32)
            bufs = {
                "ex": cl.Buffer(ctx, ro, hostbuf=np.ascontiguousarray(lev.ex, np.float32)),
                "fex": cl.Buffer(ctx, ro, hostbuf=np.ascontiguousarray(fex, np.float16)),
                "filt": cl.Buffer(ctx, ro, hostbuf=np.ascontiguousarray(filt, np.float32)),
                "kset": cl.Buffer(ctx, ro, hostbuf=np.ascontiguousarray(kset, np.int32)),
            }
            del fex
            _exemplar_buffers[key] = bufs
            weakref.finalize(lev, _exemplar_buffers.pop, key, None)
        return bufs


class ClSolver:
    """One level of synthesis in OpenCL; the same interface as ``matching.NumpySolver``.

    The source map stays on the device between passes; ``coords()`` reads it back.
    """

    # Work-group shape: 16 x 4 class pixels (a 32 x 8 block) measured fastest on PoCL's CPU
    # device; None lets the driver choose.
    local_size: tuple[int, int] | None = (16, 4)

    def __init__(self, pyr, level: int, target, coords: np.ndarray, context=None) -> None:
        import pyopencl as cl

        self._cl = cl
        self.pyr, self.level, self.target = pyr, level, target
        self.lev = lev = pyr.levels[level]
        self.ctx, self.queue, self.device = get_context()
        s = np.ascontiguousarray(coords, dtype=np.int32)
        if s.shape != tuple(target.shape) + (2,):
            raise ValueError(f"coords {s.shape} do not match the domain {target.shape}")
        self.h, self.w = target.shape
        mf = cl.mem_flags
        self.bufs = _level_buffers(lev)
        self.s_a = cl.Buffer(self.ctx, mf.READ_WRITE | mf.COPY_HOST_PTR, hostbuf=s)
        self.s_b = cl.Buffer(self.ctx, mf.READ_WRITE, size=s.nbytes)
        bp = np.ascontiguousarray(lev.ex[s[..., 0], s[..., 1]], np.float32)
        self.b_a = cl.Buffer(self.ctx, mf.READ_WRITE | mf.COPY_HOST_PTR, hostbuf=bp)
        self.b_b = cl.Buffer(self.ctx, mf.READ_WRITE, size=bp.nbytes)
        vw, _dpb, dab = layout(lev)
        if not dab:
            fb = np.zeros(16, np.float32)
        elif getattr(target, "fb_padded", None) is not None:  # from project_target
            fb = target.fb_padded
        else:
            fb = _pad_blocks(target.fb, dab, vw)
        self.fb = cl.Buffer(self.ctx, mf.READ_ONLY | mf.COPY_HOST_PTR, hostbuf=fb)
        self._nbytes, self._bbytes = s.nbytes, bp.nbytes
        self._programs = {}
        self.pen = None  # the occurrence penalty's buffer (set_penalty), None: off
        self.tgain = 1.0  # the B' window features' factor (set_target_gain)
        self._pen_off = cl.Buffer(self.ctx, mf.READ_ONLY, size=4)

    def set_target_gain(self, g: float) -> None:
        """The factor of the B' window's features (``SynthesisParams.target_match``)."""
        self.tgain = float(g)

    def set_penalty(self, pen: np.ndarray | None) -> None:
        """The occurrence penalty per exemplar pixel of this level (None: off)."""
        if pen is None:
            self.pen = None
            return
        mf = self._cl.mem_flags
        self.pen = self._cl.Buffer(
            self.ctx, mf.READ_ONLY | mf.COPY_HOST_PTR, hostbuf=np.ascontiguousarray(pen, np.float32)
        )

    def _kernel(self, jump2: int, pen: int):
        lev = self.lev
        prg = self._programs.get((jump2, pen))
        if prg is None:
            prg = self._programs[(jump2, pen)] = kernel(
                "analogies", "correct", _defines(lev, jump2, pen)
            )
        return prg

    def run_pass(self, pass_: int) -> None:
        cl = self._cl
        cfg = pass_config(self.pyr, self.level, pass_, self.target.shape)
        knl = self._kernel(int(cfg.jump > 1), int(self.pen is not None))
        he, we = self.lev.shape
        oy, ox = self.target.origin
        for sub, (cy, cx) in enumerate(SUBPASSES):
            cy0, cx0 = (cy - oy) % 2, (cx - ox) % 2
            ny, nx = max(0, -(-(self.h - cy0) // 2)), max(0, -(-(self.w - cx0) // 2))
            if ny == 0 or nx == 0:
                continue
            cl.enqueue_copy(self.queue, self.s_b, self.s_a, byte_count=self._nbytes)
            cl.enqueue_copy(self.queue, self.b_b, self.b_a, byte_count=self._bbytes)
            key = pass_key(cfg.seed, cfg.level, cfg.pass_, sub)
            ls = self.local_size
            gsize = (nx, ny) if ls is None else (-(-nx // ls[0]) * ls[0], -(-ny // ls[1]) * ls[1])
            knl(
                self.queue,
                gsize,
                ls,
                self.s_a,
                self.s_b,
                self.b_a,
                self.b_b,
                self.bufs["ex"],
                self.bufs["fex"],
                self.fb,
                self.bufs["filt"],
                self.bufs["kset"],
                self.pen if self.pen is not None else self._pen_off,
                np.int32(self.h),
                np.int32(self.w),
                np.int32(he),
                np.int32(we),
                np.int32(oy),
                np.int32(ox),
                np.int32(cy0),
                np.int32(cx0),
                np.uint32(key),
                np.int32(cfg.jump),
                np.float32(cfg.coh_factor),
                np.int32(cfg.rs_radius),
                np.int32(cfg.rs_samples),
                np.float32(self.tgain),
            )
            self.s_a, self.s_b = self.s_b, self.s_a
            self.b_a, self.b_b = self.b_b, self.b_a
        self.queue.finish()

    def coords(self) -> np.ndarray:
        out = np.empty((self.h, self.w, 2), np.int32)
        self._cl.enqueue_copy(self.queue, out, self.s_a)
        return out


def _defines(lev, jump2: int = 0, pen: int = 0) -> dict[str, int]:
    vw, dpb, dab = layout(lev)
    return {
        "N": lev.n,
        "R": lev.r,
        "VW": vw,
        "HW": vw // 2,
        "DPB": dpb,
        "DAB": dab,
        "K": max(0, lev.kset.shape[2]),
        "JUMP2": jump2,
        "IDENTITY": int(identity_filters(lev)),
        "PEN": int(pen),
    }


# Pixels of a row one work item of ``project`` computes: each filter tap is loaded once for
# all of them (measured on PoCL's CPU device, 2048^2 at 13 x 13: 8 pixels 1.8 s, 4 pixels 2.5 s,
# 1 pixel 3.5 s under the same load; identical results).
PROJECT_PX = 8


def project_target(lev, big: np.ndarray) -> np.ndarray:
    """The A/B features of the scan's band over a domain, in the kernels' padded layout.

    ``big`` is the band over the domain plus ``lev.r`` on each side; returns (h, w, DAB * VW)
    float32 (``target.target_level`` computes the same with ``pca.project``).
    """
    import pyopencl as cl

    ctx, queue, _ = get_context()
    vw, _dpb, dab = layout(lev)
    r = lev.r
    h, w = big.shape[0] - 2 * r, big.shape[1] - 2 * r
    filt = _pad_blocks(lev.basis_a.filters.reshape(lev.n * lev.n, -1), dab, vw)
    mf = cl.mem_flags
    img = cl.Buffer(
        ctx, mf.READ_ONLY | mf.COPY_HOST_PTR, hostbuf=np.ascontiguousarray(big, np.float32)
    )
    fb = cl.Buffer(ctx, mf.READ_ONLY | mf.COPY_HOST_PTR, hostbuf=np.ascontiguousarray(filt))
    out = np.empty((h, w, dab * vw), np.float32)
    ob = cl.Buffer(ctx, mf.WRITE_ONLY, size=out.nbytes)
    knl = kernel("analogies", "project", {**_defines(lev), "PX": PROJECT_PX})
    # PROJECT_PX pixels of a row per work item (the kernel's register blocking).
    items = -(-w // PROJECT_PX)
    gs = (-(-items // 16) * 16, -(-h // 4) * 4)
    knl(queue, gs, (16, 4), img, fb, ob, np.int32(h), np.int32(w))
    cl.enqueue_copy(queue, out, ob)
    return out


def render_band(
    coords: np.ndarray,
    origin,
    box,
    values: np.ndarray,
    *,
    sigma: float = 1.0,
    preserve_variance: bool = False,
    mean: float = 0.0,
    exponent: float = 1.0,
    lev=None,
) -> np.ndarray:
    """``analogies.render_band`` on the device (float32 sums; same votes)."""
    import pyopencl as cl

    ctx, queue, _ = get_context()
    vals = np.ascontiguousarray(values, np.float32)
    nch = 1 if vals.ndim == 2 else vals.shape[2]
    he, we = vals.shape[:2]
    y0, y1, x0, x1 = box
    h, w = y1 - y0, x1 - x0
    dh, dw = coords.shape[:2]
    w1 = math.exp(-1.0 / (2 * sigma * sigma)) if sigma > 0 else 0.0
    w2 = math.exp(-2.0 / (2 * sigma * sigma)) if sigma > 0 else 0.0
    mf = cl.mem_flags
    sb = cl.Buffer(
        ctx, mf.READ_ONLY | mf.COPY_HOST_PTR, hostbuf=np.ascontiguousarray(coords, np.int32)
    )
    vb = cl.Buffer(ctx, mf.READ_ONLY | mf.COPY_HOST_PTR, hostbuf=vals)
    out = np.empty((h, w) if nch == 1 else (h, w, nch), np.float32)
    ob = cl.Buffer(ctx, mf.WRITE_ONLY, size=out.nbytes)
    knl = kernel(
        "analogies",
        "vote",
        {"N": 1, "R": 0, "VW": 8, "HW": 4, "DPB": 1, "DAB": 0, "K": 0, "JUMP2": 0, "IDENTITY": 0},
    )
    gs = (-(-w // 16) * 16, -(-h // 4) * 4)
    knl(
        queue,
        gs,
        (16, 4),
        sb,
        vb,
        ob,
        np.int32(dh),
        np.int32(dw),
        np.int32(y0 - origin[0]),
        np.int32(x0 - origin[1]),
        np.int32(h),
        np.int32(w),
        np.int32(he),
        np.int32(we),
        np.int32(nch),
        np.float32(w1),
        np.float32(w2),
        np.int32(bool(preserve_variance) and sigma > 0),
        np.float32(mean),
        np.float32(0.5 * exponent),
    )
    cl.enqueue_copy(queue, out, ob)
    return out
