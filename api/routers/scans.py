"""Face scans (a facial scan's mesostructure, SPEC section 6): upload, list, get.

A scan is uploaded as one multipart request: the displacement EXR (float, one channel, with its
pixel pitch), the region mask PNG (8-bit labels 0..6, SPEC section 3) of the same size, and
optionally the specular albedo EXR. Every file is checked before anything is stored: first
every header (each image at most ``max_scan_pixels``, the sizes equal, the pitch within the
synthesis' plausible range ``SCAN_PITCH_RANGE_UM``), and only then are pixels decoded (the mask
as uint8), so that a small file claiming a huge image costs no memory. A pitch given as a form
field is written into the stored displacement's ``microgeo:pixel_size_um``, where the
synthesis reads it.
"""

from __future__ import annotations

import inspect
import re
import shutil
import tempfile
from pathlib import Path
from typing import Annotated, Any

import numpy as np
from fastapi import APIRouter, File, Form, Query, Response, UploadFile
from sqlalchemy import select
from sqlalchemy.exc import IntegrityError

from api.deletion import commit_and_remove, may_delete, refuse_in_use
from api.deps import DB, IdPath, SettingsDep, StaffToken, Store
from api.idempotency import Idempotency, IdempotencyKeyHeader
from api.pagination import Cursor, Limit, paginate
from api.problems import Problem, problems
from api.routing import StrictJsonRoute
from api.schemas import ScanOut, ScanPage, Text
from services.checks import check_pitch
from services.db.models import Artifact, FaceScan, Subject
from services.errors import ImageFileError
from services.exr_tiles import image_info
from services.files import sha256_file
from services.imageio import read_image, read_mask_png, write_exr
from services.regions import REGIONS
from services.settings import Settings

router = APIRouter(prefix="/scans", tags=["scans"], route_class=StrictJsonRoute)

# At most the three files and a few fields, where this FastAPI can say so (0.12x and later).
_FORM_LIMITS: dict[str, Any] = (
    {"form_limits": {"max_files": 3, "max_fields": 8}}
    if "form_limits" in inspect.signature(APIRouter.post).parameters
    else {}
)
_OIIO_CLAIM = re.compile(r"claimed to be (\d+)\s*x\s*(\d+)")


def scan_pitch_range() -> tuple[float, float]:
    """The synthesis' plausible scan pitch, um/px (imported when first needed: it brings in
    the synthesis package, which the API does not need at start-up)."""
    from services.synthesis.face.inputs import SCAN_PITCH_RANGE_UM

    return SCAN_PITCH_RANGE_UM


def _save(upload: UploadFile, folder: Path, name: str) -> Path:
    path = folder / name
    with open(path, "wb") as out:
        shutil.copyfileobj(upload.file, out, 1 << 20)
    return path


def _name(upload: UploadFile) -> str:
    """The client's file name, for messages and the scan's metadata: printable, short."""
    text = "".join(c for c in (upload.filename or "") if c.isprintable())[:200]
    return text or "unnamed"


def _too_large(field: str, upload: UploadFile, w: int, h: int, limit: int) -> Problem:
    message = f"is {w} x {h} pixels, above the limit of {limit} pixels (max_scan_pixels)"
    return Problem(
        422,
        f"{field} ({_name(upload)}): {message}",
        errors=[{"field": field, "message": message, "limit": limit}],
    )


def _refuse(field: str, upload: UploadFile, exc: ImageFileError, limit: int) -> Problem:
    # OpenImageIO's own guard (limits:imagesize_MB) words its refusal for the server's admin;
    # the user is told the image's size and this API's limit instead.
    claim = _OIIO_CLAIM.search(exc.problem)
    if claim:
        return _too_large(field, upload, int(claim.group(1)), int(claim.group(2)), limit)
    return Problem(
        422,
        f"{field} ({_name(upload)}): {exc.problem}",
        errors=[{"field": field, "message": exc.problem}],
    )


def _header(field: str, upload: UploadFile, path: Path, settings: Settings) -> dict[str, Any]:
    """The image's header, refused (422) when it cannot be read or is above max_scan_pixels."""
    limit = settings.max_scan_pixels
    try:
        info = image_info(path)
    except ImageFileError as exc:
        raise _refuse(field, upload, exc, limit) from None
    if info["width"] * info["height"] > limit:
        raise _too_large(field, upload, info["width"], info["height"], limit)
    return info


def _same_size(field: str, info: dict[str, Any], w: int, h: int) -> None:
    if (info["width"], info["height"]) != (w, h):
        raise Problem(
            422,
            f"{field}: is {info['width']}x{info['height']}, the displacement is {w}x{h}",
            errors=[{"field": field, "message": "size differs from the displacement"}],
        )


