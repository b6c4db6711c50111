"""The high-pass cut-off chosen from the scan itself (issue 14).

B's band above the cut-off is kept as mesostructure (B' = lowpass(B) + the synthesized band),
so the cut-off should sit where the scan stops resolving the surface: either where its noise
floor swallows the signal, or where its own sampling does.

- **Noise floor** ``N`` (white, in the PSD units of ``metrics.radial_power_spectrum``, um^2 per
  (cycles/um)^2): the larger of the quantization floor ``q^2 / 12 p^2`` (``q`` the step of a
  map whose values lie on a lattice: 8-bit or 16-bit sources) and the spectrum's flattening (the
  mean of the top bins when the log-log slope of the top octave is above ``FLAT_SLOPE``,
  white noise being 0 and skin -2 to -4).
- **Noise cut-off**: the longest wavelength at which the signal power ``S - N`` falls below
  ``SNR_MIN`` times ``N`` (log-interpolated between bins), from the region's largest squares
  (one per mask label, the median of their cut-offs).
- **Resolution cut-off**: ``pi p / sqrt(ln 2) = 3.77 p``, the wavelength at which the scan's
  recording, as the synthesis models it (a Gaussian of sigma half a scan pixel, ``A``), keeps
  half the power: finer than that the scan holds less than half of what is there, and the
  exemplar supplies it.

The cut-off is the larger of the two. On the Lee Perry-Smith map (8-bit, 24 um a grey level)
the noise cut-off comes out at 3.8 to 4.3 texels per region, the former default of 4 texels;
on a float scan with real signal to Nyquist it is the resolution cut-off.

Which of the two set it is reported (``CutoffChoice.limited_by``): the resolution where the
noise cut-off is at most ``RESOLVED_NOISE_FRACTION`` (0.75) of the resolution cut-off (B's band
is then the surface up to the cut-off, attenuated by the recording only), else the noise (B's
band near the cut-off is partly noise; the Lee Perry-Smith map's noise cut-off, 3.7 to 4.3
texels, sits on the resolution's 3.77).

References
----------
Graham et al. 2013, section 5 (B's mid frequencies guide, its low ones are kept). Widrow &
Kollar 2008, "Quantization Noise" (the uniform q^2 / 12 floor).
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import numpy as np

from services import metrics

__all__ = [
    "RESOLUTION_PX",
    "RESOLVED_NOISE_FRACTION",
    "SNR_MIN",
    "CutoffChoice",
    "choose_cutoff",
    "quantization_step",
    "restore_pitch_um",
]

SNR_MIN = 4.0  # signal power at least 4 x the noise power (amplitude SNR 2) to keep a band
FLAT_SLOPE = -1.0  # a top octave flatter than this (d log S / d log f) is a noise floor
RESOLUTION_PX = math.pi / math.sqrt(math.log(2.0))  # 3.77 scan pixels
RESOLVED_NOISE_FRACTION = 0.75  # a noise cut-off this far below the resolution's: "resolution"
_BINS = 16
_MIN_SIDE = 32


@dataclass(frozen=True)
class CutoffChoice:
    """The chosen cut-off and how it was found (``report.json``'s ``cutoff``)."""

    cutoff_um: float
    source: str  # "scan" (chosen here) or "override" (--cutoff-um)
    noise_cutoff_um: float | None = None
    resolution_cutoff_um: float | None = None
    quantization_step_um: float | None = None
    noise_floor_psd: float | None = None  # um^2 / (cycles/um)^2
    noise_floor_from: str | None = None  # "quantization", "flattening" or "none"
    bands: list | None = None  # [(wavelength_um, snr), ...] of the first window, coarse first
    limited_by: str | None = None  # "resolution", "noise" or "scan_resolution": what set it
    floor_um: float | None = None  # the scan's stated resolution (``cutoff_floor_um``), if any

    def as_dict(self) -> dict:
        return asdict(self)


def quantization_step(b: np.ndarray, *, max_levels: int = 65536, sample: int = 200_000) -> float:
    """The step of the lattice the map's values lie on (0.0 for a map that is not quantized).

    Values of an 8-bit or 16-bit source scaled to micrometres are ``offset + k q``: at most
    ``max_levels`` distinct values whose differences are integer multiples of the smallest.
    A strided sample of about ``sample`` pixels is enough.
    """
    v = np.asarray(b, np.float64).ravel()
    v = v[:: max(1, v.size // sample)]
    u = np.unique(v)
    if u.size < 2 or u.size > max_levels:
        return 0.0
    d = np.diff(u)
    q = float(d.min())
    scale = max(float(np.abs(u).max()), 1e-30)
    if not q > 1e-6 * scale:
        return 0.0
    k = (u - u[0]) / q
    if np.max(np.abs(k - np.round(k))) > 1e-3:
        return 0.0
    return q


def _windows(shape, mask):
    """One window per region label: its largest inscribed square of at least _MIN_SIDE px
    (a boolean mask is one region); the whole map without a mask or without such squares."""
    if mask is None:
        return [(0, 0, shape[0], shape[1])]
    m = np.asarray(mask)
    labels = [True] if m.dtype == bool else [v for v in np.unique(m) if v != 0]
    wins = []
    for lab in labels:
        try:
            r, c, hh, ww = metrics.inscribed_window(m == lab)
        except ValueError:
            continue
        if min(hh, ww) >= _MIN_SIDE:
            wins.append((r, c, hh, ww))
    return wins or [(0, 0, shape[0], shape[1])]


def _noise_cutoff(f, s, noise):
    """Longest wavelength where (S - N) / N < SNR_MIN, scanning from low frequencies."""
    ok = np.isfinite(s) & (s > 0)
    f, s = f[ok], s[ok]
    snr = (s - noise) / noise
    below = np.nonzero(snr < SNR_MIN)[0]
    if below.size == 0:
        return None, snr
    i = int(below[0])
    if i == 0:
        return 1.0 / f[0], snr
    # Log-interpolate the crossing between bins i - 1 and i.
    y0, y1 = math.log(max(snr[i - 1], 1e-12)), math.log(max(snr[i], 1e-12))
    t = (y0 - math.log(SNR_MIN)) / (y0 - y1) if y0 != y1 else 0.0
    lf = math.log(f[i - 1]) + t * (math.log(f[i]) - math.log(f[i - 1]))
    return 1.0 / math.exp(lf), snr


def choose_cutoff(
    meso_b: np.ndarray,
    b_pitch_um: float,
    *,
    mask: np.ndarray | None = None,
    floor_um: float | None = None,
) -> CutoffChoice:
    """The cut-off of the synthesis from the scan ``meso_b`` (um) at ``b_pitch_um``.

    Parameters
    ----------
    meso_b : (H, W) scan mesostructure.
    b_pitch_um : its pitch.
    mask : optional region labels (or a boolean region): the spectra are taken on each label's
        largest inscribed square (at least 32 px), else on the whole map.
    floor_um : the shortest wavelength the scan holds by its making (a reconstruction whose
        fine band comes from a coarser normal map, ``scan_mesh.import_scan``'s
        ``reconstruction.resolution_um``): its spectrum above that is an interpolation, which
        neither rule can tell from signal; the cut-off is at least this
        (``limited_by = "scan_resolution"``).

    Returns
    -------
    ``CutoffChoice`` with ``cutoff_um = max(noise cut-off, 3.77 b_pitch_um, floor_um)`` and
    which of them set it (``limited_by``).

    Notes
    -----
    One radial spectrum per window (``metrics.radial_power_spectrum``, 16 log bins from 8
    cycles across the window to Nyquist) and one ``np.unique`` of 200 000 sampled values.

    Examples
    --------
    >>> b = np.round(generate_skin(256, region="cheek", pixel_size_um=60.0) / 0.5) * 0.5  # doctest: +SKIP
    >>> choose_cutoff(b, 60.0).noise_floor_from  # doctest: +SKIP
    'quantization'
    """
    b = np.asarray(meso_b, np.float64)
    if b.ndim != 2 or not np.all(np.isfinite(b)):
        raise ValueError("meso_b must be a finite (H, W) map")
    p = float(b_pitch_um)
    if not p > 0:
        raise ValueError(f"b_pitch_um must be positive, got {b_pitch_um}")
    q = quantization_step(b if mask is None else b[np.asarray(mask) > 0])
    n_q = q * q / 12.0 * p * p
    cuts, first_bands, floors, froms = [], None, [], []
    for r, c, hh, ww in _windows(b.shape, mask):
        w = b[r : r + hh, c : c + ww]
        side = min(hh, ww)
        edges = np.geomspace(8.0 / (side * p), 0.5 / p, _BINS + 1)
        f, s = metrics.radial_power_spectrum(w - w.mean(), pixel_size_um=p, bin_edges=edges)
        ok = np.isfinite(s) & (s > 0)
        n_flat = 0.0
        if q == 0.0 and ok.sum() >= 3:
            # The top two bins: a slope above FLAT_SLOPE is a floor reached (S = signal + N
            # and signal falls steeply: the top bin is then mostly N, an upper bound of it).
            ft, st = f[ok][-2:], s[ok][-2:]
            slope = math.log(st[1] / st[0]) / math.log(ft[1] / ft[0])
            if slope > FLAT_SLOPE:
                n_flat = float(st[1])
        noise = max(n_q, n_flat)
        floors.append(noise)
        froms.append("none" if noise <= 0 else ("quantization" if n_q >= n_flat else "flattening"))
        if noise <= 0:
            cut, snr = None, None
        else:
            cut, snr = _noise_cutoff(f, s, noise)
        cuts.append(cut if cut is not None else 2.0 * p)
        if first_bands is None and snr is not None:
            first_bands = [[float(1.0 / ff), float(v)] for ff, v in zip(f, snr, strict=False)]
    noise_cut = float(np.median(cuts))
    res_cut = RESOLUTION_PX * p
    i = int(np.argmax(floors))
    resolved = noise_cut <= RESOLVED_NOISE_FRACTION * res_cut
    cutoff, limited = max(noise_cut, res_cut), ("resolution" if resolved else "noise")
    if floor_um is not None:
        if not (math.isfinite(float(floor_um)) and float(floor_um) > 0):
            raise ValueError(f"floor_um must be a positive wavelength, got {floor_um}")
        if float(floor_um) > cutoff:
            cutoff, limited = float(floor_um), "scan_resolution"
    return CutoffChoice(
        cutoff_um=cutoff,
        source="scan",
        noise_cutoff_um=noise_cut,
        resolution_cutoff_um=res_cut,
        quantization_step_um=q or None,
        noise_floor_psd=float(np.median(floors)),
        noise_floor_from=froms[i],
        bands=first_bands,
        limited_by=limited,
        floor_um=None if floor_um is None else float(floor_um),
    )


def restore_pitch_um(band_split: str, choice, b_pitch_um: float) -> float | None:
    """The pitch of the recording whose missing power the exemplar's band restores above the
    cut-off (``SynthesisParams.band_split = "restore"``, ``services.bands.split_transfer``), or
    None for the split alone.

    Only where the scan's resolution set the cut-off is B's band near it the surface attenuated
    by a known recording: ``"resolution"``, the scan's own pixel (the Gaussian of sigma half a
    pixel the rule models); ``"scan_resolution"``, the map it was reconstructed from (half the
    stated resolution, ``floor_um / 2``: that map's texel). A noise-limited cut-off (B's noise
    fills the power there), a given one or the former rule get the split alone.
    """
    if band_split != "restore" or choice is None:
        return None
    if isinstance(choice, CutoffChoice):
        limited, floor = choice.limited_by, choice.floor_um
    else:
        limited, floor = choice.get("limited_by"), choice.get("floor_um")
    if limited == "resolution":
        return float(b_pitch_um)
    if limited == "scan_resolution" and floor:
        return max(float(b_pitch_um), 0.5 * float(floor))
    return None
