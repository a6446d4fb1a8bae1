"""The REST API of docs/rest.md: thin routes over ``services``; every error is JSON ``detail``."""

from __future__ import annotations

import csv
import hashlib
import io
import logging
import re
import time
from collections.abc import Callable
from typing import Annotated, Any, TypeVar

import anyio
from fastapi import APIRouter, Body, FastAPI, Header, Path, Query, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse, Response
from pydantic import Field
from sqlalchemy.exc import OperationalError
from sqlalchemy.orm import Session
from starlette.concurrency import run_in_threadpool
from starlette.exceptions import HTTPException as StarletteHTTPException

from api.calibrations import router as calibrations_router
from api.deps import JobSlotDep, ReadToken, ServicesDep, SessionDep, WriteToken
from api.downloads import Download
from api.errors import InternalErrors, shown_detail
from api.foxglove import router as foxglove_router
from api.limits import Limits
from api.schemas import (
    EXPERIMENT_UPLOAD,
    PREVIEW_UPLOAD,
    ComparisonsOut,
    ExperimentCreated,
    ExperimentOut,
    FitOut,
    HealthOut,
    JobOut,
    JobStatusOut,
    ModelsOut,
    PredictionOut,
    ProvenanceRun,
    ReconstructionOut,
    ReproductionOut,
    RunOut,
    RunRequest,
    TrackOut,
    errors,
    experiment_out,
    experiments_json,
    job_out,
    json_bytes,
)
from api.web import router as web_router
from helixlab.names import run_prefix
from pipeline.nesting import MAX_NESTING
from pipeline.stages import FIGURE_FILES, RECORD_NAME, media_type
from services import deletion, lists
from services import experiments as ex
from services.blobs import BlobStoreError
from services.cancel import Cancelled, CancelToken, run_while_wanted
from services.context import Services
from services.db import session_scope
from services.figures import comparison_figure_bytes, experiment_figure
from services.metadata import json_schema as metadata_json_schema
from services.previews import first_frame_png
from services.uploads import UploadError, read_multipart

V1 = "/api/v1"
#: what a read of one thing can answer besides 200
READ_ONE = errors(401, 404, 422, 429)
Finite = Annotated[float, Field(allow_inf_nan=False)]
#: the width of the figures a run stores; another is drawn on request
FIGURE_WIDTH = "double"
FigureWidth = Annotated[
    str,
    Query(
        pattern="^(single|double)$",
        description="a journal's single column (3.5 in) or double column (7.16 in), at 300 dpi",
    ),
]
#: docs/rig-and-metadata.md: runs whose track failed the quality gates enter the science only when
#: asked for
IncludeFailed = Annotated[
    bool,
    Query(
        description="use the runs whose track failed the quality gates too; without it they "
        "are left out and listed under excluded"
    ),
]
RECORD_MEDIA_TYPE = media_type(RECORD_NAME)
#: the largest imported track (64 MiB: hours of frames at 1 kHz), read whole to parse it
MAX_TRACK_BYTES = 64 * 1024**2
METADATA_SCHEMA_TYPE = "application/schema+json"
ExperimentId = Annotated[str, Path(description="the experiment's id (from POST /experiments)")]
JobId = Annotated[str, Path(description="the job's id (from a post, its Location header)")]
Format = Annotated[str, Query(pattern="^(json|csv)$", description="json, or csv for a table")]
Run = Annotated[
    str | None,
    Query(
        max_length=36,
        description="the run (a job id of GET .../runs) whose result to serve; default: the "
        "newest succeeded run",
    ),
]
#: the headers every result answer says its run and its bytes' digest in (docs/rest.md)
RUN_HEADER, STAGE_HEADER, DIGEST_HEADER = "Helixlab-Run", "Helixlab-Stage", "Helixlab-Digest"
Endpoint = TypeVar("Endpoint", bound=Callable[..., Any])
#: the status of an answer to a client that has gone (nginx's "client closed request")
CLIENT_GONE = 499
log = logging.getLogger("helixlab.api")


