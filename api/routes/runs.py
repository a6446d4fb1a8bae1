"""An experiment's runs (jobs): list them, run again with changed params, reproduce, and one
job's status."""

from __future__ import annotations

import time
from typing import Annotated

import anyio
from fastapi import APIRouter, Body, Query
from fastapi.responses import JSONResponse
from starlette.concurrency import run_in_threadpool

from api.deps import JobSlotDep, ReadToken, ServicesDep, SessionDep, WriteToken
from api.params import V1, ExperimentId, JobId
from api.schemas import (
    READ_ONE,
    JobOut,
    JobStatusOut,
    ReproductionOut,
    RunOut,
    RunRequest,
    errors,
    job_out,
)
from services import experiments as ex
from services.storage.db import session_scope

router = APIRouter(prefix=V1)


@router.get(
    "/experiments/{experiment_id}/runs",
    tags=["experiments"],
    response_model=list[RunOut],
    responses=READ_ONE,
)
def get_runs(experiment_id: ExperimentId, session: SessionDep, _token: ReadToken) -> list[dict]:
    """Every run (job) of the experiment, oldest first: params, status, quality, output
    digests, times; ``current`` marks the one the result routes serve without ``?run=``."""
    return ex.runs(session, experiment_id)


@router.post(
    "/experiments/{experiment_id}/runs",
    status_code=202,
    response_model=JobOut,
    tags=["experiments"],
    responses=errors(400, 401, 403, 404, 422, 429),
)
def post_run(
    experiment_id: ExperimentId,
    services: ServicesDep,
    _token: WriteToken,
    slot: JobSlotDep,
    body: Annotated[RunRequest | None, Body()] = None,
) -> JSONResponse:
    """Run again with changed stage params; stages whose inputs did not change are cache hits."""
    with session_scope(services.sessions) as session:
        experiment = ex.get_experiment(session, experiment_id)
        job = ex.new_job(
            session, experiment, "run", body.params if body else {}, token_id=slot.token_id
        )
        slot.bind(job.id)
        job_id = job.id
    slot.release()
    services.queue.enqueue(job_id)
    with session_scope(services.sessions) as session:
        out = job_out(*ex.job_status(session, job_id))
    return JSONResponse(out, status_code=202, headers={"Location": f"{V1}/jobs/{job_id}"})


@router.post(
    "/experiments/{experiment_id}/reproduce",
    tags=["experiments"],
    responses={
        200: {"model": ReproductionOut},
        202: {"model": JobStatusOut, "description": "Still running after wait_s: poll the job"},
        **errors(401, 403, 404, 409, 422, 429),
    },
)
async def post_reproduce(
    experiment_id: ExperimentId,
    services: ServicesDep,
    _token: WriteToken,
    slot: JobSlotDep,
    wait_s: Annotated[
        float,
        Query(
            ge=0,
            le=3600,
            allow_inf_nan=False,
            description="how long to wait for the rerun before answering 202, s",
        ),
    ] = 600.0,
) -> JSONResponse:
    """Run every stage again ignoring the cache, and report per artifact whether the digest
    matched. Waits up to ``wait_s`` for the job; past that, 202 with the job to poll."""

    def start() -> str:
        with session_scope(services.sessions) as session:
            job = ex.reproduce(session, experiment_id, token_id=slot.token_id)
            slot.bind(job.id)
            return job.id

    def state(job_id: str) -> tuple[str, str | None, dict | None]:
        with session_scope(services.sessions) as session:
            job = ex.get_job(session, job_id)
            return job.status, job.error, job.reproduction

    job_id = await run_in_threadpool(start)
    slot.release()
    await run_in_threadpool(services.queue.enqueue, job_id)
    deadline = time.monotonic() + wait_s
    while True:
        # the database in a worker thread, the wait on the event loop: a long wait holds none
        # of the threads every synchronous route shares
        status, error, reproduction = await run_in_threadpool(state, job_id)
        if status == "failed":
            return JSONResponse({"job_id": job_id, "detail": error}, status_code=200)
        if status == "succeeded":
            return JSONResponse({"job_id": job_id, **reproduction})
        if time.monotonic() >= deadline:
            return JSONResponse(
                {"job_id": job_id, "status": status},
                status_code=202,
                headers={"Location": f"{V1}/jobs/{job_id}"},
            )
        await anyio.sleep(0.25)


@router.get("/jobs/{job_id}", response_model=JobOut, tags=["experiments"], responses=READ_ONE)
def get_job(job_id: JobId, session: SessionDep, _token: ReadToken) -> dict:
    """A job's status and, per stage: version, status, progress, cache hit, times, error."""
    return job_out(*ex.job_status(session, job_id))
