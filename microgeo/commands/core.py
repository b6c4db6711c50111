"""``microgeo serve``, ``microgeo worker``, ``microgeo token create``, ``microgeo migrate``."""

from __future__ import annotations

import argparse
import os
import sys


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("serve", help="run the HTTP API (and the dashboard)")
    p.add_argument("--host", default="127.0.0.1")
    p.add_argument("--port", type=int, default=8000)
    p.add_argument("--workers", type=int, default=1, help="uvicorn worker processes")
    p.set_defaults(func=serve)

    p = sub.add_parser("worker", help="run a queue worker")
    p.add_argument("--queues", default="measure,synthesis,render",
                   help="comma-separated queues to consume (measure, synthesis, render)")
    p.add_argument("--concurrency", type=int, default=None, help="worker processes (default: CPU count)")
    p.add_argument("--loglevel", default="info")
    p.set_defaults(func=worker)

    p = sub.add_parser("warmup", help="compile the synthesis kernels for this machine's OpenCL device "
                       "(once per machine; a synthesis worker does it at start)")
    p.add_argument("--force", action="store_true", help="compile even where this machine's marker says it was done")
    p.set_defaults(func=warmup)

    p = sub.add_parser("token", help="manage API tokens")
    tsub = p.add_subparsers(dest="token_command", metavar="ACTION")
    c = tsub.add_parser("create", help="print a new API token")
    c.add_argument("--role", required=True, choices=["capture", "staff", "pipeline", "admin"])
    c.add_argument("--name", default="")
    c.set_defaults(func=token_create)

    p = sub.add_parser("migrate", help="bring the database schema up to date")
    p.set_defaults(func=migrate)


def _init_db():
    from services.db.session import migrate as _migrate
    from services.settings import get_settings

    settings = get_settings()
    settings.home.mkdir(parents=True, exist_ok=True)
    _migrate(settings.database_url)
    return settings


def migrate(args: argparse.Namespace) -> int:
    s = _init_db()
    print(f"database at {s.database_url.split('@')[-1]} is up to date", file=sys.stderr)
    return 0


def token_create(args: argparse.Namespace) -> int:
    from services.db.models import Role
    from services.db.session import session_scope
    from services.tokens import create_token

    settings = _init_db()
    with session_scope(settings.database_url) as db:
        plain, _ = create_token(db, role=Role(args.role), name=args.name)
    print(plain)
    return 0


def serve(args: argparse.Namespace) -> int:
    import uvicorn

    settings = _init_db()
    keep = {"timeout_keep_alive": int(settings.api_keep_alive_s)}
    if args.workers > 1:
        uvicorn.run("api.main:create_app", factory=True, host=args.host, port=args.port, workers=args.workers,
                    **keep)
    else:
        from api.main import create_app

        uvicorn.run(create_app(), host=args.host, port=args.port, log_level="info", **keep)
    return 0


def _reaper(interval_s: float, parent_pid: int | None = None) -> None:
    """Re-queue jobs whose worker died and send again queued jobs whose message was lost, now
    and every ``interval_s`` (job-farm style lease),
    remove this machine's cached inputs of root jobs that have ended (also on idle machines), and
    expire idle uploads (their staging objects, or their ``.part`` files where this machine has
    the API's home; an API process removes its own in any case); every ``gc_interval_s``, apply
    the retention policy and remove unreferenced store objects (``collect_store_garbage``).

    It runs in its own spawned process, not as a thread of the worker: Celery forks its pool
    processes from the worker, and a fork while a thread holds a lock (an import's module lock:
    the reaper's first ``import boto3``) left the pool process waiting on that lock for ever
    (a face that never started, seen in CI). It ends when ``parent_pid`` is gone."""
    import time

    from services.settings import get_settings
    from workers.runtime import collect_store_garbage, requeue_stale, resend_stranded, sweep_caches

    last_gc = time.monotonic()  # the first pass one interval after start, not at every restart
    while parent_pid is None or os.getppid() == parent_pid:
        try:
            ids = requeue_stale()
            if ids:
                print(f"microgeo worker: re-queued {len(ids)} job(s) whose worker was lost: {ids}", file=sys.stderr)
            ids = resend_stranded()
            if ids:
                print(f"microgeo worker: sent again {len(ids)} queued job(s) with no message: {ids}", file=sys.stderr)
            sweep_caches(get_settings())
            from api.upload_store import sweep_uploads

            expired = sweep_uploads(get_settings())
            if expired:
                print(f"microgeo worker: expired {len(expired)} idle upload(s): {expired}", file=sys.stderr)
            every = get_settings().gc_interval_s
            if every and time.monotonic() - last_gc >= every:
                last_gc = time.monotonic()
                gc = collect_store_garbage(get_settings())
                jobs = len((gc.get("expired") or {}).get("jobs", []))
                print(f"microgeo worker: retention and gc: outputs of {jobs} job(s) expired, "
                      f"{gc['gc']['removed']} unreferenced object(s) removed "
                      f"({gc['gc']['removed_bytes']} bytes)", file=sys.stderr)
        except Exception as exc:  # noqa: BLE001 - the reaper must never take the worker down
            print(f"microgeo worker: reaper error: {exc}", file=sys.stderr)
        time.sleep(interval_s)


