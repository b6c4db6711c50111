"""Motion compensation (issue 18): static sessions are never shifted, moved sessions are
recovered, frames without reliable evidence are refused (services.motion,
services.measure.registration)."""

from __future__ import annotations

import json
import math
from pathlib import Path

import cv2
import numpy as np
import pytest

from services import motion
from services.files import sha256_file
from services.imageio import read_image, write_exr
from services.session import load_session

simulate = pytest.importorskip("services.simulate")
skin = pytest.importorskip("services.skin")


def _texture(shape, seed=0):
    """A skin-like texture: a cross-polarized frame of a simulated patch (grey)."""
    h = skin.generate_skin(shape, region="forehead", seed=seed)
    img = simulate.render_conditions(h, rig="led-sphere", conditions=[simulate.Condition("full_on")],
                                     seed=seed)[0].image("cross")
    return img.mean(-1).astype(np.float32)


def _sphere_rig(n: int):
    """An LED sphere of ``n`` discrete lights (Fibonacci directions over the whole sphere)."""
    from services.rigs import load_rig, rig_from_dict

    i = np.arange(n) + 0.5
    z = 1 - 2 * i / n
    r = np.sqrt(1 - z * z)
    phi = i * math.pi * (3 - math.sqrt(5))
    dirs = np.stack([r * np.cos(phi), r * np.sin(phi), z], 1)
    flash = load_rig("led-sphere").point_light
    return rig_from_dict({"id": f"led-sphere-{n}", "kind": "led-sphere",
                          "lights": [{"id": k, "direction": [float(c) for c in d], "solid_angle_sr": 4 * math.pi / n}
                                     for k, d in enumerate(dirs)],
                          "point_light": {"direction": list(flash.direction), "intensity": [1, 1, 1]}})


def _session(tmp: Path, name: str, *, rig="dome12", size=48, region="forehead", noise="none", seed=1,
             offsets=None, monkeypatch=None, **kw) -> Path:
    """A simulated session; ``offsets`` (N, 2) replaces the simulator's random motion draws, so
    frame k shows the subject moved by exactly ``offsets[k]`` (the simulator's own resampling)."""
    shape = size if isinstance(size, tuple) else (size, size)
    h = skin.generate_skin(shape, region=region, seed=seed)
    out = tmp / name
    if offsets is not None:
        table = np.asarray(offsets, np.float64)

        def fixed(n_frames, motion_px, rng):
            assert n_frames == len(table)
            return table.copy()

        monkeypatch.setattr("services.simulate.session.motion_offsets", fixed)
        kw["motion_px"] = 1.0
    simulate.simulate_session(h, rig=rig, out_dir=out, noise=noise, seed=seed, **kw)
    return out


def _truth(session: Path) -> dict[str, np.ndarray]:
    t = json.loads((session / "ground_truth" / "truth.json").read_text())
    return {o["file"]: np.array(o["offset_px"]) for o in t["motion"]["frames"]}


def _register(session: Path):
    """The motion phase alone (no rendering rounds): registrations of every frame."""
    from services.measure.plan import plan_measurement
    from services.measure.registration import register_frames

    sess = load_session(session)
    plan = plan_measurement(sess, sc_constant="model", compensate_motion=True, brdf_iterations=1,
                            integrable=True, eta=1.33, single_scatter_sigma_px=24.0)
    frames = {f.file: sess.pixels(f) for f in sess.frames}
    aligned, regs = register_frames(sess, frames, plan, None)
    return frames, aligned, regs


def _motion_warnings(rep: dict) -> list[str]:
    return [w for w in rep["warnings"] if "motion not estimated" in w]


# ----------------------------------------------------------------------- the estimator alone


