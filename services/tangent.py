"""Tangent frames of a textured mesh, in texture space (Graham et al. 2013, section 4).

The paper starts from a scan's world-space normal map and converts it to tangent space before
integrating it. This module computes the mesh's per-vertex tangent frames in the MikkTSpace
convention (the one Blender, Substance, Marmoset and glTF 2.0 bake with), rasterizes them into
texture space as a renderer's pixel shader interpolates them, and converts normal maps between
world and tangent space with them.

Texture frame: the maps are images, row 0 at the top. A vertex's image position is
``(x, y) = (s W, (1 - t) H)`` for its texture coordinates ``(s, t)`` with ``t = 0`` on the
bottom row (OpenGL's convention; see ``services.scan_mesh`` for how a file's coordinates are
brought to it). The tangent T is dP/ds, the bitangent B = sign * (N x T) points along dP/dt,
i.e. towards row 0, so a tangent-space normal (x, y, z) = (along T, along B, along N) is in the
SPEC frame (+x right, +y up towards row 0, +z out of the skin) that ``services.integrate``
takes.

References
----------
.. [1] M. Mikkelsen, "Simulation of Wrinkled Surfaces Revisited", MSc thesis, University of
       Copenhagen, 2008 (MikkTSpace), and its reference implementation ``mikktspace.c``.
.. [2] G. Graham et al., "Measurement-Based Synthesis of Facial Microgeometry", Eurographics
       2013, section 4.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

__all__ = [
    "TextureFrames",
    "rasterize_frames",
    "tangent_to_world",
    "vertex_tangents",
    "world_to_tangent",
]


def _unit(v: np.ndarray, eps: float = 1e-20) -> np.ndarray:
    n = np.sqrt(np.einsum("...k,...k->...", v, v))[..., None]
    return np.where(n > eps, v / np.maximum(n, eps), 0.0)


def vertex_tangents(
    positions: np.ndarray, texcoords: np.ndarray, normals: np.ndarray, indices: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per-corner MikkTSpace tangents and bitangent signs.

    Parameters
    ----------
    positions, normals : (n, 3) float
        Vertex positions and the mesh's own vertex normals (as a baker reads them).
    texcoords : (n, 2) float
        (s, t) with t = 0 at the bottom of the image (module docstring).
    indices : (f, 3) int
        Triangles.

    Returns
    -------
    tangents : (f, 3, 3) float64
        Unit tangent of each triangle corner, orthogonal to that vertex's normal.
    signs : (f, 3) float64
        Bitangent sign of each corner: +1 where the triangle's texture mapping preserves
        orientation, -1 where it is mirrored.
    normals : (f, 3, 3) float64
        The unit vertex normal of each corner.

    Notes
    -----
    As ``mikktspace.c``: per triangle, ``dP/ds`` from positions and texture coordinates
    (its eq. 18, the sign of the texture area folded in); per corner, that vector projected
    onto the plane of the vertex normal and normalized; corners are grouped by welded vertex
    (same position, normal and texture coordinate) and orientation, and each group's tangent is
    the normalized sum of its corners' tangents weighted by the corner angle (measured in
    the plane of the normal). Differences from the full MikkTSpace: a vertex's corners of one
    orientation form one group even where their triangles are not connected around it
    (mikktspace grows groups over shared edges), no further splitting of a group by the angle
    between its corners' tangents (mikktspace's ``fThresCos`` test; ordinary UV layouts need
    only the orientation split), and triangles degenerate in texture space add no weight
    instead of taking their neighbours' tangent. O(f).
    """
    p = np.asarray(positions, np.float64)
    uv = np.asarray(texcoords, np.float64)
    nrm = _unit(np.asarray(normals, np.float64))
    idx = np.asarray(indices, np.int64)
    p0, p1, p2 = p[idx[:, 0]], p[idx[:, 1]], p[idx[:, 2]]
    t0, t1, t2 = uv[idx[:, 0]], uv[idx[:, 1]], uv[idx[:, 2]]
    d1, d2 = p1 - p0, p2 - p0
    s1, s2 = t1 - t0, t2 - t0
    area2 = s1[:, 0] * s2[:, 1] - s1[:, 1] * s2[:, 0]
    orient = np.where(area2 > 0, 1.0, -1.0)
    vos = (s2[:, 1:2] * d1 - s1[:, 1:2] * d2) * orient[:, None]  # dP/ds direction
    ok_face = np.abs(area2) > 1e-20
    corner_p = p[idx]  # (f, 3, 3)
    corner_n = nrm[idx]
    # Corner angles, in the plane of each corner's normal (as mikktspace).
    ang = np.zeros(idx.shape)
    for k in range(3):
        a = corner_p[:, (k + 1) % 3] - corner_p[:, k]
        b = corner_p[:, (k + 2) % 3] - corner_p[:, k]
        n = corner_n[:, k]
        a = _unit(a - n * np.einsum("fk,fk->f", a, n)[:, None])
        b = _unit(b - n * np.einsum("fk,fk->f", b, n)[:, None])
        ang[:, k] = np.arccos(np.clip(np.einsum("fk,fk->f", a, b), -1.0, 1.0))
    tproj = vos[:, None, :] - corner_n * np.einsum("fck,fk->fc", corner_n, vos)[..., None]
    tproj = _unit(tproj)
    w = ang * ok_face[:, None]
    # Weld vertices with identical attributes, then group corners by (vertex, orientation).
    attrs = np.concatenate([p, nrm, uv], axis=1)
    _, weld = np.unique(attrs, axis=0, return_inverse=True)
    weld = weld.ravel()
    group = weld[idx] * 2 + (orient[:, None] > 0)
    _, gid = np.unique(group.ravel(), return_inverse=True)
    acc = np.zeros((int(gid.max()) + 1, 3))
    np.add.at(acc, gid, (tproj * w[..., None]).reshape(-1, 3))
    tang = acc[gid].reshape(idx.shape + (3,))
    # A group with no weight (all its triangles degenerate) keeps an arbitrary frame.
    fallback = _unit(np.cross(corner_n, np.array([0.0, 0.0, 1.0])) + 1e-6)
    tang = _unit(tang - corner_n * np.einsum("fck,fck->fc", corner_n, tang)[..., None])
    bad = np.einsum("fck,fck->fc", tang, tang) < 0.5
    tang[bad] = fallback[bad]
    signs = np.repeat(orient[:, None], 3, axis=1)
    return tang, signs, corner_n


