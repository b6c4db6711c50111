"""Validation of a capture session's manifest, ``session.json`` (SPEC section 4).

``validate_manifest`` is pure: it takes the decoded JSON object and returns a normalized copy
(regions and aliases mapped to the SPEC names, digests lower-case, directions renormalized,
``camera.view`` filled in) or raises :class:`ManifestError`, whose message names the field
(``frames[3].condition: 'gradient_q' is not a known condition``) and whose ``errors`` list
holds every problem found. Unknown keys are kept as they are, so that a newer capture agent's
extra fields survive a round trip.

Beyond SPEC section 4, ``camera`` may carry ``intrinsics``: ``{"fx", "fy", "cx", "cy"}`` in
pixels, the pinhole K of the frames' pixel grid (docs/measurement.md, section 1); with it the
displacement is integrated with a perspective camera.

The field names, bounds and enumerations are those of the pydantic models in
``services.manifest_models`` (which the API publishes as the request body's schema); this module
checks them with messages that name the field, adds the rules JSON Schema cannot say (unit
vectors, safe file names, olat lights that exist in the rig, cross-field requirements) and
normalizes. The API, the capture agent and ``process-patch`` share this one validator.
"""

from __future__ import annotations

import copy
import math
import re
import unicodedata
from typing import Any

from services import regions
from services.errors import InvalidInput
from services.manifest_models import (
    CONDITIONS,
    INTRINSICS_KEYS,
    MAX_CLIENT_SESSION_ID,
    MAX_FILE_NAME,
    MAX_IMAGE_SIDE,
    MAX_RIG_ID,
    MAX_SOLID_ANGLE_SR,
    MAX_SUBJECT_ID,
    PIXEL_SIZE_RANGE_UM,
    POLARIZATIONS,
    RIG_KINDS,
    SCHEMA,
    SHA256_PATTERN,
)
from services.regions import REGIONS

# The enumerations are re-exported for callers of this module; their home is
# services.manifest_models.
__all__ = [
    "CONDITIONS",
    "INTRINSICS_KEYS",
    "POLARIZATIONS",
    "REGIONS",
    "RIG_KINDS",
    "SCHEMA",
    "ManifestError",
    "check_file_name",
    "example_manifest",
    "manifest_size_limit",
    "normalize_region",
    "validate_manifest",
]

_UNIT_TOLERANCE = 1e-2  # calibrated directions are written with a few decimals
_HEX64 = re.compile(SHA256_PATTERN)


class ManifestError(InvalidInput):
    """A manifest that does not meet SPEC section 4; ``errors`` lists every problem."""

    def __init__(self, errors: list[str]):
        self.errors = list(errors)
        more = f" (and {len(errors) - 1} more)" if len(errors) > 1 else ""
        super().__init__(f"{errors[0]}{more}")


def normalize_region(name: Any) -> str:
    """The SPEC name of a region (``'Cheek'`` -> ``'cheeks'``); ValueError if unknown."""
    if not isinstance(name, str):
        # ValueError, not TypeError: callers treat every bad manifest value alike.
        raise ValueError(f"must be a string naming a region, got {type(name).__name__}")  # noqa: TRY004
    key = regions.canonical(name)
    if key is None:
        raise ValueError(f"{name!r} is not a known region (known: {', '.join(REGIONS)})")
    return key


def check_file_name(name: Any) -> str:
    """A frame's file name: one safe relative path component. Returns it; ValueError if not.

    Refused: empty names, '/', '\\', '..', absolute or drive paths (':'), NUL and other
    control characters, hidden names (leading '.'), trailing dots or spaces (which Windows
    drops), and names over 255 bytes in UTF-8.
    """
    if not isinstance(name, str):
        raise ValueError(f"must be a string, got {type(name).__name__}")  # noqa: TRY004
    if not name:
        raise ValueError("must not be empty")
    if any(unicodedata.category(c) in ("Cc", "Cf", "Cs", "Zl", "Zp") for c in name):
        raise ValueError(f"{name!r} contains a control character")
    if "/" in name or "\\" in name:
        raise ValueError(f"{name!r} must be a plain file name, without '/' or '\\'")
    if ".." in name:
        raise ValueError(f"{name!r} must not contain '..'")
    if ":" in name:
        raise ValueError(f"{name!r} must not contain ':' (drive or stream names)")
    if name.startswith("."):
        raise ValueError(f"{name!r} is a hidden name (starts with '.')")
    if name != name.rstrip(" .") or name != name.lstrip(" "):
        raise ValueError(f"{name!r} must not start with a space or end with a space or '.'")
    if len(name.encode("utf-8")) > MAX_FILE_NAME:
        raise ValueError(f"is longer than {MAX_FILE_NAME} bytes")
    return name


