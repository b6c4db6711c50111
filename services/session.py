"""Capture sessions (SPEC section 4): read, validate and normalize a session folder.

A session folder holds ``session.json`` (schema ``microgeo.capture/1``) and the frames it
lists. :func:`load_session` checks the manifest against the files before any science runs:

- the manifest: schema, rig kind and lights, camera (pitch, size, black and white level,
  view, the optional pinhole ``intrinsics``), each frame's condition, polarization,
  ``direction`` (``point``) or ``light`` (``olat``), exposure, and no two frames for the same
  condition and polarization (and light);
- the files: present, SHA-256 as listed, the camera's width and height, the same channel count
  for every frame, finite values;
- the signal: not saturated (at most ``max_saturated_fraction`` of the pixels at the white
  level in any channel; fewer are recorded in ``Session.saturated``) and not black (the
  99.5th percentile above ``min_signal`` of full scale).

Every problem raises :class:`services.errors.InvalidInput` naming the frame file (or the
manifest field) and the problem, so a failed job says what to fix.

Frames come back linear float32 in units of full scale per second of exposure:
``(raw - black_level) / (white_level - black_level) / exposure_s`` (an ``exposure_s`` of 1 is
assumed where a frame gives none), so frames taken with different exposures combine directly;
divided further by the camera's gain once :meth:`Session.apply_gain` has been given it (the
measurement's radiometric calibration, from ``calibration.radiometric``: :class:`WhiteStandard`).
"""

from __future__ import annotations

import json
import math
import os
import re
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from services.errors import ImageFileError, InvalidInput
from services.files import sha256_file
from services.imageio import RowReader
from services.manifest import INTRINSICS_KEYS
from services.manifest_models import (  # SPEC section 4, once
    CONDITIONS,
    POLARIZATIONS,
    RIG_KINDS,
    SCHEMA,
)

GRADIENT_AXES = ("x", "y", "z")
MAX_SATURATED_FRACTION = 0.05
MIN_SIGNAL = 2e-3
_LUMA = np.array([0.2989, 0.5870, 0.1140])  # Rec. 601, as services.photometry.LUMA


@dataclass(frozen=True)
class Light:
    """One calibrated light of a rig: unit ``direction`` (surface to light, SPEC section 2),
    ``solid_angle_sr`` of the source as seen from the patch (0 for a point source) and RGB
    ``intensity`` (radiance of the source, so its irradiance at normal incidence is
    ``intensity * solid_angle_sr``; a point source gives its irradiance directly)."""

    id: int | str
    direction: tuple[float, float, float]
    solid_angle_sr: float
    intensity: tuple[float, float, float]


@dataclass(frozen=True)
class WhiteStandard:
    """``calibration.radiometric`` of ``session.json``: a flat diffuse white standard of
    Lambertian ``reflectance`` (RGB), facing the camera at the patch, captured under the full-on
    pattern through the analyser ``polarization`` with ``exposure_s``; ``value`` is its camera
    value (RGB, full scale after the black and white level)."""

    reflectance: tuple[float, float, float]
    value: tuple[float, float, float]
    exposure_s: float
    polarization: str
    condition: str = "full_on"

    def level_per_s(self) -> np.ndarray:
        """The standard's camera value per second of exposure (the frames' unit), RGB."""
        return np.asarray(self.value, np.float64) / self.exposure_s

    def to_dict(self) -> dict[str, Any]:
        return {"reflectance": list(self.reflectance), "value": list(self.value), "exposure_s": self.exposure_s,
                "polarization": self.polarization, "condition": self.condition}


@dataclass(frozen=True)
class Frame:
    """One listed frame; ``direction`` is set for ``point`` frames and for ``olat`` frames
    (from the rig's light ``light``)."""

    file: str
    path: Path
    condition: str
    polarization: str
    sha256: str | None
    exposure_s: float
    direction: tuple[float, float, float] | None = None
    light: int | str | None = None
    intensity: tuple[float, float, float] | None = None


