"""Fitting the two-lobe Beckmann specular BRDF of skin to a point-lit patch (SPEC section 5).

The polarization-difference image under the point flash, ``S_p = parallel - cross``, holds
the specular reflection and the single-scattering layer:

    S_p = E [rho_s f_s(n, l, v) (n.l) + rho_ss (n.l) / pi]

with ``f_s`` the Cook-Torrance BRDF of :mod:`services.brdf` with the two-lobe distribution
``D = w D(m1) + (1 - w) D(m2)``. With the measured normals ``n``, specular albedo ``rho_s``
and single-scattering albedo ``rho_ss``, each pixel observes the distribution at its own
half-angle ``theta_h = angle(n, h)``:

    D_obs = (S_p / E - rho_ss (n.l) / pi) / (rho_s F(v.h) G / (4 n.v)).

The pixels are binned by ``theta_h`` (a ratio of sums per bin, which tolerates noise in the
denominator) and ``(m1, m2, w)`` fitted to the binned curve by bounded least squares on log
``D`` (scipy.optimize.least_squares), the model averaged over each bin's pixels exactly as the
data are. The flash sits near the camera, so ``h`` is near the view and the range of
``theta_h`` comes from the spread of the patch's normals: skin's micro-slopes reach 20 to 30
degrees, enough for lobes of RMS slope 0.05 to 0.15 (3 to 9 degrees).

References
----------
.. [1] G. Graham et al., "Measurement-Based Synthesis of Facial Microgeometry", EG 2013
       (section 4, Table 1: two-lobe fits per facial region).
.. [2] A. Ghosh et al., "Practical modeling and acquisition of layered facial reflectance",
       SIGGRAPH Asia 2008 (the specular lobe fitted against the half-angle).
.. [3] R. L. Cook and K. E. Torrance, "A Reflectance Model for Computer Graphics", 1982.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from functools import lru_cache
from typing import Any

import numpy as np
from scipy.optimize import least_squares

from services import brdf

_EPS = 1e-12
M_BOUNDS = (0.02, 0.35)  # RMS slopes of skin's lobes (Graham et al.: 0.05 to 0.15)


@dataclass
class LobeSamples:
    """Observed distribution ``D`` binned by half-angle (see :func:`observed_lobe`).

    Per pixel: ``theta_deg`` (half-angle, degrees), ``x`` (the specular factor
    ``rho_s F G / (4 n.v)``, so that the specular signal is ``x D``), ``z`` (the
    single-scattering signal ``rho_ss (n.l) / pi``), ``y`` (the observed signal per unit
    irradiance) and ``bin_of``. Per bin: ``centres_deg``, ``d`` (observed ``D``, ratio of sums
    ``(sum y - sum z) / sum x``), ``weight`` (sum of ``x``), ``y_sum``, ``z_sum``, ``count``.
    """

    theta_deg: np.ndarray
    x: np.ndarray
    z: np.ndarray
    y: np.ndarray
    bin_of: np.ndarray
    centres_deg: np.ndarray
    d: np.ndarray
    weight: np.ndarray
    y_sum: np.ndarray
    z_sum: np.ndarray
    count: np.ndarray
    pixel_index: np.ndarray | None = None  # flat index of each sample in the image
    shape: tuple[int, int] | None = None  # the image's (H, W)

    def usable(self, min_count: int) -> np.ndarray:
        return (self.count >= min_count) & (self.y_sum > 0) & (self.weight > 0)


@dataclass
class BrdfFit:
    """A fitted two-lobe BRDF: ``lobes`` as in ``brdf.json`` (m1 with weight w first),
    ``eta``, the RMS log residual over the used bins, standard deviations of m1, m2 and w
    from the Jacobian, and the measured and fitted lobe table."""

    m1: float
    m2: float
    w: float
    eta: float
    residual: float
    sigma: dict[str, float]
    table: dict[str, list[float]]
    n_pixels: int
    theta_max_deg: float
    single_scatter_scale: float = 1.0
    notes: list[str] = field(default_factory=list)
    normal_sigma_rad: float = 0.0
    resolution: dict[str, Any] | None = None  # :func:`lobe_resolution`'s verdict, when it ran
    minima: list[dict[str, float]] = field(default_factory=list)  # each start's optimum (two lobes)

    @property
    def lobes(self) -> list[dict[str, float]]:
        return [{"m": self.m1, "weight": self.w}, {"m": self.m2, "weight": 1.0 - self.w}]

    def confidence(self) -> dict[str, float]:
        """Relative standard deviations of m1, m2 and w."""
        return {k: self.sigma[k] / max(abs(getattr(self, k)), _EPS) for k in ("m1", "m2", "w")}


def _mix(theta: np.ndarray, m1: float, m2: float, w: float) -> np.ndarray:
    c = np.cos(theta)
    return w * brdf.beckmann_d(c, m1) + (1.0 - w) * brdf.beckmann_d(c, m2)


@lru_cache(maxsize=8)
def _blur_nodes(sigma_rad: float, order: int = 9) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Gauss-Hermite nodes (ex, ey) and weights of an isotropic 2D Gaussian of standard
    deviation ``sigma_rad`` per axis (nodes of negligible weight dropped); cached, since the
    least-squares fit evaluates the model with the same spread thousands of times."""
    x, w = np.polynomial.hermite_e.hermegauss(order)
    w = w / w.sum()
    ex, ey = np.meshgrid(x * sigma_rad, x * sigma_rad, indexing="xy")
    wk = np.outer(w, w)
    keep = wk > 1e-6 * wk.max()
    out = ex[keep], ey[keep], wk[keep] / wk[keep].sum()
    for a in out:  # cached: shared by every evaluation of the fit
        a.flags.writeable = False
    return out