def manifest_size_limit(settings: Any | None = None) -> int:
    """The largest ``session.json`` accepted, in bytes (``settings.max_manifest_bytes``)."""
    if settings is None:
        from services.settings import get_settings

        settings = get_settings()
    return int(settings.max_manifest_bytes)


class _Checker:
    def __init__(self) -> None:
        self.errors: list[str] = []

    def err(self, field: str, message: str) -> None:
        self.errors.append(f"{field}: {message}")

    def obj(self, value: Any, field: str) -> dict | None:
        if not isinstance(value, dict):
            self.err(field, f"must be an object, got {_json_type(value)}")
            return None
        return value

    def text(self, value: Any, field: str, *, max_len: int) -> str | None:
        if not isinstance(value, str):
            self.err(field, f"must be a string, got {_json_type(value)}")
            return None
        if not value.strip():
            self.err(field, "must not be empty")
            return None
        if len(value) > max_len:
            self.err(field, f"is {len(value)} characters long; the limit is {max_len}")
            return None
        if any(unicodedata.category(c) in ("Cc", "Cs") for c in value):
            self.err(field, "contains a control character")
            return None
        return value

    def number(
        self,
        value: Any,
        field: str,
        *,
        positive: bool = False,
        minimum: float | None = None,
        maximum: float | None = None,
    ) -> float | None:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            self.err(field, f"must be a number, got {_json_type(value)}")
            return None
        x = float(value)
        if not math.isfinite(x):
            self.err(field, "must be finite")
            return None
        if positive and x <= 0:
            self.err(field, f"must be > 0, got {value}")
            return None
        if minimum is not None and x < minimum or maximum is not None and x > maximum:
            self.err(field, f"{value} is outside the plausible range {minimum:g} .. {maximum:g}")
            return None
        return x

    def integer(
        self, value: Any, field: str, *, minimum: int = 1, maximum: int = 1 << 20
    ) -> int | None:
        if isinstance(value, bool) or not isinstance(value, int):
            if isinstance(value, float) and value.is_integer():
                value = int(value)
            else:
                self.err(field, f"must be an integer, got {_json_type(value)}")
                return None
        if not minimum <= value <= maximum:
            self.err(field, f"must be in {minimum} .. {maximum}, got {value}")
            return None
        return value

    def unit(self, value: Any, field: str) -> list[float] | None:
        if not isinstance(value, list) or len(value) != 3:
            self.err(field, "must be a list of 3 numbers (a unit vector)")
            return None
        comps = [self.number(v, f"{field}[{i}]") for i, v in enumerate(value)]
        if any(c is None for c in comps):
            return None
        norm = math.sqrt(sum(c * c for c in comps))
        if abs(norm - 1.0) > _UNIT_TOLERANCE:
            self.err(field, f"must be a unit vector, its length is {norm:.4g}")
            return None
        return [c / norm for c in comps]


def _json_type(value: Any) -> str:
    if value is None:
        return "null"
    if isinstance(value, bool):
        return "a boolean"
    if isinstance(value, (int, float)):
        return "a number"
    if isinstance(value, str):
        return "a string"
    if isinstance(value, list):
        return "a list"
    if isinstance(value, dict):
        return "an object"
    return type(value).__name__


