"""Webhook targets (issue 12): refused at registration and at delivery, pinned, signed with a
timestamp, delivered by their own task with retries; ``last_status`` only delivered/failed."""

from __future__ import annotations

import hashlib
import hmac
import http.server
import json
import threading
import time
from typing import ClassVar

import pytest

from services import webhook_targets
from services.settings import Settings
from tests.api_fixtures import assert_problem, bearer
from workers import webhooks

BAD = [
    ("http://127.0.0.1/", "loopback"),
    ("http://localhost:8080/", "loopback"),
    ("http://10.0.0.1/", "private"),
    ("http://192.168.1.2/x", "private"),
    ("http://169.254.169.254/latest/meta-data", "link-local"),
    ("http://2852039166/", "link-local"),  # 169.254.169.254 in decimal
    ("http://0xa9fea9fe/", "link-local"),  # ... in hex
    ("http://0251.0376.0251.0376/", "link-local"),  # ... in octal
    ("http://127.1/", "loopback"),
    ("http://[::1]/", "loopback"),
    ("http://[::ffff:169.254.169.254]/", "link-local"),
    ("http://[::ffff:10.0.0.1]/", "private"),
    ("http://[fe80::1]/", "link-local"),
    ("http://[fc00::1]/", "private"),
    ("http://224.0.0.1/", "multicast"),
    ("http://[ff02::1]/", "multicast"),
    ("http://0.0.0.0/", "unspecified"),
    ("http://240.0.0.1/", "reserved"),
    ("https://user:pass@hooks.example.com/", "credentials"),
    ("https://token@hooks.example.com/", "credentials"),
]


@pytest.fixture
def fake_dns(monkeypatch):
    """Names resolved by a table (the sandbox has no DNS)."""
    table: dict[str, list[str]] = {"localhost": ["127.0.0.1", "::1"], "hooks.example.com": ["93.184.216.34"]}

    def resolve(host, port):
        if host not in table:
            raise OSError("no such name")
        return table[host]

    monkeypatch.setattr(webhook_targets, "resolver", resolve)
    return table


@pytest.mark.parametrize(("url", "reason"), BAD)
def test_registration_refuses_non_public_targets(client, tokens, fake_dns, url, reason):
    r = client.post("/v1/webhooks", json={"url": url}, headers=bearer(tokens["admin"]))
    body = assert_problem(r, 422)
    assert reason in body["detail"], body
    assert body["errors"][0]["field"] == "url"
    assert client.get("/v1/webhooks", headers=bearer(tokens["admin"])).json()["items"] == []


def test_registration_accepts_public_and_allowed(client, tokens, fake_dns, workspace):
    admin = bearer(tokens["admin"])
    assert client.post("/v1/webhooks", json={"url": "https://hooks.example.com/x"}, headers=admin).status_code == 201
    fake_dns["mixed.example.com"] = ["93.184.216.34", "10.1.2.3"]  # one private address is enough
    assert_problem(client.post("/v1/webhooks", json={"url": "https://mixed.example.com/"}, headers=admin), 422)
    workspace.webhook_allow_hosts = ["127.0.0.0/8", "mixed.example.com"]
    assert client.post("/v1/webhooks", json={"url": "http://127.0.0.1:9/"}, headers=admin).status_code == 201
    assert client.post("/v1/webhooks", json={"url": "https://mixed.example.com/"}, headers=admin).status_code == 201
    assert_problem(client.post("/v1/webhooks", json={"url": "http://10.0.0.1/"}, headers=admin), 422)


def test_loose_ipv4_forms():
    p = webhook_targets.parse_ipv4_loose
    assert str(p("2852039166")) == "169.254.169.254"
    assert str(p("0x7f.1")) == "127.0.0.1"
    assert str(p("0177.0.0.1")) == "127.0.0.1"
    assert str(p("10.1")) == "10.0.0.1"
    assert p("hooks.example.com") is None and p("1.2.3.4.5") is None and p("256.1.1.1") is None


class _Receiver(http.server.BaseHTTPRequestHandler):
    calls: ClassVar[list] = []
    status = 200
    location = None

    def do_POST(self):
        body = self.rfile.read(int(self.headers["Content-Length"]))
        type(self).calls.append((self.path, dict(self.headers), body))
        self.send_response(type(self).status)
        if type(self).location:
            self.send_header("Location", type(self).location)
        self.send_header("Content-Length", "9")
        self.end_headers()
        self.wfile.write(b"secret-ok")

    def log_message(self, *a):
        pass


@pytest.fixture
def receiver():
    _Receiver.calls, _Receiver.status, _Receiver.location = [], 200, None
    srv = http.server.ThreadingHTTPServer(("127.0.0.1", 0), _Receiver)
    t = threading.Thread(target=srv.serve_forever, daemon=True)
    t.start()
    yield srv.server_address[1], _Receiver
    srv.shutdown()
    srv.server_close()


def _hook(workspace, url, secret="s" * 32):
    from services.db.models import Webhook
    from services.db.session import session_scope

    with session_scope(workspace.database_url) as db:
        h = Webhook(url=url, events=["job.succeeded"], secret=secret, active=True)
        db.add(h)
        db.flush()
        return h.id


def _status(workspace, hid):
    from services.db.models import Webhook
    from services.db.session import session_scope

    with session_scope(workspace.database_url) as db:
        return db.get(Webhook, hid).last_status