def observed_mix(theta: np.ndarray, m1: float, m2: float, w: float, normal_sigma_rad: float = 0.0) -> np.ndarray:
    """The two-lobe distribution as seen through normals with isotropic Gaussian errors of
    ``normal_sigma_rad`` per axis: ``D`` convolved over the tangent plane (small angles),
    ``D_obs(theta) = E_e[D(|t - e|)]`` with ``|t| = theta``. For one Beckmann lobe this is
    close to a lobe of ``m^2 + 2 sigma^2``: a measured lobe is broadened by the normals' noise
    (errors in variables), which the fit undoes by modelling it. ``normal_sigma_rad = 0``
    is :func:`_mix`.
    """
    theta = np.asarray(theta, dtype=np.float64)
    if not normal_sigma_rad > 0:
        return _mix(theta, m1, m2, w)
    ex, ey, wk = _blur_nodes(float(normal_sigma_rad))
    th = np.hypot(theta.reshape(-1, 1) - ex, ey)
    return (_mix(th, m1, m2, w) @ wk).reshape(theta.shape)


def _mix_evaluator(theta: np.ndarray, normal_sigma_rad: float = 0.0) -> Callable[[float, float, float], np.ndarray]:
    """``(m1, m2, w) -> observed_mix(theta, m1, m2, w, normal_sigma_rad)`` with everything
    that does not depend on the lobes (the blurred half-angles, ``tan^2`` and ``1 / cos^4``)
    computed once: the least-squares fit evaluates the model thousands of times on the same
    angles. Two exponentials per (angle, node) and evaluation."""
    theta = np.asarray(theta, dtype=np.float64).reshape(-1)
    if normal_sigma_rad > 0:
        ex, ey, wk = _blur_nodes(float(normal_sigma_rad))
        th = np.hypot(theta[:, None] - ex, ey)
    else:
        th, wk = theta[:, None], None
    c = np.cos(th)
    ok = c > 0
    c2 = np.where(ok, np.clip(c, 0.0, 1.0) ** 2, 1.0)
    tan2 = (1.0 - c2) / c2
    inv = np.where(ok, 1.0 / (math.pi * c2 * c2), 0.0)

    def mix(m1: float, m2: float, w: float) -> np.ndarray:
        a1, a2 = float(m1) ** 2, float(m2) ** 2
        d = (w / a1) * np.exp(-tan2 / a1) + ((1.0 - w) / a2) * np.exp(-tan2 / a2)
        d *= inv
        return d[:, 0] if wk is None else d @ wk

    return mix


def normal_noise_sigma(normals: np.ndarray, *, border: int = 8) -> float:
    """Standard deviation per axis (radians) of the random error of a measured normal map.

    A surface's normals are a gradient field; white noise added to them splits evenly
    between a gradient part and a curl part (Helmholtz). The projection onto the nearest
    integrable field (:func:`services.photometry.integrable_normals`) removes the curl part,
    so the mean squared difference of the two fields' slopes (both components, away from the
    border where the projection bends) estimates the noise variance per axis.
    """
    from services.photometry import integrable_normals

    n = np.asarray(normals, dtype=np.float64)
    if n.ndim != 3 or n.shape[-1] != 3 or min(n.shape[:2]) <= 2 * border + 2:
        raise ValueError(f"normals must be (H, W, 3) larger than the border, got {n.shape}")
    d = n - integrable_normals(n)
    d = d[border:-border, border:-border] if border > 0 else d
    return float(np.sqrt(np.mean(d[..., 0] ** 2 + d[..., 1] ** 2)))


def posterior_normals(
    normals: np.ndarray, sigma_rad: float, mask: np.ndarray | None = None
) -> tuple[np.ndarray, float]:
    """Expected true normals given normals measured with isotropic Gaussian errors.

    Empirical Bayes on the slopes ``p = (nx, ny) / nz``: the prior is a Gaussian with the
    measured slopes' mean and covariance less ``sigma_rad^2`` (their spread without the
    noise), the posterior mean shrinks each pixel's slope towards the prior's mean, and the
    posterior's remaining spread (isotropic average, radians) is returned with it. Binning
    pixels by the measured half-angle would otherwise see the lobe both blurred by the noise
    and skewed by the slope distribution (pixels measured far from the mean are more often
    noise); :func:`fit_two_lobe` then models the remaining spread (``normal_sigma_rad``).
    """
    n = np.asarray(normals, dtype=np.float64)
    sigma = float(sigma_rad)
    if not sigma > 0:
        return n, 0.0
    p = n[..., :2] / np.maximum(n[..., 2:], 1e-6)
    sel = np.ones(n.shape[:-1], bool) if mask is None else np.asarray(mask, bool)
    ps = p[sel & (n[..., 2] > 0.05)].reshape(-1, 2)
    if len(ps) < 16:
        return n, sigma
    mu = ps.mean(axis=0)
    evals, evecs = np.linalg.eigh(np.cov(ps.T))
    evals = np.maximum(evals - sigma**2, (0.1 * sigma) ** 2)  # the spread without the noise
    prior_inv = evecs @ np.diag(1.0 / evals) @ evecs.T
    post = np.linalg.inv(prior_inv + np.eye(2) / sigma**2)
    ph = (p.reshape(-1, 2) / sigma**2 + prior_inv @ mu) @ post.T
    out = np.concatenate([ph, np.ones((len(ph), 1))], axis=1)
    out /= np.linalg.norm(out, axis=1, keepdims=True)
    return out.reshape(n.shape), float(np.sqrt(np.trace(post) / 2.0))


