"""A client generated from ``/openapi.json`` by openapi-python-client (a test extra) calls the
main routes of a real uvicorn server: every operation is generated but the tus PATCH (whose
media type, ``application/offset+octet-stream``, tus fixes), and the artifact content comes
back as a file (its media types are declared, not ``*/*``, which generators drop)."""

from __future__ import annotations

import hashlib
import importlib
import io
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from services import imageio

GENERATOR = Path(sys.executable).with_name("openapi-python-client")


@pytest.fixture
def generated(api_app, tmp_path):
    if not GENERATOR.exists():
        pytest.skip("openapi-python-client is not installed (pip install -e '.[test]')")
    doc = tmp_path / "openapi.json"
    doc.write_text(json.dumps(api_app.openapi()))
    name = f"mg_client_{tmp_path.name.replace('-', '_')}"
    out = tmp_path / "gen" / name
    r = subprocess.run([str(GENERATOR), "generate", "--path", str(doc), "--meta", "none",
                        "--output-path", str(out)], capture_output=True, text=True, timeout=120,
                       check=False)
    assert r.returncode == 0, r.stdout + r.stderr
    said = r.stdout + r.stderr
    skipped = [line for line in said.splitlines() if "will not be generated" in line]
    patch_only = ("WARNING parsing PATCH /v1/uploads/{upload_id} within uploads. Endpoint "
                  "will not be generated.")
    assert skipped == [patch_only], said
    sys.path.insert(0, str(out.parent))
    try:
        yield lambda mod: importlib.import_module(f"{name}.{mod}")
    finally:
        sys.path.remove(str(out.parent))
        for m in [m for m in sys.modules if m == name or m.startswith(name + ".")]:
            del sys.modules[m]