@pytest.mark.parametrize("shift", [(0.3, -0.2), (1.0, 0.0), (-2.0, 3.0), (-2.5, 3.25), (5.6, -5.6)])
def test_estimate_shift_recovers_known_shifts_up_to_the_limit(shift):
    ref = _texture((96, 112), seed=2)
    mov = cv2.warpAffine(ref, np.float64([[1, 0, shift[0]], [0, 1, shift[1]]]), (112, 96),
                         flags=cv2.INTER_LANCZOS4, borderMode=cv2.BORDER_REFLECT_101)
    reg = motion.estimate_shift(mov, ref)
    assert reg.status == "applied", reg
    # OpenCV places samples at 1/32 px: the shift is known to 0.016 px per axis
    assert math.hypot(reg.shift_px[0] - shift[0], reg.shift_px[1] - shift[1]) < 0.1, reg.shift_px


def test_identical_frames_are_static_and_their_shift_exactly_zero():
    ref = _texture((80, 80), seed=3)
    reg = motion.estimate_shift(ref.copy(), ref)
    assert reg.status == "static" and reg.shift_px == (0.0, 0.0)
    assert np.array_equal(reg.warp, np.eye(2, 3))
    assert motion.warp_to_reference(ref, reg.warp) is ref  # not resampled at all


def test_a_frame_of_noise_is_refused_not_shifted():
    ref = _texture((96, 96), seed=4)
    noise = np.random.default_rng(0).random(ref.shape).astype(np.float32) * float(ref.max())
    reg = motion.estimate_shift(noise, ref)
    assert reg.status == "refused" and reg.shift_px == (0.0, 0.0)
    assert "correlation" in reg.reason


def test_the_limit_is_in_pixels_whatever_the_frame_size():
    # 1024 x 768: the old limit (5 % of the frame, 51 px) let 12 to 20 px garbage shifts through
    ref = _texture((768, 1024), seed=5)
    far = motion.shift_image(ref, 11.0, -6.5)  # the subject moved by (-11, 6.5): 12.8 px
    reg = motion.estimate_shift(far, ref)
    assert reg.status == "refused" and reg.shift_px == (0.0, 0.0)
    assert "beyond" in reg.reason
    # within the limit on the same large frame: found on the reduced level, refined in windows
    near = motion.shift_image(ref, -6.25, 4.5)  # moved by (6.25, -4.5)
    reg = motion.estimate_shift(near, ref)
    assert reg.status == "applied" and reg.windows == 9
    assert reg.shift_px == pytest.approx((6.25, -4.5), abs=0.02)
    # a configured limit
    strict = motion.Thresholds(max_shift_px=5.0)
    assert motion.estimate_shift(near, ref, thresholds=strict).status == "refused"
    with pytest.raises(ValueError, match="max_shift_px"):
        motion.Thresholds(max_shift_px=0.0)


def test_shifts_below_the_noise_are_none():
    ref = _texture((96, 96), seed=6)
    tiny = motion.shift_image(ref, -0.03, 0.02)  # moved by (0.03, -0.02)
    reg = motion.estimate_shift(tiny, ref)
    assert reg.estimate_px == pytest.approx((0.03, -0.02), abs=0.01)
    assert reg.status == "static" and reg.shift_px == (0.0, 0.0)


def test_register_leaves_its_inputs_alone():
    # cv2.phaseCorrelate (OpenCV 4.14) multiplies its inputs by the window in place; the
    # session's shared normalized reference degraded with every registration
    ref = motion.normalize_contrast(_texture((64, 64), seed=7))
    mov = motion.shift_image(ref, 0.5, 0.25)
    ref0, mov0 = ref.copy(), mov.copy()
    first = motion.register(mov, ref, normalized=True).shift_px
    for _ in range(3):
        again = motion.register(mov, ref, normalized=True).shift_px
    assert np.array_equal(ref, ref0) and np.array_equal(mov, mov0)
    assert again == first


# ------------------------------------------------------------------- static sessions, in full


