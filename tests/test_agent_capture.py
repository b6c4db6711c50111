"""Capture sequences with the simulated dome and camera: valid sessions, and faults on the
simulated USB device that give clear errors and leave no partial session in the spool."""

from __future__ import annotations

import json

import numpy as np
import pytest

from capture_agent import protocol as P
from capture_agent.camera import CameraError, SimulatedCamera
from capture_agent.channels import channel_layout, classify_pattern
from capture_agent.dome import (
    Dome,
    DomeDisconnectedError,
    DomeError,
    DomeHardwareError,
    DomeProtocolError,
    DomeTimeoutError,
)
from capture_agent.sequences import build_sequence, capture_session, shot_pattern
from capture_agent.simdome import SimulatedDomeBackend
from capture_agent.spool import Spool, SpoolState
from services.rigs import load_rig, rig_from_dict


@pytest.fixture(scope="module")
def dome12():
    return load_rig("dome12")


def _rig_dome(rig, **kw):
    backend = SimulatedDomeBackend(n_lights=channel_layout(rig).n_channels, time_scale=0.0)
    return backend, Dome.open(backend=backend, rig=rig, backoff_s=0.0, **kw)


def test_dome12_gradient_sequence(dome12):
    shots = build_sequence(dome12)
    conds = ("full_on", "gradient_x", "gradient_y", "gradient_z", "gradient_x_inv", "gradient_y_inv", "gradient_z_inv")
    assert [(s.condition, s.polarization) for s in shots] == [
        (c, p) for p in ("parallel", "cross") for c in conds
    ] + [("point", "parallel"), ("point", "cross")]
    assert len(build_sequence(dome12, complements=False)) == 10
    layout = channel_layout(dome12)
    assert layout.n_channels == 13 and layout.flash == 12
    for s in shots:
        c = classify_pattern(layout, shot_pattern(layout, s))
        assert (c["condition"], c["polarization"]) == (s.condition, s.polarization)
    gx = next(s for s in shots if s.condition == "gradient_x")
    d = np.array([li.direction for li in dome12.lights])
    np.testing.assert_allclose(gx.weights[:12], (1 + d[:, 0]) / 2)
    assert gx.weights[12] == 0.0


def test_led_sphere_sequence_has_complements():
    rig = load_rig("led-sphere")
    shots = build_sequence(rig)
    conds = {s.condition for s in shots}
    assert {"gradient_x_inv", "gradient_y_inv", "gradient_z_inv", "point"} <= conds
    assert len(shots) == 16 and channel_layout(rig).n_channels == 157


def test_olat_sequence(dome12):
    shots = build_sequence(dome12, kind="olat", flash=False)
    assert len(shots) == 24 and {s.light for s in shots} == set(range(12))
    layout = channel_layout(dome12)
    c = classify_pattern(layout, shot_pattern(layout, shots[5]))
    assert c == {"condition": "olat", "polarization": "parallel", "light": 5, "scale": 1.0}
    with pytest.raises(ValueError, match="no 'olat' sequence"):
        build_sequence(load_rig("led-sphere"), kind="olat")


def test_drive_levels_compensate_calibrated_intensity():
    rig = rig_from_dict({"kind": "olat", "id": "three", "lights": [
        {"id": 0, "direction": [0, 0, 1], "solid_angle_sr": 0.2, "intensity": [1, 1, 1]},
        {"id": 1, "direction": [0.6, 0, 0.8], "solid_angle_sr": 0.2, "intensity": [0.5, 0.5, 0.5]},
        {"id": 7, "direction": [-0.6, 0, 0.8], "solid_angle_sr": 0.2, "intensity": [2, 2, 2]}]})
    layout = channel_layout(rig)
    # An olat rig's gradient conditions are not its sequence, but the drive rule is the same.
    from capture_agent.sequences import Shot

    pat = shot_pattern(layout, Shot("f.exr", "full_on", "cross", (1.0, 1.0, 1.0), 0.01))
    assert pat.intensities == (32768, 65535, 16384)  # each light emits as the dimmest does
    c = classify_pattern(layout, pat)
    assert c["condition"] == "full_on" and c["scale"] == pytest.approx(0.5, rel=1e-4)
    first = build_sequence(rig)[0]
    assert first.condition == "olat" and first.light == 0 and first.intensity == (1.0, 1.0, 1.0)