Limit = Annotated[int, Query(ge=1, le=ex.MAX_PAGE, description="most items on a page")]
Cursor = Annotated[
    str | None,
    Query(
        max_length=500,
        description="where the page starts: the cursor of the Link header's next page (opaque)",
    ),
]


def _paged(request: Request, body: bytes, next_cursor: str | None) -> Response:
    """``body`` (JSON) with the next page's URL in a ``Link: <…>; rel="next"`` header."""
    headers = {}
    if next_cursor is not None:
        url = request.url.include_query_params(cursor=next_cursor)
        headers["Link"] = f'<{url.path}?{url.query}>; rel="next"'
    return Response(body, media_type="application/json", headers=headers)


def _made_by(found: ex.Result) -> dict[str, str]:
    return {RUN_HEADER: found.job_id, STAGE_HEADER: found.stage, DIGEST_HEADER: found.digest}


def _file(
    session: Session,
    experiment_id: str,
    found: ex.Result,
    name: str,
    run: str | None,
    *,
    inline: bool = False,
) -> Download:
    """A result as a file named after its run, as ``helixlab get`` names it
    (``17mm-1.5V-LABEL-final.stl``); an older run's (``?run=``) names that run too. Only a
    URL that names its run answers the same bytes for ever: it alone is cached as immutable."""
    experiment = ex.get_experiment(session, experiment_id)
    prefix = run_prefix(
        {
            "experiment_id": experiment.id,
            "label": experiment.label,
            "voltage_v": experiment.voltage_v,
            "outer_diameter_mm": experiment.metadata_doc["actuator"]["outer_diameter_mm"],
        }
    )
    if run is not None:
        prefix = f"{prefix}-run-{found.job_id[:8]}"
    return Download(
        found.path,
        found.digest,
        found.media_type,
        f"{prefix}-{name}",
        immutable=run is not None,
        headers=_made_by(found),
        inline=inline,
    )


def _drawn(services: Services, data: bytes, filename: str, *, inline: bool = False) -> Download:
    """Bytes drawn for this request from many runs (a comparison) as a download like the
    others: kept in the variant cache by their own digest, revalidated (the next run changes
    them)."""
    key = ex.variant_key("drawn", digest=hashlib.sha256(data).hexdigest())
    made = services.variants.get_or_make(key, lambda: {filename: data})[filename]
    return Download(
        services.variants.path(made),
        made.digest,
        media_type(filename),
        filename,
        immutable=False,
        headers={DIGEST_HEADER: made.digest},
        inline=inline,
    )


router = APIRouter(prefix=V1)


def _file_route(path: str, **kwargs: Any) -> Callable[[Endpoint], Endpoint]:
    """``router.get`` for a route that answers with a file, and the same endpoint for
    ``HEAD`` (FastAPI routes only the methods it is given); the OpenAPI document lists GET,
    which implies HEAD."""

    def register(endpoint: Endpoint) -> Endpoint:
        router.get(path, **kwargs)(endpoint)
        router.add_api_route(path, endpoint, methods=["HEAD"], include_in_schema=False, **kwargs)
        return endpoint

    return register


@router.get(
    "/health", tags=["service"], responses={200: {"model": HealthOut}, 503: {"model": HealthOut}}
)
def health(services: ServicesDep) -> JSONResponse:
    """Liveness and readiness: the database, the queue and the blob store."""
    checks: dict[str, str] = {}
    for name, check in (
        ("database", lambda: services.engine.connect().close()),
        ("queue", services.queue.ping),
        ("blob_store", services.blobs.check),
    ):
        try:
            check()
            checks[name] = "ok"
        except Exception as e:  # readiness reports the reason instead of failing
            checks[name] = f"unavailable: {type(e).__name__}: {e}"
    ready = all(v == "ok" for v in checks.values())
    return JSONResponse(
        {"status": "ok" if ready else "degraded", **checks}, status_code=200 if ready else 503
    )