@dataclass
class Session:
    """A validated capture session. ``frame(condition, polarization)`` finds one frame and
    ``pixels(frame)`` returns its normalized float32 pixels (H, W, C); ``saturated`` maps the
    file of each frame with clipped pixels (fewer than the refusal threshold) to their mask."""

    root: Path
    manifest: dict[str, Any]
    rig_kind: str
    rig_id: str
    lights: list[Light]
    pixel_size_um: float
    width: int
    height: int
    black_level: float
    white_level: float
    view: tuple[float, float, float]
    frames: list[Frame]
    channels: int = 0
    #: ``camera.intrinsics`` (fx, fy, cx, cy in pixels; an extension of SPEC section 4) or
    #: None: an orthographic camera.
    intrinsics: dict[str, float] | None = None
    #: ``calibration.radiometric`` (a diffuse white standard) or None: camera values.
    radiometric: WhiteStandard | None = None
    #: the camera's gain per channel that :meth:`pixels` divides by (None: 1)
    gain: np.ndarray | None = field(default=None, repr=False)
    max_saturated_fraction: float = MAX_SATURATED_FRACTION
    min_signal: float = MIN_SIGNAL
    saturated: dict[str, np.ndarray] = field(default_factory=dict, repr=False)
    _cache: dict[str, np.ndarray] = field(default_factory=dict, repr=False)

    def frame(self, condition: str, polarization: str, *, light: int | str | None = None) -> Frame | None:
        for f in self.frames:
            if f.condition == condition and f.polarization == polarization and (
                light is None or f.light == light
            ):
                return f
        return None

    def olat_frames(self, polarization: str) -> list[Frame]:
        return [f for f in self.frames if f.condition == "olat" and f.polarization == polarization]

    @property
    def polarizations(self) -> set[str]:
        return {f.polarization for f in self.frames}

    def pixels(self, frame: Frame) -> np.ndarray:
        if frame.file not in self._cache:
            self._cache[frame.file] = _read_frame(self, frame)
        return self._cache[frame.file]

    def blocks(self, frame: Frame, rows: int = 64):
        """Yield ``(y0, pixels)``: the frame's pixels as :meth:`pixels` gives them (float32,
        normalized, over the exposure and the gain), decoded in blocks of ``rows`` rows and
        not cached; for a frame already checked (by :meth:`pixels`)."""
        with RowReader(frame.path) as reader:
            nch = 3 if reader.nchannels == 4 else reader.nchannels
            black, fscale, exposure, inv_gain = _scaling(self, frame, nch)
            for y0, block in reader.blocks(rows):
                yield y0, _radiance((block[:, :, :nch] - black) / fscale, exposure, inv_gain)

    def region(self, frame: Frame, y0: int, y1: int, x0: int, x1: int) -> np.ndarray:
        """Rows ``y0:y1``, columns ``x0:x1`` of the frame's pixels as :meth:`pixels` gives
        them, decoding only the scanlines (tiles) they cross (:func:`services.exr_tiles.read_region`)."""
        from services.exr_tiles import image_info, read_region

        nch = image_info(frame.path)["nchannels"]
        nch = 3 if nch == 4 else nch
        px = read_region(frame.path, y0, y1, x0, x1, channels=list(range(nch)))
        px = px.reshape(px.shape[:2] + (nch,))
        black, fscale, exposure, inv_gain = _scaling(self, frame, nch)
        return _radiance((px - black) / fscale, exposure, inv_gain)

    def apply_gain(self, gain: np.ndarray) -> None:
        """Divide every frame by the camera's ``gain`` (one per channel, or one for all) from
        now on: the cached frames in place, frames read later as they are read."""
        g = np.asarray(gain, np.float64).reshape(-1)
        if g.size not in (1, 3) or not np.all(np.isfinite(g)) or not np.all(g > 0):
            raise ValueError(f"gain must be 1 or 3 finite numbers > 0, got {gain!r}")
        if self.gain is not None:
            raise ValueError("the session's frames are already divided by a gain")
        self.gain = g
        for px in self._cache.values():
            px *= _inverse_gain(g, px.shape[-1])

    def release(self, keep: set[str] | frozenset[str] = frozenset(), *,
                only: set[str] | frozenset[str] | None = None) -> None:
        """Drop the cached pixels of every frame not in ``keep`` (file names), or with
        ``only`` of just those frames; a later :meth:`pixels` reads the frame again."""
        names = [k for k in self._cache if k not in keep] if only is None else [k for k in only
                                                                                   if k in self._cache]
        for name in names:
            del self._cache[name]

    def camera_matrix(self) -> np.ndarray | None:
        """The pinhole K ``[[fx, 0, cx], [0, fy, cy], [0, 0, 1]]`` (pixels), or None."""
        if self.intrinsics is None:
            return None
        k = self.intrinsics
        return np.array([[k["fx"], 0.0, k["cx"]], [0.0, k["fy"], k["cy"]], [0.0, 0.0, 1.0]])

    def light_by_id(self, light_id: int | str) -> Light | None:
        for light in self.lights:
            if light.id == light_id:
                return light
        return None


