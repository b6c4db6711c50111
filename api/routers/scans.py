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
import shutil
import tempfile
from pathlib import Path
from typing import Annotated, Any, Literal

from fastapi import APIRouter, File, Form, Query, Response, UploadFile
from sqlalchemy import select

from api.deletion import commit_and_remove, may_delete, refuse_in_use
from api.deps import DB, Enqueue, IdPath, SettingsDep, StaffToken, Store
from api.idempotency import Idempotency, IdempotencyKeyHeader
from api.job_views import job_out, send_or_fail
from api.pagination import Cursor, Limit, paginate
from api.problems import Problem, problems
from api.routing import StrictJsonRoute
from api.schemas import JobOut, ScanOut, ScanPage, Text
from services.db.models import Artifact, FaceScan, Job
from services.errors import ImageFileError
from services.files import sha256_file
from services.scan_records import (
    ScanFileError,
    check_header,
    check_mask,
    check_scan_maps,
    check_scan_pitch,
    file_refusal,
    store_face_scan,
)
from services.settings import Settings
from workers.dispatch import create_job

router = APIRouter(prefix="/scans", tags=["scans"], route_class=StrictJsonRoute)

# At most the three files and a few fields, where this FastAPI can say so (0.12x and later).
_FORM_LIMITS: dict[str, Any] = (
    {"form_limits": {"max_files": 3, "max_fields": 8}}
    if "form_limits" in inspect.signature(APIRouter.post).parameters
    else {}
)
_IMPORT_FORM_LIMITS: dict[str, Any] = (
    {"form_limits": {"max_files": 6, "max_fields": 13}} if _FORM_LIMITS else {}
)


def _save(upload: UploadFile, folder: Path, name: str) -> Path:
    path = folder / name
    with open(path, "wb") as out:
        shutil.copyfileobj(upload.file, out, 1 << 20)
    return path


def _name(upload: UploadFile) -> str:
    """The client's file name, for messages and the scan's metadata: printable, short."""
    text = "".join(c for c in (upload.filename or "") if c.isprintable())[:200]
    return text or "unnamed"


def _given(upload: UploadFile | None) -> bool:
    return upload is not None and bool(upload.filename or upload.size)


def _problem(exc: ScanFileError) -> Problem:
    return Problem(422, exc.detail, errors=[exc.error()])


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
        has_spec = _given(specular_albedo)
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
    uploads = {"displacement": displacement, "mask": mask, "specular_albedo": specular_albedo}
    try:
        checked = check_scan_maps(
            disp_path, mask_path, spec_path, max_pixels=settings.max_scan_pixels,
            pixel_size_um=pixel_size_um,
            filenames={k: _name(u) for k, u in uploads.items() if u is not None},
        )
    except ScanFileError as exc:
        raise _problem(exc) from None
    # Everything is valid: store the files, then the rows.
    scan = store_face_scan(
        db, store, checked, owner_token_id=token.id, name=name, subject_id=subject_id,
        meta={"source_files": {k: _name(u) for k, u in (("displacement", displacement),
                                                         ("mask", mask)) if u.filename}},
    )
    idem.finish(201, scan.id)
    db.commit()
    return scan


_MESH_SUFFIXES = (".glb", ".gltf", ".obj")
#: The import's files: form field -> (import_scan's name for it, channel counts; None: the mesh).
_IMPORT_FILES: dict[str, tuple[str, tuple[int, ...] | None]] = {
    "mesh": ("mesh", None),
    "normals": ("normals", (3, 4)),
    "mask": ("mask", None),
    "displacement": ("displacement", (1, 2, 3, 4)),
    "diffuse_albedo": ("diffuse", (1, 3, 4)),
    "specular_albedo": ("specular", (1, 3, 4)),
}


def _suffix(upload: UploadFile, field: str) -> str:
    """The client's file suffix (it tells trimesh and OpenImageIO the format), when plain."""
    suffix = Path(_name(upload)).suffix.lower()
    if field == "mask":
        return ".png"
    return suffix if 1 < len(suffix) <= 6 and suffix[1:].isalnum() else ".bin"


