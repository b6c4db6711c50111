"""The capture-session manifest, ``session.json`` (SPEC section 4), as pydantic models: the one
definition of its field names, bounds and enumerations.

``services.manifest.validate_manifest`` checks a manifest against these constants and names
(with messages that name the field and what is wrong, cross-field rules and normalization that
JSON Schema cannot express); the API publishes the models (``Manifest`` and its parts) in its
OpenAPI document as the body of ``POST /v1/sessions``. The models describe; the validator
decides: a manifest the models accept may still be refused by the validator (a direction that
is not a unit vector, an olat frame naming no light of the rig, two frames with one file).

Beyond SPEC section 4, ``camera`` may carry ``intrinsics`` (``ManifestIntrinsics``): the pinhole
K of the frames' pixel grid, in pixels (docs/measurement.md, section 1); and the session may
carry ``calibration.radiometric`` (``ManifestRadiometric``): the camera value of a diffuse white
standard under the full-on pattern, which turns camera values into reflectance
(docs/measurement.md, section 3.5).
"""

from __future__ import annotations

import math
from typing import Annotated, Literal

from pydantic import BaseModel, ConfigDict, Field

from services.regions import REGIONS

SCHEMA = "microgeo.capture/1"

RIG_KINDS = ("dome12", "led-sphere", "olat")
GRADIENT_CONDITIONS = (
    "gradient_x",
    "gradient_y",
    "gradient_z",
    "gradient_x_inv",
    "gradient_y_inv",
    "gradient_z_inv",
)
CONDITIONS = ("full_on", *GRADIENT_CONDITIONS, "point", "olat")
POLARIZATIONS = ("parallel", "cross", "none")

MAX_CLIENT_SESSION_ID = 200
MAX_SUBJECT_ID = 100
MAX_RIG_ID = 200
MAX_FILE_NAME = 255
#: width and height of a frame, pixels
MAX_IMAGE_SIDE = 1 << 17
PIXEL_SIZE_RANGE_UM = (0.1, 1000.0)
MAX_SOLID_ANGLE_SR = 4 * math.pi
#: Keys of ``camera.intrinsics`` (an extension of SPEC section 4, docs/measurement.md).
INTRINSICS_KEYS = ("fx", "fy", "cx", "cy")
SHA256_PATTERN = r"^[0-9a-fA-F]{64}$"
#: What JSON Schema can say of a frame's file name; ``check_file_name`` is the full rule.
FILE_NAME_PATTERN = r"^[^./\\:][^/\\:]*$"

Vector3 = Annotated[list[float], Field(min_length=3, max_length=3)]


class ManifestSubject(BaseModel):
    id: str = Field(min_length=1, max_length=MAX_SUBJECT_ID)
    region: str = Field(description=f"one of {', '.join(REGIONS)} (singular aliases accepted)")


class ManifestLight(BaseModel):
    id: int | str
    direction: Vector3 = Field(description="unit vector towards the light")
    solid_angle_sr: float | None = Field(None, gt=0, le=MAX_SOLID_ANGLE_SR)
    intensity: list[Annotated[float, Field(ge=0)]] | None = Field(
        None, min_length=1, max_length=3, description="calibrated intensity: 1 or 3 numbers"
    )


class ManifestRig(BaseModel):
    id: str = Field(min_length=1, max_length=MAX_RIG_ID)
    kind: Literal[RIG_KINDS]  # type: ignore[valid-type]
    lights: list[ManifestLight] | None = Field(
        None, description="may be omitted by led-sphere rigs only"
    )


class ManifestIntrinsics(BaseModel):
    """Pinhole K of the frames' pixel grid (a microgeo extension of SPEC section 4)."""

    fx: float = Field(gt=0, description="focal length in pixels along x")
    fy: float = Field(gt=0, description="focal length in pixels along y")
    cx: float = Field(description="principal point x, pixels")
    cy: float = Field(description="principal point y, pixels")


class ManifestCamera(BaseModel):
    pixel_size_um: float = Field(ge=PIXEL_SIZE_RANGE_UM[0], le=PIXEL_SIZE_RANGE_UM[1])
    width: int = Field(ge=1, le=MAX_IMAGE_SIDE)
    height: int = Field(ge=1, le=MAX_IMAGE_SIDE)
    black_level: float = 0.0
    white_level: float = Field(1.0, description="above black_level")
    view: Vector3 = Field([0.0, 0.0, 1.0], description="unit vector towards the camera (+z > 0)")
    intrinsics: ManifestIntrinsics | None = Field(
        None, description="optional: the displacement is then integrated under perspective"
    )


class ManifestRadiometric(BaseModel):
    """A diffuse white standard (a Spectralon tile) of known reflectance, flat at the patch,
    facing the camera, captured under the full-on pattern (a microgeo extension of SPEC
    section 4): its camera value fixes the camera's gain, so albedos come out in reflectance."""

    reflectance: Annotated[float, Field(gt=0, le=1)] | list[Annotated[float, Field(gt=0, le=1)]] = Field(
        description="the standard's Lambertian reflectance, 0 < r <= 1: 1 or 3 numbers (RGB)")
    value: list[Annotated[float, Field(gt=0)]] = Field(
        min_length=1, max_length=3,
        description="its camera value, full scale after the black and white level: 1 or 3 numbers")
    exposure_s: float = Field(gt=0, description="the exposure of that capture, seconds")
    polarization: Literal[POLARIZATIONS] = Field(  # type: ignore[valid-type]
        description="the analyser it was seen through: parallel or cross (a polarized rig), none")
    condition: Literal["full_on"] = "full_on"


class ManifestCalibration(BaseModel):
    radiometric: ManifestRadiometric | None = Field(
        None, description="without it albedos stay in camera values (report.json says so)")


class ManifestFrame(BaseModel):
    file: str = Field(
        min_length=1,
        max_length=MAX_FILE_NAME,
        pattern=FILE_NAME_PATTERN,
        description="a plain file name: no '/', '\\', '..', ':' or leading '.'",
    )
    condition: Literal[CONDITIONS]  # type: ignore[valid-type]
    polarization: Literal[POLARIZATIONS]  # type: ignore[valid-type]
    sha256: str = Field(pattern=SHA256_PATTERN)
    exposure_s: float | None = Field(None, gt=0)
    direction: list[float] | None = Field(
        None, description="point frames: unit vector towards the flash"
    )
    light: int | str | None = Field(
        None, description="olat frames: the id of a light in rig.lights"
    )


class Manifest(BaseModel):
    """``session.json`` (SPEC section 4); checked in full by ``services.manifest``."""

    model_config = ConfigDict(title="Manifest")
    schema_: Literal[SCHEMA] = Field(alias="schema")  # type: ignore[valid-type]
    client_session_id: str = Field(min_length=1, max_length=MAX_CLIENT_SESSION_ID)
    subject: ManifestSubject
    rig: ManifestRig
    camera: ManifestCamera
    frames: list[ManifestFrame] = Field(min_length=1)
    calibration: ManifestCalibration | None = Field(
        None, description="optional: the rig's radiometric calibration for this session")
