"""A frame bigger than the manifest's camera is refused from its header, before its pixels
are decoded (issue 12): a small zip-compressed EXR of 12000^2 costs no memory."""

from __future__ import annotations

import json

import numpy as np

from services import simulate, skin
from services.files import sha256_file
from tests.conftest import run_measuring_peak

_CHECK = """
import sys
from services.errors import InvalidInput
from services.session import load_session
try:
    load_session(sys.argv[1])
except InvalidInput as exc:
    print("REFUSED", exc)
"""


def _write_big_exr(path, side: int) -> None:
    """A constant one-channel half EXR of ``side``^2, written in row blocks (tiny with zip)."""
    import OpenImageIO as oiio

    spec = oiio.ImageSpec(side, side, 1, oiio.HALF)
    spec.attribute("compression", "zip")
    out = oiio.ImageOutput.create(str(path))
    assert out.open(str(path), spec)
    block = np.full((1000, side, 1), 0.25, np.float16)
    for y in range(0, side, 1000):
        assert out.write_scanlines(y, min(y + 1000, side), 0, block[: min(1000, side - y)])
    out.close()


def test_a_frame_above_the_camera_size_is_refused_undecoded(tmp_path):
    h = skin.generate_skin(32, region="forehead", seed=1)
    session = tmp_path / "session"
    simulate.simulate_session(h, rig="dome12", out_dir=session, noise="none", seed=1)
    name = "point_par.exr"
    _write_big_exr(session / name, 12000)
    assert (session / name).stat().st_size < 5 << 20  # ~ 0.6 GB once decoded as float
    data = json.loads((session / "session.json").read_text())
    for f in data["frames"]:
        if f["file"] == name:
            f["sha256"] = sha256_file(session / name)
    (session / "session.json").write_text(json.dumps(data))

    out, peak_mib = run_measuring_peak(_CHECK, str(session))
    refused = next(ln for ln in out.splitlines() if ln.startswith("REFUSED"))
    assert name in refused and "12000 x 12000" in refused and "camera is 32x32" in refused, refused
    assert peak_mib < 450, f"peak RSS {peak_mib} MiB: the frame was decoded"
