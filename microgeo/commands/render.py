"""``microgeo render``: a point-lit render of a displacement map (SPEC section 7)."""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

from microgeo.cli import CliError
from microgeo.progress import cli_bar


def _vec3(text: str) -> tuple[float, float, float]:
    try:
        parts = tuple(float(p) for p in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected X,Y,Z numbers, got {text!r}") from None
    if len(parts) != 3:
        raise argparse.ArgumentTypeError(f"expected three comma-separated numbers X,Y,Z, got {text!r}")
    return parts


def _region_brdf(text: str) -> tuple[int, str]:
    label, sep, path = text.partition("=")
    if not sep or not label.strip().isdigit():
        raise argparse.ArgumentTypeError(f"expected LABEL=brdf.json (label 0..255), got {text!r}")
    return int(label), path


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "render", help="point-lit render of a displacement map",
        description="Render reflected radiance (linear, for a light of unit irradiance at normal "
                    "incidence) of a displacement map with the two-lobe Beckmann specular BRDF, "
                    "diffuse and single scattering; optionally downsampled by an area filter.")
    p.add_argument("displacement", metavar="DISP.exr", help="displacement map (um, with its pixel pitch)")
    p.add_argument("--brdf", required=True, metavar="brdf.json", help="lobes and eta (SPEC section 5)")
    p.add_argument("--specular-albedo", metavar="S.exr", help="specular albedo map (1 = clean dielectric)")
    p.add_argument("--diffuse-albedo", metavar="D.exr", help="diffuse albedo map (default 0.5 grey)")
    p.add_argument("--single-scatter-albedo", metavar="SS.exr", help="single-scattering albedo map (default 0)")
    p.add_argument("--diffuse-normals", metavar="N.exr",
                   help="normals for the diffuse term (default: the displacement's, blurred)")
    p.add_argument("--region-mask", metavar="M.png", help="region label map (SPEC section 3)")
    p.add_argument("--region-brdf", action="append", type=_region_brdf, default=[], metavar="LABEL=brdf.json",
                   help="lobes for one region label (repeatable; needs --region-mask)")
    light = p.add_mutually_exclusive_group()
    light.add_argument("--light", type=_vec3, metavar="X,Y,Z",
                       help="direction towards a distant light (default: a flash beside the camera)")
    light.add_argument("--light-position", type=_vec3, metavar="X,Y,Z",
                       help="point light position in um (origin: the map's centre)")
    p.add_argument("--view", type=_vec3, default=(0.0, 0.0, 1.0), metavar="X,Y,Z", help="view direction")
    p.add_argument("--polarization", choices=("parallel", "cross", "none"), default="parallel")
    p.add_argument("--downsample", type=int, default=1, metavar="N",
                   help="average N x N pixel blocks in linear space (4: 16K to 4K)")
    p.add_argument("--diffuse-sigma", type=float, default=None, metavar="PX",
                   help="blur of the displacement for the default diffuse normals (pixels)")
    p.add_argument("--tile", type=int, default=2048, help="tile side in pixels (memory bound)")
    p.add_argument("--backend", choices=("auto", "numpy", "opencl"), default="auto")
    p.add_argument("--out", required=True, metavar="R.exr", help="output render (OpenEXR, float32)")
    p.add_argument("--preview", metavar="R.png", help="also write an 8-bit sRGB preview")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=run)



def run(args: argparse.Namespace) -> int:
    from services.brdf import load_brdf
    from services.exr_tiles import image_info
    from services.files import sha256_file
    from services.imageio import write_exr
    from services.render import DEFAULT_DIFFUSE_SIGMA_PX, DEFAULT_LIGHT, render_downsampled

    out = Path(args.out)
    if out.suffix.lower() != ".exr":
        raise CliError(f"--out must be an .exr file, got {out}")
    if args.downsample < 1:
        raise CliError(f"--downsample must be a positive integer, got {args.downsample}")
    if args.region_brdf and not args.region_mask:
        raise CliError("--region-brdf needs --region-mask")
    inputs = {"displacement": args.displacement, "specular_albedo": args.specular_albedo,
              "diffuse_albedo": args.diffuse_albedo, "single_scatter_albedo": args.single_scatter_albedo,
              "diffuse_normals": args.diffuse_normals, "region_mask": args.region_mask}
    for name, path in inputs.items():
        if path is not None and not Path(path).is_file():
            raise CliError(f"{name.replace('_', ' ')}: {path}: no such file")
    brdf = load_brdf(args.brdf)
    region_brdfs = {label: load_brdf(path) for label, path in args.region_brdf}
    info = image_info(args.displacement)
    if info["pixel_size_um"] is None:
        raise CliError(f"{args.displacement}: no microgeo:pixel_size_um attribute (pixel pitch missing)")
    light = args.light if args.light is not None else (None if args.light_position else DEFAULT_LIGHT)
    sigma = DEFAULT_DIFFUSE_SIGMA_PX if args.diffuse_sigma is None else args.diffuse_sigma
    t0 = time.perf_counter()
    with cli_bar("render", disable=args.quiet) as bar:
        img = render_downsampled(
            {k: v for k, v in inputs.items() if v is not None}, args.downsample, args.tile,
            brdf=brdf, light=light, light_position_um=args.light_position, view=args.view,
            polarization=args.polarization, region_brdfs=region_brdfs or None,
            diffuse_sigma_px=sigma, backend=args.backend, progress=bar)
    elapsed = time.perf_counter() - t0
    source = json.dumps({
        "command": "microgeo render",
        "inputs": {k: {"path": str(v), "sha256": sha256_file(Path(v))} for k, v in inputs.items() if v},
        "brdf": {"path": str(args.brdf), "sha256": sha256_file(Path(args.brdf))},
    }, sort_keys=True)
    extra = {"microgeo:brdf": json.dumps({"lobes": brdf["lobes"], "eta": brdf["eta"]}),
             "microgeo:polarization": args.polarization, "microgeo:downsample": int(args.downsample),
             "microgeo:light": json.dumps({"position_um": list(args.light_position)} if args.light_position
                                          else {"direction": list(light)}),
             "microgeo:render_s": round(elapsed, 3)}
    write_exr(out, img, kind="render", pixel_size_um=info["pixel_size_um"] * args.downsample,
              units="radiance (unit irradiance at normal incidence)", source=source, extra=extra)
    if args.preview:
        from services.imageio import write_png
        from services.preview import to_display

        write_png(args.preview, to_display(img, kind="render", max_side=4096))
    return 0