@dataclass
class TextureFrames:
    """Per-pixel tangent frames of a mesh rasterized into a texture.

    ``tangent``, ``bitangent``, ``normal``: (H, W, 3) float32, interpolated as a pixel shader
    does (barycentric, not renormalized; B = sign * N x T per pixel); ``triangle``: (H, W)
    int32 triangle id per pixel (-1: no triangle); ``step_um_x``, ``step_um_y``: (H, W)
    float32 3-D length of one pixel step along x and along y (mesh units times
    ``unit_um``), 0 outside; ``position``: (H, W, 3) float32 mesh-space point of each pixel
    centre (barycentric), when asked for (``rasterize_frames(positions_out=True)``).
    """

    tangent: np.ndarray
    bitangent: np.ndarray
    normal: np.ndarray
    triangle: np.ndarray
    step_um_x: np.ndarray
    step_um_y: np.ndarray
    position: np.ndarray | None = None

    @property
    def mask(self) -> np.ndarray:
        return self.triangle >= 0


def _triangle_ids(xy_px: np.ndarray, indices: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    """Triangle covering each pixel centre (-1: none); larger texture areas win overlaps."""
    ids = np.full(shape, -1, dtype=np.int32)
    tri = xy_px[indices]  # (f, 3, 2)
    area = 0.5 * np.abs(
        (tri[:, 1, 0] - tri[:, 0, 0]) * (tri[:, 2, 1] - tri[:, 0, 1])
        - (tri[:, 2, 0] - tri[:, 0, 0]) * (tri[:, 1, 1] - tri[:, 0, 1])
    )
    pts = np.round((tri - 0.5) * 16.0).astype(np.int32)  # pixel centres at integers
    for t in np.argsort(area, kind="stable"):
        cv2.fillConvexPoly(ids, pts[t], int(t), lineType=cv2.LINE_8, shift=4)
    return ids


def rasterize_frames(
    positions: np.ndarray,
    texcoords: np.ndarray,
    normals: np.ndarray,
    indices: np.ndarray,
    shape: tuple[int, int],
    *,
    unit_um: float = 1.0,
    positions_out: bool = False,
) -> TextureFrames:
    """The mesh's MikkTSpace frames at every texel of a map of ``shape``.

    Parameters
    ----------
    positions, texcoords, normals, indices : as for :func:`vertex_tangents`.
    shape : (H, W)
        The map's size; pixel (r, c) has its centre at (s, t) = ((c + 0.5) / W,
        1 - (r + 0.5) / H).
    unit_um : float
        Micrometres per mesh unit (for the texel step lengths).
    positions_out : bool
        Also interpolate each pixel centre's mesh-space position (``TextureFrames.position``).

    Returns
    -------
    TextureFrames

    Notes
    -----
    Each pixel centre is assigned the triangle that covers it (``cv2.fillConvexPoly``, 1/16
    pixel precision) and the frame is interpolated with that triangle's barycentric
    coordinates, exactly as a MikkTSpace-compliant shader or baker does: the interpolated
    vectors are not renormalized, B = sign * cross(N, T). Texel step lengths are the norms of
    the triangle's Jacobian dP/dx and dP/dy (x, y in pixels). Memory about 60 bytes a pixel.
    """
    h, w = (int(v) for v in shape)
    uv = np.asarray(texcoords, np.float64)
    idx = np.asarray(indices, np.int64)
    tang, signs, cn = vertex_tangents(positions, uv, normals, idx)
    xy = np.stack([uv[:, 0] * w, (1.0 - uv[:, 1]) * h], axis=1)
    ids = _triangle_ids(xy, idx, (h, w))
    rr, cc = np.nonzero(ids >= 0)
    t = ids[rr, cc]
    tri = xy[idx[t]]  # (n, 3, 2)
    px = np.stack([cc + 0.5, rr + 0.5], axis=1)
    e1, e2 = tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]
    det = e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0]
    det = np.where(np.abs(det) < 1e-12, 1e-12, det)
    dp = px - tri[:, 0]
    b1 = (dp[:, 0] * e2[:, 1] - dp[:, 1] * e2[:, 0]) / det
    b2 = (e1[:, 0] * dp[:, 1] - e1[:, 1] * dp[:, 0]) / det
    bary = np.stack([1.0 - b1 - b2, b1, b2], axis=1)
    tt = np.einsum("nc,nck->nk", bary, tang[t])
    nn = np.einsum("nc,nck->nk", bary, cn[t])
    ss = np.einsum("nc,nc->n", bary, signs[t])
    bb = np.where(ss >= 0, 1.0, -1.0)[:, None] * np.cross(nn, tt)
    out = {k: np.zeros((h, w, 3), np.float32) for k in ("t", "b", "n")}
    out["t"][rr, cc], out["b"][rr, cc], out["n"][rr, cc] = tt, bb, nn
    # Jacobian dP/d(pixel x, pixel y) per triangle: [e1; e2] J = [P1 - P0; P2 - P0].
    p = np.asarray(positions, np.float64)
    f_e = np.stack([xy[idx[:, 1]] - xy[idx[:, 0]], xy[idx[:, 2]] - xy[idx[:, 0]]], axis=1)
    f_p = np.stack([p[idx[:, 1]] - p[idx[:, 0]], p[idx[:, 2]] - p[idx[:, 0]]], axis=1)
    ok = np.abs(np.linalg.det(f_e)) > 1e-12
    jac = np.zeros((idx.shape[0], 2, 3))
    jac[ok] = np.linalg.solve(f_e[ok], f_p[ok])
    lx = np.linalg.norm(jac[:, 0], axis=1) * float(unit_um)
    ly = np.linalg.norm(jac[:, 1], axis=1) * float(unit_um)
    sx, sy = np.zeros((h, w), np.float32), np.zeros((h, w), np.float32)
    sx[rr, cc], sy[rr, cc] = lx[t], ly[t]
    pos = None
    if positions_out:
        pos = np.zeros((h, w, 3), np.float32)
        pos[rr, cc] = np.einsum("nc,nck->nk", bary, p[idx[t]])
    return TextureFrames(out["t"], out["b"], out["n"], ids, sx, sy, pos)