def test_delivery_signed_pinned_to_loopback_receiver(workspace, receiver, fake_dns):
    port, rec = receiver
    fake_dns["hooks.test"] = ["127.0.0.1"]
    workspace.webhook_allow_hosts = ["hooks.test"]
    hid = _hook(workspace, f"http://hooks.test:{port}/in?x=1")
    body = json.dumps({"event": "job.succeeded", "job": {"id": "j1"}})
    assert webhooks.deliver(hid, "job.succeeded", body, workspace) == "delivered"
    (path, headers, got), = rec.calls
    assert path == "/in?x=1" and got == body.encode()
    assert headers["Host"] == f"hooks.test:{port}" and headers["X-Microgeo-Event"] == "job.succeeded"
    ts = headers["X-Microgeo-Timestamp"]
    assert abs(int(ts) - time.time()) < 60
    expected = hmac.new(b"s" * 32, f"{ts}.".encode() + got, hashlib.sha256).hexdigest()
    assert headers["X-Microgeo-Signature"] == f"t={ts},v1={expected}"
    assert webhooks.verify("s" * 32, headers["X-Microgeo-Signature"], got)
    assert not webhooks.verify("s" * 32, headers["X-Microgeo-Signature"], got, now=int(ts) + 3600)  # stale
    assert _status(workspace, hid) == "delivered"


def test_delivery_refuses_a_name_that_turns_private(workspace, receiver, fake_dns):
    port, rec = receiver
    fake_dns["rebind.example.com"] = ["93.184.216.34"]
    hid = _hook(workspace, f"http://rebind.example.com:{port}/")
    webhooks.check_url(f"http://rebind.example.com:{port}/", workspace, require_resolution=True)  # fine now
    fake_dns["rebind.example.com"] = ["127.0.0.1"]  # ... and loopback at delivery time
    assert webhooks.deliver(hid, "job.succeeded", "{}", workspace, final=False) == "failed"  # no retry
    assert rec.calls == [] and _status(workspace, hid) == "failed"
    # Not allowed by name either, without the setting: an IP-literal loopback receiver.
    hid2 = _hook(workspace, f"http://127.0.0.1:{port}/")
    assert webhooks.deliver(hid2, "job.succeeded", "{}", workspace) == "failed" and rec.calls == []
    fake_dns.pop("rebind.example.com")  # a name that no longer resolves
    assert webhooks.deliver(hid, "job.succeeded", "{}", workspace) == "failed"


@pytest.mark.parametrize("status", [500, 404, 302])
def test_failed_attempts_retry_then_fail_coarsely(workspace, receiver, status):
    port, rec = receiver
    rec.status, rec.location = status, f"http://127.0.0.1:{port}/elsewhere"
    workspace.webhook_allow_hosts = ["127.0.0.1"]
    hid = _hook(workspace, f"http://127.0.0.1:{port}/")
    with pytest.raises(webhooks.RetryDelivery):
        webhooks.deliver(hid, "job.succeeded", "{}", workspace, final=False)
    assert webhooks.deliver(hid, "job.succeeded", "{}", workspace, final=True) == "failed"
    assert [c[0] for c in rec.calls] == ["/", "/"]  # no redirect followed
    assert _status(workspace, hid) == "failed"  # not the code, not the body


def test_backoff_is_exponential_and_capped():
    s = Settings(webhook_backoff_s=10, webhook_backoff_max_s=100)
    assert [webhooks.backoff_s(n, s) for n in range(5)] == [10, 20, 40, 80, 100]


def test_job_end_only_queues_delivery_tasks(workspace, monkeypatch, receiver):
    from services.db.models import Job, JobState
    from services.db.session import session_scope

    port, rec = receiver
    sent = []
    monkeypatch.setattr(webhooks, "send", lambda *a: sent.append(a))
    hid = _hook(workspace, f"http://127.0.0.1:{port}/")
    with session_scope(workspace.database_url) as db:
        job = Job(kind="probe", queue="measure", state=JobState.succeeded, params={})
        db.add(job)
        db.flush()
        jid = job.id
    webhooks.job_finished(jid, workspace)
    assert rec.calls == [] and len(sent) == 1
    (h, event, body, job_id), = sent
    assert (h, event, job_id) == (hid, "job.succeeded", jid) and json.loads(body)["job"]["id"] == jid


def test_delivery_task_registered_on_its_queue():
    import workers.tasks  # noqa: F401
    from workers.app import app
    from workers.kinds import TASK_QUEUE

    assert webhooks.DELIVER_TASK in app.tasks
    assert TASK_QUEUE[webhooks.DELIVER_TASK] == webhooks.DELIVER_QUEUE == "render"


def test_delivery_task_retries_then_records_failed(workspace, receiver, monkeypatch):
    from workers import tasks

    port, rec = receiver
    rec.status = 503
    hid = _hook(workspace, f"http://127.0.0.1:{port}/")
    settings = Settings(webhook_allow_hosts=["127.0.0.1"], webhook_max_retries=2, webhook_backoff_s=0)
    monkeypatch.setattr(tasks, "get_settings", lambda: settings)
    result = tasks.webhook_deliver.apply(args=[hid, "job.succeeded", "{}", None])  # eager: retries run inline
    assert result.get() == "failed"
    assert len(rec.calls) == 3 and _status(workspace, hid) == "failed"
    rec.status = 204
    assert tasks.webhook_deliver.apply(args=[hid, "job.succeeded", "{}", None]).get() == "delivered"
