"""Albedos in reflectance units (issue 13, item 4; docs/measurement.md section 3.5).

A simulated session of known albedos, photographed by a camera whose gain is far from 1, carries
its white standard in ``session.json``'s ``calibration.radiometric``; the measurement divides the
frames by the gain it implies and recovers the albedos themselves. Without the standard it keeps
camera values and says so. The consumers follow the units: the exemplar check renders with the
exemplar's gain, the import refuses exemplars measured before the calibration, the renders do not
take camera-valued albedos for reflectance.
"""

from __future__ import annotations

import json
import re
import shutil
from pathlib import Path

import numpy as np
import pytest

from services import photometry, simulate
from services.errors import InvalidInput
from services.imageio import read_image
from services.skin import generate_skin

SENSITIVITY = 37.0  # full scale per unit radiance per second: camera values ~37x the radiance
DIFFUSE = (0.5, 0.4, 0.3)


def _session(tmp: Path, rig: str, **kw) -> Path:
    h = generate_skin((48, 48), region="forehead", pixel_size_um=7.0, seed=1)
    return simulate.simulate_session(h, rig=rig, out_dir=tmp / f"s_{rig}", noise="none", seed=2,
                                     camera=simulate.CameraModel(sensitivity=SENSITIVITY), specular_albedo=1.0,
                                     diffuse_albedo=DIFFUSE, single_scatter_albedo=0.005, **kw).parent


@pytest.fixture(scope="module")
def measured(tmp_path_factory):
    from services.measure import process_session

    tmp = tmp_path_factory.mktemp("units")
    out = {}
    for rig in ("dome12", "led-sphere"):
        s = _session(tmp, rig)
        out[rig] = (s, tmp / f"e_{rig}", process_session(s, tmp / f"e_{rig}", brdf_iterations=1))
    return out


@pytest.mark.parametrize("rig", ["dome12", "led-sphere"])
def test_known_albedos_come_back_as_reflectance(measured, rig):
    _, ex, report = measured[rig]
    rad = report["radiometry"]
    assert rad["units"] == "reflectance"
    # the gain the white standard implies is the camera's sensitivity (the simulator's model of
    # the rig and the measurement's agree)
    np.testing.assert_allclose(rad["gain"], SENSITIVITY, rtol=1e-4)
    assert rad["calibration"]["reflectance"] == [0.99] * 3 and rad["calibration"]["polarization"] == "cross"
    diffuse = read_image(ex / "diffuse_albedo.exr")
    np.testing.assert_allclose(diffuse.pixels.reshape(-1, 3).mean(axis=0), DIFFUSE, rtol=0.01)
    spec = read_image(ex / "specular_albedo.exr")
    assert spec.units == diffuse.units == "reflectance"
    assert abs(float(np.mean(spec.pixels)) - 1.0) < 0.02  # clean skin surface: the scale on Fresnel is 1
    assert report["specular_albedo"]["mean"] == pytest.approx(float(np.mean(spec.pixels)), rel=1e-6)
    assert abs(read_image(ex / "single_scatter_albedo.exr").pixels.mean() - 0.005) < 0.0005
    doc = json.loads((ex / "brdf.json").read_text())
    assert doc["radiometry"] == rad  # "the calibration used", in both records
    assert not any("radiometric calibration" in w for w in report["warnings"])


def test_white_radiance_is_the_calibration_white():
    from services.rigs import load_rig

    rig = load_rig("dome12")
    cal = photometry.calibrate_rig(rig.lights)
    np.testing.assert_array_equal(photometry.white_radiance(rig.lights), cal.white)
    np.testing.assert_array_equal(photometry.white_radiance(None, radiance=2.5), [2.5] * 3)


