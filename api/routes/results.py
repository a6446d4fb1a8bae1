"""An experiment's results as files: track, fit, reconstruction, meshes, record, figures, and
the provenance of the stage runs behind them."""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, Path, Query, Request
from fastapi.responses import Response

from api.deps import ReadToken, ServicesDep, SessionDep
from api.downloads import Download, file_route, result_file
from api.params import FIGURE_WIDTH, V1, ExperimentId, FigureWidth, Format, Run
from api.schemas import READ_ONE, FitOut, ProvenanceRun, ReconstructionOut, TrackOut
from pipeline.stages import FIGURE_FILES, RECORD_NAME, media_type
from services import experiments as ex
from services.cancel import CancelToken, run_while_wanted
from services.errors import NotFound
from services.figures import experiment_figure

RECORD_MEDIA_TYPE = media_type(RECORD_NAME)

router = APIRouter(prefix=V1)


@file_route(
    router,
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
        return result_file(session, experiment_id, found, "track.csv", run)
    found = ex.run_result(session, experiment_id, "track.json", run)
    return result_file(session, experiment_id, found, "track.json", run, inline=True)


@file_route(
    router,
    "/experiments/{experiment_id}/fit",
    tags=["results"],
    responses={200: {"model": FitOut}, **READ_ONE},
)
def get_fit(
    experiment_id: ExperimentId, session: SessionDep, _token: ReadToken, run: Run = None
) -> Response:
    """The quintic parameter set (docs/model.md)."""
    found = ex.run_result(session, experiment_id, "fit.json", run)
    return result_file(session, experiment_id, found, "fit.json", run, inline=True)


@file_route(
    router,
    "/experiments/{experiment_id}/reconstruction",
    tags=["results"],
    responses={200: {"model": ReconstructionOut}, **READ_ONE},
)
def get_reconstruction(
    experiment_id: ExperimentId, session: SessionDep, _token: ReadToken, run: Run = None
) -> Response:
    """Per-frame helix parameters (docs/model.md)."""
    found = ex.run_result(session, experiment_id, "reconstruction.json", run)
    return result_file(session, experiment_id, found, "reconstruction.json", run, inline=True)


@file_route(
    router,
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
            session,
            experiment,
            name,
            options,
            services.variants,
            run,
            token.checkpoint,
            services.runner,
        )
        return result_file(session, experiment_id, found, name, run)

    # a variant takes seconds to build: it stops when the client goes
    return await run_while_wanted(build, request.is_disconnected)


@file_route(
    router,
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
    return result_file(session, experiment_id, found, RECORD_NAME, run)


@file_route(
    router,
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
        raise NotFound(f"no figure {name}; there are {', '.join(FIGURE_FILES)}")
    found = experiment_figure(
        session, experiment_id, name, services.variants, width, run, services.runner
    )
    if width != FIGURE_WIDTH:
        stem, fmt = name.rsplit(".", 1)
        name = f"{stem}-{width}.{fmt}"
    return result_file(session, experiment_id, found, name, run, inline=True)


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
