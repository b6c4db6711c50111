"""The remote commands, over the HTTP API (``microgeo.client``) at ``MICROGEO_API_URL`` with
``MICROGEO_TOKEN``:

    microgeo submit scan --displacement D.exr --mask M.png --name N [--specular-albedo S.exr]
    microgeo submit exemplar DIR --region R [--subject S]
    microgeo submit synthesis --scan ID --exemplar REGION=ID ... [--wait] [--download DIR]
    microgeo submit render (--exemplar ID | --job ID) [--light X,Y,Z] [--wait] [--download DIR]
    microgeo jobs list|show|logs|cancel|retry
    microgeo download JOB DIR
    microgeo delete scan|exemplar|session|outputs ID

Exit status: 0 on success only; 1 when a waited-for job ended failed or cancelled (its error
is printed); 2 when the request was refused (the problem's detail is printed: bad input, 404,
409, ...); 3 when the API cannot be reached or answers 5xx. Ids go to stdout, everything else
to stderr, so that ``JOB=$(microgeo submit synthesis ...)`` works in a script.
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Callable
from typing import Any

EXIT_JOB_FAILED, EXIT_REFUSED, EXIT_UNREACHABLE = 1, 2, 3


def _common(p: argparse.ArgumentParser) -> None:
    p.add_argument("--api-url", default=None, help="API base URL (default: $MICROGEO_API_URL)")
    p.add_argument("--token", default=None, help="bearer token (default: $MICROGEO_TOKEN)")
    p.add_argument("--json", action="store_true", help="print the answer as JSON on stdout")


def _waiting(p: argparse.ArgumentParser) -> None:
    p.add_argument("--wait", action="store_true", help="wait for the job, with a progress bar")
    p.add_argument("--download", metavar="DIR", default=None,
                   help="after a successful --wait, download every artifact of the job into DIR")
    p.add_argument("--no-progress", action="store_true", help="no progress bar while waiting")
    p.add_argument("--timeout", type=float, default=None, help="give up waiting after S seconds")
    p.add_argument("--idempotency-key", default=None,
                   help="Idempotency-Key of the POST (default: a new one per call)")


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("submit", help="submit a scan, exemplar, synthesis or render to a remote API",
                       description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ssub = p.add_subparsers(dest="submit_command", metavar="WHAT")

    c = ssub.add_parser("scan", help="upload a face scan (displacement, mask, specular albedo)")
    c.add_argument("--displacement", required=True, help="displacement EXR (um, one channel)")
    c.add_argument("--mask", required=True, help="region mask PNG (labels 0..6)")
    c.add_argument("--specular-albedo", default=None, help="specular albedo EXR (optional)")
    c.add_argument("--name", required=True)
    c.add_argument("--subject", default=None)
    c.add_argument("--pixel-size-um", type=float, default=None,
                   help="pitch where the EXR does not carry it")
    c.add_argument("--idempotency-key", default=None)
    _common(c)
    c.set_defaults(func=submit_scan)

    c = ssub.add_parser("exemplar", help="upload an exemplar folder (SPEC section 5)")
    c.add_argument("folder", metavar="DIR")
    c.add_argument("--region", required=True)
    c.add_argument("--subject", default=None)
    _common(c)
    c.set_defaults(func=submit_exemplar)

    c = ssub.add_parser("synthesis", help="queue a synthesis of a scan")
    c.add_argument("--scan", required=True, help="scan id")
    c.add_argument("--exemplar", action="append", required=True, metavar="REGION=ID",
                   help="an exemplar per region (repeat)")
    c.add_argument("--alpha", type=float, default=None)
    c.add_argument("--kappa", type=float, default=None)
    c.add_argument("--seed", type=int, default=None)
    c.add_argument("--scale", type=int, default=None, choices=(1, 2, 4, 8))
    c.add_argument("--cutoff-um", type=float, default=None)
    c.add_argument("--tile", type=int, default=None)
    c.add_argument("--deliverables", default=None, help="comma-separated: exr,tx,udim")
    c.add_argument("--udim-size", type=int, default=None, help="UDIM tile side in pixels")
    _waiting(c)
    _common(c)
    c.set_defaults(func=submit_synthesis)

    c = ssub.add_parser("render", help="queue a render of an exemplar or a job's result")
    g = c.add_mutually_exclusive_group(required=True)
    g.add_argument("--exemplar", default=None, help="exemplar id")
    g.add_argument("--job", default=None, help="synthesis or measure job id")
    c.add_argument("--light", default=None, help="direction towards the light: X,Y,Z")
    c.add_argument("--polarization", default=None, choices=("parallel", "cross", "none"))
    _waiting(c)
    _common(c)
    c.set_defaults(func=submit_render)
    p.set_defaults(func=lambda args: (p.print_help(), 2)[1])

    p = sub.add_parser("jobs", help="list, show, follow, cancel and retry remote jobs")
    jsub = p.add_subparsers(dest="jobs_command", metavar="ACTION")
    c = jsub.add_parser("list", help="jobs, newest first")
    for name in ("kind", "state", "subject", "session", "parent"):
        c.add_argument(f"--{name}", default=None)
    c.add_argument("--limit", type=int, default=50)
    _common(c)
    c.set_defaults(func=jobs_list)
    c = jsub.add_parser("show", help="one job")
    c.add_argument("job")
    _common(c)
    c.set_defaults(func=lambda a: _run(a, lambda cl: _show(a, cl.job(a.job))))
    c = jsub.add_parser("logs", help="a job's log")
    c.add_argument("job")
    c.add_argument("--tail", type=int, default=None)
    _common(c)
    c.set_defaults(func=jobs_logs)
    c = jsub.add_parser("cancel", help="cancel a job and its children")
    c.add_argument("job")
    _common(c)
    c.set_defaults(func=lambda a: _run(a, lambda cl: _show(a, cl.cancel(a.job))))
    c = jsub.add_parser("retry", help="queue a failed or cancelled job again")
    c.add_argument("job")
    _waiting(c)
    _common(c)
    c.set_defaults(func=lambda a: _run(a, lambda cl: _follow(a, cl, cl.retry(a.job))))
    p.set_defaults(func=lambda args: (p.print_help(), 2)[1])

    p = sub.add_parser("delete", help="delete a scan, exemplar, session or a job's outputs "
                       "(an admin or the owner; refused while a job uses it)")
    p.add_argument("what", choices=("scan", "exemplar", "session", "outputs"),
                   help="outputs: a finished synthesis or render job's outputs")
    p.add_argument("id")
    _common(p)
    p.set_defaults(func=delete)

    p = sub.add_parser("download", help="download every artifact of a job, verified by SHA-256")
    p.add_argument("job")
    p.add_argument("folder", metavar="DIR")
    _common(p)
    p.set_defaults(func=download)


# --- running a command ------------------------------------------------------------------------


def _err(args: argparse.Namespace, text: str) -> None:
    print(f"microgeo {args.command}: error: {text}", file=sys.stderr)


def _run(args: argparse.Namespace, body: Callable[[Any], int | None]) -> int:
    """Open the client, run ``body``, and turn API errors into the exit status."""
    from microgeo.client import ApiError, Client, DownloadError

    try:
        client = Client.from_env(args.api_url, args.token)
    except ValueError as exc:
        _err(args, str(exc))
        return EXIT_REFUSED
    try:
        with client:
            return int(body(client) or 0)
    except ApiError as exc:
        fields = [e.get("field") for e in exc.problem.get("errors") or [] if isinstance(e, dict)]
        extra = f" (fields: {', '.join(f for f in fields if f)})" if any(fields) else ""
        status = f"HTTP {exc.status}: " if exc.status else ""
        _err(args, f"{status}{exc.detail}{extra}")
        return EXIT_REFUSED if 400 <= exc.status < 500 else EXIT_UNREACHABLE
    except DownloadError as exc:
        _err(args, str(exc))
        return EXIT_UNREACHABLE
    except TimeoutError as exc:
        _err(args, str(exc))
        return EXIT_JOB_FAILED


def _show(args: argparse.Namespace, obj: dict) -> int:
    if args.json:
        print(json.dumps(obj, indent=2))
    elif "state" in obj:
        line = f"{obj['id']}  {obj['kind']:<17} {obj['state']:<9} {obj['progress'] * 100:5.1f}%"
        print(f"{line}  {obj.get('message') or ''}".rstrip())
        if obj.get("error"):
            print(f"  error: {obj['error']}")
    else:
        print(obj["id"])
    return 0


def _follow(args: argparse.Namespace, client, job: dict) -> int:
    """After a submission: print the job id; with --wait follow it, with --download fetch."""
    if not getattr(args, "wait", False):
        if args.download:
            _err(args, "--download needs --wait")
            return EXIT_REFUSED
        return _show(args, job)
    print(f"microgeo {args.command}: job {job['id']} ({job['kind']}) queued", file=sys.stderr)
    from microgeo.progress import cli_bar

    with cli_bar(f"{job['kind']} {job['id'][:8]}", disable=args.no_progress) as bar:
        job = client.wait(job["id"], on_progress=bar, timeout_s=args.timeout)
    if job["state"] != "succeeded":
        _err(args, f"job {job['id']} {job['state']}: {job.get('error') or job.get('message')}")
        if args.json:
            print(json.dumps(job, indent=2))
        return EXIT_JOB_FAILED
    print(f"microgeo {args.command}: job {job['id']} succeeded", file=sys.stderr)
    if args.download:
        _download(client, job["id"], args.download)
    if args.json:
        print(json.dumps(job, indent=2))
    else:
        print(job["id"])
    return 0


def _download(client, job_id: str, folder: str) -> None:
    def said(art: dict) -> None:
        print(f"  {art['name']} ({art['size']} bytes)", file=sys.stderr)

    paths = client.download_job(job_id, folder, on_file=said)
    print(f"microgeo: {len(paths)} files of job {job_id} in {folder}, sha256 verified",
          file=sys.stderr)


# --- the commands -----------------------------------------------------------------------------


def submit_scan(args: argparse.Namespace) -> int:
    def body(client) -> int:
        scan = client.submit_scan(
            args.displacement, args.mask, name=args.name, specular_albedo=args.specular_albedo,
            subject_id=args.subject, pixel_size_um=args.pixel_size_um,
            idempotency_key=args.idempotency_key,
        )
        print(f"microgeo submit: scan {scan['id']}: {scan['width']}x{scan['height']} at "
              f"{scan['pixel_size_um']:g} um, regions {', '.join(scan['meta'].get('regions', []))}",
              file=sys.stderr)
        return _show(args, scan)

    return _run(args, body)


def submit_exemplar(args: argparse.Namespace) -> int:
    def body(client) -> int:
        ex = client.submit_exemplar(args.folder, region=args.region, subject_id=args.subject)
        print(f"microgeo submit: exemplar {ex['id']}: {ex['region']} of {ex['subject_id']}, "
              f"{ex['width']}x{ex['height']} at {ex['pixel_size_um']:g} um", file=sys.stderr)
        return _show(args, ex)

    return _run(args, body)


def _exemplars(items: list[str]) -> dict[str, str]:
    from microgeo.cli import CliError

    out = {}
    for item in items:
        region, sep, ex_id = item.partition("=")
        if not sep or not region or not ex_id:
            raise CliError(f"--exemplar {item!r}: expected REGION=ID")
        out[region] = ex_id
    return out


def submit_synthesis(args: argparse.Namespace) -> int:
    body_json: dict[str, Any] = {"scan_id": args.scan, "exemplars": _exemplars(args.exemplar)}
    for name in ("alpha", "kappa", "seed", "scale", "cutoff_um", "tile", "udim_size"):
        if getattr(args, name) is not None:
            body_json[name] = getattr(args, name)
    if args.deliverables:
        body_json["deliverables"] = [d.strip() for d in args.deliverables.split(",") if d.strip()]
    return _run(args, lambda client: _follow(
        args, client, client.submit_synthesis(body_json, idempotency_key=args.idempotency_key)))


def _vec3(text: str) -> list[float]:
    from microgeo.cli import CliError

    try:
        out = [float(x) for x in text.split(",")]
    except ValueError:
        out = []
    if len(out) != 3:
        raise CliError(f"--light {text!r}: expected X,Y,Z")
    return out


def submit_render(args: argparse.Namespace) -> int:
    body_json: dict[str, Any] = (
        {"exemplar_id": args.exemplar} if args.exemplar else {"job_id": args.job}
    )
    if args.light:
        body_json["light"] = _vec3(args.light)
    if args.polarization:
        body_json["polarization"] = args.polarization
    return _run(args, lambda client: _follow(
        args, client, client.submit_render(body_json, idempotency_key=args.idempotency_key)))


def jobs_list(args: argparse.Namespace) -> int:
    def body(client) -> int:
        page = client.jobs(limit=args.limit, kind=args.kind, state=args.state,
                           subject=args.subject, session=args.session, parent=args.parent)
        if args.json:
            print(json.dumps(page, indent=2))
            return 0
        for job in page["items"]:
            _show(args, job)
        return 0

    return _run(args, body)


def jobs_logs(args: argparse.Namespace) -> int:
    def body(client) -> int:
        sys.stdout.write(client.job_logs(args.job, tail=args.tail))
        return 0

    return _run(args, body)


def download(args: argparse.Namespace) -> int:
    def body(client) -> int:
        job = client.job(args.job)
        if job["state"] != "succeeded":
            print(f"microgeo download: job {job['id']} is {job['state']}; downloading what it "
                  "has", file=sys.stderr)
        _download(client, args.job, args.folder)
        return 0

    return _run(args, body)


def delete(args: argparse.Namespace) -> int:
    def body(client) -> int:
        {"scan": client.delete_scan, "exemplar": client.delete_exemplar,
         "session": client.delete_session, "outputs": client.delete_job_outputs}[args.what](args.id)
        print(f"microgeo delete: {args.what} {args.id} deleted", file=sys.stderr)
        return 0

    return _run(args, body)