def observed_lobe(
    point_specular: np.ndarray,
    normals: np.ndarray,
    specular_albedo: np.ndarray,
    *,
    light: Sequence[float],
    view: Sequence[float] = (0.0, 0.0, 1.0),
    irradiance: float = 1.0,
    single_scatter_albedo: np.ndarray | float = 0.0,
    eta: float = brdf.DEFAULT_ETA,
    mask: np.ndarray | None = None,
    bin_deg: float = 0.5,
    max_theta_deg: float = 30.0,
    max_pixels: int = 250_000,
    seed: int = 0,
) -> LobeSamples:
    """Per-pixel samples of the specular distribution, binned by half-angle.

    Parameters
    ----------
    point_specular : (H, W) array
        Polarization-difference image under the point light (grey, radiance).
    normals : (H, W, 3) array
        Measured specular normals (for :func:`fit_brdf` with ``normal_sigma_rad``, their
        posterior means from :func:`posterior_normals`).
    specular_albedo : (H, W) array
        Measured ``rho_s``.
    light, view : 3 floats
        Unit directions to the flash and to the camera.
    irradiance : float
        The flash's irradiance at normal incidence (radiance units of the images).
    single_scatter_albedo : (H, W) array or float
        ``rho_ss``, subtracted as ``rho_ss (n.l) / pi``.
    eta : float
        Fresnel index.
    mask : (H, W) bool array, optional
        Pixels to use (default: all with ``rho_s > 0`` and the light and view above the
        surface).
    bin_deg, max_theta_deg : float
        Bin width and range of the half-angle.
    max_pixels : int
        A random subset of at most this many pixels is kept (seeded by ``seed``).

    Returns
    -------
    LobeSamples
    """
    s = np.asarray(point_specular, dtype=np.float64)
    n = np.asarray(normals, dtype=np.float64)
    rho = np.asarray(specular_albedo, dtype=np.float64)
    if s.ndim != 2 or n.shape != s.shape + (3,) or rho.shape != s.shape:
        raise ValueError(f"point_specular (H, W), normals (H, W, 3) and specular_albedo (H, W) must agree, "
                         f"got {s.shape}, {n.shape}, {rho.shape}")
    if not (bin_deg > 0 and max_theta_deg > bin_deg):
        raise ValueError("bin_deg must be > 0 and max_theta_deg larger")
    lv = np.asarray(light, dtype=np.float64)
    lv = lv / np.linalg.norm(lv)
    vv = np.asarray(view, dtype=np.float64)
    vv = vv / np.linalg.norm(vv)
    h = (lv + vv) / np.linalg.norm(lv + vv)
    nl, nv, nh = n @ lv, n @ vv, n @ h
    vh = float(vv @ h)
    ok = (rho > 1e-3) & (nl > 0.05) & (nv > 0.05) & (nh > 0)
    if mask is not None:
        ok &= np.asarray(mask, dtype=bool)
    theta = np.degrees(np.arccos(np.clip(nh, -1.0, 1.0)))
    ok &= theta < max_theta_deg
    idx = np.flatnonzero(ok)
    if idx.size > max_pixels:
        idx = np.sort(np.random.default_rng(seed).choice(idx, max_pixels, replace=False))
    ss = np.broadcast_to(np.asarray(single_scatter_albedo, dtype=np.float64), s.shape)
    y = s.ravel()[idx] / irradiance
    z = ss.ravel()[idx] * nl.ravel()[idx] / math.pi
    g = brdf.shadowing_masking(nl.ravel()[idx], nv.ravel()[idx], nh.ravel()[idx], vh)
    x = rho.ravel()[idx] * float(brdf.fresnel_dielectric(vh, eta)) * g / (4.0 * nv.ravel()[idx])
    t = theta.ravel()[idx]
    nbins = math.ceil(max_theta_deg / bin_deg)
    b = np.minimum((t / bin_deg).astype(np.intp), nbins - 1)
    wsum = np.bincount(b, weights=x, minlength=nbins)
    ysum = np.bincount(b, weights=y, minlength=nbins)
    zsum = np.bincount(b, weights=z, minlength=nbins)
    count = np.bincount(b, minlength=nbins)
    d = np.where(wsum > 0, (ysum - zsum) / np.maximum(wsum, _EPS), 0.0)
    centres = (np.arange(nbins) + 0.5) * bin_deg
    return LobeSamples(t, x, z, y, b, centres, d, wsum, ysum, zsum, count, pixel_index=idx, shape=s.shape)


