"""The OpenCL kernels against the NumPy reference, on PoCL (or any device present)."""

from __future__ import annotations

import numpy as np
import pytest

from services import opencl
from services import synthesis as an
from services.skin import generate_skin
from services.synthesis import cl, pyramid

B_PITCH, EX_PITCH = 60.0, 7.0

pytestmark = pytest.mark.opencl


@pytest.fixture(scope="module", autouse=True)
def device():
    if not opencl.available():
        pytest.skip(
            f"no OpenCL device: {opencl.describe()} (install pyopencl[pocl] for the CPU device)"
        )
    return opencl.describe()


@pytest.fixture(scope="module")
def data():
    ex = generate_skin((320, 448), region="nose", pixel_size_um=EX_PITCH, seed=5)
    big = generate_skin((420, 420), region="nose", pixel_size_um=EX_PITCH, seed=6)
    b = pyramid.resample(big, src_pitch=EX_PITCH, dst_pitch=B_PITCH, dst_box=(0, 40, 0, 44))
    return ex, b


_CONFIGS = {
    "pca": {},
    "alpha1": {"alpha": 1.0},
    "no_kcoh": {"k": 0},
    "no_pca": {"pca": False, "window_finest": 7, "levels": 2},
}


@pytest.fixture(scope="module")
def pyramids(data):
    ex, _ = data
    return {
        name: an.prepare_exemplar(ex, EX_PITCH, b_pitch_um=B_PITCH, params=an.SynthesisParams(**kw))
        for name, kw in _CONFIGS.items()
    }


