"""Table 2's scale claim (issue 17 item 6; Graham et al. 2013): microgeometry rendered at the
16K pitch with the micro-scale lobes and viewed 4x coarser looks like a wider single lobe."""

from __future__ import annotations

import pytest

from services.render.scale_claim import TABLE1_LOBES, scale_claim


def test_scale_claim_forehead_coarse_view_is_a_wider_lobe():
    r = scale_claim(size=256, region="forehead")
    # at its own pitch the fit recovers the micro-scale lobes it was rendered with
    for got, want in zip(r["fine"]["two_lobe"]["lobes"], r["micro_lobes"]):
        assert got["m"] == pytest.approx(want["m"], rel=0.01)
        assert got["weight"] == pytest.approx(want["weight"], abs=0.01)
    m_fine, m_coarse = r["fine"]["single_lobe"]["m"], r["coarse"]["single_lobe"]["m"]
    assert 0.135 < m_fine < 0.15  # one lobe for 0.88 x 0.15 + 0.12 x 0.05
    assert 1.10 < r["widening"] < 1.30 and r["trend_holds"]
    assert r["coarse"]["pixel_size_um"] == 80.0 and r["coarse"]["shape"] == [64, 64]
    # the 4K view keeps a quarter of the RMS slope; the lost slope widens the lobe, but the
    # coarse lobe stays below sqrt(m^2 + s^2) of the broad lobe (the box average keeps the
    # sub-pixel highlights' energy, not a Gaussian convolution of the slopes)
    assert r["rms_slope"]["coarse"] < 0.3 * r["rms_slope"]["fine"]
    assert m_fine < m_coarse < r["predicted_coarse_lobes"][0]["m"]


@pytest.mark.parametrize("region", ["nose", "chin"])
def test_scale_claim_table1_regions_widen(region):
    r = scale_claim(size=128, region=region, lobes=TABLE1_LOBES[region])
    assert 1.10 < r["widening"] < 1.35, r["widening"]


def test_scale_claim_refuses_sides_not_multiple_of_the_factor():
    import numpy as np

    with pytest.raises(ValueError, match="multiples of 4"):
        scale_claim(np.zeros((66, 64), np.float32))
