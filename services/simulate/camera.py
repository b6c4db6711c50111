"""The camera of the simulated rig: exposure metering and raw-like noise.

A well-exposed 14-bit raw after black-level subtraction, full scale 1.0: photon shot noise
(Poisson as a Gaussian of variance e, exact above ~20 e-) plus Gaussian read noise
(Hasinoff 2014), quantization, clipping at the white level only. A frame holds
``radiance * exposure_s * sensitivity``; the exposure puts a percentile of the metered frame at
a fraction of full scale ("expose to the right").
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

__all__ = ["CameraModel", "apply_camera"]


@dataclass(frozen=True)
class CameraModel:
    """A well-exposed 14-bit raw camera, after black-level subtraction and scaling to full scale.

    ``full_well_e`` electrons reach the white level (1.0); photon shot noise is Poisson
    (Gaussian approximation, exact above ~20 e-), read noise Gaussian with ``read_noise_e``
    RMS, then quantization to ``bits`` bits and clipping at the white level. ``sensitivity``
    is full scale per unit radiance per second of exposure. The exposure puts the
    ``target_percentile`` of the brightest frame at ``target_level`` of full scale.
    ``averaged_shots`` raw shots are averaged per frame (noise variance / N), as a rig that
    fires each condition several times does.
    """

    full_well_e: float = 40000.0
    read_noise_e: float = 4.0
    bits: int = 14
    sensitivity: float = 1.0
    target_level: float = 0.8
    target_percentile: float = 99.9
    averaged_shots: int = 1



def _meter(img: np.ndarray, camera: CameraModel) -> float:
    """The metered level of a frame: the ``target_percentile`` of its brightest channel."""
    return float(np.percentile(img.max(axis=-1), camera.target_percentile))


def _exposure_for(peak: float, camera: CameraModel) -> float:
    """The exposure that puts a metered ``peak`` at ``target_level`` of full scale."""
    return camera.target_level / (peak * camera.sensitivity)


def apply_camera(radiance: np.ndarray, *, exposure_s: float, camera: CameraModel = CameraModel(),
                 noise: str = "realistic", rng: np.random.Generator | None = None) -> np.ndarray:
    """Pixel values (full scale, black 0, white 1) of a radiance image.

    ``signal = radiance * exposure_s * sensitivity``. ``noise="realistic"``: electrons
    ``e = signal * full_well``, plus shot noise ``sqrt(e) N(0, 1)`` and read noise
    ``read_noise_e N(0, 1)``, quantized to ``2^bits - 1`` levels and clipped at the white level
    (not at black: a raw file keeps the noise below its black level). ``noise="none"``: the
    ideal linear signal, unquantized and unclipped.
    """
    signal = np.asarray(radiance, np.float32) * np.float32(exposure_s * camera.sensitivity)
    if noise == "none":
        return signal.astype(np.float32)
    if noise != "realistic":
        raise ValueError(f"noise must be 'realistic' or 'none', got {noise!r}")
    if rng is None:
        raise ValueError("apply_camera with realistic noise needs rng")
    shots = int(camera.averaged_shots)
    if shots < 1:
        raise ValueError(f"camera.averaged_shots must be >= 1, got {camera.averaged_shots}")
    fw = np.float32(camera.full_well_e)
    e = np.maximum(signal, 0.0) * fw
    scale = np.float32(1.0 / math.sqrt(shots))
    e = e + np.sqrt(e) * scale * rng.standard_normal(e.shape, dtype=np.float32)
    e += np.float32(camera.read_noise_e) * scale * rng.standard_normal(e.shape, dtype=np.float32)
    levels = np.float32((2 ** int(camera.bits) - 1) * shots)  # the mean of N shots of whole DN
    out = np.round(e / fw * levels) / levels
    return np.minimum(out, np.float32(1.0)).astype(np.float32)

