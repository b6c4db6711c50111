"""The final maps of one output box, composed from the blended tile results (SPEC section 6).

``Composer`` gives, for a box of the output: the scan's low band (its low-pass at the cut-off,
resampled to the output pitch in global coordinates) plus each region's synthesized band,
feathered by the components' weights (from a distance transform of the mask) and scaled by
each region's variance-matching gain; outside the regions the scan upsampled (bicubic); the
specular albedo borrowed from the exemplars through the source map (the scan's own, or the
exemplars' mean albedo, outside); and the source map in the exemplars' own pixels.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from services.bands import gaussian_lowpass, sigma_for_cutoff
from services.resampling import resample
from services.synthesis import tiles as _tiles
from services.synthesis.target import b_crop_box
from services.synthesis.texels import exemplar_pixels

__all__ = ["Composer"]


class Composer:
    """Builds the final maps of one output box from the blended tile results."""

    def __init__(self, work: Path, plan: dict, pyr_info: dict):
        self.plan = plan
        self.meso = np.load(work / "meso.npy", mmap_mode="r")
        self.spec = (
            np.load(work / "scan_specular.npy", mmap_mode="r")
            if plan["has_scan_specular"]
            else None
        )
        self.scale = plan["params"]["scale"]
        self.pb = plan["meso_pitch_um"]
        self.po = plan["out_pitch_um"]
        self.cut = plan["cutoff_um"]
        self.comps = plan["components"]
        self.weights = {c["index"]: np.load(work / f"weight_{c['index']}.npy") for c in self.comps}
        means = [
            e["mean_albedo"] for e in plan["exemplars"].values() if e["mean_albedo"] is not None
        ]
        self.outside_albedo = float(np.mean(means)) if means else 1.0
        self.albedo_channels = 1
        self.ex_pitch = {name: e["pitch_um"] for name, e in plan["exemplars"].items()}
        # exemplars resampled to the region's texels (texels.py): their shapes, for the map back
        self.ex_texels = {name: (e.get("texel_aspect", 1.0), tuple(e["shape"]),
                                 tuple(e.get("texel_shape") or e["shape"]))
                          for name, e in plan["exemplars"].items()}
        self.sigma = sigma_for_cutoff(self.cut, self.pb)
        self.preview_factor = max(1, math.ceil(max(plan["out_shape"]) / 2048))
        self.gains = {c["index"]: 1.0 for c in self.comps}

    def scan_bands(self, box):
        _y0, _y1, _x0, _x1 = box
        bshape = self.meso.shape
        cb = b_crop_box(box, self.po, self.pb, bshape, self.cut, extra=2)
        crop = np.asarray(self.meso[cb[0] : cb[1], cb[2] : cb[3]], dtype=np.float32)
        low = gaussian_lowpass(crop, self.sigma)
        kw = {
            "src_pitch": self.pb,
            "dst_pitch": self.po,
            "dst_box": box,
            "src_origin": (cb[0], cb[2]),
            "src_shape": bshape,
        }
        return resample(low, **kw), resample(crop, **kw)

    def outside_spec(self, box):
        h, w = box[1] - box[0], box[3] - box[2]
        if self.spec is None:
            return np.full((h, w), self.outside_albedo, np.float32)
        bshape = self.meso.shape
        cb = b_crop_box(box, self.po, self.pb, bshape, self.cut, extra=2)
        chans = self.spec[cb[0] : cb[1], cb[2] : cb[3]]
        kw = {
            "src_pitch": self.pb,
            "dst_pitch": self.po,
            "dst_box": box,
            "src_origin": (cb[0], cb[2]),
            "src_shape": bshape,
        }
        if chans.ndim == 2:
            return resample(np.asarray(chans), **kw)
        return np.mean(
            [resample(np.asarray(chans[..., k]), **kw) for k in range(chans.shape[2])], axis=0
        )

    def __call__(self, box, groups):
        h, w = box[1] - box[0], box[3] - box[2]
        low, up = self.scan_bands(box)
        disp = low.copy()
        spec = np.zeros((h, w), np.float32)
        wsum = np.zeros((h, w), np.float32)
        wmax = np.zeros((h, w), np.float32)
        src = np.full((h, w, 2), -1.0, np.float32)
        parts = []
        for g in groups:
            c = self.comps[int(g["group"])]
            wgt = (
                _tiles.weight_up(self.weights[c["index"]], c["b_box"], box, self.scale)
                * g["covered"]
            )
            parts.append((c, g, wgt))
            wsum += wgt
        norm = np.where(wsum > 1.0, wsum, 1.0)
        for c, g, wgt in parts:
            wgt = wgt / norm
            disp += (wgt * np.float32(self.gains[c["index"]])) * g["band"]
            if "albedo" in g:
                a = g["albedo"] if g["albedo"].ndim == 2 else g["albedo"].mean(axis=2)
                spec += wgt * a
            else:
                spec += wgt * self.outside_albedo
            better = wgt > wmax
            wmax = np.where(better, wgt, wmax)
            f = self.po / self.ex_pitch[c["exemplar"]]
            native = ((g["coords"].astype(np.float32) + 0.5) * f - 0.5)[..., ::-1]  # (x, y)
            aspect, shape, tshape = self.ex_texels[c["exemplar"]]
            native = exemplar_pixels(native, aspect, shape, tshape)
            src = np.where(better[..., None], native, src)
        w0 = np.clip(1.0 - np.minimum(wsum, 1.0), 0.0, 1.0)
        disp += w0 * (up - low)
        spec += w0 * self.outside_spec(box)
        src = np.where((w0 >= wmax)[..., None], -1.0, src)
        return {"displacement": disp, "specular_albedo": spec, "source_map": src}
