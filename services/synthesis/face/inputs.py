"""Checked inputs of a face synthesis: the scan, the region mask, one exemplar per region.

``validate_inputs`` checks every input before any work (SPEC section 3 region labels: 1
forehead, 2 temples, 3 nose, 4 cheeks, 5 chin, 6 upper eyelids, from the forehead exemplar
unless one is given) and raises ``InvalidInput`` naming the bad one; ``resolve_exemplar``
finds an exemplar's maps and reads its header (``ExemplarSource``).
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from services.checks import check_pitch
from services.errors import ImageFileError, InvalidInput
from services.exr_tiles import image_info
from services.imageio import read_image, read_map, read_mask_png
from services.regions import EXEMPLAR_FALLBACK, LABEL_REGIONS, region_name
from services.synthesis.params import SynthesisParams
from services.synthesis.texels import validate_aspect

__all__ = [
    "EXEMPLAR_PITCH_RANGE_UM",
    "SCAN_PITCH_RANGE_UM",
    "ExemplarSource",
    "FaceInputs",
    "resolve_exemplar",
    "validate_inputs",
]

# Plausible pitches: a facial scan's texture (um/px) and a measured skin patch.
SCAN_PITCH_RANGE_UM = (5.0, 2000.0)
EXEMPLAR_PITCH_RANGE_UM = (0.5, 100.0)


@dataclass
class ExemplarSource:
    """An exemplar on disk: a folder (``displacement.exr`` + optional ``specular_albedo.exr``,
    not taken when its ``microgeo:units`` is ``camera``) or a displacement EXR."""

    path: Path
    displacement: Path
    specular_albedo: Path | None
    pitch_um: float
    shape: tuple[int, int]

    def load(self) -> tuple[np.ndarray, np.ndarray | None]:
        disp = read_map(self.displacement, "displacement").pixels
        alb = None
        if self.specular_albedo is not None:
            img = read_image(self.specular_albedo, kind="specular_albedo", channels=(1, 3))
            alb = img.pixels
            if alb.shape[:2] != disp.shape:
                raise ImageFileError(
                    self.specular_albedo,
                    f"is {alb.shape[1]}x{alb.shape[0]}, the displacement {disp.shape[1]}x{disp.shape[0]}",
                )
        return disp, alb


def resolve_exemplar(path: str | os.PathLike) -> ExemplarSource:
    """Find an exemplar's maps and read its header (size, pitch); raises ``InvalidInput``.

    The paths are made absolute: the plan records them and later stages read them from the
    plan's work folder, not from the caller's current folder.
    """
    p = Path(path).absolute()
    if p.is_dir():
        disp = p / "displacement.exr"
        if not disp.exists():
            raise InvalidInput(f"exemplar folder {p} has no displacement.exr")
        alb = p / "specular_albedo.exr"
        # an albedo in camera values (a session without a radiometric calibration) is not
        # borrowed as reflectance (docs/measurement.md section 3.5)
        alb = alb if alb.exists() and image_info(alb).get("units") != "camera" else None
    elif p.exists():
        disp, alb = p, None
    else:
        raise InvalidInput(f"exemplar {p}: no such file or folder")
    try:
        info = image_info(disp)
    except ImageFileError:
        raise
    except Exception as exc:
        raise ImageFileError(disp, f"not readable ({exc})") from exc
    if info["kind"] not in (None, "displacement", "image"):
        raise ImageFileError(disp, f"is a {info['kind']} map, expected displacement")
    pitch = info["pixel_size_um"]
    if pitch is None:
        raise ImageFileError(
            disp, "has no microgeo:pixel_size_um (the exemplar's pixel pitch is missing)"
        )
    try:
        pitch = check_pitch(pitch, "exemplar pitch", range_um=EXEMPLAR_PITCH_RANGE_UM)
    except ValueError as exc:
        raise ImageFileError(disp, str(exc)) from None
    return ExemplarSource(p, disp, alb, pitch, (info["height"], info["width"]))


def _too_small(src: ExemplarSource, plan) -> tuple[int, int, float, int] | None:
    """The first pyramid level (coarsest first) at which the exemplar is smaller than twice
    the level's window plus two pixels: (width, height, pitch, window); None if none."""
    for p, n in zip(plan.pitches_um, plan.windows, strict=True):
        f = src.pitch_um / p
        hh, ww = int(src.shape[0] * f), int(src.shape[1] * f)
        if min(hh, ww) < 2 * n + 2:
            return ww, hh, p, n
    return None


