"""One settings object for every part of microgeo (SPEC section 7).

Values come, in order of precedence, from ``MICROGEO_*`` environment variables, a TOML config
file (``MICROGEO_CONFIG``, else ``$MICROGEO_HOME/config.toml``), and the embedded defaults,
which give a one-machine install with no servers: SQLite, a local object store and kombu's
filesystem broker, all under ``MICROGEO_HOME``.
"""

from __future__ import annotations

import functools
import os
from pathlib import Path
from typing import Literal

from pydantic import Field, model_validator
from pydantic_settings import (
    BaseSettings,
    PydanticBaseSettingsSource,
    SettingsConfigDict,
    TomlConfigSettingsSource,
)

_DEFAULT_HOME = Path(os.path.expanduser("~/.microgeo"))


def _config_file() -> Path:
    explicit = os.environ.get("MICROGEO_CONFIG")
    if explicit:
        return Path(explicit)
    home = Path(os.environ.get("MICROGEO_HOME", _DEFAULT_HOME))
    return home / "config.toml"


class Settings(BaseSettings):
    """microgeo configuration; see docs/configuration.md for each field."""

    model_config = SettingsConfigDict(env_prefix="MICROGEO_", extra="ignore")

    env: Literal["development", "production", "test"] = "development"
    home: Path = _DEFAULT_HOME
    database_url: str = ""
    broker_url: str = ""
    store_url: str = ""
    api_url: str = "http://127.0.0.1:8000"
    token: str = ""
    # Object store credentials for s3:// URLs (S3-compatible endpoints such as MinIO).
    s3_endpoint_url: str = ""
    # API limits.
    max_manifest_bytes: int = 1 << 20
    max_frames: int = 512
    max_upload_bytes: int = 2 << 30
    # The bytes one token may have in flight: the sum of (Upload-Length - offset) over its
    # unfinished uploads (a full-size 16-frame session of half RGB EXRs is about 0.5 GB).
    max_upload_bytes_in_flight: int = Field(default=8 << 30, ge=0)
    max_chunk_bytes: int = 64 << 20
    # The body of POST /v1/scans (multipart: displacement, mask, specular albedo): an 8192^2
    # float displacement is 256 MiB uncompressed, a 3-channel half albedo 384 MiB.
    max_scan_bytes: int = Field(default=1 << 30, ge=1)
    # Every other request body (tokens, synthesis, renders, webhooks; routes that take none).
    max_json_bytes: int = Field(default=1 << 20, ge=1)
    # The most items of any one JSON array in a request body (e.g. a manifest's rig.lights);
    # the manifest's frames are bounded by max_frames (the larger of the two applies).
    max_list_items: int = Field(default=1024, ge=1)
    # Width x height of each image of a scan (displacement, mask, specular albedo), checked
    # from the file's header before any pixel is decoded.
    max_scan_pixels: int = Field(default=8192 * 8192, ge=1)
    # A body above large_body_bytes (or sent chunked to a route that takes large ones) is
    # "large": one token may send at most max_large_bodies_per_token of them at once to one
    # API process (429 with Retry-After beyond that).
    large_body_bytes: int = Field(default=1 << 20, ge=0)
    max_large_bodies_per_token: int = Field(default=4, ge=1)
    # Serve the interactive API pages at /docs (Swagger UI from the swagger-ui-py package,
    # never from a CDN); false switches them off (the OpenAPI document stays at /openapi.json).
    api_docs: bool = True
    # Idle keep-alive connections are closed after this long: longer than clients keep theirs
    # (httpx 5 s, load balancers 60 s), or a request sent on a connection the server is just
    # closing fails with a read error (seen under 100 concurrent uploading sessions).
    api_keep_alive_s: int = Field(default=75, ge=1)
    # Queue behaviour.
    task_time_limit_s: int = 4 * 3600
    visibility_timeout_s: int = 6 * 3600
    job_lease_s: int = Field(default=120, description="a running job with no heartbeat for this long is re-queued")
    webhook_timeout_s: float = 5.0
    # Webhook targets that may be loopback, private, link-local... addresses (refused
    # otherwise): host names, addresses or networks in CIDR form ("127.0.0.1", "10.0.0.0/8").
    webhook_allow_hosts: list[str] = Field(default_factory=list)
    # Retries of a failed webhook delivery, waiting webhook_backoff_s * 2**n (at most
    # webhook_backoff_max_s) before retry n + 1.
    webhook_max_retries: int = Field(default=5, ge=0)
    webhook_backoff_s: float = Field(default=10.0, ge=0)
    webhook_backoff_max_s: float = Field(default=600.0, ge=0)
    # Uploads with no new bytes for this long are expired (failed, their parts removed) by the
    # API process and the workers' reaper.
    upload_idle_expiry_s: int = Field(default=24 * 3600, ge=1)
    # How often the API process looks for them (also once at its start).
    upload_sweep_interval_s: float = Field(default=600.0, gt=0)
    # Each worker's reaper applies the retention policy and removes the store objects no row
    # names (older than an hour) this often; 0 turns it off (``microgeo gc`` still works).
    gc_interval_s: float = Field(default=6 * 3600.0, ge=0)
    # Retention, in days, applied by that pass: synthesis and render outputs (none: kept), and
    # the plan and tile artifacts a failed or cancelled face left behind.
    retention_outputs_days: float | None = Field(default=None, ge=0)
    retention_intermediates_days: float | None = Field(default=7.0, ge=0)
    # This machine's name in job results and benchmarks (default: the host name).
    machine: str = ""
    # Keep a synthesis' intermediate artifacts (its plan, its tiles) in the store after the
    # stitch, for debugging; by default they are deleted once the outputs are stored.
    keep_intermediates: bool = False
    opencl_device: str = ""  # e.g. "pocl:0" or "nvidia:0"; empty: first device, CPU last
    # A worker on the synthesis queue compiles the synthesis kernels into the driver's disk
    # cache at start, once per machine (services.synthesis.warmup), so its first tile does not.
    worker_warmup: bool = True

    @classmethod
    def settings_customise_sources(
        cls,
        settings_cls: type[BaseSettings],
        init_settings: PydanticBaseSettingsSource,
        env_settings: PydanticBaseSettingsSource,
        dotenv_settings: PydanticBaseSettingsSource,
        file_secret_settings: PydanticBaseSettingsSource,
    ) -> tuple[PydanticBaseSettingsSource, ...]:
        sources: list[PydanticBaseSettingsSource] = [init_settings, env_settings]
        path = _config_file()
        if path.is_file():
            sources.append(TomlConfigSettingsSource(settings_cls, toml_file=path))
        return tuple(sources)

    @model_validator(mode="after")
    def _fill_defaults(self) -> Settings:
        home = self.home.expanduser().resolve()
        self.home = home
        if not self.database_url:
            self.database_url = f"sqlite:///{home / 'microgeo.db'}"
        if not self.broker_url:
            self.broker_url = "filesystem://"
        if not self.store_url:
            self.store_url = f"file://{home / 'store'}"
        if not self.machine:
            import socket

            self.machine = socket.gethostname()
        embedded = self.database_url.startswith("sqlite") or self.broker_url.startswith("filesystem")
        if self.env == "production" and embedded:
            raise ValueError(
                "MICROGEO_ENV=production refuses the embedded defaults: set "
                "MICROGEO_DATABASE_URL (PostgreSQL) and MICROGEO_BROKER_URL (Redis)"
            )
        return self

    @property
    def queue_dir(self) -> Path:
        return self.home / "queue"

    @property
    def work_dir(self) -> Path:
        return self.home / "work"


@functools.lru_cache(maxsize=1)
def get_settings() -> Settings:
    """The process-wide settings, loaded once."""
    return Settings()


def reset_settings() -> None:
    """Forget the cached settings (tests and the demo change the environment)."""
    get_settings.cache_clear()
