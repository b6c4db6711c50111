"""The matching energy's histogram term and the variance-preserving seam vote (issue 14):
their definitions, NumPy against OpenCL, tiles, and their effect on the band's amplitude."""

from __future__ import annotations

import numpy as np
import pytest

from services import exr_tiles, opencl
from services import synthesis as an
from services.skin import generate_skin
from services.synthesis import matching, pyramid, tiles

B_PITCH, EX_PITCH = 28.0, 7.0


@pytest.fixture(scope="module")
def data():
    ex = generate_skin((256, 256), region="cheek", pixel_size_um=EX_PITCH, seed=11)
    big = generate_skin((4 * 48 + 16,) * 2, region="cheek", pixel_size_um=EX_PITCH, seed=12)
    b = pyramid.resample(big, src_pitch=EX_PITCH, dst_pitch=B_PITCH, dst_box=(0, 48, 0, 48))
    return ex, b


@pytest.fixture(scope="module")
def pyr(data):
    ex, _ = data
    return an.prepare_exemplar(ex, EX_PITCH, b_pitch_um=B_PITCH, params=an.SynthesisParams())


def test_bins_are_equal_count_and_rank_the_local_detail(pyr):
    lev = pyr.levels[-1]
    r = lev.r
    b = matching.histogram_bins(lev)
    assert b.shape == lev.shape and b.dtype == np.int32
    valid = b[r:-r, r:-r]
    share = np.bincount(valid.ravel(), minlength=matching.HIST_BINS) / valid.size
    np.testing.assert_allclose(share, 1.0 / matching.HIST_BINS, atol=2e-3)
    # The top bin holds the most textured pixels: its local detail (|A' - G A'|) is larger.
    x = lev.ex.astype(np.float64)
    import cv2

    d = np.abs(x - cv2.GaussianBlur(x, (0, 0), matching.HIST_SIGMA_PX))[r:-r, r:-r]
    top = valid == matching.HIST_BINS - 1
    assert d[top].mean() > 4 * d[valid == 0].mean()
    assert matching.histogram_bins(lev) is b  # cached per level


def test_histogram_penalty_is_zero_at_the_exemplars_histogram_and_charges_overuse(pyr):
    lev = pyr.levels[-1]
    he, we = lev.shape
    r = lev.r
    cnt = np.zeros((he, we), np.float32)
    cnt[r : he - r, r : we - r] = 3.0  # every valid pixel used alike: the exemplar's histogram
    pen = matching.histogram_penalty(cnt, lev, 0.5)
    assert pen.dtype == np.float32 and pen.shape == (he, we)
    assert float(np.abs(pen).max()) < 1e-6
    b = matching.histogram_bins(lev)
    cnt[(b == 0) & (cnt > 0)] *= 3.0  # the flattest bin used three times as often
    pen = matching.histogram_penalty(cnt, lev, 0.5)
    nb = matching.HIST_BINS
    # h_out(0) / h_ex(0) = 3 nb / (nb + 2): that bin pays 0.5 (ratio - 1), the others nothing.
    want = 0.5 * (3.0 * nb / (nb + 2) - 1.0)
    assert float(pen[b == 0].max()) == pytest.approx(want, rel=1e-4)
    assert float(pen[b == 0].min()) == pytest.approx(want, rel=1e-4)
    assert float(np.abs(pen[b != 0]).max()) < 1e-6
    none = matching.level_penalty(cnt, lev, int(cnt.sum()), occurrence=0.0, histogram=0.0)
    assert none is None


def test_params_check_the_new_terms():
    with pytest.raises(ValueError, match="histogram"):
        an.SynthesisParams(histogram=-0.1)
    with pytest.raises(ValueError, match="vote"):
        an.SynthesisParams(vote="median")


