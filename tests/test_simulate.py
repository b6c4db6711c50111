"""Rigs (services.rigs), the capture simulator (services.simulate) and its CLI."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from services import brdf
from services.files import sha256_file
from services.imageio import read_image
from services.rigs import Rig, condition_weights, dome12_directions, load_rig, rig_from_dict
from services.simulate import (
    CameraModel,
    Condition,
    apply_camera,
    capture_sequence,
    normals_from_height,
    render_conditions,
    simulate_session,
)
from services.skin import generate_skin

FLAT = np.zeros((24, 24), np.float32)


def _by_tag(images):
    return {img.condition.tag: img for img in images}


def _angle_deg(a, b) -> float:
    a = np.asarray(a, np.float64) / np.linalg.norm(a)
    b = np.asarray(b, np.float64) / np.linalg.norm(b)
    return math.degrees(math.acos(float(np.clip(a @ b, -1.0, 1.0))))


def _frames(session_dir: Path) -> dict[tuple[str, str], np.ndarray]:
    """Frames of a written session in radiance units (pixel / exposure_s)."""
    m = json.loads((session_dir / "session.json").read_text())
    out = {}
    for f in m["frames"]:
        tag = f"{f['condition']}:{f.get('light', '')}"
        out[(tag, f["polarization"])] = read_image(session_dir / f["file"]).pixels / f["exposure_s"]
    return out


# ------------------------------------------------------------------------------------ rigs


def test_dome12_geometry():
    d = dome12_directions()
    assert d.shape == (12, 3)
    np.testing.assert_allclose(np.linalg.norm(d, axis=1), 1.0, atol=1e-12)
    assert np.all(d[:, 2] > 0)
    polar = np.degrees(np.arccos(d[:, 2]))
    np.testing.assert_allclose(np.sort(polar)[:4], 30.36, atol=0.05)
    np.testing.assert_allclose(np.sort(polar)[4:], 69.07, atol=0.05)
    np.testing.assert_allclose(d[:, :2].sum(axis=0), 0.0, atol=1e-12)  # symmetric about the camera
    np.testing.assert_allclose(d[0], [0.3574, 0.3574, 0.8629], atol=1e-4)  # SPEC section 4's example


def test_load_bundled_rigs():
    dome = load_rig("dome12")
    assert dome.kind == "dome12" and len(dome.lights) == 12
    assert all(li.solid_angle_sr == pytest.approx(0.26) for li in dome.lights)
    np.testing.assert_allclose(dome.directions, dome12_directions(), atol=1e-6)
    assert dome.point_light is not None and dome.point_light.is_point
    sphere = load_rig("led-sphere")
    assert sphere.kind == "led-sphere" and sphere.continuous and sphere.lights == []
    assert "lights" not in sphere.to_manifest()  # SPEC: a led-sphere may omit its light list
    assert load_rig(sphere) is sphere


def test_condition_weights():
    d = np.array([[0.0, 0.0, 1.0], [0.6, 0.0, 0.8], [0.0, -0.6, 0.8]])
    np.testing.assert_allclose(condition_weights(d, "full_on"), 1.0)
    np.testing.assert_allclose(condition_weights(d, "gradient_x"), [0.5, 0.8, 0.5])
    np.testing.assert_allclose(condition_weights(d, "gradient_y_inv"), [0.5, 0.5, 0.8])
    np.testing.assert_allclose(condition_weights(d, "gradient_z") + condition_weights(d, "gradient_z_inv"), 1.0)
    with pytest.raises(ValueError, match="condition"):
        condition_weights(d, "point")


def _dome(**change):
    data = json.loads(Path(load_rig("dome12").source).read_text())
    data.update(change)
    return data


@pytest.mark.parametrize(
    "text, match",
    [
        ("{not json", "not valid JSON"),
        ("[1, 2]", "must be a JSON object"),
        (json.dumps({"kind": "ring", "lights": []}), "kind"),
        (json.dumps({"kind": "olat"}), "lights"),
        (json.dumps({"kind": "olat", "lights": []}), "at least one light"),
        (json.dumps({"kind": "olat", "lights": [{"id": 0}]}), r"lights\[0\]: missing 'direction'"),
        (json.dumps({"kind": "olat", "lights": [{"id": 0, "direction": [0, 0, 2]}]}), "unit vector"),
        (json.dumps({"kind": "olat", "lights": [{"id": 0, "direction": [0, 0]}]}), "3 numbers"),
        (json.dumps({"kind": "olat", "lights": [{"id": 0, "direction": [0, 0, 1], "intensity": [1, -1, 1]}]}),
         "intensity"),
        (json.dumps({"kind": "olat", "lights": [{"id": 0, "direction": [0, 0, 1], "solid_angle_sr": 9}]}),
         "solid_angle_sr"),
        (json.dumps({"kind": "olat", "lights": [{"id": 0, "direction": [0, 0, 1]},
                                                {"id": 0, "direction": [0, 0.6, 0.8]}]}), "used by another light"),
        (json.dumps({"kind": "olat", "lights": [{"id": "a", "direction": [0, 0, 1]}]}), "integer"),
        (json.dumps(_dome(lights=_dome()["lights"][:11])), "12 lights"),
        (json.dumps({"kind": "led-sphere", "continuous": False}), "continuous"),
    ],
)
def test_load_rig_bad_files_name_the_problem(tmp_path, text, match):
    path = tmp_path / "rig.json"
    path.write_text(text)
    with pytest.raises(ValueError, match=match) as exc:
        load_rig(path)
    assert str(path) in str(exc.value)


def test_load_rig_unknown_name():
    with pytest.raises(ValueError, match="not a bundled rig"):
        load_rig("dome13")


def test_capture_sequences():
    dome = [(c.tag, p) for c, p in capture_sequence(load_rig("dome12"))]
    assert len(dome) == 16
    assert dome[:2] == [("full_on", "parallel"), ("full_on", "cross")]
    assert ("point", "cross") in dome and ("grad_z", "parallel") in dome and ("grad_x_inv", "cross") in dome
    assert len(capture_sequence(load_rig("dome12"), complements=False)) == 10
    sphere = [(c.tag, p) for c, p in capture_sequence(load_rig("led-sphere"))]
    assert len(sphere) == 16 and ("grad_y_inv", "cross") in sphere
    olat = rig_from_dict({"kind": "olat", "polarized": False, "lights": [
        {"id": 3, "direction": [0, 0, 1]}, {"id": 5, "direction": [0.6, 0, 0.8]}]})
    assert [(c.tag, p) for c, p in capture_sequence(olat)] == [("olat_003", "none"), ("olat_005", "none")]


# --------------------------------------------------------------------------------- physics


def test_normals_from_height_convention():
    # A plane rising to the right (+x) and towards row 0 (+y): normal tilts to -x and -y.
    rows, cols = np.mgrid[0:8, 0:8].astype(np.float32)
    h = 0.5 * cols * 7.0 - 0.25 * rows * 7.0  # dz/dx = 0.5; rows go down, so dz/dy = +0.25
    n = normals_from_height(h, 7.0)[4, 4]
    np.testing.assert_allclose(-n[0] / n[2], 0.5, rtol=1e-5)
    np.testing.assert_allclose(-n[1] / n[2], 0.25, rtol=1e-5)
    assert n.dtype == np.float32


def test_fast_specular_matches_brdf_module():
    from services.simulate.optics import _lobes_key, _spec_cos

    rng = np.random.default_rng(0)
    n = rng.normal(size=(64, 3)) * [0.4, 0.4, 1.0]
    n[:, 2] = np.abs(n[:, 2])
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    l = rng.normal(size=(32, 3))
    l[:, 2] = np.abs(l[:, 2])
    l /= np.linalg.norm(l, axis=1, keepdims=True)
    lobes = [{"m": 0.2, "weight": 0.7}, {"m": 0.07, "weight": 0.3}]
    fast = _spec_cos(n, l, _lobes_key(lobes), 1.4)
    ref = brdf.specular_two_lobe(n[:, None], l[None], np.array([0.0, 0.0, 1.0]), lobes, eta=1.4)
    ref = ref * np.maximum(n @ l.T, 0.0)
    np.testing.assert_allclose(fast, ref, rtol=2e-4, atol=1e-6 * ref.max())


@pytest.mark.parametrize("rig", ["dome12", "led-sphere"])
def test_cross_polarized_carries_no_specular(rig):
    shiny = _by_tag(render_conditions(FLAT, rig=rig, specular_albedo=1.0, diffuse_albedo=0.5,
                                      single_scatter_albedo=0.03))
    matte = _by_tag(render_conditions(FLAT, rig=rig, specular_albedo=0.0, diffuse_albedo=0.5,
                                      single_scatter_albedo=0.0))
    for tag, img in shiny.items():
        np.testing.assert_array_equal(img.image("cross"), matte[tag].image("cross"))
        assert float((img.image("parallel") - img.image("cross")).min()) > 0  # specular is there


def test_parallel_minus_cross_is_the_specular_reflection():
    # Point flash on a flat patch: the polarization difference is rho_s f_s (n.l) E exactly.
    rig = load_rig("dome12")
    l = np.asarray(rig.point_light.direction)
    img = _by_tag(render_conditions(FLAT, rig=rig, specular_albedo=0.8, diffuse_albedo=0.4,
                                    single_scatter_albedo=0.0, conditions=[Condition("point", direction=tuple(l))]))
    diff = img["point"].image("parallel") - img["point"].image("cross")
    z = np.array([0.0, 0.0, 1.0])
    expect = 0.8 * float(brdf.specular_two_lobe(z, l, z, brdf.DEFAULT_LOBES)) * l[2]
    np.testing.assert_allclose(diff, expect, rtol=1e-4)
    np.testing.assert_allclose(img["point"].image("none"), diff + 2 * img["point"].image("cross"), rtol=1e-6)


def test_full_sphere_specular_matches_brute_force_integral():
    # int f_s cos over the hemisphere for n = v = z, by a fine (theta, phi) Riemann sum.
    img = _by_tag(render_conditions(FLAT, rig="led-sphere", specular_albedo=1.0, diffuse_albedo=0.0,
                                    single_scatter_albedo=0.0, conditions=[Condition("full_on")]))
    theta = (np.arange(4000) + 0.5) * (0.5 * math.pi / 4000)
    phi = (np.arange(8) + 0.5) * (2 * math.pi / 8)
    t, p = np.meshgrid(theta, phi, indexing="ij")
    l = np.stack([np.sin(t) * np.cos(p), np.sin(t) * np.sin(p), np.cos(t)], axis=-1)
    z = np.array([0.0, 0.0, 1.0])
    f = brdf.specular_two_lobe(z, l, z, brdf.DEFAULT_LOBES) * np.cos(t) * np.sin(t)
    ref = float(f.sum() * (0.5 * math.pi / 4000) * (2 * math.pi / 8))
    assert img["full_on"].specular[12, 12, 0] == pytest.approx(ref, rel=5e-3)


@pytest.mark.parametrize("rig, tol_deg", [("led-sphere", 0.5), ("dome12", 0.5)])
def test_flat_gradients_give_the_normal(tmp_path, rig, tol_deg):
    # r = normalize(2 S_k - S_c), S = parallel - cross (SPEC section 5); normal = normalize(r + v).
    simulate_session(FLAT, rig=rig, out_dir=tmp_path / "s", noise="none", specular_albedo=1.0,
                     diffuse_albedo=0.5, single_scatter_albedo=0.0)
    fr = _frames(tmp_path / "s")

    def spec(cond):
        return (fr[(f"{cond}:", "parallel")] - fr[(f"{cond}:", "cross")]).mean(axis=-1)

    sc = spec("full_on")
    r = np.stack([2 * spec(f"gradient_{k}") - sc for k in "xyz"], axis=-1)[12, 12]
    n = r / np.linalg.norm(r) + [0.0, 0.0, 1.0]
    assert _angle_deg(n, [0, 0, 1]) < tol_deg
    # Diffuse normals from the cross-polarized gradients: 2 I_k - I_c is along n.
    dc = fr[("full_on:", "cross")][12, 12, 0]
    g = [2 * fr[(f"gradient_{k}:", "cross")][12, 12, 0] - dc for k in "xyz"]
    assert _angle_deg(g, [0, 0, 1]) < tol_deg


def test_led_sphere_cross_full_on_is_half_the_diffuse_albedo():
    img = _by_tag(render_conditions(FLAT, rig="led-sphere", specular_albedo=1.0,
                                    diffuse_albedo=[0.6, 0.4, 0.3], single_scatter_albedo=0.03))
    np.testing.assert_allclose(img["full_on"].image("cross")[12, 12], [0.3, 0.2, 0.15], rtol=1e-5)
    # Lambertian gradients under the whole sphere: I_k = rho (1/2 + n_k / 3).
    np.testing.assert_allclose(img["grad_z"].image("cross")[12, 12], np.array([0.3, 0.2, 0.15]) * (5 / 6),
                               rtol=1e-5)


def test_tilted_plane_specular_normal_on_led_sphere():
    t = math.radians(20.0)
    cols = np.tile(np.arange(24, dtype=np.float32), (24, 1))
    h = math.tan(t) * cols * 7.0  # rises to the right: n = (-sin t, 0, cos t)
    img = _by_tag(render_conditions(h, rig="led-sphere", specular_albedo=1.0, diffuse_albedo=0.5,
                                    single_scatter_albedo=0.0))

    def s(tag):
        return float((img[tag].image("parallel") - img[tag].image("cross"))[12, 12, 1])

    r = np.array([2 * s(f"grad_{k}") - s("full_on") for k in "xyz"])
    n = r / np.linalg.norm(r) + [0.0, 0.0, 1.0]
    assert _angle_deg(n, [-math.sin(t), 0.0, math.cos(t)]) < 0.5


@pytest.mark.parametrize("rig", ["dome12", "led-sphere"])
def test_energy_no_pixel_reflects_more_than_incident(rig):
    # Under full-on, each source has radiance 1: reflected radiance <= 1 everywhere, even with
    # bright albedos on rough skin (and the polarization states split the light, never add).
    h = generate_skin((96, 96), region="nose", seed=4)
    imgs = _by_tag(render_conditions(h, rig=rig, specular_albedo=1.0, diffuse_albedo=0.9,
                                     single_scatter_albedo=0.06))
    for tag, img in imgs.items():
        total = img.image("none")
        if tag != "point":
            assert float(total.max()) <= 1.0, tag
        assert float(total.min()) >= 0.0, tag
        np.testing.assert_allclose(img.image("parallel") + img.image("cross"), total, rtol=1e-5, atol=1e-7)


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_render_conditions_dtype_and_shape(dtype):
    h = generate_skin((40, 56), region="cheek", seed=2).astype(dtype)
    imgs = render_conditions(h, rig="dome12")
    assert len(imgs) == 8  # full-on, three gradients, three complements, the flash
    for img in imgs:
        for a in (img.specular, img.single_scatter, img.diffuse):
            assert a.shape == (40, 56, 3) and a.dtype == np.float32
            assert np.all(np.isfinite(a))


def test_render_conditions_bad_input():
    with pytest.raises(ValueError, match="height_um"):
        render_conditions(np.zeros(8), rig="dome12")
    with pytest.raises(ValueError, match="diffuse_albedo"):
        render_conditions(FLAT, rig="dome12", diffuse_albedo=np.zeros((3, 3)))
    with pytest.raises(ValueError, match="weights must sum to 1"):
        render_conditions(FLAT, rig="dome12", brdf_lobes=[{"m": 0.1, "weight": 0.5}])


# ---------------------------------------------------------------------------------- camera


def test_camera_noise_statistics():
    cam = CameraModel()
    rng = np.random.default_rng(0)
    flat = np.full((256, 256), 0.25, np.float32)
    out = apply_camera(flat, exposure_s=2.0, camera=cam, noise="realistic", rng=rng)
    signal = 0.5  # full scale
    var = signal / cam.full_well_e + (cam.read_noise_e / cam.full_well_e) ** 2 + (1 / 16383) ** 2 / 12
    assert float(out.mean()) == pytest.approx(signal, abs=1e-4)
    assert float(out.var()) == pytest.approx(var, rel=0.05)
    levels = np.unique(np.round(out * 16383, 3))
    np.testing.assert_allclose(levels, np.round(levels), atol=1e-2)  # 14-bit steps
    assert float(apply_camera(np.full((4, 4), 9.0), exposure_s=1.0, noise="realistic", rng=rng).max()) == 1.0
    np.testing.assert_array_equal(apply_camera(flat, exposure_s=2.0, noise="none"), 2 * flat)
    avg = apply_camera(flat, exposure_s=2.0, camera=CameraModel(averaged_shots=4), noise="realistic", rng=rng)
    assert float(avg.var()) == pytest.approx(var / 4, rel=0.06)


# --------------------------------------------------------------------------------- session


@pytest.fixture(scope="module")
def dome_session(tmp_path_factory):
    h = generate_skin((64, 64), region="forehead", seed=7)
    out = tmp_path_factory.mktemp("sim") / "session"
    path = simulate_session(h, rig="dome12", out_dir=out, region="forehead", motion_px=0.7, seed=3)
    return path, h


def test_session_json_is_valid(dome_session):
    path, _ = dome_session
    m = json.loads(path.read_text())
    assert m["schema"] == "microgeo.capture/1"
    assert m["subject"] == {"id": "S1", "region": "forehead"}
    assert m["rig"]["kind"] == "dome12" and len(m["rig"]["lights"]) == 12
    assert m["camera"] == {"pixel_size_um": 7.0, "width": 64, "height": 64, "black_level": 0.0,
                           "white_level": 1.0, "view": [0.0, 0.0, 1.0]}
    assert len(m["frames"]) == 16
    # One exposure per condition (metered on its parallel frame), shared by both polarizations;
    # the dimmer patterns (gradients, complements) get longer exposures than full-on.
    by_cond: dict = {}
    for f in m["frames"]:
        by_cond.setdefault(f["condition"], set()).add(f["exposure_s"])
    assert all(len(v) == 1 for v in by_cond.values())
    full = by_cond["full_on"].pop()
    assert full > 0 and all(by_cond[f"gradient_{k}_inv"].pop() > full for k in "xyz")
    for f in m["frames"]:
        file = path.parent / f["file"]
        assert file.is_file()
        assert f["sha256"] == sha256_file(file)
        img = read_image(file)
        assert img.pixels.shape == (64, 64, 3) and img.pixel_size_um == 7.0
        assert 0.0 < float(np.percentile(img.pixels, 99.5)) <= 1.0
        if f["condition"] == "point":
            assert len(f["direction"]) == 3
    manifest = pytest.importorskip("services.manifest")
    manifest.validate_manifest(m)


def test_session_ground_truth(dome_session):
    path, h = dome_session
    gt = path.parent / "ground_truth"
    height = read_image(gt / "height.exr", kind="displacement")
    np.testing.assert_array_equal(height.pixels, h)
    assert height.pixel_size_um == 7.0
    normals = read_image(gt / "normals.exr", kind="normal").pixels
    np.testing.assert_allclose(normals, normals_from_height(h, 7.0), atol=1e-6)
    assert read_image(gt / "specular_albedo.exr", kind="specular_albedo").pixels.shape == (64, 64)
    assert read_image(gt / "diffuse_albedo.exr", kind="diffuse_albedo").pixels.shape == (64, 64, 3)
    assert read_image(gt / "single_scatter_albedo.exr", kind="single_scatter_albedo").pixels.shape == (64, 64)
    truth = json.loads((gt / "truth.json").read_text())
    assert truth["brdf"] == {"lobes": [dict(x) for x in brdf.DEFAULT_LOBES], "eta": 1.33}
    frames = json.loads(path.read_text())["frames"]
    offsets = truth["motion"]["frames"]
    assert [o["file"] for o in offsets] == [f["file"] for f in frames]
    assert offsets[0]["offset_px"] == [0.0, 0.0]
    assert any(o["offset_px"] != [0.0, 0.0] for o in offsets)
    assert truth["camera"]["full_well_e"] == 40000.0 and truth["camera"]["noise"] == "realistic"


def test_session_motion_offsets_are_what_the_frames_show(tmp_path):
    import cv2

    h = generate_skin((128, 128), region="cheek", seed=9)
    out = simulate_session(h, rig="led-sphere", out_dir=tmp_path / "m", noise="none", motion_px=2.0, seed=5).parent
    ref = _by_tag(render_conditions(h, rig="led-sphere", seed=np.random.default_rng(
        np.random.SeedSequence(5).spawn(3)[0]), conditions=[Condition("point", direction=tuple(
            load_rig("led-sphere").point_light.direction))]))["point"].image("parallel")[..., 1]
    truth = json.loads((out / "ground_truth" / "truth.json").read_text())
    off = {o["file"]: o["offset_px"] for o in truth["motion"]["frames"]}
    frame = read_image(out / "point_par.exr").pixels[..., 1]
    (dx, dy), _ = cv2.phaseCorrelate(ref.astype(np.float64), frame.astype(np.float64))
    assert dx == pytest.approx(off["point_par.exr"][0], abs=0.15)
    assert dy == pytest.approx(off["point_par.exr"][1], abs=0.15)


def test_session_deterministic_and_olat(tmp_path):
    rig = rig_from_dict({"id": "olat-3", "kind": "olat", "lights": [
        {"id": 0, "direction": [0.0, 0.0, 1.0]}, {"id": 1, "direction": [0.6, 0.0, 0.8]},
        {"id": 2, "direction": [0.0, -0.6, 0.8], "intensity": [0.5, 0.5, 0.5]}]})
    assert isinstance(rig, Rig)
    h = generate_skin((32, 32), region="chin", seed=1)
    a = simulate_session(h, rig=rig, out_dir=tmp_path / "a", seed=2)
    b = simulate_session(h, rig=rig, out_dir=tmp_path / "b", seed=2)
    ma, mb = json.loads(a.read_text()), json.loads(b.read_text())
    assert [f["sha256"] for f in ma["frames"]] == [f["sha256"] for f in mb["frames"]]
    assert [(f["condition"], f.get("light"), f["polarization"]) for f in ma["frames"]] == [
        ("olat", i, p) for i in range(3) for p in ("parallel", "cross")]
    assert "solid_angle_sr" not in ma["rig"]["lights"][0]  # point sources
    manifest = pytest.importorskip("services.manifest")
    manifest.validate_manifest(ma)


def test_session_bad_arguments(tmp_path):
    with pytest.raises(ValueError, match="noise"):
        simulate_session(FLAT, rig="dome12", out_dir=tmp_path / "x", noise="loud")
    with pytest.raises(ValueError, match="region"):
        simulate_session(FLAT, rig="dome12", out_dir=tmp_path / "x", region="knee")
    with pytest.raises(ValueError, match="motion_px"):
        simulate_session(FLAT, rig="dome12", out_dir=tmp_path / "x", motion_px=-1.0)


# ------------------------------------------------------------------------------------- CLI


def test_cli_generate_skin_and_simulate(tmp_path):
    from microgeo.cli import main

    h = tmp_path / "h.exr"
    assert main(["generate-skin", "--region", "temple", "--size", "48", "--out", str(h)]) == 0
    img = read_image(h, kind="displacement")
    assert img.pixels.shape == (48, 48) and img.pixel_size_um == 7.0
    out = tmp_path / "s"
    assert main(["simulate-capture", "--surface", str(h), "--rig", "led-sphere", "--out", str(out),
                 "--noise", "none", "--quiet"]) == 0
    assert len(json.loads((out / "session.json").read_text())["frames"]) == 16
    out2 = tmp_path / "s2"
    assert main(["simulate-capture", "--region", "nose", "--size", "32", "--out", str(out2), "--motion", "0.5",
                 "--seed", "4", "--quiet"]) == 0
    assert json.loads((out2 / "session.json").read_text())["subject"]["region"] == "nose"


def test_cli_simulate_rectangular_patch(tmp_path):
    """``--width``/``--height`` (issue 13): a rectangular patch, its frames and ground truth
    W x H, the manifest's camera too; not with ``--surface``."""
    from microgeo.cli import main

    out = tmp_path / "r"
    assert main(["simulate-capture", "--region", "cheek", "--width", "40", "--height", "24", "--rig", "dome12",
                 "--out", str(out), "--noise", "none", "--quiet"]) == 0
    cam = json.loads((out / "session.json").read_text())["camera"]
    assert (cam["width"], cam["height"]) == (40, 24)
    assert read_image(out / "full_on_par.exr").pixels.shape[:2] == (24, 40)
    assert read_image(out / "ground_truth" / "normals.exr").pixels.shape == (24, 40, 3)
    h = tmp_path / "h.exr"
    assert main(["generate-skin", "--region", "temple", "--size", "16", "--out", str(h)]) == 0
    assert main(["simulate-capture", "--surface", str(h), "--width", "40", "--out", str(tmp_path / "x"),
                 "--quiet"]) == 2


def test_cli_bad_input_exits_2(tmp_path, capsys):
    from microgeo.cli import main

    assert main(["simulate-capture", "--region", "knee", "--out", str(tmp_path / "a"), "--quiet"]) == 2
    assert main(["simulate-capture", "--surface", str(tmp_path / "none.exr"), "--out", str(tmp_path / "a")]) == 2
    assert main(["simulate-capture", "--region", "nose", "--rig", "nope", "--out", str(tmp_path / "a")]) == 2
    err = capsys.readouterr().err
    assert "knee" in err and "none.exr" in err and "nope" in err
