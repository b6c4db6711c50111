"""Capture sequences built from a rig file, and the session folder they produce (SPEC section 4).

The dome's channels follow the rig file (``capture_agent.channels.channel_layout``): the rig's
lights, then the flash; a continuous ``led-sphere`` rig's manifest still says ``continuous``
(no light list).

Sequences (``build_sequence``):

- ``gradient`` on ``dome12`` and ``led-sphere``: full_on, gradient_x, gradient_y, gradient_z
  and the complements gradient_x_inv ... (Wilson et al. 2010) in parallel, then the same in
  cross polarization (one polarizer switch), then the flash pair (point, parallel and cross):
  16 frames. The complements roughly halve the specular normals' noise (the gradient is
  ``I_k - I_k_inv`` instead of ``2 I_k - I_c``); ``complements=False`` gives the 10-frame
  sequence.
- ``olat``: one light at a time, each light in each polarization (any rig with discrete
  lights; ``olat`` rigs take this sequence by default).

Weights: light i with direction w_i has weight (1 + w_i,k) / 2 in gradient k, (1 - w_i,k) / 2
in its complement, 1 in full_on (SPEC section 4). The drive level is that weight times 65535,
scaled by I_min / I_i (the rig's calibrated intensity of light i, mean of RGB, against the
dimmest light), so that each light *emits* in proportion to its weight; the frames of a
gradient session are then those of a rig whose lights all have the intensity I_min. OLAT
frames drive each light fully and the manifest gives its calibrated intensity.

Exposure: the base exposure, lengthened for conditions that give less irradiance at normal
incidence than full_on, by the ratio of the two (at most 64x); the flash pair takes the base
exposure (its specular highlight is about as bright as full_on's).

One shot: set the pattern (all lights and polarizers in one transfer), trigger the exposure
(the dome fires the camera), read the frame, wait for the dome to be ready. The session is
written under the spool's ``incoming/`` and moved into ``sessions/`` only when complete: a
fault (a ``DomeError``, a camera error, Ctrl-C) leaves nothing behind but the error.
"""

from __future__ import annotations

import datetime as _dt
import json
import os
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from capture_agent import protocol as P
from capture_agent.channels import ChannelLayout, channel_layout, channel_weights
from capture_agent.dome import DomeError
from services.progress import Progress

MAX_EXPOSURE_FACTOR = 64.0
_COND_SHORT = {"full_on": "full_on", "point": "point", "olat": "olat",
               **{f"gradient_{a}": f"grad_{a}" for a in "xyz"},
               **{f"gradient_{a}_inv": f"grad_{a}_inv" for a in "xyz"}}
_POL_SHORT = {"parallel": "par", "cross": "cross", "none": "none"}


@dataclass(frozen=True)
class Shot:
    """One frame of a sequence: its manifest entry and the per-channel weights (0..1)."""

    file: str
    condition: str
    polarization: str
    weights: tuple[float, ...]
    exposure_s: float
    light: int | None = None
    direction: tuple[float, float, float] | None = None
    intensity: tuple[float, float, float] | None = None


def _file_name(condition: str, polarization: str, light: int | None = None) -> str:
    base = _COND_SHORT[condition]
    if light is not None:
        base += f"_{light:03d}" if isinstance(light, int) else f"_{light}"
    return f"{base}_{_POL_SHORT[polarization]}.exr"


def _irradiance(layout: ChannelLayout, w: np.ndarray) -> float:
    cos = np.clip(layout.directions[:, 2], 0.0, None)
    return float(np.sum(w * layout.intensities * layout.solid_angles * cos))


def _exposure(layout: ChannelLayout, w: np.ndarray, base: float) -> float:
    full = _irradiance(layout, channel_weights(layout, "full_on"))
    e = _irradiance(layout, w)
    factor = 1.0 if e <= 0 else min(max(full / e, 1.0), MAX_EXPOSURE_FACTOR)
    return float(min(round(base * factor, 6), P.MAX_EXPOSURE_US / 1e6))


def sequence_kinds(rig: Any) -> tuple[str, ...]:
    kinds = ["gradient"] if rig.kind in ("dome12", "led-sphere") else []
    if rig.lights:
        kinds.append("olat")
    return tuple(kinds)


