"""Experiments: upload one (its videos, recording or track with the metadata), list them, show
one, delete one."""

from __future__ import annotations

from functools import partial
from typing import Annotated

from fastapi import APIRouter, Header, Query, Request
from fastapi.responses import JSONResponse, Response
from starlette.concurrency import run_in_threadpool

from api.deps import JobSlotDep, ReadToken, ServicesDep, SessionDep, WriteToken
from api.params import V1, Cursor, ExperimentId, Limit, paged
from api.schemas import (
    EXPERIMENT_UPLOAD,
    READ_ONE,
    ExperimentCreated,
    ExperimentOut,
    errors,
    experiment_out,
    experiments_json,
)
from services import deletion
from services import experiments as ex
from services.storage import lists
from services.storage.db import session_scope
from services.storage.uploads import read_multipart

router = APIRouter(prefix=V1)


@router.post(
    "/experiments",
    status_code=202,
    response_model=ExperimentCreated,
    tags=["experiments"],
    responses={
        200: {
            "model": ExperimentCreated,
            "description": "The videos and metadata are an existing experiment's: that one, "
            "with duplicate_of (metadata replicate: true posts them as another experiment)",
        },
        **errors(400, 401, 403, 409, 413, 415, 422, 429, 503, 507),
    },
    openapi_extra=EXPERIMENT_UPLOAD,
)
async def post_experiment(
    request: Request,
    services: ServicesDep,
    _token: WriteToken,
    slot: JobSlotDep,
    idempotency_key: Annotated[
        str | None,
        Header(
            max_length=200,
            description="a key of the client's: the same key again answers with the first "
            "post's experiment and job instead of a new one",
        ),
    ] = None,
) -> JSONResponse:
    """Upload the side and iso videos, or one MCAP recording of both, or a tip track the lab
    already has, with their metadata (multipart); queue the job."""
    upload = await read_multipart(
        request,
        services.blobs,
        file_fields={"side", "iso", "recording", "track"},
        json_fields={"metadata"},
        max_file_bytes=services.settings.max_upload_bytes,
        max_json_bytes=services.settings.max_metadata_bytes,
        # two videos or one recording or a track: create_experiment says which is missing
        optional_fields={"side", "iso", "recording", "track"},
    )

    def create() -> tuple[str, str, bool, str | None]:
        with session_scope(services.sessions) as session:
            # the job is bound before the commit: it counts once against the token
            return ex.create_from_upload(
                session,
                services.blobs,
                upload,
                idempotency_key,
                token_id=slot.token_id,
                bind=slot.bind,
                limits=services.limits,
            )

    experiment_id, job_id, created, duplicate_of = await run_in_threadpool(create)
    slot.release()  # the committed row counts now
    if created:  # after the rows are committed: a worker must find them
        services.queue.enqueue(job_id)
    if duplicate_of is not None:
        return JSONResponse(
            {"experiment_id": experiment_id, "job_id": job_id, "duplicate_of": duplicate_of},
            headers={"Location": f"{V1}/experiments/{experiment_id}"},
        )
    return JSONResponse(
        {"experiment_id": experiment_id, "job_id": job_id},
        status_code=202,
        headers={"Location": f"{V1}/jobs/{job_id}"},
    )


@router.get(
    "/experiments",
    response_model=list[ExperimentOut],
    tags=["experiments"],
    responses={
        200: {
            "headers": {
                "Link": {
                    "description": 'the next page: <URL>; rel="next" (absent on the last)',
                    "schema": {"type": "string"},
                }
            }
        },
        **errors(401, 422, 429),
    },
)
def get_experiments(
    request: Request,
    session: SessionDep,
    _token: ReadToken,
    outer_diameter_mm: Annotated[
        float | None, Query(allow_inf_nan=False, description="only this outer diameter, mm")
    ] = None,
    voltage_v: Annotated[
        float | None, Query(allow_inf_nan=False, description="only this step voltage, V")
    ] = None,
    label: Annotated[str | None, Query(max_length=500, description="only this label")] = None,
    limit: Limit = 100,
    cursor: Cursor = None,
) -> Response:
    """Experiments, newest first, filtered by diameter, voltage or label; a page at a time
    (the next page's URL in the ``Link`` header)."""

    def make() -> tuple[bytes, str | None]:
        page = ex.list_experiments(session, outer_diameter_mm, voltage_v, label, limit, cursor)
        states = ex.experiment_states(session, page.items)
        rows = partial(ex.experiments_by_id, session)
        return experiments_json(page.items, states, rows), page.next_cursor

    asked = ("experiments", outer_diameter_mm, voltage_v, label, limit, cursor)
    body, next_cursor = ex.per_version(session, asked, make, lists.EXPERIMENTS)
    return paged(request, body, next_cursor)


@router.get(
    "/experiments/{experiment_id}",
    response_model=ExperimentOut,
    tags=["experiments"],
    responses=READ_ONE,
)
def get_experiment(experiment_id: ExperimentId, session: SessionDep, _token: ReadToken) -> dict:
    """An experiment's metadata, status and links to its results."""
    return experiment_out(*ex.experiment_status(session, experiment_id))


@router.delete(
    "/experiments/{experiment_id}",
    status_code=204,
    response_class=Response,
    tags=["experiments"],
    responses=errors(401, 403, 404, 422, 429, 503),
)
def delete_experiment(
    experiment_id: ExperimentId, services: ServicesDep, _token: WriteToken
) -> Response:
    """Remove the experiment with its runs and results from every list, model and
    comparison (a queued or running job of it is cancelled first); then collect the
    artifacts and blobs nothing refers to any more."""
    with session_scope(services.sessions) as session:
        deletion.delete_experiment(session, experiment_id)
    with session_scope(services.sessions) as session:
        deletion.collect_artifacts(session)
    # the artifacts' rows are gone for good before their blobs are
    with session_scope(services.sessions) as session:
        deletion.collect_blobs(session, services.blobs, services.settings.blob_grace_s)
    return Response(status_code=204)
