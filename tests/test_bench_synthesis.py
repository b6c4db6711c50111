"""``microgeo bench synthesis --quick --only fine-scan,procedural``: every part and variant the
benchmark reports runs and says what issue 14 asks (128^2 fine-scan case, 512^2 procedural)."""

from __future__ import annotations

import argparse

import numpy as np
import pytest


@pytest.fixture(scope="module")
def quick_bench():
    from microgeo.bench import synthesis as bench

    return bench.run(argparse.Namespace(quick=True, only="fine-scan,procedural"))


def test_fine_scan_reports_the_four_measures_the_gains_and_the_variants(quick_bench):
    f = quick_bench["fine_scan"]
    assert f["output_px"] == [512, 512] and f["cutoff"]["limited_by"] == "resolution"
    for key in ("low_corr", "mid_corr", "high_std_ratio", "spectrum_distance"):
        assert key in f["goals"]
    assert f["low_corr"] > 0.995 and f["mid_corr"] > 0.9
    # Its time: runs after the process's first (which also pays for the device's first use).
    assert f["timed_runs"] == 1 and f["first_run"]["wall_s"] > 0 and f["wall_s"] > 0
    assert set(f["stages_s"]) == set(f["first_run"]["stages_s"])
    for name in (
        "vote_mean",
        "vote_exponent_1",
        "histogram_term",
        "target_match_0",
        "band_split_k_1.25",
        "band_split_iso",
        "below_cutoff_copy",
        "leakage_kept",
        "former_cutoff_480um",
        "former_matching",
    ):
        assert len(f[name]["subband_gains"]) == 4, name
    # The default blend (exponent 0.6) keeps the middle octaves the mean vote loses (at this
    # size gains 1.02 / 1.03 against 1.11 / 1.12), and the full blend's finest octave carries
    # the seams' excess power (its gain under 0.9).
    assert max(f["subband_gains"][1:3]) < max(f["vote_mean"]["subband_gains"][1:3]) - 0.05
    assert f["vote_exponent_1"]["subband_gains"][0] < 0.9 < f["subband_gains"][0]
    # Session 15's matching (kappa 2, 9 x 9 finest windows, the target at 3.5, the vote at 0.6)
    # keeps more of the middle octaves than the former settings (1.03 / 1.05 here).
    assert max(f["subband_gains"][1:3]) < max(f["former_matching"]["subband_gains"][1:3]) - 0.01
    # The variance-matched target keeps the middle octaves' amplitude in the matching (at this
    # size 1.02 / 1.03 against 1.03 / 1.06 without it).
    mid, mid0 = f["subband_gains"][1:3], f["target_match_0"]["subband_gains"][1:3]
    assert max(mid) < max(mid0) - 0.02
    # The power restored above the cut-off keeps more of the exemplar's fine amplitude than
    # the ISO split alone, which loses it to the split (issue 14's high band).
    assert f["band_split_iso"]["high_std_ratio"] + 0.02 < f["high_std_ratio"] < 1.1
    # The band below the cut-off from the sources: the patchwork's leakage there no longer
    # needs the coarsest octave's gain under 1 (at this size 0.97 against 0.93), and the fine
    # band keeps more of the exemplar's amplitude (0.930 against 0.920).
    copy = f["below_cutoff_copy"]
    assert copy["subband_gains"][3] + 0.02 < f["subband_gains"][3]
    assert copy["high_std_ratio"] + 0.005 < f["high_std_ratio"]
    # That part high-passed at three cut-offs (session 17): the pieces' leakage no longer
    # needs the coarsest octave's gain as far under 1 (at this size 0.96 against 0.92), the
    # finer octaves as they were.
    kept = f["leakage_kept"]["subband_gains"]
    assert kept[3] + 0.02 < f["subband_gains"][3]
    assert np.allclose(kept[:3], f["subband_gains"][:3], atol=0.015), (kept, f["subband_gains"])
    # Alpha: the mesostructure term is what the mid band's correlation rests on.
    curve = f["alpha_curve"]
    assert curve["0.5"]["mid_corr"] > curve["1.0"]["mid_corr"] + 0.1


def test_procedural_reports_quality_gains_and_the_split_trade(quick_bench):
    p = quick_bench["procedural"]
    assert p["output_px"] == [512, 512] and len(p["subband_gains"]) == 4
    assert p["lowpass_corr"] >= 0.99 and 0.9 <= p["hp_std_ratio"] <= 1.1
    iso = p["band_split_iso"]
    # the power restored above the cut-off: a little of it under the measure's low-pass
    assert p["lowpass_corr"] < iso["lowpass_corr"] < p["lowpass_corr"] + 0.01
    assert quick_bench["alpha"]["alpha_1_worse"]