@router.get(
    "/schemas/metadata.json",
    tags=["service"],
    response_class=Response,
    responses={200: {"content": {METADATA_SCHEMA_TYPE: {"schema": {"type": "object"}}}}},
)
def get_metadata_schema() -> Response:
    """The upload's ``metadata`` as a JSON Schema (draft 2020-12) with two examples; no token
    needed (like ``/openapi.json``), so an editor can fetch it by its URL."""
    return JSONResponse(metadata_json_schema(), media_type=METADATA_SCHEMA_TYPE)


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
    track = upload.files.get("track")
    if track is not None:
        others = sorted(set(upload.files) - {"track"})
        if others:
            raise ex.Invalid(f"give a track or videos, not both ({', '.join(others)} too)")
        if track.blob.size > MAX_TRACK_BYTES:
            raise ex.ServiceError(f"track: larger than {MAX_TRACK_BYTES} bytes", 413)

    def create() -> tuple[str, str, bool, str | None]:
        with session_scope(services.sessions) as session:
            if track is not None:
                experiment, job, created = ex.create_imported_experiment(
                    session,
                    upload.fields["metadata"],
                    track,
                    services.blobs.path(track.blob.digest).read_bytes(),
                    idempotency_key,
                    token_id=slot.token_id,
                )
                duplicate_of = None
            else:
                experiment, job, created, duplicate_of = ex.create_experiment(
                    session,
                    services.blobs,
                    upload.fields["metadata"],
                    upload.files.get("side"),
                    upload.files.get("iso"),
                    idempotency_key,
                    recording=upload.files.get("recording"),
                    token_id=slot.token_id,
                    limits=services.limits,
                )
            slot.bind(job.id)  # before the commit: the job counts once against the token
            return experiment.id, job.id, created, duplicate_of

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


@router.post(
    "/previews",
    tags=["experiments"],
    response_class=Response,
    responses={
        200: {
            "content": {"image/png": {}},
            "description": "The video's first frame as the pipeline decodes it, at the "
            "video's own size (u = column, v = row: the pixels (docs/rig-and-metadata.md))",
        },
        **errors(400, 401, 403, 413, 415, 422, 429, 503, 507),
    },
    openapi_extra=PREVIEW_UPLOAD,
)
async def post_preview(request: Request, services: ServicesDep, _token: WriteToken) -> Response:
    """A video's first frame (multipart ``video``) as PNG, as the pipeline decodes it."""
    data = await first_frame_png(request, services.settings.max_upload_bytes, services.limits)
    return Response(data, media_type="image/png", headers={"Cache-Control": "no-store"})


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
        return experiments_json(session, page.items), page.next_cursor

    asked = ("experiments", outer_diameter_mm, voltage_v, label, limit, cursor)
    body, next_cursor = ex.per_version(session, asked, make, lists.EXPERIMENTS)
    return _paged(request, body, next_cursor)


@router.get(
    "/experiments/{experiment_id}",
    response_model=ExperimentOut,
    tags=["experiments"],
    responses=READ_ONE,
)
def get_experiment(experiment_id: ExperimentId, session: SessionDep, _token: ReadToken) -> dict:
    """An experiment's metadata, status and links to its results."""
    return experiment_out(session, ex.get_experiment(session, experiment_id))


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


@_file_route(
    "/experiments/{experiment_id}/track",
    tags=["results"],
    responses={200: {"model": TrackOut, "content": {"text/csv": {}}}, **READ_ONE},
)
def get_track(
    experiment_id: ExperimentId,
    session: SessionDep,
    _token: ReadToken,
    format: Format = "json",
    run: Run = None,
) -> Response:
    """The 3D tip track (docs/rest.md shape); ``?format=csv`` for the CSV of ``helixlab track``."""
    if format == "csv":
        found = ex.run_result(session, experiment_id, "track.csv", run)
        return _file(session, experiment_id, found, "track.csv", run)
    found = ex.run_result(session, experiment_id, "track.json", run)
    return _file(session, experiment_id, found, "track.json", run, inline=True)


