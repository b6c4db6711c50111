"""Motion compensation between the frames of a capture session (SPEC section 5; docs/measurement.md
section 2).

A subject moves a little between the frames of a sequence; the photometric estimators combine
frames pixel by pixel, so every frame is brought onto the reference frame (full-on, parallel
polarization). A frame is only moved on strong evidence: the frames of a session are lit
differently, and a registration that compares differently lit frames finds shifts in the
shading that the subject never made. So:

- **Like with like.** A frame is compared with what the reference predicts for it under its
  own condition: cross-polarized frames with the cross-polarized full-on frame carrying the
  frame's own smooth lighting (:func:`lighting_prediction`); a parallel frame with the
  cross-polarized frame of its condition in the colour combination where the surface
  reflection cancels (:func:`specular_free`); complementary parallel pairs with the full-on
  frame through the sum of their light (:func:`estimate_complements`); grey frames without
  that combination with renderings of themselves (:class:`Prediction`, ``services.measure``).
- **A pyramid and a few windows.** The shift is searched on a reduced pyramid level (at most
  :data:`COARSE_SIDE_PX` on the long side) by normalized cross-correlation over the shifts the
  limit allows, refined there by Gauss-Newton, then refined independently at full resolution
  on a grid of windows (:data:`WINDOW_PX`). Cost: a few FFTs of the reduced level and a few
  hundred thousand pixels per frame, whatever the frame size.
- **Frames need not be held.** The estimators read a frame only through its reduced level and
  its windows (a :class:`Prediction` of one component), so a :class:`FrameSummary` taken
  while the frame is at hand (about 5 MB at any size) registers it as the whole frame would,
  bit for bit; :func:`shift_rows` applies a shift to one block of rows with its margin
  (docs/measurement.md section 8).
- **Gates.** A shift is applied only if the correlation with the prediction beats
  :data:`MIN_CORRELATION` (on the reduced level and in the windows), the windows agree with
  each other and with the reduced level within :data:`CONSISTENCY_PX`, and the shift is within
  :data:`MAX_SHIFT_PX` pixels of the frame. A shift smaller than :data:`NOISE_FACTOR` times its
  standard error (the windows' scatter or their least-squares errors), or than
  :data:`MIN_SHIFT_PX`, is no shift: the frame
  stays as captured. A frame that fails a gate keeps shift 0 and its registration says why
  (``status`` ``refused``, ``reason``).

Shifts are applied with an exact separable Lanczos-4 interpolation (:func:`shift_image`;
OpenCV's ``warpAffine`` rounds positions to 1/32 pixel).

References
----------
.. [1] B. D. Lucas and T. Kanade, "An iterative image registration technique", IJCAI 1981.
.. [2] C. A. Wilson et al., "Temporal upsampling of performance geometry using photometric
       alignment", ACM TOG 29(2), 2010 (aligning complementary gradient frames).
.. [3] G. D. Evangelidis and E. Z. Psarakis, "Parametric image alignment using enhanced
       correlation coefficient maximization", IEEE PAMI 30(10), 2008 (:func:`register`).
"""

from __future__ import annotations

import math
from collections.abc import Hashable, Mapping
from dataclasses import asdict, dataclass, field

import cv2
import numpy as np

from services.progress import Progress

MOTIONS = {"translation": cv2.MOTION_TRANSLATION, "euclidean": cv2.MOTION_EUCLIDEAN}

#: Larger estimated shifts are registration failures, not subject motion (pixels of the frame,
#: whatever its size).
MAX_SHIFT_PX = 8.0
#: Smaller shifts are below the registration's accuracy: the frame stays as captured.
MIN_SHIFT_PX = 0.05
#: The correlation (normalized, after alignment) a frame must reach with its prediction, on the
#: reduced level and in the windows, for a shift to be estimated at all.
MIN_CORRELATION = 0.5
#: A shift below this many standard errors of its estimate is no shift.
NOISE_FACTOR = 3.0
#: The windows must agree with their median, and the full resolution with the reduced level
#: (plus a quarter of its pixel), within this many pixels.
CONSISTENCY_PX = 0.25
#: The reduced pyramid level is the first whose long side is at most this.
COARSE_SIDE_PX = 512
#: Side of the full-resolution windows (a 3 x 3 grid on large frames, 2 x 2 on small ones).
WINDOW_PX = 256
#: High-pass scale of the windows' final refinement (pixels): subsurface shading is smooth at
#: the scattering's scale (3.5 px and more), the albedo texture sharp; the normalization's 3 px
#: high-pass left shading that biased a cross-polarized gradient frame by up to 0.06 px
#: towards its light (0.012 px with 1 px).
FINE_SIGMA_PX = 1.0
#: Scale (pixels of the level) of the smooth lighting ratio in :func:`lighting_prediction`.
LIGHTING_SIGMA_PX = 6.0

_COARSE_GN_PX = 256  # side of the reduced level's central square refined by Gauss-Newton
_PAD = 12  # context around a window for the normalization's blurs (presmooth 1 + high-pass 3 px)
_TAPS = 4  # Lanczos-4 reads 3 pixels before and 4 after the sample


@dataclass(frozen=True)
class Thresholds:
    """The gates of :func:`estimate_shift` and :func:`estimate_complements`."""

    max_shift_px: float = MAX_SHIFT_PX
    min_shift_px: float = MIN_SHIFT_PX
    min_correlation: float = MIN_CORRELATION
    noise_factor: float = NOISE_FACTOR
    consistency_px: float = CONSISTENCY_PX

    def __post_init__(self) -> None:
        for name, value in asdict(self).items():
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value >= 0):
                raise ValueError(f"{name} must be a finite number >= 0, got {value!r}")
        if not self.max_shift_px > 0:
            raise ValueError(f"max_shift_px must be > 0, got {self.max_shift_px}")

    def to_dict(self) -> dict[str, float]:
        return {k: float(v) for k, v in asdict(self).items()}


@dataclass
class Registration:
    """A 2 x 3 warp taking reference pixel coordinates (x: column, y: row) to the moving
    frame's, with the correlation of the frame with its prediction after alignment (1 =
    identical structure).

    ``status``: ``reference`` (the reference frame), ``applied`` (the shift is applied),
    ``static`` (an estimate below the noise or :data:`MIN_SHIFT_PX`: shift 0), ``refused`` (no
    reliable estimate: shift 0, ``reason`` says why), ``pending`` (not yet registered) or
    ``estimated`` (:func:`register`, no gates). ``estimate_px`` is the estimate before the
    gates, ``sigma_px`` its standard error, ``windows`` how many windows agreed.
    """

    warp: np.ndarray
    correlation: float
    status: str = "estimated"
    estimate_px: tuple[float, float] | None = None
    sigma_px: float | None = None
    reason: str | None = None
    windows: int | None = None
    method: str | None = None
    details: dict = field(default_factory=dict)

    @property
    def shift_px(self) -> tuple[float, float]:
        """(dx, dy): the moving frame's content sits this far right and down."""
        return float(self.warp[0, 2]), float(self.warp[1, 2])

    @property
    def applied(self) -> bool:
        return bool(np.any(self.warp != np.eye(2, 3)))


def _translation(dx: float, dy: float) -> np.ndarray:
    return np.array([[1.0, 0.0, float(dx)], [0.0, 1.0, float(dy)]])


def _grey(img: np.ndarray) -> np.ndarray:
    a = np.asarray(img, dtype=np.float32)
    if a.ndim == 3:
        a = a.mean(axis=-1)
    if a.ndim != 2:
        raise ValueError(f"image must be (H, W) or (H, W, C), got shape {np.shape(img)}")
    return a


