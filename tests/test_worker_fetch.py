"""What a tile's machine fetches of the scan (``workers.jobs_synthesis._whole_instead``): the
rows its tile reads while the rows it holds stay under the whole file, then the whole file."""

from __future__ import annotations

import numpy as np

from workers.jobs_synthesis import _whole_instead


def test_rows_alone_until_they_would_outweigh_the_whole_scan(tmp_path):
    plan = {"meso_shape": [1000, 100]}  # float32: 400 kB whole
    want = {"meso.rows-500-800.npy": ("meso.npy", 500, 800)}  # 120 kB of rows
    assert _whole_instead(tmp_path, plan, {}) == {}
    assert _whole_instead(tmp_path, plan, want) == {}  # a machine's first tile: its rows
    for r0 in (0, 300):
        np.save(tmp_path / f"meso.rows-{r0}-{r0 + 300}.npy", np.zeros((300, 100), np.float32))
    assert _whole_instead(tmp_path, plan, want) == {}  # 240 kB held + 120 kB <= 400 kB
    np.save(tmp_path / "meso.rows-600-700.npy", np.zeros((100, 100), np.float32))
    # 280 kB held + 120 kB > 400 kB: the whole file once, instead of more rows.
    assert _whole_instead(tmp_path, plan, want) == {"meso.rows-500-800.npy": "meso.npy"}
    np.save(tmp_path / "meso.rows-500-800.npy", np.zeros((300, 100), np.float32))
    assert _whole_instead(tmp_path, plan, want) == {}  # already here: nothing to fetch
