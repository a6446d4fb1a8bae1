"""The REST API of docs/rest.md: thin routes over ``services``; every error is JSON ``detail``."""

from __future__ import annotations

import csv
import io
import re
import time
from typing import Annotated, Any

import anyio
from fastapi import APIRouter, Body, FastAPI, Header, Path, Query, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse, Response
from pydantic import Field
from sqlalchemy.exc import OperationalError
from starlette.concurrency import run_in_threadpool
from starlette.exceptions import HTTPException as StarletteHTTPException

from api.calibrations import router as calibrations_router
from api.deps import JobSlotDep, ReadToken, ServicesDep, SessionDep, WriteToken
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
    RunRequest,
    TrackOut,
    errors,
    experiment_out,
    job_out,
)
from api.web import router as web_router
from pipeline.compare import to_csv_rows
from pipeline.nesting import MAX_NESTING
from pipeline.stages import FIGURE_FILES, RECORD_NAME, media_type
from services import experiments as ex
from services.blobs import BlobStoreError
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
METADATA_SCHEMA_TYPE = "application/schema+json"
ExperimentId = Annotated[str, Path(description="the experiment's id (from POST /experiments)")]
JobId = Annotated[str, Path(description="the job's id (from a post, its Location header)")]
Format = Annotated[str, Query(pattern="^(json|csv)$", description="json, or csv for a table")]


def _json(artifact) -> Response:
    return Response(artifact.data, media_type="application/json")


def _download(artifact, filename: str) -> Response:
    """An artifact as a file to save (``filename`` is ours: a name or an id, never the user's)."""
    return Response(
        artifact.data,
        media_type=artifact.media_type,
        headers={"Content-Disposition": f'attachment; filename="{filename}"'},
    )


router = APIRouter(prefix=V1)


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
    """Upload the side and iso videos, or one MCAP recording of both, with their metadata
    (multipart); queue the job."""
    upload = await read_multipart(
        request,
        services.blobs,
        file_fields={"side", "iso", "recording"},
        json_fields={"metadata"},
        max_file_bytes=services.settings.max_upload_bytes,
        max_json_bytes=services.settings.max_metadata_bytes,
        # two videos or one recording: create_experiment says which is missing
        optional_fields={"side", "iso", "recording"},
    )

    def create() -> tuple[str, str, bool, str | None]:
        with session_scope(services.sessions) as session:
            experiment, job, created, duplicate_of = ex.create_experiment(
                session,
                services.blobs,
                upload.fields["metadata"],
                upload.files.get("side"),
                upload.files.get("iso"),
                idempotency_key,
                recording=upload.files.get("recording"),
                token_id=slot.token_id,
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
    data = await first_frame_png(request, services.settings.max_upload_bytes)
    return Response(data, media_type="image/png", headers={"Cache-Control": "no-store"})


@router.get(
    "/experiments",
    response_model=list[ExperimentOut],
    tags=["experiments"],
    responses=errors(401, 422, 429),
)
def get_experiments(
    session: SessionDep,
    _token: ReadToken,
    outer_diameter_mm: Annotated[
        float | None, Query(allow_inf_nan=False, description="only this outer diameter, mm")
    ] = None,
    voltage_v: Annotated[
        float | None, Query(allow_inf_nan=False, description="only this step voltage, V")
    ] = None,
    label: Annotated[str | None, Query(max_length=500, description="only this label")] = None,
) -> list[dict[str, Any]]:
    """Experiments, filtered by diameter, voltage or label."""
    experiments = ex.list_experiments(session, outer_diameter_mm, voltage_v, label)
    qualities = ex.experiment_qualities(session, [e.id for e in experiments])
    return [experiment_out(session, e, qualities[e.id]) for e in experiments]


@router.get(
    "/experiments/{experiment_id}",
    response_model=ExperimentOut,
    tags=["experiments"],
    responses=READ_ONE,
)
def get_experiment(experiment_id: ExperimentId, session: SessionDep, _token: ReadToken) -> dict:
    """An experiment's metadata, status and links to its results."""
    experiment = ex.get_experiment(session, experiment_id)
    quality = ex.experiment_qualities(session, [experiment.id])[experiment.id]
    return experiment_out(session, experiment, quality)


@router.get(
    "/experiments/{experiment_id}/track",
    tags=["results"],
    responses={200: {"model": TrackOut, "content": {"text/csv": {}}}, **READ_ONE},
)
def get_track(
    experiment_id: ExperimentId,
    session: SessionDep,
    _token: ReadToken,
    format: Format = "json",
) -> Response:
    """The 3D tip track (docs/rest.md shape); ``?format=csv`` for the CSV of ``helixlab track``."""
    if format == "csv":
        return Response(ex.result(session, experiment_id, "track.csv").data, media_type="text/csv")
    return _json(ex.result(session, experiment_id, "track.json"))


@router.get(
    "/experiments/{experiment_id}/fit",
    tags=["results"],
    responses={200: {"model": FitOut}, **READ_ONE},
)
def get_fit(experiment_id: ExperimentId, session: SessionDep, _token: ReadToken) -> Response:
    """The quintic parameter set (docs/model.md)."""
    return _json(ex.result(session, experiment_id, "fit.json"))


@router.get(
    "/experiments/{experiment_id}/reconstruction",
    tags=["results"],
    responses={200: {"model": ReconstructionOut}, **READ_ONE},
)
def get_reconstruction(
    experiment_id: ExperimentId, session: SessionDep, _token: ReadToken
) -> Response:
    """Per-frame helix parameters (docs/model.md)."""
    return _json(ex.result(session, experiment_id, "reconstruction.json"))


@router.get(
    "/experiments/{experiment_id}/meshes/{name}",
    tags=["results"],
    response_class=Response,
    responses={200: {"content": {"model/stl": {}, "model/gltf-binary": {}}}, **READ_ONE},
)
def get_mesh(
    experiment_id: ExperimentId,
    name: Annotated[
        str,
        Path(
            examples=list(ex.MESH_NAMES),
            description="final.stl, final.glb, animated.glb or rest.stl",
        ),
    ],
    session: SessionDep,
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
            gt=0,
            le=100,
            allow_inf_nan=False,
            description="multiply the strip's thickness, for printing (default 1)",
        ),
    ] = None,
    min_thickness_mm: Annotated[
        float | None,
        Query(ge=0, le=100, allow_inf_nan=False, description="thicken the strip to at least, mm"),
    ] = None,
) -> Response:
    """``final.stl``, ``final.glb``, ``animated.glb`` or ``rest.stl``, with export options."""
    experiment = ex.get_experiment(session, experiment_id)
    artifact = ex.mesh(
        session,
        experiment,
        name,
        {
            "time_s": time_s,
            "links": links,
            "thickness_scale": thickness_scale,
            "min_thickness_mm": min_thickness_mm,
        },
    )
    return _download(artifact, name)