@pytest.mark.parametrize("case", [
    {"rig": "dome12", "region": "forehead", "size": 48},
    {"rig": "dome12", "region": "cheek", "size": (40, 56), "complements": False},
    {"rig": "led-sphere", "region": "nose", "size": 48, "noise": "realistic", "seed": 2},
], ids=["dome12-forehead", "dome12-cheek-no-complements", "led-sphere-nose-realistic"])
def test_static_session_is_never_shifted_and_measures_as_without_motion(tmp_path, case):
    from services.measure import process_session

    s = _session(tmp_path, "s", **case)
    rep = process_session(s, tmp_path / "m", brdf_iterations=1)
    frames = rep["motion"]["frames"]
    assert set(frames) == {f["file"] for f in json.loads((s / "session.json").read_text())["frames"]}
    for name, entry in frames.items():
        assert entry["shift_px"] == [0.0, 0.0], (name, entry)
        assert entry["status"] in ("reference", "static"), (name, entry)
    assert rep["motion"]["max_shift_px"] == 0.0 and rep["motion"]["applied"] == []
    assert not _motion_warnings(rep)
    process_session(s, tmp_path / "n", brdf_iterations=1, compensate_motion=False)
    for name in ("normals.exr", "diffuse_normals.exr", "displacement.exr", "specular_albedo.exr"):
        assert np.array_equal(read_image(tmp_path / "m" / name).pixels, read_image(tmp_path / "n" / name).pixels), name


@pytest.mark.parametrize("case", [
    {"rig": "sphere-40", "region": "chin", "size": 64},
    {"rig": "sphere-400", "region": "forehead", "size": 64, "seed": 3},
    {"rig": "led-sphere", "region": "eyelid", "size": (72, 160), "seed": 4},
    {"rig": "dome12", "region": "temple", "size": 128, "noise": "realistic", "seed": 5},
    {"rig": "led-sphere", "region": "cheek", "size": 256, "seed": 6},
], ids=["sphere40-chin", "sphere400-forehead", "led-sphere-eyelid-72x160", "dome12-temple-128-realistic",
        "led-sphere-cheek-256"])
def test_static_sessions_over_rigs_surfaces_densities_and_sizes_have_every_shift_zero(tmp_path, case):
    case = dict(case)
    if case["rig"].startswith("sphere-"):
        case["rig"] = _sphere_rig(int(case["rig"][7:]))
    s = _session(tmp_path, "s", **case)
    frames, aligned, regs = _register(s)
    for name, reg in regs.items():
        assert reg.shift_px == (0.0, 0.0), (name, reg)
        assert reg.status in ("reference", "static", "pending"), (name, reg)
        assert aligned[name] is frames[name]  # exactly the frame as captured


# --------------------------------------------------------------------- moved sessions, in full


def test_known_integer_and_subpixel_shifts_are_recovered(tmp_path, monkeypatch):
    from services.measure import process_session

    # full_on par/cross, grad_x/y/z par/cross, complements par/cross, point par/cross
    offsets = [(0, 0), (1, 0), (-2, 1), (0.5, -0.25), (3, -3), (-1.75, 0.6), (0, 4), (2.3, 2.3),
               (-5.6, 5.6), (0.2, 0.1), (6, 0), (-0.8, -3.1), (1.4, -0.4), (-3.3, -2.2), (2, 2), (-0.6, 1.2)]
    s = _session(tmp_path, "s", rig="led-sphere", region="forehead", size=112, seed=8, offsets=offsets,
                 monkeypatch=monkeypatch)
    truth = _truth(s)
    rep = process_session(s, tmp_path / "ex", brdf_iterations=1)
    for name, entry in rep["motion"]["frames"].items():
        err = math.hypot(*(np.array(entry["shift_px"]) - truth[name]))
        assert err < 0.1, (name, entry, truth[name])
        if math.hypot(*truth[name]) >= 0.2:
            assert entry["status"] == "applied", (name, entry)
    assert not _motion_warnings(rep)
    assert rep["motion"]["max_shift_px"] == pytest.approx(math.hypot(5.6, 5.6), abs=0.1)


