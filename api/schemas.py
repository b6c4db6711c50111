"""Request and response schemas of the HTTP API, kept apart from the database models so that
internal fields (token hashes, webhook secrets, object keys, job logs) never leak.

Times are UTC, ISO 8601 with an offset. Ids are opaque strings. The manifest's models
(``Manifest`` and its parts, the body of ``POST /v1/sessions``) are defined once, in
``services.manifest_models``; ``Manifest`` is imported here for the OpenAPI document.
"""

from __future__ import annotations

import math
from datetime import UTC, datetime
from typing import Annotated, Any, Generic, Literal, TypeVar

from pydantic import (
    AfterValidator,
    BaseModel,
    ConfigDict,
    Field,
    PlainSerializer,
    WithJsonSchema,
    field_validator,
)

from services.db.models import JobState, Role, SessionState, UploadState
from services.manifest import normalize_region
from services.manifest_models import (
    POLARIZATIONS,
    Manifest,  # noqa: F401  (the OpenAPI body of POST /v1/sessions)
)
from services.regions import REGIONS
from services.render.face import FIGURES as FACE_FIGURES
from services.synthesis.params import SynthesisParams


def _utc(dt: datetime) -> datetime:
    return dt.replace(tzinfo=UTC) if dt.tzinfo is None else dt.astimezone(UTC)


UtcDatetime = Annotated[
    datetime,
    AfterValidator(_utc),
    PlainSerializer(lambda d: _utc(d).isoformat(), return_type=str),
    WithJsonSchema({"type": "string", "format": "date-time"}),
]


def _storable(text: str) -> str:
    if "\x00" in text or any("\ud800" <= ch <= "\udfff" for ch in text):
        raise ValueError("must not contain NUL characters or lone surrogates")
    return text


#: Text a database can store (PostgreSQL refuses NUL characters and lone surrogates).
Text = Annotated[str, AfterValidator(_storable)]

T = TypeVar("T")


class Out(BaseModel):
    model_config = ConfigDict(from_attributes=True)


class Page(BaseModel, Generic[T]):
    items: list[T]
    next_cursor: str | None = Field(
        None, description="pass as ?cursor= for the next page; null on the last page"
    )


# --- health, tokens -------------------------------------------------------------------------


class Health(BaseModel):
    status: Literal["ok"]
    database: Literal["ok"]
    version: str


class TokenCreate(BaseModel):
    model_config = ConfigDict(
        extra="forbid", json_schema_extra={"examples": [{"role": "pipeline", "name": "farm-a"}]}
    )
    role: Role
    name: Text = Field("", max_length=200)


class TokenOut(Out):
    id: str
    name: str
    role: Role
    prefix: str = Field(description="the first characters of the token, to tell tokens apart")
    created_at: UtcDatetime
    revoked_at: UtcDatetime | None = None


class TokenCreated(TokenOut):
    token: str = Field(description="the secret: shown only in this answer")


class TokenPage(Page[TokenOut]):
    pass


# --- sessions -------------------------------------------------------------------------------


class UploadBrief(Out):
    id: str
    state: UploadState
    offset: int
    length: int
    updated_at: UtcDatetime


class FrameOut(BaseModel):
    index: int
    file: str
    condition: str
    polarization: str
    sha256: str
    uploaded: bool = Field(description="complete and verified against the manifest's sha256")
    size: int | None = None
    upload: UploadBrief | None = Field(None, description="the most recent upload of this frame")


class SessionOut(Out):
    id: str
    client_session_id: str
    subject_id: str
    region: str
    rig_kind: str
    state: SessionState
    measure_job_id: str | None = None
    exemplar_id: str | None = None
    failure: str | None = Field(
        default=None, description="why a failed session failed: its measurement job's error"
    )
    created_at: UtcDatetime
    committed_at: UtcDatetime | None = None
    frames_total: int
    frames_uploaded: int
    upload_progress: float = Field(
        ge=0,
        le=1,
        description="mean over the frames of the fraction of each frame's bytes received",
    )


class SessionDetail(SessionOut):
    frames: list[FrameOut]
    manifest: dict[str, Any]


class SessionPage(Page[SessionOut]):
    pass


# --- jobs -----------------------------------------------------------------------------------


