"""Normal integration (services/integrate.py): exactness, dtype policy, masks, perspective,
files, argument checks."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from services.integrate import integrate_file, integrate_gradients, integrate_normals, plan
from services.integrate import solvers as integ  # the rectangle solve, patched below

REPO = Path(__file__).resolve().parents[1]
SHARED_DATA = REPO.parent / "shared" / "data"


def _surface(h: int, w: int, seed: int = 0, pitch: float = 1.0):
    """Sum of Gaussian bumps (um) with exact slopes p = dz/dx, q = dz/dy (y up), x in um."""
    rng = np.random.default_rng(seed)
    r, c = np.mgrid[0:h, 0:w].astype(np.float64)
    z = np.zeros((h, w))
    zc = np.zeros((h, w))
    zr = np.zeros((h, w))
    for _ in range(12):
        cy, cx = rng.uniform(0, h), rng.uniform(0, w)
        s = rng.uniform(0.05, 0.2) * max(h, w)
        g = rng.uniform(-1, 1) * s * 0.3 * np.exp(-((c - cx) ** 2 + (r - cy) ** 2) / (2 * s * s))
        z += g
        zc += -g * (c - cx) / s**2
        zr += -g * (r - cy) / s**2
    # x = c * pitch, so dz/dx = zc / pitch with z scaled by pitch: keep slopes, scale heights
    return z * pitch, zc, -zr


def _normals(p, q):
    n = np.dstack([-p, -q, np.ones_like(p)])
    return n / np.linalg.norm(n, axis=2, keepdims=True)


def _rel_rmse(h, z, sel=None):
    if sel is None:
        sel = np.ones(z.shape, bool)
    e = (h[sel] - h[sel].mean()) - (z[sel] - z[sel].mean())
    return float(np.sqrt(np.mean(e**2)) / np.ptp(z[sel]))


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
@pytest.mark.parametrize("tile", [64, 2048])
def test_integrate_normals_exact_for_consistent_field(dtype, tile):
    z, p, q = _surface(256, 256, pitch=7.0)
    h = integrate_normals(_normals(p, q).astype(dtype), pixel_size_um=7.0, tile=tile)
    assert h.dtype == np.float32 and h.shape == (256, 256)
    assert _rel_rmse(h, z) < 1e-6  # goal: ~1e-4 of the range
    assert abs(float(h.mean())) < 1e-3 * np.ptp(z)


def test_integrate_tiling_is_exercised_and_matches_direct():
    assert plan((256, 256), 64)["windows"] > 4
    assert plan((256, 256), 2048)["windows"] == 1
    z, p, q = _surface(200, 333, seed=3)
    n = _normals(p, q)
    tiled = integrate_normals(n, tile=64)
    direct = integrate_normals(n, tile=2048)
    assert np.abs(tiled - direct).max() < 1e-5 * np.ptp(z)


def test_integrate_gradients_inconsistent_field_blends_without_seams():
    z, p, q = _surface(512, 512, seed=1)
    rng = np.random.default_rng(1)
    p2, q2 = p + rng.normal(0, 0.05, p.shape), q + rng.normal(0, 0.05, q.shape)
    ref = integrate_gradients(p2, q2, tile=4096)  # one direct solve
    tiled = integrate_gradients(p2, q2, tile=128)
    noise_part = np.sqrt(np.mean(((ref - ref.mean()) - (z - z.mean())) ** 2))
    d = (tiled - tiled.mean()) - (ref - ref.mean())
    assert np.sqrt(np.mean(d**2)) < 0.05 * noise_part


def test_integrate_gradients_plane():
    h = integrate_gradients(np.full((32, 48), 0.5), np.full((32, 48), -0.25), pixel_size_um=2.0)
    assert np.allclose(np.diff(h, axis=1), 1.0, atol=1e-4)  # 0.5 um/um * 2 um/px
    assert np.allclose(np.diff(h, axis=0), 0.5, atol=1e-4)  # y up: rows go down, dz/drow = +0.5


def test_dtype_policy_low_frequencies_in_float64(monkeypatch):
    # Why: a float32 DCT solve of a 1K map with a 3 mm range is off by ~1e-3 um; float64 by 1e-13.
    n = 1024
    y, x = np.mgrid[0:n, 0:n] / n
    z = 3000 * (1 - (x - 0.5) ** 2 - (y - 0.5) ** 2) + 20 * np.sin(2 * np.pi * x * n / 16)
    gx, gy = np.diff(z, axis=1), np.diff(z, axis=0)
    err = {}
    for dt in (np.float32, np.float64):
        zz = integ._solve_rect(gx.astype(dt), gy.astype(dt), dt).astype(np.float64)
        err[dt] = np.sqrt(np.mean(((zz - zz.mean()) - (z - z.mean())) ** 2))
    assert err[np.float64] < 1e-9
    assert err[np.float32] > 1e-5
    # The coarse (low-frequency) solve runs in float64 even for float32 input.
    seen = []
    real = integ._solve_rect

    def spy(gx, gy, dtype, *a, **k):
        seen.append(np.dtype(dtype))
        return real(gx, gy, dtype, *a, **k)

    monkeypatch.setattr(integ, "_solve_rect", spy)
    zz, p, q = _surface(256, 256)
    h32 = integrate_normals(_normals(p, q).astype(np.float32), tile=64)
    assert seen[0] == np.float64  # the coarse level
    assert set(seen[1:]) == {np.dtype(np.float32)}  # the windows keep the input's float32
    seen.clear()
    h64 = integrate_normals(_normals(p, q), tile=64)
    assert set(seen) == {np.dtype(np.float64)}
    assert np.abs(h32 - h64).max() < 1e-5 * np.ptp(zz)


@pytest.mark.parametrize("tile", [64, 2048])
def test_integrate_normals_masked(tile):
    z, p, q = _surface(256, 256, seed=2)
    r, c = np.mgrid[0:256, 0:256]
    mask = ((r - 128) ** 2 / 110**2 + (c - 120) ** 2 / 90**2 < 1) | ((r - 40) ** 2 + (c - 220) ** 2 < 25**2)
    n = _normals(p, q)
    n[~mask] = np.nan  # outside the mask anything goes
    h = integrate_normals(n, mask=mask, tile=tile)
    assert np.all(h[~mask] == 0)
    from scipy import ndimage

    lab, k = ndimage.label(mask)
    assert k == 2
    for i in (1, 2):  # each part has its own constant
        assert _rel_rmse(h, z, lab == i) < 1e-5


def test_integrate_masked_least_squares_natural_boundary():
    # A field that is consistent inside the mask only: outside it is garbage.
    z, p, q = _surface(96, 128, seed=5)
    mask = np.zeros((96, 128), bool)
    mask[10:80, 20:110] = True
    p2, q2 = p.copy(), q.copy()
    p2[~mask] = 5.0
    q2[~mask] = -3.0
    h = integrate_gradients(p2, q2, mask=mask)
    assert _rel_rmse(h, z, mask) < 1e-5


def _diligent(obj: str):
    d = SHARED_DATA / "diligent-normals" / obj
    if not d.exists():
        pytest.skip(f"real data not available: {d} is absent (a clone outside the workplace)")
    from microgeo.bench.integrate_bench import load_diligent

    return load_diligent(obj, d.parent)


def test_integrate_perspective_diligent_cat():
    from microgeo.bench.integrate_bench import PUBLISHED_K0, made

    data = _diligent("cat")
    depth = integrate_normals(data["normals"], mask=data["mask"], intrinsics=data["K"])
    assert depth.dtype == np.float32
    assert np.all(depth[data["mask"]] > 0) and np.all(depth[~data["mask"]] == 0)
    err = made(depth.astype(np.float64), data["depth_gt"], data["mask"])
    # Converged least squares; the published plain least-squares (k=0) figure is 1.60 mm.
    assert err < PUBLISHED_K0["cat"]
    assert err < 0.6


def test_integrate_perspective_exact_for_synthetic_depth():
    # A tilted, curved surface seen by a pinhole camera: normals from the exact depth.
    h, w = 120, 160
    K = np.array([[300.0, 0, 80], [0, 310.0, 60], [0, 0, 1]])
    v, u = np.mgrid[0:h, 0:w].astype(np.float64)
    X, Y = (u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1]
    d = 500 + 40 * np.sin(u / 25) * np.cos(v / 30) + 0.3 * u
    P = np.dstack([X * d, Y * d, d])  # camera frame: x right, y down, z forward
    Pu, Pv = np.gradient(P, axis=1), np.gradient(P, axis=0)
    ncam = np.cross(Pu, Pv)
    ncam /= np.linalg.norm(ncam, axis=2, keepdims=True)
    ncam[ncam[..., 2] > 0] *= -1  # facing the camera
    n = np.dstack([ncam[..., 0], -ncam[..., 1], -ncam[..., 2]])  # to the SPEC frame
    est = integrate_normals(n, intrinsics=K).astype(np.float64)
    scale = np.median(d / est)
    assert np.sqrt(np.mean((scale * est - d) ** 2)) < 0.05  # depth range ~100, central differences


def test_integrate_file_matches_memory_and_writes_metadata(tmp_path):
    from services.exr_tiles import image_info
    from services.imageio import read_map, write_exr, write_mask_png

    _, p, q = _surface(64, 4160, seed=4)  # above 4K: the streamed, tiled path
    n = _normals(p, q).astype(np.float32)
    write_exr(tmp_path / "n.exr", n, kind="normal", pixel_size_um=7.0)
    mask = np.zeros((64, 4160), np.uint8)
    mask[5:60, 100:4000] = 4
    write_mask_png(tmp_path / "m.png", mask)
    out = integrate_file(tmp_path / "n.exr", tmp_path / "d.exr", mask=tmp_path / "m.png", tile=1024)
    info = image_info(out)
    assert info["tiled"] and info["kind"] == "displacement" and info["units"] == "um"
    assert info["pixel_size_um"] == 7.0 and info["channels"] == ("Y",)
    disp = read_map(out, "displacement").pixels
    ref = integrate_normals(n, pixel_size_um=7.0, mask=mask, tile=1024)
    assert np.array_equal(disp, ref)


def test_integrate_cli(tmp_path):
    from services.imageio import read_map, write_exr

    _, p, q = _surface(48, 64)
    write_exr(tmp_path / "n.exr", _normals(p, q).astype(np.float32), kind="normal", pixel_size_um=5.0)
    cmd = [sys.executable, "-m", "microgeo.cli", "integrate", str(tmp_path / "n.exr"), "--out",
           str(tmp_path / "d.exr"), "--quiet"]
    r = subprocess.run(cmd, capture_output=True, text=True, cwd=str(REPO), timeout=120, check=False)
    assert r.returncode == 0, r.stderr
    img = read_map(tmp_path / "d.exr", "displacement")
    assert img.pixel_size_um == 5.0 and img.units == "um" and "sha256=" in img.source
    r = subprocess.run(cmd[:4] + [str(tmp_path / "missing.exr"), "--out", str(tmp_path / "x.exr")],
                       capture_output=True, text=True, cwd=str(REPO), timeout=120, check=False)
    assert r.returncode == 2 and "no such file" in r.stderr and "Traceback" not in r.stderr


def _good():
    _, p, q = _surface(32, 40)
    return _normals(p, q)


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"normals": np.zeros((32, 40))}, "normals must be"),
        ({"normals": np.zeros((32, 40, 4))}, "normals must be"),
        ({"normals": np.zeros((1, 40, 3))}, "at least 2x2"),
        ({"normals": np.array([["a"] * 3] * 4).reshape(2, 2, 3)}, "real float"),
        ({"pixel_size_um": 0.0}, "pixel_size_um"),
        ({"pixel_size_um": float("nan")}, "pixel_size_um"),
        ({"mask": np.ones((31, 40), bool)}, "mask must have shape"),
        ({"mask": np.zeros((32, 40), bool)}, "mask selects no pixel"),
        ({"intrinsics": np.eye(2)}, "intrinsics"),
        ({"intrinsics": np.diag([-1.0, 1.0, 1.0])}, "intrinsics"),
        ({"tile": 8}, "tile"),
    ],
)
def test_integrate_normals_bad_arguments(kwargs, match):
    kw = {"normals": _good(), **kwargs}
    with pytest.raises(ValueError, match=match):
        integrate_normals(kw.pop("normals"), **kw)


def test_integrate_normals_bad_values_name_the_parameter():
    n = _good()
    n[3, 4] = np.nan
    with pytest.raises(ValueError, match="normals: 1 pixels are NaN"):
        integrate_normals(n)
    n = _good()
    n[5, 6, 2] = -0.1
    with pytest.raises(ValueError, match="normals: nz must be > 0"):
        integrate_normals(n)
    n = _good()
    n[5, 6, 2] = -0.1
    mask = np.ones((32, 40), bool)
    mask[5, 6] = False
    assert integrate_normals(n, mask=mask)[5, 6] == 0  # left out by the mask: fine
    with pytest.raises(ValueError, match="q must have the shape"):
        integrate_gradients(np.zeros((8, 8)), np.zeros((8, 9)))
    p = np.zeros((8, 8))
    p[2, 2] = np.inf
    with pytest.raises(ValueError, match="p: 1 values"):
        integrate_gradients(p, np.zeros((8, 8)))
