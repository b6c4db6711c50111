"""Motion compensation between the frames of a capture session (SPEC section 5).

A subject moves a little between the frames of a sequence; the photometric estimators combine
frames pixel by pixel, so every frame is first warped onto the reference frame (full-on,
parallel polarization). The frames are lit differently, so they are compared after a
photometric normalization that keeps only local structure: a high-pass (the image minus its
Gaussian blur) divided by its local RMS contrast. A translation (or a rigid motion) is then
estimated by phase correlation for a coarse start and refined by the enhanced correlation
coefficient (ECC) maximization of Evangelidis and Psarakis (OpenCV ``findTransformECC``).

Cross-polarized frames show the subsurface light only, which looks different from the
parallel frames; each is registered to the cross-polarized full-on frame, and that one to the
reference, and the two warps are composed.

References
----------
.. [1] G. D. Evangelidis and E. Z. Psarakis, "Parametric image alignment using enhanced
       correlation coefficient maximization", IEEE PAMI 30(10), 2008.
.. [2] C. D. Kuglin and D. C. Hines, "The phase correlation image alignment method", 1975.
"""

from __future__ import annotations

import math
from collections.abc import Hashable, Mapping
from dataclasses import dataclass

import cv2
import numpy as np

from services.progress import Progress

MOTIONS = {"translation": cv2.MOTION_TRANSLATION, "euclidean": cv2.MOTION_EUCLIDEAN}


@dataclass
class Registration:
    """A 2 x 3 warp taking reference pixel coordinates (x: column, y: row) to the moving
    frame's, with ECC's correlation coefficient after alignment (1 = identical structure)."""

    warp: np.ndarray
    correlation: float

    @property
    def shift_px(self) -> tuple[float, float]:
        """(dx, dy): the moving frame's content sits this far right and down."""
        return float(self.warp[0, 2]), float(self.warp[1, 2])


