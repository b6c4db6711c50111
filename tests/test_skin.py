"""Procedural skin microstructure (services.skin) and face mesostructure (services.mesostructure)."""

from __future__ import annotations

import numpy as np
import pytest

from services.mesostructure import generate_face_mesostructure
from services.regions import REGION_LABELS
from services.skin import REGION_PARAMS, SkinParams, canonical_region, generate_skin

REGIONS = tuple(REGION_PARAMS)
PX = 7.0


@pytest.fixture(scope="module")
def patches() -> dict[str, np.ndarray]:
    return {r: generate_skin((384, 384), region=r, pixel_size_um=PX, seed=11) for r in REGIONS}


def _orientation_energy(h: np.ndarray) -> tuple[float, float]:
    """Mean squared slope along x (columns) and along y (rows) of the fine (high-pass) detail."""
    import cv2

    hp = h - cv2.GaussianBlur(h, (0, 0), 6.0)
    gy, gx = np.gradient(hp)
    return float(np.mean(gx * gx)), float(np.mean(gy * gy))


@pytest.mark.parametrize("shape", [(64, 64), (48, 80), 33])
@pytest.mark.parametrize("pixel_size_um", [3.5, 7.0, 14.0])
def test_generate_skin_shape_dtype(shape, pixel_size_um):
    h = generate_skin(shape, region="forehead", pixel_size_um=pixel_size_um, seed=0)
    expect = (shape, shape) if isinstance(shape, int) else shape
    assert h.shape == expect
    assert h.dtype == np.float32
    assert np.all(np.isfinite(h))
    assert abs(float(h.mean())) < 1e-3


@pytest.mark.parametrize("region", REGIONS)
def test_generate_skin_deterministic_per_seed(region):
    a = generate_skin((96, 96), region=region, seed=5)
    b = generate_skin((96, 96), region=region, seed=5)
    c = generate_skin((96, 96), region=region, seed=6)
    np.testing.assert_array_equal(a, b)
    assert not np.allclose(a, c)
    g = generate_skin((96, 96), region=region, seed=np.random.default_rng(5))
    assert g.shape == a.shape


def test_generate_skin_heights_plausible(patches):
    for region, h in patches.items():
        rms = float(h.std())
        assert 1.0 < rms < 8.0, region  # micrometres
        assert -60.0 < float(h.min()) < -5.0, region  # pores and furrows: depressions
        assert float(h.max()) < 20.0, region
        gy, gx = np.gradient(h, PX)
        slope = float(np.sqrt(np.mean(gx * gx + gy * gy)))
        assert 0.05 < slope < 0.4, region  # RMS slope: 3 to 20 degrees


def test_generate_skin_statistics_differ_by_region(patches):
    stats = {}
    for region, h in patches.items():
        gy, gx = np.gradient(h, PX)
        stats[region] = np.array([h.std(), np.sqrt(np.mean(gx * gx + gy * gy)), np.percentile(h, 0.5)])
    for i, a in enumerate(REGIONS):
        for b in REGIONS[i + 1:]:
            rel = np.abs(stats[a] - stats[b]) / np.abs(stats[a])
            assert rel.max() > 0.05, (a, b, stats[a], stats[b])


def _pore_fraction(h: np.ndarray) -> float:
    """Area fraction of wide, deep depressions: a grey closing with a disc of 90 um fills the
    narrow furrows and wrinkles but not the pores."""
    import cv2

    disc = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (13, 13))
    closed = cv2.morphologyEx(h - cv2.GaussianBlur(h, (0, 0), 40.0), cv2.MORPH_CLOSE, disc)
    return float(np.mean(closed < -5.0))


def test_generate_skin_pores_densest_on_nose(patches):
    pores = {r: _pore_fraction(h) for r, h in patches.items()}
    assert pores["nose"] == max(pores.values())
    assert pores["nose"] > 2 * pores["cheek"] > 0
    assert pores["temple"] == min(pores.values())


