"""EXR/PNG I/O through OpenImageIO: round trips, metadata, and refusals that name the file."""

from __future__ import annotations

import numpy as np
import OpenImageIO as oiio
import pytest

from services import imageio
from services.errors import ImageFileError
from tests.conftest import png_bomb


@pytest.mark.parametrize("shape", [(17, 31), (17, 31, 3)])
@pytest.mark.parametrize("compression", ["zip", "piz"])
def test_write_exr_round_trip_float32_exact(tmp_path, shape, compression):
    rng = np.random.default_rng(0)
    a = rng.normal(size=shape).astype(np.float32)
    kind = "displacement" if len(shape) == 2 else "normal"
    p = imageio.write_exr(tmp_path / "a.exr", a, kind=kind, pixel_size_um=7.0, units="um",
                          source="test", compression=compression)
    img = imageio.read_map(p, kind)
    assert img.pixels.dtype == np.float32
    assert img.pixels.shape == shape  # not transposed, 2-D stays 2-D
    np.testing.assert_array_equal(img.pixels, a)
    assert img.pixel_size_um == 7.0 and img.units == "um" and img.source == "test" and img.kind == kind


def test_write_exr_half_albedo_and_tiling_above_4k_threshold(tmp_path):
    a = np.linspace(0, 1, 8 * 9 * 3, dtype=np.float32).reshape(8, 9, 3)
    p = imageio.write_exr(tmp_path / "s.exr", a, kind="specular_albedo", pixel_size_um=7.0, half=True, tiled=True)
    inp = oiio.ImageInput.open(str(p))
    spec = inp.spec()
    inp.close()
    assert spec.format == oiio.HALF and spec.tile_width == 64
    img = imageio.read_image(p)
    np.testing.assert_allclose(img.pixels, a, atol=1e-3)


def test_write_exr_refuses_lossy_and_nan_and_missing_pitch(tmp_path):
    a = np.zeros((4, 4), np.float32)
    with pytest.raises(ValueError, match="lossless"):
        imageio.write_exr(tmp_path / "a.exr", a, kind="displacement", pixel_size_um=7, compression="dwaa")
    with pytest.raises(ValueError, match="pixel_size_um"):
        imageio.write_exr(tmp_path / "a.exr", a, kind="displacement", pixel_size_um=None)
    a[1, 1] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        imageio.write_exr(tmp_path / "a.exr", a, kind="displacement", pixel_size_um=7)
    assert not list(tmp_path.iterdir())  # nothing half-written