def test_capture_dome12_session_is_valid(tmp_path, dome12):
    from services.manifest import validate_manifest
    from services.session import load_session

    backend, dome = _rig_dome(dome12)
    camera = SimulatedCamera(dome, dome12, size=64, region="forehead", seed=3)
    with Spool(tmp_path / "agent") as spool:
        s = capture_session(dome, camera, dome12, spool, subject="S1", region="forehead", station="rig-a")
        assert s.state == SpoolState.spooled and s.client_session_id.startswith("rig-a/")
        manifest = json.loads((s.folder / "session.json").read_text())
        validate_manifest(manifest)
        sess = load_session(s.folder)  # sha256, sizes, not saturated, not black
        assert len(sess.frames) == 16 and (sess.width, sess.height) == (64, 64)
        assert sess.frame("gradient_x_inv", "cross") is not None
        assert manifest["rig"]["kind"] == "dome12" and len(manifest["rig"]["lights"]) == 12
        point = sess.frame("point", "parallel")
        assert point.direction == pytest.approx(dome12.point_light.direction)
        assert manifest["capture"]["dome"]["serial"] == "SIM-0001"
        # the sensor's noise is declared (the exemplar check's noise model reads it)
        from services.measure_check import _camera_model

        assert _camera_model(sess) == {"source": "session.json camera", "noise": "realistic",
                                       "full_well_e": camera.camera_model.full_well_e,
                                       "read_noise_e": camera.camera_model.read_noise_e, "bits": 14,
                                       "averaged_shots": 1}
        # Polarization difference is positive under full-on; the x gradient is brighter on
        # normals facing +x (specular reflection moves with the normal).
        par, cross = sess.pixels(sess.frame("full_on", "parallel")), sess.pixels(sess.frame("full_on", "cross"))
        assert float(np.mean(par - cross)) > 0
        assert len(spool.sessions()) == 1 and not list(spool.incoming_dir.iterdir())
    # The dome showed each shot's pattern for its exposure, and was switched off at the end.
    assert len(backend.dome.exposure_log) == 16
    assert [us for _, us in backend.dome.exposure_log] == [round(f.exposure_s * 1e6) for f in sess.frames]
    assert sum(backend.dome.pattern().intensities) == 0
    dome.close()


def test_simulated_camera_follows_the_dome(dome12):
    from services import simulate

    _, dome = _rig_dome(dome12)
    cam = SimulatedCamera(dome, dome12, size=32, noise="none")
    layout = channel_layout(dome12)
    shots = {(s.condition, s.polarization): s for s in build_sequence(dome12)}
    frames = {}
    for key in (("full_on", "cross"), ("gradient_x", "parallel"), ("point", "parallel")):
        dome.set_pattern(shot_pattern(layout, shots[key]))
        dome.trigger(0.01)
        frames[key] = cam.capture(0.01)
    ref = simulate.render_conditions(cam.height_um, rig=dome12, conditions=[simulate.Condition("gradient_x")],
                                     specular_albedo=cam.albedo[0], diffuse_albedo=cam.albedo[1],
                                     single_scatter_albedo=cam.albedo[2])[0]
    expected = ref.image("parallel") * 0.01 * cam.camera_model.sensitivity
    np.testing.assert_allclose(frames[("gradient_x", "parallel")], expected, rtol=1e-5, atol=1e-7)
    assert float(np.max(cam.capture(0.01))) == 0.0  # no TRIGGER: the dome stayed dark
    dome.all_off()
    dome.trigger(0.01)
    assert float(np.max(cam.capture(0.01))) == 0.0  # all lights off: dark frame
    # A mixed pattern (two lights, one parallel one cross) is the sum of one-light images.
    pat = P.Pattern((65535, 0, 0, 0, 65535) + (0,) * 8,
                    (P.Polarizer.PARALLEL, *[P.Polarizer.OFF] * 3, P.Polarizer.CROSS, *[P.Polarizer.OFF] * 8))
    dome.set_pattern(pat)
    dome.trigger(0.01)
    mixed = cam.capture(0.01)
    one = cam._render(simulate.Condition("olat", light=0)).image("parallel")
    four = cam._render(simulate.Condition("olat", light=4)).image("cross")
    np.testing.assert_allclose(mixed, (one + four) * 0.01 * cam.camera_model.sensitivity, rtol=1e-5, atol=1e-7)
    dome.close()


