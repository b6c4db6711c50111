"""The real scan through scan ingestion (issue 17): Lee Perry-Smith from its GLB, tangent
normal map and 8-bit JPEG displacement, read in place from ../shared/data (skipped where it
is absent)."""

from __future__ import annotations

import numpy as np
import pytest

from microgeo.bench.scan import lps_figures
from services import scan as S
from services.metrics.axis_energy import ISOTROPIC_AXIS_ENERGY


@pytest.fixture(scope="module")
def figures():
    if S.lps_data_dir() is None:
        pytest.skip(
            "real data not available: ../shared/data/lee-perry-smith is absent "
            "(a clone outside the workplace; set MICROGEO_SHARED_DATA)"
        )
    return lps_figures(regions=(4,), roundtrip=False, landmark_regions=False)  # tests/test_landmarks.py


@pytest.mark.shared_data
def test_lps_integrated_normals_reproduce_the_displacement_band(figures):
    a = figures["integration"]
    assert a["corr"] > 0.93  # measured 0.949
    # The height scale fitted here agrees with services.scan's calibration (24.0 um a level).
    assert figures["height_scale_um"] == pytest.approx(S.DEFAULT_HEIGHT_SCALE_UM, rel=0.05)
    assert figures["pixel_size_um"]["displacement"] == pytest.approx(144.7, rel=0.01)
    # Its flat texels read code 127 (tilt -0.0039): each island's net slope is removed first
    # (measured: 8 islands, mean tilts -0.0056 in x, -0.0064 in y).
    ns = figures["net_slope_removed"]
    assert ns["islands"] == 8
    assert -0.009 < ns["x_tilt"] < -0.003 and -0.009 < ns["y_tilt"] < -0.003, ns
    # The map is OpenGL's convention, told from the curl of its slopes (measured 0.17; its
    # green flipped reads 6.0).
    g = figures["normal_green"]
    assert g["convention"] == "opengl" and g["from"] == "curl" and g["curl_ratio"] < 0.3, g


@pytest.mark.shared_data
def test_lps_quantization_is_8bit_jpeg(figures):
    q = figures["quantization"]
    assert q["quantized"] and q["step"] == 1.0 and q["jpeg_blocks"]
    assert q["block_ratio"] > 1.5  # measured 2.08
    assert q["step_um"] == pytest.approx(S.DEFAULT_HEIGHT_SCALE_UM, rel=0.05)


@pytest.mark.shared_data
def test_lps_cheek_reconstruction_removes_axis_aligned_steps(figures):
    cheek = figures["axis_energy"]["cheeks"]
    assert cheek["before"]["texture"] == pytest.approx(0.322, abs=0.02)  # issue 17's figure
    assert cheek["after"]["texture"] < 0.6 * cheek["before"]["texture"]
    assert cheek["after"]["surface"] <= 1.1 * ISOTROPIC_AXIS_ENERGY  # the goal, 0.122
    m = figures["mesostructure"]
    assert m["low_corr"] > 0.9999 and m["mid_corr"] > 0.9
    assert np.isfinite(m["low_rmse_um"]) and m["low_rmse_um"] < 5.0