@router.post(
    "/import",
    status_code=202,
    response_model=JobOut,
    responses=problems(
        409,
        413,
        429,
        503,
        descriptions={
            409: "the Idempotency-Key was used with another request, or is in progress",
            413: "the request is above max_scan_bytes",
            429: "this token already sends max_large_bodies_per_token large bodies",
            503: "the job is recorded but the queue is unreachable",
        },
    ),
    **_IMPORT_FORM_LIMITS,
)
def import_scan(
    db: DB,
    token: StaffToken,
    settings: SettingsDep,
    store: Store,
    enqueue: Enqueue,
    response: Response,
    mesh: Annotated[UploadFile, File(description="the scan's mesh with UVs: GLB, glTF or OBJ")],
    normals: Annotated[UploadFile, File(description="normal map (8/16-bit or float image)")],
    normal_space: Annotated[
        Literal["world", "tangent"],
        Form(description="the normal map's space: world (the mesh's object space, converted "
             "with its MikkTSpace frames) or tangent (MikkTSpace)"),
    ],
    name: Annotated[Text, Form(min_length=1, max_length=200)],
    mask: Annotated[
        UploadFile | None,
        File(description="region mask PNG (8-bit labels 0..6) at the displacement's size (the "
             "given displacement's, else the normal map's); without one, the job finds it from "
             "facial landmarks on the mesh rendered with its diffuse_albedo"),
    ] = None,
    displacement: Annotated[
        UploadFile | None, File(description="displacement map (optional; fused with the normals)")
    ] = None,
    diffuse_albedo: Annotated[UploadFile | None, File(description="diffuse albedo map")] = None,
    specular_albedo: Annotated[
        UploadFile | None,
        File(description="specular albedo map (8/16-bit: sRGB), resampled to the "
             "displacement's size"),
    ] = None,
    normal_green: Annotated[
        Literal["auto", "opengl", "directx"],
        Form(description="a tangent-space normal map's green channel: opengl (+y along the "
             "bitangent, MikkTSpace's), directx (flipped: Unreal's, Substance's default) or "
             "auto (the one whose slopes integrate: the report says which)"),
    ] = "auto",
    uv_origin: Annotated[
        Literal["bottom", "top"],
        Form(description="bottom: the maps follow the mesh format's convention; top: flipped "
             "against it (the Lee Perry-Smith files)"),
    ] = "bottom",
    unit_um: Annotated[
        float, Form(gt=0, le=1e9, description="micrometres per mesh unit (glTF's metre: 1e6)")
    ] = 1e6,
    front: Annotated[
        str | None,
        Form(max_length=8, description="the face's front in the mesh's axes, <towards the "
             "camera>/<image up> (-y/+z: a z-up mesh facing -y); the face renders look at it "
             "and the landmarks start from it; default: found with the landmarks (a given "
             "mask: +z/+y, glTF's)"),
    ] = None,
    meshes: Annotated[
        str | None,
        Form(min_length=1, max_length=2000, description="the meshes the maps belong to, "
             "comma-separated glTF mesh or node names (OBJ objects or groups); default every "
             "mesh of the file's one texture space (the largest surface first, a mesh over "
             "its texels skipped: the import report names them)"),
    ] = None,
    subject_id: Annotated[Text | None, Form(min_length=1, max_length=100)] = None,
    idempotency_key: IdempotencyKeyHeader = None,
) -> JobOut:
    """Import a scan from its mesh and maps: every file checked (headers first), stored, and a
    ``scan_import`` job queued that makes the scan (docs/scan-import.md)."""
    uploads = {
        "mesh": mesh, "normals": normals, "mask": mask, "displacement": displacement,
        "diffuse_albedo": diffuse_albedo, "specular_albedo": specular_albedo,
    }
    # The required files stay, even empty (their checks refuse them); absent optional ones go.
    uploads = {k: u for k, u in uploads.items()
               if k in ("mesh", "normals") or (u is not None and _given(u))}
    tmp_root = settings.home / "tmp"
    tmp_root.mkdir(parents=True, exist_ok=True)
    folder = Path(tempfile.mkdtemp(prefix="scan-import-", dir=tmp_root))
    idem = None
    try:
        paths = {k: _save(u, folder, f"{k}{_suffix(u, k)}") for k, u in uploads.items()}
        if front is not None:
            from services.landmarks import view_basis

            try:
                view_basis(front)
            except ValueError as exc:
                raise _problem(ScanFileError("front", f"front: {exc}", str(exc))) from None
        mesh_names = None
        if meshes is not None:
            from services.scan_mesh import parse_mesh_names

            try:
                mesh_names = parse_mesh_names(meshes)
            except ValueError as exc:
                raise _problem(ScanFileError("meshes", f"meshes: {exc}", str(exc))) from None
        options = {"name": name, "subject_id": subject_id, "normal_space": normal_space,
                   "uv_origin": uv_origin, "unit_um": unit_um, "front": front,
                   "normal_green": normal_green, "meshes": mesh_names}
        content = {**options, "files": {k: sha256_file(p) for k, p in paths.items()}}
        idem = Idempotency(db, token, "import_scan", idempotency_key, content)
        if (replay := idem.begin()) is not None:
            job = db.get(Job, replay[1])
            if job is None:
                raise Problem(409, f"the job this Idempotency-Key made ({replay[1]}) no "
                              "longer exists")
            response.status_code = replay[0]
            response.headers["Idempotent-Replayed"] = "true"
            idem = None
        else:
            try:
                report = _check_import(paths, uploads, unit_um, settings, meshes=mesh_names)
            except ScanFileError as exc:
                raise _problem(exc) from None
            job = create_job(db, kind="scan_import", owner_token_id=token.id,
                             subject_id=subject_id, params={**options, "checked": report})
            inputs = {}
            for k, path in paths.items():
                key, size = store.put_file(path)
                art = Artifact(name=f"inputs/{path.name}", kind="scan_input", key=key,
                               size=size, content_type="application/octet-stream",
                               job_id=job.id, meta={"field": k, "filename": _name(uploads[k])})
                db.add(art)
                db.flush()
                inputs[k] = art.id
            job.params = {**job.params, "inputs": inputs}
            idem.finish(202, job.id)
            db.commit()
            idem = None
            send_or_fail(db, job, enqueue)
    except BaseException:
        if idem is not None:
            idem.abort()
        raise
    finally:
        shutil.rmtree(folder, ignore_errors=True)
    response.headers["Location"] = f"/v1/jobs/{job.id}"
    return job_out(db, job)


