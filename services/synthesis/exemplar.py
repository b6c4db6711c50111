"""The prepared exemplar: A' and A at every level's pitch, their features, k-coherence sets.

A' is the exemplar's displacement high-passed at the cut-off; A is A' as the scan would have
recorded it (resampled to the scan's pitch and back through the filters that bring the scan to
each level), so A and B share their spectra (Graham et al. 2013, section 5). Each level holds
both bands, their Gaussian-weighted PCA features (``pca``; Hertzmann et al. 2001, section
3.1, the neighbourhoods of the distance ``d(p, q)``) stored as half floats, and the
k-coherence candidate sets of Tong et al. 2002. ``ExemplarPyramid`` also holds A's statistics
for the guide's remapping (``guide``). ``save_pyramid`` / ``load_pyramid``: one ``.npz``,
shared by the tile tasks of a job.
"""

from __future__ import annotations

import dataclasses
import json
import os
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from services import metrics
from services.bands import complement_highpass, gaussian_lowpass, sigma_for_cutoff
from services.files import atomic_savez
from services.resampling import resample
from services.synthesis import pca as _pca
from services.synthesis.cutoff import (
    CutoffChoice,
    choose_cutoff,
    quantization_step,
    restore_pitch_um,
)
from services.synthesis.guide import (
    GuideMap,
    _increasing,
    fit_guide_filter,
    guide_edges,
    guide_filter,
    guide_noise_gain,
    scan_band,
)
from services.synthesis.params import GUIDE_MIN_SIGNAL, GUIDE_QUANTILES, SynthesisParams
from services.synthesis.pyramid import LevelPlan, with_single_blas

__all__ = [
    "ExemplarLevel",
    "ExemplarPyramid",
    "load_pyramid",
    "prepare_exemplar",
    "save_pyramid",
]


@dataclass(eq=False)
class ExemplarLevel:
    """One level of an exemplar: its band, features and k-coherence sets."""

    pitch_um: float
    n: int
    ex: np.ndarray  # (He, We) float32, A' at this pitch
    exa: np.ndarray  # (He, We) float32, A (A' blurred to the scan's resolution)
    basis_p: _pca.Basis  # A'/B' term
    basis_a: _pca.Basis | None  # A/B term (None when alpha == 1)
    fex: np.ndarray  # (He, We, D) float16 features [A' term, A term]
    kset: np.ndarray  # (He, We, k, 2) int32

    @property
    def r(self) -> int:
        return self.n // 2

    @property
    def shape(self) -> tuple[int, int]:
        return self.ex.shape

    @property
    def dp(self) -> int:
        return self.basis_p.dims

    @property
    def da(self) -> int:
        return 0 if self.basis_a is None else self.basis_a.dims


