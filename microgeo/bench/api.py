"""``microgeo bench api``: upload throughput, commit-to-start latency, concurrent sessions.

Goals (issue 2): upload throughput on loopback >= 200 MB/s; latency from commit to the task
starting <= 100 ms median on Redis; 100 concurrent sessions uploading with no error and no lost
frame. Everything runs against real processes: ``microgeo serve`` (uvicorn) and ``microgeo
worker`` (Celery) on a private Redis, over HTTP.
"""

from __future__ import annotations

import asyncio
import base64
import hashlib
import os
import statistics
import tempfile
import time
from datetime import datetime
from pathlib import Path

import httpx

from microgeo.bench._stack import Stack

TUS = {"Tus-Resumable": "1.0.0"}


def add_arguments(parser) -> None:
    pass


def _manifest(csid: str, frames: list[tuple[str, str]]) -> dict:
    return {
        "schema": "microgeo.capture/1",
        "client_session_id": csid,
        "subject": {"id": "BENCH", "region": "forehead"},
        "rig": {"id": "bench", "kind": "led-sphere"},
        "camera": {"pixel_size_um": 7.0, "width": 64, "height": 64, "black_level": 0.0, "white_level": 1.0,
                   "view": [0, 0, 1]},
        "frames": [{"file": name, "condition": cond, "polarization": pol, "sha256": digest}
                   for (name, digest), (cond, pol) in zip(frames, _conditions(len(frames)))],
    }


def _conditions(n: int) -> list[tuple[str, str]]:
    conds = ["full_on", "gradient_x", "gradient_y", "gradient_z"]
    out = [(c, p) for p in ("parallel", "cross") for c in conds]
    while len(out) < n:
        out.append(("olat", "none"))
    return out[:n]


def _meta(**kv: str) -> str:
    return ",".join(f"{k} {base64.b64encode(v.encode()).decode()}" for k, v in kv.items())


def _upload(client: httpx.Client, session_id: str, name: str, data: bytes, chunk: int, digest: str) -> None:
    r = client.post("/v1/uploads", headers={**TUS, "Upload-Length": str(len(data)),
                                            "Upload-Metadata": _meta(session_id=session_id, filename=name,
                                                                     sha256=digest)})
    r.raise_for_status()
    loc = r.headers["Location"]
    off = 0
    view = memoryview(data)
    while off < len(data):
        part = view[off: off + chunk]
        ck = base64.b64encode(hashlib.sha256(part).digest()).decode()
        r = client.patch(loc, content=bytes(part), headers={
            **TUS, "Upload-Offset": str(off), "Content-Type": "application/offset+octet-stream",
            "Upload-Checksum": f"sha256 {ck}"})
        r.raise_for_status()
        off = int(r.headers["Upload-Offset"])


def bench_throughput(stack: Stack, token: str, *, size_mb: int, runs: int, chunk_mb: int) -> dict:
    rates = []
    with httpx.Client(base_url=stack.url, headers={"Authorization": f"Bearer {token}"}, timeout=120) as c:
        for i in range(runs):
            data = os.urandom(size_mb << 20)
            name = "grad_x_par.exr"
            digest = hashlib.sha256(data).hexdigest()  # the agent has it from the manifest
            m = _manifest(f"bench-tp-{i}-{time.time_ns()}", [(name, digest)])
            sid = c.post("/v1/sessions", json=m).raise_for_status().json()["id"]
            t0 = time.perf_counter()
            _upload(c, sid, name, data, chunk_mb << 20, digest)
            dt = time.perf_counter() - t0
            rates.append(len(data) / dt / 1e6)
    return {"size_mb": size_mb, "chunk_mb": chunk_mb, "runs": runs, "mb_per_s_median": round(statistics.median(rates), 1),
            "mb_per_s_all": [round(r, 1) for r in rates], "goal_mb_per_s": 200}


