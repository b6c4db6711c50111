"""``services.deliverables``: ``.tx`` textures (OpenImageIO make_texture) beside the EXR maps:
tiled, mip-mapped to 1x1, tagged with their colour space, reproducible bytes."""

from __future__ import annotations

import hashlib

import numpy as np
import pytest

from services import imageio
from services.deliverables import make_tx, write_deliverables


def mip_levels(path):
    """[(width, height, tile_w, tile_h)] per mip level, the top level's attributes, its pixels."""
    import OpenImageIO as oiio

    inp = oiio.ImageInput.open(str(path))
    assert inp is not None, oiio.geterror()
    try:
        levels = []
        while inp.seek_subimage(0, len(levels)):
            s = inp.spec()
            levels.append((s.width, s.height, s.tile_width, s.tile_height))
        inp.seek_subimage(0, 0)
        s = inp.spec()
        attrs = {"oiio:ColorSpace": s.get_string_attribute("oiio:ColorSpace"),
                 "microgeo:kind": s.get_string_attribute("microgeo:kind"),
                 "microgeo:pixel_size_um": s.getattribute("microgeo:pixel_size_um"),
                 "tile": (s.tile_width, s.tile_height), "format": inp.format_name()}
        pixels = inp.read_image(0, 0, 0, s.nchannels, "float")
    finally:
        inp.close()
    return levels, attrs, pixels


@pytest.mark.parametrize("shape", [(100, 64), (128, 128, 3)])
def test_make_tx_levels_tags_and_bytes(tmp_path, shape):
    a = np.random.default_rng(0).random(shape).astype(np.float32)
    kind = "specular_albedo" if len(shape) == 2 else "normal"
    src = imageio.write_exr(tmp_path / "m.exr", a, kind=kind, pixel_size_um=7.0)
    make_tx(src, tmp_path / "a.tx", colorspace="lin_ap1_scene")
    make_tx(src, tmp_path / "b.tx", colorspace="lin_ap1_scene")
    levels, attrs, top = mip_levels(tmp_path / "a.tx")
    h, w = shape[:2]
    want, (lw, lh) = [], (w, h)
    while True:
        want.append((lw, lh, 64, 64))
        if (lw, lh) == (1, 1):
            break
        lw, lh = max(lw // 2, 1), max(lh // 2, 1)
    assert levels == want
    assert attrs["oiio:ColorSpace"] == "lin_ap1_scene" and attrs["format"] == "openexr"
    assert attrs["microgeo:kind"] == kind and attrs["microgeo:pixel_size_um"] == 7.0
    assert np.array_equal(top.reshape(a.shape), a)  # level 0 is the map itself
    digest = [hashlib.sha256((tmp_path / n).read_bytes()).hexdigest() for n in ("a.tx", "b.tx")]
    assert digest[0] == digest[1]  # same map, same bytes (content addresses stay put)
    assert not list(tmp_path.glob(".*.part"))


def test_write_deliverables_only_when_asked(tmp_path):
    a = np.random.default_rng(1).random((64, 64)).astype(np.float32)
    imageio.write_exr(tmp_path / "displacement.exr", a, kind="displacement", pixel_size_um=7.0)
    imageio.write_exr(tmp_path / "specular_albedo.exr", a, kind="specular_albedo",
                      pixel_size_um=7.0)
    assert write_deliverables(tmp_path, ["exr"]) == []
    made = write_deliverables(tmp_path, ["exr", "tx"], albedo_colorspace="lin_rec709_scene")
    assert sorted(p.name for p in made) == ["displacement.tx", "specular_albedo.tx"]
    assert mip_levels(tmp_path / "displacement.tx")[1]["oiio:ColorSpace"] == "data"
    assert mip_levels(tmp_path / "specular_albedo.tx")[1]["oiio:ColorSpace"] == "lin_rec709_scene"
    with pytest.raises(ValueError, match="deliverables: 'udim'"):
        write_deliverables(tmp_path, ["udim"])
    with pytest.raises(ValueError, match="albedo_colorspace"):
        write_deliverables(tmp_path, ["tx"], albedo_colorspace="srgb")
    with pytest.raises(ValueError, match="colorspace"):
        make_tx(tmp_path / "displacement.exr", tmp_path / "x.tx", colorspace="sRGB")
