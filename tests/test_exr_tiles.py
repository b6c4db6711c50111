"""Windowed reads and streamed tiled writes of EXR maps (services.exr_tiles)."""

from __future__ import annotations

import numpy as np
import pytest

from services import exr_tiles, imageio
from services.errors import ImageFileError


@pytest.fixture(scope="module")
def maps(tmp_path_factory):
    d = tmp_path_factory.mktemp("exr")
    rng = np.random.default_rng(0)
    a = rng.standard_normal((150, 210, 3)).astype(np.float32)
    scan = imageio.write_exr(d / "scan.exr", a, kind="normal", pixel_size_um=5.0, tiled=False)
    tiled = imageio.write_exr(d / "tiled.exr", a, kind="normal", pixel_size_um=5.0, tiled=True)
    return a, scan, tiled


@pytest.mark.parametrize("which", ["scan", "tiled"])
@pytest.mark.parametrize(
    "box", [(0, 150, 0, 210), (37, 101, 65, 199), (64, 65, 128, 129), (149, 150, 0, 3)]
)
def test_read_region_equals_slice(maps, which, box):
    a, scan, tiled = maps
    path = scan if which == "scan" else tiled
    y0, y1, x0, x1 = box
    r = exr_tiles.read_region(path, y0, y1, x0, x1)
    assert r.dtype == np.float32 and r.shape == (y1 - y0, x1 - x0, 3)
    np.testing.assert_array_equal(r, a[y0:y1, x0:x1])


@pytest.mark.parametrize("which", ["scan", "tiled"])
def test_read_region_channels_by_name_and_index(maps, which):
    a, scan, tiled = maps
    path = scan if which == "scan" else tiled
    g = exr_tiles.read_region(path, 10, 20, 30, 45, channels="G")
    assert g.shape == (10, 15)  # one channel: (h, w)
    np.testing.assert_array_equal(g, a[10:20, 30:45, 1])
    br = exr_tiles.read_region(path, 10, 20, 30, 45, channels=[2, "R"])
    np.testing.assert_array_equal(br, a[10:20, 30:45][:, :, [2, 0]])


def test_read_region_refuses_outside_and_unknown_channel(maps):
    _, scan, _ = maps
    with pytest.raises(ValueError, match="outside"):
        exr_tiles.read_region(scan, 0, 151, 0, 10)
    with pytest.raises(ValueError, match="not in"):
        exr_tiles.read_region(scan, 0, 1, 0, 1, channels="Z")
    with pytest.raises(ImageFileError, match="no such file"):
        exr_tiles.read_region(scan.with_name("missing.exr"), 0, 1, 0, 1)


def test_image_info_reads_header_and_metadata(maps):
    _, scan, tiled = maps
    info = exr_tiles.image_info(tiled)
    assert (info["width"], info["height"], info["nchannels"]) == (210, 150, 3)
    assert info["kind"] == "normal" and info["pixel_size_um"] == 5.0 and info["tiled"]
    assert info["channels"] == ("R", "G", "B")
    assert not exr_tiles.image_info(scan)["tiled"]


@pytest.mark.parametrize("nch", [1, 3])
@pytest.mark.parametrize("half", [False, True])
def test_tiled_writer_round_trip_blocks_in_any_order(tmp_path, nch, half):
    rng = np.random.default_rng(1)
    h, w = 200, 330
    a = rng.standard_normal((h, w, nch)).astype(np.float32)
    kind = "specular_albedo" if half else ("displacement" if nch == 1 else "normal")
    path = tmp_path / "w.exr"
    # Blocks of odd sizes (on the tile grid), written bottom-right first.
    blocks = [
        (y0, y1, x0, x1)
        for y0, y1 in ((128, 200), (0, 128))
        for x0, x1 in ((192, 330), (64, 192), (0, 64))
    ]
    with exr_tiles.TiledExrWriter(
        path, w, h, nch, kind=kind, pixel_size_um=15.0, units="um", source="t", half=half, tile=64
    ) as wr:
        for y0, y1, x0, x1 in blocks:
            blk = a[y0:y1, x0:x1]
            wr.write_block(y0, x0, blk[:, :, 0] if nch == 1 else blk)
        assert not path.exists()  # renamed into place only on close
    img = imageio.read_image(path)
    want = a[:, :, 0] if nch == 1 else a
    if half:
        np.testing.assert_allclose(img.pixels, want, rtol=1e-3, atol=1e-3)
    else:
        np.testing.assert_array_equal(img.pixels, want)
    assert img.kind == kind and img.pixel_size_um == 15.0 and img.source == "t"
    info = exr_tiles.image_info(path)
    assert (
        info["tiled"]
        and info["tile_width"] == 64
        and info["format"] == ("half" if half else "float")
    )


def test_tiled_writer_refuses_incomplete_misaligned_and_nan(tmp_path):
    path = tmp_path / "inc.exr"
    wr = exr_tiles.TiledExrWriter(path, 100, 100, 1, kind="displacement", pixel_size_um=1.0)
    with pytest.raises(ValueError, match="tile grid"):
        wr.write_block(10, 0, np.zeros((8, 8), np.float32))
    with pytest.raises(ValueError, match="NaN"):
        wr.write_block(0, 0, np.full((8, 8), np.nan, np.float32))
    wr.write_block(0, 0, np.zeros((64, 64), np.float32))
    with pytest.raises(ValueError, match="never written"):
        wr.close()
    assert not path.exists()
    assert not list(tmp_path.glob(".*"))  # no temporary file left behind
    with pytest.raises(ValueError, match="pixel_size_um"):
        exr_tiles.TiledExrWriter(path, 10, 10, 1, kind="displacement", pixel_size_um=None)


def test_tiled_writer_aborts_on_exception(tmp_path):
    path = tmp_path / "a.exr"
    with pytest.raises(RuntimeError), exr_tiles.TiledExrWriter(path, 64, 64, 1, kind="displacement",
                                                               pixel_size_um=1.0):
        raise RuntimeError("boom")
    assert not path.exists() and not list(tmp_path.glob(".*"))


def test_write_udim_numbers_and_pixels(tmp_path):
    rng = np.random.default_rng(2)
    a = rng.standard_normal((128, 192)).astype(np.float32)
    src = imageio.write_exr(
        tmp_path / "d.exr", a, kind="displacement", pixel_size_um=3.0, tiled=True
    )
    files = exr_tiles.write_udim(tmp_path / "udim" / "d.<UDIM>.exr", src, udim_size=64)
    names = sorted(p.name for p in files)
    assert names == [f"d.{n}.exr" for n in (1001, 1002, 1003, 1011, 1012, 1013)]
    # Row 0 is the top of UV space: the top-left tile is u = 0, v = 1 -> 1011.
    top_left = imageio.read_map(tmp_path / "udim" / "d.1011.exr", "displacement")
    np.testing.assert_array_equal(top_left.pixels, a[:64, :64])
    bottom_right = imageio.read_map(tmp_path / "udim" / "d.1003.exr", "displacement")
    np.testing.assert_array_equal(bottom_right.pixels, a[64:, 128:])
    assert exr_tiles.udim_number(9, 2) == 1030
    with pytest.raises(ValueError, match="whole number"):
        exr_tiles.write_udim(tmp_path / "x.<UDIM>.exr", src, udim_size=100)
