"""Tiles of a large synthesis: the plan, the cross-fade, and seams that do not show."""

from __future__ import annotations

import numpy as np
import pytest

from services import exr_tiles
from services import synthesis as an
from services.skin import generate_skin
from services.synthesis import pyramid, tiles

B_PITCH, EX_PITCH = 60.0, 7.0


@pytest.mark.parametrize(
    "shape,tile,overlap", [((100, 150), 64, 0), ((192, 200), 64, 8), ((65, 64), 32, 16)]
)
def test_plan_tiles_cores_partition_the_image(shape, tile, overlap):
    cover = np.zeros(shape, int)
    for t in tiles.plan_tiles(shape, tile, overlap):
        y0, y1, x0, x1 = t.box
        cover[y0:y1, x0:x1] += 1
        o = t.outer
        assert o[0] <= y0 and o[1] >= y1 and o[2] <= x0 and o[3] >= x1
        assert o[0] >= 0 and o[2] >= 0 and o[1] <= shape[0] and o[3] <= shape[1]
    assert np.all(cover == 1)


def test_ramps_are_a_partition_of_unity():
    shape = (130, 170)
    total = np.zeros(shape, np.float32)
    for t in tiles.plan_tiles(shape, 48, 12):
        o = t.outer
        total[o[0] : o[1], o[2] : o[3]] += tiles.ramp(o, t.box, o)
    np.testing.assert_allclose(total, 1.0, atol=1e-6)


@pytest.fixture(scope="module")
def problem():
    ex = generate_skin((320, 448), region="forehead", pixel_size_um=EX_PITCH, seed=11)
    big = generate_skin((420, 420), region="forehead", pixel_size_um=EX_PITCH, seed=12)
    b = pyramid.resample(big, src_pitch=EX_PITCH, dst_pitch=B_PITCH, dst_box=(0, 48, 0, 48))
    pyr = an.prepare_exemplar(ex, EX_PITCH, b_pitch_um=B_PITCH, params=an.SynthesisParams())
    return b, pyr


def test_tiles_reproduce_one_solve_and_leave_no_seam(tmp_path, problem):
    b, pyr = problem
    out_shape = (b.shape[0] * 4, b.shape[1] * 4)
    box = (0, out_shape[0], 0, out_shape[1])
    gain = pyr.guide_gain(b)
    # One solve over everything (coarse levels, then the finest level, as the tiles do).
    coarse = tiles.solve_coarse(b, b.shape, pyr, box, out_shape, overlap=8, gain=gain)
    whole, origin = an.solve_levels(
        b,
        pyr,
        box,
        out_shape,
        first=pyr.plan.n_levels - 1,
        coarse=(coarse.coords, coarse.origin),
        gain=gain,
    )
    ref = an.output_band(whole, origin, box, pyr, out_shape)
    files = []
    inp = tiles.TileInputs(b, b.shape, pyr, coarse, out_shape)
    for t in tiles.plan_tiles(out_shape, 96, 8):
        files.append(tiles.save_tile(tmp_path / f"t{t.index}.npz", tiles.synthesize_tile(inp, t)))
    paths = tiles.stitch_tiles(
        files, tmp_path / "out", out_shape=out_shape, pixel_size_um=B_PITCH / 4, tile=64
    )
    got = exr_tiles.read_region(paths["displacement"], 0, out_shape[0], 0, out_shape[1])
    # The halo makes each tile's core exactly what the single solve gives.
    np.testing.assert_allclose(got, ref, atol=1e-4)
    # And so no step at the tile borders (rows/columns 96): gradients there as in the interior.
    gx = np.abs(np.diff(got, axis=1))
    gy = np.abs(np.diff(got, axis=0))
    border = np.r_[gx[:, 95], gy[95, :]].mean()
    interior = np.r_[gx.ravel(), gy.ravel()].mean()
    assert border < 1.5 * interior
    second = np.abs(np.diff(got, n=2, axis=1))
    assert second[:, 94:96].mean() < 1.5 * second.mean()


def test_blend_crossfades_disagreeing_tiles_without_a_step():
    # Two tiles that disagree by a constant: the blend ramps across the overlap.
    a = {
        "outer": np.array([0, 16, 0, 40]),
        "box": np.array([0, 16, 0, 24]),
        "band": np.zeros((16, 40), np.float32),
        "coords": np.zeros((16, 40, 2), np.int32),
    }
    b = {
        "outer": np.array([0, 16, 8, 64]),
        "box": np.array([0, 16, 24, 64]),
        "band": np.ones((16, 56), np.float32),
        "coords": np.ones((16, 56, 2), np.int32),
    }
    out = tiles.blend_items([a, b], (0, 16, 0, 64))
    row = out["band"][0]
    assert row[0] == 0 and row[-1] == 1
    assert np.max(np.diff(row)) <= 1.0 / 16 + 1e-6  # spread over the 16-pixel overlap
    assert np.all(out["covered"])


