"""Capture rig definitions (SPEC section 4): light directions, sizes and intensities.

A rig file is JSON, the ``rig`` object of ``session.json`` plus a few optional fields::

    {"schema": "microgeo.rig/1", "id": "dome12-a", "kind": "dome12",
     "lights": [{"id": 0, "direction": [0.357, 0.357, 0.863], "solid_angle_sr": 0.26,
                 "intensity": [1, 1, 1]}, ...],
     "point_light": {"direction": [0.139, 0.0, 0.990], "intensity": [1, 1, 1]},
     "polarized": true, "continuous": false, "description": "..."}

- ``direction``: unit vector from the patch to the light, camera frame (SPEC section 2).
- ``solid_angle_sr``: the source's size seen from the patch; 0 (or absent) is a point source.
- ``intensity``: RGB radiance of an extended source (its irradiance at normal incidence is
  ``intensity * solid_angle_sr``); a point source's irradiance at normal incidence. The same
  convention as ``services.session`` and ``services.photometry``.
- ``point_light``: the flash near the camera used for the ``point`` condition (a point source
  of the given irradiance, default 1).
- ``continuous``: a ``led-sphere`` without a light list is a continuous sphere of unit
  radiance (``radiance`` overrides it).
- ``polarized``: false for rigs without polarizers (frames are then ``none``).

Bundled rigs (``services/rigs/*.json``): ``dome12`` (twelve lights on the faces of the upper
half of a deltoidal icositetrahedron, as in Graham et al. 2013) and ``led-sphere`` (a
continuous sphere, as Ma et al. 2007's LED sphere approximates) and ``olat-dome`` (a PTM-style
one-light-at-a-time dome without polarizers: 24 point lights in three rings at 15, 35 and 55
degrees; its sessions are measured by photometric stereo). Other ``olat`` rigs come from a file.
"""

from __future__ import annotations

import json
import math
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from services.manifest_models import GRADIENT_CONDITIONS, RIG_KINDS  # SPEC section 4: defined once

__all__ = [
    "BUNDLED",
    "GRADIENT_CONDITIONS",
    "RIG_KINDS",
    "Light",
    "Rig",
    "condition_weights",
    "dome12_directions",
    "load_rig",
    "rig_from_dict",
]

RIG_DIR = Path(__file__).resolve().parent / "rigs"
BUNDLED = ("dome12", "led-sphere", "olat-dome")
_UNIT_TOL = 1e-2


@dataclass(frozen=True)
class Light:
    """One light: unit ``direction`` (patch to light), ``solid_angle_sr`` (0: point source) and
    RGB ``intensity`` (radiance of an extended source, irradiance of a point source)."""

    id: int
    direction: tuple[float, float, float]
    solid_angle_sr: float = 0.0
    intensity: tuple[float, float, float] = (1.0, 1.0, 1.0)

    @property
    def is_point(self) -> bool:
        return self.solid_angle_sr <= 0.0

    def irradiance(self) -> np.ndarray:
        """RGB irradiance at normal incidence."""
        scale = 1.0 if self.is_point else self.solid_angle_sr
        return np.asarray(self.intensity, dtype=np.float64) * scale

    def to_dict(self) -> dict[str, Any]:
        d: dict[str, Any] = {"id": self.id, "direction": [round(c, 6) for c in self.direction]}
        if not self.is_point:
            d["solid_angle_sr"] = round(self.solid_angle_sr, 6)
        d["intensity"] = [round(c, 6) for c in self.intensity]
        return d


@dataclass
class Rig:
    """A capture rig. ``lights`` is empty for a continuous ``led-sphere``."""

    id: str
    kind: str
    lights: list[Light] = field(default_factory=list)
    point_light: Light | None = None
    polarized: bool = True
    continuous: bool = False
    radiance: float = 1.0
    description: str = ""
    source: str = ""

    @property
    def directions(self) -> np.ndarray:
        """(N, 3) light directions."""
        return np.array([li.direction for li in self.lights], dtype=np.float64).reshape(-1, 3)

    def light(self, light_id: int) -> Light:
        for li in self.lights:
            if li.id == light_id:
                return li
        raise ValueError(f"rig {self.id}: no light with id {light_id!r}")

    def to_manifest(self) -> dict[str, Any]:
        """The ``rig`` object of ``session.json`` (SPEC section 4)."""
        d: dict[str, Any] = {"id": self.id, "kind": self.kind}
        if self.lights or not self.continuous:
            d["lights"] = [li.to_dict() for li in self.lights]
        return d

    def to_dict(self) -> dict[str, Any]:
        """The rig file's JSON object."""
        d = {"schema": "microgeo.rig/1", **self.to_manifest()}
        if self.point_light is not None:
            p = self.point_light
            d["point_light"] = {"direction": [round(c, 6) for c in p.direction],
                                "intensity": [round(c, 6) for c in p.intensity]}
        d["polarized"] = self.polarized
        if self.continuous:
            d["continuous"] = True
            d["radiance"] = self.radiance
        if self.description:
            d["description"] = self.description
        return d


