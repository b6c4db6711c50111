"""Tokens, jobs, artifacts (HTTP ranges), exemplars, scans, synthesis, renders, webhooks."""

from __future__ import annotations

import hashlib

import numpy as np
import pytest

from tests.api_fixtures import assert_problem, bearer


@pytest.fixture
def seeded(workspace, tokens):
    """An exemplar with map and preview artifacts in the store, and a job with two children."""
    from services.db.models import ApiToken, Artifact, Exemplar, Job, JobState, Subject
    from services.db.session import session_scope
    from services.storage import open_store

    store = open_store(workspace.store_url)
    content = bytes(range(256)) * 40  # 10240 bytes
    key, size = store.put_bytes(content)
    with session_scope(workspace.database_url) as db:
        staff = db.query(ApiToken).filter(ApiToken.name == "test-staff").one()
        db.add(Subject(id="S1"))
        db.flush()
        ex = Exemplar(
            subject_id="S1",
            region="forehead",
            pixel_size_um=7.0,
            width=64,
            height=64,
            brdf={"lobes": [{"m": 0.15, "weight": 0.88}, {"m": 0.05, "weight": 0.12}], "eta": 1.33},
            report={"residual": 0.01},
            maps={},
        )
        db.add(ex)
        db.flush()
        parent = Job(
            kind="synthesis",
            queue="synthesis",
            state=JobState.running,
            params={"seed": 1},
            log="line 1\nline 2\nline 3\n",
            subject_id="S1",
            owner_token_id=staff.id,
            progress=0.5,
            message="level 2 of 4",
        )
        db.add(parent)
        db.flush()
        kids = [
            Job(
                kind="synthesis_tile", queue="synthesis", state=JobState.queued, parent_id=parent.id
            )
            for _ in range(2)
        ]
        db.add_all(kids)
        failed = Job(kind="render", queue="render", state=JobState.failed, error="boom", params={})
        db.add(failed)
        db.flush()
        disp = Artifact(
            name="displacement.exr",
            kind="displacement",
            key=key,
            size=size,
            content_type="image/x-exr",
            exemplar_id=ex.id,
            job_id=parent.id,
        )
        prev = Artifact(
            name="normals.png",
            kind="preview",
            key=key,
            size=size,
            content_type="image/png",
            exemplar_id=ex.id,
        )
        db.add_all([disp, prev])
        db.flush()
        ex.maps = {"displacement": disp.id}
        ids = {
            "exemplar": ex.id,
            "job": parent.id,
            "children": sorted(k.id for k in kids),
            "failed": failed.id,
            "artifact": disp.id,
            "preview": prev.id,
        }
    return {**ids, "content": content}


def test_tokens_admin_only_and_shown_once(client, tokens, workspace):
    admin = bearer(tokens["admin"])
    r = client.post("/v1/tokens", json={"role": "pipeline", "name": "nightly"}, headers=admin)
    assert r.status_code == 201
    made = r.json()
    assert made["token"].startswith("mg_") and made["prefix"] == made["token"][:11]
    assert r.headers["location"] == f"/v1/tokens/{made['id']}"
    me = client.get("/v1/me", headers=bearer(made["token"])).json()
    assert me["role"] == "pipeline" and me["name"] == "nightly" and "token" not in me
    listed = client.get("/v1/tokens", headers=admin).json()["items"]
    assert made["id"] in {t["id"] for t in listed} and all(
        "token" not in t and "token_hash" not in t for t in listed
    )
    assert (
        len(client.get("/v1/tokens", params={"role": "capture"}, headers=admin).json()["items"])
        == 2
    )
    for role in ("capture", "staff", "pipeline"):
        assert_problem(
            client.post("/v1/tokens", json={"role": "admin"}, headers=bearer(tokens[role])), 403
        )
        assert_problem(client.get("/v1/tokens", headers=bearer(tokens[role])), 403)
    assert client.delete(f"/v1/tokens/{made['id']}", headers=admin).status_code == 204
    r = client.get("/v1/me", headers=bearer(made["token"]))
    assert_problem(r, 401)
    assert "invalid_token" in r.headers["www-authenticate"]
    assert client.get(f"/v1/tokens/{made['id']}", headers=admin).json()["revoked_at"]
    assert_problem(client.delete("/v1/tokens/nosuch", headers=admin), 404)
    assert_problem(
        client.post("/v1/tokens", json={"role": "staff", "extra": 1}, headers=admin), 422
    )


