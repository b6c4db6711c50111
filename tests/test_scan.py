"""The Lee Perry-Smith scan (services/scan.py): region mask, mesh pitch, displacement scale.

Tests marked ``shared_data`` read ../shared/data/lee-perry-smith in place and skip where it
is absent; the region mask and the GLB reader are tested without it.
"""

from __future__ import annotations

import json
import struct
from pathlib import Path

import cv2
import numpy as np
import pytest

from services import scan as S
from services.errors import InvalidInput


@pytest.fixture
def lps_dir() -> Path:
    d = S.lps_data_dir()
    if d is None:
        pytest.skip(
            "real data not available: ../shared/data/lee-perry-smith is absent "
            "(a clone outside the workplace; set MICROGEO_SHARED_DATA)"
        )
    return d


# ------------------------------------------------------------------------------ region mask


@pytest.mark.parametrize("size", [256, 1024, 4096])
def test_region_mask_has_every_label_with_plausible_areas(size):
    m = S.region_mask((size, size))
    assert m.dtype == np.uint8 and m.shape == (size, size)
    frac = {k: float((m == k).mean()) for k in range(7)}
    # Fractions of the 4K texture (the face is a small part of a whole-head UV layout).
    expect = {
        1: (0.03, 0.06),
        2: (0.01, 0.03),
        3: (0.008, 0.02),
        4: (0.03, 0.07),
        5: (0.008, 0.025),
        6: (0.001, 0.006),
    }
    for label, (lo, hi) in expect.items():
        assert lo < frac[label] < hi, (S.LABEL_REGIONS[label], frac[label])
    assert frac[0] > 0.8


def test_region_mask_paired_regions_are_mirrored_and_laid_out():
    m = S.region_mask((1024, 1024))
    rows, cols = {}, {}
    for k in range(1, 7):
        r, c = np.nonzero(m == k)
        rows[k], cols[k] = r.mean(), c.mean()
        if k in (2, 4, 6):  # left and right parts have the same area
            left, right = (c < 512).sum(), (c >= 512).sum()
            assert abs(left - right) / (left + right) < 0.02
    # Row 0 at the top: forehead above the eyelids above the nose above the chin.
    assert rows[1] < rows[6] < rows[3] < rows[5]
    assert rows[1] < rows[2] < rows[4]
    assert abs(cols[3] - 512) < 8 and abs(cols[5] - 512) < 8 and abs(cols[1] - 512) < 8


def test_region_mask_rejects_bad_shape():
    with pytest.raises(ValueError, match="shape"):
        S.region_mask((0, 10))
    with pytest.raises(ValueError, match="shape"):
        S.region_mask("big")


def test_region_polygons_file_is_normalized():
    doc = json.loads((Path(S.__file__).parent / "data" / "lps_regions.json").read_text())
    assert {int(k) for k in doc["regions"]} == set(S.LABEL_REGIONS)
    for k, reg in doc["regions"].items():
        assert reg["name"] == S.LABEL_REGIONS[int(k)]
        for poly in reg["polygons"]:
            a = np.asarray(poly)
            assert a.shape[1] == 2 and a.shape[0] >= 3 and 0 <= a.min() and a.max() <= 1


# ------------------------------------------------------------------------------ GLB reader


def _write_glb(path: Path, positions, texcoords, indices, node=None) -> Path:
    pos = np.asarray(positions, np.float32).tobytes()
    uv = np.asarray(texcoords, np.float32).tobytes()
    idx = np.asarray(indices, np.uint16).tobytes()
    idx += b"\0" * (-len(idx) % 4)
    binary = idx + pos + uv
    n = len(positions)
    doc = {
        "asset": {"version": "2.0"},
        "buffers": [{"byteLength": len(binary)}],
        "bufferViews": [
            {"buffer": 0, "byteOffset": 0, "byteLength": len(idx)},
            {"buffer": 0, "byteOffset": len(idx), "byteLength": len(pos)},
            {"buffer": 0, "byteOffset": len(idx) + len(pos), "byteLength": len(uv)},
        ],
        "accessors": [
            {"bufferView": 0, "componentType": 5123, "count": len(indices) * 3, "type": "SCALAR"},
            {"bufferView": 1, "componentType": 5126, "count": n, "type": "VEC3"},
            {"bufferView": 2, "componentType": 5126, "count": n, "type": "VEC2"},
        ],
        "meshes": [
            {"primitives": [{"attributes": {"POSITION": 1, "TEXCOORD_0": 2}, "indices": 0}]}
        ],
        "nodes": [dict(node or {}, mesh=0)],
    }
    js = json.dumps(doc).encode()
    js += b" " * (-len(js) % 4)
    body = (
        struct.pack("<II", len(js), 0x4E4F534A)
        + js
        + struct.pack("<II", len(binary), 0x004E4942)
        + binary
    )
    path.write_bytes(struct.pack("<III", 0x46546C67, 2, 12 + len(body)) + body)
    return path


