"""The cut-off chosen from the scan (issue 14): quantization and noise floors, the resolution
cut-off, the override, the Lee Perry-Smith map's former value (services.synthesis.cutoff)."""

from __future__ import annotations

import numpy as np
import pytest

from services import synthesis as an
from services.skin import generate_skin
from services.synthesis import cutoff, pyramid

B_PITCH, EX_PITCH = 28.0, 7.0


@pytest.fixture(scope="module")
def fine_scan():
    big = generate_skin((4 * 192 + 16,) * 2, region="cheek", pixel_size_um=EX_PITCH, seed=12)
    return pyramid.resample(big, src_pitch=EX_PITCH, dst_pitch=B_PITCH, dst_box=(0, 192, 0, 192))


def test_quantization_step_finds_the_lattice_of_an_8_bit_source(fine_scan):
    q = 24.0
    grey = np.round(fine_scan / q) * q + 3.0
    assert cutoff.quantization_step(grey) == pytest.approx(q, rel=1e-6)
    assert cutoff.quantization_step(fine_scan) == 0.0  # float: no lattice


def test_a_scan_with_signal_to_nyquist_keeps_all_it_resolves(fine_scan):
    ch = cutoff.choose_cutoff(fine_scan, B_PITCH)
    assert ch.noise_floor_from == "none" and ch.noise_cutoff_um == 2 * B_PITCH
    assert ch.cutoff_um == pytest.approx(cutoff.RESOLUTION_PX * B_PITCH)  # 105.7 um
    assert ch.cutoff_um < 4 * B_PITCH < 480.0  # the former rule gave 480 um
    assert ch.limited_by == "resolution"  # B's band is the surface up to the cut-off


@pytest.mark.parametrize("q, lo, hi", [(4.0, 100.0, 125.0), (8.0, 160.0, 210.0)])
def test_a_coarse_quantization_moves_the_cutoff_up(fine_scan, q, lo, hi):
    ch = cutoff.choose_cutoff(np.round(fine_scan / q) * q, B_PITCH)
    assert ch.noise_floor_from == "quantization" and ch.quantization_step_um == pytest.approx(q)
    assert lo <= ch.noise_cutoff_um <= hi
    assert ch.limited_by == "noise"  # B's band near the cut-off is partly noise


def test_white_noise_is_found_where_the_spectrum_flattens(fine_scan):
    rng = np.random.default_rng(1)
    ch = cutoff.choose_cutoff(fine_scan + 4.0 * rng.standard_normal(fine_scan.shape), B_PITCH)
    assert ch.noise_floor_from == "flattening"
    # White noise of 4 um: S = 16 p^2 um^2 / (cycles/um)^2 = 12544, found to 25 %.
    assert ch.noise_floor_psd == pytest.approx(16.0 * B_PITCH**2, rel=0.25)
    assert ch.cutoff_um > 250.0
    assert ch.limited_by == "noise"


def test_the_scans_stated_resolution_is_the_cutoffs_floor(fine_scan):
    """A reconstruction from a coarser normal map holds nothing shorter than its Nyquist
    wavelength: the cut-off is at least that (``floor_um`` / ``cutoff_floor_um``)."""
    free = cutoff.choose_cutoff(fine_scan, B_PITCH)
    low = cutoff.choose_cutoff(fine_scan, B_PITCH, floor_um=50.0)
    assert low.cutoff_um == free.cutoff_um and low.limited_by == "resolution"
    assert low.floor_um == 50.0
    high = cutoff.choose_cutoff(fine_scan, B_PITCH, floor_um=4 * free.cutoff_um)
    assert high.cutoff_um == 4 * free.cutoff_um and high.limited_by == "scan_resolution"
    with pytest.raises(ValueError, match="floor_um"):
        cutoff.choose_cutoff(fine_scan, B_PITCH, floor_um=-1.0)
    ex = generate_skin((160, 160), region="cheek", pixel_size_um=EX_PITCH, seed=11)
    pyr = an.prepare_exemplar(
        ex,
        EX_PITCH,
        b_pitch_um=B_PITCH,
        params=an.SynthesisParams(cutoff_floor_um=300.0),
        meso_b=fine_scan,
    )
    assert pyr.cutoff_um == 300.0 and pyr.cutoff_choice["limited_by"] == "scan_resolution"
    with pytest.raises(ValueError, match="cutoff_floor_um"):
        an.SynthesisParams(cutoff_floor_um=0.0)


