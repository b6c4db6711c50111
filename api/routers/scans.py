"""Face scans (a facial scan's mesostructure, SPEC section 6): upload, list, get.

A scan is uploaded as one multipart request: the displacement EXR (float, one channel, with its
pixel pitch), the region mask PNG (8-bit labels 0..6, SPEC section 3) of the same size, and
optionally the specular albedo EXR. Every file is read and checked before anything is stored.
"""

from __future__ import annotations

import shutil
import tempfile
from pathlib import Path
from typing import Annotated, Any

import numpy as np
from fastapi import APIRouter, File, Form, Query, Response, UploadFile
from sqlalchemy import select
from sqlalchemy.exc import IntegrityError

from api.deps import DB, IdPath, SettingsDep, StaffToken, Store
from api.pagination import Cursor, Limit, paginate
from api.problems import Problem, problems
from api.schemas import ScanOut, ScanPage, Text
from services.db.models import Artifact, FaceScan, Subject
from services.errors import ImageFileError
from services.imageio import read_image, read_mask_png
from services.regions import REGIONS

router = APIRouter(prefix="/scans", tags=["scans"])


def _save(upload: UploadFile, folder: Path, name: str) -> Path:
    path = folder / name
    with open(path, "wb") as out:
        shutil.copyfileobj(upload.file, out, 1 << 20)
    return path


def _refuse(field: str, upload: UploadFile, exc: ImageFileError) -> Problem:
    return Problem(
        422,
        f"{field} ({upload.filename or 'unnamed'}): {exc.problem}",
        errors=[{"field": field, "message": exc.problem}],
    )


@router.post(
    "",
    status_code=201,
    response_model=ScanOut,
    responses=problems(413, descriptions={413: "the request is above max_upload_bytes"}),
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
        Form(gt=0, le=100000, description="pixel pitch, where the EXR does not carry it"),
    ] = None,
) -> ScanOut:
    """Upload a facial scan: displacement, region mask and optional specular albedo."""
    tmp_root = settings.home / "tmp"
    tmp_root.mkdir(parents=True, exist_ok=True)
    folder = Path(tempfile.mkdtemp(prefix="scan-", dir=tmp_root))
    try:
        disp_path = _save(displacement, folder, "displacement.exr")
        mask_path = _save(mask, folder, "mask.png")
        try:
            disp = read_image(
                disp_path, kind="displacement", channels=1, require_pixel_size=pixel_size_um is None
            )
        except ImageFileError as exc:
            raise _refuse("displacement", displacement, exc) from None
        pitch = float(pixel_size_um or disp.pixel_size_um)
        h, w = disp.shape
        try:
            labels = read_mask_png(mask_path)
        except ImageFileError as exc:
            raise _refuse("mask", mask, exc) from None
        if labels.shape != (h, w):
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
        files: list[tuple[str, str, Path, str]] = [
            ("displacement", "displacement.exr", disp_path, "image/x-exr"),
            ("mask", "mask.png", mask_path, "image/png"),
        ]
        if specular_albedo is not None and (specular_albedo.filename or specular_albedo.size):
            spec_path = _save(specular_albedo, folder, "specular_albedo.exr")
            try:
                spec = read_image(spec_path, kind="specular_albedo", channels=(1, 3))
            except ImageFileError as exc:
                raise _refuse("specular_albedo", specular_albedo, exc) from None
            if spec.shape != (h, w):
                raise Problem(
                    422,
                    f"specular_albedo: is {spec.shape[1]}x{spec.shape[0]}, the displacement is "
                    f"{w}x{h}",
                    errors=[{"field": "specular_albedo", "message": "size differs"}],
                )
            files.append(("specular_albedo", "specular_albedo.exr", spec_path, "image/x-exr"))
        # Everything is valid: store the files, then the rows.
        if subject_id and db.get(Subject, subject_id) is None:
            try:
                with db.begin_nested():
                    db.add(Subject(id=subject_id))
            except IntegrityError:
                pass
        regions = [REGIONS[int(v) - 1] for v in present if v > 0]
        scan = FaceScan(
            name=name,
            subject_id=subject_id,
            pixel_size_um=pitch,
            width=w,
            height=h,
            maps={},
            meta={
                "regions": regions,
                "source_files": {
                    k: u.filename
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
        db.commit()
    finally:
        shutil.rmtree(folder, ignore_errors=True)
    response.headers["Location"] = f"/v1/scans/{scan.id}"
    return ScanOut.model_validate(scan)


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
