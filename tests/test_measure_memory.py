"""Measurement memory that grows with the block, not the frame (issue 13): frames are decoded,
checked and normalized in row blocks (``services.session._read_frame`` through
``services.imageio.RowReader``), the grey images are made block by block; the values are
those of the whole-frame expressions, and the memory beyond the output array does not grow
with the frame (peaks measured in a fresh process, ``run_measuring_peak``)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import OpenImageIO as oiio
import pytest

from services.errors import InvalidInput
from services.imageio import RowReader, read_image
from services.measure.images import grey
from services.session import Frame, Session
from tests.conftest import run_measuring_peak


def _write_exr(path: Path, pixels: np.ndarray, *, tile: int = 0) -> Path:
    spec = oiio.ImageSpec(pixels.shape[1], pixels.shape[0], pixels.shape[2], "float")
    spec.attribute("compression", "zip")
    if tile:
        spec.tile_width = spec.tile_height = tile
    out = oiio.ImageOutput.create(str(path))
    assert out.open(str(path), spec)
    assert out.write_image(np.ascontiguousarray(pixels))
    out.close()
    return path


def _session(root: Path, w: int, h: int, *, black=0.0, white=1.0, channels=0) -> Session:
    return Session(root=root, manifest={}, rig_kind="dome12", rig_id="t", lights=[], pixel_size_um=7.0, width=w,
                   height=h, black_level=black, white_level=white, view=(0.0, 0.0, 1.0), frames=[],
                   channels=channels)


def _frame(path: Path, exposure: float = 1.0) -> Frame:
    return Frame(path.name, path, "full_on", "parallel", None, exposure)


@pytest.mark.parametrize("tile", [0, 32])
def test_row_reader_gives_the_whole_image_in_blocks(tmp_path, tile):
    px = np.random.default_rng(0).random((150, 77, 3), dtype=np.float32)
    path = _write_exr(tmp_path / "f.exr", px, tile=tile)
    with RowReader(path) as r:
        assert (r.width, r.height, r.nchannels) == (77, 150, 3)
        blocks = list(r.blocks(40))
    assert [y0 for y0, _ in blocks] == list(range(0, 150, 64 if tile else 40))  # whole tile rows
    np.testing.assert_array_equal(np.concatenate([b for _, b in blocks]), read_image(path).pixels)


def test_a_frame_read_in_blocks_has_the_whole_frame_values_and_checks(tmp_path):
    rng = np.random.default_rng(1)
    raw = rng.uniform(100.0, 16000.0, (131, 90, 4)).astype(np.float32)  # alpha is dropped
    raw[5, 7, 1] = raw[100, 3, 0] = 16383.0  # clipped
    path = _write_exr(tmp_path / "g.exr", raw)
    sess = _session(tmp_path, 90, 131, black=64.0, white=16383.0)
    sess.gain = np.array([0.5, 2.0, 1.25])
    out = sess.pixels(_frame(path, exposure=0.04))
    whole = read_image(path).pixels[:, :, :3]
    norm = (whole - np.float32(64.0)) / np.float32(16383.0 - 64.0)
    expect = (norm / np.float32(0.04)).astype(np.float32) * (1.0 / np.array([0.5, 2.0, 1.25])).astype(np.float32)
    np.testing.assert_array_equal(out, expect)
    clipped = np.zeros((131, 90), bool)
    clipped[5, 7] = clipped[100, 3] = True
    np.testing.assert_array_equal(sess.saturated["g.exr"], clipped)
    assert sess.channels == 3


def test_a_frame_read_in_blocks_is_refused_as_a_whole_frame_read_is(tmp_path):
    px = np.full((130, 40, 3), 0.5, np.float32)
    px[3, 4, 0] = px[129, 39, 2] = np.nan
    with pytest.raises(InvalidInput, match=r"nan\.exr: contains 2 NaN or Inf values"):
        _session(tmp_path, 40, 130).pixels(_frame(_write_exr(tmp_path / "nan.exr", px)))
    dark = np.zeros((130, 40, 3), np.float32)
    dark[:5] = 0.5  # 3.8 % bright: above the 99.5th percentile's 0.5 %
    _session(tmp_path, 40, 130).pixels(_frame(_write_exr(tmp_path / "ok.exr", dark)))
    dark[:] = 0.0
    dark[0, :10] = 0.5  # 0.2 % bright: the exact percentile, 0
    with pytest.raises(InvalidInput, match=r"black\.exr: black frame: its 99\.5th percentile is 0"):
        _session(tmp_path, 40, 130).pixels(_frame(_write_exr(tmp_path / "black.exr", dark), exposure=0.5))
    sat = np.full((130, 40, 3), 0.5, np.float32)
    sat[:20, :, 1] = 1.0
    with pytest.raises(InvalidInput, match=r"sat\.exr: saturated: 15\.4% of pixels"):
        _session(tmp_path, 40, 130).pixels(_frame(_write_exr(tmp_path / "sat.exr", sat)))
    with pytest.raises(InvalidInput, match=r"is 40x130, the manifest.s camera is 40x131"):
        _session(tmp_path, 40, 131).pixels(_frame(tmp_path / "ok.exr"))


def test_grey_in_blocks_equals_the_whole_image_expression():
    rng = np.random.default_rng(2)
    a, b = rng.random((301, 83, 3), dtype=np.float32), rng.random((301, 83, 3), dtype=np.float32)
    w = np.array([0.2, 0.5, 0.3])
    np.testing.assert_array_equal(grey(a, w, b), ((a - b) @ w.astype(np.float32)).astype(np.float32))
    np.testing.assert_array_equal(grey(a, w), (a @ w.astype(np.float32)).astype(np.float32))
    np.testing.assert_array_equal(grey(a[..., 0], w, b[..., 0]), a[..., 0] - b[..., 0])


_READ = """
import sys
from pathlib import Path
import numpy as np
from tests.test_measure_memory import _frame, _session, _write_exr
h, w, kind = int(sys.argv[1]), int(sys.argv[2]), sys.argv[3]
root = Path(sys.argv[4])
px = np.random.default_rng(0).uniform(0.1, 0.9, (h, w, 3)).astype(np.float32)
if kind == "read":
    path = _write_exr(root / f"m{h}.exr", px)