class _LobeProblem:
    """The least-squares problem of :func:`fit_two_lobe` on a set of lobe samples, with the
    pixels pooled into 0.01-degree sub-bins of each half-angle bin (x-weighted mean angle:
    exact to ~1e-5, and an evaluation costs O(sub-bins) instead of O(pixels)). :meth:`data`
    gives the sums of any subset of the pixels on the same sub-bins, so that the model's
    lobe values, the costly part, are shared between the full data and jackknife subsets."""

    def __init__(self, samples: LobeSamples, *, min_count: int, albedo_response, albedo_lobes,
                 fit_single_scatter: bool, normal_sigma_rad: float):
        use = samples.usable(min_count)
        if int(use.sum()) < 5:
            raise ValueError(f"too few usable half-angle bins to fit a two-lobe BRDF ({int(use.sum())} "
                             f"with >= {min_count} pixels and positive specular signal)")
        self.samples, self.use = samples, use
        self.bins = bins = np.flatnonzero(use)
        self.keep = keep = np.isin(samples.bin_of, bins)
        theta = np.radians(samples.theta_deg[keep])
        x = samples.x[keep]
        remap = -np.ones(len(samples.d), dtype=np.intp)
        remap[bins] = np.arange(len(bins))
        which = remap[samples.bin_of[keep]]
        sub = np.floor(np.degrees(theta) / 0.01).astype(np.intp)
        key = which * (sub.max() + 1) + sub
        _, inv = np.unique(key, return_inverse=True)
        self.inv, self.pix_bin = inv, which
        x_sub = np.bincount(inv, weights=x)
        self.theta = np.bincount(inv, weights=x * theta) / np.maximum(x_sub, _EPS)
        w = np.bincount(inv, weights=which.astype(np.float64)) / np.bincount(inv)
        self.which = np.rint(w).astype(np.intp)
        self.fit_ss = bool(fit_single_scatter and np.any(samples.z_sum[bins] > 0))
        self.albedo_response = albedo_response
        self.scale_ref = None
        if albedo_response is not None and albedo_lobes is not None:
            self.scale_ref = float(albedo_response(brdf.validate_lobes(list(albedo_lobes))))
        self.sigma_n = sigma_n = float(normal_sigma_rad)
        if not (math.isfinite(sigma_n) and 0.0 <= sigma_n < 0.2):
            raise ValueError(f"normal_sigma_rad must be in [0, 0.2), got {normal_sigma_rad!r}")
        self.mix = _mix_evaluator(self.theta, sigma_n)

    def data(self, pixels: np.ndarray | None = None) -> dict[str, np.ndarray]:
        """Sums per sub-bin and bin of the kept pixels (all, or those ``pixels`` selects, a
        boolean over the samples' pixels): ``x_sub``, ``log_obs``, ``z``, ``sqrt_w``, ``ok``."""
        s, nb = self.samples, len(self.bins)
        if pixels is None:
            x_sub = np.bincount(self.inv, weights=s.x[self.keep])
            y, z, cnt = s.y_sum[self.bins], s.z_sum[self.bins], s.count[self.bins].astype(np.float64)
        else:
            sel = np.asarray(pixels, bool)[self.keep]
            x_sub = np.bincount(self.inv[sel], weights=s.x[self.keep][sel], minlength=len(self.theta))
            b = self.pix_bin[sel]
            y = np.bincount(b, weights=s.y[self.keep][sel], minlength=nb)
            z = np.bincount(b, weights=s.z[self.keep][sel], minlength=nb)
            cnt = np.bincount(b, minlength=nb).astype(np.float64)
        ok = (cnt > 0) & (y > 0)
        return {"x_sub": x_sub, "log_obs": np.log(np.where(ok, y, 1.0)), "z": z,
                "sqrt_w": np.where(ok, np.sqrt(cnt / max(cnt.max(), 1.0)), 0.0), "ok": ok}

    def lobe(self, p: np.ndarray) -> np.ndarray:
        """The model's lobe values per sub-bin, with the albedo-consistency scale."""
        d = self.mix(p[0], p[1], p[2])
        if self.scale_ref is not None:
            lobes = [{"m": float(p[0]), "weight": float(p[2])}, {"m": float(p[1]), "weight": 1.0 - float(p[2])}]
            d = d * (self.scale_ref / max(float(self.albedo_response(lobes)), _EPS))
        return d

    def resid(self, p: np.ndarray, data: dict[str, np.ndarray], lobe: np.ndarray | None = None) -> np.ndarray:
        """Weighted log residual per bin for parameters ``(m1, m2, w[, beta])``."""
        d = self.lobe(p) if lobe is None else lobe
        spec = np.bincount(self.which, weights=data["x_sub"] * d, minlength=len(self.bins))
        total = spec + (p[3] if self.fit_ss else 1.0) * data["z"]
        return data["sqrt_w"] * (np.log(np.maximum(total, 1e-300)) - data["log_obs"])


