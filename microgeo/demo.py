"""The whole pipeline on sample data the project makes itself, through the real API and queue.

1. A private stack on the embedded default (SQLite, filesystem broker, local store) in a fresh
   workspace: ``microgeo serve`` and ``microgeo worker`` processes.
2. The capture agent captures one simulated skin patch per region on the simulated dome12 rig
   (procedural skin, physically based image formation, the real USB protocol on a simulated
   device) and pushes the sessions over tus; the measure jobs turn them into exemplars.
3. A face scan: a crop of the real Lee Perry-Smith scan where ``../shared/data`` is present,
   else the project's procedural face; uploaded with its region mask.
4. A synthesis job (tiles, stitch) and the render jobs that follow; outputs downloaded, each
   verified by its SHA-256.

Every request goes through :class:`microgeo.client.Client`, as a pipeline's would.
"""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from microgeo.bench._stack import Stack
from microgeo.client import Client
from microgeo.progress import cli_bar

REGIONS = ("forehead", "temples", "nose", "cheeks", "chin")



def _say(msg: str) -> None:
    print(f"microgeo demo: {msg}", file=sys.stderr, flush=True)


def _make_scan(folder: Path, *, size: int) -> tuple[Path, Path, str]:
    """The demo's face scan: a crop of the real scan if present, else the procedural face."""
    from services import imageio

    folder.mkdir(parents=True, exist_ok=True)
    source = "procedural face mesostructure (services.mesostructure)"
    disp = mask = pitch = None
    try:
        from services import scan as lps

        if lps.lps_data_dir() is not None:
            data = lps.load_lps_scan()
            d, m = data["displacement_um"], data["region_mask"]
            y0, x0 = lps.demo_crop_origin(size) if hasattr(lps, "demo_crop_origin") else _crop_origin(m, size)
            disp = np.ascontiguousarray(d[y0:y0 + size, x0:x0 + size])
            mask = np.ascontiguousarray(m[y0:y0 + size, x0:x0 + size])
            pitch = float(data["pixel_size_um"])
            source = f"Lee Perry-Smith scan crop at ({y0}, {x0}), {data.get('attribution', 'CC BY 3.0')}"
    except Exception as exc:  # noqa: BLE001 - the real scan is optional; say why it was not used
        _say(f"real scan not used ({exc}); using the procedural face")
        disp = None
    if disp is None:
        from services.mesostructure import generate_face_mesostructure

        pitch = 60.0 * 1024 / size  # a whole face in `size` pixels
        disp, mask = generate_face_mesostructure((size, size), pixel_size_um=pitch, seed=0)
    d_path = imageio.write_exr(folder / "displacement.exr", disp.astype(np.float32), kind="displacement",
                               pixel_size_um=pitch, units="um", source=source)
    m_path = imageio.write_mask_png(folder / "mask.png", mask)
    return d_path, m_path, source


