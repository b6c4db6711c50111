"""The two-lobe Beckmann fit (services.brdf_fit) on analytic point-lit patches with the paper's
Table 1 values, with a single-scattering layer, and on a simulated session; the
single-scattering albedo rule of SPEC section 5."""

from __future__ import annotations

import numpy as np
import pytest

from services import brdf
from services import brdf_fit as BF

TABLE1 = {"forehead": (0.150, 0.050, 0.88), "cheek": (0.150, 0.125, 0.60),
          "nose": (0.100, 0.075, 0.80), "chin": (0.125, 0.100, 0.90)}
L_FLASH = np.array([0.139173, 0.0, 0.990268])
V = np.array([0.0, 0.0, 1.0])


def _patch(size: int = 96, max_tilt_deg: float = 28.0, seed: int = 0):
    rng = np.random.default_rng(seed)
    t = np.radians(max_tilt_deg * np.sqrt(rng.uniform(0, 1, (size, size))))
    a = rng.uniform(0, 2 * np.pi, (size, size))
    n = np.stack([np.sin(t) * np.cos(a), np.sin(t) * np.sin(a), np.cos(t)], -1)
    rho = rng.uniform(0.5, 1.0, (size, size))
    return n, rho


def _render(n, rho, lobes, ss=0.0):
    nl = np.maximum(n @ L_FLASH, 0)
    return rho * brdf.specular_two_lobe(n, L_FLASH, V, lobes) * nl + ss * nl / np.pi


@pytest.mark.parametrize("region", sorted(TABLE1))
def test_fit_brdf_recovers_table1_regions(region):
    m1, m2, w = TABLE1[region]
    lobes = [{"m": m1, "weight": w}, {"m": m2, "weight": 1 - w}]
    n, rho = _patch()
    fit = BF.fit_brdf(_render(n, rho, lobes), n, rho, light=L_FLASH)
    assert fit.m1 == pytest.approx(m1, rel=0.01)
    assert fit.m2 == pytest.approx(m2, rel=0.01)
    assert fit.w == pytest.approx(w, rel=0.01)
    assert fit.residual < 1e-3
    assert fit.lobes[0]["weight"] + fit.lobes[1]["weight"] == pytest.approx(1.0)
    brdf.validate_lobes(fit.lobes)


def test_fit_brdf_models_the_single_scattering_layer():
    m1, m2, w = TABLE1["forehead"]
    lobes = [{"m": m1, "weight": w}, {"m": m2, "weight": 1 - w}]
    n, rho = _patch(seed=1)
    image = _render(n, rho, lobes, ss=0.03)
    # the measured rho_ss is 2 % off: modelled with a free scale, the lobes stay right
    fit = BF.fit_brdf(image, n, rho, light=L_FLASH, single_scatter_albedo=0.0306)
    assert fit.single_scatter_scale == pytest.approx(0.03 / 0.0306, rel=0.01)
    assert fit.m1 == pytest.approx(m1, rel=0.02) and fit.m2 == pytest.approx(m2, rel=0.02)
    rigid = BF.fit_brdf(image, n, rho, light=L_FLASH, single_scatter_albedo=0.0306, fit_single_scatter=False)
    assert abs(rigid.m1 / m1 - 1) > abs(fit.m1 / m1 - 1)


def test_fit_brdf_reports_confidence_and_table():
    n, rho = _patch(seed=2)
    lobes = [{"m": 0.15, "weight": 0.88}, {"m": 0.05, "weight": 0.12}]
    rng = np.random.default_rng(3)
    image = _render(n, rho, lobes) * (1 + 0.02 * rng.standard_normal(n.shape[:2]))
    fit = BF.fit_brdf(image, n, rho, light=L_FLASH)
    conf = fit.confidence()
    assert set(conf) == {"m1", "m2", "w"} and all(0 < v < 0.2 for v in conf.values())
    t = fit.table
    assert len(t["theta_h_deg"]) == len(t["d_measured"]) == len(t["d_fit"]) == len(t["count"])
    assert fit.theta_max_deg > 20


def test_fit_brdf_refuses_too_little_data():
    n = np.zeros((8, 8, 3))
    n[..., 2] = 1.0  # one half-angle only
    with pytest.raises(ValueError, match="too few usable half-angle bins"):
        BF.fit_brdf(np.ones((8, 8)), n, np.ones((8, 8)), light=L_FLASH)
    with pytest.raises(ValueError, match="must agree"):
        BF.observed_lobe(np.ones((8, 8)), n[:4], np.ones((8, 8)), light=L_FLASH)


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_single_scatter_albedo_rule(dtype):
    r = np.array([[0.05, 0.10]], dtype)
    m, c = BF.single_scatter_albedo(r)
    assert c == pytest.approx(brdf.hemispherical_fresnel_average(1.33)) and 0.065 < c < 0.067
    assert m.dtype == dtype and m[0, 0] == 0 and m[0, 1] == pytest.approx(0.10 - c, rel=1e-5)
    m2, c2 = BF.single_scatter_albedo(r, constant=0.063)
    assert c2 == 0.063 and m2[0, 1] == pytest.approx(0.037, rel=1e-5)
    with pytest.raises(ValueError, match="constant"):
        BF.single_scatter_albedo(r, constant=-1.0)


