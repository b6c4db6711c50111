"""A quantized scan's mesostructure (services/dequantize.py) and the axis-energy measure
(services/metrics/axis_energy.py), on small synthetic surfaces."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
from scipy import ndimage as ndi

from services import dequantize as DQ
from services.metrics.axis_energy import ISOTROPIC_AXIS_ENERGY, axis_energy
from services.tangent import TextureFrames

PITCH = 100.0  # um


def _surface(size=256, seed=0, sigma=5.0, std_um=40.0):
    h = ndi.gaussian_filter(np.random.default_rng(seed).standard_normal((size, size)), sigma)
    return h * (std_um / h.std())


def _flat_frames(size, step_um=PITCH):
    z = np.zeros((size, size, 3), np.float32)
    t, b, n = z.copy(), z.copy(), z.copy()
    t[..., 0], b[..., 1], n[..., 2] = 1, 1, 1
    s = np.full((size, size), step_um, np.float32)
    return TextureFrames(t, b, n, np.zeros((size, size), np.int32), s, s.copy())


def _normals(h, step_um=PITCH):
    gx = np.gradient(h, axis=1) / step_um
    gy = -np.gradient(h, axis=0) / step_um
    n = np.stack([-gx, -gy, np.ones_like(h)], 2)
    return n / np.linalg.norm(n, axis=2, keepdims=True)


def test_axis_energy_isotropic_terraced_and_diagonal():
    assert ISOTROPIC_AXIS_ENERGY == pytest.approx(1 / 9)
    assert axis_energy(_surface(512, sigma=2.0)) == pytest.approx(ISOTROPIC_AXIS_ENERGY, abs=0.01)
    yy, xx = np.mgrid[0:128, 0:128].astype(float)
    assert axis_energy(np.floor(xx / 6.0)) == pytest.approx(1.0)
    assert axis_energy(np.floor(xx / 6.0), axis="x") == pytest.approx(1.0)
    assert axis_energy(np.floor(xx / 6.0), axis="y") == pytest.approx(0.0, abs=1e-9)
    assert axis_energy(np.floor((xx + yy) / 6.0)) < 0.06  # pixel staircases on the diagonal
    # A surface stretched 2x along x in texture space, measured in surface metric.
    h = _surface(512, sigma=2.0)
    stretched = cv2.resize(h, (1024, 512), interpolation=cv2.INTER_CUBIC)
    assert axis_energy(stretched) > 0.15
    assert axis_energy(stretched, aspect=0.5) == pytest.approx(ISOTROPIC_AXIS_ENERGY, abs=0.015)
    with pytest.raises(ValueError, match="tolerance_deg"):
        axis_energy(h, tolerance_deg=50)
    with pytest.raises(ValueError, match="no detail"):
        axis_energy(np.ones((32, 32)))


def test_estimate_quantization_of_8bit_and_float_maps():
    h = _surface(128)
    grey = np.clip(np.rint(h / 4.0) + 128, 0, 255)
    q = DQ.estimate_quantization(grey)
    assert q["quantized"] and q["step"] == 1.0 and q["noise_rms"] == pytest.approx(1 / np.sqrt(12))
    assert q["block_ratio"] == pytest.approx(1.0, abs=0.1) and not q["jpeg_blocks"]
    assert DQ.estimate_quantization(grey * 257)["step"] == 257.0  # 8-bit data in 16 bits
    assert not DQ.estimate_quantization(h.astype(np.float32))["quantized"]
    _ok, buf = cv2.imencode(".jpg", grey.astype(np.uint8), [cv2.IMWRITE_JPEG_QUALITY, 40])
    jpg = cv2.imdecode(buf, cv2.IMREAD_GRAYSCALE).astype(np.float64)
    qj = DQ.estimate_quantization(jpg, jpeg=True)
    assert qj["block_ratio"] > 1.2 and qj["jpeg_blocks"]
    with pytest.raises(ValueError, match="constant"):
        DQ.estimate_quantization(np.zeros((8, 8)))


def test_screened_poisson_follows_target_and_gradients():
    h = _surface(64)
    gx, gy = np.diff(h, axis=1), np.diff(h, axis=0)
    np.testing.assert_allclose(DQ.screened_poisson(h, gx, gy, lam=0.1), h, atol=1e-9)
    # A wrong target with exact gradients: only the target's mean survives at lam -> 0.
    out = DQ.screened_poisson(np.zeros_like(h), gx, gy, lam=1e-9)
    np.testing.assert_allclose(out - out.mean(), h - h.mean(), atol=1e-4)


@pytest.mark.parametrize("normal_size", [256, 128])
def test_fuse_normals_removes_quantization_terraces(normal_size):
    h = _surface(256, sigma=8.0, std_um=60.0)
    step = 24.0
    d = np.rint(h / step) * step  # an 8-bit map at 24 um a level
    # Normals of the true surface, at the displacement's size or at half of it.
    f = 256 // normal_size
    hn = cv2.resize(h, (normal_size, normal_size), interpolation=cv2.INTER_AREA)
    n = _normals(hn, step_um=PITCH * f)
    fused = DQ.fuse_normals(d, n, _flat_frames(normal_size, PITCH * f), pixel_size_um=PITCH,
                            crossover_px=32.0)
    assert fused.dtype == np.float32
    inner = (slice(16, -16), slice(16, -16))
    err_q = np.sqrt(np.mean((d - h)[inner] ** 2))
    err_f = np.sqrt(np.mean((fused - h)[inner] ** 2))
    assert err_q == pytest.approx(step / np.sqrt(12), rel=0.1)
    assert err_f < 0.35 * err_q
    # Shaded 4x finer (as the 16K output upsamples the scan), the terraces are axis-aligned.
    def up(a):
        return cv2.resize(a[64:192, 64:192], (512, 512), interpolation=cv2.INTER_CUBIC)

    e_true, e_q, e_f = (axis_energy(up(a), detail_sigma_px=16) for a in (h, d, fused))
    assert e_q > e_true + 0.08  # 0.25 against 0.15 for this small, smooth crop
    assert e_f < e_true + 0.01
