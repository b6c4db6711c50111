"""A face scan's row and artifacts from its three maps: the one way a ``FaceScan`` is made.

``POST /v1/scans`` (the maps uploaded as they are) and the ``scan_import`` job (the maps made
from a mesh and its normal map, ``services.scan_mesh.import_scan``) both end here:

- :func:`check_scan_maps`: the displacement EXR (one channel, with its pitch), the region mask
  PNG (8-bit labels 0..6, SPEC section 3) of the same size, and the optional specular albedo
  EXR, checked headers first (each image at most ``max_pixels``, the sizes equal, the pitch
  within the synthesis' plausible range), then pixels; a pitch given apart from the file is
  written into the displacement's ``microgeo:pixel_size_um``, where the synthesis reads it.
- :func:`store_face_scan`: the maps into the object store, then the ``FaceScan`` row and one
  ``Artifact`` row per file (the caller commits).

Refusals are :class:`ScanFileError` (an ``InvalidInput``) naming the field and the file; the
API answers them as a 422 problem, a job fails with them.
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import Session

from services.checks import check_pitch
from services.db.models import Artifact, FaceScan, Subject
from services.errors import ImageFileError, InvalidInput
from services.exr_tiles import image_info
from services.imageio import read_image, read_mask_png, write_exr
from services.regions import REGIONS
from services.storage import content_type

__all__ = [
    "CheckedScan",
    "ScanFileError",
    "check_header",
    "check_mask",
    "check_scan_maps",
    "check_scan_pitch",
    "file_refusal",
    "scan_pitch_range",
    "store_face_scan",
]

_OIIO_CLAIM = re.compile(r"claimed to be (\d+)\s*x\s*(\d+)")


class ScanFileError(InvalidInput):
    """A scan's file refused: ``field`` (the form field), ``detail`` (the whole sentence),
    ``message`` (the problem alone) and ``extra`` (e.g. the limit)."""

    def __init__(self, field: str, detail: str, message: str, **extra: Any) -> None:
        super().__init__(detail)
        self.field, self.detail, self.message, self.extra = field, detail, message, extra

    def error(self) -> dict[str, Any]:
        """The entry of a problem's ``errors`` list."""
        return {"field": self.field, "message": self.message, **self.extra}


def scan_pitch_range() -> tuple[float, float]:
    """The synthesis' plausible scan pitch, um/px (imported when first needed: it brings in
    the synthesis package, which the API does not need at start-up)."""
    from services.synthesis.face.inputs import SCAN_PITCH_RANGE_UM

    return SCAN_PITCH_RANGE_UM


def _too_large(field: str, filename: str, w: int, h: int, limit: int) -> ScanFileError:
    message = f"is {w} x {h} pixels, above the limit of {limit} pixels (max_scan_pixels)"
    return ScanFileError(field, f"{field} ({filename}): {message}", message, limit=limit)


def file_refusal(field: str, filename: str, exc: ImageFileError, limit: int) -> ScanFileError:
    """``exc`` (a file that cannot be read or is refused) as a refusal naming field and file."""
    # OpenImageIO's own guard (limits:imagesize_MB) words its refusal for the server's admin;
    # the user is told the image's size and this API's limit instead.
    claim = _OIIO_CLAIM.search(exc.problem)
    if claim:
        return _too_large(field, filename, int(claim.group(1)), int(claim.group(2)), limit)
    return ScanFileError(field, f"{field} ({filename}): {exc.problem}", exc.problem)


def check_header(field: str, filename: str, path: Path, *, max_pixels: int) -> dict[str, Any]:
    """The image's header (``image_info``), refused when unreadable or above ``max_pixels``."""
    try:
        info = image_info(path)
    except ImageFileError as exc:
        raise file_refusal(field, filename, exc, max_pixels) from None
    if info["width"] * info["height"] > max_pixels:
        raise _too_large(field, filename, info["width"], info["height"], max_pixels)
    return info


def _size_differs(field: str, w0: int, h0: int, w: int, h: int, message: str) -> ScanFileError:
    return ScanFileError(field, f"{field}: is {w0}x{h0}, the displacement is {w}x{h}", message)


def check_scan_pitch(value: float, field: str) -> float:
    """``value`` (um/px) within the synthesis' plausible range, else a refusal naming ``field``
    (``pixel_size_um`` for a form field, the file's field for its attribute)."""
    name = field if field in ("pixel_size_um", "unit_um") else "microgeo:pixel_size_um"
    try:
        return check_pitch(value, name, range_um=scan_pitch_range())
    except ValueError as exc:
        raise ScanFileError(field, f"{field}: {exc}", str(exc)) from None


def check_mask(path: Path, width: int, height: int, *, filename: str, max_pixels: int,
               field: str = "mask") -> list[str]:
    """A region mask's labels, checked: its size (``width`` x ``height``) and labels 0..6.

    Returns the regions present, in ``REGIONS`` order.
    """
    try:
        labels = read_mask_png(path, max_pixels=max_pixels)
    except ImageFileError as exc:
        raise file_refusal(field, filename, exc, max_pixels) from None
    if labels.shape != (height, width):  # the header said otherwise: a file that lies
        raise _size_differs(field, labels.shape[1], labels.shape[0], width, height,
                            "size differs from the displacement")
    present = np.unique(labels)
    if present.max() > len(REGIONS):
        raise ScanFileError(
            field, f"{field}: label {int(present.max())} is not a region (0..{len(REGIONS)})",
            "unknown label",
        )
    return [REGIONS[int(v) - 1] for v in present if v > 0]