def test_ebsynth_baseline_names_a_missing_or_unusable_executable(tmp_path):
    from microgeo.bench import synthesis as bench
    from microgeo.bench._ebsynth import find_ebsynth

    with pytest.raises(ValueError, match="no executable at .*nowhere"):
        find_ebsynth(tmp_path / "nowhere")
    plain = tmp_path / "ebsynth"
    plain.write_text("not a program")
    with pytest.raises(ValueError, match="is not an executable file"):
        find_ebsynth(plain)
    # The bench checks it before any long part runs.
    with pytest.raises(ValueError, match="--ebsynth"):
        bench.run(argparse.Namespace(quick=True, only="fine-scan", ebsynth=str(plain)))


def test_ebsynth_wrapper_adds_the_returned_band_to_the_scans_low_band(tmp_path):
    """The wrapper's plumbing with a stand-in that returns its target guide as the output (what
    Ebsynth would give with a style equal to its guide): the result is then B upsampled, G B
    plus B's own band, within the 8-bit interface's half level; the style's split is the one
    microgeo synthesized (restored for the given recording) and is stated in the info."""
    import numpy as np
    from scipy.ndimage import gaussian_filter

    from microgeo.bench._ebsynth import run_baseline
    from services.resampling import resample

    fake = tmp_path / "ebsynth"
    fake.write_text(
        "#!/bin/sh\n"
        'while [ $# -gt 0 ]; do case "$1" in -guide) t="$3"; shift 3;; -output) o="$2"; shift 2;;'
        " *) shift;; esac; done\n"
        'cp "$t" "$o"\n'
    )
    fake.chmod(0o755)
    rng = np.random.default_rng(8)
    ex = gaussian_filter(rng.standard_normal((128, 128)), 2.0).astype(np.float32)
    b = gaussian_filter(rng.standard_normal((32, 32)), 1.0).astype(np.float32)
    out, info = run_baseline(
        ex,
        b,
        exemplar_pitch_um=7.0,
        b_pitch_um=28.0,
        cutoff_um=106.0,
        executable=fake,
        recording_pitch_um=28.0,
    )
    up = resample(b, src_pitch=28.0, dst_pitch=7.0, dst_box=(0, 128, 0, 128))
    assert out.shape == (128, 128) and info["recording_pitch_um"] == 28.0
    # within half a level wherever B's band fits the 8 bits (4.5 exemplar-band sigma)
    inside = np.abs(out - up) <= 0.5 * info["scale_um_per_level"] + 1e-4
    assert inside.mean() > 0.99, inside.mean()


def test_ebsynth_band_encoding_round_trips_within_half_a_level():
    import numpy as np

    from microgeo.bench._ebsynth import EBSYNTH_LEVELS, decode_band, encode_band

    band = np.random.default_rng(3).normal(0.0, 2.0, (64, 64)).astype(np.float32)
    scale = EBSYNTH_LEVELS * float(band.std())
    levels = encode_band(band, scale)
    assert levels.dtype == np.uint8
    err = decode_band(levels, scale) - band
    inside = np.abs(band) < 127 * scale
    assert np.abs(err[inside]).max() <= 0.5 * scale + 1e-6
    assert inside.mean() > 0.999  # 4.5 sigma fit the 8 bits
    assert levels[~inside].size == 0 or set(np.unique(levels[~inside])) <= {0, 255}


def _height_exr(tmp_path, h):
    """A 16K-output-like height map at 10 um as the bench reads it."""
    import numpy as np

    from services.imageio import write_exr

    return write_exr(
        tmp_path / "d.exr",
        h.astype(np.float32),
        kind="displacement",
        pixel_size_um=10.0,
        units="um",
    )


def test_region_axis_energy_reads_each_regions_centre_crop(tmp_path):
    """The face-from-the-reconstruction part's measure: isotropic skin-like texture reads about
    0.111 (the isotropic share), axis-aligned steps far more, each region on its own crop."""
    import numpy as np
    from scipy.ndimage import gaussian_filter

    from microgeo.bench.synthesis import _region_axis_energy

    labels = np.zeros((128, 128), np.uint8)
    labels[8:60, 8:120] = 1  # forehead: isotropic
    labels[68:120, 8:120] = 5  # chin: vertical steps
    rng = np.random.default_rng(4)
    h = gaussian_filter(rng.standard_normal((512, 512)), 2.0)
    h[272:, :] += np.repeat(np.floor(np.arange(512) / 24.0), 1)[None, :] * h.std()
    path = _height_exr(tmp_path, h)
    ax = _region_axis_energy(path, labels, 4)
    assert set(ax) == {"forehead", "chin"}
    assert 0.09 < ax["forehead"]["texture"] < 0.135, ax
    assert ax["chin"]["texture"] > 0.18, ax  # well above the goal (0.122)
    assert ax["forehead"]["surface"] == ax["forehead"]["texture"]  # square texels: the same


