"""Synthesis requests and renders: each creates a job (202 + Location: /v1/jobs/{id})."""

from __future__ import annotations

from fastapi import APIRouter, Response

from api.deps import DB, Enqueue, StaffToken
from api.idempotency import Idempotency, IdempotencyKeyHeader
from api.job_views import job_out, send_or_fail
from api.problems import Problem, problems
from api.routing import StrictJsonRoute
from api.schemas import JobOut, RenderRequest, SynthesisRequest
from services.db.models import Exemplar, FaceScan, Job, JobState
from workers.dispatch import create_job

router = APIRouter(tags=["synthesis"], route_class=StrictJsonRoute)

_RENDERABLE_JOBS = ("synthesis", "measure")


def _replayed(db, replay: tuple[int, str], response: Response) -> JobOut:
    status, job_id = replay
    job = db.get(Job, job_id)
    if job is None:  # deleted since: the key no longer names anything
        raise Problem(409, f"the job this Idempotency-Key made ({job_id}) no longer exists")
    response.status_code = status
    response.headers["Location"] = f"/v1/jobs/{job.id}"
    response.headers["Idempotent-Replayed"] = "true"
    return job_out(db, job)


@router.post(
    "/synthesis", status_code=202, response_model=JobOut, responses=problems(409, 503)
)
def create_synthesis(
    body: SynthesisRequest,
    db: DB,
    token: StaffToken,
    enqueue: Enqueue,
    response: Response,
    idempotency_key: IdempotencyKeyHeader = None,
) -> JobOut:
    """Queue the synthesis of a scan's microgeometry from one exemplar per region."""
    idem = Idempotency(db, token, "create_synthesis", idempotency_key, body.model_dump(mode="json"))
    if (replay := idem.begin()) is not None:
        return _replayed(db, replay, response)
    try:
        job = _synthesis_job(body, db, token, idem)
    except BaseException:
        idem.abort()
        raise
    send_or_fail(db, job, enqueue)
    response.headers["Location"] = f"/v1/jobs/{job.id}"
    return job_out(db, job)


def _synthesis_job(body: SynthesisRequest, db, token, idem: Idempotency) -> Job:
    errors = []
    scan = db.get(FaceScan, body.scan_id)
    if scan is None:
        errors.append({"field": "scan_id", "message": f"no scan {body.scan_id}"})
    for region, ex_id in body.exemplars.items():
        if db.get(Exemplar, ex_id) is None:
            errors.append({"field": f"exemplars.{region}", "message": f"no exemplar {ex_id}"})
        elif (
            scan is not None
            and "regions" in (scan.meta or {})
            and region not in scan.meta["regions"]
        ):
            errors.append(
                {
                    "field": f"exemplars.{region}",
                    "message": f"the scan's mask has no {region} region",
                }
            )
    if errors:
        raise Problem(422, f"{errors[0]['field']}: {errors[0]['message']}", errors=errors)
    # A scan reconstructed from a coarser normal map holds nothing shorter than that map's
    # Nyquist wavelength (meta resolution_um): the chosen cut-off is at least that, and the
    # band synthesized below it has nothing of the scan to follow (docs/scan-import.md).
    floor = (scan.meta or {}).get("resolution_um") if body.cutoff_um is None else None
    alpha = body.alpha if body.alpha is not None else (1.0 if floor else 0.5)
    params = {
        "scan_id": body.scan_id,
        "exemplars": body.exemplars,
        "alpha": alpha,
        "kappa": body.kappa,
        "seed": body.seed,
        "scale": body.scale,
    }
    if body.cutoff_um is not None:
        params["cutoff_um"] = body.cutoff_um
    elif floor:
        params["cutoff_floor_um"] = float(floor)
    if body.tile is not None:
        params["tile"] = body.tile
    aspect = body.texel_aspect
    if aspect is None and scan is not None:
        aspect = (scan.meta or {}).get("texel_aspect")
    if aspect:
        params["texel_aspect"] = dict(aspect)
    if set(body.deliverables) - {"exr"}:
        params["deliverables"] = sorted(set(body.deliverables) | {"exr"})
        params["albedo_colorspace"] = body.albedo_colorspace
    if "udim" in body.deliverables:
        from services.deliverables import udim_tile_size

        try:
            params["udim_size"] = udim_tile_size(
                scan.width * body.scale, scan.height * body.scale, body.udim_size
            )
        except ValueError as exc:
            raise Problem(422, str(exc), errors=[{"field": "udim_size", "message": str(exc)}]) from None
    job = create_job(
        db, kind="synthesis", params=params, owner_token_id=token.id, subject_id=scan.subject_id
    )
    idem.finish(202, job.id)
    db.commit()
    return job