def fit_two_lobe(
    samples: LobeSamples,
    *,
    eta: float = brdf.DEFAULT_ETA,
    init: Sequence[Sequence[float]] | None = None,
    min_count: int = 10,
    albedo_response: Callable[[list[dict[str, float]]], float] | None = None,
    albedo_lobes: Sequence[dict[str, float]] | None = None,
    fit_single_scatter: bool = True,
    single_lobe: bool = False,
    normal_sigma_rad: float = 0.0,
) -> BrdfFit:
    """Least-squares fit of ``(m1, m2, w)`` to binned lobe samples.

    Parameters
    ----------
    samples : LobeSamples
        From :func:`observed_lobe`.
    eta : float
        Recorded with the result.
    init : list of (m1, m2, w), optional
        Starting points (the best fit over them is kept); default: the paper's four regions.
    min_count : int
        Bins with fewer pixels are left out.
    albedo_response : callable(lobes) -> float, optional
        The full-on response of a unit specular albedo for given lobes (see
        :func:`services.photometry.specular_full_response`). The specular albedo was
        normalized with ``albedo_lobes``; with both given, the model is rescaled by
        ``albedo_response(albedo_lobes) / albedo_response(lobes)``, so that the fitted lobes
        and the albedo they imply stay consistent (otherwise a lobe-dependent scale error of
        a few percent distorts the fitted shape).
    albedo_lobes : lobes, optional
        The lobes the specular albedo was normalized with.
    single_lobe : bool
        Fit one lobe (``m1 = m2``, ``w = 1``): a robust first estimate of the lobe's width.
    fit_single_scatter : bool
        Fit a scale ``beta`` (0.5 to 1.5) of the single-scattering term too: where the lobe
        has decayed the single scattering dominates the image, and a 0.1 % error in
        ``rho_ss`` would otherwise bend the tail of the measured lobe by percents.
    normal_sigma_rad : float
        Standard deviation per axis (radians) of the measured normals' random error. Each
        pixel is binned by its measured half-angle, so the data show the lobe convolved with
        that error; the model is convolved the same way (:func:`observed_mix`) and the lobes
        reported are the deconvolved ones. 0: the normals are taken as exact.

    Returns
    -------
    BrdfFit

    Notes
    -----
    Residual per bin: ``sqrt(N_b / N_max) (log(sum_i x_i D(theta_i) + beta sum_i z_i) -
    log sum_i y_i)`` over the bin's pixels (so the model sees the same within-bin
    distribution of half-angles as the data, and the single-scattering term is modelled,
    not subtracted). Bounds
    ``0.02 <= m <= 0.35`` (skin), ``0 <= w <= 1``; the broader lobe is reported as m1 (the labels are
    interchangeable with ``w -> 1 - w``). Standard deviations: ``s^2 (J^T J)^-1`` at the
    optimum, ``s^2`` the residual variance. A few milliseconds per evaluation on 250 000
    pixels.

    References
    ----------
    .. [1] Graham et al. 2013, section 4 and Table 1.
    """
    prob = _LobeProblem(samples, min_count=min_count, albedo_response=albedo_response,
                        albedo_lobes=albedo_lobes, fit_single_scatter=fit_single_scatter,
                        normal_sigma_rad=normal_sigma_rad)
    use, bins, fit_ss, sigma_n = prob.use, prob.bins, prob.fit_ss, prob.sigma_n
    keep = prob.keep
    full = prob.data()

    def resid(p: np.ndarray) -> np.ndarray:
        return prob.resid(p, full)

    minima: list[dict[str, float]] = []  # every start's optimum (two lobes), for lobe_resolution
    if single_lobe:
        # one lobe: p = (m, beta) -> (m, m, 1, beta); reported with the same fields
        def resid1(q: np.ndarray) -> np.ndarray:
            return resid(np.array([q[0], q[0], 1.0, q[1] if fit_ss else 1.0]))

        n1 = 2 if fit_ss else 1
        best = None
        for m0 in ((float(init[0][0]),) if init else (0.05, 0.1, 0.2)):
            r = least_squares(resid1, np.array([m0, 1.0][:n1]), bounds=([M_BOUNDS[0], 0.5][:n1],
                              [M_BOUNDS[1], 1.5][:n1]), x_scale=[0.05, 0.1][:n1], method="trf")
            if best is None or r.cost < best.cost:
                best = r
        jac1 = best.jac
        best.x = np.array([best.x[0], best.x[0], 1.0, *(best.x[1:2] if fit_ss else [])])
        best.jac = np.concatenate([jac1[:, :1], np.zeros((len(jac1), 2)), jac1[:, 1:]], axis=1)
        npar = 4 if fit_ss else 3
    else:
        starts = init or ((0.150, 0.050, 0.88), (0.150, 0.125, 0.60), (0.100, 0.075, 0.80),
                          (0.30, 0.08, 0.5))
        lo = [M_BOUNDS[0], M_BOUNDS[0], 0.0, 0.5]
        hi = [M_BOUNDS[1], M_BOUNDS[1], 1.0, 1.5]
        npar = 4 if fit_ss else 3
        best = None
        for p0 in starts:
            p0 = np.clip(np.asarray([*p0, 1.0][:npar], dtype=np.float64), np.add(lo[:npar], 1e-6),
                         np.subtract(hi[:npar], 1e-6))
            r = least_squares(resid if fit_ss else (lambda q: resid(np.append(q, 1.0))), p0,
                              bounds=(lo[:npar], hi[:npar]), x_scale=[0.05, 0.05, 0.2, 0.1][:npar],
                              method="trf")
            q = [float(v) for v in r.x[:3]]
            if q[1] > q[0]:
                q = [q[1], q[0], 1.0 - q[2]]
            minima.append({"m1": q[0], "m2": q[1], "w": q[2], "beta": float(r.x[3]) if fit_ss else 1.0,
                           "cost": float(r.cost)})
            if best is None or r.cost < best.cost:
                best = r
    m1, m2, w = (float(v) for v in best.x[:3])
    beta = float(best.x[3]) if fit_ss else 1.0
    jac = best.jac[:, :3]
    if m2 > m1:  # report the broader lobe as m1
        m1, m2, w = m2, m1, 1.0 - w
        jac = jac[:, [1, 0, 2]] * np.array([1.0, 1.0, -1.0])
    full_jac = np.concatenate([jac, best.jac[:, 3:]], axis=1)
    dof = max(len(bins) - npar, 1)
    s2 = float(np.sum(best.fun**2)) / dof
    try:
        cov = np.linalg.pinv(full_jac.T @ full_jac) * s2
        sd = np.sqrt(np.maximum(np.diag(cov), 0.0))
    except np.linalg.LinAlgError:
        sd = np.full(npar, np.inf)
    notes = []
    if not single_lobe and (w <= 1e-3 or w >= 1 - 1e-3):
        notes.append("one lobe carries all the weight: the data do not resolve two lobes")
    elif not single_lobe and abs(m1 - m2) <= 0.01 * max(m1, m2):
        # Coinciding lobes: any w gives the same distribution; report the one lobe it is.
        notes.append("the two lobes coincide: the data resolve one lobe (w is undetermined, reported as 1)")
        m2, w = m1, 1.0
    d_meas = np.where(use, (samples.y_sum - beta * samples.z_sum) / np.maximum(samples.weight, _EPS), np.nan)
    fitted = _mix(np.radians(samples.centres_deg), m1, m2, w)
    table = {
        "theta_h_deg": samples.centres_deg.tolist(),
        "d_measured": [float(v) if u else None for v, u in zip(d_meas, use)],
        "count": samples.count.astype(int).tolist(),
        "d_fit": fitted.tolist(),
    }
    if sigma_n > 0:  # what the measured column is to be compared with
        table["d_fit_observed"] = observed_mix(np.radians(samples.centres_deg), m1, m2, w, sigma_n).tolist()
    return BrdfFit(m1=m1, m2=m2, w=w, eta=float(eta), residual=float(math.sqrt(s2)),
                   sigma={"m1": float(sd[0]), "m2": float(sd[1]), "w": float(sd[2])}, table=table,
                   n_pixels=int(np.count_nonzero(keep)), theta_max_deg=float(samples.centres_deg[bins].max()),
                   single_scatter_scale=beta, notes=notes, normal_sigma_rad=sigma_n, minima=minima)