def _fail(where: str, problem: str) -> InvalidInput:
    return InvalidInput(f"{where}: {problem}")


def _number(value: Any, where: str, *, positive: bool = False, nonneg: bool = False) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise _fail(where, f"must be a number, got {value!r}")
    x = float(value)
    if not math.isfinite(x):
        raise _fail(where, f"must be finite, got {value!r}")
    if positive and not x > 0:
        raise _fail(where, f"must be > 0, got {value!r}")
    if nonneg and x < 0:
        raise _fail(where, f"must be >= 0, got {value!r}")
    return x


def _vector(value: Any, where: str, *, unit: bool = True) -> tuple[float, float, float]:
    if not isinstance(value, (list, tuple)) or len(value) != 3:
        raise _fail(where, f"must be a list of 3 numbers, got {value!r}")
    v = np.array([_number(c, f"{where}[{i}]") for i, c in enumerate(value)], dtype=np.float64)
    if unit:
        norm = float(np.linalg.norm(v))
        if not 0.98 < norm < 1.02:
            raise _fail(where, f"must be a unit vector, has length {norm:.4f}")
        v = v / norm
    return tuple(float(c) for c in v)


def _parse_lights(rig: Mapping[str, Any], kind: str) -> list[Light]:
    raw = rig.get("lights")
    if raw is None:
        if kind == "led-sphere":
            return []
        raise _fail("session.json: rig.lights", f"required for a {kind} rig")
    if not isinstance(raw, list):
        raise _fail("session.json: rig.lights", "must be a list")
    lights, seen = [], set()
    for i, item in enumerate(raw):
        where = f"session.json: rig.lights[{i}]"
        if not isinstance(item, Mapping):
            raise _fail(where, "must be an object")
        lid = item.get("id", i)
        if isinstance(lid, bool) or not isinstance(lid, (int, str)) or lid == "":
            raise _fail(f"{where}.id", f"must be an integer or a non-empty string, got {lid!r}")
        if lid in seen:
            raise _fail(f"{where}.id", f"duplicate light id {lid}")
        seen.add(lid)
        if "direction" not in item:
            raise _fail(where, "missing 'direction'")
        direction = _vector(item["direction"], f"{where}.direction")
        sa = _number(item.get("solid_angle_sr", 0.0), f"{where}.solid_angle_sr", nonneg=True)
        if sa > 2 * math.pi:
            raise _fail(f"{where}.solid_angle_sr", f"larger than a hemisphere ({sa})")
        inten = item.get("intensity", [1.0, 1.0, 1.0])
        if isinstance(inten, (int, float)) and not isinstance(inten, bool):
            inten = [inten] * 3
        if not isinstance(inten, (list, tuple)) or len(inten) != 3:
            raise _fail(f"{where}.intensity", f"must be 3 numbers (RGB), got {inten!r}")
        intensity = tuple(
            _number(c, f"{where}.intensity[{j}]", nonneg=True) for j, c in enumerate(inten)
        )
        lights.append(Light(lid, direction, sa, intensity))
    if kind != "led-sphere" and not lights:
        raise _fail("session.json: rig.lights", f"a {kind} rig needs at least one light")
    return lights