class JobOut(Out):
    id: str
    kind: str
    queue: str
    state: JobState
    progress: float
    message: str
    attempts: int
    cancel_requested: bool
    params: dict[str, Any]
    result: dict[str, Any]
    error: str | None = None
    parent_id: str | None = None
    children: list[str] = Field(default_factory=list, description="ids of the child jobs")
    subject_id: str | None = None
    session_id: str | None = None
    worker: str | None = None
    created_at: UtcDatetime
    started_at: UtcDatetime | None = None
    finished_at: UtcDatetime | None = None
    heartbeat_at: UtcDatetime | None = None
    timings: dict[str, Any]

    @field_validator("message", mode="before")
    @classmethod
    def _none_message(cls, v: Any) -> Any:
        return "" if v is None else v


class JobPage(Page[JobOut]):
    pass


# --- artifacts, exemplars, scans ------------------------------------------------------------


class ArtifactOut(Out):
    id: str
    name: str
    kind: str
    size: int
    content_type: str
    sha256: str
    job_id: str | None = None
    exemplar_id: str | None = None
    scan_id: str | None = None
    meta: dict[str, Any]
    created_at: UtcDatetime
    content_url: str


class ArtifactList(BaseModel):
    items: list[ArtifactOut]


class ExemplarOut(Out):
    id: str
    subject_id: str
    region: str
    pixel_size_um: float
    width: int
    height: int
    brdf: dict[str, Any]
    maps: dict[str, Any] = Field(description="map name -> artifact id")
    previews: dict[str, str] = Field(description="preview name -> artifact id")
    session_id: str | None = None
    job_id: str | None = None
    created_at: UtcDatetime


class ExemplarDetail(ExemplarOut):
    report: dict[str, Any]


class ExemplarPage(Page[ExemplarOut]):
    pass


class CheckResidual(BaseModel):
    """One frame's (or one polarization difference's) residual, render minus photograph, in
    the frames' units (full scale per second); docs/exemplar-check.md."""

    file: str | None = Field(None, description="the frame (absent for a polarization difference)")
    polarization: str | None = None
    parallel: str | None = Field(None, description="a polarization difference: its parallel frame")
    cross: str | None = Field(None, description="a polarization difference: its cross frame")
    rms: float
    relative_rms: float = Field(description="residual RMS over the photograph's RMS")
    noise_rms: float | None = Field(None, description="the camera noise predicted from the frame")
    expected_rms: float | None = Field(None, description="that noise plus what the albedos carry")
    ratio_to_noise: float | None = None
    ratio_to_expected: float | None = None
    ratio: float | None = Field(None, description="ratio_to_expected, else ratio_to_noise: the judged one")
    within_noise: bool | None = Field(None, description="ratio <= within_noise_bound; null without noise model")
    outlier_fraction: float | None = Field(None, description="pixels beyond 5 sigma of their noise")
    rms_without_outliers: float | None = None
    mean_over_standard_error: float | None = None
    previews: dict[str, str] = Field(
        default_factory=dict, description="photograph | render | difference -> PNG artifact id"
    )


class CheckCondition(BaseModel):
    condition: str
    within_noise: bool | None = None
    frames: list[CheckResidual]
    polarization_difference: CheckResidual | None = Field(
        None, description="parallel minus cross (the specular and single-scattering layer)"
    )


class ExemplarCheck(BaseModel):
    """An exemplar checked against its photographs (Graham et al. 2013, Figs. 4, 5)."""

    exemplar_id: str
    state: Literal["checked", "pending", "failed", "not_checked", "no_photographs"]
    verdict: Literal["within_noise", "outside_noise", "no_noise_model", "no_photographs"] | None = None
    reason: str | None = None
    job_id: str | None = Field(None, description="the check job (the latest one)")
    report_artifact_id: str | None = Field(None, description="check.json, the whole report")
    checked_at: UtcDatetime | None = None
    within_noise_bound: float | None = None
    outside: list[str] = Field(default_factory=list, description="conditions beyond the bound")
    camera_noise: dict[str, Any] | None = None
    units: str | None = None
    conditions: list[CheckCondition] = Field(default_factory=list)


class ScanOut(Out):
    id: str
    name: str
    subject_id: str | None = None
    pixel_size_um: float
    width: int
    height: int
    maps: dict[str, Any] = Field(description="displacement, mask, specular_albedo -> artifact id")
    meta: dict[str, Any]
    created_at: UtcDatetime