RESOLUTION_Z = 3.0
"""Two lobes count as resolved when their separation ``m1 - m2`` and the smaller weight both
exceed this many jackknife standard deviations (:func:`lobe_resolution`)."""


def lobe_resolution(
    samples: LobeSamples, two: BrdfFit, one: BrdfFit, *, blocks: int = 16, z: float = RESOLUTION_Z,
    **fit_kwargs: Any,
) -> dict[str, Any]:
    """Whether the data resolve two lobes, with jackknife confidence (issue 13, item 6).

    The patch is cut into ``blocks`` bands of rows. Leaving out one band at a time, the
    two-lobe and the one-lobe fit are updated by one Gauss-Newton step from ``two`` and ``one``
    (the linearized jackknife: the lobe values at the fits and their finite-difference
    neighbours are shared by all bands, a few milliseconds per band), and the delete-one-block
    jackknife gives standard deviations of ``m1``, ``m2``, ``w``, ``m1 - m2`` and the single
    lobe's ``m`` that include the spatially correlated errors of the normals and albedo (the
    Jacobian's ``s^2 (J^T J)^-1`` treats the bins as independent and is singular where the
    lobes coincide). The same bands give the scatter of the cost gaps between the best fit and
    the one-lobe fit and every other local optimum of the two-lobe fit (``two.minima``).

    Verdict: ``two_lobes`` when ``m1 - m2 >= z sd``, ``min(w, 1 - w) >= z sd`` and the one lobe
    fits worse by more than ``z`` sd of that gap, with no other optimum within ``z`` sd of the
    best; ``ambiguous`` when all that holds but another optimum fits as well (the data need
    two lobes and fix their distribution, not their split); ``one_lobe`` otherwise (the fit
    collapsed onto one lobe, or the two are within the noise of each other).

    ``fit_kwargs`` are :func:`fit_two_lobe`'s (``min_count``, ``albedo_response``,
    ``albedo_lobes``, ``fit_single_scatter``, ``normal_sigma_rad``).

    Returns
    -------
    dict: ``verdict``, ``resolved`` (``verdict == "two_lobes"``), ``reason`` (a sentence),
    ``z``, ``blocks`` (bands used), ``sd`` (None for the two-lobe entries when the fit
    collapsed), ``separation``, ``minor_weight``, ``residual_two``, ``residual_one``,
    ``cost_gap_one_lobe`` and ``rivals`` (the optima within the noise of the best).
    """
    if samples.pixel_index is None or samples.shape is None:
        raise ValueError("lobe_resolution needs samples from observed_lobe (pixel positions)")
    kw = {k: v for k, v in fit_kwargs.items() if k not in ("init", "single_lobe", "eta")}
    prob = _LobeProblem(samples, min_count=kw.get("min_count", 10), albedo_response=kw.get("albedo_response"),
                        albedo_lobes=kw.get("albedo_lobes"), fit_single_scatter=kw.get("fit_single_scatter", True),
                        normal_sigma_rad=kw.get("normal_sigma_rad", 0.0))
    total = int(np.prod(samples.shape))
    band = (samples.pixel_index.astype(np.int64) * blocks) // max(total, 1)
    # Each leave-one-out estimate is one Gauss-Newton step from the full fit (the linearized
    # jackknife): the lobe values at the fit and at its finite-difference neighbours are
    # computed once and shared by every subset.
    p_two = np.array([two.m1, two.m2, two.w, two.single_scatter_scale])
    p_one = np.array([one.m1, one.m1, 1.0, one.single_scatter_scale])
    h_two = [(0, 1e-4), (1, 1e-4), (2, -1e-3 if two.w + 1e-3 > 1.0 else 1e-3)]
    h_one = [((0, 1), 1e-4)]
    if prob.fit_ss:
        h_two.append((3, 1e-3))
        h_one.append(((3,), 1e-3))
    base_two, base_one = prob.lobe(p_two), prob.lobe(p_one)
    steps_two = []
    for j, h in h_two:
        q = p_two.copy()
        q[j] += h
        steps_two.append((q, h, base_two if j == 3 else prob.lobe(q)))
    steps_one = []
    for js, h in h_one:
        q = p_one.copy()
        q[list(js)] += h
        steps_one.append((q, h, base_one if js == (3,) else prob.lobe(q)))

    def gn_step(p0, base, steps, data):
        r = prob.resid(p0, data, base)
        jac = np.stack([(prob.resid(q, data, lobe) - r) / h for q, h, lobe in steps], axis=1)
        delta = np.linalg.lstsq(jac, -r, rcond=None)[0]
        return delta

    def cost(p, lobe, data):
        return 0.5 * float(np.sum(prob.resid(p, data, lobe) ** 2))

    rows: list[tuple[float, float, float, float]] = []
    subsets: list[dict[str, np.ndarray]] = []
    for k in range(blocks):
        keep = band != k
        if keep.all() or not keep.any():
            continue
        data = prob.data(keep)
        if int(data["ok"].sum()) < 5:
            continue
        d2 = gn_step(p_two, base_two, steps_two, data)
        d1 = gn_step(p_one, base_one, steps_one, data)
        rows.append((p_two[0] + d2[0], p_two[1] + d2[1], p_two[2] + d2[2], p_one[0] + d1[0]))
        subsets.append(data)
    n = len(rows)
    sep, minor = two.m1 - two.m2, min(two.w, 1.0 - two.w)
    out: dict[str, Any] = {"z": z, "blocks": n, "separation": round(sep, 6), "minor_weight": round(minor, 6),
                           "residual_two": round(two.residual, 6), "residual_one": round(one.residual, 6)}
    if n < 4:
        out.update(resolved=False, verdict="one_lobe", sd=None,
                   reason=f"only {n} of {blocks} jackknife bands had data: too little to judge two lobes")
        return out
    collapsed = sep <= 0.01 * two.m1 or minor <= 1e-3
    a = np.asarray(rows, dtype=np.float64)
    a = np.concatenate([a[:, :3], (a[:, 0] - a[:, 1])[:, None], a[:, 3:]], axis=1)
    sd = np.sqrt((n - 1) / n * np.sum((a - a.mean(axis=0)) ** 2, axis=0))
    names = ("m1", "m2", "w", "m1_minus_m2", "m_single")
    out["sd"] = {k: (None if collapsed and k != "m_single" else round(float(v), 6)) for k, v in zip(names, sd)}
    # the other local optima of the two-lobe fit (its other starting points) that differ from
    # the best by more than z sd in a parameter; and the one-lobe fit
    alts = [c for c in two.minima
            if any(abs(c[k] - getattr(two, k)) > max(z * sd[i], 1e-4) for i, k in enumerate(("m1", "m2", "w")))]
    alt_p = [np.array([c["m1"], c["m2"], c["w"], c["beta"]]) for c in alts]
    alt_lobe = [prob.lobe(q) for q in alt_p]
    full = prob.data()
    c_two = cost(p_two, base_two, full)
    gaps_full = [cost(p_one, base_one, full) - c_two] + [cost(q, lb, full) - c_two for q, lb in zip(alt_p, alt_lobe)]
    gaps = []
    for data in subsets:
        ck = cost(p_two, base_two, data)
        gaps.append([cost(p_one, base_one, data) - ck] + [cost(q, lb, data) - ck for q, lb in zip(alt_p, alt_lobe)])
    g = np.asarray(gaps, dtype=np.float64)
    g_sd = np.sqrt((n - 1) / n * np.sum((g - g.mean(axis=0)) ** 2, axis=0))
    # the one lobe fits worse than the two by more than the data's own scatter of that gap
    needs_two = gaps_full[0] > z * g_sd[0]
    out["cost_gap_one_lobe"] = {"gap": round(gaps_full[0], 8), "sd": round(float(g_sd[0]), 8)}
    rivals = [{**{k: round(v, 5) for k, v in a.items() if k in ("m1", "m2", "w")},
               "cost_gap": round(gf, 8), "sd": round(float(gs), 8)}
              for a, gf, gs in zip(alts, gaps_full[1:], g_sd[1:]) if gf <= z * gs]
    sep_ok = not collapsed and sep >= z * sd[3]
    w_ok = not collapsed and minor >= z * sd[2]
    out["resolved"] = bool(sep_ok and w_ok and needs_two and not rivals)
    out["verdict"] = ("two_lobes" if out["resolved"] else
                      "ambiguous" if sep_ok and w_ok and needs_two else "one_lobe")
    if rivals:
        out["rivals"] = rivals
    if out["verdict"] == "ambiguous":
        r = rivals[0]
        out["reason"] = (f"the data need two lobes but do not determine them: m1 {two.m1:.4f}, m2 {two.m2:.4f}, "
                         f"w {two.w:.3f} and m1 {r['m1']:.4f}, m2 {r['m2']:.4f}, w {r['w']:.3f} fit equally well "
                         f"(cost gap {r['cost_gap']:.2e}, within {z:g} sd {r['sd']:.2e}); the reported lobes are "
                         "the better fit, and their distribution, not the split, is what the data show")
    elif not collapsed and not needs_two:
        out["reason"] = (f"two lobes are not resolvable at this noise: one lobe of m = {one.m1:.4f} "
                         f"(sd {sd[4]:.4f}) fits within the data's scatter (cost gap {gaps_full[0]:.2e}, "
                         f"sd {g_sd[0]:.2e})")
    elif collapsed:
        # two lobes that coincide, or one with no weight: their parameters have no
        # deviation to speak of (the problem is singular there)
        out["reason"] = (f"two lobes are not resolvable at this noise: the best two-lobe fit is one lobe "
                         f"(m1 - m2 = {sep:.4f}, smaller weight {minor:.3f}); one lobe of m = {one.m1:.4f} "
                         f"(sd {sd[4]:.4f}) describes the data")
    elif out["resolved"]:
        out["reason"] = (f"two lobes resolved: m1 - m2 = {sep:.4f} (sd {sd[3]:.4f}), smaller weight "
                         f"{minor:.3f} (sd {sd[2]:.3f})")
    else:
        why = []
        if not sep_ok:
            why.append(f"m1 - m2 = {sep:.4f} is within {z:g} sd ({sd[3]:.4f})")
        if not w_ok:
            why.append(f"the smaller weight {minor:.3f} is within {z:g} sd ({sd[2]:.3f})")
        out["reason"] = ("two lobes are not resolvable at this noise (" + "; ".join(why)
                         + f"): one lobe of m = {one.m1:.4f} (sd {sd[4]:.4f}) describes the data")
    return out


