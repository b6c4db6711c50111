"""``microgeo render``: a point-lit render of a displacement map (SPEC section 7);
``microgeo render-face``: the paper's face figures of a synthesis with Mitsuba 3 (issue 17)."""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

from microgeo.cli import CliError
from microgeo.commands.scan import mesh_names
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

    f = sub.add_parser(
        "render-face", help="the paper's face figures of a synthesis (Mitsuba 3)",
        description="Render the scan's mesh with a synthesis output's 16K normals and specular "
                    "albedo (specular pass) and the scan's diffuse albedo on its 4K mesostructure "
                    "normals (diffuse pass), lit by a flash beside the camera: Figs. 8, 9, 10 and 12 "
                    "of Graham et al. 2013, each an EXR and a PNG (services/render/face.py).")
    f.add_argument("mesh", metavar="MESH", help="the scan's mesh (GLB, glTF or OBJ with UVs)")
    f.add_argument("--synthesis", required=True, metavar="DIR",
                   help="synthesis output folder (normals.exr, specular_albedo.exr, displacement.exr)")
    f.add_argument("--meso", required=True, metavar="MESO.exr", help="the scan's mesostructure (um, with its pitch)")
    f.add_argument("--compare", metavar="DIR", help="an alpha 1.0 synthesis output folder (Fig. 9)")
    f.add_argument("--alpha", type=float, default=None, help="this synthesis' alpha (Fig. 9's label)")
    f.add_argument("--diffuse-albedo", metavar="D.exr", help="the scan's diffuse albedo (linear; default 0.5 grey)")
    f.add_argument("--brdf", metavar="brdf.json", help="lobes outside the regions (default: the paper's forehead)")
    f.add_argument("--region-mask", metavar="M.png", help="region label map (SPEC section 3)")
    f.add_argument("--region-brdf", action="append", type=_region_brdf, default=[], metavar="LABEL=brdf.json",
                   help="lobes for one region label (repeatable; needs --region-mask)")
    f.add_argument("--uv-origin", choices=("bottom", "top"), default="bottom",
                   help="which row of the maps holds t = 0 (services.scan_mesh; the Lee Perry-Smith maps: top)")
    f.add_argument("--front", default=None, metavar="VIEW",
                   help="the face's front in the mesh's axes, <towards the camera>/<image up> "
                   "(--front=-y/+z for a z-up mesh facing -y, with the = as the value starts "
                   "with a minus; default +z/+y, glTF's); a scan import's report gives it as "
                   "front")
    f.add_argument("--meshes", type=mesh_names, default=None, metavar="NAME[,NAME...]",
                   help="the meshes the maps belong to (as scan import --meshes; its report gives "
                   "them as meshes); default every mesh of the file's one texture space")
    f.add_argument("--figures", nargs="+", default=None, metavar="FIG",
                   help="some of fig08_meso_vs_synthesized fig09_alpha fig10_brdf_scales fig12_face")
    f.add_argument("--width", type=int, default=1024, help="pixels per panel side (default 1024)")
    f.add_argument("--spp", type=int, default=16, help="samples per pixel (default 16)")
    f.add_argument("--diffuse-spp", type=int, default=None, help="samples per pixel of the diffuse pass")
    f.add_argument("--variant", choices=("auto", "scalar_rgb", "llvm_ad_rgb"), default="auto",
                   help="Mitsuba variant (auto: llvm_ad_rgb for maps up to 8192^2 where an LLVM 16+ "
                   "compiles the BSDF, else scalar_rgb; docs/render.md)")
    f.add_argument("--out", required=True, metavar="DIR", help="output folder")
    f.add_argument("--json", action="store_true", help="print the summary as JSON")
    f.add_argument("--quiet", action="store_true", help="no progress bar")
    f.set_defaults(func=run_face)


def run_face(args: argparse.Namespace) -> int:
    from services.brdf import load_brdf
    from services.imageio import read_image, read_mask_png
    from services.render.face import FIGURES, face_figures
    from services.scan_mesh import load_mesh

    synth_dir = Path(args.synthesis)
    synthesis = {k: synth_dir / f"{k}.exr" for k in ("normals", "specular_albedo", "displacement")}
    for p in synthesis.values():
        if not p.is_file():
            raise CliError(f"--synthesis: {p}: no such file")
    compare = None
    if args.compare:
        compare = {k: Path(args.compare) / f"{k}.exr" for k in ("normals", "specular_albedo")}
        for p in compare.values():
            if not p.is_file():
                raise CliError(f"--compare: {p}: no such file")
    for name in ("mesh", "meso", "diffuse_albedo", "region_mask", "brdf"):
        path = getattr(args, name)
        if path is not None and not Path(path).is_file():
            raise CliError(f"{name.replace('_', ' ')}: {path}: no such file")
    if args.region_brdf and not args.region_mask:
        raise CliError("--region-brdf needs --region-mask")
    if args.figures and set(args.figures) - set(FIGURES):
        raise CliError(f"--figures: unknown {sorted(set(args.figures) - set(FIGURES))}; known {list(FIGURES)}")
    diffuse = read_image(args.diffuse_albedo).pixels if args.diffuse_albedo else 0.5
    t0 = time.perf_counter()
    with cli_bar("render-face", disable=args.quiet) as bar:
        try:
            mesh = load_mesh(args.mesh, meshes=args.meshes) if args.meshes else args.mesh
            r = face_figures(
                mesh, args.out, synthesis=synthesis, meso_displacement=args.meso, compare=compare,
                alpha=args.alpha, diffuse_albedo=diffuse, brdf=load_brdf(args.brdf) if args.brdf else None,
                region_mask=read_mask_png(args.region_mask) if args.region_mask else None,
                region_brdfs={label: load_brdf(p) for label, p in args.region_brdf} or None,
                uv_origin=args.uv_origin, front=args.front, figures=tuple(args.figures or FIGURES),
                width=args.width,
                spp=args.spp, diffuse_spp=args.diffuse_spp, variant=args.variant,
                workdir=Path(args.out) / ".textures",
                progress=bar)
        except ValueError as exc:
            raise CliError(str(exc)) from None
    r["elapsed_s"] = round(time.perf_counter() - t0, 1)
    if args.json:
        print(json.dumps(r, indent=2))
    else:
        for stem, fig in r["figures"].items():
            print(f"{stem}: {fig['png']}")
        for stem, why in r["skipped"].items():
            print(f"{stem}: skipped ({why})")
    import shutil

    shutil.rmtree(Path(args.out) / ".textures", ignore_errors=True)
    return 0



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
