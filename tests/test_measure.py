"""Patch measurement end to end (services.measure.process_session), session validation
(services.session), motion compensation (services.motion) and ``microgeo process-patch``."""

from __future__ import annotations

import itertools
import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from services import brdf, motion
from services import photometry as P
from services.errors import InvalidInput
from services.files import sha256_file
from services.imageio import read_image, write_exr
from services.session import load_session

simulate = pytest.importorskip("services.simulate")
skin = pytest.importorskip("services.skin")

EXEMPLAR = ("normals.exr", "diffuse_normals.exr", "displacement.exr", "specular_albedo.exr",
            "diffuse_albedo.exr", "single_scatter_albedo.exr", "brdf.json", "report.json")


def _albedos(h: np.ndarray) -> dict:
    import cv2

    cav = np.clip((cv2.GaussianBlur(h, (0, 0), 50.0 / 7.0) - h) / 3.0, 0.0, 1.0)
    return {"specular_albedo": (0.9 * (1 - 0.45 * cav)).astype(np.float32),
            "diffuse_albedo": (np.array([0.6, 0.42, 0.33], np.float32) * (1 - 0.12 * cav)[..., None]),
            "single_scatter_albedo": 0.03}


@pytest.fixture(scope="module")
def small_session(tmp_path_factory) -> Path:
    """A 32 x 32 dome12 session, noise-free (for the validation tests, copied and spoiled)."""
    h = skin.generate_skin(32, region="forehead", seed=1)
    out = tmp_path_factory.mktemp("small") / "session"
    simulate.simulate_session(h, rig="dome12", out_dir=out, noise="none", seed=1, **_albedos(h))
    return out


@pytest.fixture(scope="module")
def dome_session(tmp_path_factory) -> Path:
    h = skin.generate_skin(128, region="forehead", seed=3)
    out = tmp_path_factory.mktemp("dome") / "session"
    simulate.simulate_session(h, rig="dome12", out_dir=out, noise="none", seed=3, **_albedos(h))
    return out


def _copy(src: Path, dst: Path) -> Path:
    shutil.copytree(src, dst)
    return dst


def _manifest(session: Path) -> dict:
    return json.loads((session / "session.json").read_text())


def _save_manifest(session: Path, data: dict) -> None:
    (session / "session.json").write_text(json.dumps(data))


def _replace_frame(session: Path, name: str, pixels: np.ndarray, *, update_sha: bool = True) -> None:
    write_exr(session / name, pixels.astype(np.float32), kind="image", pixel_size_um=7.0)
    if update_sha:
        data = _manifest(session)
        for f in data["frames"]:
            if f["file"] == name:
                f["sha256"] = sha256_file(session / name)
        _save_manifest(session, data)


def _assert_refused(session: Path, tmp_path: Path, *needles: str) -> None:
    from services.measure import process_session

    out = tmp_path / "exemplar"
    with pytest.raises(InvalidInput) as exc:
        process_session(session, out)
    msg = str(exc.value)
    for needle in needles:
        assert needle in msg, msg
    assert not out.exists()
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".exemplar")]


def test_session_loads_and_normalizes_frames(small_session):
    s = load_session(small_session)
    assert s.rig_kind == "dome12" and len(s.lights) == 12 and s.channels == 3
    f = s.frame("full_on", "parallel")
    px = s.pixels(f)
    assert px.dtype == np.float32 and px.shape == (32, 32, 3)
    raw = read_image(f.path).pixels
    np.testing.assert_allclose(px, raw / f.exposure_s, rtol=1e-6)
    assert s.frame("point", "parallel").direction is not None


def test_missing_condition_is_refused(small_session, tmp_path):
    s = _copy(small_session, tmp_path / "s")
    data = _manifest(s)
    data["frames"] = [f for f in data["frames"] if f["file"] != "grad_y_cross.exr"]
    _save_manifest(s, data)
    _assert_refused(s, tmp_path, "missing condition", "gradient_y", "cross")


def test_mismatched_sizes_are_refused(small_session, tmp_path):
    s = _copy(small_session, tmp_path / "s")
    _replace_frame(s, "grad_x_par.exr", np.full((32, 31, 3), 0.2))
    _assert_refused(s, tmp_path, "grad_x_par.exr", "31x32", "32x32")


def test_saturated_frame_is_refused(small_session, tmp_path):
    s = _copy(small_session, tmp_path / "s")
    px = read_image(s / "grad_z_par.exr").pixels.copy()
    px[:16] = 1.0
    _replace_frame(s, "grad_z_par.exr", px)
    _assert_refused(s, tmp_path, "grad_z_par.exr", "saturated")


def test_black_frame_is_refused(small_session, tmp_path):
    s = _copy(small_session, tmp_path / "s")
    _replace_frame(s, "full_on_cross.exr", np.zeros((32, 32, 3)))
    _assert_refused(s, tmp_path, "full_on_cross.exr", "black")


