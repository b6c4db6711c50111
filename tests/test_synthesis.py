"""Constrained Image Analogies, NumPy reference: formulation, determinism, SPEC section 8 goals
on small cases (services.synthesis.analogies, pyramid, pca)."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from services import metrics
from services import synthesis as an
from services.skin import generate_skin
from services.synthesis import pca, pyramid

B_PITCH, EX_PITCH = 60.0, 7.0


def _scan(n=48, seed=4):
    big = generate_skin(
        (int(n * B_PITCH / EX_PITCH) + 8,) * 2, region="cheek", pixel_size_um=EX_PITCH, seed=seed
    )
    return pyramid.resample(big, src_pitch=EX_PITCH, dst_pitch=B_PITCH, dst_box=(0, n, 0, n))


def _with_params(pyr, **changes):
    """The prepared exemplar ``pyr`` with some of its parameters changed."""
    return dataclasses.replace(pyr, params=dataclasses.replace(pyr.params, **changes))


@pytest.fixture(scope="module")
def exemplar():
    return generate_skin((320, 448), region="cheek", pixel_size_um=EX_PITCH, seed=3)


@pytest.fixture(scope="module")
def scan():
    return _scan()


@pytest.fixture(scope="module")
def pyr(exemplar):
    return an.prepare_exemplar(exemplar, EX_PITCH, b_pitch_um=B_PITCH, params=an.SynthesisParams())


@pytest.fixture(scope="module")
def result(scan, pyr):
    return an.synthesize(scan, B_PITCH, pyr, backend="numpy")


def test_plan_levels_windows_grow_from_5_to_13_with_n_dims():
    plan = pyramid.plan_levels(15.0, cutoff_um=480.0)
    assert plan.windows[0] == 5 and plan.windows[-1] == 13
    assert list(plan.windows) == sorted(plan.windows)
    assert plan.dims == plan.windows  # n dims for an n x n window
    assert plan.pitches_um[-1] == 15.0 and plan.pitches_um[0] == 15.0 * 2 ** (plan.n_levels - 1)


@pytest.mark.parametrize("dst", [15.0, 30.0, 120.0])
def test_resample_of_a_crop_equals_the_whole(dst):
    rng = np.random.default_rng(0)
    b = rng.standard_normal((80, 90)).astype(np.float32)
    whole = pyramid.resample(b, src_pitch=60.0, dst_pitch=dst)
    box = (
        whole.shape[0] // 3,
        whole.shape[0] // 3 + 7,
        whole.shape[1] // 4,
        whole.shape[1] // 4 + 9,
    )
    sy = pyramid.source_span(box[0], box[1] - box[0], dst, 60.0, 80)
    sx = pyramid.source_span(box[2], box[3] - box[2], dst, 60.0, 90)
    crop = b[sy[0] : sy[1], sx[0] : sx[1]]
    part = pyramid.resample(
        crop,
        src_pitch=60.0,
        dst_pitch=dst,
        dst_box=box,
        src_origin=(sy[0], sx[0]),
        src_shape=b.shape,
    )
    np.testing.assert_allclose(part, whole[box[0] : box[1], box[2] : box[3]], rtol=1e-5, atol=1e-5)


def test_highpass_cutoff_transmits_half():
    x = np.arange(2000) * 10.0
    h = np.tile(np.sin(2 * np.pi * x / 1000.0), (8, 1)).astype(np.float64)
    low = pyramid.gaussian_lowpass(h, pyramid.sigma_for_cutoff(1000.0, 10.0))
    assert abs(low[4, 500:1500].std() / h[4, 500:1500].std() - 0.5) < 0.01


@pytest.mark.parametrize(
    "k, expected", [(1.0, 0.5), (1.5, (1 - 0.5**1.5) ** (1 / 1.5)), (2.0, 0.75**0.5)]
)
def test_complement_highpass_at_the_cutoff(k, expected):
    # H = (1 - G^k)^(1/k) with G = 1/2 at the cut-off; k = 2: G^2 + H^2 = 1.
    from services.bands import complement_highpass

    x = np.arange(256) * 10.0
    h = np.tile(np.sin(2 * np.pi * x / 160.0), (64, 1)).astype(np.float32)  # periodic
    hp = complement_highpass(h, pyramid.sigma_for_cutoff(160.0, 10.0), k)
    assert hp.dtype == np.float32
    assert hp[32, 64:192].std() / h[32, 64:192].std() == pytest.approx(expected, abs=0.01)
    if k == 1.0:
        ref = h - pyramid.gaussian_lowpass(h, pyramid.sigma_for_cutoff(160.0, 10.0))
        assert np.array_equal(hp, ref)


@pytest.mark.parametrize("lam, kept", [(160.0, "split"), (64.0, "power")])
def test_restored_split_keeps_the_split_below_and_the_power_above_the_cutoff(lam, kept):
    # band_split="restore": at the cut-off (G = 1/2 > 0.4) the ISO high-pass's 1/2; at 0.4 of
    # it (G = 0.013 < 0.05) the power B's recording lacks, sqrt(1 - G^2 T^2) (T its Gaussian
    # of sigma half a scan pixel), so an independent band and G B add up to the full power.
    import math

    from services.bands import complement_highpass, split_transfer

    pitch, cut, b_pitch = 10.0, 160.0, 40.0
    x = np.arange(320) * pitch
    h = np.tile(np.sin(2 * np.pi * x / lam), (64, 1)).astype(np.float32)  # periodic
    sigma, rec = pyramid.sigma_for_cutoff(cut, pitch), 0.5 * b_pitch / pitch
    hp = complement_highpass(h, sigma, 1.0, rec)
    f2 = (pitch / lam) ** 2
    g = math.exp(-2 * math.pi**2 * sigma**2 * f2)
    t2 = math.exp(-4 * math.pi**2 * rec**2 * f2)
    want = 1 - g if kept == "split" else math.sqrt(1 - g * g * t2)
    assert float(split_transfer(np.array(g), np.array(f2), 1.0, rec)) == pytest.approx(want)
    got = hp[32, 64:256].std() / h[32, 64:256].std()
    assert got == pytest.approx(want, abs=0.01)
    if kept == "power":
        assert got > (1 - g) + 0.005  # more than the ISO band
    with pytest.raises(ValueError, match="recording_sigma"):
        complement_highpass(h, sigma, 1.0, 0.0)


def test_restored_split_is_the_measures_band():
    # The synthesis' band (services.bands) and the measure's own (services.metrics) agree.
    from scipy import ndimage as ndi

    from services.bands import complement_highpass

    rng = np.random.default_rng(3)
    a = ndi.gaussian_filter(rng.standard_normal((96, 128)), 1.5).astype(np.float32)
    ours = complement_highpass(a, pyramid.sigma_for_cutoff(100.0, 7.0), 1.0, 0.5 * 28.0 / 7.0)
    theirs = metrics.split_highpass(a, pixel_size_um=7.0, cutoff_um=100.0, recording_pitch_um=28.0)
    iso = metrics.split_highpass(a, pixel_size_um=7.0, cutoff_um=100.0)
    np.testing.assert_allclose(ours, theirs, atol=2e-5 * float(np.abs(a).max()))
    assert np.std(theirs) > np.std(iso) * 1.005
    with pytest.raises(ValueError, match="band_split"):
        an.SynthesisParams(band_split="power")


def test_pca_distance_is_the_windows_distance_projected(exemplar):
    band = pyramid.highpass(exemplar, cutoff_um=480.0, pixel_size_um=EX_PITCH).astype(np.float32)
    b = pca.pca_basis(band, 7, 7)
    assert b.filters.shape == (7, 7, 7) and b.filters.dtype == np.float32
    assert 0.5 < b.explained <= 1.0
    full = pca.identity_basis(band, 7)
    f_pca, f_full = pca.project(band, b), pca.project(band, full)
    rng = np.random.default_rng(0)
    ys, xs = (
        rng.integers(8, band.shape[0] - 8, (2, 400)),
        rng.integers(8, band.shape[1] - 8, (2, 400)),
    )
    d_pca = np.sum((f_pca[ys[0], xs[0]] - f_pca[ys[1], xs[1]]) ** 2, axis=1)
    d_full = np.sum((f_full[ys[0], xs[0]] - f_full[ys[1], xs[1]]) ** 2, axis=1)
    # Projection on an orthonormal basis never lengthens a difference; on average it keeps the
    # explained fraction of it.
    assert np.all(d_pca <= d_full * 1.01 + 1e-6)
    assert abs(d_pca.mean() / d_full.mean() - b.explained) < 0.1


def test_hash_is_counter_based():
    k = an.pass_key(7, 2, 1, 3)
    a = an.hash_u32(k, np.array([5, 5, 6]), np.array([9, 9, 9]))
    assert a.dtype == np.uint32 and a[0] == a[1] and a[0] != a[2]
    assert an.pass_key(7, 2, 1, 3) != an.pass_key(8, 2, 1, 3)


def test_synthesize_shapes_dtypes_and_source_map(result, scan, pyr):
    h, w = scan.shape[0] * 4, scan.shape[1] * 4
    assert result.displacement.shape == (h, w) and result.displacement.dtype == np.float32
    assert result.band.dtype == np.float32 and result.coords.dtype == np.int32
    assert result.coords.shape == (h, w, 2)
    he, we = pyr.levels[-1].shape
    r = pyr.levels[-1].r
    assert result.coords[..., 0].min() >= r and result.coords[..., 0].max() < he - r
    assert result.coords[..., 1].min() >= r and result.coords[..., 1].max() < we - r
    assert result.pitch_um == B_PITCH / 4


def test_synthesize_is_deterministic_for_a_seed(scan, pyr, result):
    again = an.synthesize(scan, B_PITCH, pyr, backend="numpy")
    np.testing.assert_array_equal(again.coords, result.coords)
    # The seed only drives the solve, so the prepared exemplar can be shared.
    other = _with_params(pyr, seed=1)
    diff = an.synthesize(scan, B_PITCH, other, backend="numpy")
    assert np.mean(np.all(diff.coords == result.coords, axis=2)) < 0.5


def test_lowpass_of_the_scan_is_kept(result, scan, pyr):
    m = metrics.mesostructure_preservation(
        result.displacement,
        scan,
        out_pixel_size_um=B_PITCH / 4,
        meso_pixel_size_um=B_PITCH,
        cutoff_um=pyr.cutoff_um,
    )
    assert m["corr"] >= 0.99


def test_band_keeps_the_exemplars_amplitude(result, pyr):
    assert abs(result.band.std() / pyr.hp_std - 1.0) < 0.02  # variance matching
    assert 0.6 < result.band_gain < 1.6


def test_alpha_one_preserves_mesostructure_worse(scan, exemplar, result):
    free = an.prepare_exemplar(
        exemplar, EX_PITCH, b_pitch_um=B_PITCH, params=an.SynthesisParams(alpha=1.0)
    )
    res1 = an.synthesize(scan, B_PITCH, free, backend="numpy")
    kw = {"out_pixel_size_um": B_PITCH / 4, "meso_pixel_size_um": B_PITCH, "cutoff_um": 3 * B_PITCH}
    guided = metrics.mesostructure_preservation(result.displacement, scan, **kw)
    unguided = metrics.mesostructure_preservation(res1.displacement, scan, **kw)
    assert unguided["rmse_rel"] > 1.3 * guided["rmse_rel"]
    assert guided["corr"] > unguided["corr"]


def test_render_band_votes_only_at_seams(pyr):
    lev = pyr.levels[-1]
    s = np.zeros((6, 8, 2), np.int32)
    s[..., 0] = 20 + np.arange(6)[:, None]
    s[..., 1] = 30 + np.arange(8)[None, :]
    s[:, 4:, 1] += 50  # a seam between columns 3 and 4
    plain = an.render_band(s, (0, 0), (0, 6, 0, 8), lev.ex, sigma=0)
    voted = an.render_band(s, (0, 0), (0, 6, 0, 8), lev.ex, sigma=1.0)
    np.testing.assert_allclose(
        voted[1:-1, 1:2], plain[1:-1, 1:2], rtol=1e-5, atol=1e-5
    )  # patch interior
    assert not np.allclose(voted[:, 3:5], plain[:, 3:5])


def test_pyramid_save_load_round_trip(tmp_path, pyr):
    p = an.save_pyramid(pyr, tmp_path / "p.npz")
    back = an.load_pyramid(p)
    assert back.plan == pyr.plan and back.params == pyr.params and back.hp_std == pyr.hp_std
    for a, b in zip(back.levels, pyr.levels, strict=True):
        np.testing.assert_array_equal(a.fex, b.fex)
        np.testing.assert_array_equal(a.kset, b.kset)
        np.testing.assert_array_equal(a.basis_p.filters, b.basis_p.filters)


def _pyramid_without(tmp_path, pyr, param):
    """(the saved pyramid's path, the pyramid read back from a copy whose meta lacks the
    parameter ``param``, as one written before that parameter existed)."""
    import json

    p = an.save_pyramid(pyr, tmp_path / "p.npz")
    with np.load(p) as z:
        arrays = {k: z[k] for k in z.files}
    meta = json.loads(bytes(arrays["meta"]).decode())
    del meta["params"][param]
    arrays["meta"] = np.frombuffer(json.dumps(meta).encode(), np.uint8)
    np.savez(tmp_path / "old.npz", **arrays)
    return p, an.load_pyramid(tmp_path / "old.npz")


def test_a_pyramid_written_before_the_band_below_the_cutoff_keeps_the_copy(tmp_path, pyr):
    # Its plan's coarse solutions were solved without the band's low margin (session 12): a
    # worker that reads it keeps the band as copied, so its tiles still fit those solutions.
    p, old = _pyramid_without(tmp_path, pyr, "below_cutoff")
    assert old.params.below_cutoff == "copy" and an.low_margin_px(old) == 0
    assert an.load_pyramid(p).params.below_cutoff == "source" and an.low_margin_px(pyr) > 0


def test_prepare_exemplar_refuses_a_too_small_exemplar():
    tiny = np.zeros((40, 40), np.float32)
    with pytest.raises(ValueError, match="smaller than its"):
        an.prepare_exemplar(tiny, EX_PITCH, b_pitch_um=B_PITCH, params=an.SynthesisParams())


@pytest.mark.parametrize("kw", [{"alpha": 1.5}, {"kappa": -1}, {"scale": 0.5}, {"cutoff_um": -3}])
def test_params_are_checked(kw):
    with pytest.raises(ValueError):
        an.SynthesisParams(**kw)


def test_guide_map_gives_the_band_the_exemplars_histogram_and_spectrum(pyr):
    # A guide band unlike A: white, uniform (light-tailed) noise, as 8-bit quantization of a
    # real scan leaves. The remapping gives it A's quantiles and (nearly) A's radial spectrum.
    rng = np.random.default_rng(5)
    b = rng.uniform(-12.0, 12.0, (160, 160)).astype(np.float32)
    g = pyr.guide_map(b)
    band = an.scan_band(b, B_PITCH, pyr.cutoff_um)
    out = g.apply(band)
    np.testing.assert_allclose(
        np.quantile(out, [0.01, 0.25, 0.5, 0.75, 0.99]),
        np.quantile(pyr.a_quantiles, [0.01, 0.25, 0.5, 0.75, 0.99]),
        rtol=0.05,
        atol=0.02 * pyr.a_std,
    )
    edges = an.guide_edges(B_PITCH, pyr.cutoff_um)

    def shape_distance(x):
        _, s = metrics.radial_power_spectrum(x, pixel_size_um=B_PITCH, bin_edges=edges)
        d = np.log10(s) - np.log10(pyr.a_psd)
        return float(np.sqrt(np.mean((d - d.mean()) ** 2)))

    assert shape_distance(out) < 0.6 * shape_distance(band)
    # "std" keeps Hertzmann's remapping: one gain, no filter.
    std = _with_params(pyr, guide_remap="std")
    gain, none = std.guide(b)
    assert none is None and gain == pytest.approx(pyr.guide_gain(b))


def test_guide_noise_gain_is_a_white_noises_variance_through_the_band_and_the_filter(pyr):
    rng = np.random.default_rng(1)
    w = rng.standard_normal((512, 512)).astype(np.float32)
    for coef in ((1.0, 0.0, 0.0), (2.0, -1.5, 0.3), (0.65, 0.64, -0.21)):
        got = an.guide_filter(an.scan_band(w, B_PITCH, pyr.cutoff_um), coef)[16:-16, 16:-16]
        assert an.guide_noise_gain(coef, B_PITCH, pyr.cutoff_um) == pytest.approx(
            float(got.var()), rel=0.02
        )


def test_guide_signal_gain_is_the_quantized_scans_signal_fraction(pyr):
    # Session 18: a scan quantized in steps of q carries white noise of q^2 / 12 per pixel; its
    # share of the filtered band sets k = f^(-e / 2). Against the truth from the scan before
    # quantization (signal and noise filtered apart): q = 3 um on this cheek (band std 1.3 um)
    # is k = 1.16 at e = 1. (At q = 4 the steps are coarse against the signal's variation and
    # their noise is no longer white: 1.26 against 1.23.)
    b = _scan(160, 4)
    band = an.scan_band(b, B_PITCH, pyr.cutoff_um)
    full = _with_params(pyr, guide_signal=1.0)
    off = _with_params(pyr, guide_signal=0.0)
    for q in (2.0, 3.0):
        bq = (np.round(b / q) * q).astype(np.float32)
        g = full.guide_map(bq)
        sig = an.guide_filter(band, g.coef)[8:-8, 8:-8].var()
        tot = an.guide_filter(an.scan_band(bq, B_PITCH, pyr.cutoff_um), g.coef)[8:-8, 8:-8].var()
        assert g.signal_gain == pytest.approx(float(np.sqrt(tot / sig)), rel=0.02)
        assert g.signal_gain > 1.05
        half = pyr.guide_map(bq)  # the default, e = 0.5
        assert pyr.params.guide_signal == 0.5
        assert half.signal_gain == pytest.approx(g.signal_gain**0.5, rel=1e-9)
        # The remapped band is the former one times k (its gain too).
        g0 = off.guide_map(bq)
        assert g0.signal_gain == 1.0
        bb = an.scan_band(bq, B_PITCH, pyr.cutoff_um)
        np.testing.assert_allclose(half.apply(bb), half.signal_gain * g0.apply(bb), rtol=1e-5)
        assert half.gain == pytest.approx(half.signal_gain * g0.gain)
    # A float scan has no noise floor: k = 1 whatever the exponent.
    assert full.guide_map(b).signal_gain == 1.0


def test_params_refuse_a_guide_signal_outside_0_to_1():
    with pytest.raises(ValueError, match="guide_signal"):
        an.SynthesisParams(guide_signal=1.5)


def test_a_pyramid_written_before_the_guides_signal_gain_keeps_the_former_guide(tmp_path, pyr):
    p, old = _pyramid_without(tmp_path, pyr, "guide_signal")
    assert old.params.guide_signal == 0.0
    assert an.load_pyramid(p).params.guide_signal == 0.5


def test_params_refuse_an_unknown_guide_remap():
    with pytest.raises(ValueError, match="guide_remap"):
        an.SynthesisParams(guide_remap="histogram")


# The two Lee Perry-Smith crops of the real-scan tests (shared data, skipped without it): the
# scan's band there and a procedural exemplar of the region, 4x to 36.2 um.
LPS_CROPS = {
    "nose": ((1519, 1647, 1983, 2111), 3, 102),
    "temples": ((920, 1112, 1170, 1362), 2, 101),
}


def _lps_crop(name):
    """(B, its pitch, the exemplar) of an ``LPS_CROPS`` crop, every pixel inside its region."""
    from services import scan

    if scan.lps_data_dir() is None:
        pytest.skip("real data not available: ../shared/data/lee-perry-smith is absent")
    (y0, y1, x0, x1), label, seed = LPS_CROPS[name]
    s = scan.load_lps_scan()
    assert np.all(s["region_mask"][y0:y1, x0:x1] == label)
    ex = generate_skin((1152, 1728), region=name, pixel_size_um=EX_PITCH, seed=seed)
    return s["displacement_um"][y0:y1, x0:x1], s["pixel_size_um"], ex


def _crop_quality(res, b, p, ex):
    """``quality_report`` of a crop's synthesis at the synthesis' own cut-off."""
    return metrics.quality_report(
        res.displacement,
        b,
        ex,
        out_pixel_size_um=res.pitch_um,
        meso_pixel_size_um=p,
        exemplar_pixel_size_um=EX_PITCH,
        cutoff_um=res.cutoff_um,  # the synthesis' own (chosen from the scan)
    )


def test_remapped_guide_keeps_the_nose_exemplars_spectrum_on_the_real_scan():
    # Issue 4: on the Lee Perry-Smith nose the scan's band (4 to 2 texels) is mostly 8-bit
    # quantization terraces, light-tailed and of another spectrum than A. Scaled by its std
    # only, it steers the matches away from the exemplar's deep pores: the output loses power
    # at 200 to 550 um (spectrum distance 0.19 on this crop); remapped, 0.08 (both without the
    # matching's histogram term, which takes "std" to 0.11 by itself).
    b, p, ex = _lps_crop("nose")
    dist = {}
    for remap, hist in (("std", 0.0), ("spectrum", 0.0), ("default", 1.0)):
        prm = an.SynthesisParams(guide_remap="spectrum" if remap == "default" else remap)
        if remap != "default":  # the remap alone: the former matching (no usage or target term)
            prm = dataclasses.replace(prm, histogram=hist, target_match=0.0)
        res = an.synthesize(b, p, ex, EX_PITCH, params=prm)
        q = _crop_quality(res, b, p, ex)
        dist[remap] = q["microstructure"]["spectrum_distance"]
        assert q["mesostructure"]["corr"] >= 0.999
        assert 0.9 <= q["microstructure"]["hp_std_ratio"] <= 1.1
    assert dist["spectrum"] <= 0.12
    assert dist["std"] >= dist["spectrum"] + 0.06
    # The default (remap, histogram term, variance-matched target): 0.056 (0.083 before the
    # target, docs/synthesis.md "The variance-matched target").
    assert dist["default"] <= 0.07


def test_params_refuse_an_unknown_band_match():
    with pytest.raises(ValueError, match="band_match"):
        an.SynthesisParams(band_match="histogram")


def test_subbands_sum_to_the_band_and_equal_gains_are_one_gain(result):
    band = result.band
    subs = an.subbands(band)
    assert len(subs) == len(an.BAND_SIGMAS_PX) + 1
    np.testing.assert_allclose(np.sum(subs, axis=0), band, atol=1e-5)
    np.testing.assert_allclose(
        an.apply_subband_gains(band, (1.3,) * len(subs)), 1.3 * band, rtol=1e-5, atol=1e-6
    )
    g = (2.0, 1.0, 1.0, 0.5)
    np.testing.assert_allclose(
        an.apply_subband_gains(band, g),
        sum(gk * sb for gk, sb in zip(g, subs, strict=True)),
        atol=1e-5,
    )


def test_subband_matching_gives_each_octave_the_exemplars_amplitude(result, pyr):
    # The default band_match="subbands": each octave sub-band of the output band near the
    # exemplar band's standard deviation (the sub-bands overlap in frequency, so a gain on one
    # moves its neighbours a little), the whole band exactly the exemplar's.
    assert result.subband_gains is not None
    ratio = an.subband_std_of(an.subband_stats(result.band)) / an.exemplar_subband_std(pyr)
    assert np.all(np.abs(ratio - 1.0) < 0.15)
    assert abs(result.band.std() / pyr.hp_std - 1.0) < 0.01


def test_subband_matching_undoes_the_temples_frequency_dependent_wash_out():
    # Issue 4: on the Lee Perry-Smith temples parallel L2 matching loses about half of the
    # exemplar's power below 300 um and little above 400 um; one gain for the whole band leaves
    # the long wavelengths too strong and the short ones too weak. Spectrum distance on this
    # crop (2026-12-18, seeds 0 / 1), one gain -> per octave sub-band gains: with the patchwork
    # as copied (before session 12: its leakage under the cut-off, which one gain cannot take
    # out with the long wavelengths' excess, see the next test) 0.125 / 0.129 -> 0.094 / 0.097
    # (the coarsest sub-band's gain 0.80, the others 0.98 to 1.09); with the defaults 0.100 /
    # 0.104 -> 0.088 / 0.092.
    b, p, ex = _lps_crop("temples")
    dist = {}
    for below in ("copy", "source"):
        for match in ("std", "subbands"):
            prm = an.SynthesisParams(band_match=match, below_cutoff=below)
            res = an.synthesize(b, p, ex, EX_PITCH, params=prm)
            q = _crop_quality(res, b, p, ex)
            dist[match, below] = q["microstructure"]["spectrum_distance"]
            assert q["mesostructure"]["corr"] >= 0.999
            assert 0.9 <= q["microstructure"]["hp_std_ratio"] <= 1.1
    assert dist["std", "copy"] >= dist["subbands", "copy"] + 0.025, dist
    assert dist["std", "source"] >= dist["subbands", "source"] + 0.008, dist
    assert dist["subbands", "source"] <= 0.10, dist


def test_band_below_the_cutoff_from_the_sources_removes_the_patchworks_leakage():
    # Session 12: pieces cut from the high-passed exemplar carry their local means, which put
    # power under the cut-off where the band holds little (temples: the coarsest sub-band's
    # gain 0.80, its copy at 1.28 of the exemplar's). Taking the band's part below the cut-off
    # from the exemplar's own low-pass at the sources leaves the finer octaves as they were
    # and brings that gain to 1.05, with the mesostructure kept at least as well.
    b, p, ex = _lps_crop("temples")
    got = {}
    for mode in ("copy", "source"):
        res = an.synthesize(b, p, ex, EX_PITCH, params=an.SynthesisParams(below_cutoff=mode))
        q = _crop_quality(res, b, p, ex)
        got[mode] = (res.subband_gains, q)
    (g_copy, q_copy), (g_src, q_src) = got["copy"], got["source"]
    assert g_copy[-1] < 0.85, g_copy  # the leakage the gain takes out
    assert 0.95 <= g_src[-1] <= 1.1, g_src
    assert np.allclose(g_src[:3], g_copy[:3], atol=0.03), (g_src, g_copy)  # finer octaves kept
    ms = q_src["microstructure"]["spectrum_distance"]
    assert ms <= q_copy["microstructure"]["spectrum_distance"] + 0.002, (q_src, q_copy)
    assert q_src["mesostructure"]["corr"] >= q_copy["mesostructure"]["corr"] - 1e-4


def test_the_sources_low_pass_loses_its_pieces_leakage_beyond_the_cutoff():
    # Session 17: the sources' low-pass, cut into pieces of about ten pixels, still varies from
    # piece to piece at wavelengths the band holds little of: on the fine-scan shape's nose
    # (a 128^2 scan at 28 um, 512^2 out) the band has 1.65 times the exemplar band's power at
    # 1.5 to 3 cut-offs and the coarsest sub-band needs a gain of 0.87. High-passed at three
    # cut-offs (the default), 1.19 and 0.95, the finer octaves as they were; the price is most
    # of the band's little power beyond three cut-offs (1.49 -> 0.69 of the exemplar's there).
    # (With session 17's matching, histogram term on: 1.50 -> 1.08, gain 0.88 -> 0.96, 0.44.)
    from microgeo.bench.synthesis import FINE_B_PITCH, FINE_EX_PITCH, fine_scan_inputs
    from services.metrics.spectra import radial_power_spectrum

    ex, b = fine_scan_inputs(128, region="nose", seeds=(41, 42))
    got = {}
    for k in (0.0, 3.0):
        prm = an.SynthesisParams(leakage_cutoffs=k)
        pyr = an.prepare_exemplar(ex, FINE_EX_PITCH, b_pitch_um=FINE_B_PITCH, params=prm, meso_b=b)
        assert pyr.params.leakage_cutoffs == k
        res = an.synthesize(b, FINE_B_PITCH, pyr)
        h, w = res.displacement.shape
        band = an.output_band(res.coords, (0, 0), (0, h, 0, w), pyr, (h, w))
        fin = pyr.levels[-1]
        exb = np.ascontiguousarray(fin.ex[fin.r : -fin.r, fin.r : -fin.r])
        c = pyr.cutoff_um
        edges = np.array([1 / (8 * c), 1 / (3 * c), 1 / (1.5 * c)])
        _, po = radial_power_spectrum(band, pixel_size_um=pyr.out_pitch_um, bin_edges=edges)
        _, pe = radial_power_spectrum(exb, pixel_size_um=pyr.out_pitch_um, bin_edges=edges)
        got[k] = (po / pe, np.asarray(res.subband_gains))
    (kept, g_kept), (cut, g_cut) = got[0.0], got[3.0]
    assert kept[1] > 1.5 and 0.9 <= cut[1] <= 1.25 and cut[1] < kept[1] - 0.35, (kept, cut)
    assert 0.3 <= cut[0] <= 0.5 * kept[0], (kept, cut)  # beyond 3 cut-offs
    assert g_kept[3] < 0.9 and 0.94 <= g_cut[3] <= 1.05, (g_kept, g_cut)
    np.testing.assert_allclose(g_cut[:3], g_kept[:3], atol=0.015)


def test_a_pyramid_written_before_session_17_keeps_the_leakage(tmp_path, pyr):
    # Its plan's coarse solutions have room for the cut-off's Gaussian only: a worker that
    # reads it keeps the sources' low-pass as it was, so its tiles still fit those solutions.
    p, old = _pyramid_without(tmp_path, pyr, "leakage_cutoffs")
    assert old.params.leakage_cutoffs == 0 and old.params.below_cutoff == "source"
    assert 0 < an.low_margin_px(old) < an.low_margin_px(pyr)
    assert an.load_pyramid(p).params.leakage_cutoffs == 3.0


def test_leakage_cutoffs_between_0_and_1_is_refused():
    with pytest.raises(ValueError, match="leakage_cutoffs"):
        an.SynthesisParams(leakage_cutoffs=0.5)
