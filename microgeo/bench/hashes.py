"""Pixel hashes of small deterministic runs, to check that a refactoring changed no output.

``python -m microgeo.bench.hashes > before.json``, change the code, run it again and ``diff``
the two: a face synthesis (two regions and a borrowed one, 4x), a simulated dome12 session
(every frame), its measurement (every map, ``brdf.json``), a render (NumPy and OpenCL) and an
integration. Pixels are hashed rather than files, so metadata may change. About 30 s on 2 cores.
"""

from __future__ import annotations

import hashlib
import json
import tempfile
from pathlib import Path

import cv2
import numpy as np

from services import imageio, render, simulate
from services.exr_tiles import read_region
from services.integrate import integrate_normals
from services.measure import process_session
from services.mesostructure import generate_face_mesostructure
from services.skin import generate_skin
from services.synthesis import face


def _h(a: np.ndarray) -> str:
    a = np.ascontiguousarray(a)
    return hashlib.sha256(a.tobytes() + str(a.dtype).encode() + str(a.shape).encode()).hexdigest()[:16]


def _synthesis(d: Path, out: dict) -> None:
    disp, _ = generate_face_mesostructure((64, 64), pixel_size_um=60.0, seed=1)
    meso = imageio.write_exr(d / "meso.exr", disp, kind="displacement", pixel_size_um=60.0, units="um")
    mask = np.zeros((64, 64), np.uint8)
    mask[6:28, 8:56] = 1
    mask[36:60, 6:30] = 4
    mask[30:34, 40:50] = 6
    mask_png = imageio.write_mask_png(d / "mask.png", mask)
    ex = generate_skin((320, 448), region="forehead", pixel_size_um=7.0, seed=2)
    exdir = d / "exf"
    imageio.write_exr(exdir / "displacement.exr", ex, kind="displacement", pixel_size_um=7.0, units="um")
    spec = (0.06 + 0.01 * np.tanh(ex / ex.std())).astype(np.float32)
    imageio.write_exr(exdir / "specular_albedo.exr", spec, kind="specular_albedo", pixel_size_um=7.0)
    cheek = generate_skin((320, 448), region="cheek", pixel_size_um=7.0, seed=3)
    cheek_exr = imageio.write_exr(d / "cheek.exr", cheek, kind="displacement", pixel_size_um=7.0)
    face.synthesize_face(meso, mask_png, {"forehead": exdir, "cheeks": cheek_exr}, out_dir=d / "out", tile=128)
    for name in ("displacement", "normals", "specular_albedo", "source_map"):
        out[f"synthesis/{name}"] = _h(imageio.read_image(d / "out" / f"{name}.exr").pixels)
    regions = json.loads((d / "out" / "report.json").read_text()).get("regions")
    out["synthesis/report.regions"] = hashlib.sha256(json.dumps(regions, sort_keys=True).encode()).hexdigest()[:16]


def _measurement(d: Path, out: dict) -> np.ndarray:
    h = generate_skin(64, region="forehead", seed=3)
    cav = np.clip((cv2.GaussianBlur(h, (0, 0), 50.0 / 7.0) - h) / 3.0, 0.0, 1.0)
    albedos = {
        "specular_albedo": (0.9 * (1 - 0.45 * cav)).astype(np.float32),
        "diffuse_albedo": (np.array([0.6, 0.42, 0.33], np.float32) * (1 - 0.12 * cav)[..., None]),
        "single_scatter_albedo": 0.03,
    }
    simulate.simulate_session(h, rig="dome12", out_dir=d / "sess", noise="realistic", seed=3, **albedos)
    for f in sorted((d / "sess").glob("*.exr")):
        out[f"simulate/{f.name}"] = _h(imageio.read_image(f).pixels)
    process_session(d / "sess", d / "ex", brdf_iterations=1)
    for f in sorted((d / "ex").glob("*.exr")):
        out[f"measure/{f.name}"] = _h(read_region(f, 0, 64, 0, 64))
    out["measure/brdf.json"] = hashlib.sha256((d / "ex" / "brdf.json").read_bytes()).hexdigest()[:16]
    return h


def main() -> dict:
    out: dict = {}
    with tempfile.TemporaryDirectory(prefix="microgeo-hashes-") as tmp:
        d = Path(tmp)
        _synthesis(d, out)
        h = _measurement(d, out)
        brdf = d / "ex" / "brdf.json"
        out["render/numpy"] = _h(render.render(h, pixel_size_um=7.0, brdf=brdf, backend="numpy"))
        try:
            out["render/opencl"] = _h(render.render(h, pixel_size_um=7.0, brdf=brdf, backend="opencl"))
        except Exception as exc:  # noqa: BLE001 - no OpenCL device: say so in the hashes
            out["render/opencl"] = f"error {exc}"
        n = render.normals_from_displacement(h.astype(np.float32), pixel_size_um=7.0)
        out["integrate/normals"] = _h(integrate_normals(n, pixel_size_um=7.0))
    return out


if __name__ == "__main__":
    print(json.dumps(main(), indent=1, sort_keys=True))
