"""Registering an exemplar folder (SPEC section 5, as ``synthesize --exemplar`` reads it) in the
database without a measurement: procedural exemplars, patches measured elsewhere.

``import_exemplar(folder, region=..., subject=...)`` checks every file first (``displacement.exr``
required, with its pixel pitch, finite, one channel; the other maps optional but, where present,
readable, finite and the displacement's size; ``brdf.json`` and ``report.json`` JSON objects),
then stores the files in the content-addressed store and creates the ``Exemplar`` row and its
``Artifact`` rows in one transaction. A refused folder leaves nothing behind: no row, and no
object that this call added to the store.

Nothing outside the folder is read: a folder holding a symbolic link (to a file or a folder,
anywhere inside it) or anything but regular files and folders is refused, naming the entry.
Previews (``previews/*``) must be PNG or JPEG by their content (magic bytes, whatever their
name says); their artifacts get that content type.

Albedo units (docs/measurement.md section 3.5): a microgeo exemplar's ``report.json`` says what
its albedo maps are in (``radiometry.units``: ``reflectance``, or ``camera`` for a session without
a radiometric calibration). A microgeo exemplar report (schema ``microgeo.exemplar-report/1``)
without ``radiometry`` was measured before the albedos were calibrated: its albedo maps are
camera values (specular means of about 229) that a render or a synthesis would take for
reflectance, so such a folder is refused while it holds albedo maps (its displacement and
normals alone may be imported). The units found are recorded in ``report.import.albedo_units``
(``reflectance``, ``camera``, or ``unknown`` for a folder without a microgeo report).

Artifacts are named by their path in the folder (``displacement.exr``, ``previews/x.png``), as
``workers.inputs.exemplar_folder`` rebuilds the folder from them for a synthesis job.
"""

from __future__ import annotations

import json
import math
import os
from pathlib import Path
from typing import Any

from services.errors import ImageFileError, InvalidInput
from services.storage import content_type as _content_type

#: Map files of an exemplar folder (SPEC section 5): name -> (artifact kind, allowed channels).
MAP_FILES: dict[str, tuple[str, tuple[int, ...]]] = {
    "displacement.exr": ("displacement", (1,)),
    "normals.exr": ("normal", (3,)),
    "diffuse_normals.exr": ("normal", (3,)),
    "specular_albedo.exr": ("specular_albedo", (1, 3)),
    "diffuse_albedo.exr": ("diffuse_albedo", (1, 3)),
    "single_scatter_albedo.exr": ("single_scatter_albedo", (1, 3)),
}
JSON_FILES = {"brdf.json": "brdf", "report.json": "report"}
DEFAULT_SUBJECT = "unknown"


#: Preview formats by their first bytes: magic -> content type.
PREVIEW_MAGIC = {b"\x89PNG\r\n\x1a\n": "image/png", b"\xff\xd8\xff": "image/jpeg"}


def preview_type(path: Path) -> str | None:
    """``image/png`` or ``image/jpeg`` from the file's first bytes; None for anything else."""
    with open(path, "rb") as f:
        head = f.read(8)
    return next((t for magic, t in PREVIEW_MAGIC.items() if head.startswith(magic)), None)


def _check_tree(root: Path) -> None:
    """Refuse symbolic links and special files anywhere in the folder, and anything that
    resolves outside it."""
    import stat

    base = root.resolve()
    for dirpath, dirnames, filenames in os.walk(root, followlinks=False):
        for name in [*dirnames, *filenames]:
            p = Path(dirpath) / name
            rel = p.relative_to(root).as_posix()
            mode = os.lstat(p).st_mode
            if stat.S_ISLNK(mode):
                raise InvalidInput(f"exemplar folder {root}: {rel} is a symbolic link (refused: only the "
                                   "folder's own files are imported)")
            if not (stat.S_ISREG(mode) or stat.S_ISDIR(mode)):
                raise InvalidInput(f"exemplar folder {root}: {rel} is not a regular file")
            if not p.resolve().is_relative_to(base):
                raise InvalidInput(f"exemplar folder {root}: {rel} is outside the folder")


#: The report schema of ``process-patch`` exemplars (services.measure.REPORT_SCHEMA).
MEASURED_REPORT_SCHEMA = "microgeo.exemplar-report/1"
ALBEDO_MAPS = ("specular_albedo.exr", "diffuse_albedo.exr", "single_scatter_albedo.exr")


