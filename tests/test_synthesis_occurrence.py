"""The occurrence penalty in the matching energy (issue 14; Kaspar et al. 2015): its
definition, NumPy against OpenCL, and its effect on the band's amplitude."""

from __future__ import annotations

import numpy as np
import pytest

from services import opencl
from services import synthesis as an
from services.skin import generate_skin
from services.synthesis import matching, pyramid

B_PITCH, EX_PITCH = 28.0, 7.0


@pytest.fixture(scope="module")
def data():
    ex = generate_skin((256, 256), region="cheek", pixel_size_um=EX_PITCH, seed=11)
    big = generate_skin((4 * 48 + 16,) * 2, region="cheek", pixel_size_um=EX_PITCH, seed=12)
    b = pyramid.resample(big, src_pitch=EX_PITCH, dst_pitch=B_PITCH, dst_box=(0, 48, 0, 48))
    return ex, b


def test_penalty_is_zero_for_a_uniform_use_and_grows_with_overuse(data):
    ex, _ = data
    pyr = an.prepare_exemplar(ex, EX_PITCH, b_pitch_um=B_PITCH, params=an.SynthesisParams())
    lev = pyr.levels[-1]
    he, we = lev.shape
    r = lev.r
    cnt = np.zeros((he, we), np.float32)
    cnt[r : he - r, r : we - r] = 2.0  # every valid pixel used twice: uniform
    n_out = int(cnt.sum())
    pen = matching.occurrence_penalty(cnt, lev, n_out, 0.5)
    assert pen.dtype == np.float32 and pen.shape == (he, we)
    assert float(pen[he // 2, we // 2]) == pytest.approx(0.0, abs=1e-6)
    cnt[he // 2, we // 2] += 2.0 * lev.n * lev.n  # one window used twice as much
    pen = matching.occurrence_penalty(cnt, lev, n_out, 0.5)
    assert float(pen[he // 2, we // 2]) == pytest.approx(0.5, rel=0.01)
    up = matching.upsample_counts(np.array([[1.0, 2.0]], np.float32), (2, 4))
    assert up.tolist() == [[1, 1, 2, 2], [1, 1, 2, 2]]


def test_penalized_pass_matches_numpy(data):
    if not opencl.available():
        pytest.skip(f"no OpenCL device ({opencl.describe()})")
    from services.synthesis import cl

    ex, b = data
    pyr = an.prepare_exemplar(
        ex, EX_PITCH, b_pitch_um=B_PITCH, params=an.SynthesisParams(occurrence=0.5)
    )
    for level in range(pyr.plan.n_levels):
        f = 2 ** (pyr.plan.n_levels - 1 - level)
        shape = (-(-b.shape[0] * 4 // f), -(-b.shape[1] * 4 // f))
        box = (1, 1 + shape[0], 2, 2 + shape[1])
        tgt = an.target_level(b, B_PITCH, pyr, level, box, gain=pyr.guide_gain(b))
        s0 = an.init_coords(pyr.levels[level], (1, 2), shape, seed=1, level=level)
        cnt = matching.usage_counts(s0, pyr.levels[level].shape)
        cnt[: cnt.shape[0] // 2] *= 3.0  # the top half overused
        pen = matching.occurrence_penalty(cnt, pyr.levels[level], int(cnt.sum()), 0.5)
        ref, dev = matching.NumpySolver(pyr, level, tgt, s0), cl.ClSolver(pyr, level, tgt, s0)
        ref.set_penalty(pen)
        dev.set_penalty(pen)
        for p in range(2):
            ref.run_pass(p)
            dev.run_pass(p)
        agree = np.mean(np.all(ref.coords() == dev.coords(), axis=2))
        assert agree >= 0.995, (level, agree)


def test_occurrence_penalty_moves_matches_off_overused_windows(data):
    ex, b = data
    out = {}
    for w in (0.0, 0.5):
        pyr = an.prepare_exemplar(
            ex,
            EX_PITCH,
            b_pitch_um=B_PITCH,
            params=an.SynthesisParams(occurrence=w, histogram=0.0, seed=1),
        )
        res = an.synthesize(b, B_PITCH, pyr, backend="numpy", match_std=False)
        out[w] = float(res.band.std() / pyr.hp_std)
    # Parallel L2 matching (the histogram term off) keeps 0.802 of the band's amplitude here;
    # with the penalty 0.817 (a small effect: most of the wash-out is not overuse,
    # docs/synthesis.md).
    assert out[0.5] > out[0.0] + 0.01, out
