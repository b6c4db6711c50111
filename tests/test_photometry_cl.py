"""The layered Newton solve's OpenCL kernel (services/photometry/cl.py) against NumPy
(layers._layered_newton_block), on PoCL (or any device present), on a simulated session's
gradients and on edge cases."""

from __future__ import annotations

import json
import math
from types import SimpleNamespace

import numpy as np
import pytest

from services import opencl, simulate, skin
from services import photometry as P
from services.photometry import layers

pytestmark = pytest.mark.opencl


@pytest.fixture(scope="module", autouse=True)
def device():
    if not opencl.available():
        pytest.skip(f"no OpenCL device: {opencl.describe()} (install pyopencl[pocl] for the CPU device)")
    if opencl.resolve_backend("auto", fp64=True) != "opencl":
        pytest.skip(f"OpenCL device without double precision: {opencl.describe()}")
    return opencl.describe()


@pytest.fixture(scope="module")
def cal():
    from services.rigs import load_rig

    return P.calibrate_rig(load_rig("dome12").lights)


@pytest.fixture(scope="module")
def session(tmp_path_factory):
    """Polarization-difference images (float64) of a 64^2 dome12 nose session at realistic noise."""
    from services.imageio import read_image

    out = tmp_path_factory.mktemp("cl")
    h = skin.generate_skin(64, region="nose", seed=2)
    s = simulate.simulate_session(h, rig="dome12", out_dir=out / "s", noise="realistic", seed=2).parent
    frames = json.loads((s / "session.json").read_text())["frames"]

    def diff(cond):
        img = {f["polarization"]: read_image(s / f["file"]).pixels for f in frames if f["condition"] == cond}
        return (img["parallel"] - img["cross"]).mean(axis=-1).astype(np.float64)

    return SimpleNamespace(full=diff("full_on"), grads=[diff(f"gradient_{k}") for k in "xyz"],
                           comps=[diff(f"gradient_{k}_inv") for k in "xyz"])


@pytest.fixture(scope="module")
def problem(session, cal):
    """(g, n0, b): the session's 4096 gradient vectors, the corrected Ma start, and a
    single-scattering albedo of 0.3 of the median full-on value."""
    gv = P.gradient_vectors(session.full, session.grads, complements=session.comps)
    gv = gv.astype(np.float64).reshape(-1, 3)
    n0 = cal.correct(P.normalize(P.normalize(gv) + cal.view), "specular").reshape(-1, 3)
    return gv, n0, np.full(len(gv), 0.3 * float(np.median(session.full)))


def _agree(cl_out, np_out):
    (n_c, a_c), (n_n, a_n) = cl_out, np_out
    np.testing.assert_allclose(n_c, n_n, rtol=0, atol=1e-9)
    np.testing.assert_allclose(a_c, a_n, rtol=1e-9, atol=1e-9)


@pytest.mark.parametrize("scatter", [0.0, 1.0])
def test_kernel_agrees_with_numpy_on_a_session(cal, problem, scatter):
    g, n0, b = problem
    b = b * scatter
    ref = layers._layered_newton(cal, g, b, n0, backend="numpy")
    out = layers._layered_newton(cal, g, b, n0, backend="opencl")
    _agree(out, ref)
    assert np.mean(np.abs(ref[0] - n0).max(1) > 1e-6) > 0.5  # the solve moves the normals
    tilt = np.degrees(np.arcsin(np.hypot(ref[0][:, 0], ref[0][:, 1])))
    assert np.any(tilt > cal.max_tilt_deg - 0.1)  # some pixels end at the tilt limit


def test_kernel_is_per_pixel(cal, problem):
    """Any block size and any subset give each pixel the same bits."""
    from dataclasses import replace

    g, n0, b = problem
    whole = layers._layered_newton(cal, g, b, n0, backend="opencl")
    small = replace(cal, block_pixels=333, _cache={})
    blocked = layers._layered_newton(small, g, b, n0, backend="opencl")
    np.testing.assert_array_equal(blocked[0], whole[0])
    np.testing.assert_array_equal(blocked[1], whole[1])
    idx = np.arange(7, len(g), 97)
    part = layers._layered_newton(cal, g[idx], b[idx], n0[idx], backend="opencl")
    np.testing.assert_array_equal(part[0], whole[0][idx])
    np.testing.assert_array_equal(part[1], whole[1][idx])


