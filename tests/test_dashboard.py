"""The studio dashboard (issue 7) in a real browser: Debian's Chromium driven by Playwright,
headless, against the API over HTTP (a uvicorn process serving ``create_app()`` with the
dashboard mounted), with a real Celery worker where a test needs one.

Screenshots of the main pages go to tests/screenshots/ (git-ignored) for review.

UI-only tests make their data directly (database rows through ``workers.dispatch.create_job``,
artifacts through ``workers.artifacts.store_file``); the end-to-end tests push a simulated
capture with the capture agent and let the worker measure it, and skip with a reason where the
science they need (``services.measure``, ``services.synthesis.jobs``) is not in the tree yet.
"""

from __future__ import annotations

import importlib.util
import json
import math
import re
import shutil
import subprocess
import sys
import time
import uuid
import warnings
from datetime import UTC, datetime, timedelta
from pathlib import Path

import httpx
import numpy as np
import pytest

from tests.conftest import REPO, free_port, stop_group, subprocess_env, wait_job

CHROMIUM = Path("/usr/bin/chromium")
CHROMIUM_ARGS = [
    "--no-sandbox",
    "--disable-gpu",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--no-first-run",
    "--disable-quic",
]
SCREENSHOTS = REPO / "tests" / "screenshots"
VIEWPORT = {"width": 1280, "height": 800}
CSP_WATCH = """document.addEventListener('securitypolicyviolation', (e) => {
    (window.__csp = window.__csp || []).push(`${e.violatedDirective} ${e.blockedURI} ${e.sourceFile}:${e.lineNumber}`);
});"""

playwright_sync = pytest.importorskip(
    "playwright.sync_api",
    reason="Python Playwright is not installed "
    "(pip install 'playwright>=1.40'; never `playwright install`)",
)
expect = playwright_sync.expect

if not CHROMIUM.exists():
    pytest.skip(
        f"Debian's chromium is not installed at {CHROMIUM} (apt-get install chromium)",
        allow_module_level=True,
    )

HAS_MEASURE = importlib.util.find_spec("services.measure") is not None
HAS_SYNTHESIS = (
    importlib.util.find_spec("services.synthesis.jobs") is not None
    and importlib.util.find_spec("services.preview") is not None
)


# --------------------------------------------------------------------------- servers, browser
class DashboardServer:
    """``create_app()`` with ``api.dashboard.mount`` (a no-op once create_app mounts it itself),
    served by uvicorn in its own process, like ``microgeo serve``."""

    CODE = (
        "import sys, uvicorn\n"
        "from api.main import create_app\n"
        "from api.dashboard import mount\n"
        "app = create_app()\n"
        "mount(app)\n"
        "uvicorn.run(app, host='127.0.0.1', port=int(sys.argv[1]), log_level='warning')\n"
    )

    def __init__(self, settings):
        self.port = free_port()
        self.url = f"http://127.0.0.1:{self.port}"
        self.log_path = settings.home / f"dashboard-{self.port}.log"
        self._log = open(self.log_path, "wb")  # noqa: SIM115 (closed in stop())
        self.proc = subprocess.Popen(
            [sys.executable, "-c", self.CODE, str(self.port)],
            env=subprocess_env(settings),
            stdout=self._log,
            stderr=subprocess.STDOUT,
            cwd=str(REPO),
            start_new_session=True,
        )
        t0 = time.time()
        while time.time() - t0 < 60:
            if self.proc.poll() is not None:
                raise RuntimeError(f"dashboard server exited early:\n{self.log_path.read_text()}")
            try:
                if httpx.get(self.url + "/v1/health", timeout=1).status_code == 200:
                    return
            except httpx.HTTPError:
                pass
            time.sleep(0.05)
        raise RuntimeError("dashboard server did not become healthy")

    def stop(self):
        stop_group(self.proc)
        self._log.close()


@pytest.fixture
def dash(workspace):
    srv = DashboardServer(workspace)
    yield srv.url
    srv.stop()


@pytest.fixture(scope="module")
def browser():
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        pw = playwright_sync.sync_playwright().start()
    b = pw.chromium.launch(executable_path=str(CHROMIUM), headless=True, args=CHROMIUM_ARGS)
    yield b
    b.close()
    pw.stop()


@pytest.fixture
def page(browser):
    context = browser.new_context(viewport=VIEWPORT)
    pg = context.new_page()
    errors: list[str] = []
    pg.on("pageerror", lambda exc: errors.append(str(exc)))
    # The page runs under a strict Content-Security-Policy: anything it blocks is a bug.
    pg.add_init_script(CSP_WATCH)
    pg.set_default_timeout(15000)
    yield pg
    try:
        csp = pg.evaluate("window.__csp || []")
    except playwright_sync.Error:  # the page is gone (closed by the test)
        csp = []
    context.close()
    assert not errors, f"uncaught errors in the page: {errors}"
    assert not csp, f"Content-Security-Policy violations: {csp}"


def shot(page, name: str, *, full_page: bool = True) -> Path:
    SCREENSHOTS.mkdir(parents=True, exist_ok=True)
    path = SCREENSHOTS / f"{name}.png"
    page.screenshot(path=str(path), full_page=full_page)
    return path


def sign_in(page, url: str, token: str, hash_: str = "") -> None:
    page.goto(f"{url}/{hash_}")
    page.get_by_label("API token").fill(token)
    page.get_by_role("button", name="Sign in").click()
    expect(page.locator("#who-role")).to_be_visible()


def bearer(token: str) -> dict[str, str]:
    return {"Authorization": f"Bearer {token}"}


# --------------------------------------------------------------------------- data
def _db(settings):
    from services.db.session import session_scope

    return session_scope(settings.database_url)


def token_id(settings, plain: str) -> str:
    from services.tokens import authenticate

    with _db(settings) as db:
        return authenticate(db, plain).id