def test_tokens_service(workspace):
    from services.db.models import Role
    from services.db.session import session_scope
    from services.tokens import authenticate, create_token, hash_token, revoke

    with session_scope(workspace.database_url) as db:
        plain, row = create_token(db, role=Role.staff, name="x")
        assert row.token_hash == hash_token(plain) and plain not in (row.token_hash, row.prefix)
        assert authenticate(db, plain).id == row.id
        assert authenticate(db, plain + "x") is None and authenticate(db, "") is None
        assert authenticate(db, "Bearer " + plain) is None
        revoke(db, row.id)
        assert authenticate(db, plain) is None
        assert revoke(db, "nosuch") is None


def test_bad_tokens_are_401(client):
    for header in (
        {},
        {"Authorization": "Bearer mg_nope"},
        {"Authorization": "Basic dXNlcjpwYXNz"},
        {"Authorization": "Bearer"},
    ):
        r = client.get("/v1/jobs", headers=header)
        assert_problem(r, 401)
        assert r.headers["www-authenticate"].startswith("Bearer")
    assert client.get("/v1/health").status_code == 200  # the one open route


def test_jobs_get_list_logs(client, tokens, seeded):
    staff = bearer(tokens["staff"])
    job = client.get(f"/v1/jobs/{seeded['job']}", headers=staff).json()
    assert job["state"] == "running" and job["progress"] == 0.5 and job["message"] == "level 2 of 4"
    assert sorted(job["children"]) == seeded["children"] and "log" not in job
    kid = client.get(f"/v1/jobs/{seeded['children'][0]}", headers=staff).json()
    assert kid["parent_id"] == seeded["job"]
    r = client.get(f"/v1/jobs/{seeded['job']}/logs", headers=staff)
    assert r.status_code == 200 and r.headers["content-type"].startswith("text/plain")
    assert r.text == "line 1\nline 2\nline 3\n"
    assert (
        client.get(f"/v1/jobs/{seeded['job']}/logs", params={"tail": 1}, headers=staff).text
        == "line 3\n"
    )
    items = client.get("/v1/jobs", params={"kind": "synthesis_tile"}, headers=staff).json()["items"]
    assert sorted(j["id"] for j in items) == seeded["children"]
    items = client.get("/v1/jobs", params={"state": "failed"}, headers=staff).json()["items"]
    assert [j["id"] for j in items] == [seeded["failed"]]
    items = client.get("/v1/jobs", params={"subject": "S1"}, headers=staff).json()["items"]
    assert [j["id"] for j in items] == [seeded["job"]]
    page = client.get("/v1/jobs", params={"limit": 2}, headers=staff).json()
    rest = client.get(
        "/v1/jobs", params={"limit": 2, "cursor": page["next_cursor"]}, headers=staff
    ).json()
    assert len(page["items"]) == 2 and len(rest["items"]) == 2 and rest["next_cursor"] is None
    assert not {j["id"] for j in page["items"]} & {j["id"] for j in rest["items"]}
    assert_problem(client.get("/v1/jobs", params={"state": "dreaming"}, headers=staff), 422)
    assert_problem(client.get("/v1/jobs/nosuch", headers=staff), 404)
    # A capture token sees none of these jobs.
    assert client.get("/v1/jobs", headers=bearer(tokens["capture"])).json()["items"] == []
    assert_problem(
        client.get(f"/v1/jobs/{seeded['job']}/logs", headers=bearer(tokens["capture"])), 404
    )