def test_variance_preserving_vote_copies_patches_and_keeps_a_seams_variance(pyr):
    lev = pyr.levels[-1]
    s = np.zeros((6, 8, 2), np.int32)
    s[..., 0] = 20 + np.arange(6)[:, None]
    s[..., 1] = 30 + np.arange(8)[None, :]
    s[:, 4:, 1] += 50  # a seam between columns 3 and 4
    box = (0, 6, 0, 8)
    plain = an.render_band(s, (0, 0), box, lev.ex, sigma=0)
    mean = an.render_band(s, (0, 0), box, lev.ex, sigma=1.0)
    vp = an.render_band(s, (0, 0), box, lev.ex, sigma=1.0, preserve_variance=True, mean=0.0)
    np.testing.assert_allclose(vp[1:-1, 1:2], plain[1:-1, 1:2], rtol=1e-5, atol=1e-5)
    # Column 3: three votes (weights 1, w1, w2 ... of the column to its right) from the other
    # patch. The blend is the mean vote scaled by 1 / sqrt(W_a^2 + W_b^2).
    w1, w2 = np.exp(-0.5), np.exp(-1.0)
    tot = 1 + 4 * w1 + 4 * w2
    wb = (w1 + 2 * w2) / tot
    np.testing.assert_allclose(vp[2:4, 3], mean[2:4, 3] / np.sqrt(wb**2 + (1 - wb) ** 2), rtol=1e-5)
    # On a patchwork of independent patches the blend keeps the copies' variance; the mean
    # vote loses a third of it.
    rng = np.random.default_rng(3)
    he, we = lev.shape
    s = np.stack(
        [rng.integers(8, he - 8, (64, 64)), rng.integers(8, we - 8, (64, 64))], axis=-1
    ).astype(np.int32)
    box = (1, 63, 1, 63)
    v0 = an.render_band(s, (0, 0), box, lev.ex, sigma=0).std()
    v_mean = an.render_band(s, (0, 0), box, lev.ex, sigma=1.0).std()
    v_vp = an.render_band(s, (0, 0), box, lev.ex, sigma=1.0, preserve_variance=True).std()
    v_half = an.render_band(
        s, (0, 0), box, lev.ex, sigma=1.0, preserve_variance=True, exponent=0.5
    ).std()
    assert v_mean < 0.7 * v0
    assert abs(v_vp / v0 - 1.0) < 0.1
    # Exponent 0.5: the geometric mean of the two (all votes independent here: 0.35 / 0.60 / 1.00).
    assert abs(v_half / v0 - (v_mean / v0) ** 0.5) < 0.03


def test_vote_kernel_matches_numpy(pyr):
    if not opencl.available():
        pytest.skip(f"no OpenCL device ({opencl.describe()})")
    from services.synthesis import cl

    lev = pyr.levels[-1]
    rng = np.random.default_rng(4)
    he, we = lev.shape
    s = np.stack(
        [rng.integers(8, he - 8, (40, 50)), rng.integers(8, we - 8, (40, 50))], axis=-1
    ).astype(np.int32)
    s[10:30, 10:40] = np.stack(  # a coherent patch among the random ones
        np.meshgrid(60 + np.arange(20), 70 + np.arange(30), indexing="ij"), axis=-1
    )
    box = (3, 37, 2, 48)
    for kw in (
        {},
        {"preserve_variance": True, "mean": 0.01},
        {"preserve_variance": True, "mean": 0.01, "exponent": 0.5},
    ):
        ref = an.render_band(s, (1, 0), box, lev.ex, **kw)
        dev = cl.render_band(s, (1, 0), box, lev.ex, **kw)
        np.testing.assert_allclose(dev, ref, rtol=1e-5, atol=1e-5)


