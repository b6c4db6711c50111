"""Frames of a simulated capture: the conditions a rig captures (SPEC section 4) and the
noise-free radiance of each, per polarization.

Per pixel (view +z, orthographic): **specular** ``rho_s f_s(n, l, v) (n.l)`` and **single
scattering** ``rho_ss / pi (n.l)`` keep the light's polarization (Ghosh et al. 2008);
**subsurface** light is depolarized (half through any analyser). Point sources are exact per
pixel; extended sources and the continuous sphere go through the tables of
``services.simulate.optics``. Gradient patterns and their complements follow Ma et al. 2007 and
Wilson et al. 2010.
"""

from __future__ import annotations

import math
import os
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass

import numpy as np

from services import brdf
from services.rigs import Light, Rig, condition_weights, load_rig
from services.simulate.optics import DEFAULT_LOBES, _light_tables, _spec_cos, _sphere_table
from services.simulate.scene import SkinOptics, _prepare, _Scene

__all__ = ["Condition", "ConditionImage", "capture_sequence", "iter_conditions", "render_conditions"]


@dataclass(frozen=True)
class Condition:
    """One illumination condition: ``name`` (SPEC section 4), and the ``light`` id (olat) or
    the ``direction`` (point)."""

    name: str
    light: int | None = None
    direction: tuple[float, float, float] | None = None

    @property
    def tag(self) -> str:
        """Short file-name tag: full_on, grad_x, grad_x_inv, point, olat_007."""
        if self.name.startswith("gradient_"):
            return "grad_" + self.name[len("gradient_"):]
        if self.name == "olat":
            return f"olat_{self.light:03d}"
        return self.name


_POL_TAG = {"parallel": "par", "cross": "cross", "none": "none"}


@dataclass
class ConditionImage:
    """Radiance components of one condition, (H, W, 3) float32 each.

    ``specular`` and ``single_scatter`` keep the light's polarization; ``diffuse`` is the
    depolarized subsurface radiance (both polarization states together).
    """

    condition: Condition
    specular: np.ndarray
    single_scatter: np.ndarray
    diffuse: np.ndarray
    analyser_transmission: float = 0.5

    def image(self, polarization: str) -> np.ndarray:
        """The radiance the camera sees through its analyser (or without one: ``none``)."""
        t = np.float32(self.analyser_transmission)
        if polarization == "parallel":
            return self.specular + self.single_scatter + t * self.diffuse
        if polarization == "cross":
            return t * self.diffuse
        if polarization == "none":
            return self.specular + self.single_scatter + self.diffuse
        raise ValueError(f"polarization must be parallel, cross or none, got {polarization!r}")


def capture_sequence(rig: Rig, *, complements: bool = True) -> list[tuple[Condition, str]]:
    """The frames a rig captures, in order, as (condition, polarization).

    dome12 and led-sphere: full-on, the three gradients and (``complements``, the default)
    their complements (Wilson et al. 2010), then the point flash; olat: one light at a time
    (and the flash where the rig has one). Each in parallel then cross, or ``none`` for an
    unpolarized rig.
    """
    pols = ("parallel", "cross") if rig.polarized else ("none",)
    conds: list[Condition] = []
    if rig.kind in ("dome12", "led-sphere"):
        conds += [Condition("full_on")] + [Condition(f"gradient_{k}") for k in "xyz"]
        if complements:
            conds += [Condition(f"gradient_{k}_inv") for k in "xyz"]
    else:
        conds += [Condition("olat", light=li.id) for li in rig.lights]
    if rig.point_light is not None:
        conds.append(Condition("point", direction=tuple(rig.point_light.direction)))
    return [(c, p) for c in conds for p in pols]