def _crop_origin(mask: np.ndarray, size: int) -> tuple[int, int]:
    """The crop of ``size`` that holds the most distinct regions (coarse search)."""
    h, w = mask.shape
    best, where = -1, (0, 0)
    step = max(size // 4, 1)
    for y in range(0, h - size + 1, step):
        for x in range(0, w - size + 1, step):
            sub = mask[y:y + size:8, x:x + size:8]
            labels = np.unique(sub[sub > 0])
            score = len(labels) * 10 + (sub > 0).mean()
            if score > best:
                best, where = score, (y, x)
    return where


def _agent(env: dict, *args: str) -> None:
    r = subprocess.run([sys.executable, "-m", "microgeo.cli", "agent", *args], env=env, text=True,
                       capture_output=True, check=False)
    if r.returncode != 0:
        raise RuntimeError(f"microgeo agent {' '.join(args)} failed: {r.stderr.strip()[-800:]}")


def run(args) -> int:
    out = Path(args.out or "demo-out").resolve()
    home = out / "workspace"
    if home.exists():
        shutil.rmtree(home)
    for sub in ("agent", "results", "scan"):
        shutil.rmtree(out / sub, ignore_errors=True)
    out.mkdir(parents=True, exist_ok=True)
    t_start = time.time()
    _say(f"fresh workspace in {home} (SQLite, filesystem broker, local store)")
    with Stack(home, workers=1, concurrency=2, port=args.port, host=args.host) as stack:
        admin, staff, capture = stack.token("admin"), stack.token("staff"), stack.token("capture")
        _say(f"API at {stack.url}; worker running")
        env = {**stack.env, "MICROGEO_API_URL": stack.url, "MICROGEO_TOKEN": capture,
               "MICROGEO_AGENT_HOME": str(out / "agent")}
        regions = REGIONS[: args.regions]
        with cli_bar("capture (simulated dome12)") as bar:
            for i, region in enumerate(regions):
                bar(i / len(regions), region)
                _agent(env, "capture", "--rig", "dome12", "--simulated", "--subject", "DEMO", "--region", region,
                       "--size", str(args.patch_size))
        _say("pushing sessions to the API (tus uploads), committing")
        _agent(env, "push")
        api = Client(stack.url, staff, timeout=120)
        exemplars: dict[str, str] = {}
        with cli_bar("measure (queue: measure)") as bar:
            t0 = time.time()
            while time.time() - t0 < 1800:
                sessions = api.sessions(subject="DEMO", limit=50)["items"]
                failed = [s for s in sessions if s["state"] == "failed"]
                if failed:
                    raise RuntimeError(f"measurement of {failed[0]['region']} failed: {failed[0].get('failure')}")
                done = [s for s in sessions if s["state"] == "measured"]
                bar(len(done) / len(regions), f"{len(done)}/{len(regions)} exemplars")
                if len(done) >= len(regions):
                    for s in done:
                        exemplars[s["region"]] = s["exemplar_id"]
                    break
                time.sleep(0.5)
            else:
                raise TimeoutError("measurement did not finish")
        _say(f"exemplars: {json.dumps(exemplars)}")
        d_path, m_path, source = _make_scan(out / "scan", size=args.scan_size)
        _say(f"scan: {source}")
        scan = api.submit_scan(d_path, m_path, name="demo scan", subject_id="DEMO")
        present = set(scan.get("meta", {}).get("regions") or scan.get("regions") or regions)
        chosen = {r: e for r, e in exemplars.items() if r in present}
        job = api.submit_synthesis({"scan_id": scan["id"], "exemplars": chosen, "alpha": 0.5,
                                    "seed": 0, "scale": 4})
        with cli_bar("synthesis (queue: synthesis)") as bar:
            job = api.wait(job["id"], on_progress=bar, timeout_s=3600)
        if job["state"] != "succeeded":
            raise RuntimeError(f"synthesis {job['state']}: {job.get('error') or job.get('message')}")
        render_id = None
        t0 = time.time()
        while render_id is None and time.time() - t0 < 120:
            for j in api.jobs(kind="render", limit=50)["items"]:
                if (j.get("params") or {}).get("job_id") == job["id"]:
                    render_id = j["id"]
            time.sleep(0.5)
        if render_id:
            with cli_bar("render (queue: render)") as bar:
                r = api.wait(render_id, on_progress=bar, timeout_s=3600)
            if r["state"] != "succeeded":
                _say(f"render {r['state']}: {r.get('error')}")
        job = api.job(job["id"])
        results = out / "results"
        arts = (job.get("result") or {}).get("artifacts") or {}
        for name, aid in arts.items():
            api.download_artifact(api.artifact(aid), results / name)
        previews = (job.get("result") or {}).get("previews") or {}
        for name, aid in previews.items():
            api.download_artifact(api.artifact(aid), results / "renders" / name)
        report = (job.get("result") or {}).get("report") or {}
        (results / "job.json").write_text(json.dumps(job, indent=2, default=str))
        _say(f"done in {time.time() - t_start:.0f} s")
        print(f"outputs:    {results}")
        for p in sorted(results.rglob("*")):
            if p.is_file():
                print(f"            {p.relative_to(out)}")
        if report:
            print("quality:    " + json.dumps({k: v for k, v in report.items() if not isinstance(v, (dict, list))})[:400])
        print(f"dashboard:  {stack.url}/")
        print(f"staff token: {staff}")
        print(f"admin token: {admin}")
        if args.serve:
            print("serving until interrupted (Ctrl-C)", flush=True)
            try:
                while True:
                    time.sleep(1)
            except KeyboardInterrupt:
                pass
    return 0
