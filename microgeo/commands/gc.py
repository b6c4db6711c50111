"""``microgeo gc [--dry-run] [--grace-s S] [--outputs-days D] [--intermediates-days D] [--json]``:
the retention policy, then the object store's garbage.

With ``--outputs-days D`` the outputs of synthesis and render jobs that finished more than D
days ago are deleted first (the job rows stay, ``result.outputs_deleted_at`` set; not while a
queued or running job reads them); with ``--intermediates-days D`` the plan and tile artifacts
that synthesis jobs ended more than D days ago still hold (a failed or cancelled face, or
``MICROGEO_KEEP_INTERMEDIATES``; a retry then plans again).

Lists the content-addressed objects of the workspace's store (``MICROGEO_STORE_URL``) and
removes those that no database row names (artifacts, frames, uploads) and that are older than
the grace (one hour by default: a job stores an object before it commits the row naming it).
``--dry-run`` only says what would go. Run it on a machine that reaches the database and the
store, as ``microgeo exemplar import``.
"""

from __future__ import annotations

import argparse
import json
import sys


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("gc", help="remove store objects that no row names", description=__doc__,
                       formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--dry-run", action="store_true", help="only list what would be removed")
    p.add_argument("--grace-s", type=float, default=None,
                   help="keep unreferenced objects younger than this (default 3600)")
    p.add_argument("--outputs-days", type=float, default=None, metavar="D",
                   help="delete synthesis and render outputs finished more than D days ago")
    p.add_argument("--intermediates-days", type=float, default=None, metavar="D",
                   help="delete synthesis plans and tiles of jobs ended more than D days ago")
    p.add_argument("--json", action="store_true", help="print the whole report as JSON")
    p.set_defaults(func=gc)


def gc(args: argparse.Namespace) -> int:
    from microgeo.cli import CliError
    from services.db.session import migrate
    from services.retention import GC_GRACE_S, collect_garbage, expire
    from services.settings import get_settings
    from services.storage import open_store

    grace = GC_GRACE_S if args.grace_s is None else args.grace_s
    if grace < 0:
        raise CliError(f"--grace-s {grace:g}: must be >= 0")
    settings = get_settings()
    settings.home.mkdir(parents=True, exist_ok=True)
    migrate(settings.database_url)
    store = open_store(settings.store_url, s3_endpoint_url=settings.s3_endpoint_url or None)
    for name in ("outputs_days", "intermediates_days"):
        if getattr(args, name) is not None and getattr(args, name) < 0:
            raise CliError(f"--{name.replace('_', '-')} {getattr(args, name):g}: must be >= 0")
    expired = None
    if args.outputs_days is not None or args.intermediates_days is not None:
        expired = expire(settings.database_url, store, outputs_days=args.outputs_days,
                         intermediates_days=args.intermediates_days, dry_run=args.dry_run)
        verb = "would delete" if args.dry_run else "deleted"
        print(f"microgeo gc: {verb} the outputs of {len(expired['jobs'])} job(s) and the "
              f"intermediates of {len(expired['intermediates'])} synthesis job(s) "
              f"({expired['artifacts']} artifacts)", file=sys.stderr)
    rep = collect_garbage(settings.database_url, store, dry_run=args.dry_run, grace_s=grace)
    if args.json:
        print(json.dumps({**rep, "expired": expired}, indent=2))
    else:
        for item in rep["unreferenced"]:
            print(f"{item['key']}\t{item['size']}")
        loose = sum(i["size"] for i in rep["unreferenced"])
        verb = "would remove" if args.dry_run else "removed"
        n = len(rep["unreferenced"]) if args.dry_run else rep["removed"]
        print(f"microgeo gc: {rep['objects']} objects ({rep['bytes']} bytes); {verb} {n} "
              f"unreferenced ({loose} bytes); {rep['young']} unreferenced within the grace kept",
              file=sys.stderr)
    return 0