def albedo_units(report: dict[str, Any], root: Path, names: list[str]) -> str:
    """What the folder's albedo maps are in: ``reflectance`` or ``camera`` (``report.json``'s
    ``radiometry.units``), ``unknown`` without a microgeo report. Raises ``InvalidInput`` for
    a microgeo exemplar measured before the calibration (no ``radiometry``) that holds albedo
    maps: they are camera values."""
    rad = report.get("radiometry") if isinstance(report, dict) else None
    if isinstance(rad, dict) and rad.get("units") in ("reflectance", "camera"):
        return rad["units"]
    if isinstance(rad, dict):
        raise InvalidInput(f"{root / 'report.json'}: radiometry.units must be 'reflectance' or 'camera', "
                           f"got {rad.get('units')!r}")
    if report.get("schema") == MEASURED_REPORT_SCHEMA:
        held = [n for n in names if n in ALBEDO_MAPS]
        if held:
            raise InvalidInput(
                f"exemplar folder {root}: report.json has no radiometry.units: it was measured before albedos "
                f"were calibrated, so {', '.join(held)} hold camera values, not reflectance (a render or a "
                "synthesis would take them for reflectance); measure its session again with process-patch, or "
                "import the folder without its albedo maps")
    return "unknown"


def check_folder(folder: str | os.PathLike) -> dict[str, Any]:
    """Check an exemplar folder; returns what to store. Raises ``InvalidInput`` naming the file.

    Returns ``{"pixel_size_um", "width", "height", "brdf", "report", "files": [(name, kind,
    path)], "ignored": [names], "albedo_units"}`` (:func:`albedo_units`).
    """
    from services.imageio import read_image
    from services.synthesis.face import EXEMPLAR_PITCH_RANGE_UM  # the bounds synthesis checks

    root = Path(folder)
    if not root.exists():
        raise InvalidInput(f"exemplar folder {root}: no such folder")
    if not root.is_dir():
        raise InvalidInput(f"exemplar folder {root}: not a folder")
    _check_tree(root)
    disp_path = root / "displacement.exr"
    if not disp_path.is_file():
        raise InvalidInput(f"exemplar folder {root} has no displacement.exr (SPEC section 5)")
    disp = read_image(disp_path, kind="displacement", channels=1, require_pixel_size=True)
    pitch = float(disp.pixel_size_um)
    lo, hi = EXEMPLAR_PITCH_RANGE_UM
    if not (lo <= pitch <= hi):
        raise ImageFileError(
            disp_path,
            f"microgeo:pixel_size_um {pitch:g} is not a skin patch's pitch ({lo:g} to {hi:g} um/px)",
        )
    h, w = disp.shape
    if min(h, w) < 32:
        raise ImageFileError(disp_path, f"is {w}x{h}: too small for an exemplar (at least 32x32)")
    del disp
    files: list[tuple[str, str, Path]] = [("displacement.exr", "displacement", disp_path)]
    for name, (kind, channels) in MAP_FILES.items():
        path = root / name
        if name == "displacement.exr" or not path.exists():
            continue
        img = read_image(path, kind=kind, channels=channels)
        if img.shape != (h, w):
            raise ImageFileError(
                path, f"is {img.shape[1]}x{img.shape[0]}, the displacement is {w}x{h}"
            )
        if img.pixel_size_um is not None and not math.isclose(
            img.pixel_size_um, pitch, rel_tol=1e-3
        ):
            raise ImageFileError(
                path, f"has pixel pitch {img.pixel_size_um:g} um, the displacement {pitch:g} um"
            )
        files.append((name, kind, path))
    meta: dict[str, Any] = {"brdf": {}, "report": {}}
    for name, key in JSON_FILES.items():
        path = root / name
        if not path.exists():
            continue
        try:
            value = json.loads(path.read_text())
        except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
            raise InvalidInput(f"{path}: not valid JSON ({exc})") from None
        if not isinstance(value, dict):
            raise InvalidInput(f"{path}: expected a JSON object, got {type(value).__name__}")
        meta[key] = value
        files.append((name, key, path))
    units = albedo_units(meta["report"], root, [n for n, _, _ in files])
    previews = root / "previews"
    if previews.is_dir():
        for p in sorted(previews.rglob("*")):
            if p.is_file() and not p.name.startswith("."):
                if preview_type(p) is None:
                    raise InvalidInput(f"{p}: a preview must be a PNG or JPEG image (checked by its "
                                       "content, not its name)")
                files.append((p.relative_to(root).as_posix(), "preview", p))
    known = {n for n, _, _ in files}
    ignored = sorted(
        p.relative_to(root).as_posix()
        for p in root.rglob("*")
        if p.is_file() and p.relative_to(root).as_posix() not in known
    )
    return {
        "pixel_size_um": pitch,
        "width": w,
        "height": h,
        "files": files,
        "ignored": ignored,
        "albedo_units": units,
        **meta,
    }