def _log(g: np.ndarray) -> np.ndarray:
    """``log(max(g, floor))`` with the floor a tenth of the 1st percentile of the positive values."""
    g = np.asarray(g, np.float32)
    flat = g.ravel()
    sample = flat[::max(1, flat.size // 65536)]  # the floor only guards the log: a sample will do
    pos = sample[sample > 0]
    floor = max(float(np.percentile(pos, 1.0)) * 0.1, 1e-12) if pos.size else 1e-12
    return np.log(np.maximum(g, floor)).astype(np.float32)


def _normalize_log(g: np.ndarray, sigma_px: float = 3.0, presmooth_px: float = 1.0) -> np.ndarray:
    """The high-pass and unit RMS of :func:`normalize_contrast`, on an image already in the log."""
    g = np.asarray(g, np.float32)
    if presmooth_px > 0:
        g = cv2.GaussianBlur(g, (0, 0), presmooth_px, borderType=cv2.BORDER_REFLECT)
    hp = g - cv2.GaussianBlur(g, (0, 0), sigma_px, borderType=cv2.BORDER_REFLECT)
    rms = float(np.sqrt(np.mean(hp * hp)))
    return (hp / max(rms, 1e-30)).astype(np.float32)


def normalize_contrast(
    image: np.ndarray, *, sigma_px: float = 3.0, presmooth_px: float = 1.0, log: bool = True
) -> np.ndarray:
    """Photometric normalization for registering frames across lighting conditions.

    Parameters
    ----------
    image : (H, W) or (H, W, C) array (channels are averaged).
    sigma_px : float
        Scale of the high-pass: structure finer than this is kept.
    presmooth_px : float
        Gaussian blur applied first, against pixel noise (0: none).
    log : bool
        Work on ``log(max(I, eps))``: a lighting change multiplies the image by a slowly
        varying factor (shading, subsurface irradiance), which the log turns into an additive
        one that the high-pass removes.

    Returns
    -------
    (H, W) float32 with unit RMS: ``hp / rms(hp)``, ``hp = J - G_sigma * J`` and
    ``J = G_presmooth * log I``.

    Notes
    -----
    Albedo texture (pores, furrows, pigment) is shared by every frame; shading is not, and
    shading at the scale of the texture biases a registration towards the light (a frame lit
    from +x looks shifted by most of a pixel on skin). The log and a short high-pass keep the
    texture and little of the shading; the rest is the prediction's job
    (:func:`lighting_prediction`, :func:`estimate_complements`, renderings).

    Examples
    --------
    >>> rng = np.random.default_rng(0)
    >>> a = rng.random((32, 32)).astype(np.float32) + 0.5
    >>> b = normalize_contrast(3.0 * a)
    >>> bool(np.allclose(b, normalize_contrast(a), atol=1e-4))
    True
    """
    if not sigma_px > 0:
        raise ValueError(f"sigma_px must be > 0, got {sigma_px}")
    g = _grey(image)
    if log:
        g = _log(g)
    return _normalize_log(g, sigma_px, presmooth_px)


def _highpass(g: np.ndarray, sigma_px: float = 3.0, presmooth_px: float = 1.0) -> np.ndarray:
    """A linear high-pass (no log: sums of frames stay sums)."""
    g = np.asarray(g, np.float64)
    if presmooth_px > 0:
        g = cv2.GaussianBlur(g, (0, 0), presmooth_px, borderType=cv2.BORDER_REFLECT)
    return g - cv2.GaussianBlur(g, (0, 0), sigma_px, borderType=cv2.BORDER_REFLECT)


def lighting_prediction(reference: np.ndarray, moving: np.ndarray, *,
                        sigma_px: float = LIGHTING_SIGMA_PX) -> np.ndarray:
    """What ``reference`` looks like under ``moving``'s lighting, in the log:
    ``log R + G_sigma * log M - G_sigma * log R``.

    Subsurface (cross-polarized) light is the albedo texture times a smooth irradiance: two
    cross-polarized frames under different patterns differ by a smooth factor, which the ratio
    of their blurs estimates; the texture comes from the reference alone. ``moving`` should be
    roughly aligned (the blur makes it insensitive to a small misalignment; the estimators
    recompute the prediction after each estimate). Returns the log image (float32).
    """
    lr = _log(_grey(reference))
    lm = _log(_grey(moving))
    k = (0, 0)
    return (lr + cv2.GaussianBlur(lm, k, sigma_px, borderType=cv2.BORDER_REFLECT)
            - cv2.GaussianBlur(lr, k, sigma_px, borderType=cv2.BORDER_REFLECT)).astype(np.float32)


# ------------------------------------------------------------------------------ interpolation


def _lanczos_taps(frac: float, a: int = 4) -> np.ndarray:
    """Lanczos-a weights for sampling at offset ``frac`` in [0, 1) from taps -a+1 .. a."""
    x = np.arange(-a + 1, a + 1, dtype=np.float64) - frac
    w = np.sinc(x) * np.sinc(x / a)
    return w / w.sum()


def _reflect_index(idx: np.ndarray, n: int) -> np.ndarray:
    """Indices mirrored (reflect-101) into [0, n)."""
    if n <= 1:
        return np.zeros_like(idx)
    period = 2 * (n - 1)
    j = np.mod(idx, period)
    return np.where(j >= n, period - j, j)


def _axis_taps(d: float) -> tuple[int, np.ndarray, int]:
    base = math.floor(d)
    frac = d - base
    if frac > 1e-12:
        return base, _lanczos_taps(frac), 3
    return base, np.array([1.0]), 0


def shift_image(image: np.ndarray, dx: float, dy: float) -> np.ndarray:
    """Sample ``image`` at (x + dx, y + dy) (x columns, y rows): a sub-pixel translation.

    Separable Lanczos-4 interpolation at the exact fractional offsets with mirrored
    (reflect-101) borders (OpenCV's ``warpAffine`` rounds positions to 1/32 pixel, too coarse
    for registering frames whose differences are the signal). Keeps the dtype and shape;
    computed in float32 for float32 images (the frames; a full-size RGB frame in about a
    second), else in float64 (``cv2.sepFilter2D`` over a mirrored copy of each block of
    :data:`SHIFT_BLOCK_ROWS` rows and its margin, :func:`shift_rows`).

    Examples
    --------
    >>> img = np.arange(20.0).reshape(4, 5)
    >>> float(shift_image(img, 1.0, 0.0)[1, 1])  # the pixel to the right
    7.0
    """
    img = np.asarray(image)
    if float(dx) == 0.0 and float(dy) == 0.0:
        return img.astype(np.float32 if img.dtype == np.float32 else np.float64, copy=False).astype(img.dtype, copy=True)
    h = img.shape[0]
    out = None
    for y0 in range(0, h, SHIFT_BLOCK_ROWS):  # the temporaries are one block's (the values the whole image's)
        part = shift_rows(lambda lo, hi: img[lo:hi], img.shape, dx, dy, y0, min(y0 + SHIFT_BLOCK_ROWS, h))
        if out is None:
            out = np.empty((h,) + part.shape[1:], part.dtype)
        out[y0:y0 + len(part)] = part
    return out.astype(img.dtype, copy=False)


#: Rows per block of :func:`shift_image`.
SHIFT_BLOCK_ROWS = 256


def shift_rows(rows, shape: tuple[int, ...], dx: float, dy: float, y0: int, y1: int) -> np.ndarray:
    """Rows ``y0:y1`` of :func:`shift_image` of an image of ``shape`` whose rows ``lo:hi``
    ``rows(lo, hi)`` returns: the shift applied to one row block, reading only the block and
    its margin (the 3 rows above and 4 below that the Lanczos taps reach, beyond ``dy``;
    mirrored at the image's border). The same values as the whole image's, bit for bit (every
    output pixel is the same separable sum), so a frame can be registered block by block.
    Float32 rows stay float32, others are computed in float64."""
    h, w = int(shape[0]), int(shape[1])
    dx, dy = float(dx), float(dy)
    bx, tx, lox = _axis_taps(dx)
    by, ty, loy = _axis_taps(dy)
    ys = _reflect_index(np.arange(by - loy + y0, by - loy + y1 + len(ty) - 1), h)
    lo, hi = int(ys.min()), int(ys.max()) + 1
    src = np.asarray(rows(lo, hi))
    work = np.float32 if src.dtype == np.float32 else np.float64
    src = src.astype(work, copy=False)
    if dx == 0.0 and dy == 0.0:
        return np.array(src[y0 - lo:y1 - lo])
    xs = _reflect_index(np.arange(bx - lox, bx - lox + w + len(tx) - 1), w)
    padded = np.ascontiguousarray(np.take(np.take(src, ys - lo, axis=0), xs, axis=1))
    if len(tx) == 1 and len(ty) == 1:
        res = padded
    else:
        tx, ty = tx.astype(work), ty.astype(work)
        if padded.ndim == 3 and padded.shape[2] > 4:
            res = np.stack([cv2.sepFilter2D(np.ascontiguousarray(padded[..., c]), -1, tx, ty, anchor=(0, 0),
                                            borderType=cv2.BORDER_REFLECT_101)
                            for c in range(padded.shape[2])], -1)
        else:
            res = cv2.sepFilter2D(padded, -1, tx, ty, anchor=(0, 0), borderType=cv2.BORDER_REFLECT_101)
            res = res.reshape(padded.shape)
    return np.ascontiguousarray(res[:y1 - y0, :w])


def compose(first: np.ndarray, second: np.ndarray) -> np.ndarray:
    """The 2 x 3 warp ``x -> second(first(x))``."""
    a = np.vstack([np.asarray(first, np.float64), [0.0, 0.0, 1.0]])
    b = np.vstack([np.asarray(second, np.float64), [0.0, 0.0, 1.0]])
    return (b @ a)[:2]


def warp_to_reference(image: np.ndarray, warp: np.ndarray) -> np.ndarray:
    """Resample ``image`` at ``warp(x)`` for every reference pixel x, so it lines up with the
    reference frame (translations: :func:`shift_image`; rigid motions: OpenCV Lanczos with
    mirrored borders). The identity returns ``image`` itself. Keeps the dtype and shape."""
    img = np.asarray(image)
    wm = np.asarray(warp, np.float64)
    if np.array_equal(wm, np.eye(2, 3)):
        return image
    if np.allclose(wm[:, :2], np.eye(2), atol=1e-12):
        return shift_image(img, wm[0, 2], wm[1, 2])
    h, w = img.shape[:2]
    flags = cv2.INTER_LANCZOS4 | cv2.WARP_INVERSE_MAP
    out = cv2.warpAffine(np.ascontiguousarray(img), wm, (w, h), flags=flags,
                         borderMode=cv2.BORDER_REFLECT_101)
    return out.reshape(img.shape).astype(img.dtype, copy=False)


# ------------------------------------------------------------------ the estimator's pieces


def _level_factor(shape: tuple[int, int], coarse_side: int) -> int:
    f = 1
    while max(shape) / f > coarse_side and min(shape) / (2 * f) >= 32:
        f *= 2
    return f


def block_mean(g: np.ndarray, f: int) -> np.ndarray:
    """Block means of f x f pixels (a shift d becomes exactly d / f)."""
    g = np.asarray(g, np.float32)
    if f == 1:
        return g
    h, w = (g.shape[0] // f) * f, (g.shape[1] // f) * f
    return g[:h, :w].reshape(h // f, f, w // f, f).mean(axis=(1, 3), dtype=np.float64).astype(np.float32)


def crop_region(img: np.ndarray, y0: int, y1: int, x0: int, x1: int) -> np.ndarray:
    """``img[y0:y1, x0:x1]`` in float64, mirrored where it leaves the image."""
    h, w = img.shape[:2]
    if y0 >= 0 and x0 >= 0 and y1 <= h and x1 <= w:
        return np.asarray(img[y0:y1, x0:x1], np.float64)
    ys = _reflect_index(np.arange(y0, y1), h)
    xs = _reflect_index(np.arange(x0, x1), w)
    return np.asarray(img[np.ix_(ys, xs)], np.float64)


def _ncc_search(t: np.ndarray, m: np.ndarray, r: int) -> np.ndarray:
    """Normalized cross-correlation ``ncc[dy + r, dx + r]`` of ``t(x)`` with ``m(x + d)`` over
    the interior of ``t`` (``r`` pixels from its border), for every integer |dx|, |dy| <= r."""
    h, w = t.shape
    mask = np.zeros((h, w))
    mask[r:h - r, r:w - r] = 1.0
    ti = (t - t[r:h - r, r:w - r].mean()) * mask
    m = m - m.mean()
    ft = np.conj(np.fft.rfft2(ti))
    c = np.fft.irfft2(ft * np.fft.rfft2(m), s=(h, w))
    e = np.fft.irfft2(np.conj(np.fft.rfft2(mask)) * np.fft.rfft2(m * m), s=(h, w))
    k = np.arange(-r, r + 1)
    iy, ix = np.ix_(k % h, k % w)
    tn = float(np.sqrt(np.sum(ti * ti)))
    return c[iy, ix] / (np.sqrt(np.maximum(e[iy, ix], 1e-30)) * max(tn, 1e-30))


def _peak(ncc: np.ndarray, r: int) -> tuple[float, float, float, bool]:
    """The correlation peak: (dx, dy) with a parabola's sub-pixel offset, its value, and
    whether it lies on the border of the searched square (the true peak may be beyond)."""
    iy, ix = np.unravel_index(int(np.argmax(ncc)), ncc.shape)
    val = float(ncc[iy, ix])
    n = ncc.shape[0]
    edge = iy in (0, n - 1) or ix in (0, n - 1)

    def sub(cm, c0, cp):
        den = cm - 2.0 * c0 + cp
        return float(np.clip(0.5 * (cm - cp) / den, -0.5, 0.5)) if den < 0 else 0.0

    ox = sub(ncc[iy, ix - 1], val, ncc[iy, ix + 1]) if 0 < ix < n - 1 else 0.0
    oy = sub(ncc[iy - 1, ix], val, ncc[iy + 1, ix]) if 0 < iy < n - 1 else 0.0
    return ix - r + ox, iy - r + oy, val, edge


def _dot(a: np.ndarray, b: np.ndarray) -> float:
    """Sum of products (einsum: BLAS dot products of this size are slow under a loaded CPU)."""
    return float(np.einsum("i,i->", a.ravel(), b.ravel()))


def _corr(a: np.ndarray, b: np.ndarray) -> float:
    a = a - a.mean()
    b = b - b.mean()
    den = math.sqrt(_dot(a, a) * _dot(b, b))
    return _dot(a, b) / den if den > 0 else float("nan")


def _dsinc(x: np.ndarray) -> np.ndarray:
    out = np.zeros_like(x)
    nz = np.abs(x) > 1e-12
    out[nz] = (np.cos(math.pi * x[nz]) - np.sinc(x[nz])) / x[nz]
    return out


def _lanczos_taps_and_derivative(frac: float, a: int = 4) -> tuple[np.ndarray, np.ndarray]:
    """The taps of :func:`_lanczos_taps` and their derivative with respect to ``frac`` (the
    exact derivative of the interpolated value with respect to the shift)."""
    x = np.arange(-a + 1, a + 1, dtype=np.float64) - frac
    lz = np.sinc(x) * np.sinc(x / a)
    dlz = _dsinc(x) * np.sinc(x / a) + np.sinc(x) * _dsinc(x / a) / a  # d lz / dx; dx / dfrac = -1
    s, ds = lz.sum(), -dlz.sum()
    return lz / s, (-dlz * s - lz * ds) / (s * s)


def _shift_with_gradient(img: np.ndarray, dx: float, dy: float, q: int, h: int, w: int):
    """``shift_image(img, dx, dy)[q:q+h, q:q+w]`` and its derivatives with respect to dx and dy
    (float64, 2-D ``img``), from one mirrored copy and three separable filters."""
    bx, fx = math.floor(dx), dx - math.floor(dx)
    by, fy = math.floor(dy), dy - math.floor(dy)
    tx, dtx = _lanczos_taps_and_derivative(fx)
    ty, dty = _lanczos_taps_and_derivative(fy)
    hh, ww = img.shape
    ys = _reflect_index(np.arange(q + by - 3, q + by - 3 + h + 7), hh)
    xs = _reflect_index(np.arange(q + bx - 3, q + bx - 3 + w + 7), ww)
    pad = np.ascontiguousarray(img[np.ix_(ys, xs)], dtype=np.float64)
    out = []
    for kx, ky in ((tx, ty), (dtx, ty), (tx, dty)):
        out.append(cv2.sepFilter2D(pad, -1, kx, ky, anchor=(0, 0), borderType=cv2.BORDER_REFLECT_101)[:h, :w])
    return out


_TOL = 1e-3  # Gauss-Newton stops when a step is below this (pixels)


class _Damping:
    """Halves the Gauss-Newton step while it reverses direction (a residual dominated by noise
    makes plain Gauss-Newton oscillate about the minimum)."""

    def __init__(self) -> None:
        self.prev: np.ndarray | None = None
        self.scale = 1.0

    def __call__(self, step: np.ndarray) -> np.ndarray:
        if self.prev is not None and float(step @ self.prev) < 0:
            self.scale *= 0.5
        out = step * self.scale
        self.prev = step
        return out


#: Pixel noise after the normalization's 1 px presmoothing is correlated over about 4 pi
#: sigma^2 = 12.6 pixels: the least-squares standard errors are scaled by its square root.
_NOISE_CORRELATION = math.sqrt(4.0 * math.pi)


def _lsq(cols: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Least squares ``cols.T @ x ~ t`` (cols (p, N), p small) by the normal equations."""
    gram = np.einsum("in,jn->ij", cols, cols)
    try:
        return np.linalg.solve(gram, np.einsum("in,n->i", cols, t))
    except np.linalg.LinAlgError:
        return np.full(cols.shape[0], np.nan)


def _standard_errors(jac: np.ndarray, residual: np.ndarray) -> np.ndarray | None:
    """Standard errors of a least-squares fit's parameters, ``s^2 (J^T J)^-1`` with the
    residual's variance ``s^2``, scaled by :data:`_NOISE_CORRELATION` (``jac`` is (p, N))."""
    p, n = jac.shape
    try:
        cov = np.linalg.inv(np.einsum("in,jn->ij", jac, jac)) * _dot(residual, residual) / max(n - p, 1)
    except np.linalg.LinAlgError:
        return None
    diag = np.diag(cov)
    if not np.all(np.isfinite(diag)) or np.any(diag < 0):
        return None
    return np.sqrt(diag) * _NOISE_CORRELATION


def _gn_single(mov_ext: np.ndarray, tgt: np.ndarray, d0, q: int, iterations: int = 30):
    """Gauss-Newton on the translation with gain and offset, ``tgt ~ a W(mov; d) + b``, with
    the exact derivatives of the interpolation.

    ``mov_ext`` covers ``tgt``'s extent plus ``q`` pixels on every side. Returns (d, correlation,
    ok, sd): not ok when the estimate leaves the margin or does not converge; sd the standard
    errors of d (:func:`_standard_errors`)."""
    h, w = tgt.shape
    t = tgt.ravel()
    d = np.array(d0, np.float64)
    ones = np.ones(h * w)
    lim = q - _TAPS
    damp = _Damping()
    for _ in range(iterations):
        wm, gx, gy = _shift_with_gradient(mov_ext, d[0], d[1], q, h, w)
        sol = _lsq(np.stack([wm.ravel(), gx.ravel(), gy.ravel(), ones]), t)
        if not (np.all(np.isfinite(sol)) and abs(sol[0]) > 1e-9):
            return d, float("nan"), False, None
        step = damp(np.clip(sol[1:3] / sol[0], -0.5, 0.5))
        d += step
        if np.max(np.abs(d)) > lim:
            return d, float("nan"), False, None
        if float(np.max(np.abs(step))) < _TOL:
            wm, gx, gy = _shift_with_gradient(mov_ext, d[0], d[1], q, h, w)
            a_mat = np.stack([wm.ravel(), gx.ravel(), gy.ravel(), ones])
            sol = _lsq(a_mat, t)
            sd = _standard_errors(a_mat, t - sol @ a_mat)
            sd = None if sd is None else sd[1:3] / abs(sol[0])
            return d, _corr(wm, tgt), True, sd
    return d, float("nan"), False, None


def _gn_pair(a_ext: np.ndarray, b_ext: np.ndarray, c: np.ndarray, d0, q: int, iterations: int = 30):
    """Gauss-Newton on two translations, ``c ~ W(a; d1) + W(b; d2)`` (complementary frames).
    Returns (d (4,), correlation of the sum with ``c``, ok, standard errors of d)."""
    h, w = c.shape
    r_t = c.ravel()
    d = np.array(d0, np.float64)
    lim = q - _TAPS
    damp = _Damping()
    for _ in range(iterations):
        wa, gax, gay = _shift_with_gradient(a_ext, d[0], d[1], q, h, w)
        wb, gbx, gby = _shift_with_gradient(b_ext, d[2], d[3], q, h, w)
        jac = np.stack([gax.ravel(), gay.ravel(), gbx.ravel(), gby.ravel()])
        step = _lsq(jac, r_t - (wa + wb).ravel())
        if not np.all(np.isfinite(step)):
            return d, float("nan"), False, None
        step = damp(np.clip(step, -0.5, 0.5))
        d += step
        if np.max(np.abs(d)) > lim:
            return d, float("nan"), False, None
        if float(np.max(np.abs(step))) < _TOL:
            wa, gax, gay = _shift_with_gradient(a_ext, d[0], d[1], q, h, w)
            wb, gbx, gby = _shift_with_gradient(b_ext, d[2], d[3], q, h, w)
            jac = np.stack([gax.ravel(), gay.ravel(), gbx.ravel(), gby.ravel()])
            return d, _corr(wa + wb, c), True, _standard_errors(jac, r_t - (wa + wb).ravel())
    return d, float("nan"), False, None


def _windows(h: int, w: int, window_px: int, edge: int) -> list[tuple[int, int, int, int]]:
    """A grid of windows (y0, y1, x0, x1): 3 x 3 where the frame has room, else 2 x 2, kept
    ``edge`` pixels inside the frame where it is large enough."""

    def starts(length: int) -> tuple[list[int], int]:
        ws = int(min(window_px, max(8, length // 2)))
        n = int(np.clip(length // ws, 2, 3))
        lo = edge if length - ws - 2 * edge >= 0 else max(0, (length - ws) // 2 - 1)
        hi = max(lo, length - ws - lo)
        return [round(lo + i * (hi - lo) / (n - 1)) for i in range(n)], ws

    ys, wy = starts(h)
    xs, wx = starts(w)
    return [(y0, y0 + wy, x0, x0 + wx) for y0 in ys for x0 in xs]


@dataclass
class _Estimate:
    d: np.ndarray | None  # the estimate (2,), None when there is none
    correlation: float
    sigma: float | None
    windows: int | None
    reason: str | None  # why there is no reliable estimate


def _decide(dw: np.ndarray, cw: np.ndarray, okw: np.ndarray, coarse: np.ndarray, f: int,
            th: Thresholds) -> tuple[np.ndarray, np.ndarray | None, str | None]:
    """Which windows to trust: (inlier mask, None) or (mask, reason for refusing).

    ``dw`` (n, k) window estimates (k = 2, or 4 for a pair), ``cw`` their correlations."""
    n = len(dw)
    valid = okw & np.isfinite(cw) & (cw >= th.min_correlation)
    need = max(2, math.ceil(0.5 * n))
    if valid.sum() < need:
        good = cw[np.isfinite(cw)]
        best = f"{float(np.max(good)):.3f}" if good.size else "none"
        return valid, (f"correlation with the prediction below {th.min_correlation:g} in "
                       f"{n - int(valid.sum())} of {n} windows (best {best})")
    med = np.median(dw[valid], axis=0)
    dev = np.max(np.hypot(*(dw - med).reshape(n, -1, 2).transpose(2, 0, 1)), axis=1) if dw.shape[1] > 2 \
        else np.hypot(*(dw - med).T)
    inl = valid & (dev <= th.consistency_px)
    if inl.sum() < max(need, math.ceil(0.6 * valid.sum())):
        spread = float(np.max(dev[valid]))
        return inl, (f"windows disagree: {int(inl.sum())} of {int(valid.sum())} within "
                     f"{th.consistency_px:g} px of their median (spread {spread:.2f} px)")
    mean = dw[inl].mean(axis=0)
    gap = np.max(np.hypot(*(mean - coarse).reshape(-1, 2).T))
    if gap > th.consistency_px + 0.25 * f:
        return inl, (f"pyramid levels disagree by {gap:.2f} px (reduced level 1/{f} against full "
                     "resolution)")
    return inl, None


def _gate(d: np.ndarray | None, sigma: float | None, corr: float, windows: int | None, reason: str | None,
          th: Thresholds, method: str | None, details: dict | None = None) -> Registration:
    """The registration the gates allow for one estimate."""
    corr = float(corr) if corr is not None and math.isfinite(corr) else float("nan")
    if d is not None and reason is None:
        mag = float(math.hypot(d[0], d[1]))
        if mag > th.max_shift_px:
            reason = f"shift {mag:.2f} px beyond the limit of {th.max_shift_px:g} px"
        elif math.isfinite(corr) and corr < th.min_correlation:
            reason = f"correlation {corr:.3f} with the prediction below {th.min_correlation:g}"
    est = None if d is None else (round(float(d[0]), 6), round(float(d[1]), 6))
    common = {"estimate_px": est, "sigma_px": sigma, "windows": windows, "method": method,
              "details": dict(details or {})}
    if reason is not None or d is None:
        return Registration(np.eye(2, 3), corr, status="refused", reason=reason or "no estimate", **common)
    floor = max(th.min_shift_px, th.noise_factor * (sigma or 0.0))
    if math.hypot(d[0], d[1]) < floor:
        return Registration(np.eye(2, 3), corr, status="static", **common)
    return Registration(_translation(d[0], d[1]), corr, status="applied", **common)


# -------------------------------------------------------------------------------- estimators


class Prediction:
    """What a frame should look like: components (K, h, w) whose non-negative combination plus
    an offset, fitted to the frame, is the frame's prediction; evaluated only where the
    estimator looks (the reduced level, the windows), so a rendering need not cover the frame.

    Subclasses give :attr:`shape`, :meth:`region` and :meth:`reduced`.
    """

    shape: tuple[int, int]

    def region(self, y0: int, y1: int, x0: int, x1: int) -> np.ndarray:
        """Components over rows y0..y1, columns x0..x1 of the frame (mirrored outside)."""
        raise NotImplementedError

    def reduced(self, f: int) -> np.ndarray:
        """Components at the reduced level (block means of f x f pixels, as :func:`block_mean`)."""
        raise NotImplementedError


class ArrayPrediction(Prediction):
    """Components given as (H, W) or (H, W, C) arrays, each the grey image :func:`_grey`
    makes of it; the grey values are taken only where the estimator looks (a window's crop,
    the reduced level made in blocks of rows), so no whole grey copy of a frame is made. The
    values are those of the whole grey image's (every step is per pixel or per f x f block)."""

    def __init__(self, *components: np.ndarray) -> None:
        self.components = [np.asarray(c) for c in components]
        for c in self.components:
            if c.ndim not in (2, 3):
                raise ValueError(f"image must be (H, W) or (H, W, C), got shape {c.shape}")
        shapes = {c.shape[:2] for c in self.components}
        if len(shapes) != 1:
            raise ValueError(f"prediction components differ in size: {sorted(shapes)}")
        self.shape = self.components[0].shape[:2]
        self._reduced: dict[int, np.ndarray] = {}

    def region(self, y0: int, y1: int, x0: int, x1: int) -> np.ndarray:
        return np.stack([_grey(crop_region(c, y0, y1, x0, x1)).astype(np.float64) for c in self.components])

    def reduced(self, f: int) -> np.ndarray:
        if f not in self._reduced:
            self._reduced[f] = np.stack([reduced_grey(c, f) for c in self.components]).astype(np.float64)
        return self._reduced[f]


#: Rows per block in which :func:`reduced_grey` makes the grey image (rounded to the level's f).
REDUCE_BLOCK_ROWS = 64


def reduced_grey(image: np.ndarray, f: int) -> np.ndarray:
    """``block_mean(_grey(image), f)``, the grey image made per block of rows (a multiple of
    ``f``): the same values, with one block's grey copy instead of the frame's."""
    img = np.asarray(image)
    h = (img.shape[0] // f) * f
    step = max(1, REDUCE_BLOCK_ROWS // f) * f
    out = np.empty((img.shape[0] // f, img.shape[1] // f), np.float32)
    for r in range(0, h, step):
        out[r // f:(r + step) // f] = block_mean(_grey(img[r:min(r + step, h)]), f)
    return out


def window_boxes(shape: tuple[int, int], thresholds: Thresholds | None = None, *,
                 coarse_side: int = COARSE_SIDE_PX, window_px: int = WINDOW_PX) -> list[tuple[int, int, int, int]]:
    """The extents (y0, y1, x0, x1; beyond the frame where mirrored) of the full-resolution
    windows that :func:`estimate_shift` and :func:`estimate_complements` read of a moving
    frame of ``shape``, with the widest margin any estimate within the search reads: the
    coarse peak within ``ceil(limit / f) + 1`` level pixels, its Gauss-Newton refinement
    within 1.5 more, half a level pixel, the interpolation's taps and the normalization's
    context."""
    th = thresholds or Thresholds()
    h, w = int(shape[0]), int(shape[1])
    f = _level_factor((h, w), coarse_side)
    r_lim = math.ceil(th.max_shift_px / f) + 1
    q = math.ceil((r_lim + 2) * f) + math.ceil(0.5 * f) + _TAPS + 2 + _PAD
    edge = math.ceil(th.max_shift_px) + _TAPS + 1
    return [(y0 - q, y1 + q, x0 - q, x1 + q) for y0, y1, x0, x1 in _windows(h, w, window_px, edge)]


class FrameSummary(Prediction):
    """What the estimators read of one frame, taken while the frame is at hand: its grey
    reduced level and its grey full-resolution windows with their widest margin
    (:func:`window_boxes`), so the frame itself need not be held for its registration (about
    5 MB at any frame size). A region beyond those windows is read with ``read_region(y0, y1,
    x0, x1)`` (the frame's pixels over those rows and columns, inside the frame), mirrored as
    :func:`crop_region` does; without a reader it is an error."""

    def __init__(self, image: np.ndarray, thresholds: Thresholds | None = None, *, read_region=None,
                 coarse_side: int = COARSE_SIDE_PX, window_px: int = WINDOW_PX) -> None:
        src = ArrayPrediction(image)
        self.shape = src.shape
        f = _level_factor(self.shape, coarse_side)
        self._reduced = {f: src.reduced(f).astype(np.float32)}  # float32 values: kept exactly
        self._crops = [(box, src.region(*box).astype(np.float32))
                       for box in window_boxes(self.shape, thresholds, coarse_side=coarse_side, window_px=window_px)]
        self._read = read_region

    def reduced(self, f: int) -> np.ndarray:
        if f not in self._reduced:
            raise ValueError(f"the frame's summary holds the reduced level 1/{min(self._reduced)}, not 1/{f}")
        return self._reduced[f].astype(np.float64)

    def region(self, y0: int, y1: int, x0: int, x1: int) -> np.ndarray:
        for (by0, by1, bx0, bx1), crop in self._crops:
            if by0 <= y0 and y1 <= by1 and bx0 <= x0 and x1 <= bx1:
                return crop[:, y0 - by0:y1 - by0, x0 - bx0:x1 - bx0].astype(np.float64)
        if self._read is None:
            raise ValueError(f"region y {y0}:{y1}, x {x0}:{x1} is beyond the frame's summary windows")
        h, w = self.shape
        ys, xs = _reflect_index(np.arange(y0, y1), h), _reflect_index(np.arange(x0, x1), w)
        lo, xlo = int(ys.min()), int(xs.min())
        px = np.asarray(self._read(lo, int(ys.max()) + 1, xlo, int(xs.max()) + 1))
        return _grey(px[np.ix_(ys - lo, xs - xlo)]).astype(np.float64)[None]


def _source(image) -> Prediction:
    """A frame as the estimators read it: a :class:`Prediction` of one component."""
    return image if isinstance(image, Prediction) else ArrayPrediction(image)


def _nnls_combination(comps: np.ndarray, y: np.ndarray) -> np.ndarray:
    """``sum_k w_k comps[k] + b`` with ``w >= 0`` fitted to ``y`` by least squares (through
    the Cholesky factor of the components' Gram matrix: K unknowns, any number of pixels)."""
    from scipy.optimize import nnls

    k = comps.shape[0]
    a = comps.reshape(k, -1).T
    mu = a.mean(axis=0)
    ac = a - mu
    yv = y.ravel()
    ym = float(yv.mean())
    gram = ac.T @ ac
    scale = float(np.trace(gram)) / k or 1.0
    try:
        r = np.linalg.cholesky(gram + 1e-10 * scale * np.eye(k)).T
        z = np.linalg.solve(r.T, ac.T @ (yv - ym))
        wts, _ = nnls(r, z)
    except (np.linalg.LinAlgError, RuntimeError, ValueError):
        wts = np.ones(k)
    if not np.any(wts > 0):
        wts = np.ones(k)
    return ((a @ wts) + (ym - float(mu @ wts))).reshape(y.shape)


def _target_log(comps: np.ndarray, aligned: np.ndarray, lighting: bool) -> np.ndarray:
    """The prediction (in the log) for the moving frame ``aligned`` (already aligned by the
    current estimate): the lighting prediction of the one component, the one component, or the
    fitted combination of several."""
    if lighting:
        return lighting_prediction(comps[0], aligned, sigma_px=LIGHTING_SIGMA_PX)
    if comps.shape[0] == 1:
        return _log(comps[0])
    return _log(_nnls_combination(comps, aligned))


def estimate_shift(
    moving: np.ndarray,
    target,
    *,
    lighting: bool = False,
    thresholds: Thresholds | None = None,
    coarse_side: int = COARSE_SIDE_PX,
    window_px: int = WINDOW_PX,
    method: str | None = None,
) -> Registration:
    """The translation of ``moving`` against its prediction, applied only on strong evidence.

    Parameters
    ----------
    moving : (H, W) or (H, W, C) frame, or its :class:`Prediction` of one component (a
        :class:`FrameSummary`: the frame need not be held).
    target : the prediction of the frame: an array of the frame's shape (a rendering, a frame
        of the same condition), a sequence of such arrays (components, combined by a
        non-negative least-squares fit to the frame), or a :class:`Prediction`. With
        ``lighting`` (one component): a reference frame whose texture, under the moving frame's
        smooth lighting (:func:`lighting_prediction`), is the prediction.
    thresholds : the gates (:class:`Thresholds`; default the module's constants).
    coarse_side, window_px : the reduced level's long side and the windows' side.
    method : a label kept in the registration.

    Returns
    -------
    Registration with ``status`` applied, static or refused (see :class:`Registration`).

    Notes
    -----
    1. Reduced level: block means of ``f x f`` pixels (``f`` a power of 2, the long side at
       most ``coarse_side``), normalized (:func:`normalize_contrast`); the normalized
       cross-correlation over every integer shift within the limit (FFT), the peak refined by a
       parabola and then by Gauss-Newton with gain and offset (on the exact derivatives of the
       Lanczos interpolation). A peak below the correlation threshold, or on the border of the
       searched square (beyond the limit), refuses.
    2. Full resolution: the same Gauss-Newton from ``f`` times that estimate in each window of
       a grid (:data:`WINDOW_PX`, 3 x 3 or 2 x 2), the prediction refitted to the aligned
       window after each pass (components, lighting).
    3. Gates: windows below the correlation threshold do not count; at least half the windows
       must count and agree within :data:`CONSISTENCY_PX` of their median; their mean must
       agree with the reduced level; the shift must be within the limit; shifts below
       ``NOISE_FACTOR x`` their standard error (the windows' scatter over the square root of
       their number) or :data:`MIN_SHIFT_PX` are none.

    Cost: O(HW) for the reduction, O(S log S) for the search (S the reduced level's pixels), and
    the windows' pixels times the iterations, independent of the frame size beyond that.
    """
    th = thresholds or Thresholds()
    mov = _source(moving)
    if isinstance(target, Prediction):
        pred = target
    elif isinstance(target, np.ndarray):
        pred = ArrayPrediction(target)
    else:
        pred = ArrayPrediction(*target)
    if tuple(pred.shape) != tuple(mov.shape):
        raise ValueError(f"moving and target differ in size: {tuple(mov.shape)} and {tuple(pred.shape)}")
    est = _estimate_single(mov, pred, lighting, th, coarse_side, window_px)
    return _gate(est.d, est.sigma, est.correlation, est.windows, est.reason, th, method)


def _coarse_search(mov_c: np.ndarray, comps_c: np.ndarray, f: int, th: Thresholds, lighting: bool):
    """Step 1 of :func:`estimate_shift` on the reduced level: (d in full pixels, correlation,
    reason) with reason None when the search found a peak within the limit."""
    hc, wc = mov_c.shape
    r_lim = math.ceil(th.max_shift_px / f) + 1
    r = int(min(r_lim, max(1, min(hc, wc) // 4)))
    mov_c = mov_c.astype(np.float64)
    nm = normalize_contrast(mov_c).astype(np.float64)
    refit = lighting or comps_c.shape[0] > 1
    nt = _normalize_log(_target_log(comps_c, mov_c, lighting)).astype(np.float64)
    dx, dy, val, edge = _peak(_ncc_search(nt, nm, r), r)
    if val < th.min_correlation:
        return None, val, (f"correlation {val:.3f} with the prediction below {th.min_correlation:g} on the "
                           f"reduced level (1/{f})")
    if edge and r == r_lim:
        return None, val, f"correlation peak at the border of the search, beyond {th.max_shift_px:g} px"
    d = np.array([dx, dy])
    q = math.ceil(float(np.max(np.abs(d)))) + _TAPS + 2
    if min(hc, wc) - 2 * q >= 8:
        # refined on the central _COARSE_GN_PX square of the level (enough pixels, bounded cost)
        y0 = max(q, hc // 2 - _COARSE_GN_PX // 2)
        x0 = max(q, wc // 2 - _COARSE_GN_PX // 2)
        y1, x1 = min(hc - q, y0 + _COARSE_GN_PX), min(wc - q, x0 + _COARSE_GN_PX)
        ext = nm[y0 - q:y1 + q, x0 - q:x1 + q]
        for _ in range(2 if refit else 1):
            if refit:
                nt = _normalize_log(_target_log(comps_c, shift_image(mov_c, d[0], d[1]), lighting))
            d2, c2, ok, _ = _gn_single(ext, nt[y0:y1, x0:x1].astype(np.float64), d, q)
            if ok and np.all(np.abs(d2 - d) <= 1.0):
                d, val = d2, c2
    return d * f, val, None


def _estimate_single(mov: Prediction, pred: Prediction, lighting: bool, th: Thresholds, coarse_side: int,
                     window_px: int) -> _Estimate:
    h, w = mov.shape
    f = _level_factor((h, w), coarse_side)
    comps_c = pred.reduced(f)
    refit = lighting or comps_c.shape[0] > 1
    dc, cc, reason = _coarse_search(mov.reduced(f)[0].astype(np.float32), comps_c, f, th, lighting)
    if reason is not None:
        return _Estimate(None, cc, None, None, reason)
    edge = math.ceil(th.max_shift_px) + _TAPS + 1
    wins = _windows(h, w, window_px, edge)
    q = math.ceil(float(np.max(np.abs(dc)))) + math.ceil(0.5 * f) + _TAPS + 2
    dws, cws, oks, sds = [], [], [], []
    for y0, y1, x0, x1 in wins:
        comps = pred.region(y0 - _PAD, y1 + _PAD, x0 - _PAD, x1 + _PAD)
        m_ext = mov.region(y0 - _PAD - q, y1 + _PAD + q, x0 - _PAD - q, x1 + _PAD + q)[0]
        lm = _log(m_ext)
        ht, wt = comps.shape[1:]
        d = dc.copy()
        ok, c, sd = False, float("nan"), None
        # two stages: the normalization's 3 px high-pass (capture range), then FINE_SIGMA_PX
        # (the sharp albedo texture without the subsurface shading, which is smooth)
        for sig, passes in ((3.0, 1), (FINE_SIGMA_PX, 3 if refit else 1)):
            nm = _normalize_log(lm, sig).astype(np.float64)[_PAD:-_PAD, _PAD:-_PAD]
            for _ in range(passes):
                aligned = shift_image(m_ext, d[0], d[1])[q:q + ht, q:q + wt] if refit else None
                nt = _normalize_log(_target_log(comps, aligned, lighting), sig)[_PAD:-_PAD, _PAD:-_PAD]
                d2, c, ok, sd = _gn_single(nm, nt.astype(np.float64), d, q)
                if not ok:
                    break
                moved = float(np.max(np.abs(d2 - d)))
                d = d2
                if moved < 1e-3:
                    break
            if not ok:
                break
        dws.append(d)
        cws.append(c)
        oks.append(ok and sd is not None)
        sds.append(sd if sd is not None else np.full(2, np.nan))
    dw, cw, okw, sdw = np.array(dws), np.array(cws, float), np.array(oks, bool), np.array(sds)
    inl, reason = _decide(dw, cw, okw, dc, f, th)
    if reason is not None:
        good = cw[inl] if inl.any() else cw[np.isfinite(cw)]
        return _Estimate(None, float(np.mean(good)) if good.size else float("nan"), None, int(inl.sum()), reason)
    return _Estimate(dw[inl].mean(axis=0), float(np.mean(cw[inl])), _sigma(dw[inl], sdw[inl]), int(inl.sum()),
                     None)


def _sigma(dw: np.ndarray, sd: np.ndarray) -> float:
    """The standard error (length of the 2-vector) of the mean of the windows' estimates: the
    larger of their scatter's and the least-squares errors' (few windows scatter little by
    chance; a weakly determined direction shows in the least-squares errors)."""
    n = len(dw)
    scatter = float(np.linalg.norm(dw.std(axis=0, ddof=1))) / math.sqrt(n) if n > 1 else 0.0
    model = float(np.linalg.norm(np.sqrt(np.sum(sd * sd, axis=0)) / n))
    return max(scatter, model)


def estimate_complements(
    first: np.ndarray,
    second: np.ndarray,
    total: np.ndarray,
    *,
    thresholds: Thresholds | None = None,
    coarse_side: int = COARSE_SIDE_PX,
    window_px: int = WINDOW_PX,
    method: str | None = "complements",
) -> tuple[Registration, Registration]:
    """Translations of a complementary pair (``gradient_k``, ``gradient_k_inv``) against the
    frame under the sum of their patterns (full-on, same polarization), with the gates of
    :func:`estimate_shift`.

    Light adds up: ``W(I_k; d1) + W(I_k_inv; d2) = I_c`` for the true translations, with no
    lighting bias (moving both alike shifts the sum; moving them apart changes it where the
    gradient image has structure). Each frame must first correlate with ``total`` on the
    reduced level (the per-frame threshold; its peak also starts the search); the pair is then
    refined jointly by Gauss-Newton on a linear high-pass (linear, so the sum still holds), on
    the reduced level and in each window; each frame's estimate is gated like
    :func:`estimate_shift`'s, the correlation being the sum's with ``total``. When one frame is
    refused the other has no like-with-like reference and is refused too.
    """
    th = thresholds or Thresholds()
    a, b, c = _source(first), _source(second), _source(total)
    if not (tuple(a.shape) == tuple(b.shape) == tuple(c.shape)):
        raise ValueError("first, second and total must have one shape")
    h, w = c.shape
    f = _level_factor((h, w), coarse_side)
    ac, bc, cc_ = (s.reduced(f)[0].astype(np.float32) for s in (a, b, c))
    hc, wc = cc_.shape
    r_lim = math.ceil(th.max_shift_px / f) + 1
    r = int(min(r_lim, max(1, min(hc, wc) // 4)))
    nc = normalize_contrast(cc_).astype(np.float64)
    starts, own = [], []
    reasons: list[str | None] = [None, None]
    for i, img in enumerate((ac, bc)):
        dx, dy, val, edge = _peak(_ncc_search(nc, normalize_contrast(img).astype(np.float64), r), r)
        own.append(val)
        starts.append((dx, dy))
        if val < th.min_correlation:
            reasons[i] = (f"correlation {val:.3f} with the full-on frame below {th.min_correlation:g} on the "
                          f"reduced level (1/{f})")
        elif edge and r == r_lim:
            reasons[i] = f"correlation peak at the border of the search, beyond {th.max_shift_px:g} px"
    if reasons[0] or reasons[1]:
        out = []
        for i in range(2):
            why = reasons[i] or f"its complement was refused ({reasons[1 - i]})"
            out.append(_gate(None, None, own[i], None, why, th, method, {"own_correlation": round(own[i], 4)}))
        return out[0], out[1]
    d = np.array([*starts[0], *starts[1]], np.float64)
    q = math.ceil(float(np.max(np.abs(d)))) + _TAPS + 2
    hp_a, hp_b, hp_c = _highpass(ac), _highpass(bc), _highpass(cc_)
    if min(hc, wc) - 2 * q >= 8:
        d2, _, ok, _ = _gn_pair(hp_a, hp_b, hp_c[q:hc - q, q:wc - q], d, q)
        if ok and np.all(np.abs(d2 - d) <= 1.5):
            d = d2
    dc = d * f
    edge = math.ceil(th.max_shift_px) + _TAPS + 1
    wins = _windows(h, w, window_px, edge)
    q = math.ceil(float(np.max(np.abs(dc)))) + math.ceil(0.5 * f) + _TAPS + 2
    dws, cws, oks, sds = [], [], [], []
    for y0, y1, x0, x1 in wins:
        cw_ = _highpass(c.region(y0 - _PAD, y1 + _PAD, x0 - _PAD, x1 + _PAD)[0])[_PAD:-_PAD, _PAD:-_PAD]
        aw = _highpass(a.region(y0 - _PAD - q, y1 + _PAD + q, x0 - _PAD - q, x1 + _PAD + q)[0])[_PAD:-_PAD, _PAD:-_PAD]
        bw = _highpass(b.region(y0 - _PAD - q, y1 + _PAD + q, x0 - _PAD - q, x1 + _PAD + q)[0])[_PAD:-_PAD, _PAD:-_PAD]
        dd, corr, ok, sd = _gn_pair(aw, bw, cw_, dc, q)
        dws.append(dd)
        cws.append(corr)
        oks.append(ok and sd is not None)
        sds.append(sd if sd is not None else np.full(4, np.nan))
    dw, cw, okw, sdw = np.array(dws), np.array(cws, float), np.array(oks, bool), np.array(sds)
    inl, reason = _decide(dw, cw, okw, dc, f, th)
    res = []
    for i in range(2):
        det = {"own_correlation": round(own[i], 4)}
        if reason is not None:
            good = cw[inl] if inl.any() else cw[np.isfinite(cw)]
            res.append(_gate(None, None, float(np.mean(good)) if good.size else float("nan"), int(inl.sum()),
                             reason, th, method, det))
            continue
        comp = dw[inl][:, 2 * i:2 * i + 2]
        sigma = _sigma(comp, sdw[inl][:, 2 * i:2 * i + 2])
        res.append(_gate(comp.mean(axis=0), sigma, float(np.mean(cw[inl])), int(inl.sum()), None, th, method, det))
    return res[0], res[1]


# ------------------------------------------------------------------------- a whole session


def compensate_motion(
    frames: Mapping[Hashable, np.ndarray],
    *,
    reference: Hashable,
    cross_reference: Hashable | None = None,
    cross: set | frozenset | None = None,
    pairs: list[tuple[Hashable, Hashable]] | None = None,
    same_condition: Mapping[Hashable, Hashable] | None = None,
    skip: set | frozenset | None = None,
    thresholds: Thresholds | None = None,
    progress: Progress | None = None,
) -> dict[Hashable, Registration]:
    """Registrations of the frames of a session to the reference frame, each gated.

    Parameters
    ----------
    frames : mapping of key -> (H, W[, C]) image (channels are averaged for registration), or
        the frame's :class:`FrameSummary` (a frame not held whole; not the reference pair's
        frames nor a ``same_condition`` pair's, whose colour combination needs the whole frame).
    reference : key of the reference frame (full-on, parallel).
    cross_reference : key of the cross-polarized full-on frame: registered to the reference
        (the same condition), and the reference of every other cross-polarized frame, under the
        frame's lighting (:func:`lighting_prediction`); the shifts are composed.
    cross : keys of the cross-polarized frames.
    pairs : complementary parallel frames (``gradient_k``, ``gradient_k_inv``), registered
        jointly against the reference by :func:`estimate_complements`.
    same_condition : parallel frame -> the cross-polarized frame of its condition: registered
        against it in the channel combination without the surface reflection
        (:func:`specular_free`; colour frames), composed with that frame's registration.

    skip : keys left for later (registered to renderings by the caller): status ``pending``.
    thresholds : the gates (:class:`Thresholds`).
    progress : callable(fraction, message), optional

    Returns
    -------
    dict key -> Registration (its warp takes reference pixels to the frame's); apply with
    :func:`warp_to_reference`. Other parallel frames are registered to the reference under
    their own lighting.
    """
    if reference not in frames:
        raise ValueError(f"reference {reference!r} is not among the frames")
    th = thresholds or Thresholds()
    cross = set(cross or ())
    skip = set(skip or ())
    pairs = [(a, b) for a, b in (pairs or ()) if a in frames and b in frames]
    same = {p: c for p, c in (same_condition or {}).items() if p in frames and c in frames and p != reference}
    paired = {k for p in pairs for k in p} | set(same)
    regs: dict[Hashable, Registration] = {reference: Registration(np.eye(2, 3), 1.0, status="reference")}
    for k in skip:
        if k in frames and k != reference:
            regs[k] = Registration(np.eye(2, 3), float("nan"), status="pending")
    todo = [k for k in frames if k not in regs and k not in paired and k != cross_reference]
    total = len(todo) + len(pairs) + len(same) + 1
    done = 0

    def tick(msg: str) -> None:
        nonlocal done
        done += 1
        if progress is not None:
            progress(done / total, msg)

    grey = {k: _source(v) for k, v in frames.items() if k not in skip}
    base = None
    if cross_reference is not None and cross_reference in frames:
        mov, tgt, free = specular_free(_array(frames, cross_reference), _array(frames, reference))
        base = estimate_shift(mov, tgt, thresholds=th, method="full-on, cross against parallel" + (
            " (specular-free colour combination)" if free else ""))
        regs[cross_reference] = base
        tick(f"registered {cross_reference}")
    for key in todo:
        if key in cross and base is not None:
            local = estimate_shift(grey[key], grey[cross_reference], lighting=True, thresholds=th,
                                   method="cross-polarized full-on under the frame's lighting")
            regs[key] = _composed(base, local, th)
        else:
            regs[key] = estimate_shift(grey[key], grey[reference], lighting=True, thresholds=th,
                                       method="reference under the frame's lighting")
        tick(f"registered {key}")
    for ka, kb in pairs:
        regs[ka], regs[kb] = estimate_complements(grey[ka], grey[kb], grey[reference], thresholds=th,
                                                  method="complementary pair against the full-on frame")
        tick(f"registered pair {ka}, {kb}")
    for kp, kc in same.items():
        cross_w, par_w, free = specular_free(_array(frames, kc), _array(frames, kp))
        if not free:  # grey would compare the reflection's structure: the caller's renderings
            regs[kp] = Registration(np.eye(2, 3), float("nan"), status="pending")
            continue
        # the parallel frame moves; its own condition's cross frame is the prediction
        local = estimate_shift(par_w, cross_w, thresholds=th,
                               method="its condition's cross-polarized frame (specular-free colour combination)")
        regs[kp] = _composed(regs[kc], local, th, "the cross-polarized frame of its condition")
        tick(f"registered {kp}")
    return regs


def _array(frames: Mapping, key: Hashable) -> np.ndarray:
    if isinstance(frames[key], Prediction):
        raise TypeError(f"frame {key!r} must be given whole (its specular-free colour combination needs the "
                         "whole frame), not as a summary")
    return frames[key]


def specular_free(cross: np.ndarray, parallel: np.ndarray) -> tuple[np.ndarray, np.ndarray, bool]:
    """The cross- and parallel-polarized frames of one condition in a channel combination
    without the surface reflection: (cross, parallel, True), or their grey images and False
    where the frames have no colour to use.

    A parallel frame is its condition's subsurface light plus the polarization-preserving
    reflection (specular and single scattering), which is the light's colour; the subsurface
    light is the skin's. ``w = (s_b, 0, -s_r)``, with ``s`` the mean colour of ``parallel -
    cross`` (the reflection, however the two are misaligned), is orthogonal to the reflection:
    ``parallel @ w == cross @ w`` for the same subject position, so the two compare like with
    like. Used where more than 1 % of the combination would not be positive (a subject no
    redder than the light) are the grey images instead.
    """
    c = np.asarray(cross, np.float32)
    p = np.asarray(parallel, np.float32)
    if c.ndim != 3 or c.shape[-1] < 3 or c.shape != p.shape:
        return _grey(c), _grey(p), False
    spec = (p - c).reshape(-1, c.shape[-1]).mean(axis=0, dtype=np.float64)
    if not (spec[0] > 0 and spec[2] > 0):
        return _grey(c), _grey(p), False
    w = np.zeros(c.shape[-1], np.float32)
    w[0], w[2] = spec[2] / (spec[0] + spec[2]), -spec[0] / (spec[0] + spec[2])
    dc, dp = c @ w, p @ w
    if float(np.mean(dc <= 0)) > 0.01 or float(np.mean(dp <= 0)) > 0.01:
        return _grey(c), _grey(p), False
    return dc, dp, True


def _composed(base: Registration, local: Registration, th: Thresholds,
              what: str = "the cross-polarized full-on frame") -> Registration:
    """A frame's registration to ``what`` (``local``) composed with that one's (``base``)."""
    if base.status == "refused":
        return Registration(np.eye(2, 3), local.correlation, status="refused", estimate_px=local.estimate_px,
                            sigma_px=local.sigma_px, windows=local.windows, method=local.method,
                            reason=f"its reference, {what}, was refused ({base.reason})")
    if local.status == "refused":
        return local
    warp = compose(base.warp, local.warp)
    est = local.estimate_px
    if est is not None and base.estimate_px is not None:
        est = (round(est[0] + base.estimate_px[0], 6), round(est[1] + base.estimate_px[1], 6))
    sig = None if local.sigma_px is None else math.hypot(local.sigma_px, base.sigma_px or 0.0)
    # the composed shift passes the same gate: two real shifts that cancel are no shift
    if math.hypot(warp[0, 2], warp[1, 2]) < max(th.min_shift_px, th.noise_factor * (sig or 0.0)):
        warp = np.eye(2, 3)
    status = "applied" if not np.array_equal(warp, np.eye(2, 3)) else "static"
    return Registration(warp, local.correlation, status=status, estimate_px=est, sigma_px=sig,
                        windows=local.windows, method=local.method,
                        details={"relative_to_its_reference_px": [round(v, 4) for v in local.shift_px]})


# ------------------------------------------------------- ungated registration (a primitive)


def register(
    moving: np.ndarray,
    reference: np.ndarray,
    *,
    motion: str = "translation",
    sigma_px: float = 3.0,
    iterations: int = 200,
    eps: float = 1e-6,
    normalized: bool = False,
) -> Registration:
    """Estimate the warp that aligns ``moving`` onto ``reference``, without gates.

    Parameters
    ----------
    moving, reference : (H, W) or (H, W, C) arrays
        Raw frames (or already normalized ones with ``normalized=True``).
    motion : ``translation`` or ``euclidean``
        The motion model (OpenCV MOTION_TRANSLATION or MOTION_EUCLIDEAN).
    sigma_px : float
        Scale of :func:`normalize_contrast`.
    iterations, eps : ECC stopping criteria.

    Returns
    -------
    Registration (status ``estimated``)

    Notes
    -----
    Phase correlation of the normalized images (Hanning-windowed, on copies: OpenCV 4.14's
    ``phaseCorrelate`` multiplies its inputs by the window in place) gives a start however
    large the shift; ECC then refines it, on the normalized images blurred by a 5 x 5 Gaussian,
    and Gauss-Newton on the exact interpolation finishes translations. This is the primitive;
    sessions go through :func:`estimate_shift` and its gates.

    Examples
    --------
    >>> rng = np.random.default_rng(1)
    >>> ref = cv2.GaussianBlur(rng.random((96, 96)).astype(np.float32), (0, 0), 2.0)
    >>> mov = cv2.warpAffine(ref, np.float32([[1, 0, 1.5], [0, 1, -0.6]]), (96, 96),
    ...                      flags=cv2.INTER_CUBIC, borderMode=cv2.BORDER_REFLECT)
    >>> dx, dy = register(mov, 2.0 * ref + 0.1).shift_px
    >>> round(dx, 1), round(dy, 1)
    (1.5, -0.6)
    """
    if motion not in MOTIONS:
        raise ValueError(f"motion must be one of {', '.join(MOTIONS)}, got {motion!r}")
    mov = _grey(moving).copy() if normalized else normalize_contrast(moving, sigma_px=sigma_px)
    ref = _grey(reference).copy() if normalized else normalize_contrast(reference, sigma_px=sigma_px)
    if mov.shape != ref.shape:
        raise ValueError(f"moving and reference differ in size: {mov.shape} and {ref.shape}")
    h, w = ref.shape
    window = cv2.createHanningWindow((w, h), cv2.CV_32F)
    (dx, dy), _ = cv2.phaseCorrelate(ref.copy(), mov.copy(), window)
    warp = np.array([[1.0, 0.0, dx], [0.0, 1.0, dy]], dtype=np.float32)
    criteria = (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, int(iterations), float(eps))
    try:
        cc, warp = cv2.findTransformECC(ref, mov, warp, MOTIONS[motion], criteria, None, 5)
    except cv2.error:
        # No convergence (flat images): keep the phase-correlation estimate.
        cc = float("nan")
    warp = np.asarray(warp, dtype=np.float64)
    if motion == "translation":
        # OpenCV resamples at 1/32 pixel; finish with exact sub-pixel shifts.
        d, cc2 = _refine_translation(mov, ref, (warp[0, 2], warp[1, 2]))
        warp = _translation(d[0], d[1])
        cc = cc2 if math.isfinite(cc2) else cc
    return Registration(warp, float(cc))


def _shift_derivative(img: np.ndarray, dx: float, dy: float, axis: int, eps: float = 0.05) -> np.ndarray:
    """d shift_image(img, dx, dy) / d(dx) (axis 0) or d(dy) (axis 1), by central difference
    of the interpolation itself (consistent with it, unlike the image's finite difference)."""
    if axis == 0:
        return (shift_image(img, dx + eps, dy) - shift_image(img, dx - eps, dy)) / (2 * eps)
    return (shift_image(img, dx, dy + eps) - shift_image(img, dx, dy - eps)) / (2 * eps)


def _refine_translation(mov: np.ndarray, ref: np.ndarray, init, iterations: int = 15, margin: int = 6):
    """Gauss-Newton (Lucas-Kanade) on the translation with gain and offset removed:
    minimize |a W(mov; d) + b - ref|^2 over d, a, b."""
    h, w = ref.shape
    m = max(0, min(int(margin), h // 4, w // 4))
    inner = (slice(m, h - m or None), slice(m, w - m or None))
    r_img = ref.astype(np.float64)[inner].ravel()
    d = np.array(init, dtype=np.float64)
    mov64 = mov.astype(np.float64)
    for _ in range(int(iterations)):
        wm = shift_image(mov64, d[0], d[1])
        x = wm[inner].ravel()
        a_mat = np.stack([_shift_derivative(mov64, d[0], d[1], 0)[inner].ravel(),
                          _shift_derivative(mov64, d[0], d[1], 1)[inner].ravel(), x, np.ones_like(x)], 1)
        # model: ref ~ gain * (W + grad . step) + offset, linearized around gain ~ 1
        sol, *_ = np.linalg.lstsq(a_mat, r_img, rcond=None)
        gain = sol[2] if abs(sol[2]) > 1e-12 else 1.0
        step = np.clip(sol[:2] / gain, -0.5, 0.5)
        if not np.all(np.isfinite(step)):
            break
        d += step
        if float(np.max(np.abs(step))) < 1e-4:
            break
    wm = shift_image(mov64, d[0], d[1])[inner].ravel()
    cc = float(np.corrcoef(wm, r_img)[0, 1]) if wm.std() > 0 and r_img.std() > 0 else float("nan")
    return d, cc


def register_complements(
    first: np.ndarray,
    second: np.ndarray,
    total: np.ndarray,
    *,
    init: tuple[tuple[float, float], tuple[float, float]] = ((0.0, 0.0), (0.0, 0.0)),
    iterations: int = 20,
    margin: int = 8,
) -> tuple[Registration, Registration]:
    """Translations of a complementary pair of frames so that they add up to ``total``, over
    the whole frame and without gates (the primitive of :func:`estimate_complements`).

    Parameters
    ----------
    first, second : (H, W) arrays
        Frames under complementary patterns (``gradient_k`` and ``gradient_k_inv``).
    total : (H, W) array
        The reference frame under the sum of the patterns (full-on), same polarization.
    init : ((dx, dy), (dx, dy))
        Starting translations.
    iterations : int
        Gauss-Newton iterations.
    margin : int
        Border pixels left out of the fit.

    Returns
    -------
    (Registration, Registration) for ``first`` and ``second``.

    Notes
    -----
    Light adds up: ``I_k + I_k_inv = I_c`` for the same subject position, so the residual
    ``W(I_k; d_1) + W(I_k_inv; d_2) - I_c`` constrains both translations with no lighting
    bias. Gauss-Newton on the four translation components, O(iterations H W).
    """
    a, b, c = (_grey(x).astype(np.float64) for x in (first, second, total))
    if not (a.shape == b.shape == c.shape):
        raise ValueError("first, second and total must have one shape")
    h, w = c.shape
    m = max(0, min(int(margin), h // 4, w // 4))
    inner = (slice(m, h - m or None), slice(m, w - m or None))
    d = np.array([*init[0], *init[1]], dtype=np.float64)
    for _ in range(int(iterations)):
        wa = shift_image(a, d[0], d[1])
        wb = shift_image(b, d[2], d[3])
        r = (wa + wb - c)[inner].ravel()
        jac = np.stack([_shift_derivative(a, d[0], d[1], 0)[inner].ravel(),
                        _shift_derivative(a, d[0], d[1], 1)[inner].ravel(),
                        _shift_derivative(b, d[2], d[3], 0)[inner].ravel(),
                        _shift_derivative(b, d[2], d[3], 1)[inner].ravel()], 1)
        step, *_ = np.linalg.lstsq(jac, -r, rcond=None)
        step = np.clip(step, -1.0, 1.0)
        d += step
        if float(np.max(np.abs(step))) < 1e-4:
            break
    wa = shift_image(a, d[0], d[1])
    wb = shift_image(b, d[2], d[3])
    cc = float(np.corrcoef((wa + wb)[inner].ravel(), c[inner].ravel())[0, 1])
    return (Registration(_translation(d[0], d[1]), cc), Registration(_translation(d[2], d[3]), cc))