@router.post("/renders", status_code=202, response_model=JobOut, responses=problems(409, 503))
def create_render(
    body: RenderRequest,
    db: DB,
    token: StaffToken,
    enqueue: Enqueue,
    response: Response,
    idempotency_key: IdempotencyKeyHeader = None,
) -> JobOut:
    """Queue a render of an exemplar or of a synthesis job's result under one light."""
    idem = Idempotency(db, token, "create_render", idempotency_key, body.model_dump(mode="json"))
    if (replay := idem.begin()) is not None:
        return _replayed(db, replay, response)
    try:
        job = _render_job(body, db, token, idem)
    except BaseException:
        idem.abort()
        raise
    send_or_fail(db, job, enqueue)
    response.headers["Location"] = f"/v1/jobs/{job.id}"
    return job_out(db, job)


def _render_job(body: RenderRequest, db, token, idem: Idempotency) -> Job:
    if (body.exemplar_id is None) == (body.job_id is None):
        raise Problem(
            422,
            "give exactly one of exemplar_id and job_id",
            errors=[{"field": "exemplar_id", "message": "exactly one of exemplar_id, job_id"}],
        )
    params: dict = {"light": body.light, "polarization": body.polarization}
    if body.exemplar_id is not None:
        ex = db.get(Exemplar, body.exemplar_id)
        if ex is None:
            raise Problem(
                422,
                f"exemplar_id: no exemplar {body.exemplar_id}",
                errors=[{"field": "exemplar_id", "message": "not found"}],
            )
        params["exemplar_id"] = ex.id
        subject_id = ex.subject_id
    else:
        src = db.get(Job, body.job_id)
        if src is None or src.kind not in _RENDERABLE_JOBS:
            raise Problem(
                422,
                f"job_id: no {' or '.join(_RENDERABLE_JOBS)} job {body.job_id}",
                errors=[{"field": "job_id", "message": "not found"}],
            )
        if src.state in (JobState.failed, JobState.cancelled):
            raise Problem(
                422,
                f"job_id: job {src.id} is {src.state.value}; it has nothing to render",
                errors=[{"field": "job_id", "message": src.state.value}],
            )
        params["job_id"] = src.id
        subject_id = src.subject_id
    if body.face:
        if body.job_id is None or src.kind != "synthesis":
            raise Problem(422, "face: face renders are made of a synthesis job (job_id)",
                          errors=[{"field": "face", "message": "needs a synthesis job_id"}])
        params.update(face=True, face_width=body.face_width, face_spp=body.face_spp)
        if body.face_figures is not None:
            params["face_figures"] = list(dict.fromkeys(body.face_figures))
        if body.compare_job_id is not None:
            other = db.get(Job, body.compare_job_id)
            if other is None or other.kind != "synthesis" or other.state != JobState.succeeded:
                raise Problem(422, f"compare_job_id: no finished synthesis job {body.compare_job_id}",
                              errors=[{"field": "compare_job_id", "message": "not a finished synthesis"}])
            params["compare_job_id"] = other.id
    job = create_job(
        db, kind="render", params=params, owner_token_id=token.id, subject_id=subject_id
    )
    idem.finish(202, job.id)
    db.commit()
    return job