def parse_manifest(data: Any, root: str | os.PathLike = ".") -> Session:
    """Validate a ``session.json`` dict (SPEC section 4) and return a :class:`Session`.

    Parameters
    ----------
    data : dict
        The parsed JSON.
    root : path
        The session folder (frame files are relative to it).

    Returns
    -------
    Session
        Nothing is read from disk here; :func:`load_session` checks the files.

    Raises
    ------
    InvalidInput
        Naming the field or the frame file and the problem.
    """
    root = Path(root)
    if not isinstance(data, Mapping):
        raise _fail("session.json", "must be a JSON object")
    if data.get("schema") != SCHEMA:
        raise _fail("session.json: schema", f"must be {SCHEMA!r}, got {data.get('schema')!r}")
    rig = data.get("rig")
    if not isinstance(rig, Mapping):
        raise _fail("session.json: rig", "missing or not an object")
    kind = rig.get("kind")
    if kind not in RIG_KINDS:
        raise _fail("session.json: rig.kind", f"must be one of {', '.join(RIG_KINDS)}, got {kind!r}")
    lights = _parse_lights(rig, kind)
    cam = data.get("camera")
    if not isinstance(cam, Mapping):
        raise _fail("session.json: camera", "missing or not an object")
    pitch = _number(cam.get("pixel_size_um"), "session.json: camera.pixel_size_um", positive=True)
    dims = []
    for key in ("width", "height"):
        v = cam.get(key)
        if isinstance(v, bool) or not isinstance(v, int) or v <= 0:
            raise _fail(f"session.json: camera.{key}", f"must be a positive integer, got {v!r}")
        dims.append(v)
    black = _number(cam.get("black_level", 0.0), "session.json: camera.black_level")
    white = _number(cam.get("white_level", 1.0), "session.json: camera.white_level")
    if not white > black:
        raise _fail("session.json: camera.white_level", f"must be above black_level ({white} <= {black})")
    view = _vector(cam.get("view", [0.0, 0.0, 1.0]), "session.json: camera.view")
    if view[2] <= 0:
        raise _fail("session.json: camera.view", "must point towards the camera (+z)")
    intrinsics = _parse_intrinsics(cam.get("intrinsics"))
    frames_raw = data.get("frames")
    if not isinstance(frames_raw, list) or not frames_raw:
        raise _fail("session.json: frames", "must be a non-empty list")
    frames: list[Frame] = []
    seen: dict[tuple, str] = {}
    light_ids = {light.id: light for light in lights}
    for i, item in enumerate(frames_raw):
        if not isinstance(item, Mapping):
            raise _fail(f"session.json: frames[{i}]", "must be an object")
        name = item.get("file")
        if not isinstance(name, str) or not name:
            raise _fail(f"session.json: frames[{i}].file", "missing file name")
        rel = Path(name)
        if rel.is_absolute() or ".." in rel.parts:
            raise _fail(f"frame {name}", "file must be a relative path inside the session folder")
        cond = item.get("condition")
        if cond not in CONDITIONS:
            raise _fail(f"frame {name}", f"unknown condition {cond!r} (one of {', '.join(CONDITIONS)})")
        pol = item.get("polarization")
        if pol not in POLARIZATIONS:
            raise _fail(f"frame {name}", f"unknown polarization {pol!r} (one of {', '.join(POLARIZATIONS)})")
        sha = item.get("sha256")
        if sha is not None and (
            not isinstance(sha, str) or len(sha) != 64 or any(c not in "0123456789abcdef" for c in sha.lower())
        ):
            raise _fail(f"frame {name}", f"sha256 must be 64 hex digits, got {sha!r}")
        exposure = _number(item.get("exposure_s", 1.0), f"frame {name}: exposure_s", positive=True)
        direction, light_id, intensity = None, None, None
        if cond == "point":
            if "direction" not in item:
                raise _fail(f"frame {name}", "a point frame needs 'direction' (the flash's light direction)")
            direction = _vector(item["direction"], f"frame {name}: direction")
            if direction[2] <= 0:
                raise _fail(f"frame {name}", "point direction must be above the patch (z > 0)")
            inten = item.get("intensity")
            if inten is not None:
                if isinstance(inten, (int, float)) and not isinstance(inten, bool):
                    inten = [inten] * 3
                if not isinstance(inten, (list, tuple)) or len(inten) != 3:
                    raise _fail(f"frame {name}", f"intensity must be 3 numbers, got {inten!r}")
                intensity = tuple(_number(c, f"frame {name}: intensity", nonneg=True) for c in inten)
        elif cond == "olat":
            light_id = item.get("light")
            if isinstance(light_id, bool) or not isinstance(light_id, (int, str)):
                raise _fail(f"frame {name}", f"an olat frame needs 'light' (a rig light id), got {light_id!r}")
            if light_id not in light_ids:
                raise _fail(f"frame {name}", f"light {light_id} is not in rig.lights")
            direction = light_ids[light_id].direction
            intensity = light_ids[light_id].intensity
        key = (cond, pol, light_id)
        if key in seen:
            raise _fail(f"frame {name}", f"duplicates frame {seen[key]} ({cond}, {pol})")
        seen[key] = name
        frames.append(Frame(name, root / rel, cond, pol, sha.lower() if sha else None, exposure,
                            direction, light_id, intensity))
    pols = {f.polarization for f in frames}
    if "none" in pols and len(pols) > 1:
        raise _fail("session.json: frames", "mixes unpolarized ('none') and polarized frames")
    sess = Session(root=root, manifest=dict(data), rig_kind=kind, rig_id=str(rig.get("id", kind)),
                   lights=lights, pixel_size_um=pitch, width=dims[0], height=dims[1],
                   black_level=black, white_level=white, view=view, frames=frames,
                   intrinsics=intrinsics, radiometric=_parse_radiometric(data, frames))
    return sess


