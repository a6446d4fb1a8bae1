"""The REST API of docs/rest.md, assembled: one router per resource (``api/routes/``), the
per-token limits, and the one way every error is answered (``api.errors``)."""

from __future__ import annotations

from fastapi import FastAPI

from api.errors import install
from api.limits import Limits
from api.routes import (
    calibrations,
    comparisons,
    experiments,
    foxglove,
    health,
    models,
    previews,
    results,
    runs,
    web,
)
from api.schemas import errors
from services.context import Services


def create_app(services: Services) -> FastAPI:
    """The application, on the given services."""
    app = FastAPI(
        title="helixlab",
        version="1",
        summary="Dual-camera videos of helix-forming EAP actuators in, kinematic models out.",
        openapi_url="/openapi.json",
        # api/routes/web.py serves /docs and /redoc from the service's own files, not a CDN
        docs_url=None,
        redoc_url=None,
    )
    app.state.services = services
    app.state.limits = Limits.from_settings(services.settings, services.sessions)
    for resource in (health, experiments, previews, results, runs, models, comparisons):
        app.include_router(resource.router)
    # the union of what its three routes can refuse with
    app.include_router(
        calibrations.router, responses=errors(400, 401, 403, 404, 413, 415, 422, 429, 503, 507)
    )
    app.include_router(foxglove.router, responses=errors(401, 422, 429, 503))
    app.include_router(web.router)
    install(app)
    return app