def test_generate_skin_wrinkle_direction():
    # Forehead lines run along x (horizontal): slopes across them (along y) dominate; the
    # chin's near-vertical lines the other way round.
    fx, fy = _orientation_energy(generate_skin((256, 256), region="forehead", seed=2))
    cx, cy = _orientation_energy(generate_skin((256, 256), region="chin", seed=2))
    assert fy > 1.2 * fx
    assert cx > 1.1 * cy


def test_generate_skin_pitch_invariant_statistics():
    # Lengths are micrometres: the same region at half the pitch has the same height statistics.
    a = generate_skin((256, 256), region="cheek", pixel_size_um=7.0, seed=1)
    b = generate_skin((512, 512), region="cheek", pixel_size_um=3.5, seed=1)
    assert abs(float(a.std()) - float(b.std())) / float(a.std()) < 0.25


def test_canonical_region_aliases():
    assert canonical_region("Cheeks") == "cheek"
    assert canonical_region("temples") == "temple"
    assert canonical_region("upper_eyelids") == "forehead"
    assert canonical_region("eyelid") == "forehead"


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"shape": (64, 64), "region": "elbow"}, "region"),
        ({"shape": (1, 64), "region": "nose"}, "shape"),
        ({"shape": "big", "region": "nose"}, "shape"),
        ({"shape": (64, 64), "region": "nose", "pixel_size_um": 0.0}, "pixel_size_um"),
        ({"shape": (64, 64), "region": "nose", "pixel_size_um": float("nan")}, "pixel_size_um"),
    ],
)
def test_generate_skin_bad_arguments(kwargs, match):
    shape = kwargs.pop("shape")
    with pytest.raises(ValueError, match=match):
        generate_skin(shape, **kwargs)


def test_generate_skin_custom_params():
    p = SkinParams(cell_size_um=300, furrow_depth_um=0.0, furrow_width_um=10, secondary_cell_size_um=150,
                   secondary_depth_um=0.0, anisotropy=1.0, wrinkle_angle_deg=0, wrinkle_depth_um=0.0,
                   wrinkle_spacing_um=100, wrinkle_spread_deg=10, pore_density_per_mm2=0.0,
                   pore_diameter_um=(80, 100), pore_depth_um=(5, 6), roughness_um=0.0, undulation_um=0.0)
    h = generate_skin((64, 64), region="forehead", params=p)
    assert float(np.abs(h).max()) < 1e-4  # every layer switched off: flat


def test_face_mesostructure_layout():
    d, m = generate_face_mesostructure((256, 256), pixel_size_um=60.0, seed=0)
    assert d.shape == m.shape == (256, 256)
    assert d.dtype == np.float32 and m.dtype == np.uint8
    assert set(np.unique(m)) == {0, *REGION_LABELS.values()}
    rows = {name: np.nonzero(m == label)[0].mean() for name, label in REGION_LABELS.items()}
    assert rows["forehead"] < rows["upper_eyelids"] < rows["nose"] < rows["chin"]
    cols = np.nonzero(m == REGION_LABELS["temples"])[1]
    assert cols.min() < 64 and cols.max() > 192  # one temple on each side
    assert 20.0 < float(d.std()) < 300.0  # micrometres
    assert np.all(np.isfinite(d))


def test_face_mesostructure_forehead_creases_horizontal():
    d, m = generate_face_mesostructure((512, 512), seed=1)
    gy, gx = np.gradient(d)
    fh = m == REGION_LABELS["forehead"]
    assert np.mean(gy[fh] ** 2) > 2 * np.mean(gx[fh] ** 2)


def test_face_mesostructure_deterministic():
    a = generate_face_mesostructure((128, 128), seed=3)
    b = generate_face_mesostructure((128, 128), seed=3)
    np.testing.assert_array_equal(a[0], b[0])
    np.testing.assert_array_equal(a[1], b[1])
    with pytest.raises(ValueError, match="shape"):
        generate_face_mesostructure((16, 16))