def bench_latency(stack: Stack, token: str, admin: str, *, samples: int) -> dict:
    lat = []
    with httpx.Client(base_url=stack.url, headers={"Authorization": f"Bearer {token}"}, timeout=60) as c:
        adm = {"Authorization": f"Bearer {admin}"}
        for i in range(samples):
            data = os.urandom(1024)
            name = "full_on_par.exr"
            digest = hashlib.sha256(data).hexdigest()
            m = _manifest(f"bench-lat-{i}-{time.time_ns()}", [(name, digest)])
            sid = c.post("/v1/sessions", json=m).raise_for_status().json()["id"]
            _upload(c, sid, name, data, 1 << 20, digest)
            t_commit = time.time()
            r = c.post(f"/v1/sessions/{sid}/commit")
            r.raise_for_status()
            job_id = r.json()["id"]
            started = None
            t_end = time.time() + 30
            while time.time() < t_end:
                j = c.get(f"/v1/jobs/{job_id}", headers=adm).json()
                if j.get("started_at"):
                    started = datetime.fromisoformat(j["started_at"]).timestamp()
                if j["state"] in ("succeeded", "failed", "cancelled"):
                    break
                time.sleep(0.02)
            if started is not None:
                lat.append((started - t_commit) * 1000)
    return {"samples": len(lat), "commit_to_start_ms_median": round(statistics.median(lat), 1) if lat else None,
            "commit_to_start_ms_p90": round(sorted(lat)[int(0.9 * (len(lat) - 1))], 1) if lat else None,
            "goal_ms": 100}


async def _one_session(client: httpx.AsyncClient, i: int, frames: int, frame_kb: int) -> tuple[int, int]:
    blobs = {f"f{k:02d}.exr": os.urandom(frame_kb << 10) for k in range(frames)}
    m = _manifest(f"bench-conc-{i}-{time.time_ns()}", [(n, hashlib.sha256(b).hexdigest()) for n, b in blobs.items()])
    r = await client.post("/v1/sessions", json=m)
    r.raise_for_status()
    sid = r.json()["id"]
    for name, data in blobs.items():
        digest = hashlib.sha256(data).hexdigest()
        r = await client.post("/v1/uploads", headers={**TUS, "Upload-Length": str(len(data)),
                                                      "Upload-Metadata": _meta(session_id=sid, filename=name, sha256=digest)})
        r.raise_for_status()
        loc = r.headers["Location"]
        half = len(data) // 2
        for off, part in ((0, data[:half]), (half, data[half:])):
            ck = base64.b64encode(hashlib.sha256(part).digest()).decode()
            r = await client.patch(loc, content=part, headers={**TUS, "Upload-Offset": str(off),
                                                               "Content-Type": "application/offset+octet-stream",
                                                               "Upload-Checksum": f"sha256 {ck}"})
            r.raise_for_status()
    r = await client.get(f"/v1/sessions/{sid}")
    r.raise_for_status()
    body = r.json()
    complete = sum(1 for f in body["frames"] if f["uploaded"])
    return frames, complete


async def _concurrent(url: str, token: str, n: int, frames: int, frame_kb: int) -> dict:
    limits = httpx.Limits(max_connections=n, max_keepalive_connections=n)
    async with httpx.AsyncClient(base_url=url, headers={"Authorization": f"Bearer {token}"}, timeout=120,
                                 limits=limits) as client:
        t0 = time.perf_counter()
        res = await asyncio.gather(*[_one_session(client, i, frames, frame_kb) for i in range(n)],
                                   return_exceptions=True)
        dt = time.perf_counter() - t0
    errors = [repr(r) for r in res if isinstance(r, BaseException)]
    ok = [r for r in res if not isinstance(r, BaseException)]
    sent = sum(f for f, _ in ok)
    complete = sum(c for _, c in ok)
    return {"sessions": n, "frames_per_session": frames, "frame_kb": frame_kb, "errors": len(errors),
            "error_examples": errors[:3], "frames_sent": sent, "frames_complete_on_server": complete,
            "lost_frames": n * frames - complete, "wall_s": round(dt, 2)}


def run(args) -> dict:
    quick = getattr(args, "quick", False)
    out = Path(args.out) if getattr(args, "out", None) else Path(tempfile.mkdtemp(prefix="microgeo-bench-api-"))
    result: dict = {"machine_note": "loopback, API and worker on this machine"}
    with Stack(out / "home", redis=True, workers=1, concurrency=1, queues="measure") as stack:
        cap, admin = stack.token("capture"), stack.token("admin")
        result["upload"] = bench_throughput(stack, cap, size_mb=64 if quick else 256, runs=2 if quick else 3,
                                            chunk_mb=32)
        result["commit_latency_redis"] = bench_latency(stack, cap, admin, samples=5 if quick else 20)
        result["concurrent"] = asyncio.run(_concurrent(stack.url, cap, 20 if quick else 100, 4, 64))
    up, lat, conc = result["upload"], result["commit_latency_redis"], result["concurrent"]
    result["goals_met"] = {
        "upload_200_mb_s": up["mb_per_s_median"] >= 200,
        "latency_100_ms": lat["commit_to_start_ms_median"] is not None and lat["commit_to_start_ms_median"] <= 100,
        "concurrent_no_error_no_loss": conc["errors"] == 0 and conc["lost_frames"] == 0,
    }
    return result