def test_grey_session_registers_the_flash_to_its_rendering(tmp_path, monkeypatch):
    """Without colour the flash frame has no reflection-free comparison with its cross frame:
    it is registered to renderings of itself in the BRDF rounds. Moved frames are recovered,
    frames that did not move stay exactly as captured."""
    from services.measure import process_session

    offsets = np.zeros((16, 2))
    offsets[[1, 3, 8, 14]] = [(1.5, -0.5), (-2.25, 1.0), (0.75, 0.75), (1.25, -2.0)]  # point_par last
    s = _session(tmp_path, "s", rig="led-sphere", region="cheek", size=112, seed=13, offsets=offsets,
                 monkeypatch=monkeypatch)
    data = json.loads((s / "session.json").read_text())
    for f in data["frames"]:
        px = read_image(s / f["file"]).pixels
        write_exr(s / f["file"], px.mean(axis=-1).astype(np.float32), kind="image", pixel_size_um=7.0)
        f["sha256"] = sha256_file(s / f["file"])
    (s / "session.json").write_text(json.dumps(data))
    truth = _truth(s)
    rep = process_session(s, tmp_path / "ex", brdf_iterations=1)
    frames = rep["motion"]["frames"]
    assert frames["point_par.exr"]["method"] == "registered to a rendering of the frame"
    for name, entry in frames.items():
        if not truth[name].any():
            assert entry["shift_px"] == [0.0, 0.0], (name, entry)
        else:
            assert entry["status"] == "applied", (name, entry)
            assert math.hypot(*(np.array(entry["shift_px"]) - truth[name])) < 0.1, (name, entry, truth[name])
    assert not _motion_warnings(rep)


def test_random_motion_is_recovered_on_dome12_with_and_without_complements(tmp_path):
    for comp in (True, False):
        s = _session(tmp_path, f"s{comp}", rig="dome12", region="cheek", size=96, seed=9, motion_px=2.0,
                     complements=comp)
        truth = _truth(s)
        _, _, regs = _register(s)
        for name, reg in regs.items():
            if reg.status == "pending":  # registered to renderings later (flash, no complements)
                continue
            assert math.hypot(*(np.array(reg.shift_px) - truth[name])) < 0.1, (comp, name, reg, truth[name])


def test_shifts_beyond_the_limit_are_refused_with_a_warning(tmp_path, monkeypatch):
    offsets = np.zeros((16, 2))
    offsets[3] = (11.0, -4.0)  # grad_x_cross: beyond 8 px
    offsets[5] = (3.0, 1.0)  # grad_y_cross: within
    s = _session(tmp_path, "s", rig="led-sphere", region="nose", size=96, seed=10, offsets=offsets,
                 monkeypatch=monkeypatch)
    _, _, regs = _register(s)
    assert regs["grad_x_cross.exr"].status == "refused" and regs["grad_x_cross.exr"].shift_px == (0.0, 0.0)
    assert "beyond" in regs["grad_x_cross.exr"].reason
    assert regs["grad_y_cross.exr"].shift_px == pytest.approx((3.0, 1.0), abs=0.1)
    assert all(r.shift_px == (0.0, 0.0) for k, r in regs.items() if k not in ("grad_y_cross.exr",))


# ------------------------------------------------------------------------ frames of noise, in full


def test_a_frame_of_noise_in_a_session_is_refused_and_warned_about(tmp_path):
    from services.measure import process_session

    s = _session(tmp_path, "s", rig="dome12", region="forehead", size=64, seed=11)
    data = json.loads((s / "session.json").read_text())
    rng = np.random.default_rng(1)
    for name in ("grad_y_cross.exr", "grad_x_inv_par.exr"):
        px = read_image(s / name).pixels
        write_exr(s / name, (rng.random(px.shape) * float(px.mean())).astype(np.float32), kind="image",
                  pixel_size_um=7.0)
        for f in data["frames"]:
            if f["file"] == name:
                f["sha256"] = sha256_file(s / name)
    (s / "session.json").write_text(json.dumps(data))
    rep = process_session(s, tmp_path / "ex", brdf_iterations=1)
    frames = rep["motion"]["frames"]
    warned = _motion_warnings(rep)
    # the noise frames, and grad_x_par (its complement is noise: no like-with-like reference)
    for name in ("grad_y_cross.exr", "grad_x_inv_par.exr", "grad_x_par.exr"):
        assert frames[name]["status"] == "refused" and frames[name]["shift_px"] == [0.0, 0.0], frames[name]
        assert frames[name]["reason"]
        assert any(w.startswith(f"frame {name}:") for w in warned), warned
    # the flash frame's prediction is rendered from normals the noise spoiled: refused, or static
    assert set(rep["motion"]["refused"]) - {"point_par.exr"} == {"grad_y_cross.exr", "grad_x_inv_par.exr",
                                                                 "grad_x_par.exr"}
    for name, entry in frames.items():
        assert entry["shift_px"] == [0.0, 0.0], (name, entry)
    assert rep["motion"]["thresholds"]["max_shift_px"] == motion.MAX_SHIFT_PX