def _check_import(paths: dict[str, Path], uploads: dict[str, UploadFile], unit_um: float,
                  settings: Settings, *, meshes: list[str] | None = None) -> dict[str, Any]:
    """Every file of an import checked before anything is stored: each map's header
    (``services.scan_mesh.map_header``), the mesh (``load_mesh``: a GLB's header before it is
    parsed, texture coordinates), the resulting pitch, the mask's size and labels against the
    displacement the job will make (a specular albedo of another size is resampled to it by the
    job). Returns what was found."""
    from services.scan_mesh import MeshNameError, load_mesh, map_header, mesh_pitch_um
    from services.scan_records import scan_pitch_range

    limit = settings.max_scan_pixels
    headers: dict[str, dict[str, Any]] = {}
    for field, (_, channels) in _IMPORT_FILES.items():
        if channels is None or field not in paths:
            continue
        try:
            headers[field] = map_header(paths[field], channels=channels, max_pixels=limit)
        except ImageFileError as exc:
            raise file_refusal(field, _name(uploads[field]), exc, limit) from None
    if "mask" in paths:
        mask_info = check_header("mask", _name(uploads["mask"]), paths["mask"],
                                 max_pixels=limit)
    elif "diffuse_albedo" not in paths:
        message = ("none given, and no diffuse_albedo to find the face's landmarks in: give "
                   "one of them")
        raise ScanFileError("mask", f"mask: {message}", message)
    else:
        from services.landmarks import default_model_path

        if not default_model_path().is_file():
            message = ("none given, and this server has no face-landmark model to find one "
                       "(make setup installs it)")
            raise ScanFileError("mask", f"mask: {message}", message)
        mask_info = None
    try:
        mesh = load_mesh(paths["mesh"], meshes=meshes)
    except MeshNameError as exc:
        raise ScanFileError("meshes", f"meshes: the mesh file {exc.problem}",
                            exc.problem) from None
    except ImageFileError as exc:
        raise file_refusal("mesh", _name(uploads["mesh"]), exc, limit) from None
    nrm = headers["normals"]
    try:
        pitch = mesh_pitch_um(mesh, (nrm["height"], nrm["width"]), unit_um=unit_um)
    except ValueError as exc:
        raise ScanFileError("mesh", f"mesh ({_name(uploads['mesh'])}): {exc}", str(exc)) from None
    triangles = int(mesh["indices"].shape[0])
    del mesh
    out = headers.get("displacement", nrm)
    w, h = out["width"], out["height"]
    disp_pitch = pitch * nrm["width"] / w
    lo, hi = scan_pitch_range()
    if not lo <= disp_pitch <= hi:
        message = (f"the scan's pitch at {unit_um:g} um per mesh unit would be "
                   f"{disp_pitch:.4g} um/px, outside the synthesis' plausible {lo:g} to "
                   f"{hi:g} um/px")
        raise ScanFileError("unit_um", f"unit_um: {message}", message)
    disp_pitch = check_scan_pitch(disp_pitch, "unit_um")
    if mask_info is None:  # found by the job (services.landmarks)
        return {"width": w, "height": h, "pixel_size_um": disp_pitch, "regions": None,
                "mask": "from landmarks", "triangles": triangles,
                "files": {k: _name(u) for k, u in uploads.items()}}
    if (mask_info["width"], mask_info["height"]) != (w, h):  # labels are not resampled
        message = f"is {mask_info['width']}x{mask_info['height']}, the displacement will be {w}x{h}"
        raise ScanFileError("mask", f"mask ({_name(uploads['mask'])}): {message}",
                            "size differs from the displacement")
    regions = check_mask(paths["mask"], w, h, filename=_name(uploads["mask"]), max_pixels=limit)
    return {"width": w, "height": h, "pixel_size_um": disp_pitch, "regions": regions,
            "triangles": triangles,
            "files": {k: _name(u) for k, u in uploads.items()}}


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