def condition_weights(directions: np.ndarray | Rig, condition: str) -> np.ndarray:
    """Per-light weights of a spherical-gradient condition (SPEC section 4).

    Parameters
    ----------
    directions : (N, 3) unit light directions, or a Rig.
    condition : full_on, gradient_x|y|z or gradient_x|y|z_inv.

    Returns
    -------
    (N,) float64 weights: 1 for full_on, ``(1 + w_k) / 2`` for gradient k, ``(1 - w_k) / 2``
    for its complement.

    References
    ----------
    Ma et al., "Rapid acquisition of specular and diffuse normal maps from polarized spherical
    gradient illumination", EGSR 2007 (eq. 2, the gradient patterns).

    Examples
    --------
    >>> condition_weights(np.array([[0.0, 0.6, 0.8]]), "gradient_y")
    array([0.8])
    """
    d = directions.directions if isinstance(directions, Rig) else np.asarray(directions, np.float64)
    if d.ndim != 2 or d.shape[1] != 3:
        raise ValueError(f"directions must have shape (N, 3), got {d.shape}")
    if condition == "full_on":
        return np.ones(len(d))
    if condition in GRADIENT_CONDITIONS:
        k = "xyz".index(condition[9])
        sign = -1.0 if condition.endswith("_inv") else 1.0
        return 0.5 * (1.0 + sign * d[:, k])
    raise ValueError(f"condition must be full_on or a gradient condition, got {condition!r}")


def dome12_directions() -> np.ndarray:
    """The twelve face normals of the upper half (z > 0) of a deltoidal icositetrahedron.

    The 24 kite faces have normals along (+-1, +-1, +-(1 + sqrt 2)) and its permutations (the
    vertices of the dual rhombicuboctahedron); twelve have z > 0: four at 30.4 degrees from the
    pole and eight at 69.1 degrees. Order: the inner four, then the outer eight, by azimuth.
    """
    a = 1.0 + math.sqrt(2.0)
    dirs = []
    for p in ((1, 1, a), (1, a, 1), (a, 1, 1)):
        for sx in (1, -1):
            for sy in (1, -1):
                dirs.append((sx * p[0], sy * p[1], p[2]))
    d = np.array(dirs, dtype=np.float64)
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    az = np.arctan2(d[:, 1], d[:, 0]) % (2 * math.pi)
    order = np.lexsort((az, -d[:, 2]))
    return d[order]


def _fail(where: str, problem: str) -> ValueError:
    return ValueError(f"{where}: {problem}")


def _num(value: Any, where: str) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise _fail(where, f"must be a number, got {value!r}")
    x = float(value)
    if not math.isfinite(x):
        raise _fail(where, f"must be finite, got {value!r}")
    return x


def _unit(value: Any, where: str) -> tuple[float, float, float]:
    if not isinstance(value, (list, tuple)) or len(value) != 3:
        raise _fail(where, f"must be a list of 3 numbers (a unit vector), got {value!r}")
    v = np.array([_num(c, f"{where}[{i}]") for i, c in enumerate(value)])
    norm = float(np.linalg.norm(v))
    if abs(norm - 1.0) > _UNIT_TOL:
        raise _fail(where, f"must be a unit vector, its length is {norm:.4g}")
    return tuple(float(c) for c in v / norm)


def _rgb(value: Any, where: str) -> tuple[float, float, float]:
    if isinstance(value, (int, float)) and not isinstance(value, bool):
        value = [value] * 3
    if not isinstance(value, (list, tuple)) or len(value) not in (1, 3):
        raise _fail(where, f"must be 1 or 3 numbers (RGB), got {value!r}")
    if len(value) == 1:
        value = list(value) * 3
    out = tuple(_num(c, f"{where}[{i}]") for i, c in enumerate(value))
    if any(c < 0 for c in out):
        raise _fail(where, f"must not be negative, got {list(out)}")
    return out


