"""Counter-based random numbers, identical in NumPy and in the OpenCL kernels.

Every random draw of the search (the coarsest level's random map, the PatchMatch random-search
samples of Barnes et al. 2009) is a hash of (seed, level, pass, sub-pass, kind) and of the
global pixel and sample (lowbias32 rounds), not a stream, so results do not depend on thread
count, tiling or the backend (Lefebvre & Hoppe 2005's parallel synthesis; SPEC section 6).
"""

from __future__ import annotations

import numpy as np

__all__ = ["hash_u32", "pass_key"]

_M32 = 0xFFFFFFFF


def _mix_int(x: int) -> int:
    x &= _M32
    x ^= x >> 16
    x = (x * 0x7FEB352D) & _M32
    x ^= x >> 15
    x = (x * 0x846CA68B) & _M32
    x ^= x >> 16
    return x


def pass_key(seed: int, level: int, pass_: int, sub: int, kind: int = 0) -> int:
    """The 32-bit key of one (seed, level, pass, sub-pass, kind) step."""
    h = _mix_int((seed & _M32) ^ 0x9E3779B9)
    return _mix_int(
        h ^ ((level & 0xFF) << 24 | (pass_ & 0xFFFF) << 8 | (sub & 0xF) << 4 | (kind & 0xF))
    )


def _mix(x: np.ndarray) -> np.ndarray:
    x = x ^ (x >> np.uint32(16))
    x = x * np.uint32(0x7FEB352D)
    x = x ^ (x >> np.uint32(15))
    x = x * np.uint32(0x846CA68B)
    return x ^ (x >> np.uint32(16))


def hash_u32(key: int, gy: np.ndarray, gx: np.ndarray, sample: int = 0) -> np.ndarray:
    """Hash of (key, global row, global column, sample) as uint32 (lowbias32 rounds)."""
    gy = np.asarray(gy).astype(np.uint32)
    gx = np.asarray(gx).astype(np.uint32)
    h = _mix(np.full(gy.shape, key, np.uint32) ^ gy)
    h = _mix(h ^ gx)
    return _mix(h + np.uint32(((sample + 1) * 0x9E3779B9) & _M32))