def _point_render(scene: _Scene, light: Light, lobes_key, eta):
    """Specular, single-scattering and diffuse-irradiance images of one point source."""
    rgb = np.asarray(light.intensity, np.float32)
    h, w = scene.shape
    l = np.asarray(light.direction, np.float64)
    spec = _spec_cos(scene.n.reshape(-1, 3), l[None, :], lobes_key, eta).reshape(h, w)
    cos_n = np.maximum(scene.n @ l.astype(np.float32), 0.0)
    cos_b = np.maximum(scene.nb @ l.astype(np.float32), 0.0)
    return ((spec * scene.rho_s)[..., None] * rgb, (cos_n * scene.rho_ss / np.float32(math.pi))[..., None] * rgb,
            cos_b[..., None] * rgb)


def _render_one(scene: _Scene, rig: Rig, cond: Condition, lobes_key, eta) -> ConditionImage:
    inv_pi = np.float32(1.0 / math.pi)
    if cond.name == "point":
        if cond.direction is None:
            raise ValueError("a point condition needs a direction")
        inten = rig.point_light.intensity if rig.point_light is not None else (1.0, 1.0, 1.0)
        spec, ss, e_b = _point_render(scene, Light(-1, tuple(cond.direction), 0.0, tuple(inten)), lobes_key, eta)
    elif cond.name == "olat" and rig.light(cond.light).is_point:
        spec, ss, e_b = _point_render(scene, rig.light(cond.light), lobes_key, eta)
    elif rig.continuous and not rig.lights:
        if cond.name == "olat":
            raise ValueError("a continuous led-sphere has no single lights")
        mom = _sphere_table(lobes_key, eta).ensure(scene.nodes_n)
        rad = np.float32(rig.radiance)
        if cond.name == "full_on":
            tab, e_b, e_n = mom[..., 0], np.full(scene.shape, math.pi, np.float32), None
        else:
            k = "xyz".index(cond.name[9])
            sgn = -1.0 if cond.name.endswith("_inv") else 1.0
            tab = 0.5 * (mom[..., 0] + sgn * mom[..., 1 + k])
            e_b = np.float32(math.pi) * (0.5 + np.float32(sgn / 3.0) * scene.nb[..., k])
            e_n = np.float32(math.pi) * (0.5 + np.float32(sgn / 3.0) * scene.n[..., k])
        if e_n is None:
            e_n = e_b
        spec_g = scene.lookup(tab, scene.map_n)
        spec = np.repeat((spec_g * scene.rho_s * rad)[..., None], 3, axis=-1)
        ss = np.repeat((e_n * scene.rho_ss * inv_pi * rad)[..., None], 3, axis=-1)
        e_b = np.repeat((e_b * rad)[..., None], 3, axis=-1).astype(np.float32)
    else:
        ext = [li for li in rig.lights if not li.is_point]
        if cond.name == "olat":
            weights = {cond.light: 1.0}
        else:
            cw = condition_weights(rig.directions, cond.name)
            weights = {li.id: float(c) for li, c in zip(rig.lights, cw)}
        key = tuple((tuple(li.direction), li.solid_angle_sr) for li in ext)
        tables = _light_tables(key, lobes_key, eta)
        t_spec = tables[0].ensure(scene.nodes_n)
        t_diff = tables[1].ensure(scene.nodes_any)
        mix = np.zeros((len(ext), 3), np.float32)  # per light: weight x RGB radiance
        for i, li in enumerate(ext):
            mix[i] = weights.get(li.id, 0.0) * np.asarray(li.intensity, np.float32)
        tab_s = t_spec @ mix
        tab_d = t_diff @ mix
        point = [li for li in rig.lights if li.is_point and weights.get(li.id, 0.0)]
        spec = scene.lookup(tab_s, scene.map_n) * scene.rho_s[..., None]
        ss = scene.lookup(tab_d, scene.map_n) * (scene.rho_ss * inv_pi)[..., None]
        e_b = scene.lookup(tab_d, scene.map_nb)
        for li in point:  # point lights inside a gradient pattern (an olat rig's gradients)
            s2, ss2, e2 = _point_render(scene, li, lobes_key, eta)
            c = np.float32(weights[li.id])
            spec, ss, e_b = spec + c * s2, ss + c * ss2, e_b + c * e2
    diffuse = scene.subsurface(np.ascontiguousarray(e_b, dtype=np.float32))
    return ConditionImage(cond, spec.astype(np.float32), ss.astype(np.float32), diffuse.astype(np.float32),
                          scene.optics.analyser_transmission)