def test_manifest_contradicting_the_files_is_refused(small_session, tmp_path):
    s = _copy(small_session, tmp_path / "hash")
    _replace_frame(s, "point_par.exr", np.full((32, 32, 3), 0.3), update_sha=False)
    _assert_refused(s, tmp_path / "hash", "point_par.exr", "sha256 mismatch")
    s = _copy(small_session, tmp_path / "gone")
    (s / "grad_x_cross.exr").unlink()
    _assert_refused(s, tmp_path / "gone", "grad_x_cross.exr", "missing")
    s = _copy(small_session, tmp_path / "camera")
    data = _manifest(s)
    data["camera"]["width"] = 64
    _save_manifest(s, data)
    _assert_refused(s, tmp_path / "camera", "full_on_par.exr", "64x32")
    s = _copy(small_session, tmp_path / "cond")
    data = _manifest(s)
    data["frames"][3]["condition"] = "gradient_q"
    _save_manifest(s, data)
    _assert_refused(s, tmp_path / "cond", data["frames"][3]["file"], "gradient_q")


def test_unpolarized_gradient_session_is_refused(small_session, tmp_path):
    """Without polarization only OLAT sessions are measured (photometric stereo); unpolarized
    gradient frames are refused, naming the conditions."""
    s = _copy(small_session, tmp_path / "s")
    data = _manifest(s)
    data["frames"] = [f for f in data["frames"] if f["polarization"] == "parallel"]
    for f in data["frames"]:
        f["polarization"] = "none"
    del data["calibration"]
    _save_manifest(s, data)
    _assert_refused(s, tmp_path, "unpolarized frames (polarization 'none') under full_on, gradient_x")


def test_existing_folder_that_is_not_an_exemplar_is_kept(small_session, tmp_path):
    from services.measure import process_session

    out = tmp_path / "precious"
    out.mkdir()
    (out / "notes.txt").write_text("mine")
    with pytest.raises(InvalidInput, match="not an exemplar folder"):
        process_session(small_session, out)
    assert (out / "notes.txt").read_text() == "mine"


def test_process_session_writes_every_file(dome_session, tmp_path):
    from services.measure import process_session

    out = tmp_path / "exemplar"
    seen = []
    report = process_session(dome_session, out, brdf_iterations=2, progress=lambda f, m="": seen.append(f))
    for name in EXEMPLAR:
        assert (out / name).is_file(), name
    previews = {p.name for p in (out / "previews").iterdir()}
    assert {"normals.png", "displacement.png", "specular_albedo.png", "diffuse_albedo.png"} <= previews
    assert seen[-1] == 1.0 and all(b >= a for a, b in itertools.pairwise(seen))
    kinds = {"normals.exr": "normal", "diffuse_normals.exr": "normal", "displacement.exr": "displacement",
             "specular_albedo.exr": "specular_albedo", "diffuse_albedo.exr": "diffuse_albedo",
             "single_scatter_albedo.exr": "single_scatter_albedo"}
    frames = _manifest(dome_session)["frames"]
    for name, kind in kinds.items():
        img = read_image(out / name)
        assert img.kind == kind and img.pixel_size_um == 7.0 and img.shape == (128, 128)
        src = json.loads(img.source)
        assert src["inputs_sha256"] == {f["file"]: f["sha256"] for f in frames}
    assert read_image(out / "displacement.exr").units == "um"
    b = brdf.load_brdf(out / "brdf.json")
    assert b["eta"] == 1.33 and b["fitted"] is True and b["residual"] is not None
    assert b["single_scatter_constant"] == "model"  # the default: the layered model's estimate
    assert len(b["tabulated"]["theta_h_deg"]) == 90
    rep = json.loads((out / "report.json").read_text())
    assert rep == report
    assert {"load", "motion", "calibration", "specular", "integrate", "write", "total"} <= set(rep["timings"])
    assert rep["inputs_sha256"] == {f["file"]: f["sha256"] for f in frames}
    assert rep["single_scatter"]["constant"] == b["single_scatter_constant"]
    assert rep["normals"]["tilt_deg"]["mean"] > 3
    # accuracy on this noise-free patch (the benchmark has the goals)
    gt = read_image(dome_session / "ground_truth" / "normals.exr").pixels
    n = read_image(out / "normals.exr").pixels
    assert P.angular_error_deg(n, gt).mean() < 1.0
    lobes = b["lobes"]
    assert lobes[0]["m"] == pytest.approx(0.15, rel=0.05) and lobes[1]["m"] == pytest.approx(0.05, rel=0.1)
    # a second run replaces the exemplar in place
    ss = read_image(out / "single_scatter_albedo.exr").pixels
    assert float(ss.mean()) == pytest.approx(0.03, rel=0.05)
    # a second run, with SPEC's constant, replaces the exemplar in place
    process_session(dome_session, out, brdf_iterations=1, compensate_motion=False, sc_constant=None)
    b2 = json.loads((out / "brdf.json").read_text())
    assert b2["single_scatter_constant"] == pytest.approx(brdf.hemispherical_fresnel_average(1.33))