def _parse_radiometric(data: Mapping[str, Any], frames: list[Frame]) -> WhiteStandard | None:
    """``calibration.radiometric`` (optional; docs/measurement.md section 3.5)."""
    cal = data.get("calibration")
    if cal is None:
        return None
    if not isinstance(cal, Mapping):
        raise _fail("session.json: calibration", f"must be an object, got {cal!r}")
    r = cal.get("radiometric")
    if r is None:
        return None
    where = "session.json: calibration.radiometric"
    if not isinstance(r, Mapping):
        raise _fail(where, f"must be an object, got {r!r}")

    def rgb(key: str) -> tuple[float, float, float]:
        if key not in r:
            raise _fail(f"{where}.{key}", "is required")
        v = r[key] if isinstance(r[key], (list, tuple)) else [r[key]]
        if len(v) not in (1, 3):
            raise _fail(f"{where}.{key}", f"must be 1 or 3 numbers (RGB), got {r[key]!r}")
        out = tuple(_number(x, f"{where}.{key}", positive=True) for x in v)
        return out * 3 if len(out) == 1 else out

    refl, value = rgb("reflectance"), rgb("value")
    if max(refl) > 1.0:
        raise _fail(f"{where}.reflectance", f"must be in (0, 1] (a reflectance), got {list(refl)}")
    if "exposure_s" not in r:
        raise _fail(f"{where}.exposure_s", "is required (the exposure of the standard's frame)")
    exposure = _number(r["exposure_s"], f"{where}.exposure_s", positive=True)
    cond = r.get("condition", "full_on")
    if cond != "full_on":
        raise _fail(f"{where}.condition", f"must be 'full_on', got {cond!r}")
    pol = r.get("polarization")
    if pol not in POLARIZATIONS:
        raise _fail(f"{where}.polarization", f"must be one of {', '.join(POLARIZATIONS)}, got {pol!r}")
    unpolarized = {f.polarization for f in frames} == {"none"}
    if unpolarized != (pol == "none"):
        raise _fail(f"{where}.polarization",
                    f"is {pol!r}, but the session's frames are " + ("'none'" if unpolarized else "polarized"))
    return WhiteStandard(refl, value, exposure, pol, cond)


def _inverse_gain(gain: np.ndarray, channels: int) -> np.ndarray:
    """1 / gain for frames of ``channels`` channels (float32; a grey frame takes the luma)."""
    g = np.asarray(gain, np.float64)
    if g.size == 3 and channels != 3:
        g = np.full(channels, float(_LUMA @ g))
    return (1.0 / np.broadcast_to(g, (channels,))).astype(np.float32)


def _parse_intrinsics(value: Any) -> dict[str, float] | None:
    """``camera.intrinsics`` (optional): fx, fy > 0 and cx, cy finite, in pixels."""
    if value is None:
        return None
    where = "session.json: camera.intrinsics"
    if not isinstance(value, Mapping):
        raise _fail(where, f"must be an object {{fx, fy, cx, cy}} (pixels), got {value!r}")
    out = {}
    for key in INTRINSICS_KEYS:
        if key not in value:
            raise _fail(f"{where}.{key}", "is required (the pinhole K in pixels: fx, fy, cx, cy)")
        out[key] = _number(value[key], f"{where}.{key}", positive=key in ("fx", "fy"))
    return out


#: Rows per block in which a frame is decoded, checked and normalized (:func:`_read_frame`).
READ_BLOCK_ROWS = 64


def _scaling(sess: Session, frame: Frame, nch: int):
    """A frame's normalization: black level, full scale and exposure (float32), and the
    inverse gain per channel (None without a gain)."""
    inv_gain = None if sess.gain is None else _inverse_gain(sess.gain, nch)
    return (np.float32(sess.black_level), np.float32(sess.white_level - sess.black_level),
            np.float32(frame.exposure_s), inv_gain)