@pytest.mark.parametrize("config", list(_CONFIGS))
def test_correction_pass_matches_numpy_on_every_level(data, pyramids, config):
    _, b = data
    pyr = pyramids[config]
    for level in range(pyr.plan.n_levels):
        f = 2 ** (pyr.plan.n_levels - 1 - level)
        shape = (-(-b.shape[0] * 4 // f), -(-b.shape[1] * 4 // f))
        origin = (3, 5)  # odd origin: colour classes follow global parity
        box = (origin[0], origin[0] + shape[0], origin[1], origin[1] + shape[1])
        tgt = an.target_level(b, B_PITCH, pyr, level, box, gain=pyr.guide_gain(b))
        s0 = an.init_coords(pyr.levels[level], origin, shape, seed=1, level=level)
        ref = an.NumpySolver(pyr, level, tgt, s0)
        dev = cl.ClSolver(pyr, level, tgt, s0)
        for p in range(2):  # pass 0 has the jump-flood ring on the coarsest level
            ref.run_pass(p)
            dev.run_pass(p)
        agree = np.mean(np.all(ref.coords() == dev.coords(), axis=2))
        # Only the order of float additions differs: ties broken otherwise are rare.
        assert agree >= 0.995, (config, level, agree)


@pytest.mark.parametrize("config", ["pca", "no_pca"])
def test_target_gain_matches_numpy_and_keeps_more_amplitude(data, pyramids, config):
    # The variance-matched target (SynthesisParams.target_match): the B' window's features
    # scaled by a factor, the same in the kernel as in NumPy; a factor above 1 asks for
    # windows of more amplitude, so the values the map places keep more of the exemplar's.
    _, b = data
    pyr = pyramids[config]
    level = pyr.plan.n_levels - 1
    shape = (b.shape[0] * 4, b.shape[1] * 4)
    box = (0, shape[0], 0, shape[1])
    tgt = an.target_level(b, B_PITCH, pyr, level, box, gain=pyr.guide_gain(b))
    s0 = an.init_coords(pyr.levels[level], (0, 0), shape, seed=3, level=level)
    lev = pyr.levels[level]
    placed = {}
    for g in (1.0, 1.6):
        ref = an.NumpySolver(pyr, level, tgt, s0)
        dev = cl.ClSolver(pyr, level, tgt, s0)
        for solver in (ref, dev):
            solver.set_target_gain(g)
            for p in range(2):
                solver.run_pass(p)
        assert np.mean(np.all(ref.coords() == dev.coords(), axis=2)) >= 0.995, (config, g)
        c = dev.coords()
        placed[g] = float(lev.ex[c[..., 0], c[..., 1]].std())
    assert placed[1.6] > 1.03 * placed[1.0], placed


def test_target_gain_is_the_exemplars_std_over_the_placed_values():
    from services.synthesis.analogies import target_gain

    class Lev:
        r = 1
        ex = np.zeros((10, 10), np.float32)

    rng = np.random.default_rng(0)
    Lev.ex[1:9, 1:9] = rng.standard_normal((8, 8))
    ref = float(Lev.ex[1:9, 1:9].std())
    # A map placing only the valid area's first row: its values' std against the whole one.
    c = np.stack(np.meshgrid([1], np.arange(1, 9), indexing="ij"), axis=-1)
    got = float(Lev.ex[1, 1:9].std())
    assert target_gain(Lev, c, 1.0) == pytest.approx(np.clip(ref / got, 0.5, 2.0), rel=1e-6)
    assert target_gain(Lev, c, 2.0) == pytest.approx(np.clip((ref / got) ** 2, 0.5, 2.0), rel=1e-6)
    flat = np.full((3, 3, 2), 4, np.int32)  # one pixel everywhere: no spread, no factor
    assert target_gain(Lev, flat, 2.0) == 1.0


def test_whole_synthesis_matches_numpy(data, pyramids):
    _, b = data
    pyr = pyramids["pca"]
    a = an.synthesize(b, B_PITCH, pyr, backend="numpy")
    c = an.synthesize(b, B_PITCH, pyr, backend="opencl")
    assert np.mean(np.all(a.coords == c.coords, axis=2)) >= 0.98
    assert abs(a.band.std() - c.band.std()) < 0.02 * a.band.std()


@pytest.mark.parametrize("exponent", [0.5, 0.6, 1.0])
def test_seam_vote_matches_numpy_at_every_exponent(exponent):
    # The kernel takes the blend's denominator to the power by sqrt at 0.5 and by exp2/log2
    # elsewhere (the default 0.6); both give NumPy's float64 vote to float32 rounding, on a
    # patchwork of 8-pixel blocks (every pixel near a seam of independent patches) with a
    # band mean away from 0 and a three-channel map.
    rng = np.random.default_rng(3)
    vals = rng.standard_normal((96, 96, 3)).astype(np.float32)
    yy, xx = np.mgrid[0:130, 0:130]
    oy, ox = rng.integers(0, 80, (17, 17)), rng.integers(0, 80, (17, 17))
    s = np.stack([oy[yy // 8, xx // 8] + yy % 8, ox[yy // 8, xx // 8] + xx % 8], -1)
    s = s.astype(np.int32)
    kw = {"sigma": 1.0, "preserve_variance": True, "mean": 0.3, "exponent": exponent}
    ref = an.render_band(s, (0, 0), (1, 129, 1, 129), vals, **kw)
    got = cl.render_band(s, (0, 0), (1, 129, 1, 129), vals, **kw)
    np.testing.assert_allclose(got, ref, rtol=0, atol=2e-6 * float(np.abs(ref).max()))
    # and the blend is not the mean there
    mean = an.render_band(s, (0, 0), (1, 129, 1, 129), vals, sigma=1.0)
    assert float(np.abs(got - mean).max()) > 0.05


@pytest.mark.parametrize("local_size", [None, (8, 8), (16, 4), (1, 1)])
def test_kernel_result_does_not_depend_on_work_group_shape(data, pyramids, local_size, monkeypatch):
    _, b = data
    pyr = pyramids["pca"]
    level = pyr.plan.n_levels - 1
    shape = (b.shape[0] * 4, b.shape[1] * 4)
    tgt = an.target_level(b, B_PITCH, pyr, level, (0, shape[0], 0, shape[1]))
    s0 = an.init_coords(pyr.levels[level], (0, 0), shape, seed=2, level=level)
    base = cl.ClSolver(pyr, level, tgt, s0)
    base.run_pass(0)
    monkeypatch.setattr(cl.ClSolver, "local_size", local_size)
    other = cl.ClSolver(pyr, level, tgt, s0)
    other.run_pass(0)
    np.testing.assert_array_equal(base.coords(), other.coords())


def test_device_spec_from_settings(monkeypatch):
    """The environment reaches the device choice through the settings and the entry point's
    ``configure``; the science reads no environment."""
    from services.settings import Settings

    monkeypatch.setenv("MICROGEO_OPENCL_DEVICE", "pocl:0")
    before = opencl.device_spec()
    try:
        opencl.configure(Settings().opencl_device)
        assert opencl.device_spec() == "pocl:0"
    finally:
        opencl.configure(before)
    with pytest.raises(RuntimeError, match="not found"):
        opencl._pick("no-such-platform:3")
    platform, device = opencl._pick("")  # the default: first GPU, else the first device
    assert device is not None and platform is not None


def test_a_build_is_quiet_when_it_succeeds_and_names_the_error_when_it_fails(device):
    """``opencl.build_program``: no CompilerWarning for a kernel the compiler warns about (a
    float16 helper: PoCL's vector-ABI note, as the synthesis kernels get; an implicit pointer
    conversion), and a kernel that does not compile raises with the compiler's log."""
    import warnings

    import pyopencl as cl

    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        prg = opencl.build_program(
            "float16 twice(float16 a) { return a + a; }\n"
            "kernel void k(global float *x) { global int *p = x; float16 v = twice((float16)(0.5f));"
            " x[0] = v.s3; (void)p; }", [])
    assert not [w for w in caught if issubclass(w.category, cl.CompilerWarning)]
    ctx, queue, _ = opencl.get_context()
    buf = cl.Buffer(ctx, cl.mem_flags.READ_WRITE, 4)
    prg.k(queue, (1,), None, buf)
    out = np.zeros(1, np.float32)
    cl.enqueue_copy(queue, out, buf)
    assert out[0] == 1.0
    with pytest.raises(cl.RuntimeError, match="no_such_name"):
        opencl.build_program("kernel void k(global float *x) { x[0] = no_such_name; }", [])