@dataclass
class FaceInputs:
    """Checked inputs of a face synthesis (``validate_inputs``)."""

    meso: np.ndarray  # (H, W) float32 um
    meso_pitch_um: float
    mask: np.ndarray  # (H, W) uint8 labels
    exemplars: dict[str, ExemplarSource]  # region name -> source
    labels: dict[int, str]  # label present -> exemplar (region name) used
    params: SynthesisParams
    specular_albedo: np.ndarray | None = None  # the scan's, at its resolution (outside regions)
    meso_source: str | None = None
    extra: dict[str, Any] = field(default_factory=dict)
    # exemplar (region name) -> the texels' aspect its regions are synthesized at (texels.py)
    texel_aspect: dict[str, float] = field(default_factory=dict)

    @property
    def out_shape(self) -> tuple[int, int]:
        s = self.params.scale
        return round(self.meso.shape[0] * s), round(self.meso.shape[1] * s)

    @property
    def out_pitch_um(self) -> float:
        return self.meso_pitch_um / self.params.scale


def _load_meso(meso, meso_pitch_um):
    source = None
    if isinstance(meso, (str, os.PathLike)):
        img = read_map(meso, "displacement", finite=False)
        arr, pitch, source = img.pixels, img.pixel_size_um, str(meso)
        if meso_pitch_um is not None:
            pitch = float(meso_pitch_um)
    else:
        arr = np.asarray(meso)
        pitch = meso_pitch_um
    if arr.ndim != 2:
        raise InvalidInput(
            f"the scan must be a one-channel (H, W) displacement, got shape {arr.shape}"
        )
    if pitch is None:
        raise InvalidInput(
            "the scan's pixel pitch is missing (microgeo:pixel_size_um or --meso-pitch)"
        )
    try:
        pitch = check_pitch(pitch, "scan pitch", range_um=SCAN_PITCH_RANGE_UM)
    except ValueError as exc:
        raise InvalidInput(str(exc)) from None
    bad = int(np.count_nonzero(~np.isfinite(arr)))
    if bad:
        raise InvalidInput(f"the scan contains {bad} NaN or Inf values")
    return np.ascontiguousarray(arr, dtype=np.float32), float(pitch), source


def _load_mask(mask):
    if isinstance(mask, (str, os.PathLike)):
        p = Path(mask)
        if not p.exists():
            raise InvalidInput(f"mask {p}: no such file")
        arr = read_mask_png(p)
    else:
        arr = np.asarray(mask)
        if arr.dtype.kind == "f" and (
            not np.all(np.isfinite(arr)) or np.any(arr != np.round(arr))
        ):
            raise InvalidInput("the region mask must hold integer labels")
        arr = arr.astype(np.int64)
    if arr.ndim != 2:
        raise InvalidInput(f"the region mask must be a 2-D label image, got shape {arr.shape}")
    return arr