def fit_brdf(
    point_specular: np.ndarray,
    normals: np.ndarray,
    specular_albedo: np.ndarray,
    *,
    light: Sequence[float],
    view: Sequence[float] = (0.0, 0.0, 1.0),
    irradiance: float = 1.0,
    single_scatter_albedo: np.ndarray | float = 0.0,
    eta: float = brdf.DEFAULT_ETA,
    mask: np.ndarray | None = None,
    normal_noise_rad: float = 0.0,
    resolve: bool = True,
    **kwargs: Any,
) -> BrdfFit:
    """Fit the two-lobe Beckmann BRDF to a point-lit polarization-difference image.

    Parameters are those of :func:`observed_lobe` (``bin_deg``, ``max_theta_deg``,
    ``max_pixels`` through ``kwargs``) plus ``min_count``, ``init``, ``albedo_response`` and
    ``albedo_lobes`` for :func:`fit_two_lobe`, and ``normal_noise_rad``: the normals' random
    error per axis (e.g. :func:`normal_noise_sigma`); when > 0 the pixels are binned by their
    :func:`posterior_normals` and the fit models the posterior spread (errors in variables:
    at realistic noise the measured lobe is otherwise some 15 % too wide in its narrow lobe).
    With ``resolve`` (default) a two-lobe fit is judged by :func:`lobe_resolution`: where the
    data do not resolve two lobes the one-lobe fit is returned (``m1 = m2``, ``w = 1``) with
    the reason in ``notes``; either way ``sigma`` holds the jackknife's deviations and
    ``resolution`` the verdict.

    Returns
    -------
    BrdfFit

    Examples
    --------
    >>> rng = np.random.default_rng(0)
    >>> t = np.radians(rng.uniform(0, 25, (64, 64))); a = rng.uniform(0, 2 * np.pi, (64, 64))
    >>> n = np.stack([np.sin(t) * np.cos(a), np.sin(t) * np.sin(a), np.cos(t)], -1)
    >>> l, v = np.array([0.0, 0.0, 1.0]), np.array([0.0, 0.0, 1.0])
    >>> lobes = [{"m": 0.15, "weight": 0.88}, {"m": 0.05, "weight": 0.12}]
    >>> s = brdf.specular_two_lobe(n, l, v, lobes) * n[..., 2]
    >>> fit = fit_brdf(s, n, np.ones((64, 64)), light=l)
    >>> round(fit.m1, 3), round(fit.m2, 3), round(fit.w, 2)
    (0.15, 0.05, 0.88)
    """
    fit_keys = {"min_count", "init", "albedo_response", "albedo_lobes", "fit_single_scatter", "single_lobe"}
    if not (math.isfinite(float(normal_noise_rad)) and 0.0 <= float(normal_noise_rad) < 0.2):
        raise ValueError(f"normal_noise_rad must be in [0, 0.2) radians, got {normal_noise_rad!r}")
    normals, spread = posterior_normals(normals, float(normal_noise_rad), mask)
    samples = observed_lobe(point_specular, normals, specular_albedo, light=light, view=view,
                            irradiance=irradiance, single_scatter_albedo=single_scatter_albedo, eta=eta,
                            mask=mask, **{k: v for k, v in kwargs.items() if k not in fit_keys})
    fit_kw = {"eta": eta, "normal_sigma_rad": spread, **{k: v for k, v in kwargs.items() if k in fit_keys}}
    two = fit_two_lobe(samples, **fit_kw)
    if fit_kw.get("single_lobe") or not resolve:
        return two
    one_kw = {k: v for k, v in fit_kw.items() if k not in ("single_lobe", "init")}
    one = fit_two_lobe(samples, single_lobe=True, **one_kw)
    res = lobe_resolution(samples, two, one, **one_kw)
    two_lobes = res.get("verdict") in ("two_lobes", "ambiguous")
    chosen = two if two_lobes else one
    chosen.resolution = res
    if res["sd"] is not None:  # the jackknife's deviations replace the Jacobian's
        sd = res["sd"]
        chosen.sigma = ({"m1": sd["m1"], "m2": sd["m2"], "w": sd["w"]} if two_lobes
                        else {"m1": sd["m_single"], "m2": sd["m_single"], "w": 0.0})
    if not res["resolved"]:
        chosen.notes = [*chosen.notes, res["reason"]]
    return chosen