def _check_rig(c: _Checker, rig: Any, out: dict) -> set:
    rig = c.obj(rig, "rig")
    if rig is None:
        return set()
    c.text(rig.get("id"), "rig.id", max_len=MAX_RIG_ID)
    kind = rig.get("kind")
    if kind not in RIG_KINDS:
        c.err("rig.kind", f"{kind!r} is not a known rig kind (known: {', '.join(RIG_KINDS)})")
    light_ids: set = set()
    lights = rig.get("lights")
    if lights is None:
        if kind != "led-sphere":
            c.err("rig.lights", "is required (only a led-sphere rig may omit its light list)")
        return light_ids
    if not isinstance(lights, list):
        c.err("rig.lights", f"must be a list, got {_json_type(lights)}")
        return light_ids
    if not lights and kind != "led-sphere":
        c.err("rig.lights", "must not be empty")
    norm_lights = out["rig"]["lights"]
    for i, light in enumerate(lights):
        f = f"rig.lights[{i}]"
        light = c.obj(light, f)
        if light is None:
            continue
        lid = light.get("id")
        if (
            isinstance(lid, bool)
            or not isinstance(lid, (int, str))
            or (isinstance(lid, str) and not lid)
        ):
            c.err(f"{f}.id", "must be an integer or a non-empty string")
        elif lid in light_ids:
            c.err(f"{f}.id", f"{lid!r} is used by another light")
        else:
            light_ids.add(lid)
        d = c.unit(light.get("direction"), f"{f}.direction")
        if d is not None:
            norm_lights[i]["direction"] = d
        if "solid_angle_sr" in light or kind == "dome12":
            c.number(
                light.get("solid_angle_sr"),
                f"{f}.solid_angle_sr",
                positive=True,
                maximum=MAX_SOLID_ANGLE_SR,
                minimum=0.0,
            )
        if "intensity" in light:
            inten = light["intensity"]
            if not isinstance(inten, list) or len(inten) not in (1, 3):
                c.err(f"{f}.intensity", "must be a list of 1 or 3 numbers")
            else:
                for j, v in enumerate(inten):
                    x = c.number(v, f"{f}.intensity[{j}]")
                    if x is not None and x < 0:
                        c.err(f"{f}.intensity[{j}]", f"must be >= 0, got {v}")
    return light_ids


def _check_camera(c: _Checker, cam: Any, out: dict) -> None:
    cam = c.obj(cam, "camera")
    if cam is None:
        return
    lo, hi = PIXEL_SIZE_RANGE_UM
    c.number(
        cam.get("pixel_size_um"), "camera.pixel_size_um", positive=True, minimum=lo, maximum=hi
    )
    c.integer(cam.get("width"), "camera.width", minimum=1, maximum=MAX_IMAGE_SIDE)
    c.integer(cam.get("height"), "camera.height", minimum=1, maximum=MAX_IMAGE_SIDE)
    black = c.number(cam.get("black_level", 0.0), "camera.black_level")
    white = c.number(cam.get("white_level", 1.0), "camera.white_level")
    if black is not None and white is not None and not black < white:
        c.err("camera.white_level", f"must be above camera.black_level ({black:g}), got {white:g}")
    view = c.unit(cam.get("view", [0.0, 0.0, 1.0]), "camera.view")
    if view is not None:
        if view[2] <= 0:
            c.err("camera.view", "must point towards the camera (+z > 0)")
        out["camera"]["view"] = view
    if "intrinsics" in cam:
        _check_intrinsics(c, cam["intrinsics"], out)


def _check_intrinsics(c: _Checker, k: Any, out: dict) -> None:
    """``camera.intrinsics``: the pinhole K of the frames' pixel grid, in pixels (optional).

    ``fx``, ``fy`` (focal lengths) must be finite and > 0, ``cx``, ``cy`` (principal point)
    finite; all four are required. Other keys are kept, as elsewhere, but not used.
    """
    k = c.obj(k, "camera.intrinsics")
    if k is None:
        return
    for key in INTRINSICS_KEYS:
        field = f"camera.intrinsics.{key}"
        if key not in k:
            c.err(field, "is required (the pinhole K in pixels: fx, fy, cx, cy)")
            continue
        x = c.number(k[key], field, positive=key in ("fx", "fy"))
        if x is not None:
            out["camera"]["intrinsics"][key] = x