class ScanPage(Page[ScanOut]):
    pass


# --- synthesis, renders ---------------------------------------------------------------------


class SynthesisRequest(BaseModel):
    model_config = ConfigDict(
        extra="forbid",
        json_schema_extra={
            "examples": [
                {
                    "scan_id": "4f0c9d3e6b2a4e7f9a1b2c3d4e5f6a7b",
                    "exemplars": {"forehead": "9a1b2c3d4e5f6a7b4f0c9d3e6b2a4e7f"},
                    "alpha": 0.5,
                    "kappa": 2.0,
                    "seed": 0,
                    "scale": 4,
                    "deliverables": ["exr", "tx"],
                }
            ]
        },
    )
    scan_id: Text = Field(min_length=1, max_length=64)
    exemplars: dict[Text, Text] = Field(
        min_length=1,
        max_length=len(REGIONS),
        description=f"region ({', '.join(REGIONS)}) -> exemplar id",
    )
    alpha: float | None = Field(
        None,
        ge=0,
        le=1,
        description="weight of the exemplar's neighbourhoods against the scan's (1.0 ignores the "
        "mesostructure constraint); default 0.5, or 1.0 for a scan whose fine band was "
        "reconstructed from a coarser normal map (meta resolution_um, set by the import): the "
        "cut-off is then at that resolution and the band synthesized is what the scan does not "
        "hold, so there is nothing in it to follow",
    )
    kappa: float = Field(SynthesisParams.kappa, ge=0, le=100, description="coherence")
    seed: int = Field(0, ge=0, le=2**63 - 1)
    scale: Literal[1, 2, 4, 8] = Field(4, description="output size / input size")
    cutoff_um: float | None = Field(
        None,
        gt=0,
        le=100000,
        description="high-pass cut-off in um (default: chosen from the scan's noise floor and "
        "resolution, at least its meta resolution_um)",
    )
    deliverables: list[Literal["exr", "tx", "udim"]] = Field(
        ["exr"],
        max_length=3,
        description="what to write: the EXR maps (always); \"tx\": a tiled, mip-mapped "
        "texture (OpenImageIO make_texture) beside displacement, normals and specular albedo; "
        "\"udim\": those maps as UDIM tiles udim/<map>.<UDIM>.exr (with \"tx\", each tile's "
        ".tx too)",
    )
    udim_size: int | None = Field(
        None,
        ge=64,
        le=16384,
        multiple_of=64,
        description="UDIM tile side in output pixels (default max(1024, width / 4): 4096 for "
        "16K); the output must be a whole number of tiles, at most 10 a row",
    )
    albedo_colorspace: Literal["lin_rec709_scene", "lin_ap1_scene"] = Field(
        "lin_rec709_scene",
        description="oiio:ColorSpace of the albedo textures: scene-linear Rec.709 or ACEScg "
        "(data maps are tagged data)",
    )
    tile: int | None = Field(
        None,
        ge=256,
        le=4096,
        multiple_of=64,
        description="output tile side in pixels for the queue's work items "
        "(default 1024); 256 to 4096, a multiple of 64",
    )
    texel_aspect: dict[Text, float] | None = Field(
        None,
        max_length=len(REGIONS),
        description="region -> the surface length of a texel step along x over that along y "
        "(0.25 to 4): each region's exemplar is put on its texels. Default: the scan's own "
        "(measured at import from its mesh, scan meta texel_aspect); {} for square texels",
    )

    @field_validator("texel_aspect")
    @classmethod
    def _aspects(cls, v: dict[str, float] | None) -> dict[str, float] | None:
        if v is None:
            return None
        from services.synthesis.texels import validate_aspect

        out: dict[str, float] = {}
        for region, a in v.items():
            name = normalize_region(region)
            out[name] = validate_aspect(a, f"texel_aspect.{name}")
        return out

    @field_validator("exemplars")
    @classmethod
    def _regions(cls, v: dict[str, str]) -> dict[str, str]:
        out: dict[str, str] = {}
        for region, ex in v.items():
            name = normalize_region(region)
            if name in out:
                raise ValueError(f"region {name} given twice")
            if not ex or len(ex) > 64:
                raise ValueError(f"{region}: not an exemplar id")
            out[name] = ex
        return out


