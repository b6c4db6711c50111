"""Specular normals at realistic camera noise (issue 3, item 7): what the capture sequence and
its exposures buy on the dome12 rig. Simulated sessions through ``process_session``."""

from __future__ import annotations

import json

from services import photometry as P
from services import simulate, skin
from services.imageio import read_image


def test_dome12_complements_and_metered_exposure_meet_the_realistic_noise_goal(tmp_path):
    """dome12 at realistic single-shot noise (issue 3: at most 2 degrees): the default capture
    (complements, each condition metered) against the 10-frame, one-exposure capture."""
    from services.measure import process_session

    h = skin.generate_skin(64, region="forehead", seed=7)
    errs = {}
    for name, kw in (("default", {}), ("legacy", {"complements": False, "exposure": "shared"})):
        s = simulate.simulate_session(h, rig="dome12", out_dir=tmp_path / name, noise="realistic", seed=7,
                                      **kw).parent
        assert len(json.loads((s / "session.json").read_text())["frames"]) == (16 if name == "default" else 10)
        out = process_session(s, tmp_path / f"ex-{name}", brdf_iterations=1)
        assert out["session"]["complements"] is (name == "default")
        gt = read_image(s / "ground_truth" / "normals.exr").pixels
        errs[name] = float(P.angular_error_deg(read_image(tmp_path / f"ex-{name}" / "normals.exr").pixels, gt).mean())
    assert errs["default"] <= 2.0, errs
    assert errs["default"] <= 0.6 * errs["legacy"], errs