def test_region_axis_energy_per_surface_length_reads_isotropic_skin_on_stretched_texels(
    tmp_path,
):
    """Skin laid on texels 1.6 times longer along x than y on the surface (as the synthesis
    lays it, compressed by 1.6 along x in texture pixels) reads far above 0.111 in texture
    pixels and about 0.111 per surface length; axis-aligned steps read high in both."""
    import numpy as np
    from scipy.ndimage import gaussian_filter

    from microgeo.bench.synthesis import _region_axis_energy

    labels = np.zeros((128, 128), np.uint8)
    labels[8:60, 8:120] = 1  # forehead: isotropic skin on stretched texels
    labels[68:120, 8:120] = 5  # chin: the same with vertical steps
    rng = np.random.default_rng(5)
    iso = gaussian_filter(rng.standard_normal((512, 820)), 3.0)
    h = np.stack([np.interp(np.arange(512) * 1.6, np.arange(820), r) for r in iso])
    h[272:, :] += np.floor(np.arange(512) / 24.0)[None, :] * h.std()
    path = _height_exr(tmp_path, h)
    ax = _region_axis_energy(path, labels, 4, {"forehead": 1.6, "chin": 1.6})
    assert ax["forehead"]["aspect"] == 1.6
    f = ax["forehead"]
    assert f["texture"] > 0.128 and f["texture"] > f["surface"] + 0.015, ax  # the aspect
    assert 0.095 < ax["forehead"]["surface"] < 0.125, ax
    assert ax["chin"]["surface"] > 0.18 and ax["chin"]["texture"] > 0.18, ax


def test_region_axis_energy_splits_the_scans_part_from_the_synthesized_one(tmp_path):
    """With the scan given, each crop is also read as B's low band at the output pitch (what
    the synthesis adds from the scan) and the rest: terraces in B show in the scan's part,
    isotropic detail added on top in the synthesized part."""
    import numpy as np
    from scipy.ndimage import gaussian_filter

    from microgeo.bench.synthesis import _region_axis_energy
    from services.synthesis.analogies import scan_lowpass_up

    labels = np.zeros((128, 128), np.uint8)
    labels[8:120, 8:120] = 5  # chin
    b = np.floor(np.arange(128) / 6.0)[None, :].repeat(128, 0).astype(np.float32) * 10.0
    low = scan_lowpass_up(b, 40.0, 60.0, 10.0, (0, 512, 0, 512))
    rng = np.random.default_rng(7)
    iso = gaussian_filter(rng.standard_normal((512, 512)), 2.0)
    h = low + iso / iso.std() * np.diff(low, axis=1).std() * 4.0
    path = _height_exr(tmp_path, h)
    ax = _region_axis_energy(path, labels, 4, scan=(b, 40.0, 60.0))["chin"]
    assert ax["scan_part"]["texture"] > 0.5, ax  # the terraces
    assert 0.09 < ax["synthesized_part"]["texture"] < 0.135, ax  # the isotropic rest
    assert ax["synthesized_part"]["texture"] < ax["texture"] < ax["scan_part"]["texture"], ax


def test_exemplar_axis_energy_on_the_texels(tmp_path):
    """The reference: an isotropic exemplar at 7 um read at a 10 um output pitch on texels of
    aspect 1.5 is isotropic per surface length and not in texture pixels."""
    import numpy as np
    from scipy.ndimage import gaussian_filter

    from microgeo.bench.synthesis import _exemplar_axis_energy
    from services.imageio import write_exr

    rng = np.random.default_rng(6)
    ex = gaussian_filter(rng.standard_normal((900, 900)), 4.0).astype(np.float32)
    write_exr(
        tmp_path / "cheeks" / "displacement.exr",
        ex,
        kind="displacement",
        pixel_size_um=7.0,
        units="um",
    )
    ref = _exemplar_axis_energy({"cheeks": tmp_path / "cheeks"}, {"cheeks": 1.5}, 10.0)
    assert 0.095 < ref["cheeks"]["surface"] < 0.125, ref
    assert ref["cheeks"]["texture"] > 0.128, ref
    assert 0.095 < ref["cheeks"]["whole"]["surface"] < 0.125, ref
