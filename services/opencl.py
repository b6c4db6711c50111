"""The one OpenCL device choice of a process, for synthesis and render alike.

The entry point (the CLI, a worker) says which device with ``configure(spec)``, taking it from
its settings (``MICROGEO_OPENCL_DEVICE``); nothing here reads the environment. A spec is
``"<platform>:<index>"``, ``<platform>`` matched against the platform's name and vendor
(``pocl:0``, ``nvidia:0``, ``intel:1``), or ``gpu`` / ``cpu`` for the first device of that
type; empty: the first GPU, else the first CPU device. The context is made on first use, once
per process, and logged. Each area builds its own kernels (``synthesis/kernels``,
``render/kernels``) on this context with ``build_program``.
"""

from __future__ import annotations

import logging
import threading

log = logging.getLogger(__name__)

__all__ = [
    "available",
    "build_program",
    "configure",
    "describe",
    "device_spec",
    "get_context",
    "resolve_backend",
]

_lock = threading.Lock()
_state: dict = {}
_spec: list[str] = [""]


def configure(spec: str | None) -> None:
    """Choose this process's device. Once its context exists, only a spec naming that same
    device is accepted (kernels and buffers already live on it); another raises RuntimeError."""
    spec = (spec or "").strip()
    with _lock:
        if "ctx" in _state and spec != _spec[0]:
            _, device = _pick(spec)
            if device.int_ptr != _state["device"].int_ptr:
                raise RuntimeError(
                    f"OpenCL device already chosen ({_state['desc']}); cannot switch to {spec!r}"
                )
        _spec[0] = spec


def device_spec() -> str:
    """The configured device spec (``""``: the default choice)."""
    return _spec[0]


def _pick(spec: str):
    import pyopencl as cl

    try:
        platforms = cl.get_platforms()
    except cl.Error as exc:  # no ICD loader / no platform
        raise RuntimeError(f"no OpenCL platform ({exc})") from exc
    devices = []
    for p in platforms:
        try:
            for d in p.get_devices():
                devices.append((p, d))
        except cl.Error:
            continue
    if not devices:
        raise RuntimeError("no OpenCL device")
    s = spec.lower()
    if s in ("gpu", "cpu"):
        want = cl.device_type.GPU if s == "gpu" else cl.device_type.CPU
        found = [pd for pd in devices if pd[1].type & want]
        if not found:
            raise RuntimeError(f"no OpenCL {s.upper()} device (asked by {spec!r})")
        return found[0]
    if s:
        name, _, idx = s.partition(":")
        idx = int(idx) if idx.strip() else 0
        found = [
            pd
            for pd in devices
            if name in pd[0].name.lower()
            or name in pd[0].vendor.lower()
            or (name == "pocl" and "portable computing" in pd[0].name.lower())
        ]
        if len(found) <= idx:
            names = ", ".join(f"{p.name}: {d.name}" for p, d in devices)
            raise RuntimeError(f"OpenCL device {spec!r} not found (have: {names})")
        return found[idx]
    gpus = [pd for pd in devices if pd[1].type & cl.device_type.GPU]
    return gpus[0] if gpus else devices[0]



def get_context(spec: str | None = None):
    """The process's (context, queue, device), chosen once and logged. ``spec`` configures it
    first when given."""
    if spec is not None:
        configure(spec)
    with _lock:
        if "ctx" not in _state:
            import pyopencl as cl

            platform, device = _pick(_spec[0])
            ctx = cl.Context([device])
            queue = cl.CommandQueue(ctx)
            _state.update(
                ctx=ctx, queue=queue, device=device, desc=f"{platform.name} / {device.name.strip()}"
            )
            log.info("OpenCL device: %s (requested %r)", _state["desc"], _spec[0] or "default")
        return _state["ctx"], _state["queue"], _state["device"]


def build_program(source: str, options: list[str]):
    """Build ``source`` on the process's context with ``options`` and ``-w``: the compiler's
    warnings (PoCL's notes on float16 vector ABIs on every build) are not printed to the
    user's terminal, and any other output of a successful build goes to the log at DEBUG; a
    failed build raises with its log, as PyOpenCL does."""
    import warnings

    import pyopencl as cl

    ctx, _, _ = get_context()
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always", cl.CompilerWarning)
        prg = cl.Program(ctx, source).build(options=[*options, "-w"])
    for w in caught:
        if issubclass(w.category, cl.CompilerWarning):
            log.debug("OpenCL build said: %s", w.message)
        else:
            warnings.warn_explicit(w.message, w.category, w.filename, w.lineno)
    return prg


def describe() -> str:
    """The chosen device in words, or why there is none."""
    try:
        get_context()
        return _state["desc"]
    except Exception as exc:  # noqa: BLE001
        return f"none ({exc})"


def available() -> bool:
    """True where an OpenCL device can be opened."""
    try:
        get_context()
        return True
    except Exception:  # noqa: BLE001
        return False


def resolve_backend(backend: str, *, fp64: bool = False) -> str:
    """``auto``: ``opencl`` where a device can be opened (and, with ``fp64``, does double
    precision: ``cl_khr_fp64``), else ``numpy``; ``numpy`` and ``opencl`` as given (``opencl``
    with ``fp64`` on a device without it raises, naming it)."""
    if backend not in ("auto", "numpy", "opencl"):
        raise ValueError(f"backend must be auto, numpy or opencl, got {backend!r}")
    if backend == "numpy" or (backend == "auto" and not available()):
        return "numpy"
    if fp64:
        _, _, device = get_context()
        if "cl_khr_fp64" not in device.extensions.split():
            if backend == "auto":
                return "numpy"
            raise RuntimeError(f"OpenCL device {_state['desc']} has no double precision (cl_khr_fp64)")
    return "opencl"