def test_tiles_reproduce_one_solve_with_the_guide_remapped(problem):
    # The default guide remapping (spectrum and histogram, ``GuideMap``) is fitted once per
    # region by ``solve_coarse`` and shared: each tile's core is still exactly the single solve.
    b, pyr = problem
    out_shape = (b.shape[0] * 4, b.shape[1] * 4)
    box = (0, out_shape[0], 0, out_shape[1])
    region = np.zeros(b.shape, bool)
    region[4:44, 6:40] = True
    coarse = tiles.solve_coarse(b, b.shape, pyr, box, out_shape, overlap=8, region_mask=region)
    assert coarse.guide is not None and coarse.guide.coef != (1.0, 0.0, 0.0)
    whole, origin = an.solve_levels(
        b,
        pyr,
        box,
        out_shape,
        first=pyr.plan.n_levels - 1,
        coarse=(coarse.coords, coarse.origin),
        guide=coarse.guide,
    )
    inp = tiles.TileInputs(b, b.shape, pyr, coarse, out_shape)
    for t in list(tiles.plan_tiles(out_shape, 96, 8))[:2]:
        res = tiles.synthesize_tile(inp, t)
        y0, y1, x0, x1 = t.box
        ref = an.output_band(whole, origin, t.box, pyr, out_shape)
        o = t.outer
        got = res["band"][y0 - o[0] : y1 - o[0], x0 - o[2] : x1 - o[2]]
        np.testing.assert_allclose(got, ref, atol=1e-5)


def test_coarse_solution_keeps_its_guide_map(tmp_path, problem):
    b, pyr = problem
    out_shape = (b.shape[0] * 4, b.shape[1] * 4)
    coarse = tiles.solve_coarse(b, b.shape, pyr, (0, 96, 0, 96), out_shape)
    back = tiles.CoarseSolution.load(coarse.save(tmp_path / "c.npz"))
    assert back.guide.coef == coarse.guide.coef and back.gain == coarse.gain
    np.testing.assert_array_equal(back.guide.qa, coarse.guide.qa)
    band = an.scan_band(b, B_PITCH, pyr.cutoff_um)
    np.testing.assert_array_equal(back.guide.apply(band), coarse.guide.apply(band))
    # A quantized scan's guide has a signal gain (session 18); it travels with the solution,
    # and one saved before it existed reads as 1.
    bq = (np.round(b / 3.0) * 3.0).astype(np.float32)
    cq = tiles.solve_coarse(bq, bq.shape, pyr, (0, 96, 0, 96), out_shape)
    assert cq.guide.signal_gain > 1.02
    path = cq.save(tmp_path / "q.npz")
    assert tiles.CoarseSolution.load(path).guide.signal_gain == cq.guide.signal_gain
    with np.load(path) as z:
        arrays = {k: z[k] for k in z.files if k != "guide_signal_gain"}
    np.savez(tmp_path / "old.npz", **arrays)
    assert tiles.CoarseSolution.load(tmp_path / "old.npz").guide.signal_gain == 1.0


def test_subband_gains_from_tile_sums_and_the_filtered_stitch_equal_one_solve(tmp_path, problem):
    # The sub-band variance matching (band_match="subbands") in tiles: the tiles' core sums give
    # the whole band's sub-band statistics, and the stitch filters the blended band over a
    # margin, so the stitched output is the filter of the single solve's band.
    import functools

    b, pyr = problem
    out_shape = (b.shape[0] * 4, b.shape[1] * 4)
    box = (0, out_shape[0], 0, out_shape[1])
    gain = pyr.guide_gain(b)
    coarse = tiles.solve_coarse(b, b.shape, pyr, box, out_shape, overlap=16, gain=gain)
    whole, origin = an.solve_levels(
        b,
        pyr,
        box,
        out_shape,
        first=pyr.plan.n_levels - 1,
        coarse=(coarse.coords, coarse.origin),
        gain=gain,
    )
    ref_band = an.output_band(whole, origin, box, pyr, out_shape)
    inp = tiles.TileInputs(b, b.shape, pyr, coarse, out_shape)
    files, sums = [], 0
    for t in tiles.plan_tiles(out_shape, 96, 16):
        res = tiles.synthesize_tile(inp, t)
        sums = sums + res["substats"]
        files.append(tiles.save_tile(tmp_path / f"t{t.index}.npz", res))
    np.testing.assert_allclose(sums, an.subband_stats(ref_band), rtol=1e-4, atol=1e-3)
    gains = an.subband_gains(sums, an.exemplar_subband_std(pyr), pyr.hp_std)
    assert len({round(g, 3) for g in gains}) > 1  # a frequency-dependent correction
    filt = functools.partial(an.apply_subband_gains, gains=gains)
    paths = tiles.stitch_tiles(
        files,
        tmp_path / "out",
        out_shape=out_shape,
        pixel_size_um=B_PITCH / 4,
        tile=64,
        band_filters={"0": filt},
    )
    got = exr_tiles.read_region(paths["displacement"], 0, out_shape[0], 0, out_shape[1])
    np.testing.assert_allclose(got, an.apply_subband_gains(ref_band, gains), atol=1e-4)