def test_kernel_edge_cases_agree_with_numpy(cal, problem):
    """Tilt limit, singular Jacobians, NaN and inf in g and b: the same values (or NaN) as
    NumPy; a non-finite start normal (NumPy's cell index fails on it) gives NaN."""
    g, n0, b = problem
    lim = math.sin(math.radians(cal.max_tilt_deg)) * 0.999
    far = np.array([[0.9, 0.3, 0.2], [-0.99, 0.0, 0.1], [0.0, -1.5, 0.0]])  # beyond the limit
    gs = np.vstack([g[:3] * 5.0, np.zeros((2, 3)), g[3:8]])
    ns = np.vstack([far, n0[3:5], n0[3:8]])
    bs = np.concatenate([b[:3], [0.0, 0.0], b[3:8]])
    gs[5, 0], bs[6], gs[7, 1], gs[8, 2], bs[9] = np.nan, np.nan, np.nan, np.inf, -np.inf
    with np.errstate(invalid="ignore"):  # NumPy's inf - inf
        ref = layers._layered_newton(cal, gs, bs, ns, backend="numpy")
    out = layers._layered_newton(cal, gs, bs, ns, backend="opencl")
    np.testing.assert_array_equal(np.isnan(out[0]), np.isnan(ref[0]))
    np.testing.assert_array_equal(np.isnan(out[1]), np.isnan(ref[1]))
    np.testing.assert_allclose(out[0], ref[0], rtol=0, atol=1e-9, equal_nan=True)
    np.testing.assert_allclose(out[1], ref[1], rtol=1e-9, atol=1e-9, equal_nan=True)
    assert np.hypot(ref[0][:3, 0], ref[0][:3, 1]).max() <= lim + 1e-12  # held at the limit
    np.testing.assert_array_equal(out[0][3:5, :2], ns[3:5, :2])  # g = 0, b = 0: singular, no step
    np.testing.assert_array_equal(out[1][3:5], 0.0)
    assert not np.isfinite(out[1][5:10]).any() and np.isfinite(out[0][5:10]).all()
    bad = n0[:3].copy()
    bad[0, 0], bad[1, 1], bad[2, 0] = np.nan, np.nan, np.inf
    nan = layers._layered_newton(cal, g[:3], b[:3], bad, backend="opencl")
    assert np.isnan(nan[0][:, [0, 2]]).all() and np.isnan(nan[1]).all()
    empty = layers._layered_newton(cal, g[:0], b[:0], n0[:0], backend="opencl")
    assert empty[0].shape == (0, 3) and empty[1].shape == (0,)


def test_separate_specular_backends_agree(session, cal):
    kw = {"complements": session.comps, "calibration": cal, "max_samples": 1000}
    ref = P.separate_specular(session.full, session.grads, backend="numpy", **kw)
    out = P.separate_specular(session.full, session.grads, backend="opencl", **kw)
    np.testing.assert_allclose(out.normals, ref.normals, rtol=0, atol=1e-9)
    np.testing.assert_allclose(out.specular_albedo, ref.specular_albedo, rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose(out.single_scatter_albedo, ref.single_scatter_albedo, rtol=1e-9, atol=1e-12)
    assert float(ref.single_scatter_albedo.mean()) > 0


def test_backend_choice(monkeypatch):
    with pytest.raises(ValueError, match="backend must be auto, numpy or opencl"):
        opencl.resolve_backend("cuda", fp64=True)
    assert opencl.resolve_backend("numpy", fp64=True) == "numpy"
    assert opencl.resolve_backend("auto", fp64=True) == "opencl"
    # a device without cl_khr_fp64: auto falls back to NumPy, a forced opencl says why
    ctx, queue, dev = opencl.get_context()
    single = SimpleNamespace(extensions=dev.extensions.replace("cl_khr_fp64", ""))
    monkeypatch.setattr(opencl, "get_context", lambda spec=None: (ctx, queue, single))
    assert opencl.resolve_backend("auto", fp64=True) == "numpy"
    assert opencl.resolve_backend("auto") == "opencl"
    with pytest.raises(RuntimeError, match="no double precision"):
        opencl.resolve_backend("opencl", fp64=True)