def _pitch(form_value: float | None, exr_value: float | None) -> float | None:
    """The scan's pitch (the form field over the EXR attribute), checked against the
    synthesis' range; None when neither gives one (read_image then names what is missing)."""
    value, field = (
        (form_value, "pixel_size_um") if form_value is not None else (exr_value, "displacement")
    )
    if value is None:
        return None
    name = "pixel_size_um" if field == "pixel_size_um" else "microgeo:pixel_size_um"
    try:
        return check_pitch(value, name, range_um=scan_pitch_range())
    except ValueError as exc:
        raise Problem(
            422, f"{field}: {exc}", errors=[{"field": field, "message": str(exc)}]
        ) from None


@router.post(
    "",
    status_code=201,
    response_model=ScanOut,
    responses=problems(
        409,
        413,
        429,
        descriptions={
            409: "the Idempotency-Key was used with another request, or is in progress",
            413: "the request is above max_scan_bytes",
            429: "this token already sends max_large_bodies_per_token large bodies",
        },
    ),
    **_FORM_LIMITS,
)
def create_scan(
    db: DB,
    token: StaffToken,
    settings: SettingsDep,
    store: Store,
    response: Response,
    displacement: Annotated[
        UploadFile, File(description="mesostructure displacement EXR (um, one channel)")
    ],
    mask: Annotated[UploadFile, File(description="region mask PNG: 8-bit labels 0..6")],
    name: Annotated[Text, Form(min_length=1, max_length=200)],
    specular_albedo: Annotated[
        UploadFile | None, File(description="specular albedo EXR (optional)")
    ] = None,
    subject_id: Annotated[Text | None, Form(min_length=1, max_length=100)] = None,
    pixel_size_um: Annotated[
        float | None,
        Form(
            gt=0,
            le=100000,
            description="pixel pitch in um, where the EXR does not carry it (or to replace "
            "it); within the synthesis' plausible range for a scan (SCAN_PITCH_RANGE_UM)",
        ),
    ] = None,
    idempotency_key: IdempotencyKeyHeader = None,
) -> ScanOut:
    """Upload a facial scan: displacement, region mask and optional specular albedo."""
    tmp_root = settings.home / "tmp"
    tmp_root.mkdir(parents=True, exist_ok=True)
    folder = Path(tempfile.mkdtemp(prefix="scan-", dir=tmp_root))
    idem = None
    try:
        has_spec = specular_albedo is not None and bool(
            specular_albedo.filename or specular_albedo.size
        )
        disp_path = _save(displacement, folder, "displacement.exr")
        mask_path = _save(mask, folder, "mask.png")
        spec_path = _save(specular_albedo, folder, "specular_albedo.exr") if has_spec else None
        content = {
            "name": name,
            "subject_id": subject_id,
            "pixel_size_um": pixel_size_um,
            "files": {
                k: sha256_file(p)
                for k, p in (("displacement", disp_path), ("mask", mask_path),
                             ("specular_albedo", spec_path))
                if p is not None
            },
        }
        idem = Idempotency(db, token, "create_scan", idempotency_key, content)
        if (replay := idem.begin()) is not None:
            scan = db.get(FaceScan, replay[1])
            if scan is None:
                raise Problem(409, f"the scan this Idempotency-Key made ({replay[1]}) no "
                              "longer exists")
            response.status_code = replay[0]
            response.headers["Idempotent-Replayed"] = "true"
            idem = None
        else:
            scan = _store_scan(
                db, settings, store, idem, token, displacement, mask, specular_albedo, name,
                subject_id, pixel_size_um, disp_path, mask_path, spec_path,
            )
    except BaseException:
        if idem is not None:
            idem.abort()
        raise
    finally:
        shutil.rmtree(folder, ignore_errors=True)
    response.headers["Location"] = f"/v1/scans/{scan.id}"
    return ScanOut.model_validate(scan)


