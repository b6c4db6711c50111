"""The synthesis quality report (SPEC section 8) and its evaluation windows.

``quality_report`` runs named steps over one synthesized map: the mesostructure comparison on
the output's or the scan's grid (``_mesostructure_step``), the exemplar at the output pitch
(``_exemplar_at_output_pitch``), the output's microstructure band (``_output_band``), the
spectrum, band and slope measures (``_microstructure_step``), the ISO 25178-2 statistics of
both bands, the goals (issue 4: low-pass correlation >= 0.99, high-pass std ratio within
[0.9, 1.1], spectrum distance <= 0.10) and, with a source map, patch reuse.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import scipy.ndimage as ndi

from services.metrics._common import _json, _map, _mask, _pitch
from services.metrics.bands import highpass, lowpass, split_highpass
from services.metrics.mesostructure import mesostructure_preservation
from services.metrics.resample import _resample
from services.metrics.reuse import source_coverage, verbatim_copies
from services.metrics.spectra import spectrum_distance
from services.metrics.statistics import band_std_ratio, rms_slope, surface_stats

__all__ = ["GOALS", "inscribed_window", "quality_report"]

GOALS = {
    "lowpass_corr_min": 0.99,
    "hp_std_ratio_range": (0.9, 1.1),
    "spectrum_distance_max": 0.10,
}


def inscribed_window(mask: Any, *, label: int | None = None) -> tuple[int, int, int, int]:
    """The largest axis-aligned square inside a mask region: ``(row, col, height, width)``.

    ``mask`` is a bool array, or a label image with ``label`` chosen. Uses the chessboard
    distance transform: a pixel at distance d from the outside is the centre of a fully
    inside square of side 2 d - 1.
    """
    m = np.asarray(mask)
    if m.ndim != 2:
        raise ValueError(f"mask must be 2-D, got shape {m.shape}")
    sel = (m == label) if label is not None else m.astype(bool)
    if not sel.any():
        raise ValueError(f"mask has no pixel{'' if label is None else f' with label {label}'}")
    padded = np.pad(sel, 1)
    d = ndi.distance_transform_cdt(padded, metric="chessboard")[1:-1, 1:-1]
    r, c = np.unravel_index(int(np.argmax(d)), d.shape)
    k = int(d[r, c])
    side = 2 * k - 1
    return int(r - k + 1), int(c - k + 1), side, side


def _window(win, shape, max_eval_size):
    if win is None:
        if max(shape) <= max_eval_size:
            return 0, 0, shape[0], shape[1]
        hh, ww = min(shape[0], max_eval_size), min(shape[1], max_eval_size)
        return (shape[0] - hh) // 2, (shape[1] - ww) // 2, hh, ww
    r, c, hh, ww = (int(v) for v in win)
    if r < 0 or c < 0 or hh < 2 or ww < 2 or r + hh > shape[0] or c + ww > shape[1]:
        raise ValueError(f"eval_window {win!r} is not inside the output of shape {shape}")
    return r, c, hh, ww


def quality_report(
    output: Any,
    meso_b: Any,
    exemplar: Any,
    *,
    out_pixel_size_um: float,
    meso_pixel_size_um: float,
    exemplar_pixel_size_um: float,
    cutoff_um: float,
    source_map: Any = None,
    meso_cutoff_um: float | None = None,
    mask: Any = None,
    eval_window: tuple[int, int, int, int] | None = None,
    grid: str = "auto",
    source_pixel_size_um: float | None = None,
    source_order: str = "xy",
    out_band: str = "residual",
    max_eval_size: int = 4096,
    band_split_k: float = 1.0,
    restore_pitch_um: float | None = None,
) -> dict[str, Any]:
    """SPEC section 8's measures of one synthesized displacement, JSON-ready.

    Parameters
    ----------
    output : (H, W) array
        Synthesized displacement B' (um) at ``out_pixel_size_um``.
    meso_b : (h, w) array
        The scan's mesostructure B (um) over the same area, at ``meso_pixel_size_um``.
    exemplar : (he, we) array
        The exemplar's microstructure displacement A' (um) at ``exemplar_pixel_size_um``.
    cutoff_um : float
        The synthesis high-pass cut-off: the bands below and above it are compared.
    source_map : (H, W, 2) array, optional
        Exemplar coordinates per output pixel; adds the patch-reuse measures.
    meso_cutoff_um : float, optional
        Cut-off of the mesostructure comparison (default ``cutoff_um``). At ``cutoff_um`` the
        output keeps B's band by construction; a cut-off of a few scan pixels also measures
        how well B's mid band guided the synthesis (alpha's effect, the paper's Fig. 9).
    mask : (H, W) bool array, optional
        Output pixels of the mesostructure comparison (a face region).
    eval_window : (row, col, height, width), optional
        Output window of the microstructure measures (spectra need a rectangle: pick one
        inside a region, e.g. ``inscribed_window``). Default: the whole output, or its
        central ``max_eval_size`` square when larger.
    grid : {"auto", "output", "meso"}
        Grid of the mesostructure comparison (see ``mesostructure_preservation``); ``"auto"``
        takes the output grid up to ``max_eval_size`` a side, else the scan's.
    source_pixel_size_um : float, optional
        Pitch of the grid the source coordinates refer to; default ``out_pixel_size_um``
        (the exemplar resampled to the output pitch, as the synthesis works). A verbatim copy
        advances ``out_pixel_size_um / source_pixel_size_um`` source pixels per pixel.
    source_order : {"xy", "rc"}
        Component order of ``source_map``.
    out_band : {"residual", "highpass"}
        The output's microstructure band: ``"residual"`` = ``output - lowpass(B)`` (B's low
        band resampled to the output grid: what the synthesis added, since it builds
        ``B' = lowpass(B) + band``); ``"highpass"`` = ``highpass(output)``, which also holds
        the part of B's own band that the Gaussian split passes, ``L(1 - L) B``.
    band_split_k : float
        The split the synthesis gave its exemplar band (``SynthesisParams.band_split_k``): the
        exemplar's band compared is ``split_highpass(A', k)``, the band the output's residual
        is made to carry; 1 (default) the ISO high-pass.
    restore_pitch_um : float, optional
        The recording pitch the synthesis restored its band's power above the cut-off for
        (``ExemplarPyramid.restore_pitch_um``; ``SynthesisParams.band_split = "restore"``):
        the exemplar's band compared is then ``split_highpass(recording_pitch_um=...)``.

    Returns
    -------
    dict
        ``pixel_size_um``, ``cutoff_um``, ``mesostructure`` (``mesostructure_preservation``),
        ``microstructure`` (``spectrum_distance``, ``spectrum_shape_distance``,
        ``hp_std_ratio``, ``hp_std_um``, ``rms_slope``), ``surface_stats`` of both high-pass
        bands, ``patch_reuse`` (with a source map), ``goals`` (each goal met or not), and
        ``eval_window``. NaN is reported as null.

    Notes
    -----
    The exemplar is first resampled to the output pitch (Gaussian, sigma half an output
    pixel, as the synthesis does), so every comparison is at one pitch; its band is
    ``split_highpass(A', cutoff_um, band_split_k)``, the output's is chosen by ``out_band``.
    Cost: a few FFTs and Gaussian filters of the evaluation window, one resampling of B.

    Examples
    --------
    >>> import numpy as np
    >>> rng = np.random.default_rng(0)
    >>> ex = rng.standard_normal((256, 256))
    >>> b = np.zeros((64, 64))
    >>> rep = quality_report(ex, b, ex, out_pixel_size_um=15.0, meso_pixel_size_um=60.0,
    ...                      exemplar_pixel_size_um=15.0, cutoff_um=120.0, out_band="highpass")
    >>> rep["microstructure"]["spectrum_distance"], rep["microstructure"]["hp_std_ratio"]
    (0.0, 1.0)
    """
    p_out = _pitch(out_pixel_size_um, "out_pixel_size_um")
    p_b = _pitch(meso_pixel_size_um, "meso_pixel_size_um")
    p_ex = _pitch(exemplar_pixel_size_um, "exemplar_pixel_size_um")
    cut = _pitch(cutoff_um, "cutoff_um")
    mcut = cut if meso_cutoff_um is None else _pitch(meso_cutoff_um, "meso_cutoff_um")
    out = np.asarray(output)
    if out.ndim != 2:
        raise ValueError(f"output must be a 2-D (H, W) map, got shape {out.shape}")
    ex = _map(exemplar, "exemplar")
    if grid == "auto":
        grid = "output" if max(out.shape) <= max_eval_size else "meso"
    meso = _mesostructure_step(out, meso_b, mask, grid, p_out, p_b, mcut)

    window = _window(eval_window, out.shape, int(max_eval_size))
    r, c, hh, ww = window
    win = _map(out[r : r + hh, c : c + ww], "output")
    ex_r = _exemplar_at_output_pitch(ex, p_ex, p_out)
    out_hp = _output_band(win, meso_b, out_band, window, p_out, p_b, cut)
    rp = None if restore_pitch_um is None else _pitch(restore_pitch_um, "restore_pitch_um")
    ex_hp = split_highpass(
        ex_r, pixel_size_um=p_out, cutoff_um=cut, k=float(band_split_k), recording_pitch_um=rp
    )
    micro = _microstructure_step(out_hp, ex_hp, win, ex_r, p_out, cut, out_band)
    stats = {
        "output_hp": surface_stats(out_hp, pixel_size_um=p_out),
        "exemplar_hp": surface_stats(ex_hp, pixel_size_um=p_out),
    }
    goals = _goals(meso, micro)
    report: dict[str, Any] = {
        "pixel_size_um": {"output": p_out, "meso": p_b, "exemplar": p_ex},
        "cutoff_um": cut,
        "band_split_k": float(band_split_k),
        "restore_pitch_um": rp,
        "eval_window": [r, c, hh, ww],
        "mesostructure": meso,
        "microstructure": micro,
        "surface_stats": stats,
    }
    if source_map is not None:
        report["patch_reuse"] = _patch_reuse(
            source_map, out.shape, window, ex.shape, p_ex, p_out, source_pixel_size_um, source_order
        )
    report["goals"] = goals
    report["goals_met"] = all(goals.values())
    return _json(report)


def _mesostructure_step(out, meso_b, mask, grid, p_out, p_b, mcut) -> dict[str, Any]:
    """``mesostructure_preservation`` on the chosen grid; an output-grid mask is sampled at the
    scan pixels' centres for ``grid="meso"``."""
    meso_mask = None
    if mask is not None:
        mo = _mask(mask, out.shape)
        if grid == "meso":
            b_shape = np.asarray(meso_b).shape
            rr = np.minimum(
                ((np.arange(b_shape[0]) + 0.5) * p_b / p_out).astype(int), out.shape[0] - 1
            )
            cc = np.minimum(
                ((np.arange(b_shape[1]) + 0.5) * p_b / p_out).astype(int), out.shape[1] - 1
            )
            meso_mask = mo[np.ix_(rr, cc)]
        else:
            meso_mask = mo
    return mesostructure_preservation(
        out,
        meso_b,
        out_pixel_size_um=p_out,
        meso_pixel_size_um=p_b,
        cutoff_um=mcut,
        mask=meso_mask,
        grid=grid,
    )


def _exemplar_at_output_pitch(ex: np.ndarray, p_ex: float, p_out: float) -> np.ndarray:
    """The exemplar resampled to the output pitch (Gaussian, sigma half an output pixel, as the
    synthesis does); at least 32 pixels a side."""
    if p_ex != p_out:
        shape = (
            max(1, round(ex.shape[0] * p_ex / p_out)),
            max(1, round(ex.shape[1] * p_ex / p_out)),
        )
        ex_r = _resample(ex, p_ex, p_out, shape)
    else:
        ex_r = ex
    if min(ex_r.shape) < 32:
        raise ValueError(
            f"the exemplar at the output pitch is only {ex_r.shape} pixels: too small to compare"
        )
    return ex_r


def _output_band(win, meso_b, out_band, window, p_out, p_b, cut) -> np.ndarray:
    """The output window's microstructure band: ``"residual"`` = window - lowpass(B) (B's low
    band resampled to the window), ``"highpass"`` = highpass(window)."""
    r, c, hh, ww = window
    if out_band == "residual":
        b_arr = _map(meso_b, "meso_b")
        low_b = lowpass(b_arr, pixel_size_um=p_b, cutoff_um=cut)
        low_up = (
            _resample(low_b, p_b, p_out, (hh, ww), (r, c))
            if p_b != p_out
            else low_b[r : r + hh, c : c + ww]
        )
        return win - low_up
    if out_band == "highpass":
        return highpass(win, pixel_size_um=p_out, cutoff_um=cut)
    raise ValueError(f"out_band must be 'residual' or 'highpass', got {out_band!r}")


def _microstructure_step(out_hp, ex_hp, win, ex_r, p_out, cut, out_band) -> dict[str, Any]:
    """Spectrum distance and shape distance, band std ratio, RMS slopes of the bands and of
    the whole maps, all at the output pitch."""
    spec = spectrum_distance(
        out_hp, ex_hp, pixel_sizes=(p_out, p_out), cutoff_um=cut, return_details=True
    )
    dlog = spec["log10_psd_out"] - spec["log10_psd_ex"]
    shape_d = float(np.sqrt(np.mean((dlog - dlog.mean()) ** 2)))  # amplitude_invariant=True
    so, se = rms_slope(out_hp, pixel_size_um=p_out), rms_slope(ex_hp, pixel_size_um=p_out)
    ratio = band_std_ratio(out_hp, ex_hp)
    return {
        "out_band": out_band,
        "spectrum_distance": spec["distance"],
        "spectrum_shape_distance": shape_d,
        "spectrum_f_range_cycles_per_um": list(spec["f_range"]),
        "hp_std_ratio": ratio,
        "hp_std_um": {"output": float(out_hp.std()), "exemplar": float(ex_hp.std())},
        "rms_slope": {"output": so, "exemplar": se, "ratio": so / se if se > 0 else float("nan")},
        "rms_slope_full_band": {
            "output": rms_slope(win, pixel_size_um=p_out),
            "exemplar": rms_slope(ex_r, pixel_size_um=p_out),
        },
    }


def _goals(meso: dict[str, Any], micro: dict[str, Any]) -> dict[str, bool]:
    """Which of the issue 4 goals (``GOALS``) the measures meet."""
    lo_r, hi_r = GOALS["hp_std_ratio_range"]
    ratio = micro["hp_std_ratio"]
    return {
        "lowpass_corr": bool(meso["corr"] >= GOALS["lowpass_corr_min"]),
        "hp_std_ratio": bool(lo_r <= ratio <= hi_r),
        "spectrum_distance": bool(micro["spectrum_distance"] <= GOALS["spectrum_distance_max"]),
    }


def _patch_reuse(
    source_map, out_shape, window, ex_shape, p_ex, p_out, source_pixel_size_um, source_order
) -> dict[str, Any]:
    """Coverage and verbatim copies of the source map over the evaluation window."""
    sm = np.asarray(source_map)
    if sm.shape[:2] != out_shape:
        raise ValueError(f"source_map must be (H, W, 2) with (H, W) = {out_shape}, got {sm.shape}")
    p_src = (
        p_out
        if source_pixel_size_um is None
        else _pitch(source_pixel_size_um, "source_pixel_size_um")
    )
    ext = (round(ex_shape[0] * p_ex / p_src), round(ex_shape[1] * p_ex / p_src))
    r, c, hh, ww = window
    sub = sm[r : r + hh, c : c + ww]
    return {
        "coverage": source_coverage(sub, exemplar_shape=ext, order=source_order),
        "verbatim": verbatim_copies(sub, step=p_out / p_src, order=source_order),
    }