def world_to_tangent(world: np.ndarray, frames: TextureFrames) -> np.ndarray:
    """World-space normals to tangent space (SPEC frame) with the mesh's frames.

    Parameters
    ----------
    world : (H, W, 3) float
        Unit world-space normals (the mesh's object space, as baked).
    frames : TextureFrames of the same (H, W).

    Returns
    -------
    (H, W, 3) float32
        Unit tangent-space normals; (0, 0, 1) where no triangle covers the pixel.

    Notes
    -----
    The exact inverse of the shader's ``n_w = normalize(x T + y B + z N)`` with the pixel's
    unnormalized, interpolated T, B, N (what a MikkTSpace baker writes): solve the 3 x 3 system
    per pixel, then normalize. Where the frame is singular the dot products are used.
    """
    wv = np.asarray(world, np.float64)
    if wv.shape != frames.tangent.shape:
        raise ValueError(f"world must have shape {frames.tangent.shape}, got {wv.shape}")
    m = frames.mask
    mat = np.stack([frames.tangent[m], frames.bitangent[m], frames.normal[m]], axis=2).astype(
        np.float64
    )  # columns T, B, N
    det = np.linalg.det(mat)
    good = np.abs(det) > 1e-6
    sol = np.einsum("nkc,nk->nc", mat, wv[m])  # dot products (fallback)
    sol[good] = np.linalg.solve(mat[good], wv[m][good][..., None])[..., 0]
    out = np.zeros(wv.shape, np.float32)
    out[..., 2] = 1.0
    out[m] = _unit(sol)
    return out


def tangent_to_world(tangent: np.ndarray, frames: TextureFrames) -> np.ndarray:
    """Tangent-space normals (SPEC frame) to world space: ``normalize(x T + y B + z N)``.

    The pixel shader's transform (MikkTSpace); (0, 0, 0) where no triangle covers the pixel.
    """
    tv = np.asarray(tangent, np.float64)
    if tv.shape != frames.tangent.shape:
        raise ValueError(f"tangent must have shape {frames.tangent.shape}, got {tv.shape}")
    out = (
        tv[..., 0:1] * frames.tangent + tv[..., 1:2] * frames.bitangent + tv[..., 2:3] * frames.normal
    )
    out = _unit(out)
    out[~frames.mask] = 0.0
    return out.astype(np.float32)
