"""``microgeo simulate-capture``, ``microgeo generate-skin`` and ``microgeo generate-face``.

The project's own source of exemplars and ground truth (SPEC sections 7, 9): a procedural skin
patch (or any height map) photographed by a simulated polarized rig.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from microgeo.argtypes import number
from microgeo.cli import CliError

_REGIONS = "forehead, temple(s), cheek(s), nose, chin, eyelid(s)"


_positive_int = number(int, lo=2, hi=16384)
_positive_float = number(float, lo=0, lo_open=True)
_nonneg_float = number(float, lo=0)


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "simulate-capture", help="simulate a capture session of a skin patch",
        description="Render every capture condition of a rig (full-on, gradients, the point "
                    "flash pair, OLAT) for a height map or a procedural skin patch, through a "
                    "14-bit camera model, and write SESSION_DIR/session.json, one EXR per frame "
                    "and SESSION_DIR/ground_truth/.")
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument("--surface", metavar="H.exr", help="height map (displacement EXR, micrometres)")
    src.add_argument("--region", metavar="R", help=f"generate a skin patch of this region ({_REGIONS})")
    p.add_argument("--size", type=_positive_int, default=512, metavar="N",
                   help="side of the generated patch in pixels (with --region; default 512)")
    p.add_argument("--width", type=_positive_int, default=None, metavar="W",
                   help="width of the generated patch in pixels (with --region; default --size); "
                        "the paper's rig: 3430")
    p.add_argument("--height", type=_positive_int, default=None, metavar="H",
                   help="height of the generated patch in pixels (with --region; default --size); "
                        "the paper's rig: 2290")
    p.add_argument("--pixel-size", type=_positive_float, default=7.0, metavar="UM",
                   help="pitch of the generated patch in micrometres (with --region; default 7)")
    p.add_argument("--rig", default="dome12", metavar="RIG",
                   help="dome12, led-sphere, olat-dome (unpolarized, one light at a time) or a rig file "
                        "(default dome12)")
    p.add_argument("--out", required=True, metavar="SESSION_DIR", help="session folder to write")
    p.add_argument("--noise", choices=("realistic", "none"), default="realistic",
                   help="camera noise (default realistic: shot, read and 14-bit quantization)")
    p.add_argument("--motion", type=_nonneg_float, default=0.0, metavar="PX",
                   help="RMS subject motion per frame in pixels (default 0)")
    p.add_argument("--seed", type=int, default=0, metavar="N", help="random seed (default 0)")
    p.add_argument("--subject", default="S1", help="subject id written to session.json")
    p.add_argument("--session-region", default=None, metavar="R",
                   help="region written to session.json (default: --region, else forehead)")
    p.add_argument("--no-white-standard", action="store_true",
                   help="write no radiometric calibration (calibration.radiometric: the white standard's "
                        "full-on frame); the measured albedos then stay camera values")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=simulate_capture)

    p = sub.add_parser("generate-skin", help="write a procedural skin microstructure height map",
                       description="Procedural skin microstructure (furrow network, fine wrinkles, "
                                   "pores) of a facial region as a displacement EXR in micrometres.")
    p.add_argument("--region", required=True, metavar="R", help=f"facial region ({_REGIONS})")
    p.add_argument("--size", type=_positive_int, default=1024, metavar="N", help="side in pixels (default 1024)")
    p.add_argument("--pixel-size", type=_positive_float, default=7.0, metavar="UM",
                   help="pitch in micrometres (default 7)")
    p.add_argument("--seed", type=int, default=0, metavar="N", help="random seed (default 0)")
    p.add_argument("--out", required=True, metavar="H.exr", help="output EXR")
    p.set_defaults(func=generate_skin_cmd)

    p = sub.add_parser("generate-face", help="write the procedural face mesostructure and region mask",
                       description="A face-like mesostructure displacement map (the demo's sample "
                                   "scan) and its region mask: DIR/displacement.exr, DIR/mask.png.")
    p.add_argument("--size", type=int, default=1024, metavar="N", help="side in pixels (default 1024)")
    p.add_argument("--pixel-size", type=_positive_float, default=60.0, metavar="UM",
                   help="texture pitch in micrometres (default 60)")
    p.add_argument("--seed", type=int, default=0, metavar="N", help="random seed (default 0)")
    p.add_argument("--out", required=True, metavar="DIR", help="output folder")
    p.set_defaults(func=generate_face_cmd)


def _load_surface(path: str):
    from services.errors import ImageFileError
    from services.imageio import read_image

    p = Path(path)
    if not p.is_file():
        raise CliError(f"--surface: {path}: no such file")
    try:
        img = read_image(p, channels=1)
    except ImageFileError as exc:
        raise CliError(f"--surface: {exc}") from None
    if img.kind not in ("displacement", "image"):
        raise CliError(f"--surface: {path} is a {img.kind} map, expected a displacement (height) map")
    if img.pixel_size_um is None:
        raise CliError(f"--surface: {path} has no microgeo:pixel_size_um (pixel pitch); write it with the map")
    return img.pixels, float(img.pixel_size_um)


def simulate_capture(args: argparse.Namespace) -> int:
    from microgeo.progress import cli_bar
    from services import simulate
    from services.rigs import load_rig
    from services.simulate import simulate_session

    rig = load_rig(args.rig)
    if args.surface and (args.width is not None or args.height is not None):
        raise CliError("--width/--height: only with --region (a --surface has its own size)")
    if args.surface:
        height, pitch = _load_surface(args.surface)
        region = args.session_region or "forehead"
    else:
        from services.skin import canonical_region, generate_skin

        canonical_region(args.region)  # fail before any work on a bad name
        pitch = args.pixel_size
        shape = (args.height or args.size, args.width or args.size)
        height = generate_skin(shape, region=args.region, pixel_size_um=pitch, seed=args.seed)
        region = args.session_region or args.region
    with cli_bar("simulate-capture", disable=args.quiet) as bar:
        path = simulate_session(height, rig=rig, out_dir=args.out, pixel_size_um=pitch, subject=args.subject,
                                region=region, noise=args.noise, motion_px=args.motion, seed=args.seed,
                                white_standard=None if args.no_white_standard else simulate.WHITE_STANDARD_REFLECTANCE,
                                progress=bar)
    print(f"wrote {path} ({height.shape[1]} x {height.shape[0]} px at {pitch:g} um, rig {rig.id})",
          file=sys.stderr)
    return 0


def generate_skin_cmd(args: argparse.Namespace) -> int:
    from services.imageio import write_exr
    from services.skin import canonical_region, generate_skin

    region = canonical_region(args.region)
    height = generate_skin((args.size, args.size), region=region, pixel_size_um=args.pixel_size, seed=args.seed)
    write_exr(args.out, height, kind="displacement", pixel_size_um=args.pixel_size, units="um",
              source=f"microgeo generate-skin --region {region} --seed {args.seed}")
    print(f"wrote {args.out} ({args.size} x {args.size} px at {args.pixel_size:g} um, {region}; "
          f"height RMS {float(height.std()):.2f} um)", file=sys.stderr)
    return 0


def generate_face_cmd(args: argparse.Namespace) -> int:
    from services.imageio import write_exr, write_mask_png
    from services.mesostructure import generate_face_mesostructure

    disp, mask = generate_face_mesostructure((args.size, args.size), pixel_size_um=args.pixel_size, seed=args.seed)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    write_exr(out / "displacement.exr", disp, kind="displacement", pixel_size_um=args.pixel_size, units="um",
              source=f"microgeo generate-face --seed {args.seed}")
    write_mask_png(out / "mask.png", mask)
    print(f"wrote {out / 'displacement.exr'} and {out / 'mask.png'}", file=sys.stderr)
    return 0