def test_cancel_and_retry(client, tokens, seeded, enqueued):
    staff = bearer(tokens["staff"])
    assert_problem(
        client.post(f"/v1/jobs/{seeded['job']}/cancel", headers=bearer(tokens["capture"])), 404
    )
    r = client.post(f"/v1/jobs/{seeded['job']}/cancel", headers=staff)
    assert r.status_code == 200
    job = r.json()
    assert (
        job["cancel_requested"] and job["state"] == "running"
    )  # the worker ends it at its next report
    for kid in seeded["children"]:  # queued children end at once
        assert client.get(f"/v1/jobs/{kid}", headers=staff).json()["state"] == "cancelled"
    assert (
        client.post(f"/v1/jobs/{seeded['children'][0]}/cancel", headers=staff).status_code == 200
    )  # no-op
    assert_problem(client.post(f"/v1/jobs/{seeded['failed']}/cancel", headers=staff), 409)
    assert_problem(
        client.post(f"/v1/jobs/{seeded['job']}/retry", headers=staff), 409
    )  # still running
    r = client.post(f"/v1/jobs/{seeded['failed']}/retry", headers=bearer(tokens["pipeline"]))
    assert r.status_code == 202 and r.headers["location"] == f"/v1/jobs/{seeded['failed']}"
    assert r.json()["state"] == "queued" and r.json()["error"] is None
    assert enqueued.calls == [(seeded["failed"], "render")] and enqueued.committed_first == [True]
    assert_problem(
        client.post(f"/v1/jobs/{seeded['failed']}/retry", headers=bearer(tokens["capture"])), 404
    )


def test_artifact_metadata_and_ranges(client, tokens, seeded):
    staff = bearer(tokens["staff"])
    content = seeded["content"]
    digest = hashlib.sha256(content).hexdigest()
    meta = client.get(f"/v1/artifacts/{seeded['artifact']}", headers=staff).json()
    assert meta["sha256"] == digest and meta["size"] == len(content) and "key" not in meta
    url = meta["content_url"]
    r = client.get(url, headers=staff)
    assert r.status_code == 200 and r.content == content
    assert r.headers["accept-ranges"] == "bytes" and r.headers["etag"] == f'"{digest}"'
    assert r.headers["content-type"] == "image/x-exr"
    r = client.get(url, headers={**staff, "Range": "bytes=100-199"})
    assert r.status_code == 206 and r.content == content[100:200]
    assert (
        r.headers["content-range"] == f"bytes 100-199/{len(content)}"
        and r.headers["content-length"] == "100"
    )
    r = client.get(url, headers={**staff, "Range": "bytes=10000-"})
    assert r.status_code == 206 and r.content == content[10000:]
    r = client.get(url, headers={**staff, "Range": "bytes=-40"})
    assert r.status_code == 206 and r.content == content[-40:]
    r = client.get(url, headers={**staff, "Range": "bytes=10200-99999"})
    assert r.status_code == 206 and r.content == content[10200:]
    r = client.get(url, headers={**staff, "Range": f"bytes={len(content)}-"})
    assert_problem(r, 416)
    assert r.headers["content-range"] == f"bytes */{len(content)}"
    r = client.get(
        url, headers={**staff, "Range": "bytes=0-1,5-6"}
    )  # multi-range: the whole content
    assert r.status_code == 200 and r.content == content
    r = client.get(url, headers={**staff, "Range": "bytes=0-9", "If-Range": '"stale"'})
    assert r.status_code == 200 and len(r.content) == len(content)
    r = client.get(url, headers={**staff, "If-None-Match": f'"{digest}"'})
    assert r.status_code == 304 and r.content == b""
    assert_problem(client.get("/v1/artifacts/nosuch/content", headers=staff), 404)
    assert_problem(client.get(url, headers=bearer(tokens["capture"])), 404)