del px
if kind == "grey":
    from services.measure.images import grey
    a = np.random.default_rng(0).random((h, w, 3), dtype=np.float32)
    b = a * np.float32(0.5)
def rss():
    return int(next(ln for ln in open('/proc/self/status') if ln.startswith('VmRSS:')).split()[1]) // 1024
base = rss()
open('/proc/self/clear_refs', 'w').write('5')  # VmHWM from here
out = _session(root, w, h).pixels(_frame(path)) if kind == "read" else grey(a, np.array([0.3, 0.4, 0.3]), b)
print('BASE_MIB', base, 'OUT_MIB', out.nbytes // 2**20)
"""


def _overhead(tmp_path, h: int, w: int, kind: str) -> int:
    """MiB the operation's peak exceeds the memory before it plus its output array."""
    out, peak = run_measuring_peak(_READ, str(h), str(w), kind, str(tmp_path))
    line = next(ln for ln in out.splitlines() if ln.startswith("BASE_MIB")).split()
    return peak - int(line[1]) - int(line[3])


@pytest.mark.parametrize("kind", ["read", "grey"])
def test_memory_beyond_the_output_grows_with_the_block_not_the_frame(tmp_path, kind):
    # frames of 6 and 24 MiB (RGB float32): a whole-frame read held the decoded file, the
    # normalized copy and the output (about 3 frames), a whole-image grey difference the RGB
    # difference (3 greys); block by block the rest is a few blocks of 64 rows.
    small = _overhead(tmp_path, 256, 2048, kind)
    large = _overhead(tmp_path, 1024, 2048, kind)
    out_large = 1024 * 2048 * (12 if kind == "read" else 4) // 2**20
    assert large <= small + 3, (small, large)  # the frame grew 4 x, what is beyond the output did not
    assert large < 0.25 * out_large + 6, (large, out_large)


_INTEGRABLE = """
import numpy as np
from services.photometry import integrable_normals, normalize
n = normalize(np.random.default_rng(0).normal(size=(512, 1024, 3)) * [0.3, 0.3, 0] + [0, 0, 1]).astype(np.float32)
base = int(next(ln for ln in open('/proc/self/status') if ln.startswith('VmRSS:')).split()[1]) // 1024
open('/proc/self/clear_refs', 'w').write('5')
out = integrable_normals(n)
print('BASE_MIB', base)
"""


def test_the_integrable_projection_holds_a_few_full_frame_arrays():
    # before: a dozen float64 frames at once (182 bytes per pixel here, 322 MiB over
    # 1715 x 1145); now a few (68 bytes per pixel here with the FFT's buffers and the output,
    # 68 MiB over 1715 x 1145)
    out, peak = run_measuring_peak(_INTEGRABLE)
    base = int(next(ln for ln in out.splitlines() if ln.startswith("BASE_MIB")).split()[1])
    assert (peak - base) * 2**20 / (512 * 1024) < 100, peak - base


def test_moved_frames_keep_one_copy_with_the_same_aligned_pixels(tmp_path):
    from services import simulate, skin
    from services.measure.plan import plan_measurement
    from services.measure.registration import register_frames
    from services.session import load_session

    h = skin.generate_skin(96, region="forehead", seed=4)
    s = simulate.simulate_session(h, rig="dome12", out_dir=tmp_path / "s", noise="none", seed=4,
                                  motion_px=1.5).parent
    runs = {}
    for keep in (True, False):
        sess = load_session(s)
        plan = plan_measurement(sess, sc_constant="model", compensate_motion=True, brdf_iterations=1,
                                integrable=True, eta=1.33, single_scatter_sigma_px=24.0)
        frames = {f.file: sess.pixels(f) for f in sess.frames}
        aligned, regs = register_frames(sess, frames, plan, None, keep_captured=keep)
        runs[keep] = (sess, frames, aligned, regs)
    sess, frames, aligned, regs = runs[False]
    moved = {k for k, r in regs.items() if r.status == "applied"}
    assert len(moved) >= 8, {k: r.status for k, r in regs.items()}
    assert set(frames) == set(aligned) - moved and not moved & set(sess._cache)
    assert all(aligned[k] is frames[k] for k in frames)  # not moved: the captured frame itself
    for k in aligned:
        np.testing.assert_array_equal(aligned[k], runs[True][2][k])
    assert set(runs[True][1]) == set(aligned)
