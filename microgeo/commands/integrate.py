"""``microgeo integrate NORMALS.exr --out DISP.exr [--mask M.png]`` (SPEC section 7).

Integrates a normal map into a displacement map (float32 micrometres, kind ``displacement``,
the input's pixel pitch), streaming both files so that a 16K map fits in bounded memory.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "integrate",
        help="integrate a normal map into a displacement map",
        description="Integrate a normal map (kind normal, with its pixel pitch) into a displacement "
        "map: float32 micrometres, kind displacement, the input's pitch, tiled above 4K. Both files "
        "are streamed in windows, so a 16K map fits in bounded memory (docs/integration.md).",
    )
    p.add_argument("normals", metavar="NORMALS.exr", help="normal map (kind normal, R,G,B = x,y,z, with pitch)")
    p.add_argument("--out", required=True, metavar="DISP.exr", help="displacement map to write")
    p.add_argument("--mask", default=None, metavar="M.png",
                   help="8-bit mask or region label PNG: integrate where nonzero (0 elsewhere)")
    p.add_argument("--tile", type=int, default=2048,
                   help="solve window side in pixels; memory grows as its square (default 2048)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=run)



def run(args: argparse.Namespace) -> int:
    from microgeo.progress import cli_bar
    from services.files import sha256_file
    from services.integrate import integrate_file

    normals, out = Path(args.normals), Path(args.out)
    if not normals.is_file():
        raise ValueError(f"{normals}: no such file")
    if args.mask is not None and not Path(args.mask).is_file():
        raise ValueError(f"{args.mask}: no such file")
    if out.resolve() == normals.resolve():
        raise ValueError("--out must not be the input file")
    inputs = [f"normals={normals.name} sha256={sha256_file(normals)}"]
    if args.mask:
        inputs.append(f"mask={Path(args.mask).name} sha256={sha256_file(Path(args.mask))}")
    source = "microgeo integrate; " + "; ".join(inputs)
    with cli_bar("integrate", disable=args.quiet) as bar:
        integrate_file(normals, out, mask=args.mask, progress=bar, tile=args.tile, source=source)
    print(f"wrote {out}", file=sys.stderr)
    return 0