def build_sequence(rig: Any, *, kind: str | None = None, exposure_s: float = 0.01,
                   polarizations: Sequence[str] | None = None, complements: bool = True,
                   flash: bool = True) -> list[Shot]:
    """The shots of a capture sequence for ``rig`` (see the module docstring).

    Parameters
    ----------
    rig : a ``services.rigs.Rig``.
    kind : ``gradient`` (default for dome12 and led-sphere) or ``olat`` (default for olat rigs).
    exposure_s : the full_on exposure; other conditions are lengthened to match its irradiance.
    polarizations : default ``parallel, cross`` for polarized rigs, ``none`` otherwise.
    complements : add gradient_x_inv ... (default on).
    flash : add the point pair where the rig has a flash.
    """
    if kind is None:
        kind = "olat" if rig.kind == "olat" else "gradient"
    if kind not in sequence_kinds(rig):
        raise ValueError(f"rig {rig.id} ({rig.kind}) has no {kind!r} sequence (it has: "
                         f"{', '.join(sequence_kinds(rig)) or 'none'})")
    if not exposure_s > 0:
        raise ValueError(f"exposure_s must be > 0, got {exposure_s}")
    if polarizations is None:
        polarizations = ("parallel", "cross") if getattr(rig, "polarized", True) else ("none",)
    for pol in polarizations:
        if pol not in _POL_SHORT:
            raise ValueError(f"polarization must be parallel, cross or none, got {pol!r}")
    if "none" in polarizations and len(polarizations) > 1:
        raise ValueError("a session does not mix unpolarized ('none') and polarized frames")
    layout = channel_layout(rig)
    shots: list[Shot] = []
    if kind == "gradient":
        conditions = ["full_on", "gradient_x", "gradient_y", "gradient_z"]
        if complements:
            conditions += ["gradient_x_inv", "gradient_y_inv", "gradient_z_inv"]
        for pol in polarizations:
            for cond in conditions:
                w = channel_weights(layout, cond)
                shots.append(Shot(_file_name(cond, pol), cond, pol, tuple(w), _exposure(layout, w, exposure_s)))
    else:
        for pol in polarizations:
            for ch in layout.lights:
                w = np.zeros(layout.n_channels)
                w[ch] = 1.0
                lid = layout.light_ids[ch]
                li = rig.light(lid)
                shots.append(Shot(_file_name("olat", pol, lid), "olat", pol, tuple(w),
                                  _exposure(layout, w, exposure_s), light=lid, direction=li.direction,
                                  intensity=tuple(li.intensity)))
    if flash and layout.flash is not None:
        w = np.zeros(layout.n_channels)
        w[layout.flash] = 1.0
        p = rig.point_light
        for pol in polarizations:
            # The flash's specular highlight is as bright as full_on's: the base exposure.
            shots.append(Shot(_file_name("point", pol), "point", pol, tuple(w),
                              float(exposure_s), direction=tuple(p.direction),
                              intensity=tuple(p.intensity)))
    return shots


def shot_pattern(layout: ChannelLayout, shot: Shot) -> P.Pattern:
    """Drive levels and polarizer states of a shot, compensating calibrated intensities."""
    w = np.asarray(shot.weights, np.float64)
    if w.shape != (layout.n_channels,):
        raise ValueError(f"shot {shot.file} has {w.size} weights for {layout.n_channels} channels")
    ref = layout.intensities.copy()
    lights = layout.lights
    if shot.condition != "olat" and len(lights):
        ref[lights] = np.min(layout.intensities[lights]) / np.maximum(layout.intensities[lights], 1e-12)
    else:
        ref[lights] = 1.0
    if layout.flash is not None:
        ref[layout.flash] = 1.0
    levels = np.clip(np.rint(w * ref * P.MAX_INTENSITY), 0, P.MAX_INTENSITY).astype(int)
    pol = P.Polarizer.from_name(shot.polarization)
    pols = tuple(pol if lv > 0 else P.Polarizer.OFF for lv in levels)
    return P.Pattern(tuple(int(v) for v in levels), pols)


# -- the session folder ------------------------------------------------------------------------
def new_ids(station: str, seq: int, now: _dt.datetime | None = None) -> tuple[str, str]:
    """(local_id, client_session_id) for a new session: ``<station>/<UTC time>/<NNNN>``."""
    now = now or _dt.datetime.now(_dt.UTC)
    stamp = now.strftime("%Y-%m-%dT%H:%M:%SZ")
    local = f"{now.strftime('%Y%m%dT%H%M%S')}{now.microsecond // 1000:03d}Z-{seq:04d}"
    return local, f"{station}/{stamp}/{seq:04d}"


