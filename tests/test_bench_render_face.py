"""``microgeo bench render --face --quick``: the Lee Perry-Smith head rendered by Mitsuba 3 at
512^2 from the scan's own 4K maps, with the benchmark's sampling (16 samples on a 4 x 4 grid per
pixel) and the coupled diffuse pass, in a fresh process that reports its time and memory."""

from __future__ import annotations

import argparse

import numpy as np
import pytest

pytest.importorskip("mitsuba")

from services.render import llvm

AUTO = "llvm_ad_rgb" if llvm.usable()[0] else "scalar_rgb"  # what variant="auto" picks here


def test_quick_face_render_reports_its_sampling_coupling_and_cost(tmp_path):
    from microgeo.bench import render as bench
    from services import imageio, scan

    if scan.lps_data_dir() is None:
        pytest.skip("../shared/data/lee-perry-smith absent")
    args = argparse.Namespace(face=True, quick=True, face_maps=None, face_width=4096, face_spp=16,
                              face_spp_per_pass=16, face_diffuse_spp=1, out=str(tmp_path))
    r = bench.run(args)
    assert r["size"] == "512x512" and r["variant"] == AUTO
    assert (r["spp"], r["spp_per_pass"], r["sampler"]) == (16, 16, "stratified")
    assert r["diffuse_coupling"] is True
    assert r["process_s"] > 0 and 0.3 < r["peak_rss_gib"] < 6.0
    img = imageio.read_image(r["image"]).pixels
    assert img.shape[:2] == (512, 512)
    face = img[..., :3].mean(-1) > 0.02  # the head against the black background
    assert 0.2 < face.mean() < 0.8 and np.all(np.isfinite(img))