def _radiance(norm: np.ndarray, exposure, inv_gain, out: np.ndarray | None = None) -> np.ndarray:
    """Full-scale values ``norm`` over the exposure, times the inverse gain (into ``out``)."""
    out = np.divide(norm, exposure, out=out)
    if inv_gain is not None:
        out *= inv_gain
    return out


def _read_frame(sess: Session, frame: Frame) -> np.ndarray:
    """A frame's normalized float32 pixels (H, W, C), decoded, checked and normalized in
    blocks of :data:`READ_BLOCK_ROWS` rows into the one output array (the decoded file and
    its temporaries never exist whole); every check is per pixel or a count, so the result and
    the messages are those of a whole-frame read."""
    try:  # a frame of more pixels than the camera's is refused from its header, undecoded
        reader = RowReader(frame.path, max_pixels=sess.width * sess.height)
    except ImageFileError as exc:
        camera = f" (the manifest's camera is {sess.width}x{sess.height})" if "above the limit" in exc.problem else ""
        raise _fail(f"frame {frame.file}", exc.problem + camera) from None
    with reader:
        if (reader.height, reader.width) != (sess.height, sess.width):
            raise _fail(
                f"frame {frame.file}",
                f"is {reader.width}x{reader.height}, the manifest's camera is {sess.width}x{sess.height}",
            )
        nch = 3 if reader.nchannels == 4 else reader.nchannels  # alpha is not radiance
        if sess.channels and nch != sess.channels:
            raise _fail(f"frame {frame.file}", f"has {nch} channels, other frames have {sess.channels}")
        scale = sess.white_level - sess.black_level
        white = sess.white_level - 1e-6 * abs(scale)
        black, fscale, exposure, inv_gain = _scaling(sess, frame, nch)
        out = np.empty((sess.height, sess.width, nch), np.float32)
        clipped = None
        n_bad = n_clipped = n_bright = 0
        try:
            for y0, block in reader.blocks(READ_BLOCK_ROWS):
                px = block[:, :, :3] if reader.nchannels == 4 else block
                n_bad += int(block.size - np.count_nonzero(np.isfinite(block)))
                clip = np.any(px >= white, axis=-1)
                c = int(np.count_nonzero(clip))
                if c:
                    if clipped is None:
                        clipped = np.zeros((sess.height, sess.width), bool)
                    clipped[y0:y0 + len(px)] = clip
                    n_clipped += c
                norm = (px - black) / fscale
                n_bright += int(np.count_nonzero(norm >= np.float32(sess.min_signal)))
                _radiance(norm, exposure, inv_gain, out=out[y0:y0 + len(px)])
        except ImageFileError as exc:
            raise _fail(f"frame {frame.file}", exc.problem) from None
    if n_bad:
        raise _fail(f"frame {frame.file}", f"contains {n_bad} NaN or Inf values where data must be finite")
    sess.channels = nch
    sat = n_clipped / (sess.height * sess.width)
    if clipped is not None:
        sess.saturated[frame.file] = clipped
    if sat > sess.max_saturated_fraction:
        raise _fail(
            f"frame {frame.file}",
            f"saturated: {100 * sat:.1f}% of pixels at the white level {sess.white_level:g} "
            f"(at most {100 * sess.max_saturated_fraction:.1f}% allowed); lower the exposure",
        )
    # More than 0.5 % of the values at or above min_signal puts the 99.5th percentile there
    # too: the exact percentile (a partition of every value) only for frames that may fail.
    if n_bright <= 0.005 * out.size + 2:
        exact = frame.exposure_s == 1 and inv_gain is None  # then ``out`` holds those values
        p995 = float(np.percentile(out if exact else _normalized(sess, frame, nch), 99.5))
        if p995 < sess.min_signal:
            raise _fail(
                f"frame {frame.file}",
                f"black frame: its 99.5th percentile is {p995:.2g} of full scale above the black "
                f"level {sess.black_level:g} (at least {sess.min_signal:.2g} needed; did the light fire?)",
            )
    return out


def _normalized(sess: Session, frame: Frame, nch: int) -> np.ndarray:
    """The frame in full scale above black, before exposure and gain (for the black check's
    exact percentile; read again, block by block)."""
    black, fscale = np.float32(sess.black_level), np.float32(sess.white_level - sess.black_level)
    norm = np.empty((sess.height, sess.width, nch), np.float32)
    with RowReader(frame.path) as reader:
        for y0, block in reader.blocks(READ_BLOCK_ROWS):
            norm[y0:y0 + len(block)] = (block[:, :, :nch] - black) / fscale
    return norm