def test_generated_client_calls_the_main_routes(generated, live_api, tokens, enqueued, tmp_path):
    from tests.api_fixtures import make_manifest, tus_metadata
    from tests.test_client_remote import exemplar_folder

    g = generated
    types, models = g("types"), g("models")
    client = g("client").AuthenticatedClient(base_url=live_api, token=tokens["admin"])
    api = lambda path: g(f"api.{path}")

    assert api("health.health").sync(client=client).status == "ok"
    assert api("tokens.get_me").sync(client=client).role.value == "admin"
    made = api("tokens.create_api_token").sync(
        client=client, body=models.TokenCreate(role=models.Role.PIPELINE, name="gen"))
    assert made.token.startswith("mg_")
    pipe = g("client").AuthenticatedClient(base_url=live_api, token=made.token)
    assert any(t.id == made.id for t in api("tokens.list_api_tokens").sync(client=client).items)

    # A scan (multipart), read back; its displacement's bytes through the content route.
    disp = np.random.default_rng(1).normal(scale=5, size=(48, 48)).astype(np.float32)
    d = imageio.write_exr(tmp_path / "d.exr", disp, kind="displacement", pixel_size_um=20.0,
                          units="um")
    m = imageio.write_mask_png(tmp_path / "m.png", np.ones((48, 48), np.uint8))
    File = types.File
    scan = api("scans.create_scan").sync(client=pipe, body=models.BodyCreateScan(
        displacement=File(payload=io.BytesIO(d.read_bytes()), file_name="d.exr"),
        mask=File(payload=io.BytesIO(m.read_bytes()), file_name="m.png"), name="gen-scan"),
        idempotency_key="gen-1")
    assert isinstance(scan, models.ScanOut), scan
    assert api("scans.get_scan").sync(scan.id, client=pipe).id == scan.id
    assert [s.id for s in api("scans.list_scans").sync(client=pipe).items] == [scan.id]
    art_id = scan.maps.additional_properties["displacement"]
    meta = api("artifacts.get_artifact").sync(art_id, client=pipe)
    assert meta.content_type == "image/x-exr"
    content = api("artifacts.get_artifact_content").sync_detailed(art_id, client=pipe)
    assert content.status_code == 200 and isinstance(content.parsed, File)
    data = content.parsed.payload.read()
    assert hashlib.sha256(data).hexdigest() == meta.sha256 and data == d.read_bytes()
    part = api("artifacts.get_artifact_content").sync_detailed(art_id, client=pipe,
                                                                range_="bytes=0-99")
    assert part.status_code == 206 and part.parsed.payload.read() == data[:100]

    # An exemplar folder (multipart, one part per file).
    folder = exemplar_folder(tmp_path, size=64)
    files = [File(payload=io.BytesIO(p.read_bytes()), file_name=p.relative_to(folder).as_posix())
             for p in sorted(folder.rglob("*")) if p.is_file()]
    ex = api("exemplars.create_exemplar").sync(client=pipe, body=models.BodyCreateExemplar(
        files=files, region="forehead", subject_id="G1"))
    assert isinstance(ex, models.ExemplarDetail), ex
    assert ex.region == "forehead" and (ex.width, ex.height) == (64, 64)
    assert api("exemplars.get_exemplar").sync(ex.id, client=pipe).id == ex.id
    assert [e.id for e in api("exemplars.list_exemplars").sync(client=pipe, region="forehead").items] == [ex.id]

    # Synthesis and render jobs; jobs list, get, artifacts, logs, cancel, retry.
    req = models.SynthesisRequest(
        scan_id=scan.id, exemplars=models.SynthesisRequestExemplars.from_dict({"forehead": ex.id}),
        scale=models.SynthesisRequestScale.VALUE_2)
    job = api("synthesis.create_synthesis").sync(client=pipe, body=req, idempotency_key="g-syn")
    assert isinstance(job, models.JobOut) and job.state.value == "queued", job
    again = api("synthesis.create_synthesis").sync_detailed(client=pipe, body=req,
                                                            idempotency_key="g-syn")
    assert again.status_code == 202 and again.parsed.id == job.id
    assert enqueued.calls == [(job.id, "synthesis")]
    render = api("synthesis.create_render").sync(client=pipe, body=models.RenderRequest(
        exemplar_id=ex.id))
    assert render.kind == "render"
    listed = api("jobs.list_jobs").sync(client=pipe, kind="synthesis")
    assert [j.id for j in listed.items] == [job.id]
    assert api("jobs.get_job").sync(job.id, client=pipe).id == job.id
    assert api("jobs.list_job_artifacts").sync(job.id, client=pipe).items == []
    assert isinstance(api("jobs.get_job_logs").sync(job.id, client=pipe), str)
    cancelled = api("jobs.cancel_job").sync(job.id, client=pipe)
    assert cancelled.state.value == "cancelled"
    retried = api("jobs.retry_job").sync_detailed(job.id, client=pipe)
    assert retried.status_code == 202 and retried.parsed.state.value == "queued"

    # A capture session (the manifest body) and a tus upload's creation, head and termination.
    cap = g("client").AuthenticatedClient(base_url=live_api, token=tokens["capture"])
    frames = {"frame_00.exr": b"x" * 100, "frame_01.exr": b"y" * 50}
    body = models.Manifest.from_dict(make_manifest(frames))
    sess = api("sessions.create_session").sync(client=cap, body=body)
    assert isinstance(sess, models.SessionDetail), sess
    assert api("sessions.get_session").sync(sess.id, client=cap).frames_total == 2
    assert [s.id for s in api("sessions.list_sessions").sync(client=cap).items] == [sess.id]
    tus = models.CreateUploadTusResumable("1.0.0")
    up = api("uploads.create_upload").sync_detailed(
        client=cap, upload_length=100, tus_resumable=tus,
        upload_metadata=tus_metadata(session_id=sess.id, filename="frame_00.exr"))
    assert up.status_code == 201, up.content
    upload_id = up.headers["location"].rsplit("/", 1)[-1]
    head = api("uploads.upload_head").sync_detailed(
        upload_id, client=cap, tus_resumable=models.UploadHeadTusResumable("1.0.0"))
    assert head.status_code == 200 and head.headers["upload-offset"] == "0"
    gone = api("uploads.delete_upload").sync_detailed(
        upload_id, client=cap, tus_resumable=models.DeleteUploadTusResumable("1.0.0"))
    assert gone.status_code == 204

    # Problems are parsed as such.
    missing = api("scans.get_scan").sync("nope", client=pipe)
    assert isinstance(missing, models.Problem) and missing.status == 404