def seed_session(
    settings,
    owner_id: str,
    *,
    client_id: str,
    subject: str = "S1",
    region: str = "forehead",
    frames: int = 4,
    uploaded: int = 2,
    partial: float | None = 0.4,
) -> str:
    """A capture session with ``uploaded`` frames verified and one part-way (``partial``)."""
    from services.db.models import CaptureSession, Frame, SessionState, Subject, Upload, UploadState

    shas = [uuid.uuid4().hex * 2 for _ in range(frames)]
    manifest = {
        "schema": "microgeo.capture/1",
        "client_session_id": client_id,
        "subject": {"id": subject, "region": region},
        "rig": {"id": "dome12", "kind": "dome12"},
        "camera": {"pixel_size_um": 7.0, "width": 64, "height": 64},
        "frames": [
            {
                "file": f"frame_{i:02d}.exr",
                "condition": "full_on",
                "polarization": "parallel",
                "sha256": s,
            }
            for i, s in enumerate(shas)
        ],
    }
    with _db(settings) as db:
        if db.get(Subject, subject) is None:
            db.add(Subject(id=subject))
            db.flush()
        s = CaptureSession(
            client_session_id=client_id,
            owner_token_id=owner_id,
            subject_id=subject,
            region=region,
            rig_kind="dome12",
            manifest=manifest,
            state=SessionState.open,
        )
        s.frames = [
            Frame(
                index=i,
                file=f"frame_{i:02d}.exr",
                condition="full_on",
                polarization="parallel",
                sha256=sha,
                size=20000 if i < uploaded else None,
                object_key=f"sha256/{sha}" if i < uploaded else None,
            )
            for i, sha in enumerate(shas)
        ]
        db.add(s)
        db.flush()
        for i in range(uploaded):
            db.add(
                Upload(
                    session_id=s.id,
                    owner_token_id=owner_id,
                    file=f"frame_{i:02d}.exr",
                    length=20000,
                    offset=20000,
                    sha256=shas[i],
                    state=UploadState.complete,
                )
            )
        if partial is not None and uploaded < frames:
            db.add(
                Upload(
                    session_id=s.id,
                    owner_token_id=owner_id,
                    file=f"frame_{uploaded:02d}.exr",
                    length=20000,
                    offset=int(20000 * partial),
                    sha256=shas[uploaded],
                    state=UploadState.in_progress,
                )
            )
        return s.id


def seed_jobs(
    settings, n: int, *, states=("queued", "succeeded", "failed", "cancelled")
) -> list[str]:
    """``n`` jobs of mixed kinds, states and subjects, one second apart, newest last."""
    from services.db.models import Job, JobState
    from workers.dispatch import create_job

    kinds = ("measure", "render", "synthesis")
    now = datetime.now(UTC)
    ids = []
    with _db(settings) as db:
        for i in range(n):
            job = create_job(db, kind=kinds[i % 3], params={"n": i}, subject_id=f"S{i % 4}")
            job.state = JobState(states[i % len(states)])
            job.created_at = now - timedelta(seconds=n - i + 5)
            if job.state != JobState.queued:
                job.started_at = job.created_at + timedelta(seconds=1.5)
                job.finished_at = job.started_at + timedelta(seconds=3 + i % 7)
                job.progress = 1.0 if job.state == JobState.succeeded else 0.4
                job.message = {"succeeded": "done", "failed": "", "cancelled": "cancelled"}[
                    job.state.value
                ]
                if job.state == JobState.failed:
                    job.error = f"frame_{i:02d}.exr: the file is truncated"
            ids.append(job.id)
        db.flush()
        assert db.query(Job).count() >= n
    return ids


def seed_old_jobs(settings, n: int) -> None:
    """``n`` finished jobs from last week, inserted in one statement (a busy studio's history)."""
    from sqlalchemy import insert

    from services.db.models import Job, JobState, new_id

    t0 = datetime.now(UTC) - timedelta(days=7)
    rows = [
        {
            "id": new_id(),
            "kind": "measure",
            "queue": "measure",
            "state": JobState.succeeded,
            "progress": 1.0,
            "message": "done",
            "log": "",
            "params": {},
            "result": {},
            "attempts": 1,
            "cancel_requested": False,
            "subject_id": "bulk",
            "created_at": t0 + timedelta(seconds=i),
            "timings": {},
        }
        for i in range(n)
    ]
    with _db(settings) as db:
        db.execute(insert(Job), rows)


def _normals(height: np.ndarray, pitch: float) -> np.ndarray:
    gy, gx = np.gradient(height.astype(np.float64), pitch)
    n = np.dstack([-gx, -gy, np.ones_like(gx)])
    return (n / np.linalg.norm(n, axis=2, keepdims=True)).astype(np.float32)


def seed_exemplar(
    settings,
    tmp: Path,
    *,
    subject: str,
    region: str,
    size: int = 64,
    seed: int = 0,
    lobes=((0.15, 0.88), (0.05, 0.12)),
) -> str:
    """An exemplar with its maps (EXR), previews (PNG) and BRDF, stored like a measurement's."""
    from services.db.models import Exemplar, Subject
    from services.imageio import write_exr
    from services.preview import write_previews
    from services.skin import generate_skin
    from services.storage import open_store
    from workers.artifacts import store_folder

    pitch = 7.0
    heights = generate_skin((size, size), region=region, pixel_size_um=pitch, seed=seed)
    normals = _normals(heights, pitch)
    rng = np.random.default_rng(seed)
    spec = (0.5 + 0.1 * rng.standard_normal((size, size))).clip(0.2, 0.9).astype(np.float32)
    diffuse = np.dstack([np.full((size, size), c, np.float32) for c in (0.55, 0.38, 0.3)]) * (
        1 + 0.05 * normals[:, :, :1]
    )
    render = (spec * normals[:, :, 2] ** 8 + diffuse[:, :, 0] * normals[:, :, 2]).astype(np.float32)
    folder = tmp / f"exemplar-{subject}-{region}-{seed}"
    folder.mkdir(parents=True)
    write_exr(
        folder / "displacement.exr", heights, kind="displacement", pixel_size_um=pitch, units="um"
    )
    write_exr(folder / "normals.exr", normals, kind="normal", pixel_size_um=pitch)
    write_exr(folder / "specular_albedo.exr", spec, kind="specular_albedo", pixel_size_um=pitch)
    write_exr(folder / "diffuse_albedo.exr", diffuse, kind="diffuse_albedo", pixel_size_um=pitch)
    brdf = {"lobes": [{"m": m, "weight": w} for m, w in lobes], "eta": 1.33, "residual": 0.021}
    (folder / "brdf.json").write_text(json.dumps(brdf))
    write_previews(
        {
            "displacement": heights,
            "normals": normals,
            "specular_albedo": spec,
            "diffuse_albedo": diffuse,
        },
        folder / "previews",
        kinds={"normals": "normal"},
    )
    write_previews({"render": np.dstack([render] * 3)}, folder / "renders")
    store = open_store(settings.store_url)
    with _db(settings) as db:
        if db.get(Subject, subject) is None:
            db.add(Subject(id=subject))
            db.flush()
        ex = Exemplar(
            subject_id=subject,
            region=region,
            pixel_size_um=pitch,
            width=size,
            height=size,
            brdf=brdf,
            report={"normals": {"rms_deg": 1.2}, "displacement_rms_um": float(heights.std())},
        )
        db.add(ex)
        db.flush()
        ex.maps = store_folder(db, store, folder, exemplar_id=ex.id)
        return ex.id