@dataclass
class ExemplarPyramid:
    """An exemplar prepared for one scan pitch and one set of parameters."""

    pitch_um: float  # the exemplar's own pitch
    shape: tuple[int, int]  # its own shape
    b_pitch_um: float
    cutoff_um: float
    plan: LevelPlan
    params: SynthesisParams
    levels: list[ExemplarLevel]
    hp_std: float  # std of A' (high-passed) at the output pitch
    a_std: float = 1.0  # std of A at the scan's pitch (the guide's reference amplitude)
    albedo: np.ndarray | None = None  # specular albedo at the output pitch (He, We) or (He, We, C)
    band_full: np.ndarray | None = field(default=None, repr=False)  # A' at the output pitch
    a_quantiles: np.ndarray | None = field(default=None, repr=False)  # A's, GUIDE_QUANTILES
    a_psd: np.ndarray | None = field(default=None, repr=False)  # A's radial PSD, guide_edges
    cutoff_choice: dict | None = None  # cutoff.CutoffChoice.as_dict(), None: the former rule
    _low: tuple[np.ndarray, float] | None = field(default=None, init=False, repr=False,
                                                  compare=False)

    def finest_lowpass(self) -> tuple[np.ndarray, float]:
        """``(G * A', mean)``: the finest level's exemplar band low-passed by the cut-off's
        Gaussian and its mean over the valid area (``analogies.output_band``'s part below the
        cut-off); made once per pyramid, not once per tile."""
        if self._low is None:
            fin = self.levels[-1]
            sg = sigma_for_cutoff(self.cutoff_um, self.out_pitch_um)
            low = gaussian_lowpass(np.ascontiguousarray(fin.ex, np.float32), sg)
            r = fin.r
            self._low = (low, float(low[r : low.shape[0] - r, r : low.shape[1] - r].mean()))
        return self._low

    @property
    def restore_pitch_um(self) -> float | None:
        """The recording pitch the band's power above the cut-off was restored for
        (``cutoff.restore_pitch_um``), None for the split alone."""
        return restore_pitch_um(self.params.band_split, self.cutoff_choice, self.b_pitch_um)

    def guide_map(self, meso_b: np.ndarray, mask: np.ndarray | None = None) -> GuideMap:
        """The guide remapping of ``SynthesisParams.guide_remap = "spectrum"`` for the scan
        (or a crop) ``meso_b`` over ``mask`` (its pixels of the region): the filter fitted on
        the largest square inside the region, the quantiles over all of it."""
        band = scan_band(meso_b, self.b_pitch_um, self.cutoff_um)
        sel = np.asarray(mask, bool) if mask is not None and np.any(mask) else None
        coef = (1.0, 0.0, 0.0)
        if self.a_psd is not None:
            try:
                r, c, hh, ww = metrics.inscribed_window(
                    sel if sel is not None else np.ones(band.shape, bool)
                )
            except ValueError:
                hh = 0
            if hh >= 24:
                edges = guide_edges(self.b_pitch_um, self.cutoff_um)
                f, s_b = metrics.radial_power_spectrum(
                    band[r : r + hh, c : c + ww], pixel_size_um=self.b_pitch_um, bin_edges=edges
                )
                coef = fit_guide_filter(s_b, np.asarray(self.a_psd), f, self.b_pitch_um)
        fb = guide_filter(band, coef)
        vals = fb[sel] if sel is not None else fb.ravel()
        qs = np.linspace(0.0, 1.0, GUIDE_QUANTILES)
        qb = _increasing(np.quantile(vals.astype(np.float64), qs))
        if self.a_quantiles is not None:
            qa = np.asarray(self.a_quantiles, np.float64)
        else:  # an exemplar prepared without them: the standard deviation only
            sd = float(np.std(vals))
            qa = (qb - float(np.mean(vals))) * (self.a_std / sd if sd > 1e-12 else 1.0)
        k = 1.0
        if self.params.guide_signal > 0:
            k = self.guide_signal_gain(meso_b, sel, vals, coef)
        return GuideMap(coef, qb, _increasing(qa), k)

    def guide_signal_gain(self, meso_b, sel, vals, coef) -> float:
        """``GuideMap.signal_gain``: ``f^(-e / 2)`` (``e = params.guide_signal``), ``f = 1 -
        s_n^2 g / var(vals)`` the filtered band's signal fraction over the region (``vals``: its
        values there), ``s_n^2`` the scan's white noise per pixel (the cut-off choice's noise
        floor, else the quantization step's ``q^2 / 12``) and ``g`` its gain through the
        cut-off's high-pass and the guide filter ``coef`` (``guide.guide_noise_gain``); ``f``
        at least ``GUIDE_MIN_SIGNAL``. 1 for a scan without a noise floor. The white model is
        exact for fine quantization steps; for steps coarse against the signal's variation
        (terraces) it overstates the noise in the band."""
        p = self.b_pitch_um
        choice = self.cutoff_choice or {}
        floor = choice.get("noise_floor_psd")
        if floor is not None and choice.get("noise_floor_from") != "none":
            noise = float(floor) / (p * p)
        else:
            b = np.asarray(meso_b)
            q = quantization_step(b[sel] if sel is not None else b)
            noise = q * q / 12.0
        var = float(np.var(vals))
        if not (noise > 0 and var > 0):
            return 1.0
        f = 1.0 - noise * guide_noise_gain(coef, p, self.cutoff_um) / var
        return float(max(f, GUIDE_MIN_SIGNAL) ** (-0.5 * self.params.guide_signal))

    def guide(self, meso_b: np.ndarray, mask: np.ndarray | None = None):
        """``(gain, guide map or None)`` for the scan over ``mask``, as ``params.guide_remap``
        asks."""
        if self.params.guide_remap == "spectrum":
            g = self.guide_map(meso_b, mask)
            return g.gain, g
        return self.guide_gain(meso_b, mask), None

    def guide_gain(self, meso_b: np.ndarray, mask: np.ndarray | None = None) -> float:
        """Gain that brings the scan's band to the exemplar's amplitude (Hertzmann et al.'s
        luminance remapping, section 3.4, applied to B instead of A): std(A) / std(B band)
        over ``mask`` (scan pixels of the region)."""
        band = scan_band(meso_b, self.b_pitch_um, self.cutoff_um)
        sel = band[mask] if mask is not None and np.any(mask) else band
        sd = float(np.std(sel))
        return self.a_std / sd if sd > 1e-12 and self.a_std > 0 else 1.0

    @property
    def out_pitch_um(self) -> float:
        return self.plan.pitches_um[-1]


