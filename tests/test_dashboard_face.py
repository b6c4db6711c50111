"""The synthesis page shows the face renders (issue 17, item 7): each figure with its caption,
and the panels in the 1:1 zoom. Chromium through playwright, as in tests/test_dashboard.py (its
fixtures and helpers); the figures are real ``services.render.face.face_figures`` output."""

from __future__ import annotations

import numpy as np
import pytest

from tests.test_dashboard import _db, browser, dash, expect, page, shot, sign_in, upload_scan  # noqa: F401

pytest.importorskip("mitsuba")


def test_synthesis_page_shows_face_figures_with_zoom(workspace, dash, page, staff_token, tmp_path):  # noqa: F811
    from services import imageio
    from services.db.models import Job, JobState
    from services.render import face
    from services.storage import open_store
    from tests.test_render_face import _dome
    from workers.artifacts import store_folder
    from workers.dispatch import create_job

    scan = upload_scan(dash, staff_token, tmp_path, size=64)
    rng = np.random.default_rng(1)
    fine = rng.normal(0, 4, (128, 128)).astype(np.float32)
    from services.render import normals_from_displacement

    synth = {
        "normals": normals_from_displacement(fine, pixel_size_um=15.0),
        "specular_albedo": np.full((32, 32), 0.9, np.float32),
        "displacement": imageio.Image(fine, "displacement", 15.0),
    }
    out = tmp_path / "render"
    face.face_figures(_dome(), out / "face", synthesis=synth,
                      meso_displacement=imageio.Image(scan["pixels"], "displacement", 60.0), width=48, spp=2,
                      figures=("fig08_meso_vs_synthesized", "fig12_face"), workdir=tmp_path / "tex")
    store = open_store(workspace.store_url)
    with _db(workspace) as db:
        job = create_job(db, kind="synthesis", params={"scan_id": scan["id"], "alpha": 0.5,
                                                        "exemplars": {}})
        stored = store_folder(db, store, out, job_id=job.id)
        job.state, job.progress, job.message = JobState.succeeded, 1.0, "stitched"
        job.result = {"artifacts": {}, "face_renders": stored}
        job_id = job.id
        assert db.get(Job, job_id) is not None
    sign_in(page, dash, staff_token, f"#/synthesis/{job_id}")
    box = page.locator("#face-renders")
    expect(box.locator("figure.compare-strip")).to_have_count(2)
    expect(box.locator("figure.compare-strip figcaption").first).to_contain_text("Fig. 8")
    expect(box.locator("figure.compare-strip figcaption").nth(1)).to_contain_text("Fig. 12")
    page.wait_for_function("""() => [...document.querySelectorAll('#face-renders figure img')]
                              .every(i => i.complete && i.naturalWidth > 0)""")
    # the zoom offers every panel; at 1:1 a canvas pixel is the PNG's own pixel
    zoom = page.locator("#face-zoom")
    expect(zoom.locator("select").first.locator("option")).to_have_count(4)
    page.wait_for_function("""() => { const z = document.querySelector('#face-zoom').zoomViewer;
        return z && z.panels.every(p => p.source && !p.status.textContent.includes('loading')); }""")
    zoom.locator("canvas").first.focus()
    page.keyboard.press("1")  # 1:1 (a 48 px panel opens magnified to fill the view)
    expect(zoom).to_have_attribute("data-mag", "1")
    rect = page.evaluate("""() => { const z = document.querySelector('#face-zoom').zoomViewer;
        return z.rectFor(z.panels[0]); }""")
    png = imageio.read_image(out / "face" / "fig08_meso_vs_synthesized_meso.png").pixels
    png = np.asarray(png)
    scale = 255.0 if png.max() <= 1.0 else 1.0
    sx, sy = int(rect[0]), int(rect[1])  # negative: the 48 px panel is smaller than the view
    for ix, iy in ((5, 6), (24, 24), (40, 30)):
        cx, cy = ix - sx, iy - sy
        got = page.evaluate(f"""() => {{ const c = document.querySelectorAll('#face-zoom canvas')[0];
            return Array.from(c.getContext('2d').getImageData({cx}, {cy}, 1, 1).data); }}""")
        want = png[iy, ix, :3] * scale
        assert np.abs(np.array(got[:3]) - want).max() <= 1.0 and got[3] == 255, (cx, cy, got, want)
    # queue a new face render from the page
    page.get_by_role("button", name="Render the face figures again").click()
    expect(page.locator("#face-status")).to_contain_text("Face render queued: job ")
    with _db(workspace) as db:
        r = db.query(Job).filter(Job.kind == "render").one()
        assert r.params["face"] is True and r.params["job_id"] == job_id
    shot(page, "synthesis-face-renders")