def upload_scan(url: str, token: str, tmp: Path, *, size: int = 256, name: str = "face A") -> dict:
    """A face scan through the API (multipart): displacement EXR and a two-region mask."""
    from services.imageio import write_exr, write_png
    from services.skin import generate_skin

    disp = generate_skin((size, size), region="cheeks", pixel_size_um=60.0, seed=3) * 4.0
    labels = np.ones((size, size), np.float32)  # forehead
    labels[size // 2 :] = 4  # cheeks
    d = tmp / "scan"
    d.mkdir(exist_ok=True)
    write_exr(d / "displacement.exr", disp, kind="displacement", pixel_size_um=60.0, units="um")
    write_png(d / "mask.png", labels / 255.0)
    with open(d / "displacement.exr", "rb") as fd, open(d / "mask.png", "rb") as fm:
        r = httpx.post(
            f"{url}/v1/scans",
            headers=bearer(token),
            data={"name": name, "subject_id": "S9"},
            files={
                "displacement": ("displacement.exr", fd, "image/x-exr"),
                "mask": ("mask.png", fm, "image/png"),
            },
            timeout=30,
        )
    assert r.status_code == 201, r.text
    return {**r.json(), "pixels": disp}


def update_job(settings, job_id: str, **fields) -> None:
    from services.db.models import Job

    with _db(settings) as db:
        job = db.get(Job, job_id)
        for k, v in fields.items():
            setattr(job, k, v)


# --------------------------------------------------------------------------- tests
def test_dashboard_is_served_and_left_out_of_the_openapi_document(workspace):
    from starlette.testclient import TestClient

    from api.dashboard import mount
    from api.main import create_app

    app = create_app(workspace)
    mount(app)
    mount(app)  # idempotent
    assert sum(1 for r in app.routes if getattr(r, "path", None) == "/") == 1
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        client = TestClient(app)
    with client:
        r = client.get("/")
        assert r.status_code == 200 and r.headers["content-type"].startswith("text/html")
        assert "script-src 'self'" in r.headers["content-security-policy"]
        assert '<script type="module" src="/static/app.js">' in r.text
        for name in ("app.js", "api.js", "exr.js", "zoom.js", "ui.js", "app.css", "pages/jobs.js"):
            s = client.get(f"/static/{name}")
            assert s.status_code == 200, name
        missing = client.get("/static/nope.js")
        assert (
            missing.status_code == 404
            and missing.headers["content-type"] == "application/problem+json"
        )
        doc = client.get("/openapi.json").json()
        assert not [p for p in doc["paths"] if not p.startswith("/v1/")]
        assert client.get("/v1/jobs").status_code == 401  # the API is untouched


def test_sign_in_roles_and_refusals(workspace, dash, page, capture_token, staff_token, admin_token):
    other = seed_session(
        workspace, token_id(workspace, admin_token), client_id="rig-b/2024-01-01/other"
    )
    mine = seed_session(
        workspace,
        token_id(workspace, capture_token),
        client_id="rig-a/2024-01-02/mine",
        subject="S2",
        uploaded=4,
        partial=None,
    )
    # A wrong token is refused in plain words, and nothing is stored.
    page.goto(dash + "/")
    expect(page.get_by_role("heading", name="Sign in to microgeo studio")).to_be_visible()
    shot(page, "signin")
    expect(page.get_by_label("API token")).to_be_focused()
    page.keyboard.type("mg_not-a-real-token")
    page.keyboard.press("Enter")
    expect(page.locator("#signin-error")).to_contain_text("not accepted")
    assert page.evaluate("sessionStorage.getItem('microgeo.token')") is None

    # Keyboard only: the token field has the focus; Enter signs in.
    page.get_by_label("API token").fill(capture_token)
    page.keyboard.press("Enter")
    expect(page.locator("#who-role")).to_have_text("capture")
    assert page.evaluate("sessionStorage.getItem('microgeo.token')") == capture_token
    nav = page.locator("#nav")
    expect(nav.get_by_role("link")).to_have_text(["Sessions", "Jobs"])  # no Exemplars, no Admin
    # A capture token sees only its own sessions (the API filters; the page shows what it gets).
    expect(page.locator("#sessions-table tbody tr")).to_have_count(1)
    expect(page.locator("#sessions-table")).to_contain_text("rig-a/2024-01-02/mine")
    expect(page.locator("#sessions-table")).not_to_contain_text("other")
    # Tab reaches the navigation with a visible focus ring.
    page.locator("#nav a").first.focus()
    outline = page.evaluate("getComputedStyle(document.activeElement).outlineStyle")
    assert outline not in ("none", ""), outline
    # Navigating to what the role may not use anyway: a refusal in plain words.
    page.goto(dash + "/#/admin")
    expect(page.get_by_role("heading", name="Not available with this token")).to_be_visible()
    expect(page.get_by_role("alert")).to_contain_text("needs an admin token")
    expect(page.get_by_role("alert")).to_contain_text("role is capture")
    shot(page, "refused-admin")
    page.goto(dash + "/#/exemplars")
    expect(page.get_by_role("alert")).to_contain_text("for studio staff")
    # ... and the API refuses it as well.
    status = page.evaluate("""async () => (await fetch('/v1/tokens', {headers: {Authorization:
        'Bearer ' + sessionStorage.getItem('microgeo.token')}})).status""")
    assert status == 403
    # Someone else's session: the API answers 404, shown in plain words.
    page.goto(dash + f"/#/sessions/{other}")
    expect(page.locator(".page-errors")).to_contain_text(f"Not found: no session {other}.")
    page.goto(dash + f"/#/sessions/{mine}")
    expect(page.locator("h1")).to_contain_text("rig-a/2024-01-02/mine")

    # Staff see every session and the staff pages, but not the admin page.
    page.get_by_role("button", name="Sign out").click()
    expect(page.get_by_label("API token")).to_be_visible()
    assert page.evaluate("sessionStorage.getItem('microgeo.token')") is None
    sign_in(page, dash, staff_token, "#/sessions")
    expect(nav.get_by_role("link")).to_have_text(
        ["Sessions", "Jobs", "Exemplars", "Scans", "Synthesis"]
    )
    expect(page.locator("#sessions-table tbody tr")).to_have_count(2)

    # Admin: the Admin page is offered.
    page.get_by_role("button", name="Sign out").click()
    sign_in(page, dash, admin_token)
    expect(nav.get_by_role("link", name="Admin")).to_be_visible()

    # A token revoked while signed in: the next request signs the page out with a reason.
    from services.tokens import revoke

    with _db(workspace) as db:
        revoke(db, token_id(workspace, admin_token))
    page.goto(dash + "/#/jobs")
    page.reload()
    expect(page.locator("#signin-error")).to_contain_text("no longer accepted")


def test_sessions_list_and_detail_with_frames_and_measurement(
    workspace, dash, page, staff_token, capture_token
):
    from services.db.models import CaptureSession, JobState, SessionState
    from workers.dispatch import create_job

    owner = token_id(workspace, capture_token)
    open_id = seed_session(
        workspace, owner, client_id="rig-a/2024-03-01/open", frames=6, uploaded=3, partial=0.5
    )
    done_id = seed_session(
        workspace,
        owner,
        client_id="rig-a/2024-03-02/committed",
        subject="S3",
        region="cheeks",
        frames=4,
        uploaded=4,
        partial=None,
    )
    with _db(workspace) as db:
        job = create_job(
            db,
            kind="measure",
            params={"session_id": done_id},
            owner_token_id=owner,
            subject_id="S3",
            session_id=done_id,
        )
        s = db.get(CaptureSession, done_id)
        s.state, s.measure_job_id, s.committed_at = (
            SessionState.committed,
            job.id,
            datetime.now(UTC),
        )
        job_id = job.id
    sign_in(page, dash, staff_token, "#/sessions")
    rows = page.locator("#sessions-table tbody tr")
    expect(rows).to_have_count(2)
    open_row = page.locator(f"#sessions-table tr[data-id='{open_id}']")
    expect(open_row.locator(".col-frames")).to_have_text("3 / 6")
    expect(open_row.locator("[role=progressbar]")).to_have_attribute(
        "aria-valuenow", "58"
    )  # (3 + 0.5) / 6
    done_row = page.locator(f"#sessions-table tr[data-id='{done_id}']")
    expect(done_row.locator(".col-state")).to_have_text("committed")
    expect(done_row.get_by_role("link", name=f"job {job_id[:8]}")).to_be_visible()
    # Filters go to the server.
    page.get_by_label("State").select_option("open")
    page.get_by_role("button", name="Apply filters").click()
    expect(rows).to_have_count(1)
    assert "state=open" in page.url
    shot(page, "sessions")

    # One session: frames with their upload state, live; the measurement job, live.
    page.goto(dash + f"/#/sessions/{open_id}")
    frames = page.locator("#frames-table tbody tr")
    expect(frames).to_have_count(6)
    expect(frames.nth(3).locator(".col-uploaded")).to_have_text("in progress")
    expect(frames.nth(3).locator("[role=progressbar]")).to_have_attribute("aria-valuenow", "50")
    from services.db.models import Upload

    with _db(workspace) as db:  # more bytes arrive: the page follows without a reload
        up = db.query(Upload).filter_by(session_id=open_id, file="frame_03.exr").one()
        up.offset = 18000
    page.evaluate("window.__noReload = 1")
    expect(frames.nth(3).locator("[role=progressbar]")).to_have_attribute(
        "aria-valuenow", "90", timeout=5000
    )
    assert page.evaluate("window.__noReload") == 1
    expect(page.locator("#measure-job")).to_contain_text("Not committed yet")
    page.goto(dash + f"/#/sessions/{done_id}")
    expect(page.locator("#measure-job")).to_contain_text("queued")
    update_job(
        workspace,
        job_id,
        state=JobState.running,
        progress=0.45,
        message="integrating normals",
        started_at=datetime.now(UTC),
    )
    expect(page.locator("#measure-job")).to_contain_text("integrating normals", timeout=5000)
    expect(page.locator("#measure-job [role=progressbar]")).to_have_attribute("aria-valuenow", "45")
    shot(page, "session")
    page.locator("#measure-job-link").click()
    expect(page.locator("h1")).to_contain_text("Job: measure")


def test_jobs_live_progress_cancel_retry_filters_and_pagination(
    workspace, dash, page, staff_token, worker
):
    from workers.dispatch import create_job, enqueue

    seed_old_jobs(workspace, 2000)
    seeded = seed_jobs(workspace, 120)
    with _db(workspace) as db:
        probe = create_job(
            # 9.6 s: long enough to be still running when the Cancel button is clicked on a
            # busy machine (it stops at its next progress report)
            db, kind="probe", params={"steps": 120, "step_s": 0.08}, subject_id="S-probe"
        ).id
    enqueue(probe, "probe")
    lists: list[str] = []
    page.on(
        "request",
        lambda r: (
            lists.append(r.url) if "/v1/jobs?" in r.url or r.url.endswith("/v1/jobs") else None
        ),
    )
    sign_in(page, dash, staff_token, "#/jobs")
    rows = page.locator("#jobs-table tbody tr")
    expect(rows).to_have_count(50)
    row = page.locator(f"#jobs-table tr[data-id='{probe}']")
    expect(row).to_have_attribute("data-state", "running", timeout=30000)
    page.evaluate("window.__noReload = 1")
    bar = row.locator("[role=progressbar]")
    first = int(bar.get_attribute("aria-valuenow"))
    page.wait_for_function(
        f"""() => +document.querySelector("tr[data-id='{probe}'] [role=progressbar]")
                               .getAttribute('aria-valuenow') >= {first + 10}""",
        timeout=10000,
    )
    assert page.evaluate("window.__noReload") == 1  # polled in place, not reloaded
    expect(row.locator(".col-ran")).not_to_be_empty()
    shot(page, "jobs")

    # Cancel the running job from its row: the worker stops it at its next progress report.
    row.get_by_role("button", name="Cancel").click()
    expect(row).to_have_attribute("data-state", "cancelled", timeout=15000)
    assert wait_job(workspace, probe, timeout=10).state.value == "cancelled"
    # Retry it: queued again, picked up by the worker, and it runs to the end.
    row.get_by_role("button", name="Retry").click()
    expect(page.locator(".action-status")).to_contain_text("queued again")
    expect(row).to_have_attribute("data-state", "running", timeout=20000)

    # The job's own page: timings, log, live progress.
    row.get_by_role("link", name=probe[:8]).click()
    expect(page.locator("h1")).to_contain_text("Job: probe")
    expect(page.get_by_role("heading", name="Timings")).to_be_visible()
    expect(page.locator(".job-head")).to_contain_text("succeeded", timeout=30000)
    expect(page.locator("#job-log")).to_have_text(re.compile(r"\S"))
    shot(page, "job")

    # Filters (server side) and cursor pagination over 2121 jobs.
    page.goto(dash + "/#/jobs")
    page.get_by_label("State").select_option("failed")
    page.get_by_label("Kind").select_option("render")
    page.get_by_role("button", name="Apply filters").click()
    expect(page.locator("#jobs-table tbody tr[data-state='failed']")).to_have_count(
        10
    )  # i % 3 == 1, i % 4 == 2
    expect(rows).to_have_count(10)
    expect(page.locator("#jobs-table tbody")).to_contain_text(
        "truncated"
    )  # the error, shown in place
    page.get_by_label("Subject").fill("S1")
    page.get_by_role("button", name="Apply filters").click()
    expect(page.locator("#jobs-table tbody tr.empty")).to_contain_text("No job matches")
    page.get_by_role("button", name="Clear").click()
    expect(rows).to_have_count(50)
    page1 = rows.evaluate_all("rs => rs.map(r => r.dataset.id)")
    page.get_by_role("button", name="Next page").click()
    expect(page.locator(".page-no")).to_have_text("Page 2")
    assert "cursor=" in page.url
    page.wait_for_function(f"!document.querySelector(\"tr[data-id='{page1[0]}']\")")
    page2 = rows.evaluate_all("rs => rs.map(r => r.dataset.id)")
    assert len(page2) == 50 and not set(page1) & set(page2)
    page.get_by_role("button", name="Next page").click()
    expect(page.locator(".page-no")).to_have_text("Page 3")
    expect(page.locator("#jobs-table tbody")).to_contain_text(
        "bulk"
    )  # the 21 newest seeded, then history
    expect(rows).to_have_count(50)
    page.get_by_role("button", name="Previous page").click()
    expect(page.locator(".page-no")).to_have_text("Page 2")
    page.wait_for_function(f"!!document.querySelector(\"tr[data-id='{page2[0]}']\")")
    all_ids = set(page1) | set(page2)
    assert probe in all_ids and set(seeded[-99:]) <= all_ids | {probe}
    # Every list request was one server-side page (limit), filtered by the server (query).
    assert lists and all("limit=" in u for u in lists), lists
    assert any("state=failed" in u and "kind=render" in u for u in lists)


def test_exemplars_grid_table1_maps_and_zoom(workspace, dash, page, staff_token, tmp_path):
    ids = [
        seed_exemplar(
            workspace,
            tmp_path,
            subject="S1",
            region="forehead",
            seed=1,
            lobes=((0.16, 0.86), (0.055, 0.14)),
        ),
        seed_exemplar(
            workspace,
            tmp_path,
            subject="S1",
            region="cheeks",
            seed=2,
            lobes=((0.14, 0.9), (0.045, 0.1)),
        ),
        seed_exemplar(workspace, tmp_path, subject="S2", region="nose", seed=3),
    ]
    sign_in(page, dash, staff_token, "#/exemplars")
    cards = page.locator("#exemplar-grid > li")
    expect(cards).to_have_count(3)
    # Thumbnails come from the preview artifacts, fetched with the token.
    page.wait_for_function("""() => [...document.querySelectorAll('#exemplar-grid img')]
                              .every(i => i.complete && i.naturalWidth > 0)""")
    assert page.locator("#exemplar-grid img").first.get_attribute("src").startswith("blob:")
    cheek = page.locator(f"#exemplar-grid li[data-id='{ids[1]}']")
    expect(cheek).to_contain_text("cheeks · S1")
    expect(cheek).to_contain_text("7 µm/px · 64 × 64 px")
    expect(cheek.locator(".lobes-mini tbody td")).to_have_text(["0.14", "0.045", "0.9"])
    expect(cheek.locator(".lobes-mini thead th")).to_have_text(["m1", "m2", "w"])
    # The grid's thumbnail is the render (from the exemplar's maps), fetched with the token.
    expect(cheek.locator("img")).to_have_attribute("alt", "render of exemplar cheeks S1")
    # The paper's Table 1: m1, m2, w per exemplar.
    table = page.locator("#brdf-table")
    expect(table.locator("thead")).to_contain_text("m1m2w")
    expect(table.locator("tbody tr", has_text="forehead")).to_contain_text("0.160.0550.86")
    shot(page, "exemplars")
    page.get_by_label("Region").select_option("nose")
    page.get_by_role("button", name="Apply filters").click()
    expect(cards).to_have_count(1)

    # One exemplar: its maps side by side, and the zoom on the EXR data itself.
    page.goto(dash + f"/#/exemplars/{ids[0]}")
    maps = page.locator("#exemplar-maps figure")
    expect(maps.locator("figcaption")).to_have_text(
        ["Specular normals", "Displacement", "Specular albedo", "Diffuse albedo", "Render: render"]
    )
    page.wait_for_function("""() => [...document.querySelectorAll('#exemplar-maps img')]
                              .every(i => i.complete && i.naturalWidth > 0)""")
    zoom = page.locator("#zoom-section .zoom")
    expect(zoom.locator(".zoom-status").first).to_contain_text("EXR 64 × 64")
    # A 64 px map starts magnified to fill the view (320 to 560 px: 4:1 or 8:1); 1 goes to 1:1.
    expect(zoom).to_have_attribute(
        "data-mag", "8" if int(zoom.locator("canvas").first.get_attribute("width")) >= 512 else "4"
    )
    canvas = zoom.locator("canvas").first
    canvas.focus()
    page.keyboard.press("1")
    expect(zoom.locator(".zoom-readout")).to_contain_text("1:1 (one map pixel per screen pixel)")
    # Keyboard: the view moves and zooms; the buttons do the same.
    page.keyboard.press("+")
    page.keyboard.press("+")
    expect(zoom).to_have_attribute("data-mag", "4")
    page.keyboard.press("ArrowLeft")
    view = int(canvas.get_attribute("width"))
    expect(zoom).to_have_attribute("data-cx", str(math.floor(32 - view / 4 / 8 + 0.5)))
    page.get_by_role("button", name="back to the centre").click()
    expect(zoom).to_have_attribute("data-cx", "32")
    maps.filter(has_text="Specular albedo").get_by_role("button", name="Zoom").click()
    expect(zoom.locator("select").first).to_have_value(
        str(
            page.locator("#zoom-section select")
            .first.locator("option")
            .all_inner_texts()
            .index("Specular albedo (EXR, byte ranges)")
        )
    )
    shot(page, "exemplar")


def test_synthesis_submit_follow_compare_and_zoom(workspace, dash, page, staff_token, tmp_path):
    from services.db.models import Job, JobState
    from services.exr_tiles import TiledExrWriter
    from services.imageio import write_png
    from services.preview import meso_vs_synthesized, write_previews
    from services.storage import open_store
    from workers.artifacts import store_file

    forehead = seed_exemplar(workspace, tmp_path, subject="S1", region="forehead", seed=1)
    cheek = seed_exemplar(workspace, tmp_path, subject="S1", region="cheeks", seed=2)
    scan = upload_scan(dash, staff_token, tmp_path, size=256)
    sign_in(page, dash, staff_token, "#/synthesis")
    expect(page.locator("#scans-table tbody tr")).to_have_count(1)
    expect(page.get_by_label("face A")).to_be_checked()
    expect(page.locator("#region-exemplars select")).to_have_count(
        2
    )  # the scan's mask has two regions
    expect(page.get_by_label("forehead", exact=True)).to_have_value(forehead)
    expect(page.get_by_label("cheeks", exact=True)).to_have_value(cheek)
    # An out-of-range value: the API's 422 in plain words, naming the field.
    page.get_by_label("alpha", exact=True).fill("7")
    page.get_by_role("button", name="Start synthesis").click()
    expect(page.locator("#synthesis-status")).to_contain_text(
        "Some values were not accepted: alpha: must be less than or equal to 1."
    )
    expect(page.get_by_label("alpha", exact=True)).to_have_attribute("aria-invalid", "true")
    page.get_by_label("alpha", exact=True).fill("0.7")
    page.get_by_label("kappa").fill("2")
    page.get_by_label("seed").fill("5")
    page.get_by_label("output scale").select_option("4")
    shot(page, "synthesis")
    page.get_by_role("button", name="Start synthesis").click()
    expect(page.locator("h1")).to_contain_text("Synthesis")
    job_id = page.url.rsplit("/", 1)[1]
    with _db(workspace) as db:
        job = db.get(Job, job_id)
        assert job.kind == "synthesis" and job.params == {
            "scan_id": scan["id"],
            "alpha": 0.7,
            "kappa": 2.0,
            "seed": 5,
            "scale": 4,
            "exemplars": {"forehead": forehead, "cheeks": cheek},
        }
    expect(page.locator(".job-head")).to_contain_text("queued")
    # The job's progress moves (a worker writes the row; here the test does) and the page follows.
    page.evaluate("window.__noReload = 1")
    bar = page.locator(".job-progress [role=progressbar]")
    for fraction, message in ((0.3, "planning: level 3 of 5"), (0.65, "6/10 tiles")):
        update_job(
            workspace,
            job_id,
            state=JobState.running,
            progress=fraction,
            message=message,
            started_at=datetime.now(UTC),
        )
        expect(bar).to_have_attribute("aria-valuenow", str(round(fraction * 100)), timeout=5000)
        expect(page.locator("#synthesis-message")).to_have_text(message)
    assert page.evaluate("window.__noReload") == 1

    # The result: a 4x displacement (tiled EXR) and the previews the render job makes.
    size = 4 * 256
    base = np.kron(scan["pixels"], np.ones((4, 4), np.float32))
    fine = np.random.default_rng(7).standard_normal((size, size)).astype(np.float32) * 3.0
    synthesized = (base + fine).astype(np.float32)
    out = tmp_path / "synth"
    with TiledExrWriter(
        out / "displacement.exr", size, size, 1, kind="displacement", pixel_size_um=15.0, tile=64
    ) as w:
        for y in range(0, size, 256):
            w.write_block(y, 0, synthesized[y : y + 256])
    meso_render = np.dstack([scan["pixels"] * 0.01 + 0.5] * 3)
    synth_render = np.dstack([synthesized[::4, ::4] * 0.01 + 0.5] * 3)
    write_previews(
        {"meso_render": meso_render, "synthesized_render": synth_render},
        out / "previews",
        view_px=None,
    )
    write_png(
        out / "previews" / "compare_meso_vs_synthesized.png",
        meso_vs_synthesized(meso_render, synth_render),
    )
    store = open_store(workspace.store_url)
    with _db(workspace) as db:
        arts = {
            name: store_file(db, store, out / name, name=name, kind=kind, job_id=job_id).id
            for name, kind in (
                ("displacement.exr", "displacement"),
                ("previews/meso_render.png", "preview"),
                ("previews/synthesized_render.png", "preview"),
                ("previews/compare_meso_vs_synthesized.png", "preview"),
            )
        }
        job = db.get(Job, job_id)
        job.state, job.progress, job.message = JobState.succeeded, 1.0, "stitched"
        job.finished_at = datetime.now(UTC)
        job.result = {
            "artifacts": {"displacement.exr": arts["displacement.exr"]},
            "previews": {k.split("/", 1)[1]: v for k, v in arts.items() if k.endswith(".png")},
        }
    expect(page.locator(".job-head")).to_contain_text("succeeded", timeout=5000)
    meso = page.locator("#compare-meso img")
    synth = page.locator("#compare-synth img")
    expect(meso).to_have_attribute("alt", "Mesostructure only: meso render")
    expect(synth).to_have_attribute("alt", "Synthesized microstructure: synthesized render")
    # The render job's comparison strip (the paper's Fig. 8), captioned.
    expect(page.locator("#compare figure.compare-strip figcaption")).to_contain_text("Fig. 8")
    page.wait_for_function("""() => [...document.querySelectorAll('#compare img')]
                              .every(i => i.complete && i.naturalWidth > 0)""")

    # The zoom reads the synthesized displacement by HTTP ranges: only tiles under the view.
    zoom = page.locator("#zoom-section .zoom")
    expect(zoom.locator(".zoom-status").nth(1)).to_contain_text("EXR 1024 × 1024, ZIP, 64×64 tiles")
    page.wait_for_function("""() => { const z = document.querySelector('#zoom-section .zoom').zoomViewer;
        return z.panels.every(p => p.source && !p.status.textContent.includes('loading')); }""")
    info = page.evaluate("""() => { const p = document.querySelector('#zoom-section .zoom').zoomViewer.panels[1];
        return {requests: p.source.file.requests, read: p.source.file.bytesRead, size: p.source.file.size,
                range: p.source.range, rect: document.querySelector('#zoom-section .zoom').zoomViewer.rectFor(p)}; }""")
    assert 5 < info["requests"] and info["read"] < info["size"] / 2, info
    # At 1:1 a canvas pixel is the map's own pixel, grey between the shared display range.
    sx, sy = int(info["rect"][0]), int(info["rect"][1])
    lo, hi = info["range"]
    for cx, cy in ((10, 10), (200, 123), (int(info["rect"][2]) - 1, 300)):
        got = page.evaluate(f"""() => {{ const c = document.querySelectorAll('#zoom-section canvas')[1];
            return Array.from(c.getContext('2d').getImageData({cx}, {cy}, 1, 1).data); }}""")
        want = np.clip((synthesized[sy + cy, sx + cx] - lo) * 255 / (hi - lo), 0, 255)
        assert abs(got[0] - want) <= 1.0 and got[3] == 255, (cx, cy, got, want)
    # The scan (256 px) is magnified 4x to show the same part of the face.
    expect(zoom.locator(".zoom-status").first).to_contain_text("magnified 4× to match")
    # Drag with the mouse, then the keyboard: both panels move together.
    zoom.locator("canvas").nth(1).scroll_into_view_if_needed()
    box = zoom.locator("canvas").nth(1).bounding_box()
    page.mouse.move(box["x"] + 200, box["y"] + 200)
    page.mouse.down()
    page.mouse.move(box["x"] + 100, box["y"] + 150, steps=4)
    page.mouse.up()
    expect(zoom).to_have_attribute("data-cx", str(512 + 100))
    expect(zoom).to_have_attribute("data-cy", str(512 + 50))
    page.keyboard.press("Shift+ArrowDown")
    view = int(zoom.locator("canvas").nth(1).get_attribute("width"))
    expect(zoom).to_have_attribute("data-cy", str(min(1024, 512 + 50 + view)))
    page.wait_for_function(
        """() => !document.querySelector('#zoom-section').textContent.includes('loading tiles')"""
    )
    shot(page, "synthesis-job")
    page.set_viewport_size({"width": 1440, "height": 900})
    shot(page, "synthesis-job-1440", full_page=False)


def test_admin_tokens_and_webhooks(workspace, dash, page, admin_token):
    sign_in(page, dash, admin_token, "#/admin")
    expect(page.get_by_role("heading", name="API tokens")).to_be_visible()
    page.get_by_label("Name").fill("rig-c")
    page.get_by_label("Role").select_option("capture")
    page.get_by_role("button", name="Create token").click()
    secret = page.locator("#new-secret").inner_text()
    assert secret.startswith("mg_")
    assert httpx.get(f"{dash}/v1/me", headers=bearer(secret)).json()["role"] == "capture"
    row = page.locator("#tokens-table tbody tr", has_text="rig-c")
    expect(row).to_contain_text("capture")
    # Revoke: asked once more in place, then the API refuses the token.
    row.get_by_role("button", name="Revoke token rig-c").click()
    page.get_by_role("button", name="Yes, revoke").click()
    expect(page.locator("#token-status")).to_contain_text("is revoked")
    expect(page.locator("#tokens-table tbody tr", has_text="rig-c")).to_have_count(0)
    assert httpx.get(f"{dash}/v1/me", headers=bearer(secret)).status_code == 401
    page.get_by_label("show revoked tokens too").check()
    expect(page.locator("#tokens-table tbody tr", has_text="rig-c")).to_contain_text("revoked")

    page.get_by_label("URL").fill("https://hooks.example.org/microgeo")
    page.get_by_label("job.cancelled").uncheck()
    page.get_by_role("button", name="Add webhook").click()
    expect(page.locator("#webhook-status")).to_contain_text("Webhook added")
    hook = page.locator("#webhooks-table tbody tr", has_text="hooks.example.org")
    expect(hook).to_contain_text("job.failed, job.succeeded")
    # A bad URL: the API's 422 in plain words.
    page.get_by_label("URL").fill("ftp://nope")
    page.get_by_role("button", name="Add webhook").click()
    expect(page.locator("#webhook-status")).to_contain_text(
        "Some values were not accepted: url: must be an http:// or https:// address."
    )
    shot(page, "admin")
    hook.get_by_role("button", name="Delete webhook").click()
    page.get_by_role("button", name="Yes, delete").click()
    expect(page.locator("#webhooks-table tbody tr.empty")).to_have_text("No webhooks.")


@pytest.mark.skipif(
    not HAS_MEASURE, reason="the measurement (issue 3, services.measure) is not in this tree yet"
)
def test_simulated_capture_becomes_an_exemplar_with_its_thumbnail(
    workspace, dash, worker, page, staff_token, capture_token, tmp_path
):
    from capture_agent.agent import Agent
    from capture_agent.config import AgentSettings
    from services.simulate import simulate_session
    from services.skin import generate_skin

    sim = tmp_path / "sim"
    simulate_session(
        generate_skin((64, 64), region="forehead"),
        rig="dome12",
        out_dir=sim,
        subject="S5",
        region="forehead",
        client_session_id="rig-t/dashboard-e2e",
    )
    home = tmp_path / "agent"
    folder = home / "sessions" / "20250101T000000000Z-0001"
    folder.mkdir(parents=True)
    manifest = json.loads((sim / "session.json").read_text())
    for f in ["session.json", *(fr["file"] for fr in manifest["frames"])]:
        shutil.copy2(sim / f, folder / f)
    sign_in(page, dash, staff_token, "#/sessions")
    with Agent(
        AgentSettings(home=home, api_url=dash, token=capture_token, station="rig-t")
    ) as agent:
        report = agent.push()
    assert report.ok, report
    row = page.locator("#sessions-table tbody tr", has_text="rig-t/dashboard-e2e")
    expect(row.locator(".col-frames")).to_have_text(
        f"{len(manifest['frames'])} / {len(manifest['frames'])}"
    )
    row.get_by_role("link", name="rig-t/dashboard-e2e").click()
    expect(page.locator("#measure-job")).to_contain_text("succeeded", timeout=120000)
    page.locator("#nav").get_by_role("link", name="Exemplars").click()
    card = page.locator("#exemplar-grid > li", has_text="forehead · S5")
    expect(card).to_have_count(1)
    page.wait_for_function(
        """() => { const i = document.querySelector('#exemplar-grid img');
                              return i && i.complete && i.naturalWidth > 0; }""",
        timeout=30000,
    )
    shot(page, "e2e-exemplar")
    # Its maps side by side, and the zoom reading the measured EXRs by byte ranges.
    card.get_by_role("link", name="forehead · S5").click()
    expect(page.locator("#exemplar-maps figcaption").first).to_have_text("Specular normals")
    page.wait_for_function(
        """() => [...document.querySelectorAll('#exemplar-maps img')]
                 .every(i => i.complete && i.naturalWidth > 0)"""
    )
    expect(page.locator("#zoom-section .zoom-status").first).to_contain_text("EXR 64 × 64")
    # the BRDF card says whether the data resolve two lobes (brdf.json's resolution)
    expect(page.locator("section[aria-labelledby=ex-brdf-h]")).to_contain_text(re.compile(r"Two lobes(resolved|ambiguous|not resolved): "))
    shot(page, "e2e-exemplar-detail")


@pytest.mark.skipif(
    not (HAS_MEASURE and HAS_SYNTHESIS),
    reason="synthesis and render jobs (issues 4, 5: services.synthesis.jobs, services.preview) "
    "are not in this tree yet",
)
def test_real_synthesis_progress_moves_and_preview_appears(
    workspace, dash, worker, page, staff_token, tmp_path
):
    # 256 px at 7 um: the coarsest level (120 um for a 60 um scan) still holds 15 px of it.
    seed_exemplar(workspace, tmp_path, subject="S1", region="forehead", size=256, seed=1)
    seed_exemplar(workspace, tmp_path, subject="S1", region="cheeks", size=256, seed=2)
    upload_scan(dash, staff_token, tmp_path, size=32)
    sign_in(page, dash, staff_token, "#/synthesis")
    from services.synthesis.params import SynthesisParams

    # the form starts at the request's defaults, kappa as the API's schema states it
    expect(page.get_by_label("kappa")).to_have_value(f"{SynthesisParams.kappa:g}")
    page.get_by_role(
        "button", name="Start synthesis"
    ).click()  # the defaults: alpha 0.5, kappa 2, 4x
    expect(page.locator("h1")).to_contain_text("Synthesis")
    bar = page.locator(".job-progress [role=progressbar]")
    page.wait_for_function(
        """() => +document.querySelector('.job-progress [role=progressbar]')
                              .getAttribute('aria-valuenow') > 0""",
        timeout=60000,
    )
    expect(page.locator(".job-head")).to_contain_text("succeeded", timeout=120000)
    expect(bar).to_have_attribute("aria-valuenow", "100")
    page.wait_for_function(
        """() => [...document.querySelectorAll('#compare img')]
                              .some(i => i.complete && i.naturalWidth > 0)""",
        timeout=60000,
    )
    shot(page, "e2e-synthesis")


@pytest.mark.skipif(
    not HAS_MEASURE, reason="the measurement (issue 3, services.measure) is not in this tree yet"
)
def test_exemplar_page_shows_photograph_render_difference_per_condition(
    workspace, dash, page, staff_token, tmp_path
):
    """Issue 17 item 5: a measured exemplar's check (the real check of a simulated 48^2 LED-sphere
    session, stored as the check job stores it) on its page: the verdict, the residual table
    and per condition photograph / render / difference side by side; an imported exemplar says
    it has no photographs. The exemplar's normals are tilted by 8 degrees about y before the
    check, so the x gradients are outside the noise (the measured maps are within it in every
    condition)."""
    import math

    import numpy as np

    from services import simulate, skin
    from services.db.models import Exemplar, Subject
    from services.measure import process_session
    from services.measure_check import check_exemplar
    from services.storage import open_store
    from workers.artifacts import store_folder
    from workers.jobs_check import store_check

    sess = simulate.simulate_session(skin.generate_skin((48, 48), region="forehead", seed=2), rig="led-sphere",
                                     out_dir=tmp_path / "session", noise="realistic", seed=2).parent
    ex_dir = tmp_path / "exemplar"
    process_session(sess, ex_dir, brdf_iterations=1, progress=None)
    from services.measure_check import _read_maps

    maps = _read_maps(ex_dir)
    a = math.radians(8.0)
    rot = np.array([[math.cos(a), 0.0, math.sin(a)], [0.0, 1.0, 0.0], [-math.sin(a), 0.0, math.cos(a)]])
    maps["normals"] = maps["normals"] @ rot.T
    report = check_exemplar(ex_dir, sess, out_dir=tmp_path / "check", previews="separate", maps=maps)
    store = open_store(workspace.store_url)
    with _db(workspace) as db:
        db.add(Subject(id="S7"))
        db.flush()
        brdf = json.loads((ex_dir / "brdf.json").read_text())
        ex = Exemplar(subject_id="S7", region="forehead", pixel_size_um=7.0, width=48, height=48, brdf=brdf,
                      report={})
        db.add(ex)
        db.flush()
        ex.maps = store_folder(db, store, ex_dir, exemplar_id=ex.id)
        store_check(db, store, tmp_path / "check", report, exemplar_id=ex.id, session_id=None, job_id=None)
        checked = ex.id
    imported = seed_exemplar(workspace, tmp_path, subject="S8", region="nose", seed=4)

    sign_in(page, dash, staff_token, f"#/exemplars/{checked}")
    sec = page.locator("#exemplar-check")
    expect(sec.locator("h2")).to_have_text("Checked against its photographs")
    expect(sec.locator(".notice")).to_contain_text(re.compile(r"^Outside the camera noise in: .*Gradient x"))
    rows = sec.locator("#check-table tbody tr")
    expect(rows).to_have_count(16 + 8)  # every frame and every condition's parallel − cross
    grad = sec.locator("#check-table tbody tr[data-condition='gradient_y']")
    expect(grad.first.locator("th")).to_have_text("Gradient y")
    expect(grad.first.locator("td").nth(0)).to_have_text("parallel")
    expect(grad.first.locator(".badge")).to_have_text("within noise")
    expect(sec.locator("#check-table tbody tr[data-condition='gradient_x']").first.locator(".badge")).to_have_text(
        "outside noise")
    blocks = sec.locator("details.check-condition")
    expect(blocks).to_have_count(8)
    # open where the residual is outside the noise; the others open on a click
    expect(sec.locator("details.check-condition[data-condition='gradient_x']")).to_have_attribute("open", "")
    block = sec.locator("details.check-condition[data-condition='gradient_y']")
    expect(block).not_to_have_attribute("open", "")
    block.locator("summary").click()
    expect(block.locator(".check-row")).to_have_count(3)  # parallel, cross, parallel − cross
    first = block.locator(".check-row").first
    expect(first.locator("figcaption")).to_have_text([c for _, c in (
        ("photograph", "Photograph"), ("render", "Render"), ("difference", "Difference (render − photograph)"))])
    first.scroll_into_view_if_needed()
    imgs = first.locator("img")
    expect(imgs).to_have_count(3)
    page.wait_for_function("(els) => els.every(i => i.complete && i.naturalWidth === 48)",
                           arg=imgs.element_handles())
    assert imgs.first.get_attribute("src").startswith("blob:")  # fetched with the token
    # side by side: one row, three images of one width
    boxes = [first.locator("img").nth(i).bounding_box() for i in range(3)]
    assert len({round(b["y"]) for b in boxes}) == 1 and boxes[0]["x"] < boxes[1]["x"] < boxes[2]["x"]
    shot(page, "exemplar-check")

    page.goto(dash + f"/#/exemplars/{imported}")
    expect(page.locator("#exemplar-check .notice")).to_contain_text(
        "no photographs to check against: it was imported without a capture session")


def test_scan_page_shows_the_region_mask_over_the_albedo(workspace, dash, page, staff_token,
                                                         tmp_path):
    # A scan whose import found its mask from landmarks: the review images are its artifacts.
    from services.db.models import FaceScan
    from services.imageio import write_png
    from services.landmarks import overlay
    from services.storage import open_store
    from workers.artifacts import store_file

    scan = upload_scan(dash, staff_token, tmp_path, size=64, name="face L")
    labels = np.zeros((64, 64), np.uint8)
    labels[:32], labels[32:] = 1, 4
    albedo = np.full((64, 64, 3), 0.4, np.float32)
    write_png(tmp_path / "region_overlay.png", overlay(albedo, labels))
    write_png(tmp_path / "landmarks.png", np.full((32, 32, 3), 0.5, np.float32))
    info = {"method": "landmarks", "model": "MediaPipe 0.10.21 face_landmark.tflite",
            "view": "-y/+z", "frontal": True, "render_px": 1024, "landmarks": 468,
            "landmarks_on_mesh": 468, "face_score": 0.99991, "refinements": 3}
    store = open_store(workspace.store_url)
    with _db(workspace) as db:
        files = {name: store_file(db, store, tmp_path / name, name=name, kind="preview",
                                  scan_id=scan["id"]).id
                 for name in ("region_overlay.png", "landmarks.png")}
        row = db.get(FaceScan, scan["id"])
        row.meta = {**row.meta, "files": files, "import": {"region_mask": info}}
    sign_in(page, dash, staff_token, "#/scans")
    listed = page.locator(f"#scan-list tbody tr[data-id='{scan['id']}']")
    expect(listed).to_contain_text("found from facial landmarks")
    listed.get_by_role("link", name="face L").click()
    expect(page.get_by_role("heading", name="Scan face L")).to_be_visible()
    expect(page.locator(".facts")).to_contain_text(
        "468 (468 on the mesh), view -y/+z, turned to face the eyes")
    expect(page.locator(".facts")).to_contain_text("0.9999")
    review = page.locator("#scan-review figure")
    expect(review.locator("figcaption")).to_have_text(
        ["Region mask over the diffuse albedo (texture space)",
         "Frontal render: landmarks and region outlines"])
    page.wait_for_function("""() => [...document.querySelectorAll('#scan-review img')]
                              .every(i => i.complete && i.naturalWidth > 0)""")
    assert page.locator("#region-overlay img").get_attribute("src").startswith("blob:")
    expect(page.locator("#region-legend li")).to_have_text(
        ["forehead", "temples", "nose", "cheeks", "chin", "upper eyelids"])
    shot(page, "scan-regions")
    # A scan uploaded as maps has no albedo: the page says so.
    other = upload_scan(dash, staff_token, tmp_path, size=64, name="face M")
    page.goto(dash + f"/#/scans/{other['id']}")
    expect(page.get_by_text("No review image")).to_be_visible()
    expect(page.locator(".facts")).to_contain_text("uploaded with the scan")
