"""Threads for the coarse strips and the fine windows, with bounded memory.

Strips of the coarse pass and windows of the fine level are solved on ``_THREADS`` =
``min(4, cpus)`` threads (NumPy and ``scipy.fft`` release the GIL). :func:`_ordered_map`
returns results in order with at most ``_THREADS + 1`` in flight, so memory is bounded by a
few windows whatever the map size (docs/integration.md, "Memory bound"). Inside the pool
each DCT uses one FFT worker (``_tls.workers = 1``); outside it, all cores.
"""

from __future__ import annotations

import os
import threading
from collections import deque
from concurrent.futures import ThreadPoolExecutor

_CPUS = max(1, os.cpu_count() or 1)
_THREADS = min(_CPUS, 4)  # windows (and strips) solved concurrently; NumPy and the FFT drop the GIL
_tls = threading.local()  # per-thread FFT worker count (1 inside the pool)


def _in_pool(fn):
    def call(*a):
        _tls.workers = 1
        return fn(*a)
    return call


def _ordered_map(fn, items, pool: ThreadPoolExecutor | None):
    """fn over items, results in order, at most ``_THREADS + 1`` in flight (bounded memory)."""
    if pool is None:
        for it in items:
            yield fn(*it)
        return
    pending: deque = deque()
    call = _in_pool(fn)
    for it in items:
        pending.append(pool.submit(call, *it))
        if len(pending) > _THREADS:
            yield pending.popleft().result()
    while pending:
        yield pending.popleft().result()