def test_process_session_olat_rig(tmp_path):
    from services.measure import process_session
    from services.rigs import dome12_directions, rig_from_dict

    rig = rig_from_dict({"id": "olat-12", "kind": "olat",
                         "lights": [{"id": i, "direction": list(d), "intensity": [1, 1, 1]}
                                    for i, d in enumerate(dome12_directions())]})
    h = skin.generate_skin(48, region="cheek", seed=2)
    session = tmp_path / "olat"
    simulate.simulate_session(h, rig=rig, out_dir=session, noise="none", seed=2, **_albedos(h))
    rep = process_session(session, tmp_path / "ex", brdf_iterations=1)
    assert rep["session"]["mode"] == "olat"
    assert rep["warnings"] and any("point" in w for w in rep["warnings"])  # no flash on this rig
    for name in EXEMPLAR:
        assert (tmp_path / "ex" / name).is_file()
    gt = read_image(session / "ground_truth" / "normals.exr").pixels
    n = read_image(tmp_path / "ex" / "normals.exr").pixels
    assert P.angular_error_deg(n, gt).mean() < 3.0


def test_shift_image_is_an_exact_translation():
    rng = np.random.default_rng(0)
    import cv2

    img = cv2.GaussianBlur(rng.random((40, 44)), (0, 0), 2.0)
    back = motion.shift_image(motion.shift_image(img, 0.37, -0.61), -0.37, 0.61)
    assert np.abs(back - img)[6:-6, 6:-6].max() < 2e-3
    np.testing.assert_array_equal(motion.shift_image(img, 2.0, 1.0)[5:-5, 5:-5], img[6:-4, 7:-3])


def test_register_recovers_motion_between_lighting_conditions(small_session):
    s = load_session(small_session)
    ref = s.pixels(s.frame("full_on", "cross")).mean(-1)
    mov = motion.shift_image(s.pixels(s.frame("gradient_x", "cross")).mean(-1), -0.4, 0.3)
    # mov(x) = frame(x - d): the content sits at +d; the registration warp says so
    dx, dy = motion.register(mov, ref).shift_px
    assert dx == pytest.approx(0.4, abs=0.08) and dy == pytest.approx(-0.3, abs=0.08)


def test_register_complements_recovers_both_shifts(dome_session):
    s = load_session(dome_session)
    c = s.pixels(s.frame("full_on", "parallel")).mean(-1)
    a = s.pixels(s.frame("gradient_x", "parallel")).mean(-1)
    b = c - a  # a complementary pair, by linearity of light
    ra, rb = motion.register_complements(motion.shift_image(a, 0.3, 0.0), motion.shift_image(b, -0.2, 0.25), c)
    # within what the two interpolations (making the test frames, undoing the shift) lose
    assert ra.shift_px == pytest.approx((-0.3, 0.0), abs=0.05)
    assert rb.shift_px == pytest.approx((0.2, -0.25), abs=0.05)


def test_cli_process_patch_bad_session_exits_2(small_session, tmp_path, capsys):
    from microgeo.cli import main

    s = _copy(small_session, tmp_path / "s")
    (s / "point_cross.exr").unlink()
    rc = main(["process-patch", str(s), "--out", str(tmp_path / "ex"), "--quiet"])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and "point_cross.exr" in err[0]
    assert not (tmp_path / "ex").exists()
    assert main(["process-patch", str(tmp_path / "nothing"), "--out", str(tmp_path / "ex"), "--quiet"]) == 2


# ------------------------------------------------ camera.intrinsics: perspective integration

_K = {"fx": 5000.0, "fy": 5000.0, "cx": 12.0, "cy": 19.5}  # pixels; principal point off-centre