def iter_conditions(
    height_um: np.ndarray,
    *,
    rig: str | os.PathLike | Rig,
    conditions: Sequence[Condition] | None = None,
    pixel_size_um: float = 7.0,
    brdf_lobes: Sequence[Mapping[str, float]] = DEFAULT_LOBES,
    eta: float = brdf.DEFAULT_ETA,
    specular_albedo: np.ndarray | float | None = None,
    diffuse_albedo: np.ndarray | Sequence[float] | float | None = None,
    single_scatter_albedo: np.ndarray | float | None = None,
    optics: SkinOptics | None = None,
    seed: int | np.random.Generator | None = 0,
) -> Iterator[ConditionImage]:
    """Like :func:`render_conditions`, one condition at a time (for large patches)."""
    rig = load_rig(rig)
    scene, lobes_key, eta = _prepare(height_um, pixel_size_um, brdf_lobes, eta, specular_albedo,
                                     diffuse_albedo, single_scatter_albedo, optics, seed)
    if conditions is None:
        seen, conditions = set(), []
        for c, _ in capture_sequence(rig):
            if c not in seen:
                seen.add(c)
                conditions.append(c)
    for cond in conditions:
        yield _render_one(scene, rig, cond, lobes_key, eta)


def render_conditions(
    height_um: np.ndarray,
    *,
    rig: str | os.PathLike | Rig,
    conditions: Sequence[Condition] | None = None,
    pixel_size_um: float = 7.0,
    brdf_lobes: Sequence[Mapping[str, float]] = DEFAULT_LOBES,
    eta: float = brdf.DEFAULT_ETA,
    specular_albedo: np.ndarray | float | None = None,
    diffuse_albedo: np.ndarray | Sequence[float] | float | None = None,
    single_scatter_albedo: np.ndarray | float | None = None,
    optics: SkinOptics | None = None,
    seed: int | np.random.Generator | None = 0,
) -> list[ConditionImage]:
    """Noise-free radiance of a height map under each of a rig's conditions.

    Parameters
    ----------
    height_um : (H, W) heights in micrometres (positive out of the skin).
    rig : a Rig, a bundled rig name or a rig file.
    conditions : which conditions (default: every condition of :func:`capture_sequence`).
    pixel_size_um : the height map's pitch.
    brdf_lobes, eta : the two-lobe Beckmann BRDF and its Fresnel index.
    specular_albedo, diffuse_albedo, single_scatter_albedo : maps ((H, W), (H, W, 3), (H, W))
        or constants; None: :func:`default_albedo_maps` (seeded by ``seed``).
    optics : subsurface scattering parameters.

    Returns
    -------
    list of ConditionImage, with (H, W, 3) float32 radiance components; ``.image(pol)`` gives
    what the camera sees through a parallel or cross analyser (or ``none``).

    Notes
    -----
    Extended sources and the continuous sphere go through tables over the normal (193 x 193 over
    |n_xy| <= sin 75 deg, built once per rig and BRDF, about 0.5 s), interpolated bilinearly per
    pixel; point sources are exact per pixel. Cost per condition O(HW).

    Examples
    --------
    >>> imgs = render_conditions(np.zeros((8, 8)), rig="led-sphere", specular_albedo=1.0,
    ...                          diffuse_albedo=0.5, single_scatter_albedo=0.0)
    >>> round(float(imgs[0].image("cross")[4, 4, 0]), 3)  # rho_d / 2 under the full sphere
    0.25
    """
    return list(iter_conditions(
        height_um, rig=rig, conditions=conditions, pixel_size_um=pixel_size_um, brdf_lobes=brdf_lobes,
        eta=eta, specular_albedo=specular_albedo, diffuse_albedo=diffuse_albedo,
        single_scatter_albedo=single_scatter_albedo, optics=optics, seed=seed))