def test_histogram_term_and_blend_keep_the_bands_amplitude_in_the_matching(data):
    # Before any gain: parallel L2 matching keeps 0.80 of the band's amplitude here (0.75 to
    # 0.87 octave by octave, finest first 0.77 / 0.75 / 0.75 / 0.87); with the histogram term
    # 0.86 (1.01 / 0.85 / 0.83 / 0.90); with the variance-preserving blend besides it 1.06
    # (1.32 / 1.06 / 0.99 / 1.13: the finest octave keeps the seams' power). docs/synthesis.md,
    # "The matching energy". These steps are taken on the former matching settings (kappa 1,
    # 13 x 13 finest windows, the blend at exponent 0.5), where they were measured.
    ex, b = data
    former = {
        "kappa": 1.0,
        "window_finest": 13,
        "vote_exponent": 0.5,
        "target_match": 2.0,
        "histogram": 1.0,
    }
    got = {}
    for name, kw in (
        ("l2", {**former, "histogram": 0.0, "vote": "mean", "target_match": 0.0}),
        ("histogram", {**former, "histogram": 1.0, "vote": "mean", "target_match": 0.0}),
        ("both", {**former, "histogram": 0.5, "vote": "variance", "vote_exponent": 1.0,
                  "target_match": 0.0}),
        ("blend", {**former, "target_match": 0.0}),
        ("target", former),
        ("session15", {"histogram": 1.0, "target_match": 3.5, "vote_exponent": 0.6}),
        ("default", {}),
    ):
        pyr = an.prepare_exemplar(
            ex, EX_PITCH, b_pitch_um=B_PITCH, params=an.SynthesisParams(seed=1, **kw)
        )
        res = an.synthesize(b, B_PITCH, pyr, match_std=False)
        ratio = an.subband_std_of(an.subband_stats(res.band)) / an.exemplar_subband_std(pyr)
        got[name] = (float(res.band.std() / pyr.hp_std), ratio)
    assert got["l2"][0] < 0.85
    assert got["histogram"][0] > got["l2"][0] + 0.04
    assert np.all(got["histogram"][1] > got["l2"][1] + 0.02)
    assert 0.95 <= got["both"][0] <= 1.1
    assert np.all(got["both"][1][1:] > 0.95)
    # The histogram term with the blend at exponent 0.5: 0.95 (1.15 / 0.94 / 0.90 / 1.00).
    assert got["histogram"][0] + 0.05 < got["blend"][0] < got["both"][0] - 0.05
    assert np.all((got["blend"][1] > 0.85) & (got["blend"][1] < 1.2))
    # The variance-matched target (session 11): more of every octave's amplitude kept, 1.01
    # (1.17 / 0.98 / 0.95 / 1.07).
    assert got["target"][0] > got["blend"][0] + 0.02
    assert np.all(got["target"][1] > got["blend"][1])
    # Session 15's matching (kappa 2, 9 x 9 finest windows, the target at 3.5, the blend at
    # 0.6, the histogram term): the middle octaves nearer the exemplar's (1.00 / 0.98 against
    # 0.98 / 0.95).
    mid, mid_before = got["session15"][1][1:3], got["target"][1][1:3]
    assert np.all(np.abs(mid - 1.0) < np.abs(mid_before - 1.0)), (mid, mid_before)
    # Session 18's defaults (no histogram term, the target at 5, the blend at 0.7): the finest
    # octave nearer the exemplar's (1.06 / 0.97 / 0.96 / 1.14 against 1.16 / 1.00 / 0.98 /
    # 1.16), the whole band too (1.04 against 1.07).
    fin, fin15 = got["default"][1][0], got["session15"][1][0]
    assert abs(fin - 1.0) < abs(fin15 - 1.0) - 0.05, (fin, fin15)
    assert abs(got["default"][0] - 1.0) < abs(got["session15"][0] - 1.0), got
    assert np.all(np.abs(mid - 1.0) < 0.03), mid


def test_tiles_reproduce_one_solve_with_the_usage_terms_the_target_gain_and_the_blend(tmp_path):
    ex = generate_skin((320, 448), region="forehead", pixel_size_um=EX_PITCH, seed=11)
    big = generate_skin((4 * 40 + 16,) * 2, region="forehead", pixel_size_um=EX_PITCH, seed=12)
    b = pyramid.resample(big, src_pitch=EX_PITCH, dst_pitch=B_PITCH, dst_box=(0, 40, 0, 40))
    prm = an.SynthesisParams(histogram=1.0, occurrence=0.2, vote="variance", target_match=2.0)
    pyr = an.prepare_exemplar(ex, EX_PITCH, b_pitch_um=B_PITCH, params=prm)
    out_shape = (b.shape[0] * 4, b.shape[1] * 4)
    box = (0, out_shape[0], 0, out_shape[1])
    gain = pyr.guide_gain(b)
    coarse = tiles.solve_coarse(b, b.shape, pyr, box, out_shape, overlap=8, gain=gain)
    whole, origin = an.solve_levels(
        b,
        pyr,
        box,
        out_shape,
        first=pyr.plan.n_levels - 1,
        coarse=(coarse.coords, coarse.origin),
        gain=gain,
    )
    ref = an.output_band(whole, origin, box, pyr, out_shape)
    inp = tiles.TileInputs(b, b.shape, pyr, coarse, out_shape)
    files = [
        tiles.save_tile(tmp_path / f"t{t.index}.npz", tiles.synthesize_tile(inp, t))
        for t in tiles.plan_tiles(out_shape, 80, 8)
    ]
    paths = tiles.stitch_tiles(
        files, tmp_path / "out", out_shape=out_shape, pixel_size_um=B_PITCH / 4, tile=64
    )
    got = exr_tiles.read_region(paths["displacement"], 0, out_shape[0], 0, out_shape[1])
    np.testing.assert_allclose(got, ref, atol=1e-4)