def validate_inputs(
    meso,
    mask,
    exemplars: dict[str, Any],
    *,
    meso_pitch_um: float | None = None,
    params: SynthesisParams | None = None,
    specular_albedo=None,
    extra: dict[str, Any] | None = None,
    texel_aspect: dict[str, Any] | None = None,
) -> FaceInputs:
    """Check every input of a face synthesis before any work; raise ``InvalidInput`` naming it.

    Parameters
    ----------
    meso : the scan's displacement: an EXR path (its ``microgeo:pixel_size_um`` is the pitch)
        or an (H, W) array with ``meso_pitch_um``.
    mask : region labels (SPEC section 3): an 8-bit PNG path or an (H, W) array, the scan's size.
    exemplars : region name -> exemplar folder or displacement EXR (or ``ExemplarSource``).
    params : synthesis parameters (checked against the exemplars: each must be larger than the
        window of every level at that level's pitch).
    specular_albedo : the scan's specular albedo (array at the scan's size, or a path), used
        outside the regions.
    texel_aspect : region name -> the surface length of a texel step along x over that along y
        in that region (``services.synthesis.texels``; e.g. ``scan_mesh.region_texel_aspect``):
        its exemplar is resampled to those texels; a region that borrows another's exemplar
        (the upper eyelids the forehead's) with an aspect of its own gets that exemplar prepared
        again for its texels, under its own name. None or a region left out: square texels.

    Returns
    -------
    ``FaceInputs`` with the scan and mask loaded.

    Raises
    ------
    InvalidInput
        NaN in the scan, a missing or implausible pitch, mask and scan sizes that disagree,
        unknown labels or region names, a masked region without an exemplar, an exemplar
        smaller than a window, unreadable files.
    """
    params = params or SynthesisParams()
    arr, pitch, source = _load_meso(meso, meso_pitch_um)
    m = _load_mask(mask)
    if m.shape != arr.shape:
        raise InvalidInput(
            f"mask is {m.shape[1]}x{m.shape[0]} but the scan is {arr.shape[1]}x{arr.shape[0]}"
        )
    labels = {int(v) for v in np.unique(m)} - {0}
    unknown = sorted(v for v in labels if v not in LABEL_REGIONS)
    if unknown:
        raise InvalidInput(f"mask has unknown labels {unknown} (expected 0..6, SPEC section 3)")
    if not labels:
        raise InvalidInput("the region mask selects no region (all zero)")
    srcs: dict[str, ExemplarSource] = {}
    for name, path in exemplars.items():
        key = region_name(name)
        if key in srcs:
            raise InvalidInput(f"two exemplars for region {key}")
        srcs[key] = path if isinstance(path, ExemplarSource) else resolve_exemplar(path)
    used: dict[int, str] = {}
    for lab in sorted(labels):
        name = LABEL_REGIONS[lab]
        if name in srcs:
            used[lab] = name
        elif EXEMPLAR_FALLBACK.get(name) in srcs:
            used[lab] = EXEMPLAR_FALLBACK[name]
        else:
            raise InvalidInput(
                f"the mask has region {lab} ({name}) but no exemplar was given for it"
            )
    plan = params.plan(pitch)
    for name in sorted(set(used.values())):
        src = srcs[name]
        small = _too_small(src, plan)
        if small:
            ww, hh, p, n = small
            fit = next((k for k in range(plan.n_levels - 1, 0, -1)
                        if not _too_small(src, replace(params, levels=k).plan(pitch))), None)
            advice = (f"at most {fit} pyramid levels fit it (levels={fit}), or give a larger exemplar"
                      if fit else "give a larger exemplar")
            raise InvalidInput(
                f"exemplar for {name} ({src.shape[1]}x{src.shape[0]} px at {src.pitch_um} um) is "
                f"{ww}x{hh} px at {p:g} um/px: smaller than twice its {n}x{n} window; {advice}"
            )
        disp, _ = src.load()
        bad = int(np.count_nonzero(~np.isfinite(disp)))
        if bad:
            raise InvalidInput(f"exemplar for {name} contains {bad} NaN or Inf values")
    spec = None
    if specular_albedo is not None:
        if isinstance(specular_albedo, (str, os.PathLike)):
            spec = read_image(specular_albedo, channels=(1, 3)).pixels
        else:
            spec = np.asarray(specular_albedo, dtype=np.float32)
        if spec.shape[:2] != arr.shape:
            raise InvalidInput(
                f"the scan's specular albedo is {spec.shape[:2]}, the scan {arr.shape}"
            )
    given: dict[str, float] = {}
    for name, value in (texel_aspect or {}).items():
        key = region_name(name)
        try:
            given[key] = validate_aspect(value, f"texel_aspect.{key}")
        except ValueError as exc:
            raise InvalidInput(str(exc)) from None
    # A region that borrows another's exemplar (the upper eyelids the forehead's) but has texels
    # of its own shape gets that exemplar prepared a second time, under its own name.
    for lab, ex_name in list(used.items()):
        region = LABEL_REGIONS[lab]
        if region != ex_name and given.get(region, 1.0) != given.get(ex_name, 1.0):
            srcs[region] = srcs[ex_name]
            used[lab] = region
    aspects = {k: a for k, a in given.items() if k in set(used.values()) and a != 1.0}
    return FaceInputs(
        arr, pitch, m.astype(np.uint8), srcs, used, params, spec, source, dict(extra or {}),
        aspects,
    )