def test_capture_led_sphere_and_olat(tmp_path, dome12):
    from services.session import load_session

    rig = load_rig("led-sphere")
    _, dome = _rig_dome(rig)
    with Spool(tmp_path / "agent") as spool:
        s = capture_session(dome, SimulatedCamera(dome, rig, size=32), rig, spool, subject="S2", region="nose")
        sess = load_session(s.folder)
        assert len(sess.frames) == 16 and sess.frame("gradient_z_inv", "cross") is not None
        assert "lights" not in sess.manifest["rig"]  # a continuous sphere
        dome.close()
        _, dome = _rig_dome(dome12)
        s2 = capture_session(dome, SimulatedCamera(dome, dome12, size=32), dome12, spool, subject="S2",
                             region="nose", kind="olat", flash=False)
        sess2 = load_session(s2.folder)
        assert len(sess2.frames) == 24 and {f.light for f in sess2.frames} == set(range(12))
        assert len(spool.sessions()) == 2
    dome.close()


class _FaultAfter:
    """A camera that injects a dome fault when the ``n``-th frame is taken."""

    def __init__(self, camera, backend, n, fault, **kw):
        self.camera, self.backend, self.n, self.fault, self.kw = camera, backend, n, fault, kw
        self.count = 0

    def info(self):
        return self.camera.info()

    def capture(self, exposure_s):
        self.count += 1
        if self.count == self.n:
            if self.fault == "camera":
                raise CameraError("the camera's card is full")
            if self.fault == "interlock":
                self.backend.dome.hardware_fault = P.ErrorCode.INTERLOCK
            else:
                self.backend.inject(self.fault, **self.kw)
        return self.camera.capture(exposure_s)


@pytest.mark.parametrize("fault, kw, error, match", [
    ("unplug", {}, DomeDisconnectedError, "disconnected"),
    ("stall", {"count": -1}, DomeProtocolError, "stalled"),
    ("timeout", {"count": -1}, DomeTimeoutError, "did not answer"),
    ("garbage", {"count": -1}, DomeProtocolError, "bad answer"),
    ("interlock", {}, DomeHardwareError, "interlock"),
    ("camera", {}, CameraError, "card is full"),
])
def test_faults_mid_capture_leave_no_partial_session(tmp_path, dome12, fault, kw, error, match):
    backend, dome = _rig_dome(dome12)
    camera = _FaultAfter(SimulatedCamera(dome, dome12, size=16, noise="none"), backend, 4, fault, **kw)
    with Spool(tmp_path / "agent") as spool:
        with pytest.raises(error, match=match):
            capture_session(dome, camera, dome12, spool, subject="S1", region="forehead")
        assert spool.sessions() == []
        assert list(spool.incoming_dir.iterdir()) == [] and list(spool.sessions_dir.iterdir()) == []
    if fault == "interlock":  # the error is a DomeError with the device's code
        assert issubclass(error, DomeError)
    dome.close()


def test_cli_capture_simulated(tmp_path, monkeypatch, capsys):
    from microgeo.cli import main

    for key in ("MICROGEO_API_URL", "MICROGEO_TOKEN"):
        monkeypatch.delenv(key, raising=False)
    monkeypatch.setenv("MICROGEO_AGENT_HOME", str(tmp_path / "agent"))
    assert main(["agent", "capture", "--rig", "dome12", "--simulated", "--subject", "S9", "--region", "Cheek",
                 "--size", "32"]) == 0
    out = capsys.readouterr().out
    assert "16 frames" in out
    with Spool(tmp_path / "agent") as spool:
        (s,) = spool.sessions()
        assert json.loads((s.folder / "session.json").read_text())["subject"] == {"id": "S9", "region": "cheeks"}
    assert main(["agent", "status"]) == 0
    assert "spooled" in capsys.readouterr().out
    assert main(["agent", "push"]) == 2  # no token configured: one-line error
    assert "MICROGEO_TOKEN" in capsys.readouterr().err
    assert main(["agent", "capture", "--rig", "nope", "--simulated", "--subject", "S", "--region", "nose"]) == 2