def _check_files(sess: Session, check_hashes: bool) -> None:
    for frame in sess.frames:
        if not frame.path.is_file():
            raise _fail(f"frame {frame.file}", "listed in session.json but missing from the session folder")
        if frame.path.stat().st_size == 0:
            raise _fail(f"frame {frame.file}", "file is empty")
        if check_hashes and frame.sha256 is not None:
            digest = sha256_file(frame.path)
            if digest != frame.sha256:
                raise _fail(
                    f"frame {frame.file}",
                    f"sha256 mismatch: manifest says {frame.sha256[:12]}..., file is {digest[:12]}...",
                )


def load_session(
    session_dir: str | os.PathLike,
    *,
    check_hashes: bool = True,
    read_pixels: bool = True,
    max_saturated_fraction: float = MAX_SATURATED_FRACTION,
    min_signal: float = MIN_SIGNAL,
) -> Session:
    """Read and validate a capture session folder.

    Parameters
    ----------
    session_dir : path
        Folder holding ``session.json`` and its frames.
    check_hashes : bool
        Compare each file's SHA-256 with the manifest (where it lists one).
    read_pixels : bool
        Read every frame now (size, channels, finite, saturation and black checks); the
        pixels are cached on the session.
    max_saturated_fraction : float
        Largest fraction of pixels at the white level (in any channel) a frame may have; a
        few clipped pixels (the flash's highlights) are kept in ``Session.saturated`` for the
        estimators to leave out.
    min_signal : float
        The 99.5th percentile of a frame, in full scale above black, must exceed this.

    Returns
    -------
    Session

    Raises
    ------
    InvalidInput
        Naming the frame file (or manifest field) and the problem.

    Examples
    --------
    >>> load_session("no/such/folder")  # doctest: +IGNORE_EXCEPTION_DETAIL
    Traceback (most recent call last):
    services.errors.InvalidInput: no/such/folder: no session.json
    """
    root = Path(session_dir)
    if not 0 <= max_saturated_fraction <= 1:
        raise ValueError(f"max_saturated_fraction must be in [0, 1], got {max_saturated_fraction}")
    if not min_signal >= 0:
        raise ValueError(f"min_signal must be >= 0, got {min_signal}")
    mpath = root / "session.json"
    if not mpath.is_file():
        raise _fail(str(root), "no session.json")
    try:
        data = json.loads(mpath.read_text(encoding="utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise _fail("session.json", f"not valid JSON ({exc})") from None
    data = _validate_with_manifest_module(data)
    sess = parse_manifest(data, root)
    sess.max_saturated_fraction, sess.min_signal = float(max_saturated_fraction), float(min_signal)
    _check_files(sess, check_hashes)
    if read_pixels:
        for frame in sess.frames:
            sess.pixels(frame)
    return sess


def _validate_with_manifest_module(data: Any) -> Any:
    """Use the API's pure manifest validator (services.manifest) where it exists, so the
    upload commit and the worker refuse the same manifests."""
    try:
        from services import manifest as _manifest
    except ModuleNotFoundError as exc:
        if exc.name != "services.manifest":
            raise
        return data
    validate = getattr(_manifest, "validate_manifest", None)
    if validate is None:
        return data
    try:
        out = validate(data)
    except ValueError as exc:
        raise _fail("session.json", _name_frames(str(exc), data)) from None
    return out if isinstance(out, Mapping) else data


def _name_frames(message: str, data: Any) -> str:
    """Put the frame's file name beside ``frames[i]`` in a validator's message."""
    frames = data.get("frames") if isinstance(data, Mapping) else None

    def repl(m: re.Match) -> str:
        i = int(m.group(1))
        if isinstance(frames, list) and 0 <= i < len(frames) and isinstance(frames[i], Mapping):
            name = frames[i].get("file")
            if isinstance(name, str) and name:
                return f"frame {name} ({m.group(0)})"
        return m.group(0)

    return re.sub(r"frames\[(\d+)\]", repl, message)


def require(sess: Session, needed: Iterable[tuple[str, str]]) -> None:
    """Raise InvalidInput naming the first missing (condition, polarization) frame."""
    for cond, pol in needed:
        if sess.frame(cond, pol) is None:
            raise _fail(
                f"session {sess.root.name}",
                f"missing condition: no {cond} frame with polarization {pol}",
            )