def _light(item: Any, where: str, default_id: int) -> Light:
    if not isinstance(item, dict):
        raise _fail(where, f"must be an object, got {type(item).__name__}")
    if "direction" not in item:
        raise _fail(where, "missing 'direction'")
    lid = item.get("id", default_id)
    if isinstance(lid, bool) or not isinstance(lid, int):
        raise _fail(f"{where}.id", f"must be an integer, got {lid!r}")
    direction = _unit(item["direction"], f"{where}.direction")
    sa = _num(item.get("solid_angle_sr", 0.0), f"{where}.solid_angle_sr")
    if not 0.0 <= sa <= 2 * math.pi:
        raise _fail(f"{where}.solid_angle_sr", f"must be in 0 .. 2 pi (a hemisphere), got {sa}")
    intensity = _rgb(item.get("intensity", [1.0, 1.0, 1.0]), f"{where}.intensity")
    return Light(lid, direction, sa, intensity)


def rig_from_dict(data: Any, *, source: str = "rig") -> Rig:
    """Validate a rig object (a rig file, or the ``rig`` of ``session.json``) into a Rig.

    Raises ValueError naming ``source``, the field and the problem.
    """
    if not isinstance(data, dict):
        raise _fail(source, f"must be a JSON object, got {type(data).__name__}")
    schema = data.get("schema", "microgeo.rig/1")
    if schema != "microgeo.rig/1":
        raise _fail(f"{source}: schema", f"must be 'microgeo.rig/1', got {schema!r}")
    kind = data.get("kind")
    if kind not in RIG_KINDS:
        raise _fail(f"{source}: kind", f"must be one of {', '.join(RIG_KINDS)}, got {kind!r}")
    rid = data.get("id", kind)
    if not isinstance(rid, str) or not rid.strip():
        raise _fail(f"{source}: id", f"must be a non-empty string, got {rid!r}")
    raw = data.get("lights")
    continuous = bool(data.get("continuous", raw is None))
    lights: list[Light] = []
    if raw is None:
        if kind != "led-sphere":
            raise _fail(f"{source}: lights", f"required for a {kind} rig (only a led-sphere may omit it)")
    elif not isinstance(raw, list):
        raise _fail(f"{source}: lights", f"must be a list, got {type(raw).__name__}")
    else:
        seen = set()
        for i, item in enumerate(raw):
            li = _light(item, f"{source}: lights[{i}]", i)
            if li.id in seen:
                raise _fail(f"{source}: lights[{i}].id", f"{li.id} is used by another light")
            seen.add(li.id)
            lights.append(li)
        if lights:
            continuous = False
    if kind == "dome12":
        if len(lights) != 12:
            raise _fail(f"{source}: lights", f"a dome12 rig has 12 lights, this one lists {len(lights)}")
        if any(li.is_point for li in lights):
            raise _fail(f"{source}: lights", "dome12 lights are finite sources: give solid_angle_sr > 0")
    if kind == "olat" and not lights:
        raise _fail(f"{source}: lights", "an olat rig needs at least one light")
    if kind == "led-sphere" and not lights and not continuous:
        raise _fail(f"{source}: lights", "a led-sphere needs lights or \"continuous\": true")
    point = None
    if data.get("point_light") is not None:
        p = data["point_light"]
        point = _light({"id": -1, **p} if isinstance(p, dict) else p, f"{source}: point_light", -1)
        if not point.is_point:
            raise _fail(f"{source}: point_light.solid_angle_sr", "the flash is a point source (0)")
    polarized = data.get("polarized", True)
    if not isinstance(polarized, bool):
        raise _fail(f"{source}: polarized", f"must be true or false, got {polarized!r}")
    radiance = _num(data.get("radiance", 1.0), f"{source}: radiance")
    if radiance <= 0:
        raise _fail(f"{source}: radiance", f"must be > 0, got {radiance}")
    desc = data.get("description", "")
    return Rig(id=rid, kind=kind, lights=lights, point_light=point, polarized=polarized,
               continuous=continuous, radiance=radiance, description=str(desc), source=source)


def load_rig(name_or_path: str | os.PathLike | Rig) -> Rig:
    """A bundled rig by name (``dome12``, ``led-sphere``, ``olat-dome``) or a rig file.

    Raises
    ------
    ValueError naming the file and the problem (missing, not JSON, bad field).

    Examples
    --------
    >>> rig = load_rig("dome12")
    >>> rig.kind, len(rig.lights)
    ('dome12', 12)
    """
    if isinstance(name_or_path, Rig):
        return name_or_path
    name = str(name_or_path)
    path = RIG_DIR / f"{name}.json" if name in BUNDLED else Path(name)
    if not path.is_file():
        raise ValueError(f"{name}: not a bundled rig ({', '.join(BUNDLED)}) nor a rig file")
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise ValueError(f"{path}: not valid JSON ({exc})") from None
    return rig_from_dict(data, source=str(path))