def test_without_a_calibration_camera_values_are_kept(tmp_path):
    from services.measure import process_session

    s = _session(tmp_path, "led-sphere", white_standard=None)
    assert "calibration" not in json.loads((s / "session.json").read_text())
    report = process_session(s, tmp_path / "e", brdf_iterations=1)
    assert report["radiometry"]["units"] == "camera" and report["radiometry"]["calibration"] is None
    assert any("no radiometric calibration" in w for w in report["warnings"])
    diffuse = read_image(tmp_path / "e" / "diffuse_albedo.exr")
    assert diffuse.units == "camera"
    np.testing.assert_allclose(diffuse.pixels.reshape(-1, 3).mean(axis=0), np.multiply(DIFFUSE, SENSITIVITY),
                               rtol=0.01)
    # neither a render nor a synthesis takes camera values for reflectance
    from services.render import render
    from services.synthesis import face

    assert face.resolve_exemplar(tmp_path / "e").specular_albedo is None

    with pytest.raises(ValueError, match="camera values"):
        render(tmp_path / "e" / "displacement.exr", specular_albedo=tmp_path / "e" / "specular_albedo.exr",
               brdf=tmp_path / "e" / "brdf.json", light=(0, 0, 1))


def test_exemplar_check_renders_in_the_frames_units(measured, tmp_path):
    from services.measure_check import check_exemplar, exemplar_gain

    session, ex, _ = measured["led-sphere"]
    np.testing.assert_allclose(exemplar_gain(ex), SENSITIVITY, rtol=1e-4)
    rep = check_exemplar(ex, session)
    full = {e["file"]: e for e in rep["frames"]}
    # the cross full-on frame is what the diffuse albedo was divided from: exact only if the
    # render is brought back to camera values with the same gain
    assert full["full_on_cross.exr"]["relative_rms"] < 1e-3
    assert rep["max_relative_rms"] < 0.05
    # a folder fetched without its report.json (the check job's maps): the session's gain
    bare = Path(shutil.copytree(ex, tmp_path / "bare"))
    (bare / "report.json").unlink()
    rep2 = check_exemplar(bare, session)
    np.testing.assert_allclose(rep2["albedo_gain"], rep["albedo_gain"], rtol=1e-8)  # the report rounds to 1e-9
    np.testing.assert_allclose([e["relative_rms"] for e in rep2["frames"]],
                               [e["relative_rms"] for e in rep["frames"]], rtol=1e-5, atol=1e-9)


@pytest.mark.parametrize(("edit", "needle"), [
    (lambda r: r.update(reflectance=1.2), "calibration.radiometric.reflectance: must be in (0, 1]"),
    (lambda r: r.pop("exposure_s"), "calibration.radiometric.exposure_s: is required"),
    (lambda r: r.update(polarization="none"), "calibration.radiometric.polarization: is 'none'"),
    (lambda r: r.update(value=[0.5, -1, 0.5]), "calibration.radiometric.value[1]: must be > 0"),
    (lambda r: r.update(condition="gradient_x"), "calibration.radiometric.condition: must be 'full_on'"),
])
def test_bad_calibration_is_refused_naming_the_field(measured, tmp_path, edit, needle):
    from services.manifest import validate_manifest
    from services.measure import process_session

    session = Path(shutil.copytree(measured["dome12"][0], tmp_path / "s"))
    data = json.loads((session / "session.json").read_text())
    edit(data["calibration"]["radiometric"])
    with pytest.raises(InvalidInput, match=re.escape(needle)):
        validate_manifest(data)
    (session / "session.json").write_text(json.dumps(data))
    with pytest.raises(InvalidInput, match="calibration.radiometric"):
        process_session(session, tmp_path / "e")


def test_import_refuses_exemplars_measured_before_the_calibration(measured, tmp_path):
    from services.exemplar_import import check_folder

    ex = measured["dome12"][1]
    assert check_folder(ex)["albedo_units"] == "reflectance"
    old = Path(shutil.copytree(ex, tmp_path / "old"))
    report = json.loads((old / "report.json").read_text())
    del report["radiometry"]  # what process-patch wrote before albedos were calibrated
    (old / "report.json").write_text(json.dumps(report))
    with pytest.raises(InvalidInput, match="no radiometry.units: it was measured before albedos were calibrated"):
        check_folder(old)
    for name in ("specular_albedo.exr", "diffuse_albedo.exr", "single_scatter_albedo.exr"):
        (old / name).unlink()
    assert check_folder(old)["albedo_units"] == "unknown"  # its geometry alone is fine