@_file_route(
    "/experiments/{experiment_id}/fit",
    tags=["results"],
    responses={200: {"model": FitOut}, **READ_ONE},
)
def get_fit(
    experiment_id: ExperimentId, session: SessionDep, _token: ReadToken, run: Run = None
) -> Response:
    """The quintic parameter set (docs/model.md)."""
    found = ex.run_result(session, experiment_id, "fit.json", run)
    return _file(session, experiment_id, found, "fit.json", run, inline=True)


@_file_route(
    "/experiments/{experiment_id}/reconstruction",
    tags=["results"],
    responses={200: {"model": ReconstructionOut}, **READ_ONE},
)
def get_reconstruction(
    experiment_id: ExperimentId, session: SessionDep, _token: ReadToken, run: Run = None
) -> Response:
    """Per-frame helix parameters (docs/model.md)."""
    found = ex.run_result(session, experiment_id, "reconstruction.json", run)
    return _file(session, experiment_id, found, "reconstruction.json", run, inline=True)


@_file_route(
    "/experiments/{experiment_id}/meshes/{name}",
    tags=["results"],
    response_class=Response,
    responses={200: {"content": {"model/stl": {}, "model/gltf-binary": {}}}, **READ_ONE},
)
async def get_mesh(
    request: Request,
    experiment_id: ExperimentId,
    name: Annotated[
        str,
        Path(
            examples=list(ex.MESH_NAMES),
            description="final.stl, final.glb, animated.glb or rest.stl",
        ),
    ],
    session: SessionDep,
    services: ServicesDep,
    _token: ReadToken,
    time_s: Annotated[
        float | None,
        Query(allow_inf_nan=False, description="the shape at this time instead of the last, s"),
    ] = None,
    links: Annotated[
        int | None,
        Query(ge=1, le=10_000, description="stations along the strip (default: 2° apart)"),
    ] = None,
    thickness_scale: Annotated[
        float | None,
        Query(
            ge=0.01,
            le=100,
            allow_inf_nan=False,
            description="multiply the strip's thickness, for printing (default 1)",
        ),
    ] = None,
    min_thickness_mm: Annotated[
        float | None,
        Query(ge=0, le=100, allow_inf_nan=False, description="thicken the strip to at least, mm"),
    ] = None,
    run: Run = None,
) -> Response:
    """``final.stl``, ``final.glb``, ``animated.glb`` or ``rest.stl``, with export options."""
    options = {
        "time_s": time_s,
        "links": links,
        "thickness_scale": thickness_scale,
        "min_thickness_mm": min_thickness_mm,
    }

    def build(token: CancelToken) -> Download:
        experiment = ex.get_experiment(session, experiment_id)
        found = ex.mesh(
            session, experiment, name, options, services.variants, run, token.checkpoint
        )
        return _file(session, experiment_id, found, name, run)

    # a variant takes seconds to build: it stops when the client goes
    return await run_while_wanted(build, request.is_disconnected)


@_file_route(
    "/experiments/{experiment_id}/record.mcap",
    tags=["results"],
    response_class=Response,
    responses={200: {"content": {RECORD_MEDIA_TYPE: {}}}, **READ_ONE},
)
def get_record(
    experiment_id: ExperimentId,
    session: SessionDep,
    services: ServicesDep,
    _token: ReadToken,
    run: Run = None,
) -> Response:
    """The whole run as MCAP for Foxglove: images, tracks, 3D tip, fit, the helix as a scene."""
    found = ex.run_result(session, experiment_id, RECORD_NAME, run, services.runner)
    return _file(session, experiment_id, found, RECORD_NAME, run)