@dataclass
class CheckedScan:
    """Maps that passed :func:`check_scan_maps`: their size, pitch, regions and files
    (``(map name, artifact name, path)``, the displacement carrying its pitch)."""

    width: int
    height: int
    pixel_size_um: float
    regions: list[str]
    files: list[tuple[str, str, Path]] = field(default_factory=list)


def check_scan_maps(
    displacement: Path,
    mask: Path,
    specular_albedo: Path | None = None,
    *,
    max_pixels: int,
    pixel_size_um: float | None = None,
    filenames: dict[str, str] | None = None,
) -> CheckedScan:
    """Check a scan's maps, every header before any pixel (module docstring).

    ``pixel_size_um`` replaces the displacement's own attribute (and is written into the file);
    ``filenames`` are the names the client gave, for the refusals.
    """
    names = {"displacement": "displacement.exr", "mask": "mask.png",
             "specular_albedo": "specular_albedo.exr", **(filenames or {})}
    # 1. Every header, before any pixel is decoded.
    disp_info = check_header("displacement", names["displacement"], displacement,
                             max_pixels=max_pixels)
    w, h = disp_info["width"], disp_info["height"]
    for fld, path in (("mask", mask), ("specular_albedo", specular_albedo)):
        if path is None:
            continue
        info = check_header(fld, names[fld], path, max_pixels=max_pixels)
        if (info["width"], info["height"]) != (w, h):
            raise _size_differs(fld, info["width"], info["height"], w, h,
                                "size differs from the displacement")
    if pixel_size_um is not None:
        pitch: float | None = check_scan_pitch(pixel_size_um, "pixel_size_um")
    elif disp_info["pixel_size_um"] is not None:
        pitch = check_scan_pitch(disp_info["pixel_size_um"], "displacement")
    else:
        pitch = None  # read_image then names what is missing
    # 2. The pixels.
    try:
        disp = read_image(displacement, kind="displacement", channels=1,
                          require_pixel_size=pitch is None, max_pixels=max_pixels)
    except ImageFileError as exc:
        raise file_refusal("displacement", names["displacement"], exc, max_pixels) from None
    regions = check_mask(mask, w, h, filename=names["mask"], max_pixels=max_pixels)
    files: list[tuple[str, str, Path]] = [
        ("displacement", "displacement.exr", displacement),
        ("mask", "mask.png", mask),
    ]
    if specular_albedo is not None:
        try:
            spec = read_image(specular_albedo, kind="specular_albedo", channels=(1, 3),
                              max_pixels=max_pixels)
        except ImageFileError as exc:
            raise file_refusal("specular_albedo", names["specular_albedo"], exc,
                               max_pixels) from None
        if spec.shape != (h, w):
            raise _size_differs("specular_albedo", spec.shape[1], spec.shape[0], w, h,
                                "size differs")
        del spec
        files.append(("specular_albedo", "specular_albedo.exr", specular_albedo))
    if pitch is None:  # read_image required the attribute, so it is there
        pitch = check_scan_pitch(disp.pixel_size_um, "displacement")
    if disp.pixel_size_um != pitch:
        # The given pitch goes into the file, where the synthesis reads it.
        write_exr(displacement, disp.pixels, kind="displacement", pixel_size_um=pitch,
                  units=disp.units or "um", source=disp.source)
    return CheckedScan(width=w, height=h, pixel_size_um=float(pitch), regions=regions,
                       files=files)


def store_face_scan(
    db: Session,
    store,
    checked: CheckedScan,
    *,
    owner_token_id: str | None,
    name: str,
    subject_id: str | None,
    meta: dict[str, Any] | None = None,
    extra_files: tuple[tuple[str, str, Path], ...] = (),
    scan_id: str | None = None,
) -> FaceScan:
    """Store checked maps and add their ``FaceScan`` and ``Artifact`` rows (not committed).

    ``checked.files`` become the scan's ``maps`` ({map name: artifact id}); ``extra_files``
    (``(kind, artifact name, path)``: a mesh, a source map, a report) are artifacts of the scan
    too, named in ``meta["files"]``. ``scan_id`` fixes the row's id (a job's, so that a retried
    job finds the scan it made). The subject is created when new.
    """
    if subject_id and db.get(Subject, subject_id) is None:
        try:
            with db.begin_nested():
                db.add(Subject(id=subject_id))
        except IntegrityError:
            pass
    scan = FaceScan(
        owner_token_id=owner_token_id,
        name=name,
        subject_id=subject_id,
        pixel_size_um=checked.pixel_size_um,
        width=checked.width,
        height=checked.height,
        maps={},
        meta={"regions": checked.regions, **(meta or {})},
    )
    if scan_id is not None:
        scan.id = scan_id
    db.add(scan)
    db.flush()

    def _artifact(kind: str, fname: str, path: Path) -> str:
        key, size = store.put_file(path)
        art = Artifact(name=fname, kind=kind, key=key, size=size,
                       content_type=content_type(fname), scan_id=scan.id,
                       meta={"pixel_size_um": checked.pixel_size_um})
        db.add(art)
        db.flush()
        return art.id

    scan.maps = {kind: _artifact(kind, fname, path) for kind, fname, path in checked.files}
    if extra_files:
        scan.meta = {**scan.meta,
                     "files": {fname: _artifact(kind, fname, path)
                               for kind, fname, path in extra_files}}
    return scan