def _unit3(v: list[float]) -> list[float]:
    """A finite, non-zero direction, normalized. ``math.hypot`` scales before it squares, so
    ``[1e308, 1e308, 1e308]`` is a direction, not an overflow to ``inf`` that normalizes to
    the zero vector (the worker then failed on it)."""
    if not all(math.isfinite(x) for x in v):
        raise ValueError("must be finite")
    n = math.hypot(*v)
    if not (math.isfinite(n) and n >= 1e-6):
        raise ValueError("must not be the zero vector (length at least 1e-6)")
    out = [x / n for x in v]
    if not all(math.isfinite(x) for x in out) or abs(math.hypot(*out) - 1.0) > 1e-9:
        raise ValueError("cannot be normalized")
    return out


class RenderRequest(BaseModel):
    model_config = ConfigDict(
        extra="forbid",
        json_schema_extra={
            "examples": [
                {
                    "job_id": "4f0c9d3e6b2a4e7f9a1b2c3d4e5f6a7b",
                    "light": [0.3, 0.3, 0.9],
                    "polarization": "parallel",
                }
            ]
        },
    )
    exemplar_id: Text | None = Field(None, min_length=1, max_length=64)
    job_id: Text | None = Field(
        None, min_length=1, max_length=64, description="a synthesis or measure job"
    )
    light: Annotated[list[float], AfterValidator(_unit3)] = Field(
        [0.0, 0.0, 1.0],
        min_length=3,
        max_length=3,
        description="direction towards the light (normalized)",
    )
    polarization: Literal[POLARIZATIONS] = "parallel"  # type: ignore[valid-type]
    face: bool = Field(
        False,
        description="render the paper's face figures (Figs. 8, 9, 10, 12) of a synthesis job with "
        "Mitsuba 3 on the scan's mesh (a scan imported as mesh + maps); light and polarization "
        "are then fixed: a flash beside the camera, parallel and cross polarized",
    )
    face_width: int = Field(1024, ge=16, le=4096, description="face figures: pixels per panel side")
    face_spp: int = Field(16, ge=1, le=1024, description="face figures: samples per pixel")
    face_figures: list[Literal[tuple(FACE_FIGURES)]] | None = Field(  # type: ignore[valid-type]
        None, min_length=1, max_length=len(FACE_FIGURES),
        description="face figures: which (all by default); Fig. 9 (fig09_alpha) without "
        "compare_job_id first runs the alpha 1.0 synthesis as a child job",
    )
    compare_job_id: Text | None = Field(
        None, min_length=1, max_length=64,
        description="face figures: an alpha 1.0 synthesis of the same scan, for Fig. 9 (without "
        "it the render queues one: the rendered synthesis' parameters with alpha 1.0)",
    )


# --- webhooks -------------------------------------------------------------------------------

WEBHOOK_EVENTS = (
    "job.succeeded",
    "job.failed",
    "job.cancelled",
    "session.measured",
    "exemplar.created",
)


class WebhookCreate(BaseModel):
    model_config = ConfigDict(
        extra="forbid",
        json_schema_extra={
            "examples": [
                {"url": "https://farm.example.com/microgeo", "events": ["job.succeeded", "job.failed"]}
            ]
        },
    )
    url: Text = Field(min_length=8, max_length=2000, pattern=r"^https?://[^\s/?#]+[^\s]*$")
    events: list[Literal[WEBHOOK_EVENTS]] = Field(  # type: ignore[valid-type]
        list(WEBHOOK_EVENTS),
        min_length=1,
        max_length=len(WEBHOOK_EVENTS),
        description="which events to deliver (all by default); job events are those of root "
        "jobs unless include_children",
    )
    include_children: bool = Field(
        False, description="also the events of child jobs (a synthesis' tiles and stitch)"
    )
    secret: Text | None = Field(
        None,
        min_length=16,
        max_length=100,
        description="HMAC-SHA256 signing secret; generated when absent",
    )


class WebhookOut(Out):
    id: str
    url: str
    events: list[str]
    include_children: bool = False
    active: bool
    created_at: UtcDatetime
    last_status: str | None = None


class WebhookCreated(WebhookOut):
    secret: str = Field(description="the signing secret: shown only in this answer")


class WebhookPage(Page[WebhookOut]):
    pass
