"""services.manifest: the session.json validator (SPEC section 4)."""

from __future__ import annotations

import copy
import re

import pytest

from services.errors import InvalidInput
from services.manifest import (
    REGIONS,
    ManifestError,
    check_file_name,
    example_manifest,
    manifest_size_limit,
    normalize_region,
    validate_manifest,
)


def _with(path: str, value, base=None):
    m = copy.deepcopy(base or example_manifest(4))
    node = m
    keys = path.split(".")
    for k in keys[:-1]:
        node = node[int(k)] if isinstance(node, list) else node[k]
    last = keys[-1]
    if value is _DELETE:
        del node[last]
    elif isinstance(node, list):
        node[int(last)] = value
    else:
        node[last] = value
    return m


_DELETE = object()


def test_validate_manifest_example_is_valid_and_normalized():
    m = example_manifest(4)
    m["subject"]["region"] = "Cheek"
    m["frames"][0]["sha256"] = "AB" * 32
    m["rig"]["lights"][0]["direction"] = [0.0, 0.0, 1.004]
    m["extra"] = {"kept": True}
    out = validate_manifest(m)
    assert out["subject"]["region"] == "cheeks"
    assert out["frames"][0]["sha256"] == "ab" * 32
    assert out["rig"]["lights"][0]["direction"] == [0.0, 0.0, 1.0]
    assert out["extra"] == {"kept": True}
    assert m["subject"]["region"] == "Cheek"  # the input is not changed


def test_validate_manifest_led_sphere_may_omit_lights():
    m = _with("rig", {"id": "sphere-1", "kind": "led-sphere"})
    assert validate_manifest(m)["rig"]["kind"] == "led-sphere"


def test_validate_manifest_olat_and_point_frames():
    m = example_manifest(2)
    m["rig"] = {
        "id": "olat-1",
        "kind": "olat",
        "lights": [
            {"id": 7, "direction": [0.6, 0.0, 0.8]},
            {"id": "b", "direction": [0.0, 0.6, 0.8], "solid_angle_sr": 0.01},
        ],
    }
    m["frames"][0].update(condition="olat", light=7)
    m["frames"][1].update(condition="point", direction=[0, 0.6, 0.8], polarization="cross")
    out = validate_manifest(m)
    assert out["frames"][1]["direction"] == pytest.approx([0, 0.6, 0.8])


@pytest.mark.parametrize(
    ("path", "value", "field"),
    [
        ("schema", "microgeo.capture/2", "schema"),
        ("client_session_id", "", "client_session_id"),
        ("client_session_id", "x" * 201, "client_session_id"),
        ("client_session_id", 17, "client_session_id"),
        ("subject.id", "", "subject.id"),
        ("subject.region", "elbow", "subject.region"),
        ("subject", "S1", "subject"),
        ("rig.kind", "dome13", "rig.kind"),
        ("rig.id", None, "rig.id"),
        ("rig.lights", _DELETE, "rig.lights"),
        ("rig.lights.0.direction", [0, 0, 2], "rig.lights[0].direction"),
        ("rig.lights.0.direction", [0, 1], "rig.lights[0].direction"),
        ("rig.lights.0.solid_angle_sr", 0, "rig.lights[0].solid_angle_sr"),
        ("rig.lights.0.solid_angle_sr", -1.0, "rig.lights[0].solid_angle_sr"),
        ("camera.pixel_size_um", 0, "camera.pixel_size_um"),
        ("camera.pixel_size_um", 5000, "camera.pixel_size_um"),
        ("camera.width", 0, "camera.width"),
        ("camera.height", 1.5, "camera.height"),
        ("camera.white_level", 0.0, "camera.white_level"),
        ("camera.view", [1, 0, 0], "camera.view"),
        ("frames", [], "frames"),
        ("frames.1.condition", "gradient_q", "frames[1].condition"),
        ("frames.1.polarization", "circular", "frames[1].polarization"),
        ("frames.1.sha256", "abc", "frames[1].sha256"),
        ("frames.1.exposure_s", 0, "frames[1].exposure_s"),
        ("frames.1.file", "../../etc/passwd", "frames[1].file"),
        ("frames.1.file", "/etc/passwd", "frames[1].file"),
        ("frames.1.file", "sub\\dir.exr", "frames[1].file"),
        ("frames.1.file", ".hidden.exr", "frames[1].file"),
        ("frames.1.file", "nul\x00.exr", "frames[1].file"),
        ("frames.1.file", "C:evil.exr", "frames[1].file"),
        ("frames.1.file", "frame_000.exr", "frames[1].file"),  # duplicate of frames[0]
        (
            "frames.1.file",
            "FRAME_000.EXR",
            "frames[1].file",
        ),  # same name on a case-insensitive disk
        ("frames.1.file", "", "frames[1].file"),
    ],
)
def test_validate_manifest_refuses_naming_the_field(path, value, field):
    with pytest.raises(ManifestError) as info:
        validate_manifest(_with(path, value))
    assert str(info.value).startswith(f"{field}: "), str(info.value)
    assert isinstance(info.value, InvalidInput)