def test_read_glb_and_pitch_of_a_square(tmp_path):
    # A 2 x 2 unit square mapped onto the whole texture: 2 / 4096 units per texel.
    glb = _write_glb(
        tmp_path / "sq.glb",
        [[0, 0, 0], [2, 0, 0], [2, 2, 0], [0, 2, 0]],
        [[0, 0], [1, 0], [1, 1], [0, 1]],
        [[0, 1, 2], [0, 2, 3]],
    )
    mesh = S.read_glb(glb)
    assert mesh["positions"].shape == (4, 3) and mesh["indices"].shape == (2, 3)
    p = S.mesh_texel_pitch_um(glb, face_width_cm=17.0, width_from="bbox")
    assert p["units_per_texel"] == pytest.approx(2 / 4096)
    assert p["cm_per_unit"] == pytest.approx(8.5)
    assert p["pixel_size_um"] == pytest.approx(2 / 4096 * 8.5e4)
    assert p["uv_coverage"] == pytest.approx(1.0)
    # The node's scale is applied: twice the size, twice the pitch in units (same cm/unit
    # reading of a twice-as-wide box gives the same micrometres).
    glb2 = _write_glb(
        tmp_path / "sq2.glb",
        [[0, 0, 0], [2, 0, 0], [2, 2, 0], [0, 2, 0]],
        [[0, 0], [1, 0], [1, 1], [0, 1]],
        [[0, 1, 2], [0, 2, 3]],
        node={"scale": [2, 2, 2]},
    )
    p2 = S.mesh_texel_pitch_um(glb2, width_from="bbox")
    assert p2["units_per_texel"] == pytest.approx(4 / 4096)
    assert p2["pixel_size_um"] == pytest.approx(p["pixel_size_um"])
    # Region pitch of the mask's left half: the same square, half the area.
    mask = np.zeros((64, 64), np.uint8)
    mask[:, :32] = 4
    p3 = S.mesh_texel_pitch_um(glb, width_from="bbox", region_mask=mask)
    assert p3["regions"][4]["pixel_size_um"] == pytest.approx(p["pixel_size_um"], rel=1e-6)
    assert p3["regions"][4]["area_cm2"] == pytest.approx(0.5 * 4 * 8.5**2, rel=0.02)


def test_read_glb_rejects_other_files(tmp_path):
    bad = tmp_path / "x.glb"
    bad.write_bytes(b"not a gltf file at all")
    with pytest.raises(InvalidInput, match="GLB"):
        S.read_glb(bad)
    with pytest.raises(InvalidInput, match="no such|cannot read"):
        S.read_glb(tmp_path / "missing.glb")


# ------------------------------------------------------------------------------ locating data


def test_lps_data_dir_env_override(tmp_path, monkeypatch):
    monkeypatch.setenv("MICROGEO_SHARED_DATA", str(tmp_path))
    assert S.lps_data_dir() is None
    with pytest.raises(InvalidInput, match="not available"):
        S.load_lps_displacement()
    with pytest.raises(InvalidInput, match="not available"):
        S.load_lps_scan()


# ------------------------------------------------------------------------------ the real scan


@pytest.mark.shared_data
def test_mesh_texel_pitch_matches_provenance(lps_dir):
    p = S.mesh_texel_pitch_um(lps_dir / S.MESH_FILE)
    # PROVENANCE.md: about 0.0031 units per texel, 8.55 units wide, ~60 um across the bbox.
    assert p["units_per_texel"] == pytest.approx(0.0031, rel=0.1)
    assert p["bbox_units"][0] == pytest.approx(8.55, abs=0.01)
    assert p["pixel_size_um_by_width"]["bbox"] == pytest.approx(60.0, rel=0.1)
    # Ear to ear (the default): 3.61 units, so 17 cm gives 4.7 cm per unit and ~145 um.
    assert p["width_from"] == "ears"
    assert p["ears_width_units"] == pytest.approx(3.61, abs=0.05)
    assert p["pixel_size_um"] == pytest.approx(145.0, rel=0.05)
    assert S._EARS_WIDTH_UNITS == pytest.approx(p["ears_width_units"], abs=1e-3)