def test_exemplars_list_filter_get(client, tokens, seeded):
    staff = bearer(tokens["staff"])
    items = client.get(
        "/v1/exemplars", params={"subject": "S1", "region": "forehead"}, headers=staff
    ).json()["items"]
    assert [e["id"] for e in items] == [seeded["exemplar"]]
    assert items[0]["previews"] == {"normals.png": seeded["preview"]}
    assert (
        client.get("/v1/exemplars", params={"region": "nose"}, headers=staff).json()["items"] == []
    )
    ex = client.get(f"/v1/exemplars/{seeded['exemplar']}", headers=staff).json()
    assert (
        ex["maps"] == {"displacement": seeded["artifact"]} and ex["brdf"]["lobes"][0]["m"] == 0.15
    )
    assert ex["report"] == {"residual": 0.01}
    assert_problem(
        client.get(f"/v1/exemplars/{seeded['exemplar']}", headers=bearer(tokens["capture"])), 403
    )
    assert_problem(client.get("/v1/exemplars/nosuch", headers=staff), 404)


def _scan_files(tmp_path, h=32, w=48, *, mask_shape=None, labels=(0, 1, 3), pitch=250.0):
    from services.imageio import write_exr, write_mask_png

    rng = np.random.default_rng(0)
    disp = write_exr(
        tmp_path / "meso.exr",
        rng.normal(size=(h, w)).astype(np.float32),
        kind="displacement",
        pixel_size_um=pitch,
        units="um",
    )
    mh, mw = mask_shape or (h, w)
    mask = np.zeros((mh, mw), np.uint8)
    for i, label in enumerate(labels):
        mask[:, i * mw // len(labels) : (i + 1) * mw // len(labels)] = label
    m = write_mask_png(tmp_path / "mask.png", mask)
    spec = write_exr(
        tmp_path / "spec.exr",
        np.full((h, w, 3), 0.05, np.float32),
        kind="specular_albedo",
        pixel_size_um=pitch,
    )
    return disp, m, spec


def test_scans_upload_validate_list(client, tokens, tmp_path, snapshot, workspace):
    staff = bearer(tokens["staff"])
    disp, mask, spec = _scan_files(tmp_path)
    files = {
        "displacement": ("meso.exr", disp.read_bytes()),
        "mask": ("mask.png", mask.read_bytes()),
        "specular_albedo": ("spec.exr", spec.read_bytes()),
    }
    r = client.post(
        "/v1/scans", data={"name": "face A", "subject_id": "S2"}, files=files, headers=staff
    )
    assert r.status_code == 201, r.text
    scan = r.json()
    assert (scan["width"], scan["height"], scan["pixel_size_um"]) == (48, 32, 250.0)
    assert set(scan["maps"]) == {"displacement", "mask", "specular_albedo"}
    assert scan["meta"]["regions"] == ["forehead", "nose"]
    art = client.get(f"/v1/artifacts/{scan['maps']['displacement']}", headers=staff).json()
    assert art["sha256"] == hashlib.sha256(disp.read_bytes()).hexdigest()
    assert client.get(f"/v1/scans/{scan['id']}", headers=staff).json()["id"] == scan["id"]
    assert [
        s["id"]
        for s in client.get("/v1/scans", params={"subject": "S2"}, headers=staff).json()["items"]
    ] == [scan["id"]]

    before = snapshot()
    bad = _scan_files(tmp_path / "bad", mask_shape=(16, 16))
    r = client.post(
        "/v1/scans",
        data={"name": "x"},
        headers=staff,
        files={
            "displacement": ("d.exr", bad[0].read_bytes()),
            "mask": ("m.png", bad[1].read_bytes()),
        },
    )
    assert_problem(r, 422, contains="mask")
    r = client.post(
        "/v1/scans",
        data={"name": "x"},
        headers=staff,
        files={
            "displacement": ("d.exr", b"not an exr at all"),
            "mask": ("m.png", mask.read_bytes()),
        },
    )
    assert_problem(r, 422, contains="displacement (d.exr)")
    wrong = _scan_files(tmp_path / "labels", labels=(0, 9))
    r = client.post(
        "/v1/scans",
        data={"name": "x"},
        headers=staff,
        files={
            "displacement": ("d.exr", disp.read_bytes()),
            "mask": ("m.png", wrong[1].read_bytes()),
        },
    )
    assert_problem(r, 422, contains="label 9")
    r = client.post(
        "/v1/scans", data={"name": "x"}, headers=staff, files={"mask": ("m.png", mask.read_bytes())}
    )
    assert_problem(r, 422)
    r = client.post("/v1/scans", data={"name": "x"}, headers=bearer(tokens["capture"]), files=files)
    assert_problem(r, 403)
    assert snapshot() == before
    assert not any((workspace.home / "tmp").iterdir())


def _scan_and_synthesis_body(client, tokens, seeded, tmp_path):
    """Staff's headers, a scan made over the API and a synthesis body for it (forehead)."""
    staff = bearer(tokens["staff"])
    disp, mask, _ = _scan_files(tmp_path)
    scan = client.post(
        "/v1/scans", data={"name": "face", "subject_id": "S1"}, headers=staff,
        files={"displacement": ("d.exr", disp.read_bytes()), "mask": ("m.png", mask.read_bytes())},
    ).json()
    return staff, scan, {"scan_id": scan["id"], "exemplars": {"forehead": seeded["exemplar"]}}


def test_synthesis_takes_the_texel_aspect_given_else_the_scans(client, tokens, seeded, tmp_path,
                                                                enqueued, workspace):
    """The texels' aspect per region: the request's, else the scan's (measured at import from
    its mesh, ``meta.texel_aspect``); ``{}`` asks for square texels."""
    from services.db.models import FaceScan
    from services.db.session import session_scope

    staff, scan, body = _scan_and_synthesis_body(client, tokens, seeded, tmp_path)
    r = client.post("/v1/synthesis", json=body, headers=staff)
    assert r.status_code == 202 and "texel_aspect" not in r.json()["params"], r.text
    r = client.post("/v1/synthesis", json={**body, "texel_aspect": {"Forehead": 1.5}}, headers=staff)
    assert r.status_code == 202 and r.json()["params"]["texel_aspect"] == {"forehead": 1.5}, r.text
    with session_scope(workspace.database_url) as db:
        row = db.get(FaceScan, scan["id"])
        row.meta = {**row.meta, "texel_aspect": {"forehead": 1.6, "cheeks": 1.5}}
    r = client.post("/v1/synthesis", json=body, headers=staff)
    assert r.json()["params"]["texel_aspect"] == {"forehead": 1.6, "cheeks": 1.5}
    r = client.post("/v1/synthesis", json={**body, "texel_aspect": {}}, headers=staff)
    assert "texel_aspect" not in r.json()["params"]
    for bad in ({"forehead": 9}, {"elbow": 1.5}, {"forehead": "wide"}):
        p = assert_problem(client.post("/v1/synthesis", json={**body, "texel_aspect": bad},
                                       headers=staff), 422)
        assert any(e["field"].startswith("texel_aspect") for e in p["errors"]), p


def test_synthesis_of_a_reconstructed_scan_floors_the_cutoff_and_drops_the_guide(
        client, tokens, seeded, tmp_path, enqueued, workspace):
    """A scan whose fine band the import reconstructed from a coarser normal map
    (``meta.resolution_um``): the job's cut-off is at least that, and alpha defaults to 1.0
    (nothing of the scan to follow below it); a given alpha or cut-off wins."""
    from services.db.models import FaceScan
    from services.db.session import session_scope

    staff, scan, body = _scan_and_synthesis_body(client, tokens, seeded, tmp_path)
    p = client.post("/v1/synthesis", json=body, headers=staff).json()["params"]
    assert p["alpha"] == 0.5 and "cutoff_floor_um" not in p
    with session_scope(workspace.database_url) as db:
        row = db.get(FaceScan, scan["id"])
        row.meta = {**row.meta, "resolution_um": 1158.0}
    p = client.post("/v1/synthesis", json=body, headers=staff).json()["params"]
    assert p["alpha"] == 1.0 and p["cutoff_floor_um"] == 1158.0
    p = client.post("/v1/synthesis", json={**body, "alpha": 0.5}, headers=staff).json()["params"]
    assert p["alpha"] == 0.5 and p["cutoff_floor_um"] == 1158.0
    p = client.post("/v1/synthesis", json={**body, "cutoff_um": 600.0}, headers=staff).json()["params"]
    assert p["alpha"] == 0.5 and p["cutoff_um"] == 600.0 and "cutoff_floor_um" not in p


def test_synthesis_and_renders_create_jobs(client, tokens, seeded, tmp_path, enqueued):
    staff = bearer(tokens["staff"])
    disp, mask, _ = _scan_files(tmp_path)
    scan = client.post(
        "/v1/scans",
        data={"name": "face", "subject_id": "S1"},
        headers=staff,
        files={"displacement": ("d.exr", disp.read_bytes()), "mask": ("m.png", mask.read_bytes())},
    ).json()
    body = {
        "scan_id": scan["id"],
        "exemplars": {"Forehead": seeded["exemplar"]},
        "alpha": 0.7,
        "kappa": 2,
        "seed": 3,
        "scale": 2,
    }
    r = client.post("/v1/synthesis", json=body, headers=staff)
    assert r.status_code == 202, r.text
    job = r.json()
    assert r.headers["location"] == f"/v1/jobs/{job['id']}"
    assert job["kind"] == "synthesis" and job["params"] == {
        "scan_id": scan["id"],
        "exemplars": {"forehead": seeded["exemplar"]},
        "alpha": 0.7,
        "kappa": 2.0,
        "seed": 3,
        "scale": 2,
    }
    assert job["subject_id"] == "S1"
    assert enqueued.calls == [(job["id"], "synthesis")]

    def refused(b, field):
        p = assert_problem(client.post("/v1/synthesis", json=b, headers=staff), 422)
        assert any(e["field"] == field for e in p["errors"]), p

    refused({**body, "scan_id": "nosuch"}, "scan_id")
    refused({**body, "exemplars": {"forehead": "nosuch"}}, "exemplars.forehead")
    refused(
        {**body, "exemplars": {"chin": seeded["exemplar"]}}, "exemplars.chin"
    )  # not in the scan's mask
    refused({**body, "exemplars": {"elbow": seeded["exemplar"]}}, "exemplars")
    refused({**body, "alpha": 1.5}, "alpha")
    refused({**body, "scale": 3}, "scale")
    refused({**body, "texel_aspect": {"forehead": 9}}, "texel_aspect")
    refused({**body, "texel_aspect": {"elbow": 1.5}}, "texel_aspect")
    assert_problem(client.post("/v1/synthesis", json=body, headers=bearer(tokens["capture"])), 403)

    r = client.post(
        "/v1/renders",
        json={"exemplar_id": seeded["exemplar"], "light": [0, 0, 2], "polarization": "cross"},
        headers=bearer(tokens["pipeline"]),
    )
    assert r.status_code == 202, r.text
    assert r.json()["kind"] == "render" and r.json()["params"] == {
        "exemplar_id": seeded["exemplar"],
        "light": [0.0, 0.0, 1.0],
        "polarization": "cross",
    }
    r = client.post("/v1/renders", json={"job_id": job["id"]}, headers=staff)
    assert r.status_code == 202 and r.json()["params"]["job_id"] == job["id"]
    assert_problem(
        client.post("/v1/renders", json={"job_id": seeded["failed"]}, headers=staff), 422
    )
    assert_problem(client.post("/v1/renders", json={}, headers=staff), 422)
    assert_problem(
        client.post(
            "/v1/renders",
            json={"exemplar_id": seeded["exemplar"], "job_id": job["id"]},
            headers=staff,
        ),
        422,
    )
    assert_problem(
        client.post(
            "/v1/renders",
            json={"exemplar_id": seeded["exemplar"], "light": [0, 0, 0]},
            headers=staff,
        ),
        422,
    )
    assert len(enqueued.calls) == 3


def test_webhooks_admin_only(client, tokens):
    admin = bearer(tokens["admin"])
    r = client.post(
        "/v1/webhooks",
        json={"url": "https://hooks.example.com/microgeo", "events": ["job.failed"]},
        headers=admin,
    )
    assert r.status_code == 201
    hook = r.json()
    assert len(hook["secret"]) >= 32 and hook["events"] == ["job.failed"] and hook["active"]
    listed = client.get("/v1/webhooks", headers=admin).json()["items"]
    assert [h["id"] for h in listed] == [hook["id"]] and "secret" not in listed[0]
    assert_problem(
        client.post("/v1/webhooks", json={"url": "ftp://x.example.com"}, headers=admin), 422
    )
    assert_problem(
        client.post(
            "/v1/webhooks",
            json={"url": "https://x.example.com", "events": ["job.exploded"]},
            headers=admin,
        ),
        422,
    )
    assert_problem(client.get("/v1/webhooks", headers=bearer(tokens["staff"])), 403)
    assert client.delete(f"/v1/webhooks/{hook['id']}", headers=admin).status_code == 204
    assert_problem(client.get(f"/v1/webhooks/{hook['id']}", headers=admin), 404)


def test_openapi_document(client):
    doc = client.get("/openapi.json").json()
    ops = {op["operationId"] for item in doc["paths"].values() for op in item.values()}
    assert {
        "create_session",
        "commit_session",
        "create_upload",
        "upload_patch",
        "upload_head",
        "list_jobs",
        "get_artifact_content",
        "list_exemplars",
        "create_scan",
        "create_synthesis",
        "create_render",
        "create_webhook",
        "create_api_token",
        "health",
    } <= ops
    assert "Problem" in doc["components"]["schemas"] and "Manifest" in doc["components"]["schemas"]
    body = doc["paths"]["/v1/sessions"]["post"]["requestBody"]["content"]["application/json"][
        "schema"
    ]
    assert body == {"$ref": "#/components/schemas/Manifest"}
    assert "HTTPValidationError" not in doc["components"]["schemas"]
    assert doc["components"]["securitySchemes"]["HTTPBearer"]["scheme"] == "bearer"


def test_unknown_query_parameters_are_refused(client, tokens, seeded):
    """A misspelt filter must not silently list everything."""
    staff = bearer(tokens["staff"])
    r = client.get("/v1/jobs", params={"sesion": "abc"}, headers=staff)
    body = assert_problem(r, 422, contains="'sesion'")
    assert body["errors"] == [{"field": "query.sesion", "message": "unknown query parameter"}]
    assert client.get("/v1/jobs", params={"session": "abc"}, headers=staff).json()["items"] == []
    assert_problem(client.get(f"/v1/jobs/{seeded['job']}", params={"x": "1"}, headers=staff), 422)
    r = client.get("/v1/jobs?state=failed&state=queued", headers=staff)
    assert assert_problem(r, 422, contains="more than once")["errors"][0]["field"] == "query.state"


def test_405_lists_every_allowed_method(client, tokens):
    r = client.put("/v1/tokens", headers=bearer(tokens["admin"]))
    assert_problem(r, 405)
    assert r.headers["allow"] == "GET, POST"
    r = client.get("/v1/uploads/abc", headers=bearer(tokens["admin"]))
    assert r.headers["allow"] == "DELETE, HEAD, PATCH"
