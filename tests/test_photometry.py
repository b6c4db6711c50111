"""Photometric normals and albedos (services.photometry): photometric stereo on analytic data
and on DiLiGenT's ball, Ma et al.'s gradient estimators, the per-rig correction, the
single-scattering separation on a simulated patch, the integrable projection."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from services import brdf
from services import photometry as P
from services.photometry import calibration

DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"
BALL = DATA / "diligent" / "ballPNG"


def _random_normals(n: int, max_tilt_deg: float, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    t = np.radians(rng.uniform(0, max_tilt_deg, n))
    a = rng.uniform(0, 2 * np.pi, n)
    return np.stack([np.sin(t) * np.cos(a), np.sin(t) * np.sin(a), np.cos(t)], -1)


def _lights(k: int, seed: int = 1, max_tilt_deg: float = 60.0) -> np.ndarray:
    return _random_normals(k, max_tilt_deg, seed)


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
@pytest.mark.parametrize("shape", [(4, 5), (7, 3)])
def test_photometric_stereo_lambertian_exact(dtype, shape):
    n = _random_normals(shape[0] * shape[1], 30.0).reshape(shape + (3,))
    albedo = np.linspace(0.2, 0.9, n[..., 0].size).reshape(shape)
    L = _lights(12, max_tilt_deg=45.0)
    imgs = (albedo * np.einsum("hwc,kc->khw", n, L)).astype(dtype)
    assert np.all(imgs > 0)  # no shadows: least squares is exact
    est, rho = P.photometric_stereo(imgs, L)
    assert est.dtype == dtype and rho.dtype == dtype
    tol = 1e-3 if dtype == np.float32 else 1e-8
    assert P.angular_error_deg(est, n).max() < tol * 50
    np.testing.assert_allclose(rho, albedo, rtol=tol * 10)


def test_photometric_stereo_colour_intensities_and_mask():
    n = _random_normals(20, 30.0).reshape(4, 5, 3)
    L = _lights(8)
    inten = np.linspace(0.5, 2.0, 8)[:, None] * np.array([1.0, 0.8, 0.6])
    shade = np.maximum(np.einsum("hwc,kc->khw", n, L), 0)
    imgs = shade[..., None] * inten[:, None, None, :] * np.array([0.5, 0.4, 0.3])
    mask = np.ones((4, 5), bool)
    mask[0, 0] = False
    est, rho = P.photometric_stereo(imgs, L, intensities=inten, mask=mask)
    assert rho.shape == (4, 5, 3)
    assert P.angular_error_deg(est, n, mask).max() < 1e-6
    np.testing.assert_allclose(rho[mask], np.broadcast_to([0.5, 0.4, 0.3], (19, 3)), rtol=1e-6)
    assert np.all(est[0, 0] == [0, 0, 1]) and np.all(rho[0, 0] == 0)


def test_photometric_stereo_rejects_bad_arguments():
    with pytest.raises(ValueError, match="directions"):
        P.photometric_stereo(np.ones((4, 2, 2)), np.ones((3, 3)))
    with pytest.raises(ValueError, match="at least 3"):
        P.photometric_stereo(np.ones((2, 2, 2)), np.ones((2, 3)))
    with pytest.raises(ValueError, match="dark_fraction"):
        P.robust_photometric_stereo(np.ones((4, 2, 2)), _lights(4), dark_fraction=1.5)


def test_robust_photometric_stereo_ignores_shadows_and_highlights():
    n = _random_normals(64, 35.0, seed=3).reshape(8, 8, 3)
    L = _lights(40, seed=4)
    dots = np.einsum("hwc,kc->khw", n, L)
    imgs = 0.6 * np.maximum(dots, 0.0)
    # a mirror-like highlight for each pixel's best-aligned light
    best = np.argmax(dots, axis=0)
    np.put_along_axis(imgs, best[None], np.take_along_axis(imgs, best[None], 0) + 3.0, axis=0)
    ls, _ = P.photometric_stereo(imgs, L)
    rob, rho = P.robust_photometric_stereo(imgs, L)
    assert P.angular_error_deg(ls, n).mean() > 2.0
    assert P.angular_error_deg(rob, n).max() < 0.05
    np.testing.assert_allclose(rho, 0.6, rtol=1e-3)


@pytest.fixture(scope="module")
def ball():
    if not BALL.is_dir():
        pytest.skip(f"real data not available: {BALL} is absent (a clone outside the workplace)")
    import cv2
    import scipy.io

    lights = np.loadtxt(BALL / "light_directions.txt")
    inten = np.loadtxt(BALL / "light_intensities.txt")
    names = (BALL / "filenames.txt").read_text().split()
    mask = cv2.imread(str(BALL / "mask.png"), cv2.IMREAD_UNCHANGED)
    mask = (mask[..., 0] if mask.ndim == 3 else mask) > 0
    gt = scipy.io.loadmat(str(BALL / "Normal_gt.mat"))["Normal_gt"]
    imgs = np.empty((len(names),) + mask.shape, np.float32)
    for i, name in enumerate(names):
        im = cv2.imread(str(BALL / name), cv2.IMREAD_UNCHANGED)
        assert im.dtype == np.uint16
        rgb = im[..., ::-1].astype(np.float32) / 65535.0 / inten[i].astype(np.float32)
        imgs[i] = rgb @ P.LUMA.astype(np.float32)
    return imgs, lights, mask, gt


def test_diligent_ball_axes_match_the_spec_frame(ball):
    _, _, mask, gt = ball
    ys, xs = np.nonzero(mask)
    cy, cx, r = int(ys.mean()), int(xs.mean()), (ys.max() - ys.min()) // 4
    assert gt[cy - r, cx, 1] > 0.4  # up in the image is +y
    assert gt[cy, cx + r, 0] > 0.4  # right is +x
    assert gt[cy, cx, 2] > 0.95  # towards the camera is +z


def test_diligent_ball_least_squares_matches_published(ball):
    imgs, lights, mask, gt = ball
    est, _ = P.photometric_stereo(imgs, lights, mask=mask)
    err = float(P.angular_error_deg(est, gt, mask).mean())
    assert abs(err - 4.10) <= 0.2, err


def test_diligent_ball_robust_variant(ball):
    imgs, lights, mask, gt = ball
    est, _ = P.robust_photometric_stereo(imgs, lights, mask=mask)
    err = float(P.angular_error_deg(est, gt, mask).mean())
    assert err <= 2.5, err


def test_olat_to_gradients_weights_and_complements():
    dirs = P.normalize(np.array([[1.0, 0, 1], [0, -1.0, 1], [0, 0, 1.0]]))
    imgs = np.array([1.0, 2.0, 4.0])[:, None, None] * np.ones((3, 2, 2))
    g = P.olat_to_gradients(imgs, dirs)
    assert g["full_on"][0, 0] == pytest.approx(7.0)
    w = 0.5 * (1 + dirs)
    for k, axis in enumerate("xyz"):
        assert g[f"gradient_{axis}"][0, 0] == pytest.approx(float(w[:, k] @ [1, 2, 4]))
        assert g[f"gradient_{axis}"][0, 0] + g[f"gradient_{axis}_inv"][0, 0] == pytest.approx(7.0)


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_specular_normals_ideal_sphere_is_the_half_vector(dtype):
    n = _random_normals(30, 30.0).reshape(5, 6, 3)
    v = np.array([0.0, 0.0, 1.0])
    r = 2 * (n @ v)[..., None] * n - v
    full = np.ones((5, 6), dtype)
    grads = [(0.5 * (1 + r[..., k])).astype(dtype) for k in range(3)]
    comps = [(0.5 * (1 - r[..., k])).astype(dtype) for k in range(3)]
    for c in (None, comps):
        est = P.specular_normals(full, grads, complements=c)
        assert est.dtype == dtype
        assert P.angular_error_deg(est, n).max() < (1e-3 if dtype == np.float32 else 1e-9)


def test_diffuse_normals_lambertian_sphere():
    n = _random_normals(30, 50.0).reshape(5, 6, 3)
    full = np.full((5, 6), 0.4)
    grads = [0.4 * (0.5 + n[..., k] / 3) for k in range(3)]
    assert P.angular_error_deg(P.diffuse_normals(full, grads), n).max() < 1e-9


def test_calibrate_rig_sphere_matches_brute_force_integration():
    # Gauss-Laguerre half-vector quadrature against a dense Fibonacci sphere.
    normals = P.normalize(np.array([[0.0, 0.0, 1.0], [0.3, -0.2, 0.93]]))
    v = np.array([0.0, 0.0, 1.0])
    ours = calibration._sphere_forward("specular", normals, v, brdf.DEFAULT_LOBES, 1.33)
    m = 400_000
    j = np.arange(m) + 0.5
    z = 1 - 2 * j / m
    rr = np.sqrt(1 - z * z)
    ph = j * math.pi * (3 - math.sqrt(5))
    L = np.stack([rr * np.cos(ph), rr * np.sin(ph), z], -1)
    for i, n in enumerate(normals):
        f = brdf.specular_two_lobe(n[None], L, v[None], brdf.DEFAULT_LOBES) * np.maximum(L @ n, 0) * (4 * math.pi / m)
        ref = np.array([f.sum(), *(f @ (0.5 * (1 + L)))])
        np.testing.assert_allclose(ours[i], ref, rtol=2e-3)


def test_calibration_corrects_the_dome12_bias():
    from services.rigs import load_rig

    lights = load_rig("dome12").lights
    cal = P.calibrate_rig(lights, grid=31)
    n = _random_normals(400, 30.0, seed=5)
    v = np.array([0.0, 0.0, 1.0])
    # the forward model rendered independently, with more samples per source
    out = calibration._discrete_forward("specular", n, v, cal.lobes, cal.eta, calibration._rig_samples(lights, 500))
    raw = P.normalize(P.normalize(2 * out[:, 1:] - out[:, :1]) + v)
    before = P.angular_error_deg(raw, n).mean()
    after = P.angular_error_deg(cal.correct(raw, "specular"), n)
    assert before > 2.0
    assert after.mean() < 0.1 and after.max() < 1.0
    assert cal.valid_tilt_deg("specular") > 35


def test_channel_weights_favour_the_quiet_channel():
    par = np.ones((4, 4, 3)) * [0.6, 0.4, 0.2]
    w = P.channel_weights(par, par)
    assert w.sum() == pytest.approx(1.0) and w[2] > w[1] > w[0]


def test_integrable_normals_keeps_a_gradient_field_and_halves_noise():
    yy, xx = np.mgrid[0:48, 0:40].astype(np.float64)
    z = 3 * np.cos(np.pi * (xx + 0.5) / 40 * 2) * np.cos(np.pi * (yy + 0.5) / 48 * 3)
    zp = np.pad(z, 1, mode="symmetric")
    dc = (zp[1:-1, 2:] - zp[1:-1, :-2]) / 2
    dr = (zp[2:, 1:-1] - zp[:-2, 1:-1]) / 2
    n = P.normalize(np.stack([-dc, dr, np.ones_like(z)], -1))
    assert P.angular_error_deg(P.integrable_normals(n), n).max() < 1e-6
    rng = np.random.default_rng(0)
    noisy = P.normalize(n + rng.normal(0, 0.02, n.shape) * [1, 1, 0])
    before = P.angular_error_deg(noisy, n).mean()
    after = P.angular_error_deg(P.integrable_normals(noisy), n).mean()
    assert after < 0.8 * before
    assert P.integrable_normals(noisy.astype(np.float32)).dtype == np.float32


@pytest.fixture(scope="module")
def led_session(tmp_path_factory):
    simulate = pytest.importorskip("services.simulate")
    skin = pytest.importorskip("services.skin")
    h = skin.generate_skin(72, region="forehead", seed=3)
    out = tmp_path_factory.mktemp("led") / "session"
    simulate.simulate_session(h, rig="led-sphere", out_dir=out, noise="none", seed=2,
                              specular_albedo=0.9, single_scatter_albedo=0.03, diffuse_albedo=[0.6, 0.42, 0.33])
    return out


def test_separate_specular_on_a_simulated_led_sphere_patch(led_session):
    from services.imageio import read_image
    from services.session import load_session

    s = load_session(led_session)
    par, cro = s.pixels(s.frame("full_on", "parallel")), s.pixels(s.frame("full_on", "cross"))
    w = P.channel_weights(par, cro)

    def S(c):
        return (s.pixels(s.frame(c, "parallel")) - s.pixels(s.frame(c, "cross"))) @ w.astype(np.float32)

    gt = read_image(led_session / "ground_truth" / "normals.exr").pixels
    cal = P.calibrate_rig(None, grid=31)
    comps = [S(f"gradient_{k}_inv") for k in "xyz"]
    plain = P.specular_normals(S("full_on"), [S(f"gradient_{k}") for k in "xyz"], complements=comps,
                               calibration=cal)
    layers = P.separate_specular(S("full_on"), [S(f"gradient_{k}") for k in "xyz"], complements=comps,
                                 calibration=cal)
    assert P.angular_error_deg(plain, gt).mean() > 1.0  # single scattering biases plain Ma et al.
    assert P.angular_error_deg(layers.normals, gt).mean() <= 0.5  # the goal, noise-free
    assert float(np.mean(layers.single_scatter_albedo)) == pytest.approx(0.03, rel=0.02)
    np.testing.assert_allclose(np.median(layers.specular_albedo), 0.9, rtol=0.02)
