"""``microgeo scan import MESH --normals MAP --normal-space world|tangent ... --out DIR``.

A scan as it arrives (mesh with UVs + maps) into microgeo's maps (Graham et al. 2013,
section 4; ``services.scan_mesh.import_scan``): tangent-space normals, the displacement
integrated from them or the given one compared with them, the reconstructed mesostructure of a
quantized displacement, albedos as scene-linear EXR, and ``report.json``. With a diffuse albedo
and no ``--mask``, the region mask is found from facial landmarks (``services.landmarks``);
either way ``region_overlay.png`` shows it over the albedo for review.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path


def mesh_names(text: str) -> list[str]:
    """``--meshes`` (``scan import``, ``render-face``): ``scan_mesh.parse_mesh_names``."""
    from services.scan_mesh import parse_mesh_names

    try:
        return parse_mesh_names(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("scan", help="facial scans: import a mesh with its maps")
    ssub = p.add_subparsers(dest="scan_command", metavar="SCAN_COMMAND")
    i = ssub.add_parser(
        "import",
        help="import a scan from a mesh (GLB/OBJ with UVs) and its normal map",
        description="Convert a scan's normal map to tangent space with the mesh's MikkTSpace "
        "frames (world-space input), integrate it into a displacement or compare it with the "
        "given displacement, reconstruct a quantized displacement's mesostructure, and write "
        "the maps and report.json to DIR (docs/scan-import.md).",
    )
    i.add_argument("mesh", metavar="MESH", help="GLB, glTF or OBJ mesh with texture coordinates")
    i.add_argument("--normals", required=True, metavar="MAP", help="normal map")
    i.add_argument("--normal-space", required=True, choices=("world", "tangent"),
                   help="space of the normal map's vectors")
    i.add_argument("--displacement", metavar="MAP", help="displacement map (optional)")
    i.add_argument("--diffuse", metavar="MAP", help="diffuse albedo map (optional)")
    i.add_argument("--specular", metavar="MAP", help="specular albedo map (optional)")
    i.add_argument("--mask", metavar="PNG", help="region mask (8-bit labels 0..6, SPEC section 3) "
                   "at the displacement's size; default: found from facial landmarks on the "
                   "mesh rendered with --diffuse")
    i.add_argument("--no-region-mask", action="store_true",
                   help="make no region mask (no landmark search)")
    i.add_argument("--normal-green", choices=("auto", "opengl", "directx"), default="auto",
                   help="a tangent-space map's green channel: opengl (MikkTSpace's +y), directx "
                   "(flipped) or auto (the one whose slopes integrate; default)")
    i.add_argument("--meshes", type=mesh_names, default=None, metavar="NAME[,NAME...]",
                   help="the meshes the maps belong to (glTF mesh or node names, OBJ objects or "
                   "groups); default every mesh of the file's one texture space")
    i.add_argument("--uv-origin", choices=("bottom", "top"), default="bottom",
                   help="top: the maps are flipped against the mesh format's texture convention "
                   "(the Lee Perry-Smith files); default bottom")
    i.add_argument("--unit-um", type=float, default=1e6,
                   help="micrometres per mesh unit (default 1e6: glTF's metre)")
    i.add_argument("--height-scale-um", type=float, default=None,
                   help="micrometres per level of an integer displacement file (default: fitted "
                   "to the integrated normals)")
    i.add_argument("--displacement-mid", type=float, default=None,
                   help="the displacement file's zero level (default 128 for 8-bit, 0 for float)")
    i.add_argument("--no-reconstruct", action="store_true",
                   help="keep a quantized displacement as it is (no fusion with the normals)")
    i.add_argument("--crossover-px", type=float, default=48.0,
                   help="wavelength (displacement pixels) where the reconstruction switches from "
                   "the displacement to the normals (default 48)")
    i.add_argument("--attribution", default=None,
                   help="attribution kept in every output (default: the Lee Perry-Smith line for "
                   "its mesh)")
    i.add_argument("--front", default=None, metavar="VIEW",
                   help="the face's front in the mesh's axes, <towards the camera>/<image up> "
                   "(--front=-y/+z for a z-up mesh facing -y); the landmarks start from it and "
                   "render-face takes it from the report; default: found with the landmarks "
                   "(a given mask: +z/+y, glTF's)")
    i.add_argument("--out", required=True, metavar="DIR", help="output folder")
    i.add_argument("--json", action="store_true", help="print the report as JSON on stdout")
    i.set_defaults(func=run_import)
    p.set_defaults(func=lambda args: (p.print_help(), 2)[1])


def run_import(args: argparse.Namespace) -> int:
    import numpy as np

    from services.files import atomic_write_json, sha256_file
    from services.imageio import srgb_decode, write_exr, write_mask_png
    from services.metrics._common import _json
    from services.scan_mesh import import_report, import_scan

    out = Path(args.out)
    if args.front is not None:
        from services.landmarks import view_basis

        try:
            view_basis(args.front)
        except ValueError as exc:
            raise ValueError(f"--front: {exc}") from None
    for name in ("mesh", "normals", "displacement", "diffuse", "specular", "mask"):
        v = getattr(args, name)
        if v is not None and not Path(v).is_file():
            raise ValueError(f"{v}: no such file")
    r = import_scan(
        args.mesh,
        args.normals,
        normal_space=args.normal_space,
        displacement_path=args.displacement,
        diffuse_path=args.diffuse,
        specular_path=args.specular,
        uv_origin=args.uv_origin,
        normal_green=args.normal_green,
        meshes=args.meshes,
        unit_um=args.unit_um,
        displacement_scale_um=args.height_scale_um,
        displacement_mid=args.displacement_mid,
        reconstruct=not args.no_reconstruct,
        crossover_px=args.crossover_px,
    )
    attribution = args.attribution
    if attribution is None:
        from services import scan as lps

        if Path(args.mesh).name == lps.MESH_FILE:
            attribution = lps.ATTRIBUTION
    extra = {"microgeo:attribution": attribution} if attribution else None
    out.mkdir(parents=True, exist_ok=True)
    inputs = {
        k: f"{Path(getattr(args, k)).name} sha256:{sha256_file(getattr(args, k))}"
        for k in ("mesh", "normals", "displacement", "diffuse", "specular")
        if getattr(args, k) is not None
    }
    source = "microgeo scan import; " + "; ".join(f"{k}={v}" for k, v in inputs.items())
    files = {}
    pitch, dpitch = r["pixel_size_um"], r["displacement_pixel_size_um"]
    files["normals"] = write_exr(out / "normals.exr", r["tangent_normals"], kind="normal",
                                 pixel_size_um=pitch, source=source, extra=extra)
    files["integrated_displacement"] = write_exr(
        out / "integrated_displacement.exr", r["integrated_um"], kind="displacement",
        pixel_size_um=pitch, units="um", source=source, extra=extra)
    files["displacement"] = write_exr(out / "displacement.exr", r["mesostructure_um"],
                                      kind="displacement", pixel_size_um=dpitch, units="um",
                                      source=source, extra=extra)
    files["mask"] = write_mask_png(out / "uv_mask.png", r["mask"].astype(np.uint8) * 255)
    for key, kind in (("diffuse", "diffuse_albedo"), ("specular", "specular_albedo")):
        if r[key] is not None:
            px = r[key]
            hdr = r["headers"][key]
            if hdr["integer"]:  # 8/16-bit albedo files are sRGB-encoded colour
                px = srgb_decode(px / np.float32(2 ** hdr["bits"] - 1))
            w = r["headers"][key]["width"]
            files[key] = write_exr(out / f"{kind}.exr", px, kind=kind, half=True,
                                   pixel_size_um=pitch * r["headers"]["normals"]["width"] / w,
                                   source=source, extra=extra)
    report = {
        "inputs": inputs,
        "attribution": attribution,
        **import_report(r),
        "region_mask": _region_mask(args, r, out, files),
    }
    from services.landmarks import scan_front

    report.update(scan_front(args.front, report["region_mask"]))
    report["files"] = {k: str(Path(v).name) for k, v in files.items()}
    if "region_mask" in files:  # the texels' shape per region, for synthesize --texel-aspect
        from services.imageio import read_mask_png
        from services.scan_mesh import region_texel_aspect

        report["texel_aspect"] = region_texel_aspect(r["frames"], read_mask_png(files["region_mask"]))
    atomic_write_json(out / "report.json", _json(report))
    if args.json:
        print(json.dumps(_json(report), indent=2))
    else:
        print(f"wrote {out}", file=sys.stderr)
        if report.get("texel_aspect"):
            print("texel aspect (synthesize --texel-aspect): " + " ".join(
                f"{k}={v:g}" for k, v in report["texel_aspect"].items()), file=sys.stderr)
    return 0


def _region_mask(args: argparse.Namespace, r: dict, out: Path, files: dict) -> dict | None:
    """``region_mask.png`` (the given mask, checked, or one found from landmarks), the review
    previews beside it, and what the report says of it (None: no mask made)."""
    import numpy as np

    from services import landmarks
    from services.imageio import read_mask_png, srgb_decode, write_mask_png, write_png
    from services.scan_mesh import load_mesh

    if args.no_region_mask and args.mask is None:
        return None
    shape = r["mesostructure_um"].shape
    albedo = None
    if r["diffuse"] is not None:
        hdr = r["headers"]["diffuse"]
        albedo = r["diffuse"]
        if hdr["integer"]:
            albedo = srgb_decode(albedo / np.float32(2 ** hdr["bits"] - 1))
    if args.mask is not None:
        labels = read_mask_png(args.mask)
        if labels.shape != shape or labels.max() > len(landmarks.REGIONS):
            raise ValueError(f"--mask {args.mask}: {labels.shape[1]}x{labels.shape[0]} with "
                             f"labels up to {labels.max()}; expected {shape[1]}x{shape[0]}, "
                             f"labels 0..{len(landmarks.REGIONS)}")
        info: dict = {"method": "given", "file": Path(args.mask).name}
        if albedo is not None and args.front is None:  # the face renders' front
            info.update(landmarks.given_mask_front(load_mesh(args.mesh, meshes=args.meshes),
                                                   albedo, uv_origin=args.uv_origin))
    elif albedo is None:
        return None
    else:
        mesh = load_mesh(args.mesh, meshes=args.meshes)
        labels, info, render, lm = landmarks.landmark_region_mask(
            mesh, albedo, shape, uv_origin=args.uv_origin, view=args.front or "auto")
        files["landmarks"] = write_png(out / "landmarks.png", landmarks.landmark_view(render, lm))
    files["region_mask"] = write_mask_png(out / "region_mask.png", labels)
    if albedo is not None:
        files["region_overlay"] = write_png(out / "region_overlay.png",
                                            landmarks.overlay(albedo, labels))
    return info