#: What a synthesis tile imports, loaded in the worker before Celery forks its pool processes
#: (about 1.1 s of a first tile otherwise). None of these starts a thread at import (a fork
#: while a thread holds a lock hangs the child: ``_reaper``); ``pyopencl`` opens no platform
#: until asked.
TILE_PRELOAD = ("services.synthesis.jobs", "services.synthesis.cl", "pyopencl")


def _warm_kernels(spec: str) -> None:
    """The warm-up process's body: compile the synthesis kernels once per machine
    (``services.synthesis.warmup.warm_up_once``) on the worker's device; never raises."""
    try:
        from services import opencl
        from services.synthesis.warmup import warm_up_once

        opencl.configure(spec)
        got = warm_up_once()
        if got.get("cached"):
            print("microgeo worker: synthesis kernels already compiled on this machine", file=sys.stderr)
        elif "skipped" in got:
            print(f"microgeo worker: kernel warm-up skipped: {got['skipped']}", file=sys.stderr)
        else:
            print(f"microgeo worker: compiled {got['variants']} synthesis kernel variant(s) for "
                  f"{got['device']} in {got['seconds']:.1f} s", file=sys.stderr)
    except Exception as exc:  # noqa: BLE001 - a warm-up that fails costs the first tile, nothing else
        print(f"microgeo worker: kernel warm-up failed: {exc}", file=sys.stderr)


def warmup(args: argparse.Namespace) -> int:
    import json

    from services import opencl
    from services.settings import get_settings
    from services.synthesis.warmup import warm_up_once

    opencl.configure(get_settings().opencl_device)
    got = warm_up_once(force=args.force)
    print(json.dumps(got, indent=2))
    return 1 if "skipped" in got else 0


def _ready_for_tiles(settings) -> None:
    """A synthesis worker's start (issue 11's first-tile goal): the tile's modules imported here,
    before the pool forks, and, with ``worker_warmup``, the kernels compiled into the driver's
    disk cache by a spawned process while the worker waits for work (not forked from it, as
    the reaper is not)."""
    import importlib
    import multiprocessing

    for name in TILE_PRELOAD:
        importlib.import_module(name)
    from services.synthesis.warmup import marker

    if not settings.worker_warmup:
        return
    if marker(settings.opencl_device.strip()).is_file():
        print("microgeo worker: synthesis kernels already compiled on this machine", file=sys.stderr)
        return
    multiprocessing.get_context("spawn").Process(
        target=_warm_kernels, args=(settings.opencl_device,), name="microgeo-warmup", daemon=True).start()


def worker(args: argparse.Namespace) -> int:
    settings = _init_db()
    from workers.app import QUEUES, app, ensure_queue_dirs

    ensure_queue_dirs(settings)

    queues = [q.strip() for q in args.queues.split(",") if q.strip()]
    unknown = sorted(set(queues) - set(QUEUES))
    if unknown:
        raise ValueError(f"--queues: unknown queue(s) {unknown}; known: {list(QUEUES)}")
    import multiprocessing

    reaper = multiprocessing.get_context("spawn").Process(
        target=_reaper, args=(max(settings.job_lease_s / 2, 2.0), os.getpid()), name="microgeo-reaper", daemon=True)
    reaper.start()
    if "synthesis" in queues:
        _ready_for_tiles(settings)
    argv = ["worker", "-Q", ",".join(queues), "--loglevel", args.loglevel, "-n", f"microgeo-{os.getpid()}@%h",
            "--without-gossip", "--without-mingle"]
    if args.concurrency:
        argv += ["--concurrency", str(args.concurrency)]
    app.worker_main(argv)
    return 0