def import_exemplar(
    folder: str | os.PathLike,
    *,
    region: str,
    subject: str | None = None,
    settings=None,
    origin: str | None = None,
    owner_token_id: str | None = None,
) -> dict[str, Any]:
    """Register the exemplar folder ``folder`` for ``region`` of ``subject``; returns its record.

    ``origin`` is what the report records as the folder (``report.import.folder``): the
    folder's resolved path by default; ``POST /v1/exemplars`` gives ``"upload"`` (its folder
    is a temporary one). ``owner_token_id``: the uploading token (it may delete the exemplar).

    Returns ``{"id", "subject_id", "region", "pixel_size_um", "width", "height", "maps":
    {name: artifact id}, "ignored": [...]}``. Raises ``InvalidInput`` (nothing stored) for a bad
    folder or region.
    """
    from services.manifest import normalize_region

    try:
        region_key = normalize_region(region)
    except ValueError as exc:
        raise InvalidInput(f"region: {exc}") from None
    subject_id = (subject or DEFAULT_SUBJECT).strip()
    if not subject_id or len(subject_id) > 100:
        raise InvalidInput("subject: must be 1 to 100 characters")
    info = check_folder(folder)

    from services.db.models import Artifact, Exemplar, Subject
    from services.db.session import session_scope
    from services.files import sha256_file
    from services.settings import get_settings
    from services.storage import key_for, open_store

    settings = settings or get_settings()
    store = open_store(settings.store_url, s3_endpoint_url=settings.s3_endpoint_url or None)
    added: list[str] = []  # objects this call put in the store (removed again on failure)
    root = Path(folder).resolve()
    try:
        stored: list[tuple[str, str, str, int, Path]] = []
        for name, kind, path in info["files"]:
            digest = sha256_file(path)
            key = key_for(digest)
            existed = store.exists(key)
            key, size = store.put_file(path, digest=digest)
            if not existed:
                added.append(key)
            stored.append((name, kind, key, size, path))
        with session_scope(settings.database_url) as db:
            if db.get(Subject, subject_id) is None:
                db.add(Subject(id=subject_id))
                db.flush()
            report = dict(info["report"])
            report.setdefault(
                "import",
                {
                    "folder": origin or str(root),
                    "files": [n for n, *_ in stored],
                    "ignored": info["ignored"],
                    "albedo_units": info["albedo_units"],
                },
            )
            ex = Exemplar(
                subject_id=subject_id,
                region=region_key,
                pixel_size_um=info["pixel_size_um"],
                width=info["width"],
                height=info["height"],
                brdf=info["brdf"],
                report=report,
                owner_token_id=owner_token_id,
            )
            db.add(ex)
            db.flush()
            maps: dict[str, str] = {}
            for name, kind, key, size, path in stored:
                art = Artifact(
                    name=name,
                    kind=kind,
                    key=key,
                    size=size,
                    content_type=(preview_type(path) if kind == "preview" else None) or _content_type(path),
                    exemplar_id=ex.id,
                    meta={"pixel_size_um": info["pixel_size_um"], "imported": True},
                )
                db.add(art)
                db.flush()
                maps[name] = art.id
            ex.maps = maps
            out = {
                "id": ex.id,
                "subject_id": subject_id,
                "region": region_key,
                "pixel_size_um": info["pixel_size_um"],
                "width": info["width"],
                "height": info["height"],
                "maps": maps,
                "ignored": info["ignored"],
            }
    except BaseException:
        _remove_unreferenced(store, added, settings.database_url)
        raise
    return out


def _remove_unreferenced(store, keys: list[str], db_url: str) -> None:
    """Delete objects this import added, unless a row (another writer's) now refers to them."""
    if not keys:
        return
    from services.db.models import Artifact
    from services.db.session import session_scope

    try:
        with session_scope(db_url) as db:
            used = {k for (k,) in db.query(Artifact.key).filter(Artifact.key.in_(keys))}
    except Exception:  # noqa: BLE001 - the database is gone: keep the objects (never lose data)
        return
    for key in keys:
        if key not in used:
            try:
                store.delete(key)
            except Exception as exc:  # noqa: BLE001 - an orphan object is harmless; say so
                import logging

                logging.getLogger(__name__).warning(
                    "exemplar import: could not remove %s: %s", key, exc
                )