def _exemplar_level_shape(
    shape: tuple[int, int], pitch: float, level_pitch: float
) -> tuple[int, int]:
    f = pitch / level_pitch
    return max(1, int(shape[0] * f)), max(1, int(shape[1] * f))


@with_single_blas
def prepare_exemplar(
    displacement: np.ndarray,
    pitch_um: float,
    *,
    b_pitch_um: float,
    params: SynthesisParams,
    specular_albedo: np.ndarray | None = None,
    meso_b: np.ndarray | None = None,
    mask: np.ndarray | None = None,
    cutoff_choice: CutoffChoice | None = None,
) -> ExemplarPyramid:
    """Resample an exemplar to every level's pitch and compute its features.

    Parameters
    ----------
    displacement : (H, W) exemplar displacement in micrometres (A' before filtering).
    pitch_um : the exemplar's pixel pitch (about 7 um).
    b_pitch_um : the scan's pitch; fixes the output pitch (``b_pitch_um / scale``), the
        resolution A is blurred to, and the default cut-off.
    specular_albedo : optional map borrowed through the source map (same shape as
        ``displacement``, (H, W) or (H, W, C)).
    meso_b, mask : the scan (and its region labels): with ``params.cutoff_um = None`` the
        cut-off is chosen from it (``cutoff.choose_cutoff``: its noise floor and resolution;
        ``ExemplarPyramid.cutoff_choice``). Without it, the former rule ``max(4 scan px,
        480 um)`` (``SynthesisParams.cutoff_for``).
    cutoff_choice : the cut-off as a caller chose it over the whole scan (``face.plan``: its
        regions together) when ``params.cutoff_um`` is that choice's; it says what limited the
        cut-off, which the band's restoration above it needs (``cutoff.restore_pitch_um``).

    Notes
    -----
    Cost: per level, ``2 n`` 2-D filterings of the exemplar at that pitch, an eigensolve of an
    ``n^2 x n^2`` covariance, and a k-d tree over at most ``params.kcoh_max_points`` features.
    """
    a1 = np.asarray(displacement)
    if a1.ndim != 2:
        raise ValueError(f"displacement must be (H, W), got shape {a1.shape}")
    if not np.all(np.isfinite(a1)):
        raise ValueError("displacement contains NaN or Inf")
    if not (pitch_um > 0 and b_pitch_um > 0):
        raise ValueError(f"pitches must be positive, got {pitch_um}, {b_pitch_um}")
    a1 = a1.astype(np.float32, copy=False)
    choice = None
    if params.cutoff_um is None and meso_b is not None:
        choice = choose_cutoff(meso_b, b_pitch_um, mask=mask, floor_um=params.cutoff_floor_um)
        params = replace(params, cutoff_um=choice.cutoff_um)
    elif cutoff_choice is not None and params.cutoff_um == cutoff_choice.cutoff_um:
        choice = cutoff_choice  # chosen by the caller over the whole scan (face.plan)
    elif params.cutoff_um is not None:
        choice = CutoffChoice(params.cutoff_um, "override")
    plan = params.plan(b_pitch_um)
    cutoff = params.cutoff_for(b_pitch_um)
    # A': the amplitude complement of B's low-pass (k = 1) or towards its power complement
    # (``band_split_k``), with the power B's recording lacks above the cut-off restored
    # (``band_split="restore"``; services.bands.split_transfer).
    rp = restore_pitch_um(params.band_split, choice, b_pitch_um)
    rec = None if rp is None else 0.5 * rp / pitch_um  # the recording's sigma in A' pixels
    hp = complement_highpass(a1, sigma_for_cutoff(cutoff, pitch_um), params.band_split_k, rec)
    # A: the exemplar band as the scan would have recorded it (at the scan's pitch).
    a_at_b = resample(hp, src_pitch=pitch_um, dst_pitch=b_pitch_um)
    levels: list[ExemplarLevel] = []
    alpha = params.alpha
    for li, (p, n, d) in enumerate(zip(plan.pitches_um, plan.windows, plan.dims, strict=True)):
        he, we = _exemplar_level_shape(a1.shape, pitch_um, p)
        if he <= 2 * (n // 2) + 2 or we <= 2 * (n // 2) + 2:
            raise ValueError(
                f"exemplar {a1.shape[1]}x{a1.shape[0]} px at {pitch_um} um is {we}x{he} px at level "
                f"{li} ({p:g} um/px): smaller than its {n}x{n} window"
            )
        ex = resample(hp, src_pitch=pitch_um, dst_pitch=p)
        exa = resample(
            a_at_b,
            src_pitch=b_pitch_um,
            dst_pitch=p,
            dst_box=(0, he, 0, we),
            src_shape=a_at_b.shape,
        )
        make = (
            _pca.pca_basis
            if params.pca
            else (lambda img, n_, d_, weight: _pca.identity_basis(img, n_, weight=weight))
        )
        bp = make(ex, n, d, weight=alpha) if params.pca else make(ex, n, d, alpha)
        ba = None
        if alpha < 1.0:
            ba = make(exa, n, d, weight=1.0 - alpha) if params.pca else make(exa, n, d, 1.0 - alpha)
        feats = [_pca.project(ex, bp)] + ([_pca.project(exa, ba)] if ba is not None else [])
        # Features are stored as half floats: one cache line per candidate in the kernels.
        fex = np.ascontiguousarray(np.concatenate(feats, axis=2).astype(np.float16))
        r = n // 2
        valid = (he - 2 * r) * (we - 2 * r)
        if params.k == 0:
            kset = np.zeros((he, we, 0, 2), np.int32)
        elif levels and valid > params.kcoh_max_points:
            kset = _pca.upsample_kset(levels[-1].kset, (he, we), r)
        else:
            kf = (
                fex[..., : bp.dims]
                if params.pca
                else _pca.project(ex, _pca.pca_basis(ex, n, min(d, 8)))
            )
            kset = _pca.k_coherence(
                kf, params.k, radius=r, exclude=max(2, n // 4), max_points=params.kcoh_max_points
            )
        levels.append(ExemplarLevel(p, n, ex, exa, bp, ba, fex, kset))
    albedo = None
    if specular_albedo is not None:
        sa = np.asarray(specular_albedo, dtype=np.float32)
        if sa.shape[:2] != a1.shape:
            raise ValueError(f"specular_albedo {sa.shape[:2]} must match displacement {a1.shape}")
        he, we = levels[-1].shape
        chans = [sa] if sa.ndim == 2 else [sa[:, :, c] for c in range(sa.shape[2])]
        res = [
            resample(c, src_pitch=pitch_um, dst_pitch=plan.pitches_um[-1], dst_box=(0, he, 0, we))
            for c in chans
        ]
        albedo = res[0] if sa.ndim == 2 else np.stack(res, axis=2)
    fin = levels[-1]
    r = fin.r
    hp_std = float(fin.ex[r:-r, r:-r].std())
    m = max(1, min(a_at_b.shape) // 16)
    a_in = a_at_b[m:-m, m:-m] if min(a_at_b.shape) > 2 * m else a_at_b
    a_std = float(a_in.std())
    a_q = np.quantile(a_in.astype(np.float64), np.linspace(0.0, 1.0, GUIDE_QUANTILES))
    a_psd = None
    if min(a_in.shape) >= 8:
        _, a_psd = metrics.radial_power_spectrum(
            a_in, pixel_size_um=b_pitch_um, bin_edges=guide_edges(b_pitch_um, cutoff)
        )
    return ExemplarPyramid(
        pitch_um,
        a1.shape,
        b_pitch_um,
        cutoff,
        plan,
        params,
        levels,
        hp_std,
        a_std,
        albedo,
        fin.ex,
        a_q,
        a_psd,
        choice.as_dict() if choice is not None else None,
    )


# --------------------------------------------------------------------------------------------
# Persistence (a prepared exemplar is shared by the tile tasks of a job)


def save_pyramid(pyr: ExemplarPyramid, path: str | os.PathLike) -> Path:
    """Write a prepared exemplar as one ``.npz`` (atomically), for tile tasks to load."""

    arrays: dict[str, np.ndarray] = {}
    for i, lev in enumerate(pyr.levels):
        arrays[f"l{i}_ex"], arrays[f"l{i}_exa"] = lev.ex, lev.exa
        arrays[f"l{i}_fex"], arrays[f"l{i}_kset"] = lev.fex, lev.kset
        arrays[f"l{i}_bp"] = lev.basis_p.filters
        if lev.basis_a is not None:
            arrays[f"l{i}_ba"] = lev.basis_a.filters
    if pyr.albedo is not None:
        arrays["albedo"] = pyr.albedo
    if pyr.a_quantiles is not None:
        arrays["a_quantiles"] = np.asarray(pyr.a_quantiles, np.float64)
    if pyr.a_psd is not None:
        arrays["a_psd"] = np.asarray(pyr.a_psd, np.float64)
    meta = {
        "pitch_um": pyr.pitch_um,
        "shape": list(pyr.shape),
        "b_pitch_um": pyr.b_pitch_um,
        "cutoff_um": pyr.cutoff_um,
        "hp_std": pyr.hp_std,
        "a_std": pyr.a_std,
        "cutoff_choice": pyr.cutoff_choice,
        "plan": dataclasses.asdict(pyr.plan),
        "params": dataclasses.asdict(pyr.params),
        "levels": [
            {
                "pitch_um": lev.pitch_um,
                "n": lev.n,
                "p": [lev.basis_p.explained, lev.basis_p.total_variance],
                "a": None
                if lev.basis_a is None
                else [lev.basis_a.explained, lev.basis_a.total_variance],
            }
            for lev in pyr.levels
        ],
    }
    arrays["meta"] = np.frombuffer(json.dumps(meta).encode(), np.uint8)
    return atomic_savez(path, **arrays)


def load_pyramid(path: str | os.PathLike) -> ExemplarPyramid:
    """Read a prepared exemplar written by ``save_pyramid``."""

    with np.load(path) as z:
        meta = json.loads(bytes(z["meta"]).decode())
        plan = LevelPlan(**{k: tuple(v) for k, v in meta["plan"].items()})
        prm = dict(meta["params"])
        prm["passes"] = tuple(prm["passes"])
        # A pyramid written before session 12 belongs to a plan whose coarse solutions were
        # solved without the band's low margin: its tiles keep the band as copied.
        prm.setdefault("below_cutoff", "copy")
        # One written before session 17 was planned with the margin of the cut-off's Gaussian
        # alone: its tiles keep the sources' low-pass as it was.
        prm.setdefault("leakage_cutoffs", 0.0)
        # One written before session 18: its guide kept the noise's share of A's amplitude.
        prm.setdefault("guide_signal", 0.0)
        params = SynthesisParams(**prm)
        levels = []
        for i, lm in enumerate(meta["levels"]):
            bp = _pca.Basis(z[f"l{i}_bp"], *lm["p"])
            ba = _pca.Basis(z[f"l{i}_ba"], *lm["a"]) if lm["a"] is not None else None
            levels.append(
                ExemplarLevel(
                    lm["pitch_um"],
                    lm["n"],
                    z[f"l{i}_ex"],
                    z[f"l{i}_exa"],
                    bp,
                    ba,
                    z[f"l{i}_fex"],
                    z[f"l{i}_kset"],
                )
            )
        albedo = z["albedo"] if "albedo" in z.files else None
        a_q = z["a_quantiles"] if "a_quantiles" in z.files else None
        a_psd = z["a_psd"] if "a_psd" in z.files else None
    return ExemplarPyramid(
        meta["pitch_um"],
        tuple(meta["shape"]),
        meta["b_pitch_um"],
        meta["cutoff_um"],
        plan,
        params,
        levels,
        meta["hp_std"],
        meta.get("a_std", 1.0),
        albedo,
        levels[-1].ex,
        a_q,
        a_psd,
        meta.get("cutoff_choice"),
    )
