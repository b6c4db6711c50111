"""The dome's channels for a rig, and which capture condition a pattern on them shows.

The channels follow the rig file (``channel_layout``): the rig's lights in file order, then the
flash (``point_light``) when the rig has one. A continuous ``led-sphere`` rig lists no lights;
its hardware is a dense sphere of ``LED_SPHERE_LEDS`` LEDs on a Fibonacci lattice (as Ma et al.
2007's 156-LED sphere), which the agent drives with the gradient weights of their directions.

Used by the driver (``capture_agent.dome``: the dome's light count must match the rig's), the
sequences (``capture_agent.sequences``) and the simulated camera (``classify_pattern``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from capture_agent import protocol as P

LED_SPHERE_LEDS = 156


@dataclass(frozen=True)
class ChannelLayout:
    """The dome's channels for a rig: directions (N, 3), irradiance scale per channel (N,),
    calibrated mean intensity (N,), the rig light id of each channel (None for LEDs of a
    continuous sphere and for the flash) and the flash channel (or None)."""

    directions: np.ndarray
    solid_angles: np.ndarray
    intensities: np.ndarray
    light_ids: tuple[int | None, ...]
    flash: int | None

    @property
    def n_channels(self) -> int:
        return len(self.light_ids)

    @property
    def lights(self) -> np.ndarray:
        """Indices of the channels that are rig lights or sphere LEDs (not the flash)."""
        return np.array([i for i in range(self.n_channels) if i != self.flash], dtype=int)


def fibonacci_sphere(n: int) -> np.ndarray:
    """``n`` nearly uniform unit directions on the whole sphere (golden-angle spiral)."""
    k = np.arange(n, dtype=np.float64) + 0.5
    z = 1.0 - 2.0 * k / n
    r = np.sqrt(np.maximum(0.0, 1.0 - z * z))
    phi = math.pi * (3.0 - math.sqrt(5.0)) * k
    return np.stack([r * np.cos(phi), r * np.sin(phi), z], axis=1)


def channel_layout(rig: Any) -> ChannelLayout:
    """The dome channels of a rig (see the module docstring)."""
    dirs, sas, ints, ids = [], [], [], []
    if rig.lights:
        for li in rig.lights:
            dirs.append(li.direction)
            sas.append(li.solid_angle_sr if li.solid_angle_sr > 0 else 1.0)
            ints.append(float(np.mean(li.intensity)))
            ids.append(li.id)
    elif getattr(rig, "continuous", False):
        for d in fibonacci_sphere(LED_SPHERE_LEDS):
            dirs.append(tuple(d))
            sas.append(4 * math.pi / LED_SPHERE_LEDS)
            ints.append(float(getattr(rig, "radiance", 1.0)))
            ids.append(None)
    else:
        raise ValueError(f"rig {rig.id}: no lights to drive")
    flash = None
    if getattr(rig, "point_light", None) is not None:
        flash = len(ids)
        dirs.append(rig.point_light.direction)
        sas.append(1.0)
        ints.append(float(np.mean(rig.point_light.intensity)))
        ids.append(None)
    return ChannelLayout(np.asarray(dirs, np.float64), np.asarray(sas, np.float64),
                         np.asarray(ints, np.float64), tuple(ids), flash)


def channel_weights(layout: ChannelLayout, condition: str) -> np.ndarray:
    """Per-channel weights (0..1) of a lighting condition: the rig's ``condition_weights`` of
    each light's direction; the flash channel stays 0."""
    from services.rigs import condition_weights

    w = np.zeros(layout.n_channels)
    w[layout.lights] = condition_weights(layout.directions[layout.lights], condition)
    return w


def pattern_emission(layout: ChannelLayout, pattern: P.Pattern) -> np.ndarray:
    """Relative emitted power per channel (0..1 of full drive, times calibrated intensity)."""
    return np.asarray(pattern.intensities, np.float64) / P.MAX_INTENSITY * layout.intensities


def classify_pattern(layout: ChannelLayout, pattern: P.Pattern, *, tol: float = 2e-3) -> dict[str, Any] | None:
    """Which condition a pattern shows: ``{"condition", "polarization", "light", "scale"}``.

    Returns None for a pattern that is no known condition (e.g. a mix), and the condition
    ``dark`` when every channel is off. ``scale`` is the emitted power relative to the rig's
    nominal condition (1 for the patterns ``shot_pattern`` makes with equal intensities).
    """
    if pattern.n_lights != layout.n_channels:
        raise ValueError(f"pattern has {pattern.n_lights} channels, the rig {layout.n_channels}")
    emitted = pattern_emission(layout, pattern)
    on = [i for i, v in enumerate(pattern.intensities) if v > 0]
    if not on:
        return {"condition": "dark", "polarization": "none", "light": None, "scale": 0.0}
    pols = {pattern.polarizers[i] for i in on}
    if len(pols) != 1:
        return None
    pol = pols.pop().manifest_name
    if len(on) == 1 and on[0] == layout.flash:
        return {"condition": "point", "polarization": pol, "light": None,
                "scale": float(pattern.intensities[on[0]] / P.MAX_INTENSITY)}
    if layout.flash is not None and layout.flash in on:
        return None
    lights = layout.lights
    if len(on) == 1 and layout.light_ids[on[0]] is not None:
        return {"condition": "olat", "polarization": pol, "light": layout.light_ids[on[0]],
                "scale": float(pattern.intensities[on[0]] / P.MAX_INTENSITY)}
    got = emitted[lights]
    for cond in ("full_on", *[f"gradient_{a}{s}" for s in ("", "_inv") for a in "xyz"]):
        w = channel_weights(layout, cond)[lights]
        if not np.any(w > 0):
            continue
        scale = float(np.dot(got, w) / np.dot(w, w))
        if scale > 0 and np.max(np.abs(got - scale * w)) <= tol * max(scale, 1e-9) + 1.5 / P.MAX_INTENSITY:
            return {"condition": cond, "polarization": pol, "light": None, "scale": scale}
    return None