def _grey(img: np.ndarray) -> np.ndarray:
    a = np.asarray(img, dtype=np.float32)
    if a.ndim == 3:
        a = a.mean(axis=-1)
    if a.ndim != 2:
        raise ValueError(f"image must be (H, W) or (H, W, C), got shape {np.shape(img)}")
    return a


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
    shading at the scale of the texture biases the registration towards the light (a frame
    lit from +x looks shifted by most of a pixel on skin). The log and a short high-pass
    keep the texture and little of the shading; what remains is handled by the complement
    constraint (:func:`register_complements`) or by registering to a rendering of the frame.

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
        pos = g[g > 0]
        floor = max(float(np.percentile(pos, 1.0)) * 0.1, 1e-12) if pos.size else 1e-12
        g = np.log(np.maximum(g, floor)).astype(np.float32)
    if presmooth_px > 0:
        g = cv2.GaussianBlur(g, (0, 0), presmooth_px, borderType=cv2.BORDER_REFLECT)
    hp = g - cv2.GaussianBlur(g, (0, 0), sigma_px, borderType=cv2.BORDER_REFLECT)
    rms = float(np.sqrt(np.mean(hp * hp)))
    return (hp / max(rms, 1e-30)).astype(np.float32)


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
    """Estimate the warp that aligns ``moving`` onto ``reference``.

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
    Registration

    Notes
    -----
    Phase correlation of the normalized images (Hanning-windowed) gives a start to within a
    fraction of a pixel however large the shift; ECC then refines it, on the normalized
    images blurred by a 5 x 5 Gaussian. O(HW log HW + iterations HW).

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
    mov = _grey(moving) if normalized else normalize_contrast(moving, sigma_px=sigma_px)
    ref = _grey(reference) if normalized else normalize_contrast(reference, sigma_px=sigma_px)
    if mov.shape != ref.shape:
        raise ValueError(f"moving and reference differ in size: {mov.shape} and {ref.shape}")
    h, w = ref.shape
    window = cv2.createHanningWindow((w, h), cv2.CV_32F)
    (dx, dy), _ = cv2.phaseCorrelate(ref, mov, window)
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
        warp = np.array([[1.0, 0.0, d[0]], [0.0, 1.0, d[1]]])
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


def compose(first: np.ndarray, second: np.ndarray) -> np.ndarray:
    """The 2 x 3 warp ``x -> second(first(x))``."""
    a = np.vstack([np.asarray(first, np.float64), [0.0, 0.0, 1.0]])
    b = np.vstack([np.asarray(second, np.float64), [0.0, 0.0, 1.0]])
    return (b @ a)[:2]


def _lanczos_taps(frac: float, a: int = 4) -> np.ndarray:
    """Lanczos-a weights for sampling at offset ``frac`` in [0, 1) from taps -a+1 .. a."""
    x = np.arange(-a + 1, a + 1, dtype=np.float64) - frac
    w = np.sinc(x) * np.sinc(x / a)
    return w / w.sum()


def shift_image(image: np.ndarray, dx: float, dy: float) -> np.ndarray:
    """Sample ``image`` at (x + dx, y + dy) (x columns, y rows): a sub-pixel translation.

    Separable Lanczos-4 interpolation at the exact fractional offsets with mirrored borders
    (OpenCV's ``warpAffine`` rounds positions to 1/32 pixel, too coarse for registering
    frames whose differences are the signal). Keeps the dtype and shape.

    Examples
    --------
    >>> img = np.arange(20.0).reshape(4, 5)
    >>> float(shift_image(img, 1.0, 0.0)[1, 1])  # the pixel to the right
    7.0
    """
    img = np.asarray(image)
    out = img.astype(np.float64)
    for axis, d in ((1, float(dx)), (0, float(dy))):
        if d == 0.0:
            continue
        base = math.floor(d)
        frac = d - base
        n = out.shape[axis]
        idx = np.arange(n) + base
        taps = _lanczos_taps(frac) if frac > 1e-12 else np.array([1.0])
        offsets = np.arange(-3, 5) if frac > 1e-12 else np.array([0])
        acc = np.zeros_like(out)
        for off, wt in zip(offsets, taps):
            j = idx + off
            # mirror (reflect-101) indices into [0, n)
            period = 2 * (n - 1) if n > 1 else 1
            j = np.abs(np.mod(j, period)) if n > 1 else np.zeros_like(j)
            j = np.where(j >= n, period - j, j)
            acc += wt * np.take(out, j, axis=axis)
        out = acc
    return out.astype(img.dtype, copy=False)


def warp_to_reference(image: np.ndarray, warp: np.ndarray) -> np.ndarray:
    """Resample ``image`` at ``warp(x)`` for every reference pixel x, so it lines up with the
    reference frame (translations: :func:`shift_image`; rigid motions: OpenCV Lanczos with
    mirrored borders). Keeps the dtype and shape."""
    img = np.asarray(image)
    wm = np.asarray(warp, np.float64)
    if np.allclose(wm[:, :2], np.eye(2), atol=1e-12):
        return shift_image(img, wm[0, 2], wm[1, 2])
    h, w = img.shape[:2]
    flags = cv2.INTER_LANCZOS4 | cv2.WARP_INVERSE_MAP
    out = cv2.warpAffine(np.ascontiguousarray(img), wm, (w, h), flags=flags,
                         borderMode=cv2.BORDER_REFLECT_101)
    return out.reshape(img.shape).astype(img.dtype, copy=False)


def compensate_motion(
    frames: Mapping[Hashable, np.ndarray],
    *,
    reference: Hashable,
    cross_reference: Hashable | None = None,
    cross: set | frozenset | None = None,
    pairs: list[tuple[Hashable, Hashable]] | None = None,
    motion: str = "translation",
    progress: Progress | None = None,
) -> dict[Hashable, Registration]:
    """Registrations of every frame of a session to the reference frame.

    Parameters
    ----------
    frames : mapping of key -> (H, W[, C]) image
        All frames of a session (channels are averaged for registration).
    reference : key
        The reference frame (full-on, parallel).
    cross_reference : key, optional
        The cross-polarized full-on frame; frames in ``cross`` are registered to it (same
        polarization, same look) and the result composed with its registration to
        ``reference``.
    cross : set of keys, optional
        Keys of cross-polarized frames.
    pairs : list of (key, key), optional
        Complementary parallel frames (``gradient_k``, ``gradient_k_inv``) whose sum is the
        reference's lighting; each pair is refined with :func:`register_complements`.
    motion : ``translation`` or ``euclidean`` (pairs are always refined as translations).
    progress : callable(fraction, message), optional

    Returns
    -------
    dict key -> Registration (its warp takes reference pixels to the frame's); apply with
    :func:`warp_to_reference`.

    Notes
    -----
    Every frame first gets an ECC registration of :func:`normalize_contrast` images, to the
    reference or (cross-polarized) to the cross-polarized full-on frame; then complementary
    pairs are refined jointly against the reference.
    """
    if reference not in frames:
        raise ValueError(f"reference {reference!r} is not among the frames")
    cross = set(cross or ())
    norm = {k: normalize_contrast(v) for k, v in frames.items()}
    regs: dict[Hashable, Registration] = {reference: Registration(np.eye(2, 3), 1.0)}
    base = None
    if cross_reference is not None and cross_reference in frames:
        base = register(norm[cross_reference], norm[reference], motion=motion, normalized=True)
        regs[cross_reference] = base
    keys = [k for k in frames if k not in regs]
    total = len(keys) + len(pairs or ())
    for i, key in enumerate(keys):
        if base is not None and key in cross:
            local = register(norm[key], norm[cross_reference], motion=motion, normalized=True)
            regs[key] = Registration(compose(base.warp, local.warp), local.correlation)
        else:
            regs[key] = register(norm[key], norm[reference], motion=motion, normalized=True)
        if progress is not None:
            progress((i + 1) / max(total, 1), f"registered {key}")
    for j, (ka, kb) in enumerate(pairs or ()):
        if ka in frames and kb in frames:
            ra, rb = register_complements(
                frames[ka], frames[kb], frames[reference],
                init=(regs[ka].shift_px, regs[kb].shift_px))
            regs[ka], regs[kb] = ra, rb
        if progress is not None:
            progress((len(keys) + j + 1) / max(total, 1), f"registered pair {ka}, {kb}")
    return regs


def register_complements(
    first: np.ndarray,
    second: np.ndarray,
    total: np.ndarray,
    *,
    init: tuple[tuple[float, float], tuple[float, float]] = ((0.0, 0.0), (0.0, 0.0)),
    iterations: int = 20,
    margin: int = 8,
) -> tuple[Registration, Registration]:
    """Translations of a complementary pair of frames so that they add up to ``total``.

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
    Light adds up: ``I_k + I_k_inv = I_c`` for the same subject position. Registering each
    gradient frame to the full-on frame on its own is biased, because a light from one side
    shifts the shading of every pore towards the other; the sum has no such bias, and the
    residual ``W(I_k; d_1) + W(I_k_inv; d_2) - I_c`` constrains both translations (moving
    both alike shifts the sum, moving them apart changes it where the gradient image has
    structure). Gauss-Newton on the four translation components (Lucas-Kanade on the sum,
    image gradients by central differences), O(iterations H W).

    References
    ----------
    .. [1] B. D. Lucas and T. Kanade, "An iterative image registration technique", IJCAI 1981;
       C. A. Wilson et al., "Temporal upsampling of performance geometry using photometric
       alignment", ACM TOG 29(2), 2010 (aligning complementary gradient frames).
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
    return (Registration(np.array([[1.0, 0.0, d[0]], [0.0, 1.0, d[1]]]), cc),
            Registration(np.array([[1.0, 0.0, d[2]], [0.0, 1.0, d[3]]]), cc))
