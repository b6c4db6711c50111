"""``microgeo process-patch SESSION_DIR --out DIR`` (SPEC sections 5, 7).

Measures a capture session folder (``session.json`` and its frames) into an exemplar folder:
specular and diffuse normals, displacement, specular, diffuse and single-scattering albedos,
the fitted two-lobe BRDF, a quality report and previews (docs/measurement.md).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from microgeo.argtypes import number
from microgeo.cli import CliError


def _sc_constant(text: str) -> float | str:
    if text == "model":
        return text
    try:
        return number(float, lo=0)(text)
    except argparse.ArgumentTypeError as exc:
        raise argparse.ArgumentTypeError(f"{exc} (or 'model')") from None


_iterations = number(int, lo=1, hi=20)
_block_rows = number(int, lo=1, hi=1 << 20)


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "process-patch",
        help="measure a capture session into an exemplar folder",
        description="Measure a polarized capture session (SPEC section 4) into an exemplar folder "
        "(SPEC section 5): normals.exr, diffuse_normals.exr, displacement.exr, specular_albedo.exr, "
        "diffuse_albedo.exr, single_scatter_albedo.exr, brdf.json, report.json and previews/. An "
        "unpolarized one-light-at-a-time session is measured by photometric stereo (no specular or "
        "single-scattering albedo, no BRDF fit; report.json says so). Albedos are reflectance when "
        "session.json has calibration.radiometric, else camera values. The "
        "folder is written beside DIR and renamed into place at the end; an existing exemplar "
        "folder at DIR is replaced, any other non-empty folder refused.",
    )
    p.add_argument("session", metavar="SESSION_DIR", help="folder holding session.json and its frames")
    p.add_argument("--out", required=True, metavar="DIR", help="exemplar folder to write")
    p.add_argument("--sc-constant", type=_sc_constant, default="model", metavar="C",
                   help="what single_scatter_albedo.exr subtracts from the polarization-preserving "
                   "full-on reflectance: 'model' (default) writes the layered model's single-scattering "
                   "estimate; a number subtracts that constant (SPEC's hemispherical Fresnel average is "
                   "0.066 at eta 1.33)")
    p.add_argument("--no-motion", action="store_true", help="do not compensate subject motion")
    p.add_argument("--raw-normals", action="store_true",
                   help="write the per-pixel normals, not their projection onto a height field")
    p.add_argument("--brdf-iterations", type=_iterations, default=4, metavar="N",
                   help="rounds of calibration, normals and BRDF fit (default 4)")
    p.add_argument("--eta", type=float, default=1.33, help="relative index of refraction (default 1.33)")
    p.add_argument("--block-rows", type=_block_rows, default=None, metavar="N",
                   help="image rows per block of the per-pixel stages (default: about 262 144 pixels); "
                        "bounds their memory, the outputs are the same for any value")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from microgeo.progress import cli_bar
    from services.measure import process_session

    session = Path(args.session)
    if not session.is_dir():
        raise CliError(f"{session}: no such session folder")
    if not (session / "session.json").is_file():
        raise CliError(f"{session}: no session.json in it")
    out = Path(args.out)
    if out.resolve() == session.resolve():
        raise CliError("--out must not be the session folder")
    if not (args.eta > 1.0):
        raise CliError(f"--eta must be > 1, got {args.eta}")
    with cli_bar("process-patch", disable=args.quiet) as bar:
        report = process_session(session, out, progress=bar, sc_constant=args.sc_constant,
                                 compensate_motion=not args.no_motion, integrable=not args.raw_normals,
                                 brdf_iterations=args.brdf_iterations, eta=args.eta,
                                 block_rows=args.block_rows)
    lobes = report["brdf"]["lobes"]
    units = report["radiometry"]["units"]
    if report.get("not_measured"):
        brdf = f"not measured: {', '.join(report['not_measured'])} (unpolarized session)"
    else:
        fit = "fitted" if report["brdf"]["fitted"] else "default (not fitted)"
        brdf = f"BRDF {fit}: m1={lobes[0]['m']:.4f} m2={lobes[1]['m']:.4f} w={lobes[0]['weight']:.3f}"
    print(f"wrote {out}: {report['width']}x{report['height']} at {report['pixel_size_um']} um/px; "
          f"albedos in {units} units; {brdf}", file=sys.stderr)
    for warning in report.get("warnings", []):
        print(f"warning: {warning}", file=sys.stderr)
    return 0
