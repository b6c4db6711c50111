"""``microgeo synthesize``: measured microstructure onto a facial scan (SPEC sections 6 and 7).

    microgeo synthesize --meso B.exr --mask M.png --exemplar forehead=DIR --exemplar cheeks=D.exr \\
        --out DIR [--alpha 0.5] [--kappa 2] [--scale 4] [--seed 0] [--udim] [--device pocl:0]

Every input is checked before any work starts (``services.synthesis.face.validate_inputs``);
a bad one is reported in one line with exit status 2.
"""

from __future__ import annotations

import argparse
import json
import sys


def _exemplar(value: str) -> tuple[str, str]:
    region, sep, path = value.partition("=")
    if not sep or not region.strip() or not path.strip():
        raise argparse.ArgumentTypeError(f"expected REGION=PATH, got {value!r}")
    return region.strip(), path.strip()


def _aspect(value: str) -> tuple[str, float]:
    region, sep, num = value.partition("=")
    try:
        if not sep or not region.strip():
            raise ValueError
        return region.strip(), float(num)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected REGION=ASPECT (a number), got {value!r}") from None


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "synthesize",
        help="synthesize microstructure onto a scan's mesostructure (16K maps)",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("--meso", required=True, help="the scan's mesostructure displacement (EXR, um)")
    p.add_argument(
        "--meso-pitch",
        type=float,
        default=None,
        help="the scan's pitch in um/px (default: its microgeo:pixel_size_um)",
    )
    p.add_argument("--mask", required=True, help="region mask: 8-bit label PNG, the scan's size")
    p.add_argument(
        "--exemplar",
        action="append",
        type=_exemplar,
        required=True,
        metavar="REGION=PATH",
        help="exemplar folder or displacement EXR for a region (repeat per region)",
    )
    p.add_argument(
        "--texel-aspect",
        action="append",
        type=_aspect,
        default=[],
        metavar="REGION=ASPECT",
        help="the surface length of a texel step along x over that along y in a region (repeat "
        "per region; `microgeo scan import` reports them): its exemplar is put on those texels",
    )
    p.add_argument("--out", required=True, help="output folder")
    p.add_argument(
        "--alpha", type=float, default=None, help="A'/B' weight; 1.0 ignores the scan (default 0.5)"
    )
    p.add_argument(
        "--kappa", type=float, default=None, help="coherence (default 2)"
    )
    p.add_argument(
        "--scale", type=float, default=None, help="output resolution / scan resolution (default 4)"
    )
    p.add_argument("--seed", type=int, default=None, help="the random stream (default 0)")
    p.add_argument(
        "--cutoff-um",
        type=float,
        default=None,
        help="high-pass cut-off in um (default: chosen from the scan's noise floor and "
        "resolution, at least 3.77 scan pixels; report.json's cutoff)",
    )
    p.add_argument(
        "--levels", type=int, default=None, help="pyramid levels (default from the cut-off)"
    )
    p.add_argument("--no-pca", action="store_true", help="full windows instead of PCA (slower)")
    p.add_argument("--tile", type=int, default=1024, help="work-item tile size (multiple of 64)")
    p.add_argument(
        "--specular-albedo", default=None, help="the scan's specular albedo (outside the regions)"
    )
    p.add_argument("--udim", action="store_true", help="also write UDIM tiles (name.<UDIM>.exr)")
    p.add_argument(
        "--device",
        default=None,
        help="OpenCL device ('pocl:0', 'nvidia:0', 'gpu', 'cpu') or 'numpy' (default: first GPU, else CPU)",
    )
    p.add_argument("--work-dir", default=None, help="keep the plan and tile results here")
    p.add_argument("--json", action="store_true", help="print the report as JSON on stdout")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from microgeo.cli import CliError
    from microgeo.progress import cli_bar
    from services.synthesis.tiles import check_tiling

    try:  # the one rule for tiles (the stitch's EXR grid), before any input is read
        check_tiling(args.tile)
    except ValueError as exc:
        raise CliError(f"--{exc}") from None
    backend = "auto"
    if args.device:
        if args.device.lower() == "numpy":
            backend = "numpy"
        else:
            from services import opencl

            opencl.configure(args.device)
            backend = "opencl"
    exemplars: dict[str, str] = {}
    for region, path in args.exemplar:
        if region in exemplars:
            raise CliError(f"--exemplar {region} given twice")
        exemplars[region] = path

    from services.synthesis.analogies import SynthesisParams
    from services.synthesis.face import synthesize_face, validate_inputs

    extra = {}
    # The options given; the rest keep SynthesisParams' defaults (their one home).
    given = {"alpha": args.alpha, "kappa": args.kappa, "scale": args.scale, "seed": args.seed,
             "cutoff_um": args.cutoff_um, "levels": args.levels}
    params = {k: v for k, v in given.items() if v is not None} | {"pca": not args.no_pca}
    # Fail fast, before the bar and before any work (validate_inputs raises InvalidInput).
    validate_inputs(
        args.meso,
        args.mask,
        exemplars,
        meso_pitch_um=args.meso_pitch,
        params=SynthesisParams(**params),
        specular_albedo=args.specular_albedo,
        texel_aspect=dict(args.texel_aspect),
    )
    if backend == "opencl":
        from services import opencl

        if not opencl.available():
            raise CliError(f"OpenCL device {args.device!r}: {opencl.describe()}")
    with cli_bar("synthesize", disable=args.quiet) as bar:
        rep = synthesize_face(
            args.meso,
            args.mask,
            exemplars,
            out_dir=args.out,
            tile=args.tile,
            progress=bar,
            meso_pitch_um=args.meso_pitch,
            specular_albedo=args.specular_albedo,
            udim=args.udim,
            backend=backend,
            work_dir=args.work_dir,
            extra=extra,
            texel_aspect=dict(args.texel_aspect),
            **params,
        )
    if args.json:
        print(json.dumps(rep, indent=2))
    else:
        print(
            f"microgeo synthesize: wrote {args.out} ({rep['out_shape'][1]}x{rep['out_shape'][0]}, "
            f"{rep['total_s']:.1f} s on {rep['device']})",
            file=sys.stderr,
        )
    return 0