@_file_route(
    "/experiments/{experiment_id}/figures/{name}",
    tags=["results"],
    response_class=Response,
    responses={200: {"content": {"image/png": {}, "image/svg+xml": {}}}, **READ_ONE},
)
def get_figure(
    experiment_id: ExperimentId,
    name: Annotated[
        str,
        Path(description="trajectory, shape or sequence, with .png or .svg: trajectory.png"),
    ],
    session: SessionDep,
    services: ServicesDep,
    _token: ReadToken,
    width: FigureWidth = FIGURE_WIDTH,
    run: Run = None,
) -> Response:
    """``trajectory``, ``shape`` or ``sequence``, as ``.png`` or ``.svg``, for a journal's
    single or double column."""
    if name not in FIGURE_FILES:
        raise ex.NotFound(f"no figure {name}; there are {', '.join(FIGURE_FILES)}")
    found = experiment_figure(
        session, experiment_id, name, services.variants, width, run, services.runner
    )
    if width != FIGURE_WIDTH:
        stem, fmt = name.rsplit(".", 1)
        name = f"{stem}-{width}.{fmt}"
    return _file(session, experiment_id, found, name, run, inline=True)


@router.get(
    "/experiments/{experiment_id}/provenance",
    tags=["results"],
    response_model=list[ProvenanceRun],
    responses=READ_ONE,
)
def get_provenance(
    experiment_id: ExperimentId,
    session: SessionDep,
    _token: ReadToken,
    run: Annotated[
        str | None,
        Query(max_length=36, description="only this run's stages (a job id); default: every run"),
    ] = None,
) -> list[dict]:
    """Every stage run behind the results: version, params, digests, libraries, timings."""
    return ex.provenance(session, experiment_id, run)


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
        out = job_out(session, ex.get_job(session, job_id))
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
    return job_out(session, ex.get_job(session, job_id))


@router.get(
    "/models", tags=["models"], responses={200: {"model": ModelsOut}, **errors(401, 422, 429)}
)
def get_models(
    request: Request,
    session: SessionDep,
    _token: ReadToken,
    outer_diameter_mm: Annotated[
        float | None,
        Query(gt=0, allow_inf_nan=False, description="the outer diameter, mm; absent: list them"),
    ] = None,
    voltage_v: Annotated[
        float | None, Query(gt=0, allow_inf_nan=False, description="only this voltage, V")
    ] = None,
    include_failed: IncludeFailed = False,
    detail: Annotated[
        str,
        Query(
            pattern="^(compact|full)$",
            description="compact: degree, coefficients, fit RMSE, quality; full: the whole fit",
        ),
    ] = "compact",
    limit: Limit = 100,
    cursor: Cursor = None,
) -> Response:
    """Fitted parameter sets of a diameter, one per experiment (its newest succeeded run's),
    by voltage and paged; without ``outer_diameter_mm``, the diameters."""

    def make() -> tuple[bytes, str | None]:
        body, following = ex.models(
            session, outer_diameter_mm, voltage_v, include_failed, detail, limit, cursor
        )
        return json_bytes(body), following

    asked = ("models", outer_diameter_mm, voltage_v, include_failed, detail, limit, cursor)
    return _paged(request, *ex.per_version(session, asked, make))


@router.get(
    "/models/predict", tags=["models"], responses={200: {"model": PredictionOut}, **READ_ONE}
)
def get_prediction(
    session: SessionDep,
    _token: ReadToken,
    outer_diameter_mm: Annotated[
        float,
        Query(
            gt=0,
            allow_inf_nan=False,
            examples=[8.5, 10.5, 17.0],
            description="a diameter with fitted runs, mm",
        ),
    ],
    voltage_v: Annotated[
        float,
        Query(
            gt=0,
            le=100,
            allow_inf_nan=False,
            examples=[1.5],
            description="the voltage to predict, V",
        ),
    ],
    include_failed: IncludeFailed = False,
) -> dict:
    """Predicted tip trajectory and final helix at a voltage, from a diameter's runs
    (docs/model.md)."""
    return ex.predict(session, outer_diameter_mm, voltage_v, include_failed)