def _check_calibration(c: _Checker, cal: Any, frames: Any) -> None:
    """``calibration.radiometric`` (optional): a diffuse white standard under full-on.

    ``reflectance`` 1 or 3 numbers in (0, 1]; ``value`` 1 or 3 numbers > 0 (full scale after the
    black and white level); ``exposure_s`` > 0; ``polarization`` parallel or cross in a
    polarized session, none in an unpolarized one; ``condition`` full_on (the default).
    """
    cal = c.obj(cal, "calibration")
    if cal is None or cal.get("radiometric") is None:
        return
    r = c.obj(cal["radiometric"], "calibration.radiometric")
    if r is None:
        return
    f = "calibration.radiometric"
    for key, hi in (("reflectance", 1.0), ("value", None)):
        v = r.get(key)
        if key not in r:
            c.err(f"{f}.{key}", "is required")
            continue
        vals = v if isinstance(v, list) else [v]
        if not 1 <= len(vals) <= 3 or len(vals) == 2:
            c.err(f"{f}.{key}", "must be 1 or 3 numbers (RGB)")
            continue
        for j, x in enumerate(vals):
            y = c.number(x, f"{f}.{key}" + (f"[{j}]" if isinstance(v, list) else ""), positive=True)
            if y is not None and hi is not None and y > hi:
                c.err(f"{f}.{key}", f"must be in (0, 1] (a reflectance), got {x}")
    if "exposure_s" not in r:
        c.err(f"{f}.exposure_s", "is required (the exposure of the standard's frame)")
    else:
        c.number(r["exposure_s"], f"{f}.exposure_s", positive=True)
    cond = r.get("condition", "full_on")
    if cond != "full_on":
        c.err(f"{f}.condition", f"must be 'full_on' (the pattern the standard is captured under), got {cond!r}")
    pol = r.get("polarization")
    if pol not in POLARIZATIONS:
        c.err(f"{f}.polarization", f"must be one of {', '.join(POLARIZATIONS)}, got {pol!r}")
        return
    pols = {fr.get("polarization") for fr in frames if isinstance(fr, dict)} if isinstance(frames, list) else set()
    if pols == {"none"} and pol != "none":
        c.err(f"{f}.polarization", f"is {pol!r}, but the session is unpolarized (its frames are 'none')")
    elif pols and "none" not in pols and pol == "none":
        c.err(f"{f}.polarization", "is 'none', but the session is polarized: give the analyser "
                                   "the standard was seen through (parallel or cross)")


def _check_frames(c: _Checker, frames: Any, out: dict, light_ids: set, max_frames: int) -> None:
    if not isinstance(frames, list):
        c.err("frames", f"must be a list, got {_json_type(frames)}")
        return
    if not frames:
        c.err("frames", "must list at least one frame")
        return
    if len(frames) > max_frames:
        c.err("frames", f"lists {len(frames)} frames; the limit is {max_frames}")
        return
    seen: dict[str, int] = {}
    for i, frame in enumerate(frames):
        f = f"frames[{i}]"
        frame = c.obj(frame, f)
        if frame is None:
            continue
        norm = out["frames"][i]
        try:
            name = check_file_name(frame.get("file"))
        except ValueError as exc:
            c.err(f"{f}.file", str(exc))
        else:
            folded = name.casefold()
            if folded in seen:
                c.err(f"{f}.file", f"{name!r} is also frames[{seen[folded]}].file")
            else:
                seen[folded] = i
        cond = frame.get("condition")
        if cond not in CONDITIONS:
            c.err(
                f"{f}.condition",
                f"{cond!r} is not a known condition (known: {', '.join(CONDITIONS)})",
            )
        elif cond == "point":
            d = c.unit(frame.get("direction"), f"{f}.direction")
            if d is not None:
                norm["direction"] = d
        elif cond == "olat":
            light = frame.get("light")
            if light is None:
                c.err(
                    f"{f}.light", "is required for an olat frame (the id of a light in rig.lights)"
                )
            elif (
                isinstance(light, bool)
                or not isinstance(light, (int, str))
                or light not in light_ids
            ):
                c.err(f"{f}.light", f"{light!r} is not the id of a light in rig.lights")
        pol = frame.get("polarization")
        if pol not in POLARIZATIONS:
            c.err(
                f"{f}.polarization",
                f"{pol!r} is not a known polarization (known: {', '.join(POLARIZATIONS)})",
            )
        digest = frame.get("sha256")
        if not isinstance(digest, str) or not _HEX64.match(digest):
            c.err(f"{f}.sha256", "must be the file's SHA-256 as 64 hexadecimal digits")
        else:
            norm["sha256"] = digest.lower()
        if frame.get("exposure_s") is not None:
            c.number(frame["exposure_s"], f"{f}.exposure_s", positive=True)