# ---------------------------------------------------------- frames not held (issue 13, streaming)


@pytest.mark.parametrize("shape", [(61, 47, 3), (90, 33)])
def test_a_shift_applied_per_row_block_is_the_whole_frame_shift_bit_for_bit(shape):
    img = np.random.default_rng(4).random(shape, dtype=np.float32)
    for dx, dy in [(0.37, -1.61), (-3.2, 2.9), (0.0, 0.4), (1.3, 0.0), (2.0, -1.0)]:
        whole = motion.shift_rows(lambda lo, hi: img[lo:hi], shape, dx, dy, 0, shape[0])  # one block
        np.testing.assert_array_equal(motion.shift_image(img, dx, dy), whole)
        for rows in (1, 5, 16, 64):
            reads: list[tuple[int, int]] = []

            def read(lo, hi, reads=reads):
                reads.append((lo, hi))
                return img[lo:hi]

            parts = [motion.shift_rows(read, shape, dx, dy, y0, min(y0 + rows, shape[0]))
                     for y0 in range(0, shape[0], rows)]
            np.testing.assert_array_equal(np.concatenate(parts), whole)
            # each block reads itself and the interpolation's margin only (3 + 4 rows beyond dy)
            assert max(hi - lo for lo, hi in reads) <= rows + 7 + 1, (rows, reads)


def test_frame_summaries_register_a_session_as_its_whole_frames(tmp_path):
    s = _session(tmp_path, "m", size=96, seed=4, motion_px=1.5)
    sess = load_session(s)
    frames = {f.file: sess.pixels(f) for f in sess.frames}
    ref, cref = sess.frame("full_on", "parallel").file, sess.frame("full_on", "cross").file
    same = {sess.frame("point", "parallel").file: sess.frame("point", "cross").file}
    kw = {"reference": ref, "cross_reference": cref,
          "cross": {f.file for f in sess.frames if f.polarization == "cross"},
          "pairs": [(sess.frame(f"gradient_{k}", "parallel").file, sess.frame(f"gradient_{k}_inv", "parallel").file)
                    for k in "xyz"], "same_condition": same}
    whole = motion.compensate_motion(frames, **kw)
    held = {ref, cref, *same, *same.values()}
    summaries = {k: v if k in held else motion.FrameSummary(v) for k, v in frames.items()}
    summed = motion.compensate_motion(summaries, **kw)
    assert sum(r.status == "applied" for r in whole.values()) >= 8
    for k, r in whole.items():
        assert np.array_equal(summed[k].warp, r.warp) and summed[k].status == r.status, k
        assert summed[k].correlation == r.correlation or math.isnan(r.correlation), k
    # a region beyond the summary's windows is read (mirrored) from the frame
    key = next(k for k in frames if k not in held)
    summary = motion.FrameSummary(frames[key], read_region=lambda y0, y1, x0, x1: frames[key][y0:y1, x0:x1])
    np.testing.assert_array_equal(summary.region(-20, 100, 0, 10)[0],
                                  motion.crop_region(frames[key].mean(-1), -20, 100, 0, 10))
    with pytest.raises(ValueError, match="beyond the frame's summary windows"):
        motion.FrameSummary(frames[key]).region(-20, 100, 0, 10)
    with pytest.raises(TypeError, match="must be given whole"):
        motion.compensate_motion({**summaries, cref: summaries[key]}, **kw)