Diameters = Annotated[list[Finite], Query(description="repeat for each diameter, mm; absent: all")]
Voltages = Annotated[list[Finite], Query(description="repeat for each voltage, V; absent: all")]


@_file_route(
    "/comparisons",
    tags=["models"],
    responses={
        200: {"model": ComparisonsOut, "content": {"application/json": {}, "text/csv": {}}},
        **READ_ONE,
    },
)
def get_comparisons(
    session: SessionDep,
    services: ServicesDep,
    _token: ReadToken,
    outer_diameter_mm: Diameters = [],  # noqa: B006 (FastAPI's idiom)
    voltage_v: Voltages = [],  # noqa: B006
    format: Format = "json",
    include_failed: IncludeFailed = False,
) -> Response:
    """One group per (diameter, voltage): n, and the mean, sd and 95 % interval of final
    displacement, height, rotation, t90 and fit RMSE, those normalised by the diameter, mean
    coefficients over runs of one degree; per diameter its voltage response; the runs left
    out with their reasons."""

    def make() -> bytes:
        found = ex.comparisons(session, outer_diameter_mm, include_failed, voltage_v)
        if format == "csv":
            out = io.StringIO()
            csv.writer(out).writerows(ex.comparison_csv_rows(found))
            return out.getvalue().encode("utf-8")
        return json_bytes(found)

    asked = ("comparisons", tuple(outer_diameter_mm), tuple(voltage_v), include_failed, format)
    body = ex.per_version(session, asked, make)
    if format == "csv":
        return _drawn(services, body, "comparisons.csv")
    return Response(body, media_type="application/json")


@_file_route(
    "/comparisons/figure.{fmt}",
    tags=["models"],
    response_class=Response,
    responses={200: {"content": {"image/png": {}, "image/svg+xml": {}}}, **READ_ONE},
)
def get_comparison_figure(
    session: SessionDep,
    services: ServicesDep,
    _token: ReadToken,
    fmt: Annotated[str, Path(pattern="^(png|svg)$", description="png or svg")],
    outer_diameter_mm: Diameters = [],  # noqa: B006 (FastAPI's idiom)
    voltage_v: Voltages = [],  # noqa: B006
    include_failed: IncludeFailed = False,
    width: FigureWidth = FIGURE_WIDTH,
) -> Response:
    """The groups side by side: tip displacement against time (diameters by colour, voltages
    by line style), final displacement against voltage with 95 % intervals, the final shapes;
    the runs left out named under them."""
    data = comparison_figure_bytes(
        session, outer_diameter_mm, fmt, include_failed, width, voltage_v
    )
    return _drawn(services, data, f"comparisons-{width}.{fmt}", inline=True)


_PATH_PARAMETER = re.compile(r"\\\{[^/]+?\\\}")  # a {name} of a path template, re.escape'd


def _documented_methods(app: FastAPI, path: str) -> str:
    """The methods the API documents for ``path``, for a 405's ``Allow``: Starlette's names
    only those of the first route on the path (POST of ``/experiments``, not its GET).

    As OpenAPI matches paths, a template with fewer parameters wins (``/calibrations/anipose``
    over ``/calibrations/{calibration_id}``).
    """
    matches: dict[int, set[str]] = {}
    for template, operations in app.openapi()["paths"].items():
        # /experiments/{experiment_id} matches /experiments/ followed by one path segment
        pattern, parameters = _PATH_PARAMETER.subn("[^/]+", re.escape(template))
        if re.fullmatch(pattern, path):
            matches.setdefault(parameters, set()).update(m.upper() for m in operations)
    methods = matches[min(matches)] if matches else set()
    if "GET" in methods:
        methods.add("HEAD")  # Starlette answers HEAD wherever it answers GET
    return ", ".join(sorted(methods))


