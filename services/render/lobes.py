"""Lobe sets of the renderer: the two-lobe Beckmann BRDF's directional albedo, tabulated.

``a(mu) = int f_s (n.l) d omega_l`` of the Cook-Torrance lobe (Cook and Torrance 1982, eq. 5
shadowing; the normalized Beckmann D of Walter et al. 2007, eq. 25; exact dielectric Fresnel)
is what the coupled diffuse and single-scattering terms do not receive (Kelemen and
Szirmay-Kalos 2001). Tabulated once per lobe set on ``_N_MU`` values of mu; a ``_LobeSet``
packs a validated ``brdf.json`` with its table for the shading.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from functools import lru_cache
from typing import Any

import numpy as np

from services.brdf import (
    DEFAULT_LOBES,
    fresnel_dielectric,
    load_brdf,
    shadowing_masking,
    validate_lobes,
)

__all__ = ["specular_directional_albedo"]

_N_MU = 129
_MAX_LOBES = 4
# A lobe set's parameter row for the shading: eta, abar, F for a distant light, then
# (1/m^2, w/(pi m^2)) per lobe.
_SET_STRIDE = 3 + 2 * _MAX_LOBES


@lru_cache(maxsize=64)
def _albedo_table(lobes: tuple[tuple[float, float], ...], eta: float) -> tuple[np.ndarray, float]:
    """Directional albedo ``a(mu)`` of the specular lobe (albedo 1) on ``_N_MU`` nodes of mu.

    By reciprocity ``a(mu)`` is both the specular flux for light at cosine ``mu`` and the
    specular reflectance seen from ``mu`` under uniform light. Returns ``(a, abar)`` with
    ``abar = 2 int a(mu) mu d mu``. Quadrature over the half vector, ``tan(theta_h) = m s``
    with s in [0, 6] (96 Gauss-Legendre nodes) and 96 azimuths, per lobe.
    """
    mu = np.linspace(0.0, 1.0, _N_MU)
    a_tab = np.zeros(_N_MU)
    s, ws = np.polynomial.legendre.leggauss(96)
    s, ws = 3.0 * (s + 1.0), 3.0 * ws  # exp(-36) beyond s = 6 is negligible
    nphi = 96
    phi = (np.arange(nphi) + 0.5) * (2 * math.pi / nphi)
    for m, w in lobes:
        if w <= 0:
            continue
        theta = np.arctan(m * s)
        dtheta = m / (1.0 + (m * s) ** 2) * ws
        th, ph = np.meshgrid(theta, phi, indexing="ij")
        dw = (np.sin(th) * dtheta[:, None]) * (2 * math.pi / nphi)
        h = np.stack([np.sin(th) * np.cos(ph), np.sin(th) * np.sin(ph), np.cos(th)], -1)
        cos_t = np.cos(th)
        d = np.exp(-np.tan(th) ** 2 / (m * m)) / (math.pi * m * m * cos_t**4)
        for i, c in enumerate(mu):
            if c <= 0:
                continue
            v = np.array([math.sqrt(max(0.0, 1 - c * c)), 0.0, c])
            vh = h @ v
            nl = (2.0 * vh[..., None] * h - v)[..., 2]
            ok = (vh > 0) & (nl > 0)
            g = shadowing_masking(nl, c, cos_t, vh)
            # a = int f_s (n.l) d omega_l = int D F G (v.h) / (n.v) d omega_h
            a_tab[i] += w * np.sum(np.where(ok, d * g * fresnel_dielectric(vh, eta) * vh / c * dw, 0.0))
    a_tab[0] = a_tab[1]  # the mu -> 0 limit; weighted by mu = 0 wherever it is used
    xq, wq = np.polynomial.legendre.leggauss(64)
    muq = 0.5 * (xq + 1.0)
    abar = float(np.sum(wq * np.interp(muq, mu, a_tab) * muq))
    a_tab.setflags(write=False)
    return a_tab, abar


def specular_directional_albedo(mu: Any, lobes=DEFAULT_LOBES, *, eta: float = 1.33) -> np.ndarray:
    """Directional albedo of the specular lobe, ``a(mu) = int f_s (n.l) d omega_l``.

    Parameters
    ----------
    mu : array_like
        Cosine of the view (or, by reciprocity, light) angle to the normal.
    lobes, eta : the lobe set (``services.brdf``).

    Returns
    -------
    ndarray, float64: the fraction of the incident flux the specular lobe reflects for a
    specular albedo of 1 (0.020 at normal incidence for eta 1.33, rising towards grazing).

    Notes
    -----
    Tabulated once per lobe set by quadrature over the half vector (96 x 96 nodes per lobe,
    129 values of mu), then interpolated linearly. The renderer's diffuse and single
    scattering terms receive ``1 - rho_s a`` of the light (Kelemen and Szirmay-Kalos 2001).

    Examples
    --------
    >>> round(float(specular_directional_albedo(1.0)), 3)
    0.02
    """
    lobes = validate_lobes(lobes)
    a, _ = _albedo_table(tuple((lb["m"], lb["weight"]) for lb in lobes), float(eta))
    return np.interp(np.clip(np.asarray(mu, np.float64), 0, 1), np.linspace(0.0, 1.0, _N_MU), a)


@dataclass(frozen=True)
class _LobeSet:
    ms: tuple[float, ...]
    ws: tuple[float, ...]
    eta: float
    a_tab: np.ndarray
    abar: float


def _lobe_set(brdf: Any, where: str) -> _LobeSet:
    try:
        b = load_brdf(brdf)
    except ValueError as exc:
        if isinstance(brdf, Mapping) and where != "brdf":
            raise ValueError(f"{where}: {exc}") from None
        raise
    if len(b["lobes"]) > _MAX_LOBES:
        raise ValueError(f"{where}: at most {_MAX_LOBES} lobes are rendered, got {len(b['lobes'])}")
    key = tuple((lb["m"], lb["weight"]) for lb in b["lobes"])
    a, abar = _albedo_table(key, b["eta"])
    return _LobeSet(tuple(k[0] for k in key), tuple(k[1] for k in key), b["eta"], a, abar)
