"""The specular/diffuse energy coupling of the Mitsuba face render's diffuse pass.

``services.render`` lets the diffuse (subsurface) term receive only the light the specular lobe
did not reflect (Kelemen and Szirmay-Kalos 2001; docs/render.md, "Energy")::

    L_d = rho_d (1 - rho_s a(n_d.l)) (1 - rho_s a(n_d.v)) / (1 - rho_s abar) (n_d.l) E / pi

with ``a(mu)`` and ``abar`` the specular lobe's directional and hemispherical albedo
(``services.render.lobes``). Mitsuba's ``diffuse`` BSDF has no such term; for one view (a
camera and its point light) the factor is a function of the texel alone, so
``DiffuseCoupling`` computes it in texture space and the diffuse pass renders ``rho_d`` times
it as its albedo. Per texel of the map: the mesh's point and MikkTSpace frame
(``services.tangent.rasterize_frames``), the 4K diffuse normal ``n_d`` in world space
(``tangent_to_world``, as ``services.render`` shades), the directions to the light and the
camera, the specular albedo (read averaged to the map's size) and the region's lobes as the
specular pass renders them (their weights normalized). Texels no triangle covers keep 1.
"""

from __future__ import annotations

import os
from typing import Any

import cv2
import numpy as np

from services.render.lobes import _N_MU, _albedo_table
from services.render.shade import _lookup
from services.tangent import _unit

__all__ = ["MAX_SIDE", "DiffuseCoupling", "read_map"]

#: The largest side of the factor's map: the factor is smooth (it follows the diffuse normals
#: and the angles), and a 2K map costs about 1.5 GB where 4K would take 6.
MAX_SIDE = 2048


def read_map(value: Any, name: str, max_side: int = MAX_SIDE) -> np.ndarray:
    """A map (EXR path or array) as float32 (H, W, C), area-averaged to at most ``max_side``."""
    from services import preview

    if isinstance(value, (str, os.PathLike)):
        arr = preview.read_reduced(value, max_side)
    else:
        arr = np.asarray(value, np.float32)
        if max(arr.shape[:2]) > max_side:
            arr = preview.reduce(arr, max_side, kind="data")
    arr = np.asarray(arr, np.float32)
    arr = arr[..., None] if arr.ndim == 2 else arr
    if arr.ndim != 3 or not np.all(np.isfinite(arr)):
        raise ValueError(f"{name}: an (H, W) or (H, W, C) map of finite values is needed")
    return arr


def _resize(arr: np.ndarray, shape: tuple[int, int], *, nearest: bool = False) -> np.ndarray:
    if arr.shape[:2] == tuple(shape):
        return arr
    out = cv2.resize(arr, (shape[1], shape[0]),
                     interpolation=cv2.INTER_NEAREST if nearest else cv2.INTER_LINEAR)
    return out.reshape(shape + arr.shape[2:]) if out.ndim < arr.ndim else out


class DiffuseCoupling:
    """The view-independent part of the coupling on a map of ``shape`` texels; ``factor`` gives
    one view's.

    Parameters
    ----------
    mesh : ``services.scan_mesh.load_mesh``'s arrays, texture coordinates with t = 0 at the
        bottom row (``face._mesh_arrays``).
    shape : the factor's map (H, W).
    lobe_lut, eta : (256, 3) rows (m1, m2, w2) per label and the index of refraction, as the
        specular pass renders them (``face._lobe_lut``).
    region_mask : integer labels (any size, nearest) or None (label 0 everywhere).
    specular_albedo : rho_s, a float or a 1- or 3-channel map (array or EXR path), read
        area-averaged to the map's size.
    diffuse_normals : tangent-space normals of the diffuse pass (SPEC frame) or None (the
        mesh's interpolated normals).
    """

    def __init__(self, mesh: dict[str, np.ndarray], *, shape: tuple[int, int], lobe_lut: np.ndarray,
                 eta: float, region_mask: Any = None, specular_albedo: Any = 1.0,
                 diffuse_normals: Any = None) -> None:
        from services.tangent import rasterize_frames, tangent_to_world

        h, w = self.shape = (int(shape[0]), int(shape[1]))
        fr = rasterize_frames(mesh["positions"], mesh["texcoords"], mesh["normals"],
                              mesh["indices"], (h, w), positions_out=True)
        self.cover = fr.mask
        if diffuse_normals is not None:
            nt = read_map(diffuse_normals, "diffuse_normals")
            if nt.shape[2] != 3:
                raise ValueError(f"diffuse_normals: a normal map needs 3 channels, got {nt.shape}")
            self.normal = tangent_to_world(_unit(_resize(nt, (h, w))), fr)
            del nt
        else:
            self.normal = _unit(fr.normal)
        self.position = fr.position
        del fr
        self.labels = np.zeros((h, w), np.uint8)
        if region_mask is not None:
            lab = np.asarray(region_mask)
            lab = lab[..., 0] if lab.ndim == 3 else lab
            self.labels = _resize(np.clip(lab, 0, 255).astype(np.uint8), (h, w), nearest=True)
        self.a_tabs, self.abars = np.zeros((256, _N_MU), np.float32), np.zeros(256)
        for lab in np.unique(self.labels).tolist():
            m1, m2, w2 = (float(v) for v in lobe_lut[lab])
            self.a_tabs[lab], self.abars[lab] = _albedo_table(((m1, 1.0 - w2), (m2, w2)), float(eta))
        if isinstance(specular_albedo, (int, float)):
            self.rho = np.full((h, w, 1), float(specular_albedo), np.float32)
        else:
            self.rho = _resize(read_map(specular_albedo, "specular_albedo"), (h, w))

    def factor(self, *, light: Any, origin: Any) -> np.ndarray:
        """``(1 - rho_s a(n_d.l)) (1 - rho_s a(n_d.v)) / (1 - rho_s abar)`` per texel for a point
        light at ``light`` and the camera at ``origin`` (mesh space): (H, W, 1), or (H, W, 3)
        for a 3-channel specular albedo; 1 where no triangle covers the texel."""
        n, p = self.normal, self.position
        mu_l = np.clip(np.sum(n * _unit(np.asarray(light, np.float32) - p), -1), 0.0, 1.0)
        mu_v = np.clip(np.sum(n * _unit(np.asarray(origin, np.float32) - p), -1), 0.0, 1.0)
        lab = self.labels.astype(np.intp)
        a_l = _lookup(self.a_tabs, lab, mu_l)[..., None]
        a_v = _lookup(self.a_tabs, lab, mu_v)[..., None]
        abar = self.abars[lab].astype(np.float32)[..., None]
        rho = self.rho
        f = (1 - rho * a_l) * (1 - rho * a_v) / (1 - rho * abar)
        f[~self.cover] = 1.0
        return f.astype(np.float32)

