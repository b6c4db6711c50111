"""Quality measures of a synthesis and of a measurement (SPEC section 8).

Plain functions over arrays. Every map is checked on entry (2-D, finite, positive pitch:
``services.checks``) and computed in float64; results are float64 arrays or Python floats.
Lengths are micrometres, frequencies cycles per micrometre, slopes micrometres per micrometre.

- ``bands``: ``lowpass``, ``highpass``, ``band_split`` (ISO 16610-61 Gaussian at a cut-off),
  ``split_highpass`` (the band of a synthesis' ``band_split_k``).
- ``mesostructure``: ``mesostructure_preservation`` (RMSE and correlation of the low-pass
  bands of the output and of the scan B), ``correlation``.
- ``spectra``: ``radial_power_spectrum``, ``spectrum_distance``.
- ``statistics``: ``band_std_ratio``, ``rms_slope``, ``surface_stats`` (ISO 25178-2: Sq,
  Sdq, Ssk, Sku, Sal, Str).
- ``reuse``: ``source_coverage``, ``verbatim_copies``.
- ``accuracy``: ``angular_error_deg``, ``mean_angular_error_deg``, ``height_rmse``,
  ``relative_parameter_error``.
- ``report``: ``quality_report`` (all of the above for one synthesized map, JSON-ready),
  ``inscribed_window`` (the largest square inside a mask region), ``GOALS``.
- ``scanbands``: ``scan_band_measures`` (issue 14: low/mid band correlation with the scan,
  high band std ratio and log-spectrum distance against the exemplar), ``gaussian_bands``.
- ``resample``: the measures' own resampling between pitches.

The band filter (``bands``) and the resampler (``resample``) are deliberately the measures'
own, independent of the synthesis' (``services.synthesis``, ``services.bands``,
``services.resampling``): a bug in the synthesis' filter must not hide in its own measure.

Goals (issue 4): low-pass correlation >= 0.99, high-pass std ratio within [0.9, 1.1],
spectrum distance <= 0.10. See docs/quality.md for each definition.

References
----------
.. [1] G. Graham et al., "Measurement-Based Synthesis of Facial Microgeometry",
       Eurographics 2013 (sections 5-6: high-pass bands, B's low frequencies kept).
.. [2] ISO 16610-61:2015, Gaussian areal filter (50 % transmission at the cut-off).
.. [3] ISO 25178-2:2012, areal surface texture parameters (Sq, Sdq, Ssk, Sku, Sal, Str).
.. [4] M. Ashikhmin, "Synthesizing Natural Textures", I3D 2001 (coherent copies).
"""

from services.metrics.accuracy import (
    angular_error_deg,
    height_rmse,
    mean_angular_error_deg,
    relative_parameter_error,
)
from services.metrics.bands import (
    ISO_SIGMA_PER_CUTOFF,
    band_split,
    highpass,
    lowpass,
    sigma_for_cutoff,
    split_highpass,
)
from services.metrics.mesostructure import correlation, mesostructure_preservation
from services.metrics.report import GOALS, inscribed_window, quality_report
from services.metrics.resample import _resample  # noqa: F401 - the tests call it
from services.metrics.reuse import source_coverage, verbatim_copies
from services.metrics.scanbands import SCAN_BAND_GOALS, gaussian_bands, scan_band_measures
from services.metrics.spectra import radial_power_spectrum, spectrum_distance
from services.metrics.statistics import band_std_ratio, rms_slope, surface_stats

__all__ = [
    "GOALS",
    "ISO_SIGMA_PER_CUTOFF",
    "SCAN_BAND_GOALS",
    "angular_error_deg",
    "band_split",
    "band_std_ratio",
    "correlation",
    "gaussian_bands",
    "height_rmse",
    "highpass",
    "inscribed_window",
    "lowpass",
    "mean_angular_error_deg",
    "mesostructure_preservation",
    "quality_report",
    "radial_power_spectrum",
    "relative_parameter_error",
    "rms_slope",
    "scan_band_measures",
    "sigma_for_cutoff",
    "source_coverage",
    "spectrum_distance",
    "split_highpass",
    "surface_stats",
    "verbatim_copies",
]
