"""``Idempotency-Key`` on POST /v1/scans, /v1/synthesis, /v1/renders: the same key and body
answer the first result, another body 409, kept 24 h (on SQLite and PostgreSQL)."""

from __future__ import annotations

from datetime import UTC, datetime, timedelta

import numpy as np
import pytest

from services import imageio
from tests.api_fixtures import assert_problem, bearer


@pytest.fixture
def scan_files(tmp_path):
    disp = np.random.default_rng(0).normal(scale=5, size=(48, 48)).astype(np.float32)
    d = imageio.write_exr(tmp_path / "d.exr", disp, kind="displacement", pixel_size_um=20.0,
                          units="um")
    m = imageio.write_mask_png(tmp_path / "m.png", np.ones((48, 48), np.uint8))
    return d, m


def _post_scan(client, token, d, m, key, name="s"):
    with open(d, "rb") as fd, open(m, "rb") as fm:
        return client.post("/v1/scans", files={"displacement": ("d.exr", fd), "mask": ("m.png", fm)},
                           data={"name": name}, headers=bearer(token, **{"Idempotency-Key": key}))


def _rows(workspace, model):
    from services.db.session import session_scope

    with session_scope(workspace.database_url) as db:
        return db.query(model).count()


@pytest.mark.alldb
def test_scan_and_synthesis_replayed_conflicting_body_409(workspace, client, tokens, enqueued,
                                                        scan_files, tmp_path):
    from services.db.models import FaceScan, Job

    d, m = scan_files
    staff = tokens["staff"]
    r1 = _post_scan(client, staff, d, m, "scan-key-1")
    assert r1.status_code == 201, r1.text
    r2 = _post_scan(client, staff, d, m, "scan-key-1")  # a new multipart boundary, same content
    assert r2.status_code == 201 and r2.json()["id"] == r1.json()["id"]
    assert r2.headers["idempotent-replayed"] == "true"
    assert r2.headers["location"] == f"/v1/scans/{r1.json()['id']}"
    assert _rows(workspace, FaceScan) == 1
    body = assert_problem(_post_scan(client, staff, d, m, "scan-key-1", name="other"), 409,
                          contains="another request body")
    assert body["idempotency_key"] == "scan-key-1"
    assert _rows(workspace, FaceScan) == 1

    from services.exemplar_import import import_exemplar
    from tests.test_client_remote import exemplar_folder

    ex = import_exemplar(exemplar_folder(tmp_path, size=64), region="forehead")
    req = {"scan_id": r1.json()["id"], "exemplars": {"forehead": ex["id"]}, "scale": 2}
    h = bearer(staff, **{"Idempotency-Key": "syn-1"})
    a = client.post("/v1/synthesis", json=req, headers=h)
    from services.synthesis.params import SynthesisParams

    same = {**req, "kappa": SynthesisParams.kappa}  # the default, by value
    b = client.post("/v1/synthesis", json=same, headers=h)
    assert a.status_code == b.status_code == 202, (a.text, b.text)
    assert a.json()["id"] == b.json()["id"] and b.headers["location"] == a.headers["location"]
    assert len(enqueued.calls) == 1 and _rows(workspace, Job) == 1
    assert_problem(client.post("/v1/synthesis", json={**req, "seed": 7}, headers=h), 409)
    # Keys are per token and per operation; no key: a new job each time.
    c = client.post("/v1/synthesis", json=req, headers=bearer(tokens["pipeline"],
                                                              **{"Idempotency-Key": "syn-1"}))
    assert c.status_code == 202 and c.json()["id"] != a.json()["id"]
    r = client.post("/v1/renders", json={"job_id": a.json()["id"]}, headers=h)
    assert r.status_code == 202 and r.json()["kind"] == "render"
    n = _rows(workspace, Job)
    assert client.post("/v1/synthesis", json=req, headers=bearer(staff)).status_code == 202
    assert _rows(workspace, Job) == n + 1


def test_refused_request_keeps_no_key_and_keys_expire(workspace, client, tokens, enqueued):
    from services.db.models import IdempotencyKey, Job
    from services.db.session import session_scope

    h = bearer(tokens["staff"], **{"Idempotency-Key": "k"})
    req = {"scan_id": "nope", "exemplars": {"forehead": "nope"}}
    assert_problem(client.post("/v1/synthesis", json=req, headers=h), 422, contains="no scan")
    assert _rows(workspace, IdempotencyKey) == 0  # a refusal reserves nothing
    assert_problem(client.post("/v1/synthesis", json=req, headers=h), 422)
    # A bad key is refused (printable ASCII, 1 to 255 characters).
    bad = bearer(tokens["staff"], **{"Idempotency-Key": "x" * 256})
    assert_problem(client.post("/v1/synthesis", json=req, headers=bad), 422)

    # A key past its 24 h names nothing: the same key makes a new job.
    from services.exemplar_import import import_exemplar

    ex = import_exemplar(_ex(workspace), region="forehead")
    job_req = {"exemplar_id": ex["id"]}
    first = client.post("/v1/renders", json=job_req, headers=h).json()["id"]
    assert client.post("/v1/renders", json=job_req, headers=h).json()["id"] == first
    with session_scope(workspace.database_url) as db:
        row = db.query(IdempotencyKey).one()
        assert row.status == 202 and row.resource_id == first
        created = row.created_at.replace(tzinfo=row.created_at.tzinfo or UTC)
        assert row.expires_at.replace(tzinfo=row.expires_at.tzinfo or UTC) - created \
            == pytest.approx(timedelta(hours=24), abs=timedelta(seconds=5))
        row.expires_at = datetime.now(UTC) - timedelta(seconds=1)
    again = client.post("/v1/renders", json=job_req, headers=h).json()["id"]
    assert again != first and _rows(workspace, Job) == 2

    from api.idempotency import sweep_idempotency_keys

    with session_scope(workspace.database_url) as db:
        db.query(IdempotencyKey).update({"expires_at": datetime.now(UTC) - timedelta(seconds=1)})
    with session_scope(workspace.database_url) as db:
        assert sweep_idempotency_keys(db) == 1
    assert _rows(workspace, IdempotencyKey) == 0


def _ex(workspace):
    from tests.test_client_remote import exemplar_folder

    return exemplar_folder(workspace.home.parent, size=64)


def test_key_in_progress_answers_409_retry_after(workspace, client, tokens):
    """A second request while the first is still handled (its reservation without an answer)."""
    from services.db.models import ApiToken, IdempotencyKey
    from services.db.session import session_scope
    from services.tokens import authenticate

    req = {"exemplar_id": "x"}
    with session_scope(workspace.database_url) as db:
        token = authenticate(db, tokens["staff"])
        assert isinstance(token, ApiToken)
        from api.idempotency import fingerprint
        from api.schemas import RenderRequest

        db.add(IdempotencyKey(token_id=token.id, operation="create_render", key="busy",
                              fingerprint=fingerprint(RenderRequest(**req).model_dump(mode="json")),
                              expires_at=datetime.now(UTC) + timedelta(hours=1)))
    r = client.post("/v1/renders", json=req, headers=bearer(tokens["staff"],
                                                            **{"Idempotency-Key": "busy"}))
    body = assert_problem(r, 409, contains="still in progress")
    assert r.headers["retry-after"] == "2" and body["idempotency_key"] == "busy"
    with session_scope(workspace.database_url) as db:  # the other request's row is untouched
        assert db.query(IdempotencyKey).one().status is None