def _store_scan(
    db, settings: Settings, store, idem: Idempotency, token, displacement: UploadFile,
    mask: UploadFile, specular_albedo: UploadFile | None, name: str, subject_id: str | None,
    pixel_size_um: float | None, disp_path: Path, mask_path: Path, spec_path: Path | None,
) -> FaceScan:
    """Check every file (headers first, then pixels), then store the files and the rows."""
    limit = settings.max_scan_pixels
    # 1. Every header, before any pixel is decoded.
    disp_info = _header("displacement", displacement, disp_path, settings)
    w, h = disp_info["width"], disp_info["height"]
    _same_size("mask", _header("mask", mask, mask_path, settings), w, h)
    if spec_path is not None:
        _same_size(
            "specular_albedo",
            _header("specular_albedo", specular_albedo, spec_path, settings),
            w,
            h,
        )
    pitch = _pitch(pixel_size_um, disp_info["pixel_size_um"])
    # 2. The pixels.
    try:
        disp = read_image(
            disp_path,
            kind="displacement",
            channels=1,
            require_pixel_size=pitch is None,
            max_pixels=limit,
        )
    except ImageFileError as exc:
        raise _refuse("displacement", displacement, exc, limit) from None
    try:
        labels = read_mask_png(mask_path, max_pixels=limit)
    except ImageFileError as exc:
        raise _refuse("mask", mask, exc, limit) from None
    if labels.shape != (h, w):  # the header said otherwise: a file that lies
        raise Problem(
            422,
            f"mask: is {labels.shape[1]}x{labels.shape[0]}, the displacement is {w}x{h}",
            errors=[{"field": "mask", "message": "size differs from the displacement"}],
        )
    present = np.unique(labels)
    if present.max() > len(REGIONS):
        raise Problem(
            422,
            f"mask: label {int(present.max())} is not a region (0..{len(REGIONS)})",
            errors=[{"field": "mask", "message": "unknown label"}],
        )
    del labels
    files: list[tuple[str, str, Path, str]] = [
        ("displacement", "displacement.exr", disp_path, "image/x-exr"),
        ("mask", "mask.png", mask_path, "image/png"),
    ]
    if spec_path is not None:
        try:
            spec = read_image(
                spec_path, kind="specular_albedo", channels=(1, 3), max_pixels=limit
            )
        except ImageFileError as exc:
            raise _refuse("specular_albedo", specular_albedo, exc, limit) from None
        if spec.shape != (h, w):
            raise Problem(
                422,
                f"specular_albedo: is {spec.shape[1]}x{spec.shape[0]}, the displacement is "
                f"{w}x{h}",
                errors=[{"field": "specular_albedo", "message": "size differs"}],
            )
        del spec
        files.append(("specular_albedo", "specular_albedo.exr", spec_path, "image/x-exr"))
    if pitch is None:  # read_image required the attribute, so it is there
        pitch = _pitch(None, disp.pixel_size_um)
    if disp.pixel_size_um != pitch:
        # The form's pitch goes into the file, where the synthesis reads it.
        write_exr(
            disp_path,
            disp.pixels,
            kind="displacement",
            pixel_size_um=pitch,
            units=disp.units or "um",
            source=disp.source,
        )
    del disp
    # Everything is valid: store the files, then the rows.
    if subject_id and db.get(Subject, subject_id) is None:
        try:
            with db.begin_nested():
                db.add(Subject(id=subject_id))
        except IntegrityError:
            pass
    regions = [REGIONS[int(v) - 1] for v in present if v > 0]
    scan = FaceScan(
        owner_token_id=token.id,
        name=name,
        subject_id=subject_id,
        pixel_size_um=pitch,
        width=w,
        height=h,
        maps={},
        meta={
            "regions": regions,
            "source_files": {
                k: _name(u)
                for k, u in (("displacement", displacement), ("mask", mask))
                if u.filename
            },
        },
    )
    db.add(scan)
    db.flush()
    maps: dict[str, Any] = {}
    for kind, fname, path, ctype in files:
        key, size = store.put_file(path)
        art = Artifact(
            name=fname,
            kind=kind,
            key=key,
            size=size,
            content_type=ctype,
            scan_id=scan.id,
            meta={"pixel_size_um": pitch},
        )
        db.add(art)
        db.flush()
        maps[kind] = art.id
    scan.maps = maps
    idem.finish(201, scan.id)
    db.commit()
    return scan


@router.get("", response_model=ScanPage, responses=problems(400))
def list_scans(
    db: DB,
    token: StaffToken,
    subject: Annotated[str | None, Query(max_length=100)] = None,
    limit: Limit = 50,
    cursor: Cursor = None,
) -> ScanPage:
    """Face scans, newest first."""
    stmt = select(FaceScan)
    if subject:
        stmt = stmt.where(FaceScan.subject_id == subject)
    rows, next_cursor = paginate(db, stmt, FaceScan, limit=limit, cursor=cursor)
    return ScanPage(items=[ScanOut.model_validate(r) for r in rows], next_cursor=next_cursor)


@router.get("/{scan_id}", response_model=ScanOut, responses=problems(404))
def get_scan(scan_id: IdPath, db: DB, token: StaffToken) -> ScanOut:
    scan = db.get(FaceScan, scan_id)
    if scan is None:
        raise Problem(404, f"no scan {scan_id}")
    return ScanOut.model_validate(scan)


@router.delete("/{scan_id}", status_code=204, responses=problems(403, 404, 409))
def delete_scan(scan_id: IdPath, db: DB, token: StaffToken, store: Store) -> Response:
    """Delete a scan and its maps (an admin, or the token that uploaded it); 409 while a
    queued or running job reads it."""
    from services import retention

    scan = db.get(FaceScan, scan_id)
    if scan is None:
        raise Problem(404, f"no scan {scan_id}")
    may_delete(token, scan.owner_token_id, f"scan {scan_id}")
    refuse_in_use(retention.users_of(db, scan_id=scan.id), f"scan {scan_id}")
    commit_and_remove(db, store, retention.delete_scan(db, scan))
    return Response(status_code=204)
