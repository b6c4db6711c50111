"""Quality measures (services/metrics.py) on synthetic fields with known answers."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import scipy.ndimage as ndi

from services import metrics as M


def _power_law_field(n: int, beta: float, f_max: float, rng: np.random.Generator) -> np.ndarray:
    """Periodic random field with PSD ~ f^-beta below f_max (cycles/px), zero above."""
    fy = np.fft.fftfreq(n)[:, None]
    fx = np.fft.rfftfreq(n)[None, :]
    f = np.hypot(fy, fx)
    f[0, 0] = 1.0
    amp = f ** (-beta / 2)
    amp[f > f_max] = 0.0
    amp[0, 0] = 0.0
    z = (rng.standard_normal(amp.shape) + 1j * rng.standard_normal(amp.shape)) * amp
    return np.fft.irfft2(z, s=(n, n))


# ------------------------------------------------------------------------------ bands


@pytest.mark.parametrize("pitch", [1.0, 7.0, 60.0])
def test_lowpass_half_transmission_at_cutoff(pitch):
    x = np.arange(1200) * pitch
    lam = 200 * pitch
    h = np.tile(np.sin(2 * np.pi * x / lam), (3, 1))
    low = M.lowpass(h, pixel_size_um=pitch, cutoff_um=lam)
    ratio = low[1, 400:800].std() / h[1, 400:800].std()
    assert ratio == pytest.approx(0.5, abs=0.01)
    high = M.highpass(h, pixel_size_um=pitch, cutoff_um=lam)
    assert high[1, 400:800].std() / h[1, 400:800].std() == pytest.approx(0.5, abs=0.01)


@pytest.mark.parametrize("dtype", [np.float32, np.float64, np.int16])
def test_band_split_sums_to_input_float64(dtype):
    rng = np.random.default_rng(0)
    h = (rng.standard_normal((40, 50)) * 100).astype(dtype)
    low, high = M.band_split(h, pixel_size_um=7.0, cutoff_um=70.0)
    assert low.dtype == np.float64 and high.dtype == np.float64
    np.testing.assert_allclose(low + high, h.astype(np.float64), atol=1e-9)


@pytest.mark.parametrize("k", [1.5, 2.0])
def test_split_highpass_transmits_the_split_at_the_cutoff(k):
    # (1 - G^k)^(1/k) with G = 1/2 at the cut-off; k = 1 is the ISO high-pass.
    pitch, lam = 7.0, 140.0
    x = (np.arange(280) + 0.5) * pitch  # whole periods, half-sample symmetric borders
    h = np.tile(np.cos(2 * np.pi * x / lam), (4, 1))
    got = M.split_highpass(h, pixel_size_um=pitch, cutoff_um=lam, k=k)
    np.testing.assert_allclose(got, (1 - 0.5**k) ** (1 / k) * h, atol=1e-6)
    iso = M.split_highpass(h, pixel_size_um=pitch, cutoff_um=lam)
    np.testing.assert_allclose(iso, M.highpass(h, pixel_size_um=pitch, cutoff_um=lam))


def test_quality_report_compares_the_band_of_the_synthesis_split():
    # An output that is exactly the exemplar's band of split k reads 1.0 and distance 0 when the
    # report is told that split; against the ISO band it reads the split's excess power.
    rng = np.random.default_rng(0)
    ex = rng.standard_normal((256, 256))
    out = M.split_highpass(ex, pixel_size_um=15.0, cutoff_um=120.0, k=1.5)
    kw = {
        "out_pixel_size_um": 15.0,
        "meso_pixel_size_um": 60.0,
        "exemplar_pixel_size_um": 15.0,
        "cutoff_um": 120.0,
    }
    same = M.quality_report(out, np.zeros((64, 64)), ex, band_split_k=1.5, **kw)
    iso = M.quality_report(out, np.zeros((64, 64)), ex, **kw)
    assert same["band_split_k"] == 1.5 and iso["band_split_k"] == 1.0
    assert same["microstructure"]["hp_std_ratio"] == pytest.approx(1.0, abs=1e-6)
    assert same["microstructure"]["spectrum_distance"] == pytest.approx(0.0, abs=1e-3)
    assert iso["microstructure"]["hp_std_ratio"] > 1.02


def test_lowpass_rejects_bad_input():
    with pytest.raises(ValueError, match="NaN"):
        M.lowpass(np.full((8, 8), np.nan), pixel_size_um=1.0, cutoff_um=10.0)
    with pytest.raises(ValueError, match="pixel_size_um"):
        M.lowpass(np.zeros((8, 8)), pixel_size_um=0.0, cutoff_um=10.0)
    with pytest.raises(ValueError, match="2-D"):
        M.lowpass(np.zeros((8, 8, 3)), pixel_size_um=1.0, cutoff_um=10.0)


# ------------------------------------------------------------------------------ mesostructure


def _meso(shape=(48, 64), seed=0):
    rng = np.random.default_rng(seed)
    return ndi.gaussian_filter(rng.standard_normal(shape), 4.0) * 400.0


@pytest.mark.parametrize("grid", ["output", "meso"])
def test_mesostructure_preservation_identical_is_perfect(grid):
    b = _meso()
    out = M._resample(b, 60.0, 15.0, (b.shape[0] * 4, b.shape[1] * 4))
    r = M.mesostructure_preservation(
        out, b, out_pixel_size_um=15.0, meso_pixel_size_um=60.0, cutoff_um=480.0, grid=grid
    )
    assert r["corr"] > 0.999
    assert r["rmse_rel"] < 0.03
    if grid == "output":
        assert r["rmse_rel"] < 1e-12 and r["corr"] == pytest.approx(1.0, abs=1e-12)


def test_mesostructure_preservation_ignores_microstructure_hurt_by_other_meso():
    b = _meso()
    up = M._resample(b, 60.0, 15.0, (192, 256))
    rng = np.random.default_rng(1)
    micro = 20.0 * rng.standard_normal(up.shape)  # white: above the cut-off mostly
    good = M.mesostructure_preservation(
        up + micro, b, out_pixel_size_um=15.0, meso_pixel_size_um=60.0, cutoff_um=480.0
    )
    other = M._resample(_meso(seed=5), 60.0, 15.0, (192, 256))
    bad = M.mesostructure_preservation(
        0.5 * up + 0.5 * other, b, out_pixel_size_um=15.0, meso_pixel_size_um=60.0, cutoff_um=480.0
    )
    assert good["corr"] >= 0.99 and good["rmse_rel"] < 0.1
    assert bad["corr"] < 0.9 and bad["rmse_rel"] > 0.3


def test_mesostructure_preservation_rejects_other_area():
    with pytest.raises(ValueError, match="different areas"):
        M.mesostructure_preservation(
            np.zeros((100, 100)),
            np.zeros((48, 64)),
            out_pixel_size_um=15.0,
            meso_pixel_size_um=60.0,
            cutoff_um=480.0,
        )


def test_correlation_of_identical_is_one():
    a = _meso()
    assert M.correlation(a, a) == pytest.approx(1.0)
    assert M.correlation(a, -a) == pytest.approx(-1.0)


# ------------------------------------------------------------------------------ spectra


@pytest.mark.parametrize("pitch", [2.0, 15.0])
def test_radial_power_spectrum_white_noise_is_flat_at_var_pitch2(pitch):
    h = 3.0 * np.random.default_rng(2).standard_normal((256, 256))
    f, s = M.radial_power_spectrum(h, pixel_size_um=pitch)
    assert np.all(np.isfinite(s))
    np.testing.assert_allclose(s, 9.0 * pitch**2, rtol=0.25)
    assert f.max() < 0.5 / pitch


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
@pytest.mark.parametrize("n", [96, 256])
def test_spectrum_distance_identical_is_zero_and_double_is_log10_4(dtype, n):
    a = np.random.default_rng(3).standard_normal((n, n + 8)).astype(dtype)
    assert M.spectrum_distance(a, a, pixel_sizes=(7.0, 7.0)) == pytest.approx(0.0, abs=1e-12)
    assert M.spectrum_distance(a, 2 * a, pixel_sizes=(7.0, 7.0)) == pytest.approx(
        math.log10(4.0), abs=1e-9
    )
    assert M.spectrum_distance(a, 2 * a, pixel_sizes=(7.0, 7.0), amplitude_invariant=True) < 1e-9


def test_spectrum_distance_independent_realizations_below_goal():
    rng = np.random.default_rng(4)
    d = [
        M.spectrum_distance(
            rng.standard_normal((256, 256)), rng.standard_normal((256, 256)), pixel_sizes=(7.0, 7.0)
        )
        for _ in range(3)
    ]
    assert max(d) < 0.06  # the estimator's own noise floor, well under the 0.10 goal


def test_spectrum_distance_same_surface_two_pitches():
    rng = np.random.default_rng(5)
    u = _power_law_field(2048, 3.0, 0.25, rng)  # band-limited to the coarse grid's Nyquist
    fine = u[:768, :768]  # 2 um
    coarse = u[1024:, 1024:][::2, ::2]  # 4 um, elsewhere
    d = M.spectrum_distance(fine, coarse, pixel_sizes=(2.0, 4.0))
    assert d < 0.05
    # A rougher texture (another exponent) is clearly apart.
    other = _power_law_field(2048, 2.0, 0.25, rng)[:768, :768]
    assert M.spectrum_distance(other, fine, pixel_sizes=(2.0, 2.0)) > 0.2


def test_spectrum_distance_respects_cutoff_band():
    a = np.random.default_rng(6).standard_normal((512, 512))
    r = M.spectrum_distance(a, a, pixel_sizes=(10.0, 5.0), cutoff_um=100.0, return_details=True)
    lo, hi = r["f_range"]
    assert lo == pytest.approx(1 / 100.0) and hi == pytest.approx(0.8 * 0.05)
    assert r["freqs"].min() > lo and r["freqs"].max() < hi
    with pytest.raises(ValueError, match="no common frequency band"):
        M.spectrum_distance(a, a, pixel_sizes=(10.0, 10.0), cutoff_um=15.0)


def test_band_std_ratio_and_rms_slope():
    a = np.random.default_rng(7).standard_normal((64, 64))
    assert M.band_std_ratio(1.05 * a, a) == pytest.approx(1.05)
    x = np.arange(200) * 2.0
    plane = np.tile(0.25 * x, (10, 1))
    assert M.rms_slope(plane, pixel_size_um=2.0) == pytest.approx(0.25)
    amp, lam, p = 3.0, 50.0, 2.0
    sine = np.tile(amp * np.sin(2 * np.pi * x / lam), (10, 1))
    expect = 2 * amp * math.sin(math.pi * p / lam) / p / math.sqrt(2)  # forward differences
    assert M.rms_slope(sine, pixel_size_um=p) == pytest.approx(expect, rel=0.01)


# ------------------------------------------------------------------------------ surface stats


def test_surface_stats_sine_closed_forms():
    amp = 3.0
    x = np.arange(400) * 1.0
    h = np.tile(amp * np.sin(2 * np.pi * x / 40.0), (32, 1))
    st = M.surface_stats(h, pixel_size_um=1.0)
    assert st["Sq"] == pytest.approx(amp / math.sqrt(2), rel=1e-6)
    assert st["Ssk"] == pytest.approx(0.0, abs=1e-6)
    assert st["Sku"] == pytest.approx(1.5, rel=1e-6)
    assert math.isnan(st["Str"])  # correlated along y over the whole field: undefined


def test_surface_stats_gaussian_field_str():
    rng = np.random.default_rng(8)
    iso = M.surface_stats(
        ndi.gaussian_filter(rng.standard_normal((300, 300)), 3.0), pixel_size_um=0.5
    )
    aniso = M.surface_stats(
        ndi.gaussian_filter(rng.standard_normal((300, 300)), (2.0, 6.0)), pixel_size_um=0.5
    )
    assert iso["Str"] > 0.85 and 0.25 < aniso["Str"] < 0.42
    assert abs(iso["Ssk"]) < 0.15 and iso["Sku"] == pytest.approx(3.0, abs=0.3)


def test_surface_stats_matches_surfalize():
    surfalize = pytest.importorskip("surfalize")
    rng = np.random.default_rng(9)
    for sigma in [(2.0, 6.0), (3.0, 3.0)]:
        h = ndi.gaussian_filter(rng.standard_normal((200, 260)), sigma)
        mine = M.surface_stats(h, pixel_size_um=0.5)
        ref = surfalize.Surface(h, 0.5, 0.5)
        for name in ("Sq", "Sdq", "Ssk", "Sku"):
            assert mine[name] == pytest.approx(getattr(ref, name)(), rel=1e-9, abs=1e-12), name
        assert mine["Str"] == pytest.approx(ref.Str(), abs=0.03)
        assert mine["Sal"] == pytest.approx(ref.Sal(), rel=0.05)


# ------------------------------------------------------------------------------ patch reuse


def _identity(h, w, step=1.0, dx=0.0, dy=0.0):
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float64)
    return np.stack([dx + step * xx, dy + step * yy], axis=-1)


def test_verbatim_copies_identity_is_one_copy():
    r = M.verbatim_copies(_identity(60, 80))
    assert r == {"largest_px": 4800, "largest_fraction": 1.0, "mean_px": 4800.0, "count": 1}
    r2 = M.verbatim_copies(_identity(60, 80, step=2.0), step=2.0)
    assert r2["largest_px"] == 4800
    assert M.verbatim_copies(_identity(60, 80, step=2.0))["largest_px"] == 1  # wrong step: no copy


def test_verbatim_copies_random_is_tiny():
    rng = np.random.default_rng(10)
    s = rng.integers(0, 256, size=(100, 120, 2)).astype(np.float64)
    r = M.verbatim_copies(s)
    assert r["largest_px"] <= 3 and r["mean_px"] < 1.1


def test_verbatim_copies_two_patches_and_order():
    s = _identity(40, 60)
    s[:, 30:] = _identity(40, 30, dx=100.0, dy=7.0)
    r = M.verbatim_copies(s)
    assert r["count"] == 2 and r["largest_px"] == 1200 and r["mean_px"] == pytest.approx(1200.0)
    rc = s[..., ::-1]
    assert M.verbatim_copies(rc, order="rc") == r


def test_source_coverage_even_and_uneven():
    rng = np.random.default_rng(11)
    even = rng.uniform(-0.5, 127.5, size=(256, 256, 2))
    r = M.source_coverage(even, exemplar_shape=(128, 128))
    assert r["entropy"] > 0.99 and r["fraction_used"] == 1.0 and r["max_over_mean"] < 2.5
    corner = _identity(40, 40)  # only a 40x40 corner of a 128x128 exemplar
    r2 = M.source_coverage(corner, exemplar_shape=(128, 128), bins=(8, 8))
    assert r2["fraction_used"] == pytest.approx(9 / 64)
    assert r2["entropy"] < 0.6


# ------------------------------------------------------------------------------ accuracy


@pytest.mark.parametrize("deg", [0.0, 0.01, 1.0, 10.0, 45.0, 90.0, 179.0])
def test_mean_angular_error_known_rotation(deg):
    rng = np.random.default_rng(12)
    n = rng.standard_normal((20, 30, 3))
    n[..., 2] = np.abs(n[..., 2]) + 0.1
    n /= np.linalg.norm(n, axis=-1, keepdims=True)
    # Rotate by deg about an axis perpendicular to each normal (Rodrigues): the error is deg.
    axis = np.cross(n, rng.standard_normal(3))
    axis /= np.linalg.norm(axis, axis=-1, keepdims=True)
    t = math.radians(deg)
    rot = n * math.cos(t) + np.cross(axis, n) * math.sin(t)
    assert M.mean_angular_error_deg(rot * 3.0, n) == pytest.approx(deg, abs=1e-6)


def test_mean_angular_error_background_and_mask():
    a = np.zeros((4, 4, 3))
    a[..., 2] = 1.0
    b = a.copy()
    b[0, 0] = 0.0  # DiLiGenT-style background
    assert M.mean_angular_error_deg(a, b) == 0.0
    with pytest.raises(ValueError, match="masked pixels"):
        M.mean_angular_error_deg(a, b, mask=np.ones((4, 4), bool))


def test_height_rmse_removes_offset():
    rng = np.random.default_rng(13)
    h = rng.standard_normal((30, 30))
    e = 0.1 * rng.standard_normal((30, 30))
    assert M.height_rmse(h + e + 50.0, h) == pytest.approx(float(np.std(e)))
    assert M.height_rmse(h + 50.0, h, remove_mean=False) == pytest.approx(50.0)


def test_relative_parameter_error_structures():
    gt = [{"m": 0.15, "weight": 0.88}, {"m": 0.05, "weight": 0.12}]
    est = [{"m": 0.165, "weight": 0.88}, {"m": 0.04, "weight": 0.132}]
    r = M.relative_parameter_error(est, gt)
    assert (
        r[0]["m"] == pytest.approx(0.1)
        and r[1]["m"] == pytest.approx(0.2)
        and r[1]["weight"] == pytest.approx(0.1)
    )
    assert M.relative_parameter_error(1.33 * 1.01, 1.33) == pytest.approx(0.01)
    with pytest.raises(ValueError, match="zero"):
        M.relative_parameter_error(1.0, 0.0)


# ------------------------------------------------------------------------------ report


def test_inscribed_window_square_inside():
    m = np.zeros((50, 60), np.uint8)
    m[10:30, 5:45] = 4
    r, c, h, w = M.inscribed_window(m, label=4)
    assert h == w == 19 or h == w == 20 - 1
    assert np.all(m[r : r + h, c : c + w] == 4)


def _toy_synthesis(seed=0):
    rng = np.random.default_rng(seed)
    b = _meso((40, 40), seed)  # 60 um, 2.4 mm square
    ex = 8.0 * _power_law_field(512, 3.0, 0.5, rng)[:400, :400]  # 7.5 um
    up = M._resample(b, 60.0, 15.0, (160, 160))
    ex15 = M._resample(ex, 7.5, 15.0, (200, 200))
    band = M.highpass(ex15, pixel_size_um=15.0, cutoff_um=480.0)[20:180, 20:180]
    # As the synthesis builds it: B's low band plus the exemplar's high band.
    return M.lowpass(up, pixel_size_um=15.0, cutoff_um=480.0) + band, b, ex


def test_quality_report_is_json_and_meets_goals_on_a_faithful_output():
    out, b, ex = _toy_synthesis()
    src = _identity(160, 160, dx=20.0, dy=20.0)
    rep = M.quality_report(
        out,
        b,
        ex,
        out_pixel_size_um=15.0,
        meso_pixel_size_um=60.0,
        exemplar_pixel_size_um=7.5,
        cutoff_um=480.0,
        source_map=src,
    )
    json.dumps(rep, allow_nan=False)
    assert rep["mesostructure"]["corr"] >= 0.99
    assert 0.8 < rep["microstructure"]["hp_std_ratio"] < 1.25
    assert rep["microstructure"]["spectrum_distance"] < 0.15
    assert rep["patch_reuse"]["verbatim"]["largest_fraction"] == 1.0  # a verbatim copy, as built
    assert set(rep["goals"]) == {"lowpass_corr", "hp_std_ratio", "spectrum_distance"}
    for band in ("output_hp", "exemplar_hp"):
        assert set(rep["surface_stats"][band]) == {"Sq", "Sdq", "Ssk", "Sku", "Sal", "Str"}


def test_quality_report_meso_grid_and_window():
    out, b, ex = _toy_synthesis(1)
    rep = M.quality_report(
        out,
        b,
        ex,
        out_pixel_size_um=15.0,
        meso_pixel_size_um=60.0,
        exemplar_pixel_size_um=7.5,
        cutoff_um=480.0,
        grid="meso",
        eval_window=(0, 0, 128, 128),
        mask=np.ones(out.shape, bool),
    )
    assert rep["mesostructure"]["grid"] == "meso" and rep["mesostructure"]["corr"] > 0.98
    assert rep["eval_window"] == [0, 0, 128, 128]
    with pytest.raises(ValueError, match="eval_window"):
        M.quality_report(
            out,
            b,
            ex,
            out_pixel_size_um=15.0,
            meso_pixel_size_um=60.0,
            exemplar_pixel_size_um=7.5,
            cutoff_um=480.0,
            eval_window=(100, 100, 128, 128),
        )


def test_gaussian_bands_sum_to_the_map():
    h = np.random.default_rng(3).standard_normal((96, 80))
    lo, mid, hi = M.gaussian_bands(h)
    assert np.allclose(lo + mid + hi, h, atol=1e-12)
    assert lo.std() < mid.std() < hi.std()  # white noise: most power in the high band


def test_scan_band_measures_of_the_scan_itself_and_of_a_doubled_exemplar():
    from services.skin import generate_skin

    rng = np.random.default_rng(4)
    b = generate_skin((64, 64), region="cheek", pixel_size_um=28.0, seed=5)
    ex = rng.standard_normal((256, 256))
    up = M._resample(b.astype(np.float64), 28.0, 7.0, (256, 256))
    # The output: the scan upsampled plus a high band of twice the exemplar's amplitude.
    m = M.scan_band_measures(
        up + 2.0 * M.gaussian_bands(rng.standard_normal((256, 256)))[2],
        b,
        ex,
        out_pixel_size_um=7.0,
        meso_pixel_size_um=28.0,
        exemplar_pixel_size_um=7.0,
    )
    assert m["low_corr"] > 0.9999 and m["mid_corr"] > 0.99
    assert 1.9 < m["high_std_ratio"] < 2.15  # plus the scan's own (small) high band
    # log10 4 = 0.602 in every bin, plus the scan's own band near the high band's edge.
    assert 0.6 < m["spectrum_distance"] < 0.8
    assert m["high_cutoff_um"] == pytest.approx(2 * 7.0 / M.ISO_SIGMA_PER_CUTOFF)
    assert m["goals"] == {
        "low_corr": True,
        "mid_corr": True,
        "high_std_ratio": False,
        "spectrum_distance": False,
    }
