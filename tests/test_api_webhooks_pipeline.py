"""Webhooks a pipeline can use: pipeline tokens register their own, events per root job (child
tiles only with ``include_children``), ``session.measured`` and ``exemplar.created`` after a
measurement; delivered by a real worker process to a real HTTP receiver, signed."""

from __future__ import annotations

import json
import time

from tests.api_fixtures import assert_problem, bearer
from tests.conftest import WorkerProcess
from tests.test_webhooks_security import receiver  # noqa: F401  (the fixture)


def test_pipeline_tokens_manage_their_own(client, tokens, workspace):
    workspace.webhook_allow_hosts = ["127.0.0.0/8"]
    pipe, admin = bearer(tokens["pipeline"]), bearer(tokens["admin"])
    r = client.post("/v1/webhooks", json={"url": "http://127.0.0.1:9/a",
                                          "events": ["job.succeeded", "exemplar.created"]},
                    headers=pipe)
    assert r.status_code == 201, r.text
    hook = r.json()
    assert hook["include_children"] is False and len(hook["secret"]) >= 16
    assert sorted(hook["events"]) == ["exemplar.created", "job.succeeded"]
    mine = client.post("/v1/webhooks", json={"url": "http://127.0.0.1:9/b"}, headers=admin).json()
    assert [h["id"] for h in client.get("/v1/webhooks", headers=pipe).json()["items"]] == [hook["id"]]
    assert {h["id"] for h in client.get("/v1/webhooks", headers=admin).json()["items"]} == {
        hook["id"], mine["id"]}
    assert_problem(client.get(f"/v1/webhooks/{mine['id']}", headers=pipe), 404)
    assert_problem(client.delete(f"/v1/webhooks/{mine['id']}", headers=pipe), 404)
    assert_problem(client.post("/v1/webhooks", json={"url": "http://127.0.0.1:9/"},
                               headers=bearer(tokens["staff"])), 403)
    assert_problem(client.post("/v1/webhooks", json={"url": "http://127.0.0.1:9/",
                                                     "events": ["session.deleted"]}, headers=pipe), 422)
    assert client.delete(f"/v1/webhooks/{hook['id']}", headers=pipe).status_code == 204
    assert client.get(f"/v1/webhooks/{mine['id']}", headers=admin).status_code == 200


def _finished_job(db, state="succeeded", **kw):
    from services.db.models import Job, JobState

    job = Job(queue="synthesis", state=JobState(state), params={}, **kw)
    db.add(job)
    db.flush()
    return job.id


def test_root_job_events_delivered_by_a_worker(workspace, client, tokens, receiver):  # noqa: F811
    from services.db.session import session_scope
    from workers import webhooks

    port, rec = receiver
    workspace.webhook_allow_hosts = ["127.0.0.0/8"]
    url = f"http://127.0.0.1:{port}"
    roots = client.post("/v1/webhooks", json={"url": url + "/roots"},
                        headers=bearer(tokens["pipeline"])).json()
    every = client.post("/v1/webhooks", json={"url": url + "/every", "events": ["job.failed"],
                                              "include_children": True},
                        headers=bearer(tokens["admin"])).json()
    w = WorkerProcess(workspace, queues="render", concurrency=2,
                      env_extra={"MICROGEO_WEBHOOK_ALLOW_HOSTS": '["127.0.0.0/8"]'})
    try:
        with session_scope(workspace.database_url) as db:
            root = _finished_job(db, kind="synthesis")
            tile = _finished_job(db, "failed", kind="synthesis_tile", parent_id=root)
            measure = _finished_job(db, kind="measure", session_id="sess1",
                                    result={"exemplar_id": "ex1"})
        for jid in (tile, root, measure):
            webhooks.job_finished(jid, workspace)  # as the worker's runtime calls it
        want = {("/roots", "job.succeeded", root), ("/roots", "job.succeeded", measure),
                ("/roots", "session.measured", measure), ("/roots", "exemplar.created", measure),
                ("/every", "job.failed", tile)}  # a child's event: only with include_children
        t0 = time.time()
        while len(rec.calls) < len(want) and time.time() - t0 < 30:
            time.sleep(0.1)
        time.sleep(0.5)  # nothing more arrives
    finally:
        w.stop()
    got = set()
    secrets = {"/roots": roots["secret"], "/every": every["secret"]}
    for path, headers, body in rec.calls:
        payload = json.loads(body)
        assert headers["X-Microgeo-Event"] == payload["event"]
        assert webhooks.verify(secrets[path], headers["X-Microgeo-Signature"], body)
        got.add((path, payload["event"], payload["job"]["id"]))
        if payload["event"] == "session.measured":
            assert payload["session"] == {"id": "sess1"}
        if payload["event"] == "exemplar.created":
            assert payload["exemplar"] == {"id": "ex1"}
    assert got == want and len(rec.calls) == len(want), rec.calls

