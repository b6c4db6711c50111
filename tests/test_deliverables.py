"""``services.deliverables``: ``.tx`` textures (OpenImageIO make_texture) beside the EXR maps:
tiled, mip-mapped to 1x1, tagged with their colour space, reproducible bytes."""

from __future__ import annotations

import hashlib

import numpy as np
import pytest

from services import imageio
from services.deliverables import make_tx, udim_tile_size, write_deliverables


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
    with pytest.raises(ValueError, match="deliverables: 'zip'"):
        write_deliverables(tmp_path, ["zip"])
    with pytest.raises(ValueError, match="albedo_colorspace"):
        write_deliverables(tmp_path, ["tx"], albedo_colorspace="srgb")
    with pytest.raises(ValueError, match="colorspace"):
        make_tx(tmp_path / "displacement.exr", tmp_path / "x.tx", colorspace="sRGB")


def test_udim_tiles_with_their_tx(tmp_path):
    a = np.random.default_rng(2).random((128, 192)).astype(np.float32)
    imageio.write_exr(tmp_path / "displacement.exr", a, kind="displacement", pixel_size_um=7.0)
    made = write_deliverables(tmp_path, ["udim", "tx"], udim_size=64)
    names = sorted(p.relative_to(tmp_path).as_posix() for p in made)
    tiles = [f"udim/displacement.{n}" for n in (1001, 1002, 1003, 1011, 1012, 1013)]
    assert names == sorted(["displacement.tx", *(t + ".exr" for t in tiles),
                            *(t + ".tx" for t in tiles)])
    # Row 0 of the image is the top of UV space: tile 1011 (u 0, v 1) is its top-left corner.
    top_left = imageio.read_image(tmp_path / "udim" / "displacement.1011.exr").pixels
    assert np.array_equal(top_left, a[:64, :64])
    levels, attrs, _ = mip_levels(tmp_path / "udim" / "displacement.1013.tx")
    assert levels[0][:2] == (64, 64) and len(levels) == 7 and attrs["oiio:ColorSpace"] == "data"


def test_udim_tile_size_rules():
    assert udim_tile_size(16384, 16384) == 4096 and udim_tile_size(4096, 4096) == 1024
    assert udim_tile_size(128, 64, 64) == 64
    with pytest.raises(ValueError, match="not a whole number"):
        udim_tile_size(128, 128)
    with pytest.raises(ValueError, match="10 tiles"):
        udim_tile_size(64 * 11, 64, 64)


def test_synthesis_request_checks_udim_size(client, tokens, tmp_path):
    from services.exemplar_import import import_exemplar
    from tests.api_fixtures import assert_problem, bearer
    from tests.test_client_remote import exemplar_folder, scan_files

    d, m = scan_files(tmp_path)  # 64^2
    with open(d, "rb") as fd, open(m, "rb") as fm:
        scan = client.post("/v1/scans", files={"displacement": fd, "mask": fm},
                           data={"name": "u"}, headers=bearer(tokens["staff"])).json()
    ex = import_exemplar(exemplar_folder(tmp_path, size=64), region="forehead")
    req = {"scan_id": scan["id"], "exemplars": {"forehead": ex["id"]}, "scale": 2,
           "deliverables": ["exr", "udim"]}
    h = bearer(tokens["staff"])
    body = assert_problem(client.post("/v1/synthesis", json=req, headers=h), 422,
                          contains="not a whole number of 1024-pixel UDIM tiles")
    assert body["errors"][0]["field"] == "udim_size"
    assert_problem(client.post("/v1/synthesis", json={**req, "udim_size": 96}, headers=h), 422)
    r = client.post("/v1/synthesis", json={**req, "udim_size": 64}, headers=h)
    assert r.status_code == 202, r.text
    p = r.json()["params"]
    assert p["deliverables"] == ["exr", "udim"] and p["udim_size"] == 64