def test_read_refuses_bad_files_naming_file_and_problem(tmp_path):
    not_img = tmp_path / "notes.exr"
    not_img.write_text("hello")
    with pytest.raises(ImageFileError, match="notes.exr.*not a readable image"):
        imageio.read_image(not_img)
    good = imageio.write_exr(tmp_path / "g.exr", np.ones((64, 64), np.float32), kind="displacement", pixel_size_um=7)
    data = good.read_bytes()
    trunc = tmp_path / "trunc.exr"
    trunc.write_bytes(data[: len(data) // 2])
    with pytest.raises(ImageFileError, match="trunc.exr"):
        imageio.read_image(trunc)
    with pytest.raises(ImageFileError, match="has 1 channels, expected 3"):
        imageio.read_image(good, channels=3)
    nopitch = imageio.write_exr(tmp_path / "r.exr", np.ones((4, 4), np.float32), kind="render", pixel_size_um=None)
    with pytest.raises(ImageFileError, match="pixel pitch missing"):
        imageio.read_map(nopitch, "render", channels=1)
    nan = tmp_path / "nan.exr"
    spec = oiio.ImageSpec(4, 4, 1, oiio.FLOAT)
    out = oiio.ImageOutput.create(str(nan))
    out.open(str(nan), spec)
    px = np.ones((4, 4, 1), np.float32)
    px[0, 0, 0] = np.inf
    out.write_image(px)
    out.close()
    with pytest.raises(ImageFileError, match="NaN or Inf"):
        imageio.read_image(nan)
    with pytest.raises(ImageFileError, match="is a displacement map, expected normal"):
        imageio.read_image(good, kind="normal")
    with pytest.raises(ImageFileError, match="no such file"):
        imageio.read_image(tmp_path / "missing.exr")


@pytest.mark.parametrize("bits", [8, 16])
def test_png_round_trip(tmp_path, bits):
    a = np.linspace(0, 1, 5 * 6 * 3, dtype=np.float32).reshape(5, 6, 3)
    p = imageio.write_png(tmp_path / "p.png", a, bits=bits)
    img = imageio.read_image(p)
    np.testing.assert_allclose(img.pixels, a, atol=1.0 / (2**bits - 1))


def test_mask_png_labels_exact(tmp_path):
    labels = np.arange(7, dtype=np.uint8).repeat(3).reshape(3, 7)
    p = imageio.write_mask_png(tmp_path / "m.png", labels)
    np.testing.assert_array_equal(imageio.read_mask_png(p), labels)


def test_srgb_encode_matches_standard_points():
    x = np.array([0.0, 0.0031308, 0.18, 1.0], np.float32)
    np.testing.assert_allclose(imageio.srgb_encode(x), [0.0, 0.04045, 0.4614, 1.0], atol=2e-4)


def test_read_refuses_oversized_image_from_its_header(tmp_path):
    """A 20000^2 mask of 0.4 MB is refused before a pixel is decoded (issue 12: it took the API
    from 216 MB to 4.9 GB), with the file, its size and the limit in the message."""
    from tests.conftest import run_measuring_peak

    bomb = tmp_path / "mask.png"
    png_bomb(bomb, 20000, 20000)
    assert bomb.stat().st_size < 1_000_000
    with pytest.raises(ImageFileError, match=r"mask\.png.*20000 x 20000 pixels, above the limit of 268435456"):
        imageio.read_mask_png(bomb)
    # The memory it costs, in a fresh process (this process's peak may be above a decode already).
    code = ("import sys\nfrom services import imageio\nfrom services.errors import ImageFileError\n"
            "try:\n    imageio.read_mask_png(sys.argv[1])\nexcept ImageFileError:\n    pass\n")
    _, peak_mib = run_measuring_peak(code, str(bomb))
    assert peak_mib < 300, f"peak memory {peak_mib} MiB: the 400 MB mask was decoded"
    small = imageio.write_exr(tmp_path / "s.exr", np.zeros((64, 64), np.float32), kind="displacement",
                              pixel_size_um=7.0)
    with pytest.raises(ImageFileError, match=r"64 x 64 pixels, above the limit of 4000"):
        imageio.read_image(small, max_pixels=4000)
    assert imageio.read_image(small, max_pixels=4096).pixels.shape == (64, 64)


def test_maps_are_byte_reproducible_and_world_readable(tmp_path):
    """The same pixels give the same bytes (fixed capDate, sorted extra attributes), whole-image
    and tiled writers alike, at mode 0644."""
    import hashlib
    import stat
    import time

    from services import exr_tiles

    px = np.random.default_rng(0).normal(size=(130, 70)).astype(np.float32)

    def tiled(path):
        with exr_tiles.TiledExrWriter(path, 70, 130, 1, kind="displacement", pixel_size_um=7.0, tile=64,
                                      extra={"b": 1, "a": "x"}) as w:
            for y in range(0, 130, 64):
                w.write_block(y, 0, px[y:y + 64])
        return path

    for write in (tiled, lambda p: imageio.write_exr(p, px, kind="displacement", pixel_size_um=7.0,
                                                      extra={"b": 1, "a": "x"})):
        a = write(tmp_path / "a.exr")
        time.sleep(1.1)  # a clock stamped into the header would differ now
        b = write(tmp_path / "b.exr")
        assert hashlib.sha256(a.read_bytes()).digest() == hashlib.sha256(b.read_bytes()).digest()
        assert stat.S_IMODE(a.stat().st_mode) == 0o644
        a.unlink()
        b.unlink()


def test_maps_carry_their_colour_space(tmp_path):
    """Albedo maps are tagged scene-linear Rec.709 and data maps as data (``oiio:ColorSpace``),
    read back from the file; a caller may tag ACEScg instead."""
    import OpenImageIO as oiio

    from services.imageio import write_exr

    def tag(path):
        inp = oiio.ImageInput.open(str(path))
        try:
            return inp.spec().getattribute("oiio:ColorSpace")
        finally:
            inp.close()

    px = np.full((8, 8), 0.5, np.float32)
    rgb = np.full((8, 8, 3), 0.5, np.float32)
    assert tag(write_exr(tmp_path / "s.exr", px, kind="specular_albedo", pixel_size_um=7.0)) == "lin_rec709_scene"
    assert tag(write_exr(tmp_path / "d.exr", rgb, kind="diffuse_albedo", pixel_size_um=7.0)) == "lin_rec709_scene"
    assert tag(write_exr(tmp_path / "h.exr", px, kind="displacement", pixel_size_um=7.0, units="um")) == "data"
    assert tag(write_exr(tmp_path / "n.exr", rgb, kind="normal", pixel_size_um=7.0)) == "data"
    aces = write_exr(tmp_path / "a.exr", rgb, kind="diffuse_albedo", pixel_size_um=7.0,
                     extra={"oiio:ColorSpace": "lin_ap1_scene"})
    assert tag(aces) == "lin_ap1_scene"
