"""``microgeo exemplar import DIR --region R [--subject S]``: register an exemplar folder.

An exemplar folder (SPEC section 5: ``displacement.exr`` with its pixel pitch, optional
``specular_albedo.exr``, ``normals.exr``, ... ``brdf.json``, ``report.json``, ``previews/``), as
``microgeo synthesize --exemplar`` reads it, becomes an exemplar in the workspace's database
(``MICROGEO_HOME`` / ``MICROGEO_DATABASE_URL`` / ``MICROGEO_STORE_URL``), usable in
``POST /v1/synthesis``. Every file is checked before anything is stored; a bad folder is
refused in one line (exit 2) and leaves nothing behind. Prints the new exemplar's id.
"""

from __future__ import annotations

import argparse
import json
import sys


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "exemplar",
        help="manage exemplars (import a folder)",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    esub = p.add_subparsers(dest="exemplar_command", metavar="ACTION")
    c = esub.add_parser(
        "import",
        help="register an exemplar folder in the database",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    c.add_argument("folder", metavar="DIR", help="exemplar folder (displacement.exr, ...)")
    c.add_argument(
        "--region", required=True, help="forehead, temples, nose, cheeks, chin or upper_eyelids"
    )
    c.add_argument(
        "--subject", default=None, help="subject id (default: 'unknown'; created if new)"
    )
    c.add_argument("--json", action="store_true", help="print the exemplar record as JSON")
    c.set_defaults(func=import_cmd)
    k = esub.add_parser(
        "check",
        help="re-render an exemplar under its session's conditions; residual per frame",
        description="Render an exemplar folder's measured maps under every condition of the "
        "capture session it was measured from (the measurement's forward model) and report the "
        "residual against each frame beside the camera noise (Graham et al. 2013, Figs. 4, 5; "
        "docs/exemplar-check.md). Writes DIR/check.json and photograph | render | difference PNGs "
        "(one contact sheet per frame, or with --images separate three PNGs per frame and per "
        "polarization difference, as the exemplar_check job stores them), and prints per "
        "condition whether the residual is within the camera noise.",
    )
    k.add_argument("exemplar", metavar="EXEMPLAR_DIR")
    k.add_argument("session", metavar="SESSION_DIR")
    k.add_argument("--out", required=True, metavar="DIR", help="folder for check.json and the PNGs")
    k.add_argument("--images", choices=("panel", "separate"), default="panel",
                   help="panel: <frame>.png contact sheets (default); separate: "
                   "<frame>/photograph.png, render.png, difference.png")
    k.add_argument("--json", action="store_true", help="print the report as JSON")
    k.set_defaults(func=check_cmd)
    p.set_defaults(func=lambda args: (p.print_help(), 2)[1])


def import_cmd(args: argparse.Namespace) -> int:
    from microgeo.cli import CliError
    from services.db.session import migrate
    from services.errors import InvalidInput
    from services.exemplar_import import import_exemplar
    from services.settings import get_settings

    settings = get_settings()
    settings.home.mkdir(parents=True, exist_ok=True)
    migrate(settings.database_url)
    try:
        rec = import_exemplar(
            args.folder, region=args.region, subject=args.subject, settings=settings
        )
    except InvalidInput as exc:
        raise CliError(str(exc)) from None
    if args.json:
        print(json.dumps(rec, indent=2))
    else:
        print(
            f"microgeo exemplar import: {rec['region']} of {rec['subject_id']}, {rec['width']}x{rec['height']} "
            f"at {rec['pixel_size_um']:g} um, {len(rec['maps'])} files",
            file=sys.stderr,
        )
        if rec["ignored"]:
            print(f"microgeo exemplar import: ignored {', '.join(rec['ignored'])}", file=sys.stderr)
        print(rec["id"])
    return 0


def check_cmd(args: argparse.Namespace) -> int:
    from microgeo.cli import CliError
    from services.check_report import summarize_check
    from services.errors import InvalidInput
    from services.measure_check import check_exemplar

    try:
        rep = check_exemplar(args.exemplar, args.session, out_dir=args.out, previews=args.images)
    except InvalidInput as exc:
        raise CliError(str(exc)) from None
    if args.json:
        print(json.dumps(rep, indent=2))
        return 0
    for e in rep["frames"] + rep["differences"]:
        name = e.get("file") or f"S {e['condition']}"
        ratio = e.get("ratio_to_expected") or e.get("ratio_to_noise")
        extra = f", {ratio:.2f}x noise" if ratio is not None else ""
        print(f"{name}: rms {e['rms']:.3g} ({100 * e['relative_rms']:.2f}%){extra}")
    summary = summarize_check(rep)
    for c in summary["conditions"]:
        judged = {True: "within the camera noise", False: "outside the camera noise", None: "not judged"}
        print(f"{c['condition']}: {judged[c['within_noise']]}")
    print(f"verdict: {summary['verdict'].replace('_', ' ')} (bound {summary['within_noise_bound']:g}x the "
          f"expected noise RMS)" + (f"; outside: {', '.join(summary['outside'])}" if summary["outside"] else ""))
    return 0