@router.get(
    "/experiments/{experiment_id}/record.mcap",
    tags=["results"],
    response_class=Response,
    responses={200: {"content": {RECORD_MEDIA_TYPE: {}}}, **READ_ONE},
)
def get_record(
    experiment_id: ExperimentId, session: SessionDep, services: ServicesDep, _token: ReadToken
) -> Response:
    """The whole run as MCAP for Foxglove: images, tracks, 3D tip, fit, the helix as a scene."""
    artifact = ex.result(session, experiment_id, RECORD_NAME, services.runner)
    return _download(artifact, f"{experiment_id}.mcap")


@router.get(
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
    width: FigureWidth = "double",
) -> Response:
    """``trajectory``, ``shape`` or ``sequence``, as ``.png`` or ``.svg``, for a journal's
    single or double column."""
    if name not in FIGURE_FILES:
        raise ex.NotFound(f"no figure {name}; there are {', '.join(FIGURE_FILES)}")
    return Response(
        experiment_figure(session, experiment_id, name, width, services.runner),
        media_type=media_type(name),
    )


@router.get(
    "/experiments/{experiment_id}/provenance",
    tags=["results"],
    response_model=list[ProvenanceRun],
    responses=READ_ONE,
)
def get_provenance(
    experiment_id: ExperimentId, session: SessionDep, _token: ReadToken
) -> list[dict]:
    """Every stage run behind the results: version, params, digests, libraries, timings."""
    return ex.provenance(session, experiment_id)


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
) -> dict:
    """Fitted parameter sets of a diameter; without ``outer_diameter_mm``, the diameters."""
    return ex.models(session, outer_diameter_mm, voltage_v, include_failed)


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


def _excluded_csv(excluded: list[dict[str, Any]]) -> dict[float, list[str]]:
    """Per diameter, each left-out run as the CSV's ``excluded`` column describes it."""
    by_diameter: dict[float, list[str]] = {}
    for run in excluded:
        text = f"{run['label']} ({run['experiment_id']}): {'; '.join(run['reasons'])}"
        by_diameter.setdefault(run["outer_diameter_mm"], []).append(text)
    return by_diameter


@router.get(
    "/comparisons",
    tags=["models"],
    responses={
        200: {"model": ComparisonsOut, "content": {"application/json": {}, "text/csv": {}}},
        **READ_ONE,
    },
)
def get_comparisons(
    session: SessionDep,
    _token: ReadToken,
    outer_diameter_mm: Annotated[
        list[Finite], Query(description="repeat for each diameter, mm; absent: all")
    ] = [],  # noqa: B006 (FastAPI's idiom)
    format: Format = "json",
    include_failed: IncludeFailed = False,
) -> Response:
    """Per diameter: runs, final displacement, height, rotation, t90, fit RMSE, coefficients
    (mean ± sd); ordered by diameter; the runs left out for failing the quality gates."""
    found, excluded = ex.comparisons(session, outer_diameter_mm, include_failed)
    if format == "csv":
        out = io.StringIO()
        csv.writer(out).writerows(to_csv_rows(found, _excluded_csv(excluded)))
        return Response(out.getvalue(), media_type="text/csv")
    return JSONResponse({"comparisons": [c.to_dict() for c in found], "excluded": excluded})


@router.get(
    "/comparisons/figure.{fmt}",
    tags=["models"],
    response_class=Response,
    responses={200: {"content": {"image/png": {}, "image/svg+xml": {}}}, **READ_ONE},
)
def get_comparison_figure(
    session: SessionDep,
    _token: ReadToken,
    fmt: Annotated[str, Path(pattern="^(png|svg)$", description="png or svg")],
    outer_diameter_mm: Annotated[
        list[Finite], Query(description="repeat for each diameter, mm; absent: all")
    ] = [],  # noqa: B006 (FastAPI's idiom)
    include_failed: IncludeFailed = False,
    width: FigureWidth = "double",
) -> Response:
    """The diameters side by side: tip displacement against time, and the final shapes; the
    runs left out for failing the quality gates named under them."""
    data = comparison_figure_bytes(session, outer_diameter_mm, fmt, include_failed, width)
    return Response(data, media_type=media_type(f"figure.{fmt}"))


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