def single_scatter_albedo(
    full_reflectance: np.ndarray, *, constant: float | None = None, eta: float = brdf.DEFAULT_ETA
) -> tuple[np.ndarray, float]:
    """Single-scattering albedo map by SPEC section 5's rule.

    Parameters
    ----------
    full_reflectance : (H, W) array
        Polarization-preserving full-on reflectance: the polarization-difference full-on
        image over the full-on radiance of a white Lambertian diffuser.
    constant : float, optional
        The average hemispherical specular reflectance of a dielectric subtracted from it;
        default ``brdf.hemispherical_fresnel_average(eta)`` (0.066 at eta = 1.33; the paper
        quotes about 0.063).

    Returns
    -------
    (map, constant): ``max(full_reflectance - constant, 0)`` and the constant used.

    Examples
    --------
    >>> m, c = single_scatter_albedo(np.full((2, 2), 0.1))
    >>> round(c, 3), round(float(m[0, 0]), 3)
    (0.066, 0.034)
    """
    c = brdf.hemispherical_fresnel_average(eta) if constant is None else float(constant)
    if not (math.isfinite(c) and c >= 0):
        raise ValueError(f"constant must be a finite number >= 0, got {constant!r}")
    r = np.asarray(full_reflectance)
    dtype = np.float32 if r.dtype == np.float32 else np.float64
    return np.maximum(r.astype(dtype) - dtype(c), 0).astype(dtype), c