def test_validate_manifest_condition_message_matches_the_spec_example():
    m = example_manifest(4)
    m["frames"][3]["condition"] = "gradient_q"
    with pytest.raises(
        InvalidInput, match=r"^frames\[3\]\.condition: 'gradient_q' is not a known condition"
    ):
        validate_manifest(m)


def test_validate_manifest_olat_light_must_be_in_the_rig():
    m = example_manifest(1)
    m["frames"][0].update(condition="olat", light=5)
    with pytest.raises(ManifestError, match=r"frames\[0\]\.light: 5 is not the id"):
        validate_manifest(m)
    m["frames"][0].pop("light")
    with pytest.raises(ManifestError, match=r"frames\[0\]\.light: is required"):
        validate_manifest(m)


def test_validate_manifest_point_needs_direction():
    m = example_manifest(1)
    m["frames"][0]["condition"] = "point"
    with pytest.raises(ManifestError, match=r"frames\[0\]\.direction"):
        validate_manifest(m)


def test_validate_manifest_lists_every_error():
    m = example_manifest(2)
    m["schema"] = "nope"
    m["frames"][0]["condition"] = "x"
    m["frames"][1]["polarization"] = "y"
    with pytest.raises(ManifestError) as info:
        validate_manifest(m)
    assert len(info.value.errors) == 3
    assert "(and 2 more)" in str(info.value)


def test_validate_manifest_frame_limit():
    with pytest.raises(ManifestError, match="frames: lists 5 frames; the limit is 4"):
        validate_manifest(example_manifest(5), max_frames=4)


@pytest.mark.parametrize("data", [None, [], "session", 3])
def test_validate_manifest_not_an_object(data):
    with pytest.raises(ManifestError, match="^manifest: must be a JSON object"):
        validate_manifest(data)


@pytest.mark.parametrize(
    ("alias", "name"),
    [
        ("temple", "temples"),
        ("Upper-Eyelid", "upper_eyelids"),
        ("eyelid", "upper_eyelids"),
        ("NOSE", "nose"),
        ("cheeks", "cheeks"),
    ],
)
def test_normalize_region_aliases(alias, name):
    assert normalize_region(alias) == name
    assert name in REGIONS


@pytest.mark.parametrize("name", ["a.exr", "grad_x_par.exr", "frame 01.exr", "é.exr"])
def test_check_file_name_accepts_plain_names(name):
    assert check_file_name(name) == name


@pytest.mark.parametrize(
    "name", ["..", "a/../b", "a/b", "\\\\server\\x", "x.exr ", "x.", " x", "a\nb", "x" * 256]
)
def test_check_file_name_refuses(name):
    with pytest.raises(ValueError):
        check_file_name(name)


def test_manifest_size_limit_follows_settings(workspace):
    assert manifest_size_limit(workspace) == workspace.max_manifest_bytes
    assert manifest_size_limit() == workspace.max_manifest_bytes


@pytest.mark.parametrize("light", [[1], {"id": 0}, 0.5, None])
def test_validate_manifest_olat_light_of_the_wrong_type(light):
    m = example_manifest(1)
    m["frames"][0].update(condition="olat", light=light)
    with pytest.raises(ManifestError, match=r"^frames\[0\]\.light"):
        validate_manifest(m)


@pytest.mark.parametrize(
    ("path", "value", "field"),
    [
        ("client_session_id", "rig\x00a", "client_session_id"),
        ("subject.id", "S\ud800", "subject.id"),
        ("rig.id", "a\x00", "rig.id"),
        ("extra", {"k": ["ok", "bad\x00"]}, "extra.k[1]"),
    ],
)
def test_validate_manifest_refuses_text_no_database_stores(path, value, field):
    with pytest.raises(ManifestError, match=rf"^{re.escape(field)}: contains a NUL"):
        validate_manifest(_with(path, value))


def test_validate_manifest_refuses_deep_nesting():
    deep: list = []
    node = deep
    for _ in range(100):
        node.append([])
        node = node[0]
    with pytest.raises(ManifestError, match="nested deeper than"):
        validate_manifest(_with("extra", deep))


def test_the_models_accept_what_the_validator_accepts():
    """services.manifest_models (the API's schema) and the validator describe one manifest."""
    from services.manifest_models import Manifest

    sphere = _with("rig", {"id": "sphere-1", "kind": "led-sphere"})
    for m in (example_manifest(4), sphere):
        Manifest.model_validate(validate_manifest(m))