def _skin_normals(n: int = 192, seed: int = 5) -> np.ndarray:
    from services.simulate import normals_from_height
    from services.skin import generate_skin

    return normals_from_height(generate_skin(n, region="forehead", seed=seed), 7.0).astype(np.float64)


def _jitter(normals: np.ndarray, sigma_rad: float, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    p = normals[..., :2] / normals[..., 2:] + rng.normal(0.0, sigma_rad, normals[..., :2].shape)
    out = np.concatenate([p, np.ones(p.shape[:-1] + (1,))], axis=-1)
    return out / np.linalg.norm(out, axis=-1, keepdims=True)


def test_normal_noise_sigma_measures_the_added_noise():
    n = _skin_normals()
    assert BF.normal_noise_sigma(n) < np.radians(0.1)  # a height field's normals: no curl
    for deg in (0.5, 1.5):
        est = BF.normal_noise_sigma(_jitter(n, np.radians(deg), seed=1))
        assert est == pytest.approx(np.radians(deg), rel=0.1)


def test_errors_in_variables_fit_undoes_the_normal_noise():
    # Forehead lobes rendered on true normals; fitted on normals with 1.3 deg noise (what the
    # led-sphere gives at realistic camera noise). The plain fit widens the narrow lobe.
    n = _skin_normals(256)
    lobes = [{"m": 0.15, "weight": 0.88}, {"m": 0.05, "weight": 0.12}]
    s = brdf.specular_two_lobe(n, L_FLASH, V, lobes) * np.maximum(n @ L_FLASH, 0.0)
    noisy = _jitter(n, np.radians(1.3), seed=2)
    sigma = BF.normal_noise_sigma(noisy)
    plain = BF.fit_brdf(s, noisy, np.ones(s.shape), light=L_FLASH)
    eiv = BF.fit_brdf(s, noisy, np.ones(s.shape), light=L_FLASH, normal_noise_rad=sigma)
    # Measured on this patch: plain m2 0.071 (+42 %); errors in variables m1 0.146, m2 0.0529,
    # w 0.917 (within 6 %; the session benchmark, where the prior is closer to Gaussian, within 3.2 %).
    assert plain.m2 > 1.3 * 0.05
    assert eiv.m1 == pytest.approx(0.15, rel=0.05)
    assert eiv.m2 == pytest.approx(0.05, rel=0.07)
    assert eiv.w == pytest.approx(0.88, rel=0.05)
    assert abs(eiv.m2 / 0.05 - 1) < 0.2 * abs(plain.m2 / 0.05 - 1)
    assert eiv.normal_sigma_rad > 0 and "d_fit_observed" in eiv.table
    with pytest.raises(ValueError, match="normal_noise_rad"):
        BF.fit_brdf(s, noisy, np.ones(s.shape), light=L_FLASH, normal_noise_rad=float("nan"))


def _noisy_fit(region: str, normal_noise_deg: float, seed: int, size: int = 96):
    """A point-lit patch with 1 % image noise whose normals are measured with Gaussian error."""
    m1, m2, w = TABLE1[region]
    lobes = [{"m": m1, "weight": w}, {"m": m2, "weight": 1 - w}]
    n, rho = _patch(size=size, seed=seed)
    rng = np.random.default_rng(seed + 100)
    image = _render(n, rho, lobes) * (1 + 0.01 * rng.standard_normal(n.shape[:2]))
    sigma = np.radians(normal_noise_deg)
    measured = n.copy()
    measured[..., :2] += sigma * rng.standard_normal(n.shape[:2] + (2,))
    measured /= np.linalg.norm(measured, axis=-1, keepdims=True)
    return BF.fit_brdf(image, measured, rho, light=L_FLASH, normal_noise_rad=sigma)


@pytest.mark.parametrize("region", sorted(TABLE1))
def test_noise_free_near_equal_lobes_are_resolved(region):
    m1, m2, w = TABLE1[region]
    lobes = [{"m": m1, "weight": w}, {"m": m2, "weight": 1 - w}]
    n, rho = _patch()
    fit = BF.fit_brdf(_render(n, rho, lobes), n, rho, light=L_FLASH)
    res = fit.resolution
    assert res["resolved"] and res["blocks"] == 16
    assert res["separation"] == pytest.approx(m1 - m2, rel=0.02)
    # the jackknife's deviations are those of exact data: far below the separation
    assert res["sd"]["m1_minus_m2"] < 0.02 * (m1 - m2)
    assert fit.sigma == {k: res["sd"][k] for k in ("m1", "m2", "w")}
    assert not any("not resolvable" in note for note in fit.notes)


@pytest.mark.parametrize("region", ["nose", "chin", "cheek"])
def test_near_equal_lobes_at_two_degrees_of_normal_noise_give_one_lobe_and_say_so(region):
    m1, m2, w = TABLE1[region]
    fit = _noisy_fit(region, 2.0, seed=0)
    assert not fit.resolution["resolved"]
    assert fit.m1 == fit.m2 and fit.w == 1.0  # the one-lobe fit, not a guess at two
    assert any(note.startswith("two lobes are not resolvable at this noise") for note in fit.notes)
    assert fit.sigma["m1"] == fit.resolution["sd"]["m_single"] > 0 and fit.sigma["w"] == 0.0
    # the one lobe describes the true distribution where the data are (0 to 12 degrees)
    theta = np.radians(np.linspace(0.0, 12.0, 25))
    ratio = BF._mix(theta, fit.m1, fit.m1, 1.0) / BF._mix(theta, m1, m2, w)
    assert np.all(np.abs(ratio - 1) < 0.25)


def test_well_separated_lobes_stay_resolved_at_noise():
    fit = _noisy_fit("forehead", 1.5, seed=0, size=128)
    res = fit.resolution
    assert res["verdict"] == "two_lobes" and res["resolved"] and "rivals" not in res
    assert res["separation"] > 10 * res["sd"]["m1_minus_m2"]
    assert res["cost_gap_one_lobe"]["gap"] > 3 * res["cost_gap_one_lobe"]["sd"]
    assert fit.m2 < 0.5 * fit.m1 and fit.notes == []


def test_lobe_resolution_flags_rival_optima_that_fit_as_well():
    """A rival optimum that describes the same distribution with other parameters (here the
    two lobes' labels exchanged, the same D) makes the verdict ``ambiguous``; a rival on the
    w profile 30 jackknife deviations away fits measurably worse and is not a rival."""
    from scipy.optimize import least_squares

    m1, m2, w = TABLE1["cheek"]
    lobes = [{"m": m1, "weight": w}, {"m": m2, "weight": 1 - w}]
    n, rho = _patch(size=96, seed=0)
    image = _render(n, rho, lobes) * (1 + 0.01 * np.random.default_rng(100).standard_normal(n.shape[:2]))
    s = BF.observed_lobe(image, n, rho, light=L_FLASH)
    two, one = BF.fit_two_lobe(s), BF.fit_two_lobe(s, single_lobe=True)
    assert BF.lobe_resolution(s, two, one)["verdict"] == "two_lobes"
    sd_w = BF.lobe_resolution(s, two, one)["sd"]["w"]
    same = {"m1": two.m2, "m2": two.m1, "w": 1.0 - two.w, "beta": two.single_scatter_scale, "cost": 0.0}
    two.minima = [same]
    res = BF.lobe_resolution(s, two, one)
    assert res["verdict"] == "ambiguous" and not res["resolved"]
    assert res["rivals"][0]["m1"] == pytest.approx(two.m2, abs=1e-5)
    assert "do not determine them" in res["reason"]
    prob = BF._LobeProblem(s, min_count=10, albedo_response=None, albedo_lobes=None, fit_single_scatter=True,
                           normal_sigma_rad=0.0)
    full = prob.data()
    w_far = two.w - 30 * sd_w
    r = least_squares(lambda q: prob.resid(np.array([q[0], q[1], w_far, q[2]]), full), [two.m1, two.m2, 1.0])
    two.minima = [{"m1": r.x[0], "m2": r.x[1], "w": w_far, "beta": r.x[2], "cost": r.cost}]
    assert BF.lobe_resolution(s, two, one)["verdict"] == "two_lobes"


def test_jackknife_deviation_is_the_spread_over_independent_captures():
    """Eight captures of the forehead lobes with 1 degree of normal noise: the reported
    deviation of each parameter is within a factor 2.5 of the spread of the fits (measured:
    the spread is 1.2x (m1), 1.9x (m2) and 1.7x (w) the median reported deviation)."""
    fits = [_noisy_fit("forehead", 1.0, seed=s) for s in range(8)]
    assert all(f.resolution["resolved"] for f in fits)
    for k in ("m1", "m2", "w"):
        spread = float(np.std([getattr(f, k) for f in fits], ddof=1))
        reported = float(np.median([f.sigma[k] for f in fits]))
        assert 1 / 2.5 < spread / reported < 2.5, (k, spread, reported)


def test_lobe_resolution_needs_pixel_positions():
    n, rho = _patch(size=32)
    lobes = [{"m": 0.15, "weight": 0.88}, {"m": 0.05, "weight": 0.12}]
    s = BF.observed_lobe(_render(n, rho, lobes), n, rho, light=L_FLASH)
    two = BF.fit_two_lobe(s)
    s.pixel_index = None
    with pytest.raises(ValueError, match="pixel positions"):
        BF.lobe_resolution(s, two, two)