def build_manifest(*, client_session_id: str, subject: str, region: str, rig: Any,
                   camera_info: dict[str, Any], frames: list[dict[str, Any]],
                   extra: dict[str, Any] | None = None) -> dict[str, Any]:
    """The ``session.json`` object of SPEC section 4."""
    manifest = {
        "schema": "microgeo.capture/1",
        "client_session_id": client_session_id,
        "subject": {"id": subject, "region": region},
        "rig": rig.to_manifest(),
        "camera": camera_info,
        "frames": frames,
    }
    if extra:
        manifest.update(extra)
    return manifest


def run_sequence(dome: Any, camera: Any, shots: Sequence[Shot], layout: ChannelLayout, out_dir: Path,
                 *, pixel_size_um: float, progress: Progress | None = None) -> list[dict[str, Any]]:
    """Shoot every shot into ``out_dir``; returns the manifest's frame entries (with sha256)."""
    from services.files import sha256_file
    from services.imageio import write_exr

    frames = []
    for k, shot in enumerate(shots):
        if progress is not None:
            progress(k / len(shots), shot.file)
        dome.wait_ready()
        dome.set_pattern(shot_pattern(layout, shot))
        dome.trigger(shot.exposure_s)
        pixels = camera.capture(shot.exposure_s)
        dome.wait_ready()
        path = out_dir / shot.file
        write_exr(path, np.asarray(pixels, dtype=np.float32), kind="image", pixel_size_um=pixel_size_um,
                  extra={"microgeo:condition": shot.condition, "microgeo:polarization": shot.polarization,
                         "microgeo:exposure_s": float(shot.exposure_s)})
        entry: dict[str, Any] = {"file": shot.file, "condition": shot.condition,
                                 "polarization": shot.polarization, "sha256": sha256_file(path),
                                 "exposure_s": shot.exposure_s}
        if shot.condition == "olat":
            entry["light"] = shot.light
        if shot.condition == "point":
            entry["direction"] = [round(c, 6) for c in shot.direction]
            entry["intensity"] = [round(c, 6) for c in shot.intensity]
        frames.append(entry)
    dome.all_off()
    if progress is not None:
        progress(1.0, "frames done")
    return frames


def capture_session(dome: Any, camera: Any, rig: Any, spool: Any, *, subject: str, region: str,
                    station: str = "rig", kind: str | None = None, exposure_s: float = 0.01,
                    progress: Progress | None = None, **sequence_options: Any):
    """Run a sequence and spool the session; returns the ``SpooledSession``.

    On any error the partial folder is deleted and the lights are switched off (best effort)
    before the error propagates: the spool never holds part of a session.
    """
    from services.manifest import validate_manifest

    if not isinstance(subject, str) or not subject.strip():
        raise ValueError("subject must be a non-empty id")
    shots = build_sequence(rig, kind=kind, exposure_s=exposure_s, **sequence_options)
    layout = channel_layout(rig)
    if dome.n_lights != layout.n_channels:
        raise ValueError(f"rig {rig.id} needs {layout.n_channels} dome channels, the dome has {dome.n_lights}")
    seq = len(spool.sessions()) + 1
    local_id, client_id = new_ids(station, seq)
    partial = spool.new_partial(local_id)
    try:
        info = camera.info()
        frames = run_sequence(dome, camera, shots, layout, partial, pixel_size_um=info["pixel_size_um"],
                              progress=progress)
        extra = {"capture": {
            "agent": "microgeo-capture-agent/1",
            "captured_at": _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds"),
            "sequence": kind or ("olat" if rig.kind == "olat" else "gradient"),
            "dome": {"serial": dome.identity.serial, "firmware": dome.identity.firmware_version,
                     "vendor": dome.identity.vendor},
            "camera": camera.describe() if hasattr(camera, "describe") else type(camera).__name__,
        }}
        if hasattr(camera, "radiometric_calibration"):  # a white standard: albedos in reflectance
            extra["calibration"] = {"radiometric": camera.radiometric_calibration()}
        manifest = build_manifest(client_session_id=client_id, subject=subject, region=region, rig=rig,
                                  camera_info=info, frames=frames, extra=extra)
        # Our own bugs are caught before the session leaves the rig; the normalized form
        # (SPEC region names) is what the server stores, so it is what we keep.
        manifest = validate_manifest(manifest)
        tmp = partial / ".session.json.tmp"
        tmp.write_text(json.dumps(manifest, indent=2))
        os.replace(tmp, partial / "session.json")
        return spool.add_session(partial, local_id)
    except BaseException:
        spool.discard_partial(partial)
        try:
            dome.all_off()
        except DomeError:
            pass  # the dome is gone or refusing: the original error says why
        raise