def create_app(services: Services) -> FastAPI:
    """The application, on the given services."""
    app = FastAPI(
        title="helixlab",
        version="1",
        summary="Dual-camera videos of helix-forming EAP actuators in, kinematic models out.",
        openapi_url="/openapi.json",
        # api/web.py serves /docs and /redoc from the service's own files, not a CDN
        docs_url=None,
        redoc_url=None,
    )
    app.state.services = services
    app.state.limits = Limits.from_settings(services.settings, services.sessions)
    app.include_router(router)
    # the union of what its three routes can refuse with
    app.include_router(
        calibrations_router, responses=errors(400, 401, 403, 404, 413, 415, 422, 429, 503, 507)
    )
    app.include_router(foxglove_router, responses=errors(401, 422, 429, 503))
    app.include_router(web_router)
    # inside Starlette's outermost middleware, which would close the connection after a 500
    app.add_middleware(InternalErrors)

    @app.exception_handler(ex.ServiceError)
    def _service_error(_request: Request, error: ex.ServiceError) -> JSONResponse:
        return JSONResponse({"detail": shown_detail(error.detail)}, status_code=error.status)

    @app.exception_handler(UploadError)
    def _upload_error(_request: Request, error: UploadError) -> JSONResponse:
        return JSONResponse({"detail": shown_detail(error.detail)}, status_code=error.status)

    @app.exception_handler(BlobStoreError)
    def _blob_error(_request: Request, error: BlobStoreError) -> JSONResponse:
        return JSONResponse({"detail": shown_detail(str(error))}, status_code=error.status)

    @app.exception_handler(RequestValidationError)
    def _invalid(_request: Request, error: RequestValidationError) -> JSONResponse:
        parts = []
        for item in error.errors():
            where = ".".join(str(p) for p in item["loc"] if p not in ("body",))
            parts.append(f"{where}: {item['msg']}")
        return JSONResponse({"detail": shown_detail("; ".join(parts))}, status_code=422)

    @app.exception_handler(StarletteHTTPException)
    def _http(request: Request, error: StarletteHTTPException) -> JSONResponse:
        # the headers carry Allow (405) and Retry-After (429)
        headers = dict(error.headers or {})
        if error.status_code == 400 and isinstance(error.__cause__, RecursionError):
            # FastAPI's json.loads of the body recursed as deep as the body nests
            detail = (
                "the JSON body nests too deeply to be parsed (no request here needs more than "
                f"{MAX_NESTING} levels)"
            )
            return JSONResponse({"detail": detail}, status_code=400)
        allowed = _documented_methods(app, request.url.path) if error.status_code == 405 else ""
        if allowed:
            headers["Allow"] = allowed
        return JSONResponse(
            {"detail": shown_detail(error.detail)}, status_code=error.status_code, headers=headers
        )

    @app.exception_handler(Cancelled)
    def _cancelled(request: Request, error: Cancelled) -> Response:
        # nobody reads this answer; the log says the work stopped, and where
        log.warning("%s %s %s", request.method, request.url.path, error)
        return Response(status_code=CLIENT_GONE)

    @app.exception_handler(OperationalError)
    def _database_away(_request: Request, error: OperationalError) -> JSONResponse:
        # restarting, unreachable, locked or out of disk: the request may be tried again
        reason = str(error.orig).strip().splitlines()[0][:200] if error.orig else "unknown"
        return JSONResponse(
            {"detail": f"the database is unavailable ({reason}); try again shortly"},
            status_code=503,
            headers={"Retry-After": "5"},
        )

    @app.exception_handler(Exception)
    def _unexpected(_request: Request, error: Exception) -> JSONResponse:
        # never a stack trace to a client; the server's log has it
        return JSONResponse({"detail": "internal error"}, status_code=500)

    return app
