"""Schemathesis against the OpenAPI document: generated requests (valid and invalid) to every
operation; no answer may be a server error or break the documented schema.

The schema is loaded from the document itself (it does not depend on the workspace). Its
application is a proxy that forwards to the current test's own application, so every
generated operation runs against a fresh workspace and database. (``from_fixture`` would be
the natural loader, but schemathesis 4.32 sets ``node._nodeid``, which pytest 9 lacks.)

Checks: all of schemathesis' defaults but ``positive_data_acceptance``: the API checks more
than JSON Schema can say (unit vectors, safe file names, ids that must exist, opaque cursors),
so schema-valid requests are rightly refused with 4xx. ``negative_data_rejection`` also accepts
the statuses tus prescribes (412 for a missing Tus-Resumable, 413, 460). Phases: examples and
fuzzing (positive and negative data) by default; see ``FULL`` below.
"""

from __future__ import annotations

import os
import tempfile

import pytest
import schemathesis
from hypothesis import HealthCheck, settings


class _CurrentApp:
    """An ASGI app that forwards to ``self.app`` (set per test)."""

    app = None

    async def __call__(self, scope, receive, send):
        await self.app(scope, receive, send)


_PROXY = _CurrentApp()


def _document() -> dict:
    from api.main import create_app
    from services.settings import Settings

    with tempfile.TemporaryDirectory() as home:
        return create_app(Settings(home=home, database_url="sqlite://")).openapi()


# MICROGEO_SCHEMATHESIS=full adds the coverage phase (boundary values, unexpected methods and
# parameters for every operation) and more examples: about three times as long as the default.
FULL = os.environ.get("MICROGEO_SCHEMATHESIS", "") == "full"
_CONFIG = schemathesis.Config.from_dict(
    {
        "phases": {"coverage": {"enabled": FULL}},
        # HTTP servers ignore headers they do not know (proxies add them): no extra parameters.
        "generation": {"allow-extra-parameters": False},
        "checks": {
            "positive_data_acceptance": {"enabled": False},
            "negative_data_rejection": {
                "expected-statuses": [
                    400,
                    401,
                    403,
                    404,
                    405,
                    406,
                    409,
                    412,
                    413,
                    415,
                    416,
                    422,
                    428,
                    429,
                    460,
                ]
            },
        },
    }
)
schemathesis.serializer.alias("application/offset+octet-stream", "application/octet-stream")
schema = schemathesis.openapi.from_dict(_document(), config=_CONFIG)
schema.app = _PROXY


@pytest.fixture
def proxied(api_app):
    _PROXY.app = api_app
    yield api_app
    _PROXY.app = None


@pytest.fixture
def existing(workspace, tokens) -> dict[str, str]:
    """One of each resource, so that generated requests also reach real rows (path parameter
    name -> id)."""
    from services.db.models import (
        Artifact,
        CaptureSession,
        Exemplar,
        FaceScan,
        Frame,
        Job,
        JobState,
        Role,
        Subject,
        Upload,
        Webhook,
    )
    from services.db.session import session_scope
    from services.manifest import example_manifest, validate_manifest
    from services.storage import open_store
    from services.tokens import create_token

    key, size = open_store(workspace.store_url).put_bytes(b"0123456789" * 100)
    with session_scope(workspace.database_url) as db:
        _, victim = create_token(db, role=Role.pipeline, name="to be revoked")
        owner = victim.id
        db.add(Subject(id="S1"))
        db.flush()
        m = validate_manifest(example_manifest(2))
        sess = CaptureSession(
            client_session_id=m["client_session_id"],
            owner_token_id=owner,
            subject_id="S1",
            region="forehead",
            rig_kind="dome12",
            manifest=m,
            frames=[
                Frame(
                    index=i,
                    file=f["file"],
                    condition=f["condition"],
                    polarization=f["polarization"],
                    sha256=f["sha256"],
                )
                for i, f in enumerate(m["frames"])
            ],
        )
        db.add(sess)
        db.flush()
        up = Upload(
            session_id=sess.id,
            owner_token_id=owner,
            file=m["frames"][0]["file"],
            length=1000,
            offset=10,
            sha256=m["frames"][0]["sha256"],
            meta={"filename": m["frames"][0]["file"]},
        )
        parent = Job(
            kind="synthesis",
            queue="synthesis",
            state=JobState.running,
            log="a\nb\n",
            subject_id="S1",
        )
        ex = Exemplar(
            subject_id="S1",
            region="forehead",
            pixel_size_um=7.0,
            width=8,
            height=8,
            brdf={"lobes": []},
            maps={},
            report={},
        )
        scan = FaceScan(
            name="scan",
            subject_id="S1",
            pixel_size_um=200.0,
            width=8,
            height=8,
            maps={},
            meta={"regions": ["forehead"]},
        )
        hook = Webhook(url="https://hooks.example.com/x", events=["job.failed"], secret="s" * 32)
        db.add_all([up, parent, ex, scan, hook])
        db.flush()
        failed = Job(
            kind="render", queue="render", state=JobState.failed, parent_id=parent.id, params={}
        )
        art = Artifact(
            name="d.exr",
            kind="displacement",
            key=key,
            size=size,
            exemplar_id=ex.id,
            job_id=parent.id,
        )
        db.add_all([failed, art])
        db.flush()
        ex.maps = {"displacement": art.id}
        return {
            "session_id": sess.id,
            "upload_id": up.id,
            "job_id": failed.id,
            "artifact_id": art.id,
            "exemplar_id": ex.id,
            "scan_id": scan.id,
            "webhook_id": hook.id,
            "token_id": victim.id,
        }


_CALLS = [0]


@schema.parametrize()
@settings(
    max_examples=25 if FULL else 6,
    deadline=None,
    database=None,
    suppress_health_check=list(HealthCheck),
    derandomize=True,
)
def test_api_conforms_to_its_openapi_document(case, proxied, tokens, existing):
    _CALLS[0] += 1
    positive = (
        case.meta is None or case.meta.generation.mode == schemathesis.GenerationMode.POSITIVE
    )
    if (
        case.path_parameters and positive and _CALLS[0] % 2
    ):  # every other valid case names a row that exists
        for name in case.path_parameters:
            if name in existing:
                case.path_parameters[name] = existing[name]
    case.call_and_validate(headers={"Authorization": f"Bearer {tokens['admin']}"})
