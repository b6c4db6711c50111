"""Unpolarized OLAT sessions (issue 13, item 5; docs/measurement.md sections 3.4 and 5).

A PTM-style dome without polarizers (the bundled ``olat-dome``: 24 point lights) gives frames
that are all ``polarization: none``. They are measured by robust photometric stereo into normals,
displacement and the diffuse albedo; the exemplar says that the specular separation and the BRDF
fit were not possible, and synthesis takes it for its displacement.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from services import photometry, simulate
from services.imageio import read_image
from services.skin import generate_skin


@pytest.fixture(scope="module")
def olat(tmp_path_factory):
    from services.measure import process_session

    tmp = tmp_path_factory.mktemp("olat")
    h = generate_skin((96, 96), region="forehead", pixel_size_um=7.0, seed=1)
    s = simulate.simulate_session(h, rig="olat-dome", out_dir=tmp / "s", noise="realistic", seed=2,
                                  camera=simulate.CameraModel(sensitivity=50.0)).parent
    return s, tmp / "e", process_session(s, tmp / "e")


def test_olat_dome_session_is_unpolarized(olat):
    session, _, _ = olat
    data = json.loads((session / "session.json").read_text())
    assert data["rig"]["kind"] == "olat" and len(data["rig"]["lights"]) == 24
    assert {f["polarization"] for f in data["frames"]} == {"none"}
    assert {f["condition"] for f in data["frames"]} == {"olat"} and len(data["frames"]) == 24
    assert data["calibration"]["radiometric"]["polarization"] == "none"


def test_photometric_stereo_exemplar(olat):
    from services.measure import NOT_MEASURED_UNPOLARIZED, UNPOLARIZED_EXEMPLAR_FILES

    session, ex, report = olat
    assert sorted(p.name for p in ex.iterdir() if p.is_file()) == sorted(UNPOLARIZED_EXEMPLAR_FILES)
    assert not (ex / "specular_albedo.exr").exists() and not (ex / "single_scatter_albedo.exr").exists()
    assert report["session"]["mode"] == "unpolarized_olat"
    assert report["not_measured"] == list(NOT_MEASURED_UNPOLARIZED) == ["specular_albedo", "single_scatter_albedo",
                                                                         "brdf"]
    assert "cannot be separated" in report["not_measured_reason"]
    assert any(w.startswith("unpolarized session") for w in report["warnings"])
    doc = json.loads((ex / "brdf.json").read_text())
    assert doc["measured"] is False and doc["fitted"] is False and "unpolarized" in doc["reason"]
    # Normals against the ground truth (realistic noise). Photometric stereo sees the
    # subsurface light, whose shading follows the surface blurred by the scattering, so the
    # fine relief is lost: 4.61 degrees mean measured, against 5.62 for flat normals.
    gt = read_image(session / "ground_truth" / "normals.exr").pixels
    err = photometry.angular_error_deg(read_image(ex / "normals.exr").pixels, gt)
    flat = np.zeros_like(gt)
    flat[..., 2] = 1.0
    flat_err = photometry.angular_error_deg(flat, gt)
    assert float(err.mean()) < 4.9 and float(err.mean()) < 0.85 * float(flat_err.mean())
    # Diffuse albedo in reflectance: the unpolarized stack keeps some specular and single
    # scattering light (+1.7 to +3.5 % measured, the blue channel most).
    truth = read_image(session / "ground_truth" / "diffuse_albedo.exr").pixels.reshape(-1, 3).mean(axis=0)
    meas = read_image(ex / "diffuse_albedo.exr")
    assert meas.units == "reflectance" and report["radiometry"]["units"] == "reflectance"
    np.testing.assert_allclose(report["radiometry"]["gain"], 50.0, rtol=1e-4)  # the camera's sensitivity
    assert report["radiometry"]["analyser_transmission"] == 1.0
    ratio = meas.pixels.reshape(-1, 3).mean(axis=0) / truth
    assert np.all(ratio > 1.0) and np.all(ratio < 1.045), ratio
    disp = read_image(ex / "displacement.exr")
    assert disp.units == "um" and disp.pixels.shape == (96, 96) and float(disp.pixels.std()) > 0


def test_smooth_surface_normals(tmp_path):
    """Where the relief is smooth against the scattering, photometric stereo recovers it:
    a 40 um sine relief of 1.4 mm by 1.9 mm at 30 um/px, realistic noise (2.00 degrees mean
    measured against 6.05 for flat normals)."""
    from services.measure import process_session

    n, px = 96, 30.0
    y, x = np.mgrid[0:n, 0:n] * px
    h = (40 * np.sin(2 * np.pi * x / 1400) * np.cos(2 * np.pi * y / 1900)).astype(np.float32)
    s = simulate.simulate_session(h, rig="olat-dome", out_dir=tmp_path / "s", pixel_size_um=px, seed=2).parent
    process_session(s, tmp_path / "e")
    gt = read_image(s / "ground_truth" / "normals.exr").pixels
    err = photometry.angular_error_deg(read_image(tmp_path / "e" / "normals.exr").pixels, gt)
    assert float(err.mean()) < 2.3


def test_unpolarized_session_needs_olat_frames(olat, tmp_path):
    from services.errors import InvalidInput
    from services.measure import process_session

    session, _, _ = olat
    data = json.loads((session / "session.json").read_text())
    data["frames"] = data["frames"][:2]
    (tmp_path / "s").mkdir()
    for f in data["frames"]:
        (tmp_path / "s" / f["file"]).write_bytes((session / f["file"]).read_bytes())
    (tmp_path / "s" / "session.json").write_text(json.dumps(data))
    with pytest.raises(InvalidInput, match="2 olat lights, at least 3 needed"):
        process_session(tmp_path / "s", tmp_path / "e")


def test_cli_olat_session_to_exemplar_to_synthesis(tmp_path):
    """``simulate-capture --rig olat-dome``, ``process-patch``, then the face synthesis takes the
    exemplar for its displacement: it has no specular albedo to borrow, so the output's is 1."""
    from microgeo.cli import main
    from services import imageio
    from services.mesostructure import generate_face_mesostructure
    from services.synthesis import face

    s, e = tmp_path / "s", tmp_path / "e"
    assert main(["simulate-capture", "--region", "forehead", "--size", "256", "--rig", "olat-dome", "--out", str(s),
                 "--quiet"]) == 0
    assert main(["process-patch", str(s), "--out", str(e), "--quiet"]) == 0
    report = json.loads((e / "report.json").read_text())
    assert report["not_measured"] == ["specular_albedo", "single_scatter_albedo", "brdf"]
    src = face.resolve_exemplar(e)
    assert src.specular_albedo is None and src.displacement == e / "displacement.exr"
    disp, _ = generate_face_mesostructure((64, 64), pixel_size_um=60.0, seed=1)
    meso = imageio.write_exr(tmp_path / "meso.exr", disp, kind="displacement", pixel_size_um=60.0, units="um")
    mask = np.zeros((64, 64), np.uint8)
    mask[8:24, 8:40] = 1
    mask_png = imageio.write_mask_png(tmp_path / "mask.png", mask)
    out = tmp_path / "face"
    face.synthesize_face(meso, mask_png, {"forehead": e}, out_dir=out, tile=128)
    d = read_image(Path(out) / "displacement.exr").pixels
    assert d.shape == (256, 256) and np.all(np.isfinite(d)) and float(d.std()) > 0
    # no exemplar albedo to borrow: the specular albedo is that of a clean skin surface, 1
    spec = read_image(Path(out) / "specular_albedo.exr").pixels
    np.testing.assert_allclose(spec, 1.0)