@pytest.mark.parametrize("intrinsics, field, needle", [
    ({**_K, "fx": 0}, "camera.intrinsics.fx", "> 0"),
    ({**_K, "fy": -5000.0}, "camera.intrinsics.fy", "> 0"),
    ({**_K, "fx": float("nan")}, "camera.intrinsics.fx", "finite"),
    ({**_K, "cy": float("inf")}, "camera.intrinsics.cy", "finite"),
    ({**_K, "cx": "12"}, "camera.intrinsics.cx", "number"),
    ({**_K, "fy": True}, "camera.intrinsics.fy", "number"),
    ({k: v for k, v in _K.items() if k != "cy"}, "camera.intrinsics.cy", "required"),
    ([[5000, 0, 12], [0, 5000, 19.5], [0, 0, 1]], "camera.intrinsics", "object"),
])
def test_bad_intrinsics_are_refused(small_session, tmp_path, intrinsics, field, needle):
    from services.manifest import ManifestError, validate_manifest
    from services.session import parse_manifest

    data = _manifest(small_session)
    data["camera"]["intrinsics"] = intrinsics
    # The shared validator (API commit, worker) and the session parser each refuse it,
    # naming the field.
    with pytest.raises(ManifestError) as exc:
        validate_manifest(data)
    assert any(e.startswith(f"{field}:") and needle in e for e in exc.value.errors), exc.value.errors
    with pytest.raises(InvalidInput) as exc:
        parse_manifest(data, small_session)
    assert f"session.json: {field}:" in str(exc.value) and needle in str(exc.value)
    s = _copy(small_session, tmp_path / "s")
    _save_manifest(s, data)
    _assert_refused(s, tmp_path, field, needle)


def test_intrinsics_are_parsed(small_session):
    from services.manifest import validate_manifest
    from services.session import parse_manifest

    data = _manifest(small_session)
    assert parse_manifest(data, small_session).camera_matrix() is None  # orthographic
    data["camera"]["intrinsics"] = {"fx": 5000, "fy": 5100.5, "cx": -3, "cy": 40}
    assert validate_manifest(data)["camera"]["intrinsics"] == {"fx": 5000.0, "fy": 5100.5, "cx": -3.0, "cy": 40.0}
    sess = parse_manifest(validate_manifest(data), small_session)
    np.testing.assert_array_equal(sess.camera_matrix(), [[5000, 0, -3], [0, 5100.5, 40], [0, 0, 1]])


def _process_small(session: Path, out: Path) -> dict:
    from services.measure import process_session

    return process_session(session, out, brdf_iterations=1, compensate_motion=False)


def test_orthographic_session_displacement_and_camera_model(small_session, tmp_path):
    from services.integrate import integrate_normals

    rep = _process_small(small_session, tmp_path / "ex")
    assert rep["camera"] == {"model": "orthographic", "view": [0.0, 0.0, 1.0], "pixel_size_um": 7.0}
    assert rep["displacement"]["units"] == "um"
    n = read_image(tmp_path / "ex" / "normals.exr").pixels
    disp = read_image(tmp_path / "ex" / "displacement.exr")
    assert disp.units == "um"
    np.testing.assert_array_equal(disp.pixels, integrate_normals(n, pixel_size_um=7.0))


def test_perspective_session_integrates_with_intrinsics(small_session, tmp_path):
    from services.integrate import integrate_normals

    s = _copy(small_session, tmp_path / "s")
    data = _manifest(s)
    data["camera"]["intrinsics"] = {**_K, "lens": "100mm macro"}  # extra keys: kept, warned
    _save_manifest(s, data)
    rep = _process_small(s, tmp_path / "ex")
    K = [[5000.0, 0.0, 12.0], [0.0, 5000.0, 19.5], [0.0, 0.0, 1.0]]
    z0 = 7.0 * 5000.0  # the working distance at which a pixel spans the 7 um pitch
    assert rep["camera"]["model"] == "perspective" and rep["camera"]["K"] == K
    assert rep["camera"]["working_distance_um"] == pytest.approx(z0)
    assert rep["displacement"]["units"] == "um" and "optical axis" in rep["displacement"]["meaning"]
    assert any("lens" in w for w in rep["warnings"])
    # The displacement is the perspective integrator's relative depth d of the written normals,
    # scaled by the working distance and turned into a height towards the camera.
    n = read_image(tmp_path / "ex" / "normals.exr").pixels
    d = integrate_normals(n, intrinsics=np.array(K)).astype(np.float64)
    disp = read_image(tmp_path / "ex" / "displacement.exr")
    assert disp.units == "um" and disp.pixel_size_um == 7.0
    np.testing.assert_array_equal(disp.pixels, (z0 * (d.mean() - d)).astype(np.float32))
    # A 0.2 mm patch 35 mm away is nearly orthographic: the heights agree to a fraction of a percent.
    ortho = integrate_normals(n, pixel_size_um=7.0)
    assert np.std(disp.pixels - ortho) < 0.01 * np.std(ortho)


def test_intrinsics_that_do_not_fit_the_normals_are_refused(small_session, tmp_path):
    s = _copy(small_session, tmp_path / "s")
    data = _manifest(s)
    data["camera"]["intrinsics"] = {"fx": 1.0, "fy": 1.0, "cx": 15.5, "cy": 15.5}  # rays up to 87 degrees off axis
    _save_manifest(s, data)
    _assert_refused(s, tmp_path, "camera.intrinsics", "face the camera")