def test_prepare_exemplar_records_the_choice_and_cutoff_um_overrides(fine_scan):
    ex = generate_skin((160, 160), region="cheek", pixel_size_um=EX_PITCH, seed=11)
    prm = an.SynthesisParams()
    pyr = an.prepare_exemplar(ex, EX_PITCH, b_pitch_um=B_PITCH, params=prm, meso_b=fine_scan)
    assert pyr.cutoff_um == pytest.approx(105.656, abs=0.01)
    assert pyr.cutoff_choice["source"] == "scan" and pyr.params.cutoff_um == pyr.cutoff_um
    assert pyr.cutoff_choice["limited_by"] == "resolution"
    forced = an.prepare_exemplar(
        ex,
        EX_PITCH,
        b_pitch_um=B_PITCH,
        params=an.SynthesisParams(cutoff_um=300.0),
        meso_b=fine_scan,
    )
    assert forced.cutoff_um == 300.0 and forced.cutoff_choice["source"] == "override"
    legacy = an.prepare_exemplar(ex, EX_PITCH, b_pitch_um=B_PITCH, params=prm)
    assert legacy.cutoff_um == 480.0 and legacy.cutoff_choice is None


def test_the_band_is_restored_only_where_the_scans_resolution_set_the_cutoff(fine_scan):
    """``band_split="restore"``: the recording the band makes up for is the scan's pixel where
    its resolution set the cut-off, the coarser map's texel (half the stated resolution) where
    that did; a noise-limited, given or former-rule cut-off keeps the split alone."""
    rp = cutoff.restore_pitch_um
    assert rp("restore", {"limited_by": "resolution"}, 28.0) == 28.0
    assert rp("restore", {"limited_by": "scan_resolution", "floor_um": 1158.0}, 145.0) == 579.0
    assert rp("restore", {"limited_by": "noise"}, 28.0) is None
    assert rp("restore", {"source": "override", "limited_by": None}, 28.0) is None
    assert rp("restore", None, 28.0) is None
    assert rp("iso", {"limited_by": "resolution"}, 28.0) is None
    ex = generate_skin((160, 160), region="cheek", pixel_size_um=EX_PITCH, seed=11)
    pyr = an.prepare_exemplar(
        ex, EX_PITCH, b_pitch_um=B_PITCH, params=an.SynthesisParams(), meso_b=fine_scan
    )
    iso = an.prepare_exemplar(
        ex,
        EX_PITCH,
        b_pitch_um=B_PITCH,
        params=an.SynthesisParams(band_split="iso"),
        meso_b=fine_scan,
    )
    assert pyr.restore_pitch_um == B_PITCH and iso.restore_pitch_um is None
    # the restored band carries more of the exemplar's power above the cut-off, the same below
    assert pyr.hp_std > 1.02 * iso.hp_std
    # a caller's choice over the whole scan (face.plan) is the pyramid's when its cut-off is
    choice = cutoff.choose_cutoff(fine_scan, B_PITCH)
    prm = an.SynthesisParams(cutoff_um=choice.cutoff_um)
    given = an.prepare_exemplar(ex, EX_PITCH, b_pitch_um=B_PITCH, params=prm, cutoff_choice=choice)
    assert given.cutoff_choice["limited_by"] == "resolution"
    assert given.restore_pitch_um == B_PITCH and given.hp_std == pytest.approx(pyr.hp_std)
    forced = an.prepare_exemplar(ex, EX_PITCH, b_pitch_um=B_PITCH, params=prm)
    assert forced.cutoff_choice["source"] == "override" and forced.restore_pitch_um is None


def test_lee_perry_smith_cutoff_stays_at_about_four_texels():
    from services import scan

    if scan.lps_data_dir() is None:
        pytest.skip("real data not available: ../shared/data/lee-perry-smith is absent")
    s = scan.load_lps_scan()
    p = s["pixel_size_um"]
    ch = cutoff.choose_cutoff(s["displacement_um"], p, mask=s["region_mask"])
    assert ch.noise_floor_from == "quantization"
    assert ch.quantization_step_um == pytest.approx(s["height_scale_um"], rel=1e-4)
    assert 3.8 * p <= ch.cutoff_um <= 4.2 * p  # the former default: 4 texels (579 um)
    assert ch.limited_by == "noise"  # 8-bit terraces near the cut-off
