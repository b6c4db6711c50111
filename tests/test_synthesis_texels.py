"""Exemplars put on a scan's texels (services.synthesis.texels): texels longer along x than
along y on the surface get an exemplar compressed along x, so the synthesized skin is isotropic
on the surface, not in texture pixels."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from services import exr_tiles, imageio
from services.errors import InvalidInput
from services.synthesis import face
from services.synthesis.texels import exemplar_pixels, texel_exemplar, validate_aspect

EX_PITCH, B_PITCH = 7.0, 28.0  # the output pitch (scale 4) is the exemplar's


def _isotropic(shape, seed, sigma=2.0):
    """White noise blurred by an isotropic Gaussian: no direction of its own."""
    rng = np.random.default_rng(seed)
    return cv2.GaussianBlur(rng.standard_normal(shape).astype(np.float32), (0, 0), sigma) * 10.0


def _surface_xy_energy(h, aspect, detail_sigma=4.0):
    """Gradient energy along x over that along y of the detail band, per unit of surface length
    (a texel step along x is ``aspect`` times longer on the surface)."""
    h = np.asarray(h, np.float64)
    d = h - cv2.GaussianBlur(h, (0, 0), detail_sigma)
    gx = np.diff(d, axis=1)[:-1] / aspect
    gy = np.diff(d, axis=0)[:, :-1]
    return float(np.mean(gx**2) / np.mean(gy**2))


def test_texel_exemplar_compresses_x_and_keeps_the_skin_isotropic_on_the_surface():
    ex = _isotropic((800, 1200), 1)
    assert _surface_xy_energy(ex, 1.0, 6.0) == pytest.approx(1.0, abs=0.03)
    disp, alb = texel_exemplar(ex, np.ones((800, 1200, 3), np.float32), 2.0)
    assert disp.shape == (round(800 * 2**0.5), round(1200 / 2**0.5)) and alb.shape == disp.shape + (3,)
    # In texture pixels it is anisotropic now (4 x: the x axis compressed by sqrt 2, y stretched
    # by it); per surface length on texels of aspect 2, isotropic again.
    assert _surface_xy_energy(disp, 1.0, 6.0) == pytest.approx(4.0, rel=0.05)
    assert _surface_xy_energy(disp, 2.0, 6.0) == pytest.approx(1.0, abs=0.05)
    same, none = texel_exemplar(ex, None, 1.0)
    assert same is ex and none is None


def test_aspects_outside_the_range_are_named():
    for bad in (0.1, 5.0, float("nan"), "wide"):
        with pytest.raises(ValueError, match="texel_aspect"):
            validate_aspect(bad)
    assert validate_aspect("1.5") == 1.5


def test_exemplar_pixels_map_the_resampled_grid_back():
    shape, tshape = (400, 600), (566, 424)
    xy = np.array([[-0.5, -0.5], [423.5, 565.5], [-1.0, -1.0], [211.5, 282.5]], np.float32)
    back = exemplar_pixels(xy, 2.0, shape, tshape)
    np.testing.assert_allclose(back[0], [-0.5, -0.5], atol=1e-4)  # the corners' edges
    np.testing.assert_allclose(back[1], [599.5, 399.5], atol=1e-3)
    np.testing.assert_array_equal(back[2], [-1.0, -1.0])  # outside stays outside
    np.testing.assert_allclose(back[3], [299.5, 199.5], atol=1e-3)  # the centre


@pytest.fixture(scope="module")
def scan(tmp_path_factory):
    d = tmp_path_factory.mktemp("texels")
    meso = imageio.write_exr(d / "meso.exr", np.zeros((48, 48), np.float32), kind="displacement",
                             pixel_size_um=B_PITCH, units="um")
    mask = np.zeros((48, 48), np.uint8)
    mask[4:44, 4:44] = 4
    mask_png = imageio.write_mask_png(d / "mask.png", mask)
    ex = imageio.write_exr(d / "cheek.exr", _isotropic((400, 400), 2, sigma=3.0),
                           kind="displacement", pixel_size_um=EX_PITCH, units="um")
    return d, meso, mask_png, ex


def test_face_synthesis_on_texels_of_aspect_2_is_isotropic_on_the_surface(scan):
    """A flat scan, alpha 1 (the exemplar alone), texels twice as long along x: with square
    texels the synthesized band is stretched along x on the surface (x / y gradient energy per
    surface length about 1/4), on the texels about 1."""
    d, meso, mask_png, ex = scan
    got = {}
    for name, aspect in (("square", None), ("texels", {"cheeks": 2.0})):
        out = d / name
        rep = face.synthesize_face(meso, mask_png, {"cheeks": ex}, out_dir=out, tile=128, alpha=1.0,
                                   seed=3, texel_aspect=aspect, cutoff_um=200.0)
        h = exr_tiles.read_region(out / "displacement.exr", 40, 152, 40, 152)
        got[name] = _surface_xy_energy(h, 2.0)
        src = exr_tiles.read_region(out / "source_map.exr", 40, 152, 40, 152)
        # the source map is in the exemplar's own pixels, texels or not
        assert src[..., 0].max() < 400 and src[..., 1].max() < 400 and src.min() >= -0.5
        assert rep["exemplars"]["cheeks"]["texel_aspect"] == (aspect or {}).get("cheeks", 1.0)
        # the amplitude is the exemplar's either way (the report compares with the exemplar on
        # the same texels)
        assert 0.9 < rep["regions"]["cheeks"]["microstructure"]["hp_std_ratio"] < 1.1
    assert got["square"] < 0.4  # 0.22 measured
    assert 0.75 < got["texels"] < 1.35  # 1.07


def test_a_bad_aspect_fails_the_inputs_naming_the_region(scan):
    _, meso, mask_png, ex = scan
    with pytest.raises(InvalidInput, match=r"texel_aspect\.cheeks: 9\.0 is outside"):
        face.validate_inputs(meso, mask_png, {"cheeks": ex}, texel_aspect={"cheeks": 9.0})


def test_the_queue_plan_takes_the_job_params_aspect(scan, tmp_path):
    """A synthesis job's params carry ``texel_aspect`` (the API puts the scan's there): the
    plan the workers share prepares the exemplar on those texels."""
    from services.synthesis import jobs
    from services.synthesis.face.plan import load_plan

    _, meso, mask_png, ex = scan
    jobs.prepare({"displacement": meso, "mask": mask_png}, {"cheeks": ex}, tmp_path / "plan",
                 params={"texel_aspect": {"cheeks": 1.5}, "tile": 256})
    info = load_plan(tmp_path / "plan")["exemplars"]["cheeks"]
    assert info["texel_aspect"] == 1.5
    assert info["texel_shape"] == [round(400 * 1.5**0.5), round(400 / 1.5**0.5)]


def test_a_borrowed_exemplar_is_prepared_again_for_the_borrowers_texels(tmp_path):
    """The upper eyelids take the forehead's exemplar; with texels of their own shape they get
    it prepared under their own name, at their aspect."""
    meso = np.zeros((48, 48), np.float32)
    mask = np.zeros((48, 48), np.uint8)
    mask[2:20, 4:44], mask[24:46, 8:40] = 1, 6
    ex = imageio.write_exr(tmp_path / "f.exr", _isotropic((400, 400), 4, sigma=3.0),
                           kind="displacement", pixel_size_um=EX_PITCH, units="um")
    same = face.validate_inputs(meso, mask, {"forehead": ex}, meso_pitch_um=B_PITCH)
    assert same.labels == {1: "forehead", 6: "forehead"} and same.texel_aspect == {}
    # a region left out has square texels: the eyelids then differ from the forehead's 1.4
    square = face.validate_inputs(meso, mask, {"forehead": ex}, meso_pitch_um=B_PITCH,
                                  texel_aspect={"forehead": 1.4})
    assert square.labels == {1: "forehead", 6: "upper_eyelids"}
    assert square.texel_aspect == {"forehead": 1.4}
    own = face.validate_inputs(meso, mask, {"forehead": ex}, meso_pitch_um=B_PITCH,
                               texel_aspect={"forehead": 1.4, "upper_eyelids": 0.56})
    assert own.labels == {1: "forehead", 6: "upper_eyelids"}
    assert own.texel_aspect == {"forehead": 1.4, "upper_eyelids": 0.56}
    assert own.exemplars["upper_eyelids"] is own.exemplars["forehead"]
    rep = face.synthesize_face(meso, mask, {"forehead": ex}, meso_pitch_um=B_PITCH, tile=128,
                               out_dir=tmp_path / "out", cutoff_um=200.0,
                               texel_aspect={"forehead": 1.4, "upper_eyelids": 0.56})
    got = {k: v["texel_aspect"] for k, v in rep["exemplars"].items()}
    assert got == {"forehead": 1.4, "upper_eyelids": 0.56}
    assert rep["regions"]["upper_eyelids"]["exemplar"] == "upper_eyelids"