@pytest.mark.shared_data
def test_mesh_region_pitches_are_plausible(lps_dir):
    p = S.mesh_texel_pitch_um(lps_dir / S.MESH_FILE, region_mask=S.region_mask((1024, 1024)))
    for label in (1, 2, 3, 4, 5):
        reg = p["regions"][label]
        assert 90.0 < reg["pixel_size_um"] < 170.0, reg
    assert 80.0 < p["regions"][1]["area_cm2"] < 130.0  # forehead
    assert 20.0 < p["regions"][3]["area_cm2"] < 60.0  # nose


@pytest.mark.shared_data
def test_texture_orientation_nose_tip_in_nose_region(lps_dir):
    mesh = S.read_glb(lps_dir / S.MESH_FILE)
    tip = int(np.argmax(mesh["positions"][:, 2]))  # glTF assets face +z
    x, y = S._image_uv(mesh["texcoords"][tip : tip + 1])[0]
    m = S.region_mask((1024, 1024))
    assert m[int(y * 1024), int(x * 1024)] == 3


@pytest.mark.shared_data
def test_load_lps_displacement_scale_applied(lps_dir):
    d = S.load_lps_displacement()
    grey = cv2.imread(str(lps_dir / S.DISPLACEMENT_FILE), cv2.IMREAD_GRAYSCALE)
    assert d.dtype == np.float32 and d.shape == (4096, 4096)
    np.testing.assert_array_equal(
        d, (grey.astype(np.float32) - 128.0) * np.float32(S.DEFAULT_HEIGHT_SCALE_UM)
    )
    d2 = S.load_lps_displacement(
        height_scale_um=2 * S.DEFAULT_HEIGHT_SCALE_UM, path=lps_dir / S.DISPLACEMENT_FILE
    )
    np.testing.assert_array_equal(d2, 2 * d)
    # Facial mesostructure range: within the regions, 1st..99th percentile under +-1.5 mm.
    lo, hi = np.percentile(d[S.region_mask() > 0], [1, 99])
    assert -1500 < lo < 0 < hi < 1500
    with pytest.raises(ValueError, match="height_scale_um"):
        S.load_lps_displacement(height_scale_um=0.0)


@pytest.mark.shared_data
def test_calibrated_height_scale_matches_default(lps_dir):
    c = S.calibrate_height_scale_um(data_dir=lps_dir)
    assert c["height_scale_um"] == pytest.approx(S.DEFAULT_HEIGHT_SCALE_UM, rel=0.1)
    assert c["height_scale_um_x"] == pytest.approx(c["height_scale_um_y"], rel=0.2)
    assert c["corr"] > 0.85
    for value in c["by_region"].values():
        assert value == pytest.approx(S.DEFAULT_HEIGHT_SCALE_UM, rel=0.15)


@pytest.mark.shared_data
def test_load_lps_scan_carries_attribution(lps_dir):
    scan = S.load_lps_scan(data_dir=lps_dir)
    assert scan["displacement_um"].dtype == np.float32 and scan["displacement_um"].shape == (
        4096,
        4096,
    )
    assert scan["region_mask"].dtype == np.uint8 and scan["region_mask"].shape == (4096, 4096)
    assert scan["pixel_size_um"] == pytest.approx(145.0, rel=0.05)
    assert scan["height_scale_um"] == pytest.approx(S.DEFAULT_HEIGHT_SCALE_UM, rel=1e-4)
    assert "Lee Perry-Smith" in scan["attribution"]
    assert "Creative Commons Attribution 3.0" in scan["exr_extra"]["microgeo:attribution"]
    assert "sha256:" in scan["source"]
    # A smaller face: the pitch and the height scale both follow the mesh's cm per unit.
    small = S.load_lps_scan(data_dir=lps_dir, face_width_cm=15.0)
    assert small["pixel_size_um"] == pytest.approx(scan["pixel_size_um"] * 15 / 17)
    assert small["height_scale_um"] == pytest.approx(scan["height_scale_um"] * 15 / 17)