MAX_DEPTH = 32


def _unstorable(data: Any) -> str | None:
    """A problem with the manifest as a whole document: nesting too deep, or text no database
    can store (NUL characters, lone UTF-16 surrogates) anywhere in it, keys included."""
    stack: list[tuple[Any, str, int]] = [(data, "manifest", 0)]
    while stack:
        value, where, depth = stack.pop()
        if depth > MAX_DEPTH:
            return f"{where}: nested deeper than {MAX_DEPTH} levels"
        if isinstance(value, dict):
            for k, v in value.items():
                if _bad_text(k):
                    return f"{where}: a key contains a NUL character or a lone surrogate"
                stack.append((v, f"{where}.{k}" if where != "manifest" else str(k), depth + 1))
        elif isinstance(value, list):
            stack.extend((v, f"{where}[{i}]", depth + 1) for i, v in enumerate(value))
        elif isinstance(value, str) and _bad_text(value):
            return f"{where}: contains a NUL character or a lone surrogate"
    return None


def _bad_text(text: str) -> bool:
    return "\x00" in text or any("\ud800" <= ch <= "\udfff" for ch in text)


def validate_manifest(data: Any, *, max_frames: int = 512) -> dict:
    """Check a decoded ``session.json`` against SPEC section 4 and return it normalized.

    Parameters
    ----------
    data : the JSON object (a dict).
    max_frames : the most frames a session may list (``settings.max_frames``).

    Returns
    -------
    A deep copy of ``data`` with the region mapped to its SPEC name, digests lower-case,
    direction vectors renormalized and ``camera.view`` defaulting to ``[0, 0, 1]``.

    Raises
    ------
    ManifestError (an ``InvalidInput``) naming the first bad field; ``.errors`` lists all.

    Examples
    --------
    >>> m = validate_manifest(example_manifest())
    >>> m["subject"]["region"]
    'forehead'
    """
    if not isinstance(data, dict):
        raise ManifestError([f"manifest: must be a JSON object, got {_json_type(data)}"])
    bad = _unstorable(data)
    if bad:
        raise ManifestError([bad])
    c = _Checker()
    out = copy.deepcopy(data)
    schema = data.get("schema")
    if schema != SCHEMA:
        c.err("schema", f"expected {SCHEMA!r}, got {schema!r}")
    c.text(data.get("client_session_id"), "client_session_id", max_len=MAX_CLIENT_SESSION_ID)
    subject = c.obj(data.get("subject"), "subject")
    if subject is not None:
        c.text(subject.get("id"), "subject.id", max_len=MAX_SUBJECT_ID)
        try:
            out["subject"]["region"] = normalize_region(subject.get("region"))
        except ValueError as exc:
            c.err("subject.region", str(exc))
    light_ids = _check_rig(c, data.get("rig"), out)
    _check_camera(c, data.get("camera"), out)
    _check_frames(c, data.get("frames"), out, light_ids, max_frames)
    if data.get("calibration") is not None:
        _check_calibration(c, data["calibration"], data.get("frames"))
    if c.errors:
        raise ManifestError(c.errors)
    return out


def example_manifest(n_frames: int = 2) -> dict:
    """A small valid manifest (docs, tests and doctests)."""
    conds = ["full_on", "gradient_x", "gradient_y", "gradient_z"]
    return {
        "schema": SCHEMA,
        "client_session_id": "rig-a/2026-12-12T10:31:07Z/0003",
        "subject": {"id": "S1", "region": "forehead"},
        "rig": {
            "id": "dome12-a",
            "kind": "dome12",
            "lights": [
                {
                    "id": 0,
                    "direction": [0.0, 0.0, 1.0],
                    "solid_angle_sr": 0.26,
                    "intensity": [1.0, 1.0, 1.0],
                }
            ],
        },
        "camera": {
            "pixel_size_um": 7.0,
            "width": 64,
            "height": 64,
            "black_level": 0.0,
            "white_level": 1.0,
            "view": [0, 0, 1],
        },
        "frames": [
            {
                "file": f"frame_{i:03d}.exr",
                "condition": conds[i % 4],
                "polarization": "parallel",
                "sha256": "0" * 64,
                "exposure_s": 0.01,
            }
            for i in range(n_frames)
        ],
    }
